"""Each loss term against hand-computed values, and the episodic objective's terms per variant."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import get_config
from tpflow_jax import losses
from tpflow_jax.model import api
from tpflow_jax.objective import compute_loss, encode_queries


def test_flow_matching_and_smoothness_are_mean_squared_errors():
    v, u = jnp.array([[1.0, 2.0], [3.0, 4.0]]), jnp.array([[1.0, 0.0], [0.0, 4.0]])
    assert float(losses.flow_matching_loss(v, u)) == pytest.approx((0 + 4 + 9 + 0) / 4)
    assert float(losses.velocity_smoothness(v, v)) == 0.0


def test_infonce_prefers_matching_views():
    rng = np.random.default_rng(0)
    a = jnp.asarray(rng.standard_normal((5, 8)), jnp.float32)
    aligned = float(losses.prototype_infonce(a, a * 2.0, temperature=0.1))  # cosine ignores scale
    shuffled = float(losses.prototype_infonce(a, jnp.roll(a, 1, axis=0), temperature=0.1))
    assert aligned < 0.05 < np.log(5) < shuffled
    # uniform similarities give exactly log(B)
    same = jnp.ones((4, 3))
    assert float(losses.prototype_infonce(same, same, 0.5)) == pytest.approx(np.log(4), rel=1e-5)


def test_prior_kl_closed_form():
    assert float(losses.prior_kl(jnp.zeros((2, 3)), jnp.ones((2, 3)))) == pytest.approx(0.0, abs=1e-7)
    mu, sigma = jnp.array([[1.0, 0.0]]), jnp.array([[1.0, 0.5]])
    expected = 0.5 * 1.0 + (0.5 * (0.25 - 1.0) - np.log(0.5))
    assert float(losses.prior_kl(mu, sigma)) == pytest.approx(expected, rel=1e-6)


def test_prior_nll_is_minimised_by_the_data_moments():
    rng = np.random.default_rng(1)
    x1 = jnp.asarray(rng.normal(2.0, 0.5, (1, 4000, 3)), jnp.float32)
    best = float(losses.prior_nll(x1, jnp.full((1, 3), 2.0), jnp.full((1, 3), 0.5)))
    for mu, sig in ((2.3, 0.5), (2.0, 0.8), (2.0, 0.3)):
        assert float(losses.prior_nll(x1, jnp.full((1, 3), mu), jnp.full((1, 3), sig))) > best


def test_local_consistency_zero_when_prototype_distances_follow_action_distances():
    # three tasks on a circle: d_P and d_A both proportional to (1 - cos) of the same angles
    angles = jnp.array([0.0, 0.6, 2.0])
    pooled = jnp.stack([jnp.cos(angles), jnp.sin(angles)], axis=-1)
    d_target = 1.0 - pooled @ pooled.T
    # query chunks whose means reproduce d_target up to scale: mean chunk m_i with |m_i - m_j|^2 = 2 d
    chunks = jnp.repeat(pooled[:, None, :] * np.sqrt(2.0), 4, axis=1)  # zero std
    assert float(losses.local_consistency(pooled, chunks)) == pytest.approx(0.0, abs=1e-5)
    scrambled = pooled[jnp.array([2, 0, 1])]
    assert float(losses.local_consistency(scrambled, chunks)) > 0.01
    assert float(losses.local_consistency(pooled[:1], chunks[:1])) == 0.0
    np.testing.assert_allclose(losses.action_distribution_distance(chunks), 2.0 * d_target, atol=1e-6)


@pytest.mark.parametrize("name,terms", [
    ("tiny", {"fm", "smooth", "prior", "prior_fit", "proto", "loc"}),
    ("toy_cfm", {"fm", "smooth"}),
])
def test_objective_terms_per_variant(name, terms):
    cfg = get_config(name, ["model.obs.use_image=false"] if name == "tiny" else [])
    params = api.init_params(cfg, jax.random.PRNGKey(0))
    batch = jax.tree.map(jnp.asarray, cfg.fake_batch(num_tasks=2))
    total, metrics = jax.jit(lambda p, b: compute_loss(cfg, p, b, jax.random.PRNGKey(1)))(params, batch)
    assert {k[5:] for k in metrics if k.startswith("loss_")} == terms
    w = cfg.loss
    weights = {"fm": 1.0, "smooth": w.smooth, "prior": w.prior, "prior_fit": w.prior_fit, "proto": w.proto, "loc": w.loc}
    assert float(total) == pytest.approx(sum(weights[t] * float(metrics[f"loss_{t}"]) for t in terms), rel=1e-5)
    assert np.isfinite(float(total))


def test_query_instruction_encoded_once_per_task_matches_per_chunk_encoding():
    cfg = get_config("tiny", ["model.obs.use_image=false"])
    params = api.init_params(cfg, jax.random.PRNGKey(0))
    query = jax.tree.map(jnp.asarray, cfg.fake_batch(num_tasks=2)["query"])
    obs = {k: v.reshape((-1,) + v.shape[2:]) for k, v in query.items() if k != "actions"}
    per_chunk = api.encode_obs(cfg, params, obs)  # text encoded for each of the B*Q chunks
    np.testing.assert_allclose(encode_queries(cfg, params, query), per_chunk, atol=1e-5)
