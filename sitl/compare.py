"""`rt-sitl compare`: the main law (blf) and comparison laws A and B (reconstructions of the paper's
eq. (34) and (35)) on the same seeded conditions, in parallel, with one table of the same metrics.

    rt-sitl compare --scenario paper|PATH --seeds N --out DIR [--duration S] [--jobs J]

Writes DIR/<controller>/seed-<k>/{log.npz,summary.json} (one `write_run` per run), DIR/comparison.json,
DIR/comparison.md and, when `analysis.plot.plot_comparison` is available, the side-by-side figures (the
paper's Figs. 4, 6, 8). Seed k seeds the model error, current, disturbances and sensors identically for
every controller.
"""
from __future__ import annotations

import json
import logging
import math
import multiprocessing
import os
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path

import numpy as np

from analysis.summary import boundary_side_times
from tracking.laws import CONTROLLERS

log = logging.getLogger("sitl.compare")

# the metrics of the table (from analysis.summary), each reported as <metric>_mean and <metric>_max
METRICS = ("dbcd_outside_s", "yaw_outside_s", "steady_dbcd_max_m", "thrust_rms_n", "thrust_tv_n_per_s")
# further columns kept in comparison.json (the first two: analysis.summary.boundary_side_times)
EXTRA_METRICS = ("dbcd_above_outer_s", "dbcd_below_inner_s", "dbcd_max_excess_m", "yaw_max_excess_rad",
                 "steady_dbcd_mean_m", "steady_yaw_max_rad", "saturated_fraction", "nonfinite_ticks")

LABELS = {"blf": "blf (this paper)", "a": "a (eq. 34, reconstruction)", "b": "b (eq. 35, reconstruction)"}


def _load(scenario):
    from sitl.scenario import Scenario, load_scenario
    return scenario if isinstance(scenario, Scenario) else load_scenario(str(scenario))


def _run_one(task):
    """One closed-loop run in a worker: (scenario, controller, seed, duration, run_dir) -> metrics."""
    from sitl.run import run_closed_loop, write_run

    scenario, controller, seed, duration, run_dir = task
    sc = _load(scenario).with_overrides(seed=seed, duration_s=duration)
    rec, summary = run_closed_loop(sc, controller, progress=False)
    summary.update(boundary_side_times({c: rec.col(c) for c in ("dist", "r_inner", "r_outer")}, sc.dt))
    write_run(Path(run_dir), rec, summary)
    return controller, seed, summary


def _finite(x):
    x = float(x)
    return x if math.isfinite(x) else None


def aggregate(runs: dict[str, list[dict]]) -> dict:
    """{controller: [summary per seed]} -> {controller: {zero_violation_fraction, <metric>_mean, _max}}."""
    out = {}
    for ctrl, rows in runs.items():
        entry = {"runs": len(rows)}
        if rows:
            ok = [r["dbcd_outside_s"] == 0 and r["yaw_outside_s"] == 0 for r in rows]
            entry["zero_violation_fraction"] = float(np.mean(ok))
        else:
            entry["zero_violation_fraction"] = None
        for m in METRICS + EXTRA_METRICS:
            vals = np.array([float(r.get(m, np.nan)) for r in rows], dtype=float)
            vals = vals[np.isfinite(vals)]
            entry[f"{m}_mean"] = _finite(np.mean(vals)) if len(vals) else None
            entry[f"{m}_max"] = _finite(np.max(vals)) if len(vals) else None
        out[ctrl] = entry
    return out


def _fmt(x, digits=3):
    if x is None:
        return "n/a"
    if isinstance(x, float) and abs(x) >= 100:
        return f"{x:.0f}"
    return f"{x:.{digits}g}" if isinstance(x, float) else str(x)


def markdown(result: dict) -> str:
    ctrls = result["controllers"]
    lines = [f"# Comparison on scenario `{result['scenario']}`", "",
             f"Seeds {result['seeds']} (the same seeded model error, current and disturbances for every "
             f"controller), {result['duration_s']:g} s each. Laws a and b are reconstructions of the "
             "paper's eq. (34) and (35) (see docs/comparisons.md).", "",
             "Mean over seeds (max in brackets).", ""]
    head = ["controller", "zero violation"] + list(METRICS)
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "---|" * len(head))
    for c, e in ctrls.items():
        row = [LABELS.get(c, c), _fmt(e["zero_violation_fraction"])]
        row += [f"{_fmt(e[m + '_mean'])} ({_fmt(e[m + '_max'])})" for m in METRICS]
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", "Split of `dbcd_outside_s` into time above the outer boundary sqrt(eps_1a(t)) and time "
              "below the inner one sqrt(eps_1b) = 0.3 m (only the main law has an inner boundary):", "",
              "| controller | dbcd_above_outer_s | dbcd_below_inner_s | steady_yaw_max_rad | saturated_fraction |",
              "|---|---|---|---|---|"]
    for c, e in ctrls.items():
        cells = [f"{_fmt(e[m + '_mean'])} ({_fmt(e[m + '_max'])})" for m in
                 ("dbcd_above_outer_s", "dbcd_below_inner_s", "steady_yaw_max_rad", "saturated_fraction")]
        lines.append(f"| {LABELS.get(c, c)} | " + " | ".join(cells) + " |")
    lines += ["", "Per seed: dbcd_outside_s / yaw_outside_s / steady_dbcd_max_m", "",
              "| seed | " + " | ".join(ctrls) + " |", "|---|" + "---|" * len(ctrls)]
    for k, seed in enumerate(result["seeds"]):
        cells = []
        for c in ctrls:
            r = result["runs"][c][k]
            cells.append(f"{_fmt(r['dbcd_outside_s'])} / {_fmt(r['yaw_outside_s'])} / "
                         f"{_fmt(r['steady_dbcd_max_m'])}")
        lines.append(f"| {seed} | " + " | ".join(cells) + " |")
    lines += ["", "Metrics (sitl/summary.py): `dbcd_outside_s` time with ||z_a1|| outside "
              "(sqrt(eps_1b), sqrt(eps_1a(t))); `yaw_outside_s` time with |yaw error| >= sqrt(eps_2a(t)); "
              "`steady_dbcd_max_m` max ||z_a1|| over the second half; `thrust_rms_n` RMS thruster force; "
              "`thrust_tv_n_per_s` mean total variation of the thruster forces per second. Zero violation: "
              "dbcd_outside_s == 0 and yaw_outside_s == 0.", ""]
    return "\n".join(lines)


class _Bar:
    """rich progress bar on a terminal; otherwise one line per finished run (only if progress)."""

    def __init__(self, total: int, enabled: bool):
        self.total, self.done_n, self.enabled = total, 0, enabled
        self._rich = None
        if enabled and sys.stderr.isatty():
            try:
                from rich.console import Console
                from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn
                self._rich = Progress("[progress.description]{task.description}", BarColumn(),
                                      MofNCompleteColumn(), TimeElapsedColumn(),
                                      console=Console(stderr=True), transient=False)
                self._rich.start()
                self._task = self._rich.add_task("compare", total=total)
            except ImportError:
                self._rich = None

    def update(self, controller: str, seed: int, summary: dict):
        self.done_n += 1
        if not self.enabled:
            return
        msg = (f"{controller} seed {seed}: dbcd_outside {summary['dbcd_outside_s']:.2f} s, "
               f"yaw_outside {summary['yaw_outside_s']:.2f} s")
        if self._rich is not None:
            self._rich.update(self._task, advance=1, description=msg)
        else:
            print(f"[{self.done_n}/{self.total}] {msg}", file=sys.stderr, flush=True)

    def close(self):
        if self._rich is not None:
            self._rich.stop()


def run_comparison(scenario, seeds, out_dir, duration=None, jobs=None, progress=False,
                   controllers=CONTROLLERS, plot=True) -> dict:
    """Run every controller on seeds (an int N for 0..N-1, or a list), write the runs, comparison.json
    and comparison.md under out_dir, and return the comparison.json content."""
    sc = _load(scenario)                     # validates the scenario (ConfigError) before any work
    seed_list = list(range(int(seeds))) if isinstance(seeds, (int, np.integer)) else [int(s) for s in seeds]
    if not seed_list:
        raise ValueError("seeds: need at least one seed")
    if any(s < 0 for s in seed_list):
        raise ValueError("seeds: must be >= 0")
    for c in controllers:
        if c not in CONTROLLERS:
            raise ValueError(f"controllers: unknown {c!r} (known: {', '.join(CONTROLLERS)})")
    dur = sc.duration_s if duration is None else float(duration)
    if not dur > 0:
        raise ValueError("duration: must be > 0")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    # workers get the scenario as given (a name/path is re-read there, a Scenario object is pickled)
    spec = scenario if not isinstance(scenario, (str, Path)) else str(scenario)
    tasks = [(spec, c, s, dur, str(out_dir / c / f"seed-{s}")) for s in seed_list for c in controllers]
    n_jobs = (os.cpu_count() or 1) if jobs is None else int(jobs)
    n_jobs = max(1, min(n_jobs, len(tasks)))
    results: dict[tuple[str, int], dict] = {}
    bar = _Bar(len(tasks), progress)
    wall0 = time.perf_counter()
    try:
        if n_jobs == 1:
            for task in tasks:
                c, s, summ = _run_one(task)
                results[(c, s)] = summ
                bar.update(c, s, summ)
        else:
            ctx = multiprocessing.get_context("spawn")    # no fork of a process that may hold threads
            with ProcessPoolExecutor(max_workers=n_jobs, mp_context=ctx) as pool:
                pending = {pool.submit(_run_one, t) for t in tasks}
                while pending:
                    done, pending = wait(pending, return_when=FIRST_COMPLETED)
                    for fut in done:
                        c, s, summ = fut.result()
                        results[(c, s)] = summ
                        bar.update(c, s, summ)
    finally:
        bar.close()
    runs = {c: [results[(c, s)] for s in seed_list] for c in controllers}
    keep = ("seed",) + METRICS + EXTRA_METRICS
    result = {
        "scenario": sc.name,
        "source": sc.source,
        "duration_s": dur,
        "seeds": seed_list,
        "metrics": list(METRICS),
        "controllers": aggregate(runs),
        "runs": {c: [{k: (_finite(r[k]) if isinstance(r.get(k), float) else r.get(k)) for k in keep}
                     for r in rows] for c, rows in runs.items()},
        "wall_s": round(time.perf_counter() - wall0, 3),
        "jobs": n_jobs,
    }
    (out_dir / "comparison.json").write_text(json.dumps(result, indent=2, allow_nan=False) + "\n")
    (out_dir / "comparison.md").write_text(markdown(result))
    if plot:
        try:
            from analysis.plot import plot_comparison
        except (ImportError, AttributeError) as e:      # matplotlib or the plot module missing
            log.info("comparison figures skipped: %s", e)
        else:
            try:
                for p in plot_comparison(out_dir):
                    log.info("wrote %s", p)
            except Exception as e:      # a figure must not cost the computed comparison
                log.warning("comparison figures failed: %s: %s", type(e).__name__, e)
    return result


def add_parser(sub):
    p = sub.add_parser("compare", help="blf, a and b on the same seeded runs (paper Figs. 4, 6, 8)")
    p.add_argument("--scenario", default="paper", help="'paper' or a scenario TOML file")
    p.add_argument("--seeds", type=int, default=3, help="run seeds 0..N-1 (default 3)")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--duration", type=float, default=None, help="seconds; overrides the scenario")
    p.add_argument("--jobs", type=int, default=None, help="parallel runs (default: CPU count)")
    p.add_argument("--controllers", default=",".join(CONTROLLERS),
                   help="comma-separated subset of blf,a,b (default all)")
    p.add_argument("--no-plot", action="store_true", help="skip the figures")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_compare)


def cmd_compare(args) -> int:
    from vehicle.params import ConfigError

    if args.seeds < 1:
        raise ConfigError("--seeds: must be >= 1")
    if args.jobs is not None and args.jobs < 1:
        raise ConfigError("--jobs: must be >= 1")
    ctrls = tuple(c.strip() for c in args.controllers.split(",") if c.strip())
    try:
        result = run_comparison(args.scenario, args.seeds, args.out, duration=args.duration, jobs=args.jobs,
                                progress=not args.quiet, controllers=ctrls, plot=not args.no_plot)
    except ValueError as e:
        if isinstance(e, ConfigError):
            raise
        raise ConfigError(str(e)) from None
    print(markdown(result))
    print(f"wrote {args.out / 'comparison.json'} and {args.out / 'comparison.md'}", file=sys.stderr)
    return 0
