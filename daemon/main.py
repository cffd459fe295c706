"""`rtd --config FILE.toml`: the region-tracking control daemon.

Exit status: 0 after a clean stop (SIGTERM/SIGINT: neutral thrust sent first), 2 for a configuration
error (message names the key, no traceback), 1 if the loop gave up after repeated internal errors.
"""
from __future__ import annotations

import argparse
import signal
import sys

from vehicle.params import ConfigError


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="rtd", description="region-tracking control daemon (MAVLink)")
    ap.add_argument("--config", required=True, help="daemon configuration (TOML)")
    ap.add_argument("--check", action="store_true", help="validate the configuration and exit")
    return ap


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
        sys.stderr.write(f"rtd: configuration ok: {args.config}\n")
        return 0
    from daemon.loop import Daemon
    try:
        d = Daemon(cfg)
    except ConfigError as e:
        sys.stderr.write(f"rtd: configuration error: {e}\n")
        return 2
    signal.signal(signal.SIGTERM, d.stop)
    signal.signal(signal.SIGINT, d.stop)
    try:
        signal.signal(signal.SIGHUP, d.stop)
    except (AttributeError, ValueError):
        pass
    return d.run()


if __name__ == "__main__":
    sys.exit(main())
