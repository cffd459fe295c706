"""`rt-sitl`: the SITL plant and its runs.

    rt-sitl run --scenario paper|PATH --controller blf|a|b --seed N --out DIR [--duration S] [--plot]
    rt-sitl plot DIR
    rt-sitl compare --scenario paper|PATH --seeds N --out DIR [--duration S]
    rt-sitl campaign SPEC.toml --out DIR [--jobs J | --scheduler tcp://HOST:8786]
    rt-sitl campaign --scenario paper|PATH --seeds N --out DIR   (Monte-Carlo / grid studies)
    rt-sitl serve ...      (the plant as its own process, MAVLink/CAN)
    rt-sitl demo --out DIR (rtd + rt-sitl serve as separate processes)
    rt-sitl bench
    rt-sitl soak --duration S [--out DIR]   (lockstep rtd + SITL: RSS, tick p50/p99 per minute, drift)
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from vehicle.params import ConfigError

STARTS_CHILDREN = ("demo", "bench", "soak")     # subcommands that run rtd / rt-sitl serve as child processes
JIT_MODES = ("auto", "on", "off")                # rt-sitl serve --jit: the compiled plant (vehicle.jit)


def select_jit(mode: str, environ=None) -> bool:
    """RT_JIT for this process from `rt-sitl serve --jit` (before vehicle.jit is imported: it reads the
    variable once): "on" and "auto" compile the plant when numba is importable, "off" never. Returns whether
    compilation was asked for (with "on" and no numba: False, and `cmd_serve` refuses to start)."""
    import importlib.util
    import os

    env = os.environ if environ is None else environ
    want = mode != "off" and importlib.util.find_spec("numba") is not None
    env["RT_JIT"] = "1" if want else "0"
    return want


def _preselect_jit(argv) -> None:
    """`rt-sitl serve`: apply --jit before any subcommand module imports the plant."""
    if not argv or argv[0] != "serve":
        return
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--jit", choices=JIT_MODES, default="auto")
    ns, _ = pre.parse_known_args(argv[1:])
    select_jit(ns.jit)


def _add_run(sub):
    p = sub.add_parser("run", help="closed loop in-process (same controller object as the daemon)")
    p.add_argument("--scenario", default="paper", help="'paper' or a scenario TOML file")
    p.add_argument("--controller", default="blf", choices=("blf", "a", "b"))
    p.add_argument("--seed", type=int, default=None, help="overrides the scenario's seed")
    p.add_argument("--duration", type=float, default=None, help="seconds; overrides the scenario")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--plot", action="store_true", help="also write the figures (needs matplotlib)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_run)


def cmd_run(args) -> int:
    from sitl.run import run_closed_loop, write_run
    from sitl.scenario import load_scenario

    sc = load_scenario(args.scenario).with_overrides(seed=args.seed, duration_s=args.duration)
    print(f"rt-sitl: {sc.limits.line()}", file=sys.stderr)        # tracking.feasibility
    if sc.reference_note:
        print(f"rt-sitl: {sc.reference_note}", file=sys.stderr)
    if sc.rate_note:                                               # rate_rule = "widen" (tracking.laws)
        print(f"rt-sitl: {sc.rate_note}", file=sys.stderr)
    rec, summary = run_closed_loop(sc, args.controller, progress=not args.quiet)
    write_run(args.out, rec, summary)
    if args.plot:
        from analysis.plot import plot_run
        plot_run(args.out)
    print(json.dumps(summary, indent=2))
    return 0


def cmd_plot(args) -> int:
    from analysis.plot import plot_run
    for path in plot_run(args.dir):
        print(path)
    return 0


def main(argv=None) -> int:
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s %(message)s")
    _preselect_jit(sys.argv[1:] if argv is None else list(argv))
    ap = argparse.ArgumentParser(prog="rt-sitl", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    _add_run(sub)
    p = sub.add_parser("plot", help="figures (paper Figs. 3-5) of a run directory")
    p.add_argument("dir", type=Path)
    p.set_defaults(func=cmd_plot)
    for name, module in (("compare", "compare"), ("campaign", "campaign"), ("serve", "serve"), ("demo", "demo"),
                         ("bench", "bench"), ("soak", "soak"), ("field-report", "field_report")):
        try:
            mod = __import__(f"sitl.{module}", fromlist=["add_parser"])
        except ImportError:
            continue
        mod.add_parser(sub)
    args = ap.parse_args(argv)
    if args.cmd in STARTS_CHILDREN:
        from runtime.procs import install_stop_handlers
        install_stop_handlers()      # a signal or our own exit stops every child (no orphaned rtd / serve)
    try:
        return int(args.func(args) or 0)
    except ConfigError as e:
        print(f"rt-sitl: configuration error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
