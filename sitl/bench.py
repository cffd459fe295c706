"""`rt-sitl bench`: performance figures of the daemon and the two-process lockstep loop (prints JSON).

    rt-sitl bench [--duration 200] [--ticks 3000] [--scenario paper] [--controller blf] [--out DIR]

tick_us_p50/p99     one daemon tick in process, on states of a closed-loop run: ODOMETRY decode (pymavlink)
                    + sanity check + quaternion->Euler + observer/law/allocation (Controller.step) +
                    HIL_ACTUATOR_CONTROLS encode. Also reported split: law_us_*, io_us_*.
latency_us_p50/p99  ODOMETRY sent by the SITL -> the command answering it received back (loopback UDP,
                    measured in the SITL process during the demo).
lockstep_rtf        simulated seconds per wall second of the lockstep demo loop over sockets.
rss_mb              peak resident set size of the rtd process (ru_maxrss at its exit).
plant_us_p50        one plant period (sitl.plant advance over 1/rate) in process: what bounds lockstep_rtf.
Targets: tick p99 <= 150 us, latency p99 <= 1 ms, lockstep_rtf >= 50, rss <= 80 MB.
"""
from __future__ import annotations

import gc
import json
import tempfile
import time
from pathlib import Path

import numpy as np

TARGETS = {"tick_us_p99": 150.0, "latency_us_p99": 1000.0, "lockstep_rtf": 50.0, "rss_mb": 80.0}


def _pct(a, q):
    return round(float(np.percentile(np.asarray(a), q)), 1)


def bench_tick(scenario: str = "paper", controller: str = "blf", ticks: int = 3000) -> dict:
    """In-process timing of the daemon's per-tick work on realistic states."""
    from daemon.laws import make_controller
    from daemon.mavlink_io import actuator_controls, new_mav, odometry
    from daemon.safety import OdometryLimits, check_odometry, odometry_state
    from vehicle.kinematics import euler_to_quaternion

    from .scenario import load_scenario

    sc = load_scenario(scenario).with_overrides(duration_s=max(ticks, 10) / 100.0)
    ctrl = make_controller(controller, sc.vehicle, sc.reference(), sc.boundaries, sc.controller_tables,
                           period=sc.dt)
    plant = sc.make_plant()
    tx = new_mav(1, 197)
    rx = new_mav(1, 191)
    enc = new_mav(1, 191)
    lim = OdometryLimits()
    dt = sc.dt
    # record states and their ODOMETRY frames from a closed loop (not timed)
    frames, plant_us = [], []
    for k in range(ticks):
        eta, nu = plant.eta, plant.nu
        q = euler_to_quaternion(*eta[3:])
        frames.append(odometry(int(round(k * dt * 1e6)), eta, nu, quat=q).pack(tx))
        tx.seq = (tx.seq + 1) % 256
        out = ctrl.step(k * dt, eta, nu)
        t0 = time.perf_counter()
        plant.advance(out.command, dt)
        plant_us.append((time.perf_counter() - t0) * 1e6)
    ctrl.reset()
    gc.collect()
    total, law, io = [], [], []
    last = None
    pc = time.perf_counter
    for k, buf in enumerate(frames):
        t0 = pc()
        rx.buf = bytearray()
        rx.buf_index = 0
        m = rx.parse_buffer(buf)[0]
        reason = check_odometry(m, last, None, lim)
        if reason is not None:
            raise RuntimeError(reason)
        last = m.time_usec
        eta, nu = odometry_state(m)
        t1 = pc()
        out = ctrl.step(m.time_usec * 1e-6, eta, nu)
        t2 = pc()
        actuator_controls(m.time_usec, np.clip(out.command, -1, 1), True, True).pack(enc)
        t3 = pc()
        total.append((t3 - t0) * 1e6)
        law.append((t2 - t1) * 1e6)
        io.append((t3 - t2 + t1 - t0) * 1e6)
    return {"tick_us_p50": _pct(total, 50), "tick_us_p99": _pct(total, 99),
            "law_us_p50": _pct(law, 50), "law_us_p99": _pct(law, 99),
            "io_us_p50": _pct(io, 50), "io_us_p99": _pct(io, 99),
            "plant_us_p50": _pct(plant_us, 50), "plant_us_p99": _pct(plant_us, 99), "ticks": ticks}


def run_bench(duration: float = 200.0, ticks: int = 3000, scenario: str = "paper", controller: str = "blf",
              out: Path | None = None) -> dict:
    from .demo import run_demo

    res = {"scenario": scenario, "controller": controller}
    res.update(bench_tick(scenario, controller, ticks))
    tmp = None
    if out is None:
        tmp = tempfile.TemporaryDirectory(prefix="rt-bench-")
        out = Path(tmp.name)
    try:
        s = run_demo(Path(out), scenario, None, duration, controller, realtime=False, plot=False)
    finally:
        if tmp is not None:
            tmp.cleanup()
    res.update({
        "latency_us_p50": s.get("latency_us_p50"), "latency_us_p99": s.get("latency_us_p99"),
        "lockstep_rtf": s.get("sitl_rtf"), "lockstep_sim_s": s.get("duration_s"),
        "lockstep_wall_s": s.get("wall_s"), "rss_mb": s.get("daemon_maxrss_mb"),
        "late_commands": s.get("late_commands"), "missing_commands": s.get("missing_commands"),
        "dbcd_outside_s": s.get("dbcd_outside_s"), "yaw_outside_s": s.get("yaw_outside_s"),
    })
    # per-step budget of the lockstep loop, and what a step would need for the rtf target
    if s.get("wall_s") and s.get("ticks"):
        res["lockstep_step_us"] = round(float(s["wall_s"]) / int(s["ticks"]) * 1e6, 1)
    res["targets"] = TARGETS
    res["met"] = {k: (res.get(k) is not None and (res[k] >= v if k == "lockstep_rtf" else res[k] <= v))
                  for k, v in TARGETS.items()}
    return res


def add_parser(sub):
    p = sub.add_parser("bench", help="daemon tick, loopback latency, lockstep rtf, daemon RSS (JSON)")
    p.add_argument("--duration", type=float, default=200.0, help="simulated seconds of the lockstep demo")
    p.add_argument("--ticks", type=int, default=3000, help="in-process ticks for tick_us")
    p.add_argument("--scenario", default="paper")
    p.add_argument("--controller", default="blf", choices=("blf", "a", "b"))
    p.add_argument("--out", type=Path, default=None, help="keep the demo run here (default: temporary)")
    p.set_defaults(func=cmd_bench)


def cmd_bench(args) -> int:
    res = run_bench(args.duration, args.ticks, args.scenario, args.controller, args.out)
    print(json.dumps(res, indent=2))
    return 0
