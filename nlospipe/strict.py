"""Strict loading of typed, frozen settings from TOML-like mappings.

A settings class is a frozen dataclass whose fields may carry metadata built by
:func:`field_spec`: a unit, a range, choices and a help text. :func:`load_dataclass`
turns a mapping into such a dataclass and rejects, naming the dotted key:

- keys that the dataclass does not have (typos are never silently ignored);
- missing required keys;
- values of the wrong type (bool is not accepted for a number);
- numbers outside the declared range, vectors of the wrong length.

:func:`check_fields` makes the same checks on an instance built in Python (a settings class calls
it from ``__post_init__``), so the Python API refuses what a settings file or the CLI refuses.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
import types
import typing
from typing import Any, Mapping

from nlospipe.errors import SettingsError


def field_spec(default=dataclasses.MISSING, *, unit: str = "", lo=None, hi=None, lo_open=False, hi_open=False,
               length: int | None = None, choices=None, doc: str = "", hint: str = ""):
    """A dataclass field with validation metadata.

    ``lo``/``hi`` bound numbers (or every element of a vector) inclusively unless
    ``lo_open``/``hi_open`` make that bound strict; ``length`` fixes a vector length;
    ``choices`` lists the allowed strings; ``hint`` is appended to an out-of-range message
    (e.g. ``0: auto``, or how to write a fraction).
    """
    meta = dict(unit=unit, lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open, length=length, choices=choices, doc=doc,
                hint=hint)
    if isinstance(default, (list, dict)):
        raise TypeError("use a tuple for vector defaults")
    return dataclasses.field(default=default, metadata=meta)


def _check_number(key: str, value: Any, meta: Mapping, integer: bool, built: bool = False) -> float | int:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise SettingsError(f"{key}: expected a number, got {value!r}")
    # a mapping's 3.0 loads as 3; a built instance keeps what it was given, so an int field needs an int
    if integer and (not isinstance(value, numbers.Integral) if built else not float(value).is_integer()):
        raise SettingsError(f"{key}: expected an integer, got {value!r}")
    if not math.isfinite(value):
        raise SettingsError(f"{key}: must be finite, got {value!r}")
    lo, hi = meta.get("lo"), meta.get("hi")
    unit = f" {meta['unit']}" if meta.get("unit") else ""
    hint = f"; {meta['hint']}" if meta.get("hint") else ""  # (must be >= 0; 0: auto)
    if lo is not None and (value <= lo if meta.get("lo_open") else value < lo):
        op = ">" if meta.get("lo_open") else ">="
        raise SettingsError(f"{key}: {value}{unit} is out of range (must be {op} {lo}{unit}{hint})")
    if hi is not None and (value >= hi if meta.get("hi_open") else value > hi):
        op = "<" if meta.get("hi_open") else "<="
        raise SettingsError(f"{key}: {value}{unit} is out of range (must be {op} {hi}{unit}{hint})")
    return int(value) if integer else float(value)


def _convert(key: str, value: Any, annotation, meta: Mapping, built: bool = False):
    """``value`` of a mapping converted to ``annotation`` (checked against ``meta``); ``built``: the value
    of an instance's field instead (:func:`check_fields`), where a nested dataclass is an instance."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        non_none = [a for a in args if a is not type(None)]
        if value is None:
            return None
        return _convert(key, value, non_none[0], meta, built)
    if dataclasses.is_dataclass(annotation):
        if built:
            if not isinstance(value, annotation):
                raise SettingsError(f"{key}: expected {annotation.__name__} settings, got {value!r}")
            return value  # it checked itself when it was built
        if not isinstance(value, Mapping):
            raise SettingsError(f"{key}: expected a table, got {value!r}")
        return load_dataclass(annotation, value, prefix=key)
    if annotation is bool:
        if not isinstance(value, bool):
            raise SettingsError(f"{key}: expected true or false, got {value!r}")
        return value
    if annotation in (int, float):
        return _check_number(key, value, meta, integer=annotation is int, built=built)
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
        return tuple(_convert(f"{key}[{i}]", v, element, meta, built) for i, v in enumerate(value))
    raise TypeError(f"unsupported settings annotation {annotation!r} for {key}")


@functools.cache
def _hints(cls) -> dict:
    return typing.get_type_hints(cls)


def check_fields(instance) -> None:
    """Check every field of the dataclass ``instance`` against its annotation and :func:`field_spec`
    metadata, as :func:`load_dataclass` checks a mapping: None only where the annotation allows it,
    no bool for a number, an integer for an int, finite numbers within their range, strings among
    their choices, vectors of their length; a nested settings field must hold an instance of its
    class (which checked itself). Raises :class:`SettingsError` whose message starts with the field
    name (``voxel_size_m: 5.0 m is out of range (must be <= 1.0 m)``). Call it first in a settings
    class's ``__post_init__``."""
    hints = _hints(type(instance))
    for f in dataclasses.fields(instance):
        _convert(f.name, getattr(instance, f.name), hints[f.name], f.metadata, built=True)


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
