"""Small helpers to build frozen dataclasses from TOML tables with errors that name the key."""
from __future__ import annotations

import dataclasses
import typing

from vehicle.params import ConfigError


def dataclass_from_table(cls, table: dict | None, where: str):
    """Fill dataclass `cls` from `table`; unknown keys and wrong types raise ConfigError naming the key."""
    table = {} if table is None else table
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: expected a table")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = typing.get_type_hints(cls)
    kw = {}
    for key, val in table.items():
        if key not in fields:
            raise ConfigError(f"{where}.{key}: unknown key (known: {', '.join(sorted(fields))})")
        kw[key] = _coerce(val, hints[key], f"{where}.{key}")
    try:
        obj = cls(**kw)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where}: {e}") from None
    check = getattr(obj, "validate", None)
    if check is not None:
        try:
            check()
        except ValueError as e:
            raise ConfigError(f"{where}.{e}") from None
    return obj


def _coerce(val, hint, where):
    origin = typing.get_origin(hint)
    if hint is float:
        if isinstance(val, bool) or not isinstance(val, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {val!r}")
        return float(val)
    if hint is int:
        if isinstance(val, bool) or not isinstance(val, int):
            raise ConfigError(f"{where}: expected an integer, got {val!r}")
        return val
    if hint is bool:
        if not isinstance(val, bool):
            raise ConfigError(f"{where}: expected true or false, got {val!r}")
        return val
    if hint is str:
        if not isinstance(val, str):
            raise ConfigError(f"{where}: expected a string, got {val!r}")
        return val
    if origin in (tuple, list):
        if not isinstance(val, list):
            raise ConfigError(f"{where}: expected a list, got {val!r}")
        args = typing.get_args(hint)
        inner = args[0] if args else float
        out = [_coerce(v, inner, where) for v in val]
        return tuple(out) if origin is tuple else out
    return val
