"""In-process closed loop: the same controller object the daemon uses, against the plant, lockstep."""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path


from tracking.laws import make_controller
from tracking.record import Log, row

from sitl.scenario import Scenario
from analysis.summary import summarize


def run_closed_loop(sc: Scenario, controller: str = "blf", progress: bool = False):
    """Returns (Log, summary dict). The controller gets the nominal vehicle file; the plant the
    seeded, perturbed one."""
    ctrl = make_controller(controller, sc.vehicle, sc.reference(), sc.boundaries, sc.controller_tables,
                           period=sc.dt)
    plant = sc.make_plant()
    dt = sc.dt
    n = int(round(sc.duration_s / dt))
    rec = Log(sc.vehicle.thrusters.count, capacity=n)
    bar = _Progress(n) if progress else None
    wall0 = time.perf_counter()
    for k in range(n):
        t = k * dt
        eta, nu = plant.eta, plant.nu
        out = ctrl.step(t, eta, nu)
        rec.append(row(out, eta, nu))
        plant.advance(out.command, dt)
        if bar is not None and k % 200 == 0:
            bar.update(k, out)
    wall = time.perf_counter() - wall0
    if bar is not None:
        bar.done()
    summary = {"controller": controller, "scenario": sc.name, "seed": sc.seed}
    summary.update(summarize({c: rec.col(c) for c in rec.columns}, dt))
    summary.update({"wall_s": round(wall, 3), "control_rate_hz": sc.control_rate_hz,
                    "plant_step_s": sc.plant_step_s, "integrator": "rk4"})
    return rec, summary


def write_run(out_dir: Path, rec: Log, summary: dict) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    rec.save(out_dir / "log.npz")
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")


class _Progress:
    """A one-line progress bar on stderr, only when it is a terminal."""

    def __init__(self, n):
        self.n = n
        self.tty = sys.stderr.isatty()

    def update(self, k, out):
        if not self.tty:
            return
        frac = k / self.n
        w = 30
        bar = "#" * int(w * frac) + "-" * (w - int(w * frac))
        sys.stderr.write(f"\r[{bar}] {100 * frac:5.1f}%  t={out.t:6.1f}s  dist={out.distance:5.2f}/"
                         f"{out.r_outer:4.2f} m  yaw={abs(out.yaw_error):5.3f}/{out.yaw_bound:5.3f}")
        sys.stderr.flush()

    def done(self):
        if self.tty:
            sys.stderr.write("\r" + " " * 90 + "\r")
            sys.stderr.flush()
