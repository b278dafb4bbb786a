"""Bad inputs give a clear error naming the field, the value and what was expected."""
import numpy as np
import pytest

from configs import get_config
from tpflow_jax.validate import pad_support, validate_obs, validate_support

CFG = get_config("tiny")
M = CFG.model


def _demo(t, seed=0):
    rng = np.random.default_rng(seed)
    return {"state": rng.standard_normal((t, M.obs.state_dim)).astype(np.float32),
            "actions": rng.standard_normal((t, M.action_dim)).astype(np.float32),
            "image": rng.integers(0, 255, (t, 32, 32, 3), dtype=np.uint8)}


TEXT = {"text_tokens": CFG.fake_obs(1)["text_tokens"][0]}


def test_valid_inputs_pass():
    validate_obs(CFG, CFG.fake_obs(3))
    sup = pad_support(CFG, [_demo(20), _demo(12, 1)], TEXT)
    assert sup["lengths"].tolist() == [20, 12, 0] and sup["state"].shape == (3, 20, 10)


def test_state_dimension_mismatch():
    obs = CFG.fake_obs(2)
    obs["state"] = obs["state"][:, :7]
    with pytest.raises(ValueError, match=r"obs\['state'\]: last dimension is 7.*model.obs.state_dim=10"):
        validate_obs(CFG, obs)


def test_action_dimension_mismatch():
    sup = CFG.fake_support(2)
    sup["actions"] = sup["actions"][..., :6]
    with pytest.raises(ValueError, match=r"support\['actions'\].*model.action_dim=7|support\['actions'\]: shape"):
        validate_support(CFG, sup)


def test_k_zero_and_k_above_max():
    sup = CFG.fake_support(1)
    sup["lengths"][:] = 0
    with pytest.raises(ValueError, match=r"K=0"):
        validate_support(CFG, sup)
    with pytest.raises(ValueError, match=r"K=4 demonstrations; expected 1 <= K <= model.max_shots=3"):
        pad_support(CFG, [_demo(10, i) for i in range(4)], TEXT)
    with pytest.raises(ValueError, match=r"K=0"):
        pad_support(CFG, [], TEXT)


def test_zero_length_and_short_demos():
    with pytest.raises(ValueError, match=r"demo 1 has length 0|length 0 among the real demos"):
        pad_support(CFG, [_demo(10), _demo(0)], TEXT)
    with pytest.raises(ValueError, match=r"demo 0 has length 5; expected at least model.horizon=8"):
        pad_support(CFG, [_demo(5)], TEXT)


def test_nan_in_support_and_observation():
    d = _demo(10)
    d["actions"][3, 2] = np.nan
    with pytest.raises(ValueError, match=r"support\['actions'\]: contains 1 NaN/inf"):
        pad_support(CFG, [d], TEXT)
    obs = CFG.fake_obs(2)
    obs["state"][1, 0] = np.inf
    with pytest.raises(ValueError, match=r"obs\['state'\]: contains 1 NaN/inf"):
        validate_obs(CFG, obs)


def test_wrong_image_size_and_missing_keys():
    obs = CFG.fake_obs(2)
    obs["image"] = obs["image"][:, :16, :16]
    with pytest.raises(ValueError, match=r"obs\['image'\]: shape \(2, 16, 16, 3\); expected \(2, 32, 32, 3\)"):
        validate_obs(CFG, obs)
    with pytest.raises(ValueError, match=r"missing keys \['text_tokens'\]"):
        validate_obs(CFG, {k: v for k, v in CFG.fake_obs(1).items() if k != "text_tokens"})
