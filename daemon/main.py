"""`rtd --config FILE.toml [--stats FILE.json]`: the region-tracking control daemon.

`rtd --config FILE --check` validates the configuration and says what the daemon will read, drive and
verify. `rtd --config FILE --setup-autopilot` sets an ArduPilot autopilot up for the rc_override output
(SERVOn_FUNCTION -> RCIN passthrough, MAV_GCS_SYSID -> rc_override.system_id), recording the old values
in rc_override.backup_file; `--restore-autopilot` puts them back. Both talk to links.vehicle and exit
(0 done, 1 failed with the reason on stderr).

Exit status (`Exit`; docs/daemon.md, *Faults and exits*):

* 0 after a clean stop (SIGTERM/SIGINT/SIGHUP: neutral thrust sent first), also when stopped while
  still waiting for a link;
* 1 if the loop gave up after repeated internal errors (or an unexpected error at start);
* 2 for a configuration error (message names the key, no traceback; also a second rtd for a vehicle link
  or CAN bus another one drives, naming its pid): systemd does not restart into the same error;
* 3 when a link could not be opened within ``links.open_retry_s`` (retried every second meanwhile, each
  failure reported as event ``link_unavailable`` and as STATUSTEXT on the links that did open): a device
  that is late at boot; systemd restarts rtd.

Exit is bounded whatever stderr does: the event writer never holds what interpreter shutdown waits on,
and when it cannot flush within EXIT_FLUSH_S (stderr blocked) rtd leaves with ``os._exit``.

At exit the end-of-run statistics (`Daemon.counters()` + maxrss_mb; keys in docs/daemon.md) are written
as JSON to ``--stats FILE`` and, when ``log.path`` is set, to ``rtd-stats.json`` next to the log.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import os
import re
import signal
import sys
import time
from enum import IntEnum
from pathlib import Path

from vehicle.params import ConfigError

STATS_NAME = "rtd-stats.json"
EXIT_FLUSH_S = 1.0          # at most this long to flush the event lines at exit
RETRY_INTERVAL_S = 1.0      # a link that cannot be opened is tried again this often

log = logging.getLogger("rtd")


class Exit(IntEnum):
    OK = 0
    INTERNAL = 1
    CONFIG = 2
    UNAVAILABLE = 3


def one_line(text: str) -> str:
    """`text` as one printable line: control characters (a newline in a quoted TOML key, ...) escaped."""
    return re.sub(r"[\x00-\x1f\x7f]", lambda m: f"\\x{ord(m.group()):02x}", str(text))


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
    lines.extend(position_report(cfg))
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


def position_report(cfg) -> list[str]:
    """`--check`'s lines on the streams and the position-outage rule (docs/daemon.md, *Position outage*)."""
    s = cfg.safety
    out = []
    if cfg.split:
        out.append(f"  split streams: attitude + rates from ATTITUDE_QUATERNION (31), the tick's stream, stale after "
                   f"safety.freshness_timeout_s = {s.freshness_timeout_s:g} s; position + velocity from ODOMETRY "
                   f"(331, q[0] = NaN)")
    if not cfg.outage_rule:
        return out
    e, rate = cfg.estimator, cfg.position_rate_hz
    limit = (f"{cfg.position_limit_m:.3f} m (estimator.max_position_uncertainty_m"
             + (" = 0: the final outer radius)" if e.max_position_uncertainty_m == 0 else ")"))
    src = "odometry.rate_hz" if cfg.odometry.rate_hz > 0 else "odometry.rate_hz = 0: assumed " + (
        "odometry.stream_rate_hz" if cfg.odometry.source == "ardupilot" else "loop.rate_hz")
    warn = cfg.position_warn_m
    out.append(f"position outage: guarantee not assured (a warning, dead reckoning on) when the estimate's "
               f"3 sqrt(P_00) exceeds {warn:.3f} m (the final shell's margin), lost (fail-safe) above {limit}; from "
               f"the steady state at {rate:g} Hz ({src}) that allows {cfg.outage_allowance_s(warn):.2f} s and "
               f"{cfg.outage_allowance_s():.2f} s without a position sample")
    if not cfg.split:
        out.append(f"  joined stream: a message older than safety.freshness_timeout_s = {s.freshness_timeout_s:g} s "
                   f"is stale too (it carries the attitude), whichever comes first")
    return out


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


def check_warnings(cfg) -> list[str]:
    """What `--check` warns about in a valid configuration (no signing key: anyone can command rtd)."""
    out = []
    if not cfg.signing.enabled:
        where = f"links.gcs ({cfg.links.gcs})" if cfg.links.gcs else f"links.vehicle ({cfg.links.vehicle})"
        out.append(f"no [signing] key_file: anyone who can reach {where} can arm and command rtd "
                   f"(MAVLink 2 signing: docs/daemon.md, Security)")
    elif cfg.signing.allow_unsigned:
        out.append(f"signing.allow_unsigned accepts {', '.join(cfg.signing.allow_unsigned)} unsigned")
    return out


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    from daemon.config import load_config
    try:
        cfg = load_config(args.config)
    except ConfigError as e:
        sys.stderr.write(f"rtd: configuration error: {one_line(e)}\n")
        return Exit.CONFIG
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
        field = current_envelope(cfg.vehicle, margin=FIELD_ENVELOPE_MARGIN, available=available)
        sys.stderr.write(f"rtd: current to plan with ({field.margin:.0%} thrust margin: room for the law, model "
                         f"error and gusts; where ODIN's measured runs start to leave the shell), any heading "
                         f"{field.horizontal_min:.2f} m/s\n")
        sys.stderr.write(f"rtd: {cfg.reference_limits.line()}\n")      # tracking.feasibility
        if cfg.reference_note:
            sys.stderr.write(f"rtd: {cfg.reference_note}\n")
        if cfg.rate_note:                          # loop.rate_rule = "widen": the band the guarantee is
            sys.stderr.write(f"rtd: {cfg.rate_note}\n")
        for line in check_report(cfg):
            sys.stderr.write(f"rtd:   {line}\n")
        for w in check_warnings(cfg):
            sys.stderr.write(f"rtd: warning: {w}\n")
        return Exit.OK
    from runtime import events
    events.configure(cfg.log.format, cfg.log.level)
    if cfg.rate_note:               # loop.rate_rule = "widen": the funnels rtd keeps are the widened ones
        from runtime.events import event
        event(log, "band_widened", logging.WARNING, note=cfg.rate_note, rho_inf1=cfg.boundaries.rho_inf1,
              rho_inf2=cfg.boundaries.rho_inf2)
    rc = Exit.INTERNAL
    try:
        rc = _run(args, cfg)
    except Exception as e:          # never a traceback on a possibly blocked stderr: one event, exit 1
        from runtime.events import event
        event(log, "fatal", logging.ERROR, error=f"{type(e).__name__}: {e}")
    finally:
        flushed = events.shutdown(EXIT_FLUSH_S)
    if not flushed:                 # the writer is stuck on a blocked stderr: leave without waiting for it
        os._exit(int(rc))
    return int(rc)


class _Stop:
    """Signal handler target until the Daemon exists (then the Daemon's own `stop`)."""

    def __init__(self):
        self.requested = False
        self.target = None

    def __call__(self, *_):
        self.requested = True
        if self.target is not None:
            self.target()


def _install_signals(stop: _Stop) -> None:
    for name in ("SIGTERM", "SIGINT", "SIGHUP"):
        sig = getattr(signal, name, None)
        if sig is not None:
            try:
                signal.signal(sig, stop)
            except ValueError:      # not the main thread (tests calling main in a thread)
                pass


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


#: the envelope's margin for planning a dive (docs/vehicle.md, "Current envelope": with ODIN's 40 % model
#: error and the paper's gusts, seeds 0-9 start to leave the shell at 0.8 m/s NED, where this margin puts it)
FIELD_ENVELOPE_MARGIN = 0.5


def _run(args, cfg) -> int:
    if args.setup_autopilot or args.restore_autopilot:
        return _autopilot_tool(args, cfg)
    from daemon.instance import InstanceLocks, instance_keys
    from runtime.events import event, line
    stop = _Stop()
    _install_signals(stop)
    try:
        locks = InstanceLocks().acquire(instance_keys(cfg))
    except ConfigError as e:
        line(f"rtd: configuration error: {one_line(e)}")
        return Exit.CONFIG
    try:
        d = _open_with_retry(cfg, stop)
        if isinstance(d, int):
            return d
        stop.target = d.stop
        if stop.requested:
            d.stop()
        rc = d.run()
        targets = ([Path(args.stats)] if args.stats else []) + ([Path(cfg.log.path).parent / STATS_NAME] if cfg.log.path else [])
        for t in dict.fromkeys(p.resolve() for p in targets):
            try:
                write_stats(t, d.final_stats or d.counters())
            except OSError as e:                # exit status unchanged
                event(log, "stats_not_written", logging.ERROR, path=str(t), error=e.strerror or str(e))
                line(f"rtd: cannot write statistics {t}: {e.strerror or e}")
        return rc
    finally:
        locks.release()


def _open_with_retry(cfg, stop: _Stop):
    """The Daemon on the links and outputs of `cfg`, or an exit status: CONFIG for a configuration error,
    OK when stopped while waiting, UNAVAILABLE when a link did not open within links.open_retry_s."""
    from daemon.assemble import LinkUnavailable, open_link
    from daemon.loop import Daemon
    from daemon.safety import SEV_WARNING
    from runtime.events import event, line
    from wire.mavlink import statustexts
    give_up = time.monotonic() + cfg.links.open_retry_s
    attempts = 0
    last_reason = None
    while True:
        try:
            d = Daemon.from_config(cfg)
        except LinkUnavailable as e:
            attempts += 1
            left = give_up - time.monotonic()
            if e.reason != last_reason:
                event(log, "link_unavailable", logging.WARNING, key=f"links.{e.key}", reason=e.reason,
                      attempts=attempts, retry_for_s=round(max(0.0, left), 1))
                last_reason = e.reason
            if left <= 0:
                event(log, "giving_up", logging.ERROR, reason=f"links.{e.key} did not open", error=e.reason,
                      attempts=attempts, exit=int(Exit.UNAVAILABLE))
                line(f"rtd: {e} (tried {attempts} times in {cfg.links.open_retry_s:g} s)")
                return Exit.UNAVAILABLE
            # tell the links that do open (no thrust command goes anywhere meanwhile), then wait
            others = [k for k in ("vehicle", "gcs") if k != e.key and getattr(cfg.links, k)]
            opened = []
            for k in others:
                try:
                    opened.append(open_link(cfg, k))
                except ConfigError:
                    pass
            text = f"rtd: links.{e.key} cannot open, retrying: {e.reason}"
            end = time.monotonic() + min(RETRY_INTERVAL_S, max(0.0, left))
            try:
                while not stop.requested and time.monotonic() < end:
                    for lk in opened:
                        lk.read()                   # udpin: learn the peers to tell
                    time.sleep(min(0.1, max(0.0, end - time.monotonic())))
                for lk in opened:                   # once per attempt
                    for m in statustexts(SEV_WARNING, text, attempts % 65535 + 1):
                        lk.send(m)
            finally:
                for lk in opened:
                    lk.close()
            if stop.requested:
                event(log, "stopped", reason="signal while waiting for a link", attempts=attempts)
                return Exit.OK
            continue
        except ConfigError as e:
            line(f"rtd: configuration error: {one_line(e)}")
            return Exit.CONFIG
        if attempts:
            event(log, "link_available", attempts=attempts)
        return d


if __name__ == "__main__":
    sys.exit(main())
