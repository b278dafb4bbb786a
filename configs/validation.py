"""Config checks: every wrong value names the field, the value and what was expected."""
from __future__ import annotations

import dataclasses
import typing


def _literal_choices(cls, field_name: str):
    hint = typing.get_type_hints(cls)[field_name]
    if typing.get_origin(hint) is typing.Literal:
        return typing.get_args(hint)
    return None


def _check_literals(obj, prefix: str) -> None:
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        choices = _literal_choices(type(obj), f.name)
        if choices is not None and value not in choices:
            raise ValueError(f"config field {prefix}{f.name}={value!r}: expected one of {list(choices)}")
        if dataclasses.is_dataclass(value):
            _check_literals(value, f"{prefix}{f.name}.")


def _positive(cfg, path: str) -> None:
    value = cfg
    for part in path.split("."):
        value = getattr(value, part)
    if not value > 0:
        raise ValueError(f"config field {path}={value!r}: expected a positive number")


def validate_config(cfg) -> None:
    """Raise ValueError naming the first inconsistent field of a Config."""
    _check_literals(cfg, "")
    for path in ("model.hidden_dim", "model.num_heads", "model.num_prototypes", "model.prototype_layers",
                 "model.velocity_blocks", "model.action_dim", "model.horizon", "model.max_shots",
                 "model.tokens_per_demo", "model.obs.state_dim", "model.obs.image_size",
                 "flow.ode_steps", "train.num_tasks", "train.queries_per_task", "train.learning_rate",
                 "loss.temperature", "model.prior_scale"):
        _positive(cfg, path)
    m = cfg.model
    if m.hidden_dim % m.num_heads:
        raise ValueError(f"config field model.hidden_dim={m.hidden_dim}: expected a multiple of "
                         f"model.num_heads={m.num_heads}")
    if not 0 < m.sigma_min < m.sigma_max:
        raise ValueError(f"config fields model.sigma_min={m.sigma_min}, model.sigma_max={m.sigma_max}: "
                         "expected 0 < sigma_min < sigma_max")
    if m.obs.use_image and m.obs.image_size < 32:
        raise ValueError(f"config field model.obs.image_size={m.obs.image_size}: expected >= 32 (ResNet-18 stride 32)")
    if m.obs.use_image and m.obs.resnet_width % m.obs.resnet_groups:
        raise ValueError(f"config field model.obs.resnet_width={m.obs.resnet_width}: expected a multiple of "
                         f"model.obs.resnet_groups={m.obs.resnet_groups}")
    if isinstance(m.obs.image_chunk, bool) or not (isinstance(m.obs.image_chunk, int) and m.obs.image_chunk >= 0):
        raise ValueError(f"config field model.obs.image_chunk={m.obs.image_chunk!r}: expected an integer >= 0 "
                         "(0: every image in one pass)")
    if m.context == "pooled_support" and m.modulation != "concat":
        raise ValueError(f"config field model.modulation={m.modulation!r}: context 'pooled_support' is a single "
                         "vector and needs modulation 'concat'")
    if m.prior == "adaptive" and m.prior_scale != 1.0:
        raise ValueError(f"config field model.prior_scale={m.prior_scale}: it scales the standard prior; "
                         "expected 1.0 with model.prior='adaptive' (whose sigma is learned), or model.prior='standard'")
    if m.prior == "adaptive" and m.context != "prototypes":
        raise ValueError(f"config field model.prior='adaptive': the adaptive prior is computed from prototypes; "
                         f"expected model.context='prototypes' (got {m.context!r}) or model.prior='standard'")
    if m.max_demo_len < max(m.horizon, 1):
        raise ValueError(f"config field model.max_demo_len={m.max_demo_len}: expected >= model.horizon={m.horizon}")
    for k in cfg.eval.shots:
        if not 1 <= k <= m.max_shots:
            raise ValueError(f"config field eval.shots={cfg.eval.shots}: each K must be in 1..model.max_shots={m.max_shots}")
    for name in ("proto", "loc", "prior", "smooth"):
        if getattr(cfg.loss, name) < 0:
            raise ValueError(f"config field loss.{name}={getattr(cfg.loss, name)}: expected >= 0")
    if cfg.train.flat_update and cfg.train.param_sharding == "fsdp":
        raise ValueError("config fields train.flat_update=True, train.param_sharding='fsdp': the flat update ravels "
                         "every parameter into one vector, which gathers the sharded ones; set train.flat_update=false "
                         "to shard the optimizer state leaf by leaf")
