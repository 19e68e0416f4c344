"""Strict loading of typed, frozen settings from TOML-like mappings.

A settings class is a frozen dataclass whose fields may carry metadata built by
:func:`field_spec`: a unit, a closed range and a help text. :func:`load_dataclass`
turns a mapping into such a dataclass and rejects, naming the dotted key:

- keys that the dataclass does not have (typos are never silently ignored);
- missing required keys;
- values of the wrong type (bool is not accepted for a number);
- numbers outside the declared range, vectors of the wrong length.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from typing import Any, Mapping

from nlospipe.errors import SettingsError


def field_spec(default=dataclasses.MISSING, *, unit: str = "", lo=None, hi=None, lo_open=False,
               length: int | None = None, choices=None, doc: str = ""):
    """A dataclass field with validation metadata.

    ``lo``/``hi`` bound numbers (or every element of a vector) inclusively unless
    ``lo_open`` makes the lower bound strict; ``length`` fixes a vector length;
    ``choices`` lists the allowed strings.
    """
    meta = dict(unit=unit, lo=lo, hi=hi, lo_open=lo_open, length=length, choices=choices, doc=doc)
    if isinstance(default, (list, dict)):
        raise TypeError("use a tuple for vector defaults")
    return dataclasses.field(default=default, metadata=meta)


def _check_number(key: str, value: Any, meta: Mapping, integer: bool) -> float | int:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SettingsError(f"{key}: expected a number, got {value!r}")
    if integer and not float(value).is_integer():
        raise SettingsError(f"{key}: expected an integer, got {value!r}")
    if not math.isfinite(value):
        raise SettingsError(f"{key}: must be finite, got {value!r}")
    lo, hi = meta.get("lo"), meta.get("hi")
    unit = f" {meta['unit']}" if meta.get("unit") else ""
    if lo is not None and (value <= lo if meta.get("lo_open") else value < lo):
        op = ">" if meta.get("lo_open") else ">="
        raise SettingsError(f"{key}: {value}{unit} is out of range (must be {op} {lo}{unit})")
    if hi is not None and value > hi:
        raise SettingsError(f"{key}: {value}{unit} is out of range (must be <= {hi}{unit})")
    return int(value) if integer else float(value)


def _convert(key: str, value: Any, annotation, meta: Mapping):
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        non_none = [a for a in args if a is not type(None)]
        if value is None:
            return None
        return _convert(key, value, non_none[0], meta)
    if dataclasses.is_dataclass(annotation):
        if not isinstance(value, Mapping):
            raise SettingsError(f"{key}: expected a table, got {value!r}")
        return load_dataclass(annotation, value, prefix=key)
    if annotation is bool:
        if not isinstance(value, bool):
            raise SettingsError(f"{key}: expected true or false, got {value!r}")
        return value
    if annotation in (int, float):
        return _check_number(key, value, meta, integer=annotation is int)
    if annotation is str:
        if not isinstance(value, str):
            raise SettingsError(f"{key}: expected a string, got {value!r}")
        choices = meta.get("choices")
        if choices and value not in choices:
            raise SettingsError(f"{key}: {value!r} is not one of {', '.join(map(repr, choices))}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise SettingsError(f"{key}: expected a list, got {value!r}")
        length = meta.get("length")
        if length is not None and len(value) != length:
            raise SettingsError(f"{key}: expected {length} values, got {len(value)}")
        element = args[0]
        return tuple(_convert(f"{key}[{i}]", v, element, meta) for i, v in enumerate(value))
    raise TypeError(f"unsupported settings annotation {annotation!r} for {key}")


def load_dataclass(cls, mapping: Mapping[str, Any], prefix: str = ""):
    """Build the frozen dataclass ``cls`` from ``mapping``, strictly (see module docstring)."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    dotted = (lambda k: f"{prefix}.{k}") if prefix else (lambda k: k)
    unknown = sorted(set(mapping) - set(fields))
    if unknown:
        known = ", ".join(sorted(fields))
        raise SettingsError(f"unknown key {dotted(unknown[0])!r} (known keys here: {known})")
    values = {}
    for name, f in fields.items():
        if name in mapping:
            values[name] = _convert(dotted(name), mapping[name], hints[name], f.metadata)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise SettingsError(f"missing required key {dotted(name)!r}")
    try:
        return cls(**values)
    except SettingsError:
        raise
    except ValueError as exc:
        raise SettingsError(f"{prefix or cls.__name__}: {exc}") from exc


def to_plain(obj) -> Any:
    """A dataclass tree as plain dicts, lists and numbers (for JSON attributes and TOML)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    return obj


def read_toml(path, what: str) -> dict:
    """Parse the TOML file ``path``; a missing file or invalid TOML is a :class:`SettingsError`
    that names ``what`` (e.g. "rig file") and the path."""
    from pathlib import Path

    import tomllib

    path = Path(path)
    if not path.is_file():
        raise SettingsError(f"{what} {str(path)!r} does not exist")
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise SettingsError(f"{what} {str(path)!r} is not valid TOML: {exc}") from exc


def load_toml_dataclass(cls, path, what: str, mapping: Mapping[str, Any] | None = None):
    """:func:`load_dataclass` of a TOML file; errors name ``what``, the path and the dotted key."""
    mapping = read_toml(path, what) if mapping is None else mapping
    try:
        return load_dataclass(cls, mapping)
    except SettingsError as exc:
        raise SettingsError(f"{what} {str(path)!r}: {exc}") from exc
