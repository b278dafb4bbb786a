"""Dotted overrides of frozen configs: `model.num_prototypes=4`, `eval.shots=1,2`."""
from __future__ import annotations

import dataclasses
import difflib
import typing


def _parse(text: str, hint, path: str):
    origin = typing.get_origin(hint)
    if origin is typing.Literal:
        choices = typing.get_args(hint)
        if text not in choices:
            raise ValueError(f"override {path}={text!r}: expected one of {list(choices)}")
        return text
    if origin is tuple:
        (elem, _) = typing.get_args(hint)
        return tuple(_parse(t.strip(), elem, path) for t in text.split(",") if t.strip())
    try:
        if hint is bool:
            low = text.lower()
            if low not in ("true", "false", "1", "0"):
                raise ValueError
            return low in ("true", "1")
        if hint is int:
            return int(text)
        if hint is float:
            return float(text)
        if hint is str:
            return text
    except ValueError:
        pass
    name = getattr(hint, "__name__", str(hint))
    raise ValueError(f"override {path}={text!r}: expected a value of type {name}")


def _replace(obj, parts: list[str], text: str, path: str):
    names = [f.name for f in dataclasses.fields(obj)]
    head = parts[0]
    if head not in names:
        close = difflib.get_close_matches(head, names, n=3)
        hint = f"; did you mean {close}?" if close else f"; fields are {names}"
        raise ValueError(f"override {path}: {type(obj).__name__} has no field {head!r}{hint}")
    value = getattr(obj, head)
    if len(parts) > 1:
        if not dataclasses.is_dataclass(value):
            raise ValueError(f"override {path}: {head!r} is a {type(value).__name__}, not a config section")
        return dataclasses.replace(obj, **{head: _replace(value, parts[1:], text, path)})
    if dataclasses.is_dataclass(value):
        raise ValueError(f"override {path}: {head!r} is a config section; set one of its fields")
    hint = typing.get_type_hints(type(obj))[head]
    return dataclasses.replace(obj, **{head: _parse(text, hint, path)})


def apply_overrides(cfg, overrides: typing.Iterable[str]):
    """Return cfg with each `dotted.path=value` applied (type-checked against the field).

    The config's consistency checks run once, after all overrides, so overrides that only make
    sense together (`model.context=none model.prior=standard`) can be given in any order.
    """
    sections = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r}: expected the form dotted.field=value")
        path, text = (p.strip() for p in item.split("=", 1))
        parts = path.split(".")
        if parts[0] not in sections:
            _replace(cfg, parts, text, path)  # raises with suggestions
        if len(parts) == 1:
            if dataclasses.is_dataclass(sections[parts[0]]):
                raise ValueError(f"override {path}: {parts[0]!r} is a config section; set one of its fields")
            sections[parts[0]] = _parse(text, typing.get_type_hints(type(cfg))[parts[0]], path)
        else:
            sections[parts[0]] = _replace(sections[parts[0]], parts[1:], text, path)
    return dataclasses.replace(cfg, **sections)
