"""Configs to and from plain dicts (JSON), for checkpoints and exported policies."""
from __future__ import annotations

import dataclasses
import typing

from configs.schema import Config


def config_to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


# Fields whose default changed when they were added: the value a config written before them had in effect.
PREDATING = {"train.flat_update": False}  # runs before it updated leaf by leaf (and saved that optimizer state)


def _build(cls, data: dict, path: str):
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"config dict at {path or 'top level'}: unknown fields {unknown} for {cls.__name__}")
    kwargs = {}
    for name, value in data.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            value = _build(hint, value, f"{path}{name}.")
        elif typing.get_origin(hint) is tuple:
            value = tuple(value)
        kwargs[name] = value
    for name in names - set(data):
        if f"{path}{name}" in PREDATING:
            kwargs[name] = PREDATING[f"{path}{name}"]
    return cls(**kwargs)


def config_from_dict(data: dict) -> Config:
    """Inverse of config_to_dict; missing fields take their defaults (PREDATING's value for those listed
    there), unknown fields are an error."""
    return _build(Config, data, "")


def with_defaults(data: dict) -> dict:
    """A saved config dict with every field it lacks (written before the field existed) as config_from_dict
    fills it in."""
    return config_to_dict(config_from_dict(data))


def diff_fields(a: dict, b: dict, prefix: str = "") -> list[str]:
    """Dotted paths whose values differ between two config dicts, as 'path: a != b'."""
    out = []
    for key in sorted(set(a) | set(b)):
        va, vb = a.get(key), b.get(key)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += diff_fields(va, vb, f"{prefix}{key}.")
        elif va != vb and not (isinstance(va, (list, tuple)) and isinstance(vb, (list, tuple)) and list(va) == list(vb)):
            out.append(f"{prefix}{key}: {va!r} != {vb!r}")
    return out
