"""Scenarios as data: a TOML file holds initial state, reference, current, disturbances, model error,
seed, duration, funnel and gain overrides. `paper` is built in."""
from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from tracking.tables import dataclass_from_table
from tracking.controller import Boundaries
from tracking.laws import CONTROLLERS, validate_tables
from tracking.reference import paper_eta_to_ned, reference_from_table
from vehicle.kinematics import nu_from_eta_dot
from vehicle.params import ConfigError, VehicleParams, load_vehicle, perturb

from sitl.environment import Current, CurrentSpec, Disturbance, DisturbanceSpec
from sitl.plant import Plant

BUILTIN = ("paper", "bluerov2")
_TOP_KEYS = {"name", "description", "duration_s", "seed", "vehicle", "control_rate_hz", "plant_step_s",
             "thrust_scale", "initial", "reference", "boundaries", "current", "disturbance",
             "model_error", "controller", "sensors"}


@dataclass(frozen=True)
class ModelError:
    max_fraction: float = 0.4
    keep_neutral: bool = True

    def validate(self):
        if not 0 <= self.max_fraction < 1:
            raise ValueError("max_fraction: must be in [0, 1)")


@dataclass(frozen=True)
class SensorSpec:
    """Odometry imperfections for `rt-sitl serve` (ignored by the in-process run)."""
    position_noise_m: float = 0.0
    attitude_noise_rad: float = 0.0
    velocity_noise_m_s: float = 0.0
    rate_noise_rad_s: float = 0.0
    dropout_probability: float = 0.0     # per odometry message

    def validate(self):
        if not 0 <= self.dropout_probability < 1:
            raise ValueError("dropout_probability: must be in [0, 1)")


@dataclass
class Scenario:
    name: str
    description: str
    duration_s: float
    seed: int
    vehicle: VehicleParams
    control_rate_hz: float
    plant_step_s: float
    thrust_scale: float
    eta0: np.ndarray
    nu0: np.ndarray
    reference_table: dict
    boundaries: Boundaries
    current: CurrentSpec
    disturbance: DisturbanceSpec
    model_error: ModelError
    controller_tables: dict = field(default_factory=dict)
    sensors: SensorSpec = field(default_factory=SensorSpec)
    source: str = ""

    @property
    def dt(self) -> float:
        return 1.0 / self.control_rate_hz

    def reference(self):
        return reference_from_table(self.reference_table, "reference")

    def with_overrides(self, seed: int | None = None, duration_s: float | None = None) -> "Scenario":
        import dataclasses
        kw = {}
        if seed is not None:
            kw["seed"] = int(seed)
        if duration_s is not None:
            if not duration_s > 0:
                raise ConfigError("duration: must be > 0")
            kw["duration_s"] = float(duration_s)
        return dataclasses.replace(self, **kw)

    def streams(self):
        """Independent seeded generators: model error, current, disturbance, sensors."""
        ss = np.random.SeedSequence(self.seed)
        return [np.random.default_rng(s) for s in ss.spawn(4)]

    def true_vehicle(self) -> VehicleParams:
        rng = self.streams()[0]
        return perturb(self.vehicle, rng, self.model_error.max_fraction, self.model_error.keep_neutral)

    def make_plant(self) -> Plant:
        _, rc, rd, _ = self.streams()
        return Plant(self.true_vehicle(), self.eta0, self.nu0, Current(self.current, rc),
                     Disturbance(self.disturbance, rd), step_s=self.plant_step_s,
                     thrust_scale=self.thrust_scale)


def _num(d, key, where, default=None, positive=True):
    if key not in d:
        if default is None:
            raise ConfigError(f"{where}{key}: missing")
        return default
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"{where}{key}: expected a number, got {v!r}")
    if positive and not v > 0:
        raise ConfigError(f"{where}{key}: must be > 0")
    return float(v)


def _vec6(d, key, where):
    if key not in d:
        raise ConfigError(f"{where}.{key}: missing")
    v = d[key]
    if not isinstance(v, list) or len(v) != 6 or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
        raise ConfigError(f"{where}.{key}: expected 6 numbers")
    return np.array(v, dtype=float)


def scenario_from_dict(d: dict, source: str = "scenario") -> Scenario:
    unknown = set(d) - _TOP_KEYS
    if unknown:
        raise ConfigError(f"{sorted(unknown)[0]}: unknown key (known: {', '.join(sorted(_TOP_KEYS))})")
    vehicle = load_vehicle(d.get("vehicle", "odin"))
    ini = d.get("initial")
    if not isinstance(ini, dict):
        raise ConfigError("initial: missing table")
    frame = ini.get("frame", "ned")
    if frame not in ("paper", "ned"):
        raise ConfigError("initial.frame: must be 'paper' or 'ned'")
    unknown = set(ini) - {"frame", "eta", "eta_dot", "nu"}
    if unknown:
        raise ConfigError(f"initial.{sorted(unknown)[0]}: unknown key")
    eta0 = _vec6(ini, "eta", "initial")
    if frame == "paper":
        eta0 = paper_eta_to_ned(eta0)
    if "nu" in ini:
        nu0 = _vec6(ini, "nu", "initial")
    else:
        etad = _vec6(ini, "eta_dot", "initial") if "eta_dot" in ini else np.zeros(6)
        if frame == "paper":
            etad = paper_eta_to_ned(etad)
        nu0 = nu_from_eta_dot(eta0, etad)
    ref_table = d.get("reference")
    reference_from_table(ref_table, "reference")   # validate now
    ctrl = d.get("controller", {})
    if not isinstance(ctrl, dict):
        raise ConfigError("controller: expected a table")
    for k in ctrl:
        if k not in CONTROLLERS:
            raise ConfigError(f"controller.{k}: unknown key (known: {', '.join(CONTROLLERS)})")
    validate_tables(ctrl, "controller")
    seed = d.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError("seed: expected an integer >= 0")
    sc = Scenario(
        name=str(d.get("name", Path(source).stem)),
        description=str(d.get("description", "")),
        duration_s=_num(d, "duration_s", "", 200.0),
        seed=seed,
        vehicle=vehicle,
        control_rate_hz=_num(d, "control_rate_hz", "", 100.0),
        plant_step_s=_num(d, "plant_step_s", "", 0.005),
        thrust_scale=_num(d, "thrust_scale", "", 1.0),
        eta0=eta0, nu0=nu0,
        reference_table=ref_table,
        boundaries=dataclass_from_table(Boundaries, d.get("boundaries"), "boundaries"),
        current=dataclass_from_table(CurrentSpec, d.get("current"), "current"),
        disturbance=dataclass_from_table(DisturbanceSpec, d.get("disturbance"), "disturbance"),
        model_error=dataclass_from_table(ModelError, d.get("model_error"), "model_error"),
        controller_tables=ctrl,
        sensors=dataclass_from_table(SensorSpec, d.get("sensors"), "sensors"),
        source=source,
    )
    if sc.plant_step_s > sc.dt + 1e-12:
        raise ConfigError("plant_step_s: must not exceed the control period 1/control_rate_hz")
    return sc


def load_scenario(name_or_path: str) -> Scenario:
    if name_or_path in BUILTIN:
        text = resources.files("sitl").joinpath(f"scenarios/{name_or_path}.toml").read_text()
        source = f"{name_or_path} (built in)"
    else:
        p = Path(name_or_path)
        try:
            text = p.read_text()
        except OSError as e:
            raise ConfigError(f"scenario {p}: {e.strerror or e}") from None
        source = str(p)
    try:
        d = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"scenario {source}: not valid TOML: {e}") from None
    return scenario_from_dict(d, source)
