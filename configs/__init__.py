"""Named configs, looked up by name, with dotted overrides.

>>> from configs import get_config
>>> cfg = get_config("tiny", ["model.num_prototypes=4"])
"""
from __future__ import annotations

import difflib
from typing import Iterable

from configs.named import CONFIGS, VARIANTS, make_variant
from configs.overrides import apply_overrides
from configs.schema import Config, DataConfig, EvalConfig, FlowConfig, LossConfig, ModelConfig, ObsConfig, TrainConfig


def list_configs() -> list[str]:
    return sorted(CONFIGS)


def get_config(name: str, overrides: Iterable[str] = ()) -> Config:
    """The named config with `dotted.field=value` overrides applied."""
    if name not in CONFIGS:
        close = difflib.get_close_matches(name, CONFIGS, n=3, cutoff=0.4)
        hint = f" Did you mean {close}?" if close else ""
        raise ValueError(f"unknown config {name!r}.{hint} Known configs: {list_configs()}")
    return apply_overrides(CONFIGS[name], overrides)


__all__ = ["Config", "DataConfig", "EvalConfig", "FlowConfig", "LossConfig", "ModelConfig", "ObsConfig",
           "TrainConfig", "VARIANTS", "get_config", "list_configs", "make_variant", "apply_overrides"]
