"""`rtctl`: operator CLI of rtd, a MAVLink client on the daemon's GCS link (docs/operating.md).

    rtctl status  [--connect URL] [--json] [--timeout S]   one screen (or one JSON object); exit 0/1/2
    rtctl watch   [--connect URL] [--interval S] [--count N] [--duration S]   live view (rich)
    rtctl arm     [--connect URL] [--force] [--timeout S]  COMMAND_LONG ARM_DISARM, waits for COMMAND_ACK
    rtctl disarm  [--connect URL] [--timeout S]
    rtctl plot DIR|LOG.npz|RUN.tlog                         figures of a run's log (same as rt-sitl plot), or
                                                            the funnel figures of rtd's telemetry in a .tlog
    rtctl mission upload FILE [--frame F] [--connect URL]   QGC .plan or WPL 110 file, MAVLink mission protocol
    rtctl mission show [--connect URL] [--save FILE]        the mission rtd holds (and its current item)
    rtctl goto X Y Z [YAW] [--frame F] [--connect URL]      guided target (m, yaw rad; F ned or armed_pose)
    rtctl hold [--connect URL]                              hold where the vehicle is (NAV_LOITER_UNLIM)

URL: --connect (alias --url), else --config RTD.toml (its [links] gcs), else $RTCTL_CONNECT, else
udpout:127.0.0.1:14551 (rtd's documented GCS endpoint on the same machine).
MAVLink 2 signing (rtd with [signing] key_file): --signing-key FILE, else $RTCTL_SIGNING_KEY (a file path).

Exit status: status: 0 inside all boundaries under control (armed, law running, distance inside the shell,
|yaw error| inside its funnel), 1 a boundary violated / fail-safe / disarmed / law not run yet, 2 rtd not
reachable. arm/disarm/hold: 0 ACCEPTED, 1 refused (any other MAV_RESULT), 2 no ACK. mission upload: 0 ACCEPTED,
1 refused (MAV_MISSION_RESULT printed) or a bad file, 2 no answer. goto: 0 echoed by rtd, 1 not (refused). watch: 0 (Ctrl-C, --count,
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
    p = sub.add_parser("mission", help="upload / show the mission (MAVLink mission protocol)")
    msub = p.add_subparsers(dest="mission_cmd", required=True)
    q = msub.add_parser("upload", help="upload a QGC .plan (JSON) or QGC WPL 110 waypoint file")
    _add_link_args(q, 10.0)
    q.add_argument("file", type=Path)
    q.add_argument("--int-xy-scale", type=float, default=None, metavar="K",
                   help="MISSION_ITEM_INT x/y per metre for local frames (default 1e4, the spec; rtd's "
                        "mission.int_xy_scale must match)")
    q.add_argument("--frame", choices=("ned", "armed_pose"), default=None,
                   help="fly the file's local items in this frame: ned (MAV_FRAME_LOCAL_NED) or armed_pose "
                        "(MAV_FRAME_LOCAL_FRD: x forward, y right, z down from the pose at rtd's last arm); "
                        "default: each item's frame as the file gives it")
    q.set_defaults(func=cmd_mission_upload)
    q = msub.add_parser("show", help="download and print the mission rtd holds")
    _add_link_args(q, 10.0)
    q.add_argument("--save", type=Path, default=None, metavar="FILE", help="also write it as a WPL 110 file")
    q.add_argument("--json", action="store_true")
    q.set_defaults(func=cmd_mission_show)
    p = sub.add_parser("goto", help="guided target: SET_POSITION_TARGET_LOCAL_NED (x y z in m NED, yaw in rad)")
    _add_link_args(p)
    for k in ("x", "y", "z"):
        p.add_argument(k, type=float)
    p.add_argument("yaw", type=float, nargs="?", default=None, help="yaw in rad (default: keep the heading)")
    p.add_argument("--frame", choices=("ned", "armed_pose"), default="ned",
                   help="ned (default): x north, y east, z down, yaw from north; armed_pose (MAV_FRAME_LOCAL_FRD): "
                        "x forward, y right, z down from the pose at rtd's last arm, yaw from the heading then")
    p.set_defaults(func=cmd_goto)
    p = sub.add_parser("hold", help="hold where the vehicle is (COMMAND_LONG MAV_CMD_NAV_LOITER_UNLIM)")
    _add_link_args(p)
    p.set_defaults(func=cmd_hold)
    p = sub.add_parser("plot", help="figures of a run directory (log.npz, summary.json) or of an rtd per-tick "
                                     "log file, as rt-sitl plot; of a .tlog: the funnel figures of rtd's telemetry")
    p.add_argument("dir", type=Path, metavar="DIR|LOG.npz|RUN.tlog")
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


def _say(texts):
    for t in texts:
        print(f"  rtd says: {t}")


def cmd_mission_upload(args) -> int:
    from rtctl.client import upload_mission
    from wire.mission_file import MissionFileError, read_mission
    from wire.mission import FRAME_BY_NAME, frame_name, in_frame
    try:
        items = read_mission(args.file)
    except MissionFileError as e:
        _err(f"mission upload: {e}")
        return 1
    if args.frame is not None:
        items = in_frame(items, FRAME_BY_NAME[args.frame])
    url = _url(args)
    try:
        if args.int_xy_scale is not None:
            from rtctl.client import DaemonClient
            from wire.mission import MissionClient
            with DaemonClient(url, **_target(args)) as c:
                c.pump(0.2)
                out = MissionClient(c.link, c.target_system, c.target_component, recv=c.pump,
                                    int_xy_scale=args.int_xy_scale).upload(items, timeout=args.timeout)
                texts = [t.text for t in c.snap.statustexts]
        else:
            out, texts = upload_mission(url, items, args.timeout, **_target(args))
    except Unreachable as e:
        _err(f"mission upload: {e}")
        return 2
    for line in out.log:
        print("  " + line)
    _say(texts)
    if out.result is None:
        _err(f"mission upload: no MISSION_ACK from rtd at {url} within {args.timeout:g} s")
        return 2
    frames = ", ".join(sorted({frame_name(it.frame) for it in items if it.is_nav}))
    print(f"mission upload: {len(items)} items ({frames}) from {args.file}: "
          f"{out.result_name.removeprefix('MAV_MISSION_')} ({out.elapsed_s * 1000:.0f} ms)")
    return 0 if out.result == 0 else 1


def cmd_mission_show(args) -> int:
    from rtctl.client import download_mission
    from wire.mission_file import write_wpl
    from wire.mission import STATE_NAMES, frame_name
    try:
        out, cur = download_mission(_url(args), args.timeout, **_target(args))
    except Unreachable as e:
        _err(f"mission show: {e}")
        return 2
    if out.result is None:
        _err("mission show: no answer from rtd")
        return 2
    state = None if cur is None else STATE_NAMES.get(cur.mission_state, str(cur.mission_state))
    if args.json:
        print(json.dumps({"items": [dict(it.__dict__, frame_name=frame_name(it.frame)) for it in out.items],
                          "current": None if cur is None else cur.seq, "state": state}, indent=2,
                         default=_json_default))
    else:
        print(f"mission: {len(out.items)} items" + ("" if cur is None else f", current {cur.seq}, {state}"))
        for it in out.items:
            mark = ">" if cur is not None and it.seq == cur.seq else " "
            print(f" {mark}{it.seq:3d}  cmd {it.command:3d}  frame {it.frame:2d} {frame_name(it.frame):10s}  "
                  f"x {it.x:9.3f}  y {it.y:9.3f}  "
                  f"z {it.z:8.3f}  p1 {it.param1:g}  p2 {it.param2:g}  p4 {it.param4:g}")
    if args.save:
        args.save.write_text(write_wpl(out.items))
    return 0


def cmd_goto(args) -> int:
    from rtctl.client import goto
    from wire.mission import FRAME_BY_NAME
    try:
        echo, texts = goto(_url(args), args.x, args.y, args.z, args.yaw, args.timeout,
                           frame=FRAME_BY_NAME[args.frame], **_target(args))
    except Unreachable as e:
        _err(f"goto: {e}")
        return 2
    _say(texts)
    if echo is None:
        _err("goto: rtd did not take the target (no POSITION_TARGET_LOCAL_NED echo; see rtd's text above)")
        return 1
    where = "m NED" if args.frame == "ned" else "m from the arm pose (forward, right, down)"
    print(f"goto: target ({echo.x:.3f}, {echo.y:.3f}, {echo.z:.3f}) {where}"
          + ("" if args.yaw is None else f", yaw {echo.yaw:.3f} rad") + " accepted by rtd")
    return 0


def cmd_hold(args) -> int:
    from rtctl.client import command
    from wire.mavlink import M
    try:
        o = command(_url(args), M.MAV_CMD_NAV_LOITER_UNLIM, timeout=args.timeout, **_target(args))
    except Unreachable as e:
        _err(f"hold: {e}")
        return 2
    _say(o.texts)
    name = o.result_name.removeprefix("MAV_RESULT_")
    print(f"hold: {name} by rtd ({o.elapsed_s * 1000:.0f} ms)")
    return 0 if o.result == 0 else 1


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


def _plot_tlog(target: Path) -> int:
    """Funnel figures of a .tlog into FILE-figures/ next to it."""
    try:
        from analysis.plot import plot_tlog     # lazily: matplotlib only when plotting
    except ImportError as e:
        _err(f"plot: needs matplotlib (pip install 'region-tracking[plot]'): {e}")
        return 1
    try:
        paths = plot_tlog(target, target.with_name(target.stem + "-figures"))
    except (OSError, ValueError) as e:
        _err(f"plot: {target}: {e}")
        return 1
    for p in paths:
        print(p)
    return 0


def cmd_plot(args) -> int:
    target = args.dir
    if target.suffix == ".tlog":
        if not target.is_file():
            _err(f"plot: {target} not found")
            return 1
        return _plot_tlog(target)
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
