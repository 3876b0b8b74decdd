"""Each setting's type, range, length and choices, declared once beside its dataclass field.

The core dataclasses declare their fields with :func:`setting`; :func:`check` validates a raw
config mapping against a dataclass before it is built, so every bad value is rejected at start
with the key, the value and what is valid. Cross-field rules (``u_min < u_max``) stay in the
dataclasses' ``__post_init__``.

Why not OmegaConf's structured configs alone: they check types, not ranges or finiteness (NaN
is a valid float), they exit through Hydra with code 1 and a message that does not say what is
valid, and they would need every YAML node to drop its ``_target_``. This module is the small
part they lack; the types still come from the dataclasses' annotations.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from typing import Any


class SettingError(ValueError):
    """A value that does not satisfy its declared setting."""


def setting(
    default: Any = dataclasses.MISSING,
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    choices: tuple[Any, ...] | None = None,
    length: int | None = None,
    cache_key: bool = True,
) -> Any:
    """A dataclass field with its valid range (applied to every element of a tuple); with
    ``cache_key=False`` it is left out of the artifact cache's keys (how, not what)."""
    meta = {"ge": ge, "gt": gt, "le": le, "lt": lt, "choices": choices, "length": length}
    meta = {k: v for k, v in meta.items() if v is not None}
    if isinstance(default, (list, dict, set)):
        raise TypeError("use a tuple default")
    return dataclasses.field(default=default, metadata={"check": meta, "cache_key": cache_key})


def _range_text(m: dict[str, Any]) -> str:
    ops = {"ge": ">=", "gt": ">", "le": "<=", "lt": "<"}
    return " and ".join(f"{ops[k]} {m[k]:g}" for k in ops if k in m)


def _describe(tp: Any, m: dict[str, Any], plural: bool = False) -> str:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        return f"{_describe(inner[0], m)} or null"
    if "choices" in m:
        return f"{'each ' if plural else ''}one of {list(m['choices'])}"
    if origin is tuple:
        n = m.get("length", len(args) if args and args[-1] is not Ellipsis else None)
        count = f"{n} " if n else ""
        elem = {k: v for k, v in m.items() if k != "length"}
        return f"a list of {count}{_describe(args[0], elem, plural=True)}"
    rng = _range_text(m)
    one = {bool: "true or false", int: "an integer", float: "a finite number", str: "a string"}
    many = {bool: "booleans", int: "integers", float: "finite numbers", str: "strings"}
    name = (many if plural else one).get(tp, str(tp))
    return f"{name}{' ' + rng if rng else ''}"


def describe(cls: type, name: str) -> str:
    """What a valid value of setting ``name`` of ``cls`` is, as :func:`check` says it when a
    value is not (e.g. ``an integer >= 1``, ``one of ['loky', 'ray']``); the configuration
    reference (``scripts/config_reference.py``) prints the same words."""
    field = next(f for f in dataclasses.fields(cls) if f.name == name)
    return _describe(typing.get_type_hints(cls)[name], dict(field.metadata.get("check", {})))


def _coerce(tp: Any, v: Any, m: dict[str, Any]) -> Any:
    """``v`` as type ``tp`` within ``m``; raises SettingError (the caller adds the key)."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if v is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(inner[0], v, m)
    if origin is tuple:
        if not isinstance(v, (list, tuple)):
            raise SettingError
        n = m.get("length", len(args) if args and args[-1] is not Ellipsis else None)
        if n is not None and len(v) != n:
            raise SettingError
        elem = {k: x for k, x in m.items() if k != "length"}
        return tuple(
            _coerce(args[min(i, len(args) - 1)] if args[-1] is not Ellipsis else args[0], x, elem)
            for i, x in enumerate(v)
        )
    if tp is bool:
        if not isinstance(v, bool):
            raise SettingError
        return v
    if tp is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise SettingError
    elif tp is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise SettingError
        v = float(v)
    elif tp is str and not isinstance(v, str):
        raise SettingError
    if "choices" in m and v not in m["choices"]:
        raise SettingError
    for k, ok in (
        ("ge", lambda a, b: a >= b),
        ("gt", lambda a, b: a > b),
        ("le", lambda a, b: a <= b),
        ("lt", lambda a, b: a < b),
    ):
        if k in m and not ok(v, m[k]):
            raise SettingError
    return v


def check(cls: type, values: dict[str, Any], prefix: str) -> dict[str, Any]:
    """The settings of ``values`` validated and typed for ``cls``; unknown keys are errors."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise SettingError(f"{prefix}.{unknown[0]} is not a setting; valid: {sorted(fields)}")
    out = {}
    for name, v in values.items():
        m = dict(fields[name].metadata.get("check", {}))
        try:
            out[name] = _coerce(hints[name], v, m)
        except SettingError:
            raise SettingError(
                f"{prefix}.{name}={v!r} is invalid: it must be {_describe(hints[name], m)}"
            ) from None
    return out


def validate(obj: Any, prefix: str) -> None:
    """Check a dataclass instance's own fields (call from ``__post_init__``) and store the
    typed values (lists become tuples), so Python users get the checks that config users do."""
    vals = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj) if f.init}
    for k, v in check(type(obj), vals, prefix).items():
        object.__setattr__(obj, k, v)
