"""`rtd --config FILE.toml [--stats FILE.json]`: the region-tracking control daemon.

`rtd --config FILE --check` validates the configuration and says what the daemon will read, drive and
verify. `rtd --config FILE --setup-autopilot` sets an ArduPilot autopilot up for the rc_override output
(SERVOn_FUNCTION -> RCIN passthrough, MAV_GCS_SYSID -> rc_override.system_id), recording the old values
in rc_override.backup_file; `--restore-autopilot` puts them back. Both talk to links.vehicle and exit
(0 done, 1 failed with the reason on stderr).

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
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--setup-autopilot", action="store_true",
                   help="ArduPilot + rc_override: set the RC passthrough and GCS sysid parameters (old values "
                        "recorded in rc_override.backup_file), then exit")
    g.add_argument("--restore-autopilot", action="store_true",
                   help="put back the autopilot parameters recorded by --setup-autopilot, then exit")
    ap.add_argument("--timeout", type=float, default=10.0,
                    help="--setup/--restore-autopilot: seconds to wait for the autopilot (default 10)")
    return ap


def check_report(cfg) -> list[str]:
    """What `rtd --check` says about a valid configuration: source, outputs, what is verified on the
    autopilot before an arm, the breach policy."""
    lines = [f"odometry: {cfg.odometry.source} on links.vehicle {cfg.links.vehicle}"]
    if cfg.odometry.source == "ardupilot":
        lines.append(f"  requests ATTITUDE_QUATERNION (31) + LOCAL_POSITION_NED (32) at {cfg.stream_rate_hz:g} Hz "
                     "(MAV_CMD_SET_MESSAGE_INTERVAL), joined by time_boot_ms "
                     f"(+-{cfg.odometry.join_tolerance_ms} ms); ArduPilot dialect on the vehicle link")
    lines.append(f"output: {cfg.output}")
    n = cfg.vehicle.thrusters.count
    if "rc_override" in cfg.outputs:
        rc = cfg.rc_override
        outs = rc.outputs_for(n)
        lines.append(f"  RC_CHANNELS_OVERRIDE from system {rc.system_id}: thruster i -> RC channel "
                     + ", ".join(f"T{i + 1}:ch{c}" for i, c in enumerate(rc.channels)))
        from daemon.outputs import pwm_curve_for
        lines.append(f"  PWM from thrust through {pwm_curve_for(cfg.vehicle)[1]}")
        if rc.verify_params:
            lines.append("  verified on the autopilot before an arm: "
                         + ", ".join(f"SERVO{o}_FUNCTION = {50 + c}" for o, c in zip(outs, rc.channels))
                         + f", MAV_GCS_SYSID (or SYSID_MYGCS) = {rc.system_id}; autopilot armed (HEARTBEAT)")
        else:
            lines.append("  rc_override.verify_params = false: the autopilot's parameters are NOT verified")
    lines.append(f"reference: {cfg.reference_table.get('type')} frame "
                 f"{cfg.reference_table.get('frame', 'paper' if cfg.reference_table.get('type') == 'paper_dubins' else 'ned')}"
                 + ("; arm refused outside the funnels" if cfg.arming.check_funnel else "; funnel NOT checked at arm"))
    s = cfg.safety
    lines.append(f"breach policy: {s.breach_policy} after {s.breach_grace_s:g} s outside; divergence guard "
                 f"{s.divergence_window_s:g} s, {100 * s.divergence_saturation:g} % saturated, +{s.divergence_growth_m:g} m")
    return lines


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


def _backup_path(cfg, config_path: str) -> Path:
    p = Path(cfg.rc_override.backup_file)
    return p if p.is_absolute() else Path(config_path).resolve().parent / p


def _autopilot_tool(args, cfg) -> int:
    from daemon.ardupilot import SetupError, restore_autopilot, setup_autopilot
    from daemon.assemble import open_link
    try:
        link = open_link(cfg, "vehicle")
    except ConfigError as e:
        sys.stderr.write(f"rtd: configuration error: {e}\n")
        return 2
    try:
        fn = setup_autopilot if args.setup_autopilot else restore_autopilot
        for line in fn(cfg, link, _backup_path(cfg, args.config), timeout_s=args.timeout):
            sys.stderr.write(f"rtd: {line}\n")
        return 0
    except (SetupError, OSError) as e:
        sys.stderr.write(f"rtd: {'setup' if args.setup_autopilot else 'restore'} failed: {e}\n")
        return 1
    finally:
        link.close()


def _run(args, cfg) -> int:
    if args.check:
        from daemon.params import overlay_lines
        sys.stderr.write(f"rtd: configuration ok: {args.config}\n")
        for line in overlay_lines(cfg):            # the parameter overlay (params.state_file), if any
            sys.stderr.write(f"rtd: {line}\n")
        for line in check_report(cfg):
            sys.stderr.write(f"rtd:   {line}\n")
        return 0
    if args.setup_autopilot or args.restore_autopilot:
        return _autopilot_tool(args, cfg)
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
