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


@dataclass(frozen=True)
class ThrusterSet:
    positions: np.ndarray          # (n, 3) m, body FRD
    directions: np.ndarray         # (n, 3) unit vectors
    max_forward_n: float
    max_reverse_n: float
    time_constant_s: float
    dead_band_n: float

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
    )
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
    """Load a vehicle file; None or 'odin' gives the built-in ODIN-class set."""
    if path is None or str(path) == "odin":
        text = resources.files("vehicle").joinpath("data/odin.toml").read_text()
        source = "odin.toml"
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
