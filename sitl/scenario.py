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
from tracking.feasibility import VehicleLimits, feasible_reference, vehicle_limits
from tracking.estimator import EstimatorSpec
from tracking.laws import (CONTROLLERS, RATE_RULES, check_odometry_rate, gains_for, rate_rule_boundaries,
                           validate_tables)
from tracking.reference import paper_eta_to_ned, reference_from_table
from vehicle.kinematics import nu_from_eta_dot
from vehicle.params import ConfigError, VehicleParams, load_vehicle, perturb

from sitl.environment import Current, CurrentSpec, Disturbance, DisturbanceSpec
from sitl.plant import Plant, ThrusterFault

BUILTIN = ("paper", "bluerov2")
_TOP_KEYS = {"name", "description", "duration_s", "seed", "vehicle", "controller_vehicle", "control_rate_hz",
             "plant_step_s", "thrust_scale", "initial", "reference", "boundaries", "current", "disturbance",
             "model_error", "controller", "sensors", "estimator", "thruster_faults", "pushes", "rate_rule"}


@dataclass(frozen=True)
class ModelError:
    max_fraction: float = 0.4
    keep_neutral: bool = True

    def validate(self):
        if not 0 <= self.max_fraction < 1:
            raise ValueError("max_fraction: must be in [0, 1)")


BETWEEN_SAMPLES = ("hold", "repeat", "predict")
LATENCY_CHECKS = ("refuse", "off")


@dataclass(frozen=True)
class SensorSpec:
    """Odometry imperfections. Applied by the in-process `rt-sitl run` (sitl.environment.SensorModel) and
    by `rt-sitl serve` over MAVLink (sitl.serve.SensorStreams: the same draws from the same stream in the
    same order; between_samples is the in-process controller's, over MAVLink rtd decides; in lockstep a
    stream rtd ticks on must come every step: `udp_unsupported`).

    White noise (standard deviations) and constant biases on position (NED, m), attitude (rad), body
    velocity (m/s) and body rates (rad/s); random drop-outs per odometry message; outage windows
    [[start_s, end_s], ...] with no odometry; latency_s between measuring and delivering a sample;
    odometry_rate_hz (0: one sample per control tick) and what the loop does at a control tick without a
    new sample: "hold" the last command (what rtd does: it ticks on each ODOMETRY), "repeat" the control
    step on the last sample, or "predict" it forward to the tick (tracking.predict). attitude_rate_hz > 0:
    attitude and rates come from an AHRS/INS stream of their own at that rate (same latency), the
    odometry stream (DVL) then carries position and velocity only, and the outages are the DVL's."""
    position_noise_m: float = 0.0
    attitude_noise_rad: float = 0.0
    velocity_noise_m_s: float = 0.0
    rate_noise_rad_s: float = 0.0
    dropout_probability: float = 0.0     # per odometry message
    position_bias_m: tuple[float, ...] = (0.0, 0.0, 0.0)
    attitude_bias_rad: tuple[float, ...] = (0.0, 0.0, 0.0)
    velocity_bias_m_s: tuple[float, ...] = (0.0, 0.0, 0.0)
    rate_bias_rad_s: tuple[float, ...] = (0.0, 0.0, 0.0)
    outages: tuple[tuple[float, ...], ...] = ()
    latency_s: float = 0.0
    odometry_rate_hz: float = 0.0
    attitude_rate_hz: float = 0.0        # 0: attitude and rates come with each odometry sample
    between_samples: str = "hold"
    latency_check: str = "refuse"        # "off": run beyond the latency limit (measurements of it)

    def validate(self):
        if self.latency_check not in LATENCY_CHECKS:
            raise ValueError(f"latency_check: expected one of {', '.join(LATENCY_CHECKS)}, got {self.latency_check!r}")
        if not 0 <= self.dropout_probability < 1:
            raise ValueError("dropout_probability: must be in [0, 1)")
        for k in ("position_noise_m", "attitude_noise_rad", "velocity_noise_m_s", "rate_noise_rad_s",
                  "latency_s", "odometry_rate_hz", "attitude_rate_hz"):
            if not getattr(self, k) >= 0:
                raise ValueError(f"{k}: must be >= 0")
        for k in ("position_bias_m", "attitude_bias_rad", "velocity_bias_m_s", "rate_bias_rad_s"):
            if len(getattr(self, k)) != 3:
                raise ValueError(f"{k}: needs 3 values")
        for i, w in enumerate(self.outages):
            if len(w) != 2 or not 0 <= w[0] < w[1]:
                raise ValueError(f"outages: window {i} must be [start_s, end_s] with 0 <= start_s < end_s")
        if self.between_samples not in BETWEEN_SAMPLES:
            raise ValueError(f"between_samples: expected one of {', '.join(BETWEEN_SAMPLES)}, "
                             f"got {self.between_samples!r}")

    @property
    def noise(self) -> np.ndarray:
        """The 12 standard deviations [eta; nu], in the order the MAVLink path draws them."""
        return np.array([self.position_noise_m] * 3 + [self.attitude_noise_rad] * 3
                        + [self.velocity_noise_m_s] * 3 + [self.rate_noise_rad_s] * 3)

    @property
    def bias(self) -> np.ndarray:
        return np.array(self.position_bias_m + self.attitude_bias_rad + self.velocity_bias_m_s
                        + self.rate_bias_rad_s, dtype=float)

    def udp_unsupported(self, lockstep: bool = True, step_rate_hz: float = 0.0) -> list:
        """The keys `rt-sitl serve` cannot apply over MAVLink at this pacing (step rate: the SITL's control
        rate). In lockstep rtd ticks on every message of the stream it ticks on (ODOMETRY; with
        attitude_rate_hz > 0 the ATTITUDE_QUATERNION of the split streams), one a step: a stream slower
        than the steps cannot tick it every control step, so that rate is refused (the way out:
        attitude_rate_hz >= the control rate, or the wall clock). Realtime pacing applies every key.
        between_samples is never refused: over MAVLink rtd decides what happens between samples."""
        if not lockstep:
            return []
        if self.attitude_rate_hz > 0:
            return ["attitude_rate_hz"] if self.attitude_rate_hz < step_rate_hz - 1e-9 else []
        return ["odometry_rate_hz"] if 0 < self.odometry_rate_hz < step_rate_hz - 1e-9 else []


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
    # [estimator]: the law runs on a model-based estimate of the odometry (tracking/estimator.py)
    estimator: EstimatorSpec = field(default_factory=EstimatorSpec)
    source: str = ""
    # the controller's vehicle file when it differs from the plant's on purpose (model mismatch);
    # None: the controller gets `vehicle` (nominal) and the plant its seeded perturbation
    controller_vehicle: VehicleParams | None = None
    thruster_faults: tuple = ()
    pushes: tuple = ()
    # what the controller's vehicle can fly (tracking.feasibility) and what the loader did to the reference
    limits: VehicleLimits | None = None
    reference_note: str = ""
    # rate_rule: what a control rate below the BLF law's minimum does ("refuse" | "widen"), and what the
    # loader did to [boundaries] under it (widened: from what to what)
    rate_rule: str = "refuse"
    rate_note: str = ""

    @property
    def controller_params(self) -> VehicleParams:
        return self.vehicle if self.controller_vehicle is None else self.controller_vehicle

    @property
    def dt(self) -> float:
        return 1.0 / self.control_rate_hz

    def reference(self):
        return reference_from_table(self.reference_table, "reference", self.limits)

    def with_overrides(self, seed: int | None = None, duration_s: float | None = None,
                       estimator: bool | None = None) -> "Scenario":
        """A copy with another seed, duration, or the [estimator] switched on/off (its other keys kept)."""
        import dataclasses
        kw = {}
        if estimator is not None:
            kw["estimator"] = dataclasses.replace(self.estimator, enabled=bool(estimator))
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
                     thrust_scale=self.thrust_scale, faults=tuple(f.fault for f in self.thruster_faults))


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


@dataclass(frozen=True)
class FaultSpec:
    """One `[[thruster_faults]]` entry: the plant's fault (sitl.plant.ThrusterFault) and when the
    controller's allocation learns of it (report_after_s after at_s, as an ESC status would tell rtd;
    a negative value: never). A dead or stuck thruster is then dropped from the allocation; a weakened one
    stays in it."""
    thruster: int
    at_s: float
    kind: str
    factor: float = 0.0
    report_after_s: float = 0.2

    def validate(self):
        self.fault.validate()

    @property
    def fault(self) -> ThrusterFault:
        return ThrusterFault(self.thruster, self.at_s, self.kind, self.factor)

    @property
    def reported_at(self) -> float | None:
        if self.report_after_s < 0 or self.kind == "weakens":
            return None
        return self.at_s + self.report_after_s


@dataclass(frozen=True)
class PushSpec:
    """One `[[pushes]]` entry: at at_s the body velocity jumps by delta_nu (6: u v w p q r), a push."""
    at_s: float
    delta_nu: tuple[float, ...]

    def validate(self):
        if not self.at_s >= 0:
            raise ValueError("at_s: must be >= 0")
        if len(self.delta_nu) != 6:
            raise ValueError("delta_nu: needs 6 values (u v w p q r)")


def _pushes(items) -> tuple:
    if not isinstance(items, list):
        raise ConfigError("pushes: expected an array of tables [[pushes]]")
    return tuple(sorted((dataclass_from_table(PushSpec, t, f"pushes[{i}]") for i, t in enumerate(items)),
                        key=lambda p: p.at_s))


def _thruster_faults(items, n_thr: int) -> tuple:
    if not isinstance(items, list):
        raise ConfigError("thruster_faults: expected an array of tables [[thruster_faults]]")
    out = []
    for i, t in enumerate(items):
        f = dataclass_from_table(FaultSpec, t, f"thruster_faults[{i}]")
        if f.thruster > n_thr:
            raise ConfigError(f"thruster_faults[{i}].thruster: {f.thruster} does not exist "
                              f"(the vehicle has {n_thr})")
        out.append(f)
    return tuple(out)


def _load_vehicle_key(name: str, key: str, source: str) -> VehicleParams:
    """A vehicle by name, or a file relative to the scenario file."""
    p = Path(name)
    if not p.is_absolute() and p.suffix == ".toml" and source and Path(source).exists():
        cand = Path(source).parent / p
        if cand.exists():
            name = str(cand)
    try:
        return load_vehicle(name)
    except ConfigError as e:
        raise ConfigError(f"{key}: {e}") from None


def scenario_from_dict(d: dict, source: str = "scenario") -> Scenario:
    SCENARIO_SETTINGS.check(d, ConfigError)   # every key declared, every value of its type (the table below)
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
    cv = d.get("controller_vehicle")
    if cv is not None and not isinstance(cv, str):
        raise ConfigError("controller_vehicle: expected a vehicle name or file")
    ctrl_vehicle = None if cv is None else _load_vehicle_key(cv, "controller_vehicle", source)
    # judged against what the controller's vehicle can fly: refused (default), re-timed or not judged
    # (reference.feasibility, docs/control-law.md#feasible-references); the paper's reference is not judged
    limits = vehicle_limits(vehicle if ctrl_vehicle is None else ctrl_vehicle)
    judged = feasible_reference(ref_table, limits, "reference", default="refuse")
    ref_table = judged.table
    ctrl = d.get("controller", {})
    if not isinstance(ctrl, dict):
        raise ConfigError("controller: expected a table")
    for k in ctrl:
        if k not in CONTROLLERS:
            raise ConfigError(f"controller.{k}: unknown key (known: {', '.join(CONTROLLERS)})")
    validate_tables(ctrl, "controller")
    faults = _thruster_faults(d.get("thruster_faults", []), vehicle.thrusters.count)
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
        estimator=dataclass_from_table(EstimatorSpec, d.get("estimator"), "estimator"),
        source=source,
        controller_vehicle=ctrl_vehicle,
        thruster_faults=faults,
        pushes=_pushes(d.get("pushes", [])),
        limits=limits,
        reference_note=judged.note("reference"),
    )
    if sc.controller_vehicle is not None and sc.controller_vehicle.thrusters.count != vehicle.thrusters.count:
        raise ConfigError("controller_vehicle: must have as many thrusters as `vehicle` "
                          f"({sc.controller_vehicle.thrusters.count} != {vehicle.thrusters.count})")
    if sc.plant_step_s > sc.dt + 1e-12:
        raise ConfigError("plant_step_s: must not exceed the control period 1/control_rate_hz")
    rule = d.get("rate_rule", "refuse")
    if rule not in RATE_RULES:
        raise ConfigError(f"rate_rule: expected one of {', '.join(RATE_RULES)}, got {rule!r}")
    # the BLF gains set the minimum control rate (tracking/rates.py); "widen": the final band that passes
    sc.rate_rule = rule
    sc.boundaries, sc.rate_note = rate_rule_boundaries(
        sc.boundaries, gains_for("blf", ctrl.get("blf"), "controller.blf"), sc.control_rate_hz, rule,
        "control_rate_hz", "rate_rule")
    if sc.estimator.enabled or sc.sensors.between_samples == "predict":
        # the law on the model's prediction between slow samples: the prediction error against the margin
        check_odometry_rate(sc.boundaries, sc.controller_params, sc.sensors.odometry_rate_hz,
                            sc.sensors.attitude_rate_hz, "sensors.odometry_rate_hz", "sensors.attitude_rate_hz")
    if sc.sensors.latency_check == "refuse":        # docs/control-law.md "Latency" (tracking/latency.py)
        from tracking.latency import check_latency
        check_latency(sc.sensors.latency_s, sc.boundaries, gains_for("blf", ctrl.get("blf"), "controller.blf"),
                      sc.controller_params.thrusters.time_constant_s, sc.estimator,
                      sc.estimator.enabled or sc.sensors.between_samples == "predict", "sensors.latency_s", sc.dt)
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


# ---- the settings table: every key of a scenario file, the reference in docs/vehicle.md --------------------
# One line per key: (dotted key, type, default, allowed, meaning); "x[]" is an array of tables [[x]].
# scenario_from_dict checks every key and the type of every value against it first (SCENARIO_SETTINGS.check);
# ranges and cross-key rules stay in the validators, held to `allowed` by tests/unit/test_settings_tables.py.
import math  # noqa: E402

from runtime.settings import REQUIRED, Computed, S, SettingsTable, rows_under  # noqa: E402
from tracking.settings import BOUNDARY_ROWS, ESTIMATOR_ROWS, GAIN_TABLES, REFERENCE_ROWS  # noqa: E402

SCENARIO_SETTINGS = SettingsTable("scenario", [
    S("name", "string", Computed("the file's stem"), "", "the scenario's name (summaries, plots)"),
    S("description", "string", "", "", "one line on what the scenario is"),
    S("duration_s", "number", 200.0, "> 0", "simulated time, s (`--duration` overrides)"),
    S("seed", "integer", 0, ">= 0", "seeds the model error, the current, the disturbance and the sensors (independent streams)"),
    S("vehicle", "string", "odin", "a built-in name or a file", "the plant's vehicle file (the nominal model; the plant gets its seeded perturbation, `[model_error]`)"),
    S("controller_vehicle", "string", Computed("`vehicle`"), "a name or a file relative to the scenario, as many thrusters as `vehicle`", "the controller's vehicle file when it differs from the plant's on purpose (model mismatch)"),
    S("control_rate_hz", "number", 100.0, "> 0, at least the BLF law's minimum", "control rate, Hz (the paper does not state one)"),
    S("rate_rule", "string", "refuse", RATE_RULES, "a `control_rate_hz` below the BLF law's minimum for the final band (docs/control-law.md, *Rates*): `refuse` it, naming the minimum rate and the band that would pass; `widen` the final band (`rho_inf1`, `rho_inf2`) to the narrowest with `h |lambda_f| <= 1` (no alternation of the held command), said on stderr (`rt-sitl run`): the funnels judged are then the widened ones. Refuse by default: a band is the guarantee asked for"),
    S("plant_step_s", "number", 0.005, "> 0, <= 1/control_rate_hz", "RK4 step of the plant, s"),
    S("thrust_scale", "number", 1.0, "> 0", "the plant's thrusters deliver this times the commanded thrust"),
    S("initial", "table", REQUIRED, "", "the initial state"),
    S("initial.frame", "string", "ned", ("paper", "ned"), "`paper`: given in the paper's frame (z up), mapped to NED by a rotation of pi about x (the rates too); `ned`"),
    S("initial.eta", "number[]", REQUIRED, "6 numbers", "initial pose (x, y, z, phi, theta, psi), m and rad"),
    S("initial.eta_dot", "number[]", Computed("zeros"), "6 numbers", "initial pose rates; the body velocity follows from them"),
    S("initial.nu", "number[]", Computed("from `eta_dot`"), "6 numbers", "initial body velocity (u, v, w, p, q, r) instead of `eta_dot`"),
    S("reference", "table", REQUIRED, "", "the reference the vehicle tracks"),
    *rows_under("reference", REFERENCE_ROWS),
    S("boundaries", "table", {}, "", "the prescribed boundaries (Table I defaults; docs/control-law.md)"),
    *rows_under("boundaries", BOUNDARY_ROWS),
    S("estimator", "table", {}, "", "the odometry estimate the law runs on (docs/control-law.md, \"Noisy and slow odometry\"); off by default"),
    *rows_under("estimator", ESTIMATOR_ROWS),
    S("current", "table", {}, "", "the ocean current: speed, angle of attack and sideslip each a Gauss-Markov process (Fossen 8.1.3)"),
    S("current.enabled", "boolean", True, "", "false: no current"),
    S("current.frame", "string", "body", ("body", "ned"), "the frame the current is fixed in: `body` (the paper's choice) or `ned` (Fossen's; the vehicle sees it rotate as it turns)"),
    S("current.mean_speed", "number", 0.504, "[min_speed, max_speed]", "mean speed, m/s"),
    S("current.std_speed", "number", 0.084, ">= 0", "stationary standard deviation of the speed, m/s"),
    S("current.time_constant_s", "number", 20.0, "> 0", "1/mu of the speed's Gauss-Markov process, s"),
    S("current.min_speed", "number", 0.0, "", "the speed process is clamped to [min_speed, max_speed], m/s"),
    S("current.max_speed", "number", 1.2, "", "upper clamp of the speed, m/s"),
    S("current.alpha_mean", "number", 0.0, "", "mean angle of attack of the current, rad"),
    S("current.alpha_std", "number", 0.05, ">= 0", "its standard deviation, rad"),
    S("current.beta_mean", "number", 0.0, "", "mean sideslip angle of the current, rad"),
    S("current.beta_std", "number", 0.05, ">= 0", "its standard deviation, rad"),
    S("current.angle_time_constant_s", "number", 30.0, "> 0", "1/mu of the two angle processes, s"),
    S("current.profile", "number[][]", [], "[[t_s, mean_speed], ...], times increasing, speeds in [min_speed, max_speed]", "time profile of the mean speed: piecewise linear, held beyond its ends (a step: two points a plant period apart); empty: the constant `mean_speed`"),
    S("disturbance", "table", {}, "", "tau_ed,i = rand_amplitude_i rand + sin_amplitude_i sin(omega_i t + phase_i), body frame, rows X Y Z K M N (defaults: the paper's tau_ed1, tau_ed2 of section IV)"),
    S("disturbance.enabled", "boolean", True, "", "false: no disturbance"),
    S("disturbance.sample_period_s", "number", 0.01, "> 0", "the random part is drawn anew every this many seconds"),
    S("disturbance.rand_amplitude", "number[]", [2.0, 2.0, 2.0, 0.0, 0.0, 2.0], "6 numbers", "amplitude of the uniform random part, N and N m"),
    S("disturbance.sin_amplitude", "number[]", [4.0, 8.0, 6.0, 0.0, 0.0, 8.0], "6 numbers", "amplitude of the sinusoid, N and N m"),
    S("disturbance.omega", "number[]", [0.3, 0.2, 0.1, 0.0, 0.0, 0.3], "6 numbers", "angular frequency of the sinusoid, rad/s"),
    S("disturbance.phase", "number[]", [0.0, 0.0, 0.0, 0.0, 0.0, math.pi / 2], "6 numbers", "phase of the sinusoid, rad (pi/2: the paper's cos for yaw)"),
    S("model_error", "table", {}, "", "the plant's vehicle against the controller's nominal one (`vehicle.params.perturb`, docs/vehicle.md)"),
    S("model_error.max_fraction", "number", 0.4, "[0, 1)", "mass, CG offset, inertia, added mass and both damping sets scaled by independent factors in [1 - f, 1 + f], drawn from the seed (paper: up to 40 %)"),
    S("model_error.keep_neutral", "boolean", True, "", "the buoyancy follows the mass: the perturbed vehicle stays trimmed neutral"),
    S("controller", "table", {}, "", "gain overrides of the laws (`rt-sitl run --controller` picks the law)"),
    *[r for law, text, rows in GAIN_TABLES
      for r in [S(f"controller.{law}", "table", {}, "", text), *rows_under(f"controller.{law}", rows)]],
    S("sensors", "table", {}, "", "odometry imperfections: `rt-sitl run` applies all, `rt-sitl serve` white noise and drop-outs only (it refuses the others)"),
    S("sensors.position_noise_m", "number", 0.0, ">= 0", "white noise (standard deviation) on the position (NED), m"),
    S("sensors.attitude_noise_rad", "number", 0.0, ">= 0", "white noise on the attitude, rad"),
    S("sensors.velocity_noise_m_s", "number", 0.0, ">= 0", "white noise on the body velocity, m/s"),
    S("sensors.rate_noise_rad_s", "number", 0.0, ">= 0", "white noise on the body rates, rad/s"),
    S("sensors.dropout_probability", "number", 0.0, "[0, 1)", "probability that an odometry message is dropped"),
    S("sensors.position_bias_m", "number[]", [0.0, 0.0, 0.0], "3 numbers", "constant bias on the position, m"),
    S("sensors.attitude_bias_rad", "number[]", [0.0, 0.0, 0.0], "3 numbers", "constant bias on the attitude, rad"),
    S("sensors.velocity_bias_m_s", "number[]", [0.0, 0.0, 0.0], "3 numbers", "constant bias on the body velocity, m/s"),
    S("sensors.rate_bias_rad_s", "number[]", [0.0, 0.0, 0.0], "3 numbers", "constant bias on the body rates, rad/s"),
    S("sensors.outages", "number[][]", [], "[[start_s, end_s], ...], 0 <= start_s < end_s", "windows without odometry"),
    S("sensors.latency_s", "number", 0.0, ">= 0", "time between measuring and delivering a sample, s"),
    S("sensors.latency_check", "string", "refuse", LATENCY_CHECKS, "`refuse`: a `latency_s` above what the BLF gains, boundaries and the estimator's declared uncertainty tolerate is a configuration error naming the limit (tracking/latency.py, docs/control-law.md \"Latency\"); `off`: run anyway (measurements beyond the limit)"),
    S("sensors.odometry_rate_hz", "number", 0.0, ">= 0; with `[estimator]` or `predict`: at least the minimum for the band", "odometry rate, Hz; 0 = one sample per control tick. With the law on a prediction between samples (`[estimator]` on, or `between_samples = \"predict\"`) a rate below the minimum for the final band's margin is refused (docs/control-law.md, *Rates*)"),
    S("sensors.attitude_rate_hz", "number", 0.0, ">= 0", "attitude and body rates from an AHRS/INS stream of their own at this rate, Hz (same latency; `outages` and `odometry_rate_hz` are then the DVL's: position and velocity); 0 = with each odometry sample. Checked against the yaw margin like `odometry_rate_hz`"),
    S("sensors.between_samples", "string", "hold", BETWEEN_SAMPLES, "at a control tick without a new sample: `hold` the last command (what rtd does: it ticks on each ODOMETRY), `repeat` the control step on the last sample, or `predict` it forward to the tick (tracking.predict)"),
    S("thruster_faults[]", "table", [], "", "`[[thruster_faults]]`: thruster faults of the plant, each reported to the controller's allocation later (as an ESC status would tell rtd)"),
    S("thruster_faults[].thruster", "integer", REQUIRED, ">= 1, a thruster of the vehicle", "the thruster, 1-based (T1..Tn of the vehicle file)"),
    S("thruster_faults[].at_s", "number", REQUIRED, ">= 0", "the fault starts at the first plant period that begins at or after this, s"),
    S("thruster_faults[].kind", "string", REQUIRED, ("dies", "sticks", "weakens"), "`dies`: no thrust from then on (it decays through the lag); `sticks`: holds the force of at_s whatever it is commanded; `weakens`: delivers `factor` times the thrust of its command"),
    S("thruster_faults[].factor", "number", 0.0, "weakens: in [0, 1)", "the weakened thruster's gain (`weakens` only)"),
    S("thruster_faults[].report_after_s", "number", 0.2, "negative: never", "the allocation learns of a dead or stuck thruster this long after at_s and drops it (a weakened one stays in it), s"),
    S("pushes[]", "table", [], "", "`[[pushes]]`: velocity jumps of the plant"),
    S("pushes[].at_s", "number", REQUIRED, ">= 0", "when the body velocity jumps, s"),
    S("pushes[].delta_nu", "number[]", REQUIRED, "6 numbers", "the jump (u v w p q r), body frame"),
], sections={"boundaries": Boundaries, "estimator": EstimatorSpec, "current": CurrentSpec, "disturbance": DisturbanceSpec,
    "model_error": ModelError, "sensors": SensorSpec, "pushes[]": PushSpec, "thruster_faults[]": FaultSpec}, doc="docs/vehicle.md")


if __name__ == "__main__":       # python -m sitl.scenario --doc: the settings table of docs/vehicle.md
    import sys
    from runtime.settings import doc_main
    sys.exit(doc_main(SCENARIO_SETTINGS, sys.argv[1:], "sitl.scenario"))
