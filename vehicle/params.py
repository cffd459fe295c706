"""Vehicle parameter sets: loaded from a TOML vehicle file, validated, optionally perturbed.

The same file is the daemon's nominal model and the SITL's true model (before the scenario's
seeded model error is applied to the SITL's copy).
"""
from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np


class ConfigError(ValueError):
    """A configuration, vehicle or scenario file is invalid; the message names the key."""


#: vehicle files shipped in vehicle/data, selectable by name wherever a vehicle file path is accepted
BUILTIN_VEHICLES = {"odin": "odin.toml", "bluerov2_heavy": "bluerov2_heavy.toml",
                    "bluerov2_heavy_t200": "bluerov2_heavy_t200.toml"}

PWM_LAWS = ("signed_square", "table")


@dataclass(frozen=True)
class PwmCurve:
    """A thruster's PWM -> thrust curve, the vehicle file's optional `[thrusters.pwm]` table (all thrusters
    of the vehicle share it). The functions are in `allocation.thrust_map` (pwm_to_thrust, thrust_to_pwm).

    signed_square: f = F_fwd out|out| above neutral, out = (pwm - neutral) / (range_hi - neutral); below,
                   F_rev and (pwm - neutral) / (neutral - range_lo).
    table:         piecewise linear through (table_pwm_us, table_thrust_n)."""
    neutral_us: float = 1500.0
    deadband_lo_us: float = 1475.0
    deadband_hi_us: float = 1525.0
    range_lo_us: float = 1100.0
    range_hi_us: float = 1900.0
    law: str = "signed_square"
    max_forward_n: float = 51.48
    max_reverse_n: float = 51.48
    table_pwm_us: tuple = ()
    table_thrust_n: tuple = ()


@dataclass(frozen=True)
class ThrusterSet:
    positions: np.ndarray          # (n, 3) m, body FRD
    directions: np.ndarray         # (n, 3) unit vectors
    max_forward_n: float
    max_reverse_n: float
    time_constant_s: float
    dead_band_n: float
    pwm: PwmCurve | None = None    # [thrusters.pwm]: the PWM curve (RC-override / servo outputs)

    @property
    def count(self) -> int:
        return int(self.positions.shape[0])

    @property
    def lower(self) -> np.ndarray:
        return np.full(self.count, -self.max_reverse_n)

    @property
    def upper(self) -> np.ndarray:
        return np.full(self.count, self.max_forward_n)


@dataclass(frozen=True)
class VehicleParams:
    name: str
    provenance: str
    mass: float
    buoyancy: float
    gravity: float
    r_g: np.ndarray
    r_b: np.ndarray
    inertia_cg: np.ndarray         # principal moments about the CG
    added_linear: np.ndarray       # -X_udot, -Y_vdot, -Z_wdot
    added_angular: np.ndarray      # -K_pdot, -M_qdot, -N_rdot
    damping_linear: np.ndarray     # 6
    damping_quadratic: np.ndarray  # 6
    thrusters: ThrusterSet = field(repr=False)

    @property
    def weight(self) -> float:
        return self.mass * self.gravity

    def replace(self, **kw) -> "VehicleParams":
        return dataclasses.replace(self, **kw)


def _get(d: dict, key: str, where: str):
    if key not in d:
        raise ConfigError(f"{where}.{key}: missing")
    return d[key]


def _vec(d: dict, key: str, where: str, n: int, positive: bool = False) -> np.ndarray:
    v = _get(d, key, where)
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}.{key}: expected {n} numbers, got {v!r}") from None
    if a.shape != (n,):
        raise ConfigError(f"{where}.{key}: expected {n} numbers, got {v!r}")
    if not np.all(np.isfinite(a)):
        raise ConfigError(f"{where}.{key}: values must be finite")
    if positive and np.any(a < 0):
        raise ConfigError(f"{where}.{key}: values must be >= 0")
    return a


def _num(d: dict, key: str, where: str, positive: bool = True) -> float:
    v = _get(d, key, where)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"{where}.{key}: expected a number, got {v!r}")
    if positive and not v > 0:
        raise ConfigError(f"{where}.{key}: must be > 0, got {v!r}")
    return float(v)


def _pair(d: dict, key: str, where: str, default) -> tuple[float, float]:
    v = d.get(key, default)
    if (not isinstance(v, (list, tuple)) or len(v) != 2
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
        raise ConfigError(f"{where}.{key}: expected [low, high] in microseconds, got {v!r}")
    lo, hi = float(v[0]), float(v[1])
    if not (0 < lo <= hi):
        raise ConfigError(f"{where}.{key}: expected 0 < low <= high, got {v!r}")
    return lo, hi


def pwm_curve_to_table(c: PwmCurve) -> dict:
    """The `[thrusters.pwm]` table of `c` (the inverse of `pwm_curve_from_dict`)."""
    d = {"neutral_us": c.neutral_us, "deadband_us": [c.deadband_lo_us, c.deadband_hi_us],
         "range_us": [c.range_lo_us, c.range_hi_us], "law": c.law}
    if c.law == "signed_square":
        d["max_forward_n"], d["max_reverse_n"] = c.max_forward_n, c.max_reverse_n
    else:
        d["points"] = [[float(a), float(b)] for a, b in zip(c.table_pwm_us, c.table_thrust_n)]
    return d


def pwm_curve_from_dict(d: dict, where: str) -> PwmCurve:
    """Validate a `[thrusters.pwm]` table (errors name the key)."""
    if not isinstance(d, dict):
        raise ConfigError(f"{where}: expected a table")
    known = {"neutral_us", "deadband_us", "range_us", "law", "max_thrust_n", "max_forward_n", "max_reverse_n",
             "points"}
    unknown = set(d) - known
    if unknown:
        raise ConfigError(f"{where}.{sorted(unknown)[0]}: unknown key (known: {', '.join(sorted(known))})")
    neutral = _num(d, "neutral_us", where) if "neutral_us" in d else 1500.0
    db = _pair(d, "deadband_us", where, [1475, 1525])
    rng = _pair(d, "range_us", where, [1100, 1900])
    if not (rng[0] < db[0] <= neutral <= db[1] < rng[1]):
        raise ConfigError(f"{where}: expected range_us[0] < deadband_us[0] <= neutral_us <= deadband_us[1] "
                          f"< range_us[1], got range {rng}, dead band {db}, neutral {neutral:g}")
    law = d.get("law", "signed_square")
    if law not in PWM_LAWS:
        raise ConfigError(f"{where}.law: expected one of {', '.join(PWM_LAWS)}, got {law!r}")
    kw = dict(neutral_us=neutral, deadband_lo_us=db[0], deadband_hi_us=db[1], range_lo_us=rng[0],
              range_hi_us=rng[1], law=law)
    if law == "signed_square":
        if "points" in d:
            raise ConfigError(f"{where}.points: only with law = \"table\"")
        if "max_thrust_n" in d:
            if "max_forward_n" in d or "max_reverse_n" in d:
                raise ConfigError(f"{where}.max_thrust_n: give either max_thrust_n or max_forward_n/max_reverse_n")
            kw["max_forward_n"] = kw["max_reverse_n"] = _num(d, "max_thrust_n", where)
        else:
            kw["max_forward_n"] = _num(d, "max_forward_n", where)
            kw["max_reverse_n"] = _num(d, "max_reverse_n", where)
        return PwmCurve(**kw)
    for k in ("max_thrust_n", "max_forward_n", "max_reverse_n"):
        if k in d:
            raise ConfigError(f"{where}.{k}: not used with law = \"table\" (the points give the limits)")
    pts = _get(d, "points", where)
    try:
        a = np.asarray(pts, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}.points: expected a list of [pwm_us, thrust_n]") from None
    if a.ndim != 2 or a.shape[1] != 2 or a.shape[0] < 4 or not np.all(np.isfinite(a)):
        raise ConfigError(f"{where}.points: expected at least 4 finite [pwm_us, thrust_n] pairs")
    pw, th = a[:, 0], a[:, 1]
    if np.any(np.diff(pw) <= 0):
        raise ConfigError(f"{where}.points: PWM must increase strictly")
    if pw[0] > rng[0] or pw[-1] < rng[1]:
        raise ConfigError(f"{where}.points: must cover range_us {rng[0]:g}-{rng[1]:g}")
    fwd, rev = pw > db[1], pw < db[0]
    if not (np.all(th[fwd] > 0) and np.all(th[rev] < 0)):
        raise ConfigError(f"{where}.points: thrust must be < 0 below and > 0 above the dead band")
    if np.any(np.diff(th[fwd]) <= 0) or np.any(np.diff(th[rev]) <= 0):
        raise ConfigError(f"{where}.points: thrust must increase strictly with PWM outside the dead band")
    kw.update(table_pwm_us=tuple(pw.tolist()), table_thrust_n=tuple(th.tolist()))
    return PwmCurve(**kw)


def vehicle_from_dict(d: dict, source: str = "vehicle") -> VehicleParams:
    rb = _get(d, "rigid_body", source)
    am = _get(d, "added_mass", source)
    dm = _get(d, "damping", source)
    th = _get(d, "thrusters", source)
    w_rb, w_am, w_dm, w_th = (f"{source}:{k}" for k in ("rigid_body", "added_mass", "damping", "thrusters"))
    pos = np.asarray(_get(th, "positions_m", w_th), dtype=float)
    dirs = np.asarray(_get(th, "directions", w_th), dtype=float)
    if pos.ndim != 2 or pos.shape[1] != 3 or pos.shape[0] < 1:
        raise ConfigError(f"{w_th}.positions_m: expected a list of [x, y, z]")
    if dirs.shape != pos.shape:
        raise ConfigError(f"{w_th}.directions: expected {pos.shape[0]} unit vectors like positions_m")
    norms = np.linalg.norm(dirs, axis=1)
    if np.any(np.abs(norms - 1.0) > 1e-6):
        raise ConfigError(f"{w_th}.directions: every direction must be a unit vector")
    thrusters = ThrusterSet(
        positions=pos, directions=dirs,
        max_forward_n=_num(th, "max_forward_n", w_th),
        max_reverse_n=_num(th, "max_reverse_n", w_th),
        time_constant_s=_num(th, "time_constant_s", w_th),
        dead_band_n=_num(th, "dead_band_n", w_th, positive=False),
        pwm=pwm_curve_from_dict(th["pwm"], f"{w_th}.pwm") if "pwm" in th else None,
    )
    if thrusters.pwm is not None:
        c = thrusters.pwm
        if c.law == "table":
            f_fwd = float(np.interp(c.range_hi_us, c.table_pwm_us, c.table_thrust_n))
            f_rev = -float(np.interp(c.range_lo_us, c.table_pwm_us, c.table_thrust_n))
        else:
            f_fwd, f_rev = c.max_forward_n, c.max_reverse_n
        # the allocator's limits must be thrust the curve can give
        if thrusters.max_forward_n > f_fwd * (1 + 1e-9):
            raise ConfigError(f"{w_th}.max_forward_n: {thrusters.max_forward_n:g} N is more than the pwm curve "
                              f"gives at {c.range_hi_us:g} us ({f_fwd:g} N)")
        if thrusters.max_reverse_n > f_rev * (1 + 1e-9):
            raise ConfigError(f"{w_th}.max_reverse_n: {thrusters.max_reverse_n:g} N is more than the pwm curve "
                              f"gives at {c.range_lo_us:g} us ({f_rev:g} N)")
    return VehicleParams(
        name=str(d.get("name", "vehicle")),
        provenance=str(d.get("provenance", "")),
        mass=_num(rb, "mass_kg", w_rb),
        buoyancy=_num(rb, "buoyancy_n", w_rb),
        gravity=_num(rb, "gravity_m_s2", w_rb),
        r_g=_vec(rb, "r_g_m", w_rb, 3),
        r_b=_vec(rb, "r_b_m", w_rb, 3),
        inertia_cg=_vec(rb, "inertia_cg_kg_m2", w_rb, 3, positive=True),
        added_linear=_vec(am, "linear_kg", w_am, 3, positive=True),
        added_angular=_vec(am, "angular_kg_m2", w_am, 3, positive=True),
        damping_linear=_vec(dm, "linear", w_dm, 6, positive=True),
        damping_quadratic=_vec(dm, "quadratic", w_dm, 6, positive=True),
        thrusters=thrusters,
    )


def load_vehicle(path: str | Path | None = None) -> VehicleParams:
    """Load a vehicle file; None gives the built-in ODIN-class set, a name of `BUILTIN_VEHICLES`
    ('odin', 'bluerov2_heavy') the shipped file of that name."""
    if path is None or str(path) in BUILTIN_VEHICLES:
        source = BUILTIN_VEHICLES["odin" if path is None else str(path)]
        text = resources.files("vehicle").joinpath(f"data/{source}").read_text()
    else:
        p = Path(path)
        try:
            text = p.read_text()
        except OSError as e:
            raise ConfigError(f"vehicle file {p}: {e.strerror}") from None
        source = p.name
    try:
        d = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source}: not valid TOML: {e}") from None
    return vehicle_from_dict(d, source)


def perturb(p: VehicleParams, rng: np.random.Generator, max_fraction: float,
            keep_neutral: bool = True) -> VehicleParams:
    """Model error: scale every inertial and hydrodynamic parameter by a factor in [1-f, 1+f].

    Mass, inertia, CG height, added mass and damping are scaled independently. With keep_neutral the
    buoyancy follows the mass (a ballasted vehicle is trimmed neutral, as the paper assumes).
    """
    f = float(max_fraction)

    def scale(x):
        return np.asarray(x) * (1.0 + rng.uniform(-f, f, size=np.shape(x)))

    mass = float(scale(p.mass))
    return p.replace(
        mass=mass,
        buoyancy=mass * p.gravity if keep_neutral else p.buoyancy,
        r_g=scale(p.r_g),
        inertia_cg=scale(p.inertia_cg),
        added_linear=scale(p.added_linear),
        added_angular=scale(p.added_angular),
        damping_linear=scale(p.damping_linear),
        damping_quadratic=scale(p.damping_quadratic),
    )
