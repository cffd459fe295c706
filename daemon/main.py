"""`rtd --config FILE.toml [--stats FILE.json]`: the region-tracking control daemon.

Exit status: 0 after a clean stop (SIGTERM/SIGINT: neutral thrust sent first), 2 for a configuration
error (message names the key, no traceback), 1 if the loop gave up after repeated internal errors.

At exit the end-of-run statistics (`Daemon.counters()` + maxrss_mb; keys in docs/daemon.md) are written
as JSON to ``--stats FILE`` and, when ``log.path`` is set, to ``rtd-stats.json`` next to the log.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
from pathlib import Path

STATS_NAME = "rtd-stats.json"

from vehicle.params import ConfigError


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="rtd", description="region-tracking control daemon (MAVLink)")
    ap.add_argument("--config", required=True, help="daemon configuration (TOML)")
    ap.add_argument("--check", action="store_true", help="validate the configuration and exit")
    ap.add_argument("--stats", metavar="FILE", default=None,
                    help="write the end-of-run statistics as JSON to FILE at exit (atomic)")
    return ap


def _finite(v):
    """JSON without NaN/inf: non-finite numbers become null."""
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def write_stats(path: str | Path, stats: dict) -> None:
    """`stats` as JSON at `path`: written to a temporary file in the same folder, then renamed."""
    p = Path(path)
    tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(_finite(stats), indent=2, sort_keys=True, allow_nan=False) + "\n")
    os.replace(tmp, p)


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    from daemon.config import load_config
    try:
        cfg = load_config(args.config)
    except ConfigError as e:
        sys.stderr.write(f"rtd: configuration error: {e}\n")
        return 2
    from runtime import events
    events.configure(cfg.log.format, cfg.log.level)
    try:
        return _run(args, cfg)
    finally:
        events.shutdown()        # flush the event queue (bounded wait: a blocked stderr cannot hold us)


def _run(args, cfg) -> int:
    if args.check:
        from daemon.params import overlay_lines
        sys.stderr.write(f"rtd: configuration ok: {args.config}\n")
        for line in overlay_lines(cfg):            # the parameter overlay (params.state_file), if any
            sys.stderr.write(f"rtd: {line}\n")
        from allocation.envelope import current_envelope
        import numpy as np
        available = np.ones(cfg.vehicle.thrusters.count, dtype=bool)
        available[[i - 1 for i in cfg.failed_thrusters]] = False
        if cfg.failed_thrusters:
            sys.stderr.write(f"rtd: failed thrusters (controller.failed_thrusters, dropped from the "
                             f"allocation): {', '.join(f'T{i}' for i in cfg.failed_thrusters)}\n")
        env = current_envelope(cfg.vehicle, available=available)   # the largest steady current held
        ax = env.axes
        sys.stderr.write(f"rtd: current envelope ({env.margin:.0%} thrust margin), body frame, m/s: "
                         f"surge +{ax['+x']:.2f}/-{ax['-x']:.2f}, sway +{ax['+y']:.2f}/-{ax['-y']:.2f}, "
                         f"heave down {ax['+z']:.2f}/up {ax['-z']:.2f}; any horizontal heading "
                         f"{env.horizontal_min:.2f} (worst at {env.horizontal_min_deg:g} deg)\n")
        return 0
    from daemon.loop import Daemon
    try:
        d = Daemon.from_config(cfg)
    except ConfigError as e:
        sys.stderr.write(f"rtd: configuration error: {e}\n")
        return 2
    signal.signal(signal.SIGTERM, d.stop)
    signal.signal(signal.SIGINT, d.stop)
    try:
        signal.signal(signal.SIGHUP, d.stop)
    except (AttributeError, ValueError):
        pass
    rc = d.run()
    targets = ([Path(args.stats)] if args.stats else []) + ([Path(cfg.log.path).parent / STATS_NAME] if cfg.log.path else [])
    for t in dict.fromkeys(p.resolve() for p in targets):
        try:
            write_stats(t, d.final_stats or d.counters())
        except OSError as e:
            sys.stderr.write(f"rtd: cannot write statistics {t}: {e.strerror or e}\n")   # exit status unchanged
    return rc


if __name__ == "__main__":
    sys.exit(main())
