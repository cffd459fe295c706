"""Thrust <-> command maps, pure functions.

Normalised command (the HIL_ACTUATOR_CONTROLS / DroneCAN path): signed square (thrust ~ propeller
speed^2). u in [-1, 1]; f = F_fwd u|u| for u >= 0, f = F_rev u|u| for u < 0 (asymmetric limits).

PWM (the RC-override / servo path, e.g. ArduSub's RCIN passthrough): a thruster curve `PwmCurve`
(neutral, dead band, range, law) from the vehicle file's `[thrusters.pwm]` table:

* `signed_square`: out = (pwm - neutral) / (range_hi - neutral) above neutral, (pwm - neutral) /
  (neutral - range_lo) below; f = F_fwd out|out| or F_rev out|out|. With neutral 1500, range 1100-1900
  and F = 51.48 N this is ArduSub's SITL thruster (libraries/SITL/SIM_Submarine.cpp:
  thrust = 51.48 N * out * |out|, out = (pwm - 1500) / 400).
* `table`: piecewise-linear through published (pwm, thrust) points, e.g. a T200 bollard curve.

Both: PWM inside the dead band (inclusive) gives 0, PWM <= 0 (no pulse) gives 0, PWM beyond the range
saturates at its end. `thrust_to_pwm` is the inverse outside the dead band; a demanded thrust smaller
than the curve gives just outside the dead band maps to neutral (the thruster cannot make it).
"""
from __future__ import annotations

import numpy as np

from vehicle.params import PwmCurve


def thrust_to_command(f: np.ndarray, max_forward: float, max_reverse: float) -> np.ndarray:
    f = np.asarray(f, dtype=float)
    scale = np.where(f >= 0.0, max_forward, max_reverse)
    u = np.copysign(np.sqrt(np.minimum(np.abs(f) / scale, 1.0)), f)   # inf -> +-1
    u[np.isnan(u)] = 0.0
    return u


def command_to_thrust(u: np.ndarray, max_forward: float, max_reverse: float) -> np.ndarray:
    u = np.asarray(u, dtype=float)
    u = np.clip(np.where(np.isfinite(u), u, 0.0), -1.0, 1.0)
    scale = np.where(u >= 0.0, max_forward, max_reverse)
    return scale * u * np.abs(u)


# ---- PWM thruster curves (vehicle.params.PwmCurve, the vehicle file's [thrusters.pwm]) -------------------

def curve_limits(curve: PwmCurve) -> tuple[float, float]:
    """(forward, reverse) thrust magnitude at the range ends."""
    return float(pwm_to_thrust(curve.range_hi_us, curve)), float(-pwm_to_thrust(curve.range_lo_us, curve))


def _raw_thrust(pwm: np.ndarray, c: PwmCurve) -> np.ndarray:
    """The law on PWM clipped to the range (no dead band)."""
    p = np.clip(pwm, c.range_lo_us, c.range_hi_us)
    if c.law == "table":
        return np.interp(p, np.asarray(c.table_pwm_us, float), np.asarray(c.table_thrust_n, float))
    up = (p - c.neutral_us) / (c.range_hi_us - c.neutral_us)
    dn = (p - c.neutral_us) / (c.neutral_us - c.range_lo_us)
    return np.where(p >= c.neutral_us, c.max_forward_n * up * np.abs(up), c.max_reverse_n * dn * np.abs(dn))


def pwm_to_thrust(pwm, curve: PwmCurve) -> np.ndarray:
    """Thrust (N) per PWM pulse width (us): 0 in the dead band (inclusive), 0 for no pulse (<= 0 or not
    finite), saturated at the range ends."""
    p = np.asarray(pwm, dtype=float)
    ok = np.isfinite(p) & (p > 0.0)
    p0 = np.where(ok, p, curve.neutral_us)
    f = _raw_thrust(p0, curve)
    dead = (p0 >= curve.deadband_lo_us) & (p0 <= curve.deadband_hi_us)
    return np.where(ok & ~dead, f, 0.0)


def _table_branch(curve: PwmCurve, forward: bool) -> tuple[np.ndarray, np.ndarray]:
    """(|thrust|, pwm) of the table's branch outside the dead band, from the dead-band edge outwards
    (|thrust| strictly increasing: the vehicle-file check)."""
    tp = np.asarray(curve.table_pwm_us, float)
    lo, hi = curve.range_lo_us, curve.range_hi_us
    if forward:
        inner = tp[(tp > curve.deadband_hi_us) & (tp < hi)]
        pw = np.concatenate(([curve.deadband_hi_us], inner, [hi]))
    else:
        inner = tp[(tp < curve.deadband_lo_us) & (tp > lo)][::-1]
        pw = np.concatenate(([curve.deadband_lo_us], inner, [lo]))
    return np.abs(_raw_thrust(pw, curve)), pw


def thrust_to_pwm(thrust, curve: PwmCurve) -> np.ndarray:
    """PWM (us, float) that gives `thrust` (N) on `curve`: the inverse of `pwm_to_thrust` outside the dead
    band; 0 N -> neutral; a thrust below what the dead-band edge gives -> neutral; beyond the curve's
    limit -> the range end; not finite -> neutral."""
    f = np.asarray(thrust, dtype=float)
    scalar = f.ndim == 0
    f = np.atleast_1d(f)
    out = np.full(f.shape, float(curve.neutral_us))
    fin = np.isfinite(f)
    for forward in (True, False):
        sel = fin & ((f > 0.0) if forward else (f < 0.0))
        if not np.any(sel):
            continue
        mag = np.abs(f[sel])
        edge = curve.deadband_hi_us if forward else curve.deadband_lo_us
        f_edge = abs(float(_raw_thrust(np.array([edge]), curve)[0]))
        if curve.law == "table":
            fw, pw = _table_branch(curve, forward)
            pwm = np.interp(mag, fw, pw)          # beyond the last point: the range end
        else:
            fmax = curve.max_forward_n if forward else curve.max_reverse_n
            span = (curve.range_hi_us - curve.neutral_us) if forward else (curve.neutral_us - curve.range_lo_us)
            o = np.sqrt(np.minimum(mag / fmax, 1.0))
            pwm = curve.neutral_us + (o if forward else -o) * span
        pwm = np.where(mag <= f_edge, curve.neutral_us, pwm)
        out[sel] = pwm
    return out[0] if scalar else out
