"""Named configs: lookup, suggestions, typed overrides, serialisation, fake inputs of their own shapes."""

import numpy as np
import pytest

from configs import get_config, list_configs
from configs.serialize import config_from_dict, config_to_dict, diff_fields
from tpflow_jax.validate import validate_obs, validate_support

REQUIRED = {"tpflow", "tiny", "cfm", "pooled", "incontext", "no_structured", "no_reverse", "no_prior", "no_gate",
            "no_contrastive", "concat", "toy_tpflow", "toy_cfm", "toy_pooled", "toy_incontext"}


def test_every_required_config_is_registered():
    assert REQUIRED <= set(list_configs())


@pytest.mark.parametrize("family,base", [("sim", "sim_tpflow"), ("qs", "qs_tpflow")])
def test_m_sweep_configs_differ_from_their_base_only_in_m(family, base):
    ref = config_to_dict(get_config(base))
    sweep = {n: get_config(n) for n in list_configs() if n.startswith(f"{family}_tpflow_m")}
    assert len(sweep) == 3
    for name, cfg in sweep.items():
        m = int(name.rsplit("_m", 1)[1])
        assert cfg.model.num_prototypes == m != get_config(base).model.num_prototypes
        assert {d.split(":")[0] for d in diff_fields(ref, config_to_dict(cfg))} == {"name", "description",
                                                                                   "model.num_prototypes"}


def test_paper_defaults():
    c = get_config("tpflow")
    m = c.model
    assert (m.hidden_dim, m.num_prototypes, m.prototype_layers, m.velocity_blocks, m.num_heads) == (512, 6, 2, 6, 8)
    assert (m.horizon, m.action_dim, m.obs.state_dim, m.tokens_per_demo, m.obs.image_size) == (16, 7, 10, 16, 224)
    assert (m.sigma_min, m.sigma_max, c.flow.ode_steps) == (0.05, 1.0, 8)
    assert (c.loss.proto, c.loss.loc, c.loss.prior) == (0.05, 0.02, 1e-4)
    assert c.train.num_tasks * c.train.queries_per_task == 64 and c.train.learning_rate == 1e-4


def test_unknown_name_suggests_close_ones():
    with pytest.raises(ValueError, match=r"unknown config 'tpflw'.*'tpflow'"):
        get_config("tpflw")


def test_overrides_are_typed_and_name_the_field():
    c = get_config("tiny", ["model.num_prototypes=5", "loss.proto=0.5", "model.reverse_attention=false",
                            "eval.shots=1,3", "model.context=none", "model.prior=standard"])
    assert (c.model.num_prototypes, c.loss.proto, c.model.reverse_attention, c.eval.shots) == (5, 0.5, False, (1, 3))
    with pytest.raises(ValueError, match=r"model.num_prototypes='four'.*type int"):
        get_config("tiny", ["model.num_prototypes=four"])
    with pytest.raises(ValueError, match=r"no field 'num_protos'.*num_prototypes"):
        get_config("tiny", ["model.num_protos=4"])
    with pytest.raises(ValueError, match=r"model.solver|no field 'solver'"):
        get_config("tiny", ["model.solver=heun"])
    with pytest.raises(ValueError, match=r"flow.solver='rk4'.*euler"):
        get_config("tiny", ["flow.solver=rk4"])
    with pytest.raises(ValueError, match=r"expected the form"):
        get_config("tiny", ["model.num_prototypes"])
    with pytest.raises(ValueError, match=r"model.hidden_dim=30.*num_heads"):
        get_config("tiny", ["model.hidden_dim=30", "model.num_heads=4"])
    with pytest.raises(ValueError, match=r"model.prior='adaptive'.*prototypes"):
        get_config("tiny", ["model.context=none"])
    with pytest.raises(ValueError, match=r"model.obs.image_chunk=-1: expected an integer >= 0"):
        get_config("tiny", ["model.obs.image_chunk=-1"])


@pytest.mark.parametrize("name", sorted(REQUIRED))
def test_serialisation_round_trip(name):
    cfg = get_config(name)
    assert config_from_dict(config_to_dict(cfg)) == cfg


def test_diff_fields_names_paths():
    a = config_to_dict(get_config("tiny"))
    b = config_to_dict(get_config("tiny", ["model.hidden_dim=48"]))
    assert diff_fields(a, b) == ["model.hidden_dim: 32 != 48"]


@pytest.mark.parametrize("name", ["tiny", "tpflow", "toy_tpflow", "toy_cfm"])
def test_fake_inputs_are_valid_for_their_config(name):
    cfg = get_config(name)
    validate_obs(cfg, cfg.fake_obs(2))
    validate_support(cfg, cfg.fake_support(1))
    batch = cfg.fake_batch(num_tasks=2)
    m = cfg.model
    assert batch["query"]["actions"].shape == (2, cfg.train.queries_per_task, m.horizon, m.action_dim)
    assert batch["support_a"]["lengths"].shape == (2, m.max_shots)
    assert not np.array_equal(batch["support_a"]["actions"], batch["support_b"]["actions"])


def test_narrow_prior_diagnostic_is_tpflow_with_a_fixed_scaled_prior():
    """sim_narrow_prior = sim_tpflow with N(0, 0.5^2 I) in place of the adaptive prior; the scale applies
    to the standard prior only and must be positive."""
    diff = diff_fields(config_to_dict(get_config("sim_tpflow")), config_to_dict(get_config("sim_narrow_prior")))
    assert {d.split(":")[0] for d in diff} == {"name", "description", "model.prior", "model.prior_scale"}
    assert get_config("sim_narrow_prior").model.prior_scale == 0.5
    with pytest.raises(ValueError, match=r"model.prior_scale=0.5: it scales the standard prior"):
        get_config("tiny", ["model.prior_scale=0.5"])
    with pytest.raises(ValueError, match=r"model.prior_scale=0.0: expected a positive number"):
        get_config("tiny", ["model.prior=standard", "model.prior_scale=0"])


def test_flat_update_is_refused_with_sharded_params_and_predates_old_configs():
    """The flat optimizer update gathers fsdp-sharded parameters, so the two are refused together; a saved
    config without train.flat_update (written before it) reads as the per-leaf update it used."""
    from configs.serialize import config_from_dict

    assert get_config("tpflow").train.flat_update
    with pytest.raises(ValueError, match=r"train.flat_update=True, train.param_sharding='fsdp'"):
        get_config("tiny", ["train.param_sharding=fsdp"])
    assert get_config("tiny", ["train.param_sharding=fsdp", "train.flat_update=false"]).train.param_sharding == "fsdp"
    saved = config_to_dict(get_config("tiny"))
    del saved["train"]["flat_update"]
    assert config_from_dict(saved).train.flat_update is False
