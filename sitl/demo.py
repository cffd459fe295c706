"""`rt-sitl demo --out DIR`: `rt-sitl serve` and `rtd` as two OS processes over UDP on 127.0.0.1.

    rt-sitl demo --out DIR [--scenario paper|PATH] [--seed N] [--duration S] [--controller blf|a|b]
                 [--realtime] [--gcs-port P] [--output mavlink|can|both] [--autopilot none|ardusub]
                 [--no-plot]

1. starts ``rt-sitl serve --url udpin:127.0.0.1:0 --ready`` (the SITL binds a free port and says which),
2. writes DIR/rtd.toml from the scenario (vehicle, reference, boundaries, gains, control rate; lockstep
   clock, auto-arm, per-tick log) and starts ``rtd --config DIR/rtd.toml`` against that port, with a GCS
   link on ``udpin:127.0.0.1:<gcs-port or free>`` (``rtctl status`` can watch the run there),
3. waits for the SITL to finish the scenario, stops rtd with SIGTERM (it sends neutral thrust first),
4. merges the daemon's per-tick log with the SITL's true state (the summary is judged on the *true*
   state, so sensor noise cannot flatter it) into DIR/log.npz (the `tracking.record` schema) and writes
   DIR/summary.json with `analysis.summary.summarize` (the in-process keys + demo keys), and the figures.

Also in DIR: truth.npz (SITL record), daemon-log.npz (rtd's own log), daemon-log.tlog (rtd's MAVLink traffic,
both links, pymavlink's .tlog format: mavlogdump.py, MAVExplorer, ``rtctl plot``), rtd-stats.json (rtd's
end-of-run statistics, `rtd --stats`), rtd.log and sitl.log (events).

``--output can`` (or ``both``): the SITL takes the thruster commands as DroneCAN RawCommand from emulated
ESCs behind an slcan adapter emulation on 127.0.0.1 (``rt-sitl serve --commands can``), rtd gets
``output = "can"`` and a ``[can]`` table pointing at it; odometry, telemetry and the GCS link stay MAVLink.
Every CAN frame rtd sent is kept in DIR/can-frames.npz (`sitl.can_commands.load_capture`).

``--autopilot ardusub`` (use ``--scenario bluerov2``: a vehicle with a [thrusters.pwm] curve): the SITL
emulates ArduSub in front of the plant (``rt-sitl serve --autopilot ardusub --passthrough``: SERVO1..8 =
RCIN9..16 as a field team sets them, EKF origin after ``ARDUSUB_ORIGIN_DELAY_S``, armed by "the pilot" at
once), and rtd gets the ArduPilot odometry source and the RC-override output:
``[odometry] source = "ardupilot"``, ``output = "rc_override"``, ``[rc_override] channels = [9, ..., 16]``,
``system_id = 255``. Both run on the wall clock (the autopilot is real time; rtd's ArduPilot source needs
``loop.clock = "wall"``). An rtd without those keys exits at once; the demo then fails and says so. The
reference time starts at the first live (non-neutral) RC override the SITL applied. ``--rtd-vehicle odin``
gives rtd a wrong model on purpose (the plant keeps the scenario's vehicle). ``--intruder-sysid N`` (N not
the GCS sysid 255) adds a third MAVLink peer that sends RC_CHANNELS_OVERRIDE full ahead (1900 us on channels
9-16) at ``INTRUDER_RATE_HZ`` from system N through the whole run: the emulated ArduSub must refuse every one
(summary: ``intruder_overrides_sent``, ``overrides_refused_wrong_sysid``, ``refused_sysids``).
"""
from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
import time
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np

from runtime.events import parse_kv_line
from runtime.procs import ChildProcess, child_env
from tracking.record import columns, load_log
from tracking.estimator import EstimatorSpec
from vehicle.params import BUILTIN_VEHICLES, ConfigError, pwm_curve_to_table

from sitl.scenario import BUILTIN, load_scenario
from analysis.summary import summarize


# ---- small TOML writer (stdlib has only a reader) ----------------------------------------------------------

def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, np.ndarray):
        return _toml_value(v.tolist())
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def toml_dumps(d: dict, _prefix: str = "") -> str:
    lines, tables = [], []
    for k, v in d.items():
        if isinstance(v, dict):
            tables.append((k, v))
        else:
            lines.append(f"{k} = {_toml_value(v)}")
    out = "\n".join(lines) + ("\n" if lines else "")
    for k, v in tables:
        name = f"{_prefix}{k}"
        out += f"\n[{name}]\n" + toml_dumps(v, name + ".")
    return out


def scenario_vehicle_file(name_or_path: str) -> str:
    if name_or_path in BUILTIN:
        text = resources.files("sitl").joinpath(f"scenarios/{name_or_path}.toml").read_text()
    else:
        text = Path(name_or_path).read_text()
    v = tomllib.loads(text).get("vehicle", "odin")
    if v not in BUILTIN_VEHICLES and name_or_path not in BUILTIN and not Path(v).is_absolute():
        # scenario vehicle paths are used as given (relative to the working directory)
        v = str(Path(v).resolve())
    return v


#: `--autopilot ardusub`: simulated seconds until the emulated EKF has an origin (real ArduSub SITL: 19-30 s)
ARDUSUB_ORIGIN_DELAY_S = 3.0
AUTOPILOTS = ("none", "ardusub")
#: `--intruder-sysid`: RC_CHANNELS_OVERRIDE per second from the wrong system id
INTRUDER_RATE_HZ = 20.0
#: the system id rtd's overrides carry in the demo (ArduSub's MAV_GCS_SYSID default)
GCS_SYSID = 255


class WrongSysidOverrides:
    """A MAVLink peer on the SITL's port that sends RC_CHANNELS_OVERRIDE full ahead from a system id the
    autopilot does not accept overrides from (a second ground station, a stray script). Thread; bounded by
    `stop()` (and by `max_s`)."""

    def __init__(self, port: int, sysid: int, rate_hz: float = INTRUDER_RATE_HZ, max_s: float = 3600.0):
        import threading

        from wire.ardupilot import override_channels
        from wire.mavlink import Link
        self.link = Link(f"udpout:127.0.0.1:{port}", "intruder", sysid, 190)
        self.vals = override_channels(list(range(9, 17)), [1900] * 8)
        self.period = 1.0 / rate_hz
        self.max_s = max_s
        self.sent = 0
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True)
        self._th.start()

    def _run(self):
        from wire.mavlink import M
        t_end = time.monotonic() + self.max_s
        while not self._stop.wait(self.period) and time.monotonic() < t_end:
            if self.link.send(M.MAVLink_rc_channels_override_message(1, 1, *self.vals)):
                self.sent += 1

    def stop(self) -> int:
        self._stop.set()
        self._th.join(5.0)
        self.link.close()
        return self.sent


def plausible_rate_limit(vehicle, margin: float = 1.5) -> float:
    """An odometry rate limit (rad/s) `margin` times above the vehicle's terminal angular rate on any axis:
    the rate where the quadratic damping (Fossen 6.61) takes the most moment the thrusters can make,
    sum_i |B[k, i]| f_max (with the linear term ignored: an upper bound). At least rtd's default 3 rad/s.
    BlueROV2 Heavy: pitch 37 N m / 0.47 N m s^2 -> 8.9 rad/s, so 13.3 rad/s (ODIN: 4.4 rad/s)."""
    from allocation import allocator_for
    th = vehicle.thrusters
    B = np.asarray(allocator_for(th).B)
    moment = np.abs(B[3:]) @ np.full(th.count, max(th.max_forward_n, th.max_reverse_n))
    dq = np.asarray(vehicle.damping_quadratic, float)[3:]
    if not np.all(dq > 0):
        return 3.0
    return round(max(3.0, margin * float(np.max(np.sqrt(moment / dq)))), 1)


#: rtd's safety.freshness_timeout_s in the demo: its default, or FRESHNESS_PERIODS sample intervals of a slower
#: stream it ticks on (`freshness_timeout_for`)
FRESHNESS_TIMEOUT_S = 0.2
FRESHNESS_PERIODS = 3


def freshness_timeout_for(sensors, control_rate_hz: float) -> float:
    """rtd's safety.freshness_timeout_s for the scenario's [sensors]: max(0.2 s, 3 T), T the sample interval
    of the stream the timeout judges: the AHRS's (attitude_rate_hz) with split streams (rtd judges the DVL's
    position by the estimator's uncertainty instead), else the odometry's (odometry_rate_hz); a rate of 0 or
    above the control rate samples every control period. Three intervals: two samples lost in a row (drop-outs)
    pass, the third trips the fail-safe (at 100 Hz the 0.2 s default already allows 19). A constant latency_s
    does not enter: rtd's clock baseline takes it in (docs/daemon.md "Clocks and the tick")."""
    rate = sensors.attitude_rate_hz if sensors.attitude_rate_hz > 0 else sensors.odometry_rate_hz
    period = 1.0 / min(rate, control_rate_hz) if rate > 0 else 1.0 / control_rate_hz
    return round(max(FRESHNESS_TIMEOUT_S, FRESHNESS_PERIODS * period), 6)


def daemon_config_for(sc, scenario_arg: str, controller: str, vehicle_port: int, gcs_port: int,
                      log_path: Path, realtime: bool, output: str = "mavlink", can_url: str = "",
                      autopilot: str = "none", sensor_errors: bool = True) -> dict:
    """rtd's configuration for a run against `rt-sitl serve` of scenario `sc`. From the scenario: the vehicle,
    reference, boundaries, gains and control rate; its [estimator] table (when it sets one: the law on the
    estimate in rtd as in process); with `sensor_errors` (the SITL applies [sensors]) the freshness timeout
    of its odometry rate (`freshness_timeout_for`) and, with sensors.attitude_rate_hz > 0, odometry.streams =
    "split" (the SITL sends ATTITUDE_QUATERNION + position-only ODOMETRY)."""
    tables = {k: dict(v) for k, v in sc.controller_tables.items()}
    fresh = freshness_timeout_for(sc.sensors, sc.control_rate_hz) if sensor_errors else FRESHNESS_TIMEOUT_S
    cfg = {
        "vehicle": scenario_vehicle_file(scenario_arg),
        "output": output,
        "links": {"vehicle": f"udpout:127.0.0.1:{vehicle_port}", "gcs": f"udpin:127.0.0.1:{gcs_port}"},
        "loop": {"rate_hz": float(sc.control_rate_hz), "clock": "wall" if realtime else "lockstep"},
        "safety": {"freshness_timeout_s": fresh, "recovery_s": 1.0},
        "arming": {"auto_arm": True, "arm_healthy_s": 0.0},
        # telemetry also on the vehicle link, so the .tlog (next to the per-tick log) holds the funnel
        # telemetry even when no ground station is connected (`rtctl plot DIR/daemon-log.tlog`)
        "telemetry": {"rate_hz": 10.0, "on_vehicle_link": True},
        "log": {"path": str(log_path), "format": "kv", "tlog": True},
        "controller": {"type": controller, **tables},
        "boundaries": dataclasses.asdict(sc.boundaries),
        "reference": dict(sc.reference_table),
    }
    if sc.estimator != EstimatorSpec():        # the scenario's [estimator]: rtd runs the law on the same estimate
        cfg["estimator"] = dataclasses.asdict(sc.estimator)
    if sensor_errors and sc.sensors.attitude_rate_hz > 0:
        # the AHRS and the DVL as two streams (the split-stream contract, docs/daemon.md "rt-sitl serve"),
        # with their declared rates (rtd's odometry-rate check and position-outage rule judge them)
        cfg["odometry"] = {"streams": "split", "rate_hz": float(sc.sensors.odometry_rate_hz),
                           "attitude_rate_hz": float(sc.sensors.attitude_rate_hz)}
    elif sensor_errors and sc.estimator.enabled and sc.sensors.odometry_rate_hz > 0:
        cfg["odometry"] = {"rate_hz": float(sc.sensors.odometry_rate_hz)}   # one slow stream, declared
    if sensor_errors and sc.sensors.latency_s > 0 and sc.sensors.latency_check == "refuse":
        # the latency declared: rtd checks it against the gains as the scenario loader did, and its estimator
        # places each sample that much earlier (in lockstep the tick's time is the measurement time)
        cfg.setdefault("odometry", {})["latency_s"] = float(sc.sensors.latency_s)
    if autopilot == "ardusub":
        # ArduSub: odometry from ATTITUDE_QUATERNION + LOCAL_POSITION_NED, thrusters by RC_CHANNELS_OVERRIDE
        # to the RCIN9..16 passthrough of SERVO1..n, sent as the GCS system id ArduSub accepts
        n = sc.vehicle.thrusters.count
        cfg["output"] = "rc_override"
        cfg["loop"]["clock"] = "wall"
        cfg["odometry"] = {"source": "ardupilot"}
        cfg["rc_override"] = {"channels": list(range(9, 9 + n)), "system_id": GCS_SYSID}
        cfg["reference"] = armed_pose_reference(sc.reference_table, sc.eta0)
        # odometry sanity limits above what the plant can physically do (a limit below it reads a hard but
        # real manoeuvre as a sensor fault and cycles fail-safe / recovery instead of judging the funnel)
        cfg["safety"]["max_rate_rad_s"] = plausible_rate_limit(sc.vehicle)
    if output in ("can", "both"):
        cfg["can"] = {"interface": "slcan", "channel": can_url, "bitrate": 1000000, "sleep_after_open": 0.0,
                      "node_id": 10, "priority": 8, "status_timeout_s": 0.5}
    return cfg


# ---- merge + summary -------------------------------------------------------------------------------------

def _rz(psi: float) -> np.ndarray:
    c, s_ = math.cos(psi), math.sin(psi)
    return np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])


def armed_pose_reference(table: dict, eta0) -> dict:
    """The scenario's NED waypoints reference (which starts at the initial pose eta0) as rtd's
    ``frame = "armed_pose"`` table: points relative to eta0 in the frame of its heading, numeric yaw
    relative to it; rtd anchors it where the vehicle is when it arms."""
    if table.get("type") != "waypoints" or table.get("frame", "ned") != "ned":
        raise ConfigError("reference: --autopilot ardusub needs a NED waypoints reference in the scenario "
                          "(it is given to rtd relative to the pose at arm)")
    e0 = np.asarray(eta0, dtype=float)
    R = _rz(-float(e0[5]))
    t = dict(table)
    t["frame"] = "armed_pose"
    t["points"] = [[round(float(v), 9) for v in R @ (np.asarray(p, float) - e0[:3])] for p in table["points"]]
    if t.get("yaw", "path") != "path":
        t["yaw"] = float(t["yaw"]) - float(e0[5])
    return t


class _AnchoredTruthReference:
    """The scenario's reference moved to the true pose at arm (what rtd's armed_pose reference is)."""

    def __init__(self, inner, eta0, eta_arm):
        self.inner = inner
        self.e0 = np.asarray(eta0, float)
        self.ea = np.asarray(eta_arm, float)
        self.dpsi = float(self.ea[5] - self.e0[5])
        self.R = _rz(self.dpsi)

    def sample(self, t: float):
        from tracking.reference import RefSample
        r = self.inner.sample(t)
        return RefSample(self.ea[:3] + self.R @ (r.p - self.e0[:3]), self.R @ r.v, self.R @ r.a,
                         r.psi + self.dpsi, r.psi_dot, r.psi_ddot, r.segment)


def wrong_model_vehicle_file(name_or_path: str, plant_vehicle, out: Path) -> str:
    """rtd's vehicle file for a deliberately wrong model on an RC-override vehicle: the model of
    `name_or_path` (mass, hydrodynamics, thruster geometry and limits). When that file has no PWM curve,
    one is added that is consistent with the wrong model: the installed ESCs' PWM interface (the plant
    vehicle's neutral, dead band and range) with the wrong model's own thrust limits at the range ends, a
    signed square in between; rtd believes its thrusters are the model's. Written to `out`; returns its path."""
    from vehicle.params import PwmCurve, load_vehicle
    if name_or_path in BUILTIN_VEHICLES:
        text = resources.files("vehicle").joinpath(f"data/{BUILTIN_VEHICLES[name_or_path]}").read_text()
    else:
        text = Path(name_or_path).read_text()
    if "[thrusters.pwm]" not in text:
        pw = plant_vehicle.thrusters.pwm
        if pw is None:
            raise ConfigError("rtd_vehicle: neither rtd's vehicle file nor the plant's has a [thrusters.pwm] curve")
        th = load_vehicle(name_or_path).thrusters
        mine = PwmCurve(pw.neutral_us, pw.deadband_lo_us, pw.deadband_hi_us, pw.range_lo_us, pw.range_hi_us,
                        "signed_square", th.max_forward_n, th.max_reverse_n)
        text += ("\n# added by rt-sitl demo: the installed ESCs' PWM interface with this (wrong) model's own "
                 "thrust limits\n[thrusters.pwm]\n")
        text += "".join(f"{k} = {_toml_value(v)}\n" for k, v in pwm_curve_to_table(mine).items())
    path = out / "rtd-vehicle.toml"
    path.write_text(text)
    return str(path.resolve())


def merge_truth(sc, controller: str, truth: dict, dlog: dict | None, t_offset: float = 0.0,
                anchored: bool = False, reference_from_daemon: bool = False):
    """The demo's log in the record schema: the daemon's rows (observer, wrench, thrust, commands, flags)
    at each SITL step, with the state, errors and funnel columns recomputed from the *true* state by the
    same `Controller.report` the in-process run uses. Steps without a daemon row hold the previous row
    (the command was held). `anchored`: the reference is moved to the true pose at t_offset (rtd's
    armed_pose reference). With `reference_from_daemon` (references switched at run time: an operator
    script) the reference and the funnel radii are the daemon's own of that row, the errors are recomputed
    from the true state against them. Returns (data array, columns, rows matched)."""
    from tracking.laws import make_controller

    ctrl = make_controller(controller, sc.vehicle, sc.reference(), sc.boundaries, sc.controller_tables,
                           period=sc.dt)
    reference = ctrl.reference
    if anchored:
        k0 = int(np.searchsorted(truth["t"], t_offset - 1e-9))
        reference = _AnchoredTruthReference(reference, sc.eta0, truth["eta"][min(k0, len(truth["t"]) - 1)])
    n_thr = sc.vehicle.thrusters.count
    cols = columns(n_thr)
    ix = {c: i for i, c in enumerate(cols)}
    t_all = truth["t"]
    keep = t_all >= t_offset - 1e-9
    t_sim = t_all[keep]
    eta_all, nu_all = truth["eta"][keep], truth["nu"][keep]
    n = len(t_sim)
    data = np.zeros((n, len(cols)))
    matched = 0
    if dlog is not None and len(dlog.get("t", [])):
        dt_ = np.asarray(dlog["t"])
        dmat = np.column_stack([np.asarray(dlog[c]) for c in cols])
        dt_half = 0.5 / sc.control_rate_hz
    else:
        dt_, dmat, dt_half = np.zeros(0), np.zeros((0, len(cols))), 0.0
    prev = np.zeros(len(cols))
    j = 0
    for k in range(n):
        t_ref = t_sim[k] - t_offset
        while j < len(dt_) and dt_[j] < t_ref - dt_half:
            j += 1
        if j < len(dt_) and abs(dt_[j] - t_ref) <= dt_half:
            prev = dmat[j]
            matched += 1
        row = prev.copy()
        eta, nu = eta_all[k], nu_all[k]
        if reference_from_daemon:
            _daemon_reference_row(row, ix, eta, nu, t_ref)
            data[k] = row
            continue
        ref = reference.sample(t_ref)
        rep = ctrl.report(t_ref, eta, ref)
        row[ix["t"]] = t_ref
        row[ix["ref_x"]:ix["ref_x"] + 3] = ref.p
        row[ix["ref_vx"]:ix["ref_vx"] + 3] = ref.v
        row[ix["ref_psi"]], row[ix["ref_psi_dot"]] = ref.psi, ref.psi_dot
        row[ix["x"]:ix["x"] + 6] = eta
        row[ix["u"]:ix["u"] + 6] = nu
        row[ix["e_x"]:ix["e_x"] + 3] = rep.z_a1
        row[ix["dist"]], row[ix["r_inner"]], row[ix["r_outer"]] = rep.distance, rep.r_inner, rep.r_outer
        row[ix["yaw_err"]], row[ix["yaw_bound"]] = rep.yaw_error, rep.yaw_bound
        row[ix["boundary_breach"]], row[ix["yaw_breach"]] = float(rep.boundary_breach), float(rep.yaw_breach)
        data[k] = row
    return data, cols, matched


def _daemon_reference_row(row, ix, eta, nu, t_ref):
    """Errors and breach flags of the true state against the daemon's reference and funnels in `row`."""
    from vehicle.kinematics import wrap_angle
    row[ix["t"]] = t_ref
    row[ix["x"]:ix["x"] + 6] = eta
    row[ix["u"]:ix["u"] + 6] = nu
    z = eta[:3] - row[ix["ref_x"]:ix["ref_x"] + 3]
    d = float(np.linalg.norm(z))
    ye = wrap_angle(float(eta[5]) - row[ix["ref_psi"]])
    row[ix["e_x"]:ix["e_x"] + 3] = z
    row[ix["dist"]], row[ix["yaw_err"]] = d, ye
    row[ix["boundary_breach"]] = float(not (row[ix["r_inner"]] < d < row[ix["r_outer"]]))
    row[ix["yaw_breach"]] = float(not abs(ye) < row[ix["yaw_bound"]])


def _events(log_path: Path, name: str) -> list[dict]:
    try:
        lines = log_path.read_text(errors="replace").splitlines()
    except OSError:
        return []
    return [parse_kv_line(ln) for ln in lines if f"event={name} " in ln or ln.endswith(f"event={name}")]


def _daemon_stats(path: Path) -> dict:
    """rtd's end-of-run statistics (`rtd --stats`, keys in docs/daemon.md); {} if it wrote none."""
    try:
        d = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return d if isinstance(d, dict) else {}


def _num(s, default=math.nan):
    try:
        return float(s)
    except (TypeError, ValueError):
        return default


def run_demo(out: Path, scenario: str = "paper", seed: int | None = None, duration: float | None = None,
             controller: str = "blf", realtime: bool = False, gcs_port: int = 0, plot: bool = True,
             sensor_errors: bool = True, on_ready=None, output: str = "mavlink", autopilot: str = "none",
             rtd_vehicle: str | None = None, script: str | None = None,
             signing_key: str = "", intruder_sysid: int | None = None, jit: str = "auto",
             rtd_loop: dict | None = None, sitl_codec: str = "lean") -> dict:
    """Run the two-process demo; returns the summary dict (also written to out/summary.json). `jit`: rt-sitl
    serve --jit (the plant compiled or not); `rtd_loop`: extra keys of rtd's [loop] table (the bench's
    "before": codec = "pymavlink", law_impl = "reference"); `sitl_codec`: rt-sitl serve --codec."""
    sc = load_scenario(scenario).with_overrides(seed=seed, duration_s=duration)
    if autopilot not in AUTOPILOTS:
        raise ConfigError(f"autopilot: expected one of {', '.join(AUTOPILOTS)}, got {autopilot!r}")
    ardusub = autopilot == "ardusub"
    if sensor_errors and not realtime and not ardusub:
        from sitl.serve import lockstep_refusal
        refusal = lockstep_refusal(sc.sensors, sc.control_rate_hz)   # before any process is started
        if refusal:
            raise ConfigError(refusal)
    if ardusub:
        if output != "mavlink":
            raise ConfigError("autopilot: with --autopilot ardusub the thrusters are driven by RC override "
                              "(leave --output at its default)")
        if sc.vehicle.thrusters.pwm is None:
            raise ConfigError(f"autopilot: the scenario's vehicle {sc.vehicle.name!r} has no [thrusters.pwm] "
                              "curve (try --scenario bluerov2)")
        realtime = True                        # ArduSub and rtd's ArduPilot source run on the wall clock
    events = None
    if script is not None:
        from sitl.script import load_script
        events = load_script(script)
    if intruder_sysid is not None and (not ardusub or not 1 <= int(intruder_sysid) <= 254):
        raise ConfigError("intruder_sysid: needs --autopilot ardusub and a system id in 1..254 (255 is the GCS)")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if output not in ("mavlink", "can", "both"):
        raise ConfigError(f"output: expected mavlink, can or both, got {output!r}")
    use_can = output in ("can", "both")
    truth_path, dlog_path, cap_path = out / "truth.npz", out / "daemon-log.npz", out / "can-frames.npz"
    stats_path = out / "rtd-stats.json"
    for p in (truth_path, dlog_path, cap_path, stats_path):
        if p.exists():
            p.unlink()
    env = child_env(Path(__file__).resolve().parent.parent)
    py = sys.executable
    wall0 = time.perf_counter()
    sitl_argv = [py, "-m", "sitl.cli", "serve", "--scenario", scenario, "--seed", str(sc.seed),
                 "--duration", repr(sc.duration_s), "--url", "udpin:127.0.0.1:0",
                 "--mode", "realtime" if realtime else "lockstep", "--record", str(truth_path), "--ready",
                 "--connect-timeout", "30", "--jit", jit, "--codec", sitl_codec]
    if not sensor_errors:
        sitl_argv.append("--no-sensor-errors")
    if use_can:
        sitl_argv += ["--commands", "can", "--can-capture", str(cap_path)]
    if ardusub:
        sitl_argv += ["--autopilot", "ardusub", "--passthrough", "--origin-delay", repr(ARDUSUB_ORIGIN_DELAY_S),
                      "--arm-after", "0"]
    sitl = ChildProcess(sitl_argv, env=env, stderr_path=out / "sitl.log")
    rtd = runner = None
    intruder = None
    intruder_sent = None
    try:
        ready = sitl.wait_out("READY ", 30.0 if jit == "off" else 180.0)   # a first numba compile: ~25 s
        if ready is None:
            raise RuntimeError(f"rt-sitl serve did not start (see {out / 'sitl.log'})")
        ready_info = json.loads(ready)
        port = int(ready_info["local"].rsplit(":", 1)[1])
        gport, port_note = choose_gcs_port(gcs_port)
        cfg = daemon_config_for(sc, scenario, controller, port, gport, dlog_path, realtime, output,
                                ready_info.get("can_url", ""), autopilot, sensor_errors)
        if rtd_loop:
            cfg["loop"].update(rtd_loop)
        if rtd_vehicle:                        # rtd's nominal model differs from the plant (e.g. odin on a BlueROV2)
            cfg["vehicle"] = wrong_model_vehicle_file(rtd_vehicle, sc.vehicle, out) if ardusub else (
                rtd_vehicle if rtd_vehicle in BUILTIN_VEHICLES else str(Path(rtd_vehicle).resolve()))
        if signing_key:
            cfg["signing"] = {"key_file": str(Path(signing_key).resolve()),
                              "state_file": str((out / "signing-state.json").resolve())}
        for attempt in range(2):
            (out / "rtd.toml").write_text("# written by rt-sitl demo\n" + toml_dumps(cfg))
            rtd = ChildProcess([py, "-m", "daemon.main", "--config", str(out / "rtd.toml"), "--stats",
                                str(stats_path)], env=env, stderr_path=out / "rtd.log")
            if gcs_port or attempt or _gcs_opened(rtd, out / "rtd.log", 20.0):
                break
            rtd.kill()
            # the default port was taken between our check and rtd's bind (another demo): a free one
            gport, port_note = _free_udp_port(), f"port {RTCTL_DEFAULT_GCS_PORT} was taken, a free one instead"
            cfg["links"]["gcs"] = f"udpin:127.0.0.1:{gport}"
        if intruder_sysid is not None:
            intruder = WrongSysidOverrides(port, int(intruder_sysid))
        if on_ready is not None:
            on_ready({"sitl_port": port, "gcs_url": f"udpout:127.0.0.1:{gport}", "rtd_pid": rtd.p.pid,
                      "sitl_pid": sitl.p.pid, "can_url": ready_info.get("can_url"), "gcs_port": gport,
                      "gcs_port_note": port_note, "signing_key": signing_key or ""})
        budget = 60.0 + (sc.duration_s * 1.5 if realtime else sc.duration_s)   # lockstep rtf >= 1 assumed
        if events is not None:
            from sitl.script import ScriptRunner
            runner = ScriptRunner(f"udpout:127.0.0.1:{gport}", events, budget)
            runner.start()
        end = _wait_end(sitl, rtd, budget, out, ardusub)
        if runner is not None:
            runner.stop()
        if end is None:
            raise RuntimeError(f"rt-sitl serve did not finish in {budget:.0f} s (see {out / 'sitl.log'}, "
                               f"{out / 'rtd.log'})")
        if intruder is not None:
            intruder_sent = intruder.stop()
            intruder = None
        rtd_rc = rtd.terminate(15.0)        # at once: the odometry has stopped
        done = sitl.wait_out("DONE ", 60.0)
        if done is None:
            raise RuntimeError(f"rt-sitl serve did not write its record (see {out / 'sitl.log'})")
        sitl_stats = json.loads(done)
        try:
            sitl.p.wait(30)
        except subprocess.TimeoutExpired:
            pass                             # its record is in; the finally kills it
    finally:                                 # also on SIGTERM/SIGINT/SIGHUP (runtime.procs.install_stop_handlers)
        if intruder is not None:
            intruder.stop()
        for p in (rtd, sitl):
            if p is not None:
                p.terminate(5.0)             # rtd: SIGTERM first (neutral thrust), SIGKILL after 5 s
    demo_wall = time.perf_counter() - wall0
    if rtd_rc != 0:
        raise RuntimeError(f"rtd exited with status {rtd_rc} (see {out / 'rtd.log'})")

    from sitl.serve import load_truth
    truth = load_truth(truth_path)
    dlog = load_log(dlog_path) if dlog_path.exists() else None
    t_offset = 0.0
    if ardusub:
        pwm = truth["command"]                 # servo PWM: the reference starts with rtd's first live override
        live = np.flatnonzero(np.any((pwm != 1500) & (pwm != 0), axis=1))
        t_offset = float(truth["t"][live[0]]) if live.size else 0.0
    elif realtime:
        armed = np.flatnonzero(truth["armed"])
        t_offset = float(truth["t"][armed[0]]) if armed.size else 0.0
    data, cols, matched = merge_truth(sc, controller, truth, dlog, t_offset, anchored=ardusub,
                                      reference_from_daemon=events is not None)
    np.savez_compressed(out / "log.npz", data=data, columns=np.array(cols))
    logd = {c: data[:, i] for i, c in enumerate(cols)}
    stats = _daemon_stats(stats_path)
    can_stats = stats.get("outputs", {}).get("can", {})
    done_ts = [e.get("ts", "") for e in _events(out / "sitl.log", "sitl_done")]
    fs_all = _events(out / "rtd.log", "failsafe")
    # a fail-safe after the SITL's last step (odometry stopped at the end of the scenario) is no failure
    fs_run = [e for e in fs_all if not done_ts or e.get("ts", "") <= done_ts[-1]]
    summary = {"controller": controller, "scenario": sc.name, "seed": sc.seed}
    summary.update(summarize(logd, sc.dt))
    summary.update({"wall_s": sitl_stats.get("wall_s"), "control_rate_hz": sc.control_rate_hz,
                    "plant_step_s": sc.plant_step_s, "integrator": "rk4"})
    summary.update({
        "run": "demo (rt-sitl serve + rtd, separate processes, MAVLink 2 over UDP 127.0.0.1"
               + (", thruster commands DroneCAN over slcan/TCP 127.0.0.1)" if use_can else ")"),
        "mode": "realtime" if realtime else "lockstep",
        "output": output,
        "state_source": "sitl truth",
        "late_commands": sitl_stats.get("late_commands"),
        "missing_commands": sitl_stats.get("missing_commands"),
        "dropped_odometry": sitl_stats.get("dropped_odometry"),
        "bad_commands": sitl_stats.get("bad_commands"),
        "sitl_steps": sitl_stats.get("steps"),
        "sitl_rtf": sitl_stats.get("rtf"),
        "sitl_plant_compiled": ready_info.get("plant_compiled"),
        "latency_us_p50": sitl_stats.get("latency_us_p50"),
        "latency_us_p99": sitl_stats.get("latency_us_p99"),
        "daemon_rows_matched": matched,
        "daemon_ticks": int(_num(stats.get("ticks"), -1)),
        "daemon_law_ticks": int(_num(stats.get("law_ticks"), -1)),
        "daemon_failsafes": len(fs_run),
        "daemon_failsafe_reasons": [e.get("text", "") for e in fs_run][:10],
        "daemon_odometry_rejected": int(sum(_num(v, 0) for v in stats.get("rejected", {}).values())),
        "daemon_maxrss_mb": _num(stats.get("maxrss_mb")),
        "reference_time_offset_s": t_offset,
        "demo_wall_s": round(demo_wall, 3),
    })
    if ardusub:
        ap = sitl_stats.get("autopilot", {})
        summary["run"] = ("demo (rt-sitl serve --autopilot ardusub + rtd, separate processes, MAVLink 2 over UDP "
                          "127.0.0.1; odometry ATTITUDE_QUATERNION + LOCAL_POSITION_NED, thrusters RC_CHANNELS_OVERRIDE)")
        summary.update({
            "autopilot": "ardusub",
            "overrides_rx": ap.get("overrides_rx"),
            "overrides_accepted": ap.get("overrides_accepted"),
            "overrides_refused_wrong_sysid": ap.get("overrides_refused"),
            "refused_sysids": ap.get("refused_sysids"),
            "intruder_sysid": intruder_sysid,
            "intruder_overrides_sent": intruder_sent,
            "daemon_overrides_sent": int(_num(stats.get("outputs", {}).get("rc_override", {}).get("sent"), -1)),
            "override_fields_ignored": ap.get("override_fields_ignored"),
            "override_lapses": ap.get("lapses"),
            "hil_actuator_controls_ignored": ap.get("hil_actuator_controls_ignored"),
            "ardusub_statustexts": ap.get("statustexts_sent"),
        })
    if use_can:
        cs = sitl_stats.get("can", {})
        summary.update({
            "can_commands_rx": cs.get("commands_rx"),
            "can_frames_rx": cs.get("frames_rx"),
            "can_garbage_rx": cs.get("garbage_rx"),
            "can_rejected_source": cs.get("rejected_source"),
            "can_status_sent": cs.get("status_sent"),
            "mavlink_commands_ignored": sitl_stats.get("mavlink_commands_ignored"),
            "daemon_can_send_us_p50": _num(can_stats.get("send_us_p50")),
            "daemon_can_send_us_p99": _num(can_stats.get("send_us_p99")),
            "daemon_can_service_us_p50": _num(can_stats.get("service_us_p50")),
            "daemon_can_service_us_p99": _num(can_stats.get("service_us_p99")),
            "daemon_can_status_rx": int(_num(can_stats.get("dev_status_rx"), -1)),
            "daemon_can_bus_errors": int(_num(can_stats.get("dev_bus_errors"), -1)),
        })
    if events is not None:
        summary.update(_script_summary(out, logd, runner))
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    summary["_figures"] = []
    if plot:
        try:
            from analysis.plot import plot_run
            summary["_figures"] = [str(p) for p in (plot_run(out) or [])]
        except Exception as e:      # matplotlib missing, plot module not there yet, ...
            summary["_plot_error"] = f"{type(e).__name__}: {e}"
    return summary


def _wait_end(sitl, rtd, budget: float, out: Path, ardusub: bool) -> str | None:
    """The SITL's END line, or None after `budget` s. An rtd that exits first (a configuration it refuses,
    or with --autopilot ardusub, typically, the ArduPilot keys it does not know) ends the demo at once with
    a clear error carrying rtd's own last error line."""
    t_end = time.monotonic() + budget
    while time.monotonic() < t_end:
        end = sitl.wait_out("END ", min(0.5, max(0.0, t_end - time.monotonic())))
        if end is not None:
            return end
        rc = rtd.poll()
        if rc is not None:
            errs = [ln for ln in (out / "rtd.log").read_text(errors="replace").splitlines()
                    if "error" in ln.lower()] if (out / "rtd.log").exists() else []
            hint = errs[-1] if errs else f"exit status {rc}"
            if ardusub:
                raise RuntimeError(f"rtd exited (status {rc}) before the ArduSub run ended: {hint}. rtd needs "
                                   f"the ArduPilot odometry source and the RC-override output (odometry.source "
                                   f"= \"ardupilot\", output = \"rc_override\", [rc_override]); see "
                                   f"{out / 'rtd.log'}")
            raise RuntimeError(f"rtd exited (status {rc}) before the run ended: {hint} (see {out / 'rtd.toml'}, "
                               f"{out / 'rtd.log'})")
    return None


def _script_summary(out: Path, logd: dict, runner) -> dict:
    """What the operator script did, rtd's reference switches (event reference_switch) and the largest
    reference step at a switch in the merged log (position and velocity change over the switch tick)."""
    res = [dataclasses.asdict(r) for r in runner.results]
    (out / "script.json").write_text(json.dumps({"results": res, "error": runner.error}, indent=2) + "\n")
    sw = _events(out / "rtd.log", "reference_switch")
    t = logd["t"]
    p = np.column_stack([logd["ref_x"], logd["ref_y"], logd["ref_z"]])
    v = np.column_stack([logd["ref_vx"], logd["ref_vy"], logd["ref_vz"]])
    dp = np.linalg.norm(np.diff(p, axis=0), axis=1)
    dv = np.linalg.norm(np.diff(v, axis=0), axis=1)
    at = []
    for e in sw:
        if e.get("accepted") != "true":
            continue
        k = int(np.searchsorted(t, _num(e.get("t")) - 1e-9))
        if 1 <= k < len(t):
            at.append((float(dp[k - 1]), float(dv[k - 1])))
    return {
        "script_events": [f"{r['kind']} @ t={r['t_fired']:.1f} s: {r['answer']}" for r in res],
        "script_ok": bool(res) and all(r["ok"] for r in res) and len(res) == len(runner.events) and not runner.error,
        "switches": sum(1 for e in sw if e.get("accepted") == "true"),
        "switches_refused": [e.get("reason", "") for e in sw if e.get("accepted") != "true"],
        "switch_times_s": [round(_num(e.get("t")), 2) for e in sw if e.get("accepted") == "true"],
        "switch_restart_radii": [(_num(e.get("rho_1")), _num(e.get("rho_2"))) for e in sw if e.get("accepted") == "true"],
        "max_ref_step_at_switch_m": max((a for a, _ in at), default=None),
        "max_ref_velocity_change_at_switch_m_s": max((b for _, b in at), default=None),
        "max_ref_step_per_tick_m": float(dp.max()) if len(dp) else None,
        "max_ref_velocity_change_per_tick_m_s": float(dv.max()) if len(dv) else None,
    }


RTCTL_DEFAULT_GCS_PORT = 14551      # rtctl's default udpout:127.0.0.1:14551 (rtctl/client.py DEFAULT_PORT)


def _udp_port_free(port: int) -> bool:
    import socket
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("127.0.0.1", port))
        return True
    except OSError:
        return False
    finally:
        s.close()


def _gcs_opened(rtd: ChildProcess, log: Path, timeout: float) -> bool:
    """False when rtd exited because it could not open its GCS link; True once it has (or runs on)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            text = log.read_text(errors="replace")
        except OSError:
            text = ""
        if "event=link_open name=gcs" in text:
            return True
        if "event=link_unavailable key=links.gcs" in text:     # rtd retries a link it cannot open
            return False
        if rtd.p.poll() is not None:
            return "links.gcs: cannot open" not in text
        time.sleep(0.05)
    return True


def choose_gcs_port(requested: int = 0) -> tuple[int, str]:
    """rtd's GCS port for a demo and why: `requested` if given, else rtctl's default 14551 when it is free
    (so `rtctl status` needs no argument), else a free one."""
    if requested:
        return requested, "as requested (--gcs-port)"
    if _udp_port_free(RTCTL_DEFAULT_GCS_PORT):
        return RTCTL_DEFAULT_GCS_PORT, "rtctl's default port: `rtctl status` needs no --connect"
    return _free_udp_port(), f"port {RTCTL_DEFAULT_GCS_PORT} is in use, a free one instead: give rtctl --connect"


def _free_udp_port() -> int:
    import socket
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


# ---- CLI --------------------------------------------------------------------------------------------------

def add_parser(sub):
    p = sub.add_parser("demo", help="rt-sitl serve + rtd as separate processes over UDP; summary + figures")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--scenario", default="paper", help="'paper' or a scenario TOML file")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--duration", type=float, default=None, help="seconds; overrides the scenario")
    p.add_argument("--controller", default="blf", choices=("blf", "a", "b"))
    p.add_argument("--realtime", action="store_true", help="wall-clock paced SITL and rtd on its wall clock")
    p.add_argument("--gcs-port", type=int, default=0,
                   help="rtd's GCS link port (default: 14551, rtctl's default, when free; else a free one)")
    p.add_argument("--signing-key", metavar="FILE", default="",
                   help="MAVLink 2 signing key file for rtd's GCS link (64 hex characters or a passphrase); "
                        "rtctl then needs --signing-key FILE too")
    p.add_argument("--no-sensor-errors", action="store_true", help="ignore the scenario's [sensors] table")
    p.add_argument("--output", choices=("mavlink", "can", "both"), default="mavlink",
                   help="thruster commands: MAVLink (default), DroneCAN over an emulated slcan adapter, or both")
    p.add_argument("--autopilot", choices=AUTOPILOTS, default="none",
                   help="ardusub: the SITL emulates ArduSub (use --scenario bluerov2); rtd reads its streams "
                        "and drives the thrusters by RC override; wall clock")
    p.add_argument("--rtd-vehicle", default=None,
                   help="rtd's vehicle file (name or path) instead of the scenario's: a wrong model on purpose, "
                        "e.g. odin on the bluerov2 plant")
    p.add_argument("--script", default=None, metavar="FILE",
                   help="operator script (TOML [[events]]: upload / goto / hold at reference times, sitl/script.py)")
    p.add_argument("--intruder-sysid", type=int, default=None,
                   help="with --autopilot ardusub: also send full-ahead RC overrides from this (wrong) system id; "
                        "the emulated ArduSub must refuse them all")
    p.add_argument("--no-plot", action="store_true")
    p.set_defaults(func=cmd_demo)


def cmd_demo(args) -> int:
    def ready(info):
        key = f" --signing-key {info['signing_key']}" if info.get("signing_key") else ""
        default = info.get("gcs_port") == RTCTL_DEFAULT_GCS_PORT
        how = f"rtctl status{key}" if default else f"rtctl status --url {info['gcs_url']}{key}"
        sys.stderr.write(f"rt-sitl demo: rtd pid {info['rtd_pid']}, SITL pid {info['sitl_pid']} on "
                         f"127.0.0.1:{info['sitl_port']}; GCS link 127.0.0.1:{info.get('gcs_port')} "
                         f"({info.get('gcs_port_note', '')}); watch with: {how}\n")
    try:
        s = run_demo(args.out, args.scenario, args.seed, args.duration, args.controller, args.realtime,
                     args.gcs_port, not args.no_plot, not args.no_sensor_errors, on_ready=ready,
                     output=args.output, autopilot=args.autopilot, rtd_vehicle=args.rtd_vehicle,
                     script=args.script, signing_key=args.signing_key, intruder_sysid=args.intruder_sysid)
    except RuntimeError as e:
        sys.stderr.write(f"rt-sitl demo: {e}\n")
        return 1
    out = args.out
    figs = s.pop("_figures", [])
    perr = s.pop("_plot_error", None)
    print(f"wrote {out / 'summary.json'}, {out / 'log.npz'} (+ truth.npz, daemon-log.npz, daemon-log.tlog, rtd.toml, "
          f"rtd.log, sitl.log)")
    for f in figs:
        print(f"figure {f}")
    if perr:
        print(f"figures skipped: {perr}")
    keys = ("mode", "output", "duration_s", "ticks", "dbcd_outside_s", "yaw_outside_s", "steady_dbcd_max_m",
            "steady_yaw_max_rad", "min_outer_margin_m", "min_yaw_margin_rad", "thrust_rms_n",
            "late_commands", "missing_commands", "dropped_odometry", "latency_us_p50", "latency_us_p99",
            "sitl_rtf", "wall_s", "demo_wall_s", "daemon_failsafes", "daemon_maxrss_mb", "can_commands_rx",
            "daemon_can_send_us_p50", "daemon_can_send_us_p99", "overrides_accepted",
            "overrides_refused_wrong_sysid", "intruder_overrides_sent", "override_lapses", "saturated_fraction", "script_events", "script_ok", "switches",
            "switches_refused", "max_ref_step_at_switch_m", "max_ref_velocity_change_at_switch_m_s")
    print(json.dumps({k: s.get(k) for k in keys}, indent=2))
    return 0
