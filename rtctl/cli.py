"""`rtctl`: operator CLI of rtd, a MAVLink client on the daemon's GCS link (docs/operating.md).

    rtctl status  [--connect URL] [--json] [--timeout S]   one screen (or one JSON object); exit 0/1/2
    rtctl watch   [--connect URL] [--interval S] [--count N] [--duration S]   live view (rich)
    rtctl arm     [--connect URL] [--force] [--timeout S]  COMMAND_LONG ARM_DISARM, waits for COMMAND_ACK
    rtctl disarm  [--connect URL] [--timeout S]
    rtctl plot DIR|LOG.npz                                  figures of a run's log (same as rt-sitl plot)

URL: --connect (alias --url), else --config RTD.toml (its [links] gcs), else $RTCTL_CONNECT, else
udpout:127.0.0.1:14551 (rtd's documented GCS endpoint on the same machine).
MAVLink 2 signing (rtd with [signing] key_file): --signing-key FILE, else $RTCTL_SIGNING_KEY (a file path).

Exit status: status: 0 inside all boundaries under control (armed, law running, distance inside the shell,
|yaw error| inside its funnel), 1 a boundary violated / fail-safe / disarmed / law not run yet, 2 rtd not
reachable. arm/disarm: 0 ACCEPTED, 1 refused (any other MAV_RESULT), 2 no ACK. watch: 0 (Ctrl-C, --count,
--duration), 2 if no telemetry ever arrived. plot: 0, 1 on error.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from rtctl.client import (DEFAULT_URL, ENV_KEY, ENV_URL, Unreachable, arm_disarm, default_url, fetch_snapshot,
                          signing_key, url_from_config)


def _json_default(o):
    return str(o)


def _add_link_args(p, timeout: float | None = 3.0):
    p.add_argument("--connect", "--url", dest="connect", metavar="URL", default=None,
                   help=f"rtd's GCS link as a pymavlink URL (default: ${ENV_URL} or {DEFAULT_URL})")
    p.add_argument("--config", metavar="RTD.toml", default=None,
                   help="take the URL from an rtd configuration's [links] gcs")
    p.add_argument("--system", type=int, default=1, help="rtd's MAVLink system id (links.source_system)")
    p.add_argument("--component", type=int, default=191, help="rtd's component id (links.source_component)")
    p.add_argument("--signing-key", metavar="FILE", default=None,
                   help=f"MAVLink 2 signing key file (64 hex characters or a passphrase; default ${ENV_KEY})")
    if timeout is not None:
        p.add_argument("--timeout", type=float, default=timeout, metavar="S",
                       help=f"seconds to wait for rtd (default {timeout:g})")


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="rtctl", description="operator CLI of the region-tracking daemon rtd",
                                 epilog="exit status and JSON keys: docs/operating.md")
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("status", help="one status screen (or --json); exit 0 inside, 1 attention, 2 unreachable")
    _add_link_args(p)
    p.add_argument("--json", action="store_true", help="one JSON object on stdout (keys: docs/operating.md)")
    p.set_defaults(func=cmd_status)
    p = sub.add_parser("watch", help="live status (Ctrl-C to leave)")
    _add_link_args(p, None)
    p.add_argument("--interval", type=float, default=0.5, metavar="S", help="refresh period (default 0.5 s)")
    p.add_argument("--count", type=int, default=None, metavar="N", help="stop after N refreshes")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    p.set_defaults(func=cmd_watch)
    p = sub.add_parser("arm", help="arm rtd (COMMAND_LONG ARM_DISARM, waits for COMMAND_ACK)")
    _add_link_args(p)
    p.add_argument("--force", action="store_true",
                   help="arm even if odometry is not (yet) healthy: neutral until it is (param2 21196)")
    p.set_defaults(func=cmd_arm, arm=True)
    p = sub.add_parser("disarm", help="disarm rtd: neutral thrust")
    _add_link_args(p)
    p.set_defaults(func=cmd_arm, arm=False, force=False)
    p = sub.add_parser("plot", help="figures of a run directory (log.npz, summary.json) or of an rtd per-tick "
                                     "log file, as rt-sitl plot")
    p.add_argument("dir", type=Path, metavar="DIR|LOG.npz")
    p.set_defaults(func=cmd_plot)
    return ap


def _err(msg: str):
    sys.stderr.write(f"rtctl: {msg}\n")


def _url(args) -> str:
    if args.connect:
        return args.connect
    if args.config:
        return url_from_config(args.config)
    return default_url()


def _target(args) -> dict:
    return {"target_system": args.system, "target_component": args.component,
            "signing_key": signing_key(args.signing_key)}


def cmd_status(args) -> int:
    from rtctl.status import build_status, status_text, unreachable_status
    url = _url(args)
    try:
        snap = fetch_snapshot(url, args.timeout, **_target(args))
    except Unreachable as e:
        _err(str(e))
        if args.json:
            print(json.dumps(unreachable_status(url, str(e)), indent=2))
        return 2
    st = build_status(snap)
    if args.json:
        print(json.dumps(st, indent=2, default=_json_default, allow_nan=False))
    else:
        print(status_text(st))
    return st["exit_code"]


def cmd_watch(args) -> int:
    from rtctl.watch import watch
    if args.interval <= 0:
        _err("--interval must be > 0")
        return 2
    return watch(_url(args), args.interval, args.count, args.duration, **_target(args))


def cmd_arm(args) -> int:
    url = _url(args)
    what = "arm" if args.arm else "disarm"
    try:
        o = arm_disarm(url, args.arm, args.force, args.timeout, **_target(args))
    except Unreachable as e:
        _err(f"{what}: {e}")
        return 2
    ok = o.result == 0
    name = o.result_name.removeprefix("MAV_RESULT_")
    line = f"{what}: {name} by rtd at {url} ({o.elapsed_s * 1000:.0f} ms, {o.attempts} attempt(s))"
    print(line)
    for t in o.texts:
        print(f"  rtd says: {t}")
    if o.heartbeat is not None:
        hb = o.heartbeat
        armed = bool(hb.base_mode & 128)
        from rtctl.status import MAV_STATES, mode_name
        print(f"  now: {'armed' if armed else 'disarmed'}, mode {mode_name(hb.custom_mode)}, "
              f"system_status {MAV_STATES.get(hb.system_status, hb.system_status)}")
    if not ok:
        hint = " (odometry not healthy yet? see the text above; --force arms with neutral until it is)" \
            if args.arm and name == "TEMPORARILY_REJECTED" else ""
        _err(f"{what} refused: {name}{hint}")
        return 1
    return 0


def _plot_dir(target: Path) -> Path:
    """A run directory for `target`: itself, or for an rtd per-tick log FILE.npz (``[log] path``) the
    directory FILE-figures/ next to it, holding log.npz as a link to (or copy of) the file."""
    if target.is_dir() or target.suffix != ".npz":
        return target
    d = target.with_name(target.stem + "-figures")
    d.mkdir(exist_ok=True)
    link = d / "log.npz"
    if link.is_symlink() or link.exists():
        link.unlink()
    try:
        link.symlink_to(target.resolve())
    except OSError:
        import shutil
        shutil.copyfile(target, link)
    return d


def cmd_plot(args) -> int:
    target = args.dir
    if not (target / "log.npz").exists() and not (target.is_file() and target.suffix == ".npz"):
        _err(f"plot: {target / 'log.npz'} not found (give a run directory of rt-sitl run / rt-sitl demo, "
             f"or an rtd per-tick log file .npz)")
        return 1
    try:
        from analysis.plot import plot_run     # lazily: matplotlib only when plotting
    except ImportError as e:
        _err(f"plot: needs matplotlib (pip install 'region-tracking[plot]'): {e}")
        return 1
    try:
        paths = plot_run(_plot_dir(target))
    except (OSError, ValueError, KeyError) as e:
        _err(f"plot: {target}: {e}")
        return 1
    for p in paths:
        print(p)
    return 0


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ValueError as e:       # --config file unreadable, bad URL
        _err(str(e))
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:        # `rtctl status | head`
        import os
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except OSError:
            pass
        return 1


if __name__ == "__main__":
    sys.exit(main())
