"""Controller factory: one place that maps a name (`blf`, `a`, `b`) and its config table to an object.

The BLF law has two implementations of the same equations: `impl="float"` (default, tracking/blf_float.py:
the whole tick in plain floats) and `impl="reference"` (tracking/blf.py: the readable numpy formulation
the tests hold the float one to)."""
from __future__ import annotations

import dataclasses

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


RATE_RULES = ("refuse", "widen")      # loop.rate_rule (rtd) / rate_rule (scenario): a loop too slow for the band


def _band_text(boundaries, r1, r2) -> str:
    """What the band that passes is, channel by channel ("" when the configured one passes)."""
    parts = []
    if r1 is None:
        parts.append("no rho_inf1 passes: lower controller.blf.beta_1")
    elif r1 != boundaries.rho_inf1:
        parts.append(f"rho_inf1 >= {r1:.3f} m (at eps_1b = {boundaries.eps_1b:g})")
    if r2 is None:
        parts.append("no rho_inf2 passes: lower controller.blf.beta_2")
    elif r2 != boundaries.rho_inf2:
        parts.append(f"rho_inf2 >= {r2:.3f} rad")
    return ", ".join(parts)


def check_rate(boundaries: Boundaries, gains, period: float, rate_key: str = "rate_hz",
               rule_key: str = "rate_rule") -> None:
    """Refuse a control period too long for the BLF law's gains and boundaries (tracking/rates.py),
    naming the rate key, the minimum rate and the final band that would pass at the configured rate."""
    from .rates import H_SMOOTH, band_for_rate, minimum_rate_hz
    f_min = minimum_rate_hz(boundaries, gains)
    f = 1.0 / period
    if f < f_min - 1e-9:
        r1, r2 = band_for_rate(boundaries, gains, f)
        w1, w2 = band_for_rate(boundaries, gains, f, H_SMOOTH)
        widen = (f"{rule_key} = \"widen\" runs on {_band_text(boundaries, w1, w2)} (h |lambda_f| <= 1: "
                 f"no alternation)" if rule_key and w1 is not None and w2 is not None else "")
        raise ConfigError(f"{rate_key}: {f:g} Hz is below the minimum {f_min:.1f} Hz the BLF law "
                          f"needs with these gains and boundaries (sampled-data check, docs/control-law.md "
                          f"'Rates'; rho_inf1, eps_1b, rho_inf2 and beta set it); at {f:g} Hz the final band "
                          f"that passes: {_band_text(boundaries, r1, r2)}" + (f"; {widen}" if widen else ""))


def rate_rule_boundaries(boundaries: Boundaries, gains, rate_hz: float, rule: str,
                         rate_key: str = "rate_hz", rule_key: str = "rate_rule") -> tuple[Boundaries, str]:
    """(boundaries, note) under the rate rule: "refuse" keeps the boundaries (check_rate refuses a slow
    loop); "widen", when rate_hz is below the minimum, widens each channel's final band to the narrowest
    with h |lambda_f| <= H_SMOOTH = 1 at rate_hz (tracking.rates.band_for_rate: the held loop's fastest
    pole does not alternate) and says so in the note (empty when nothing changed). ConfigError
    naming rule_key when no band passes (a beta too fast for the rate) or the widened band exceeds the
    initial one (rho_01 / rho_02)."""
    if rule not in RATE_RULES:
        raise ConfigError(f"{rule_key}: expected one of {', '.join(RATE_RULES)}, got {rule!r}")
    if rule == "refuse":
        return boundaries, ""
    from .rates import H_SMOOTH, band_for_rate, minimum_rate_hz
    f_min = minimum_rate_hz(boundaries, gains)
    if rate_hz >= f_min - 1e-9:
        return boundaries, ""
    r1, r2 = band_for_rate(boundaries, gains, rate_hz, H_SMOOTH)
    if r1 is None or r2 is None:
        raise ConfigError(f"{rule_key}: \"widen\" cannot reach {rate_key} = {rate_hz:g} Hz: "
                          f"{_band_text(boundaries, r1, r2)}")
    if r1 > boundaries.rho_01 or r2 > boundaries.rho_02:
        raise ConfigError(f"{rule_key}: \"widen\" at {rate_key} = {rate_hz:g} Hz needs "
                          f"{_band_text(boundaries, r1, r2)}, wider than the initial band "
                          f"(rho_01 = {boundaries.rho_01:g} m, rho_02 = {boundaries.rho_02:g} rad)")
    widened = dataclasses.replace(boundaries, rho_inf1=r1, rho_inf2=r2)
    note = (f"{rule_key} = widen: {rate_key} = {rate_hz:g} Hz is below the {f_min:.1f} Hz the configured band "
            f"needs; final band widened (h |lambda_f| <= 1) to rho_inf1 = {r1:.3f} m (was "
            f"{boundaries.rho_inf1:g}), rho_inf2 = {r2:.3f} rad (was {boundaries.rho_inf2:g}): the guarantee "
            f"is the widened band")
    return widened, note


def check_odometry_rate(boundaries: Boundaries, params: VehicleParams, position_rate_hz: float,
                        attitude_rate_hz: float = 0.0, rate_key: str = "odometry_rate_hz",
                        attitude_key: str = "attitude_rate_hz", model_error: float | None = None) -> None:
    """Refuse odometry too slow for the law on the estimator's prediction between samples
    (tracking.rates.minimum_odometry_rates_hz, docs/control-law.md 'Rates'): position_rate_hz the rate of
    the position/velocity samples (0: unknown, not checked), attitude_rate_hz that of the attitude (0: with
    the position samples). The accelerations are the vehicle's largest (tracking.feasibility at margin 0)."""
    if not position_rate_hz > 0:
        return
    from .feasibility import vehicle_limits
    from .rates import MODEL_ERROR, band_margins, minimum_odometry_rates_hz
    lim = vehicle_limits(params, margin=0.0)
    accel = max(lim.surge_accel_m_s2, lim.sway_accel_m_s2, lim.heave_accel_m_s2)
    delta = MODEL_ERROR if model_error is None else model_error
    f_p, f_a = minimum_odometry_rates_hz(boundaries, accel, lim.yaw_accel_rad_s2, delta)
    m1, m2 = band_margins(boundaries)
    why = (f"prediction error a_u T^2/2 over one sample interval within the band's margin, a_u = "
           f"{delta:g} x the vehicle's largest acceleration; docs/control-law.md 'Rates'")
    if position_rate_hz < f_p - 1e-9:
        raise ConfigError(f"{rate_key}: {position_rate_hz:g} Hz is below the minimum {f_p:.2f} Hz for the "
                          f"translational margin {m1 * 1000:.0f} mm of this band ({why}); a faster position "
                          f"fix or a wider band (rho_inf1)")
    f_att = attitude_rate_hz if attitude_rate_hz > 0 else position_rate_hz
    if f_att < f_a - 1e-9:
        key = attitude_key if attitude_rate_hz > 0 else f"{rate_key} (attitude with the position samples)"
        raise ConfigError(f"{key}: {f_att:g} Hz is below the minimum {f_a:.2f} Hz for the yaw margin "
                          f"{m2:g} rad ({why}); attitude from a faster stream ({attitude_key}) or a wider "
                          f"rho_inf2")


def make_controller(kind: str, params: VehicleParams, reference, boundaries: Boundaries,
                    tables: dict | None = None, where: str = "controller", period: float = 0.01,
                    impl: str = "float", rate_key: str = "rate_hz", rule_key: str = "rate_rule"):
    """tables: {"blf": {...}, "a": {...}, "b": {...}} gain overrides (TOML tables); period: the
    nominal control period in seconds (checked against the BLF law's minimum rate, ConfigError naming
    rate_key, with the band that would pass and rule_key to widen it by); impl: the BLF implementation,
    one of BLF_IMPLS."""
    tables = tables or {}
    model = FastModel(params)
    if kind in CONTROLLERS:
        gains = gains_for(kind, tables.get(kind), f"{where}.{kind}")
    if kind == "blf":
        check_rate(boundaries, gains, period, rate_key, rule_key)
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
