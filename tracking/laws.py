"""Controller factory: one place that maps a name (`blf`, `a`, `b`) and its config table to an object.

The BLF law has two implementations of the same equations: `impl="float"` (default, tracking/blf_float.py:
the whole tick in plain floats) and `impl="reference"` (tracking/blf.py: the readable numpy formulation
the tests hold the float one to)."""
from __future__ import annotations

from vehicle.dynamics import FastModel
from vehicle.params import ConfigError, VehicleParams

from .tables import dataclass_from_table
from .controller import Boundaries

CONTROLLERS = ("blf", "a", "b")
BLF_IMPLS = ("float", "reference")


def gains_for(kind: str, table: dict | None, where: str):
    """The gains dataclass of a law, filled from its table (ConfigError names the key)."""
    if kind == "blf":
        from .blf import BlfGains as G
    elif kind == "a":
        from .comparison_a import ComparisonAGains as G
    elif kind == "b":
        from .comparison_b import ComparisonBGains as G
    else:
        raise ConfigError(f"{where}: unknown controller {kind!r} (known: {', '.join(CONTROLLERS)})")
    return dataclass_from_table(G, table, where)


def validate_tables(tables: dict, where: str = "controller") -> None:
    for kind, table in tables.items():
        gains_for(kind, table, f"{where}.{kind}")


def make_controller(kind: str, params: VehicleParams, reference, boundaries: Boundaries,
                    tables: dict | None = None, where: str = "controller", period: float = 0.01,
                    impl: str = "float"):
    """tables: {"blf": {...}, "a": {...}, "b": {...}} gain overrides (TOML tables); period: the
    nominal control period in seconds; impl: the BLF implementation, one of BLF_IMPLS."""
    tables = tables or {}
    model = FastModel(params)
    if kind in CONTROLLERS:
        gains = gains_for(kind, tables.get(kind), f"{where}.{kind}")
    if kind == "blf":
        if impl == "float":
            from .blf_float import BlfFloatController
            return BlfFloatController(model, reference, boundaries, gains, period=period)
        if impl == "reference":
            from .blf import BlfController
            return BlfController(model, reference, boundaries, gains, period=period)
        raise ValueError(f"impl: expected one of {', '.join(BLF_IMPLS)}, got {impl!r}")
    if kind == "a":
        from .comparison_a import ComparisonA
        return ComparisonA(model, reference, boundaries, gains, period=period)
    if kind == "b":
        from .comparison_b import ComparisonB
        return ComparisonB(model, reference, boundaries, gains, period=period)
    raise ConfigError(f"{where}.type: expected one of {', '.join(CONTROLLERS)}, got {kind!r}")
