"""The one typed converter: decoded YAML / JSON in, annotated dataclasses out.

Both the run config (`pointuv.config`) and the metrics file (`eval.schema`) are dataclass
trees; `build(cls, mapping, where, error)` checks a mapping against such a tree from the
type annotations alone, so neither file hand-writes a validation:

    * dataclass fields: unknown keys and missing required keys are errors naming the key path
      and the valid keys; a partial nested section overrides that field's own default
      (e.g. the coarse stage's learned-range `DiffusionConfig`), not its class's defaults;
    * `Literal["a", "b"]`: the value must be one of the listed choices (the error lists them);
    * `list[T]`, `dict[str, T]`, `X | None` (null only where `None` is allowed), `Any`;
    * `bool`, `int` (a bool is not an int), `float` (an int is accepted and converted), `str`.

Errors are raised as the caller's error type (`ConfigError`, `SchemaError`), each starting
with `where`, the dotted path of the offending value.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any, Literal

_SCALARS = {bool: "true/false", int: "an integer", float: "a number", str: "a string"}


def build(cls: type, data: Any, where: str, error: type[Exception] = ValueError) -> Any:
    """Dataclass `cls` from mapping `data`, every field converted to its annotated type.

    Raises:
        error: a value that does not match its annotation (message starts with its key path).
        TypeError: an annotation this converter does not support (a bug in the schema).
    """
    if not isinstance(data, dict):
        raise error(f"{where}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(map(str, set(data) - set(fields)))  # YAML keys may be any scalar
    if unknown:
        raise error(f"{where}: unknown key(s) {', '.join(map(repr, unknown))}; valid keys: {', '.join(sorted(fields))}")
    missing = [
        n
        for n, f in fields.items()
        if n not in data and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    ]
    if missing:
        raise error(f"{where}: missing key(s) {', '.join(map(repr, missing))}")
    kwargs = {}
    for k, v in data.items():
        f = fields[k]
        if dataclasses.is_dataclass(hints[k]) and isinstance(v, dict) and f.default_factory is not dataclasses.MISSING:
            v = merge(dataclasses.asdict(f.default_factory()), v)
        kwargs[k] = convert(hints[k], v, f"{where}.{k}", error)
    return cls(**kwargs)


def convert(tp: Any, value: Any, where: str, error: type[Exception] = ValueError) -> Any:
    """`value` checked against (and, for nested dataclasses and floats, converted to) type `tp`."""
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if dataclasses.is_dataclass(tp):
        return build(tp, value, where, error)
    if origin is Literal:
        choices = typing.get_args(tp)
        if value not in choices:
            raise error(f"{where}: expected one of {', '.join(map(repr, choices))}, got {value!r}")
        return value
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None:
            if type(None) in args:
                return None
            raise error(f"{where}: must not be null")
        inner = [a for a in args if a is not type(None)]
        if len(inner) != 1:
            raise TypeError(f"type {tp!r} at {where}: only `X | None` unions are supported")
        return convert(inner[0], value, where, error)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise error(f"{where}: expected a list, got {value!r}")
        (item,) = typing.get_args(tp)[:1] or (Any,)
        return [convert(item, v, f"{where}[{i}]", error) for i, v in enumerate(value)]
    if origin is dict or tp is dict:
        if not isinstance(value, dict):
            raise error(f"{where}: expected a mapping, got {value!r}")
        _, item = typing.get_args(tp) or (str, Any)
        return {str(k): convert(item, v, f"{where}.{k}", error) for k, v in value.items()}
    if tp in _SCALARS:
        ok = (
            isinstance(value, bool)
            if tp is bool
            else (not isinstance(value, bool) and isinstance(value, (int, float) if tp is float else tp))
        )
        if not ok:
            raise error(f"{where}: expected {_SCALARS[tp]}, got {value!r}")
        return float(value) if tp is float else value
    raise TypeError(f"type {tp!r} at {where} is not supported")


def merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """Recursive dict merge; `override` wins."""
    out = dict(base)
    for k, v in override.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge(out[k], v)
        else:
            out[k] = v
    return out
