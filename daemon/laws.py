"""Controller factory: one place that maps a name (`blf`, `a`, `b`) and its config table to an object."""
from __future__ import annotations

from vehicle.dynamics import FastModel
from vehicle.params import ConfigError, VehicleParams

from .config_util import dataclass_from_table
from .controller import Boundaries

CONTROLLERS = ("blf", "a", "b")


def make_controller(kind: str, params: VehicleParams, reference, boundaries: Boundaries,
                    tables: dict | None = None, where: str = "controller", period: float = 0.01):
    """tables: {"blf": {...}, "a": {...}, "b": {...}} gain overrides (TOML tables); period: the
    nominal control period in seconds."""
    tables = tables or {}
    model = FastModel(params)
    if kind == "blf":
        from .blf import BlfController, BlfGains
        gains = dataclass_from_table(BlfGains, tables.get("blf"), f"{where}.blf")
        return BlfController(model, reference, boundaries, gains, period=period)
    if kind == "a":
        from .comparison_a import ComparisonA, ComparisonAGains
        gains = dataclass_from_table(ComparisonAGains, tables.get("a"), f"{where}.a")
        return ComparisonA(model, reference, boundaries, gains, period=period)
    if kind == "b":
        from .comparison_b import ComparisonB, ComparisonBGains
        gains = dataclass_from_table(ComparisonBGains, tables.get("b"), f"{where}.b")
        return ComparisonB(model, reference, boundaries, gains, period=period)
    raise ConfigError(f"{where}.type: expected one of {', '.join(CONTROLLERS)}, got {kind!r}")
