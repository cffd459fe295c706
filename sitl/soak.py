"""`rt-sitl soak --duration S`: a lockstep soak of rtd + rt-sitl serve (separate processes, UDP 127.0.0.1)
before a deployment: is anything growing or drifting?

    rt-sitl soak --duration S [--window W] [--out DIR] [--scenario paper|PATH] [--controller blf|a|b]

rtd runs as in `rt-sitl demo` (lockstep clock, auto-arm) but without its per-tick log (which grows by
design); the soak watches it as a ground station would, on rtd's GCS link (RT_FUNNEL telemetry at 50 Hz
of wall time), and reads the resident memory of both processes from /proc. Every W s of simulated time
(default 60: "per minute") one JSON line on stdout:

    {"window": 0, "sim_s": [0.0, 60.0], "wall_s": 14.2, "rtf": 4.2, "rtd_rss_mb": 61.3, "sitl_rss_mb": 70.1,
     "tick_us_p50": 180.0, "tick_us_p99": 420.0, "tick_us_max": 900.0, "ticks": 6000, "tick_deficit": 0,
     "failsafes": 0, "samples": 710}

`tick_us_p50/p99` are over the `tick_us` telemetry samples of the window (the duration of the last tick,
sampled at the telemetry rate), `tick_us_max` is the largest `tick_us_max` (longest tick between two
telemetry messages); `ticks` is rtd's tick count over the window and `tick_deficit` = rate * simulated
time - ticks (lockstep runs one tick per ODOMETRY: anything but ~0 is a missed step). The last line is
``{"summary": {...}}``: RSS first/last/max and growth (MB per hour of wall time, from a least-squares
fit over the windows), tick p99 of the first and last window, the SITL's missing/late commands and
rtd's failsafes, loop errors and log drops, and ``drift``: the list of what moved (empty = flat):
RSS growth beyond `RSS_GROWTH_MB_H`, a last-window tick p99 above `P99_GROWTH` x the first's (and
`P99_MIN_US` more), a tick deficit, missing commands, fail-safes. Exit status 0 when flat, 1 when something drifted.
With --out DIR also DIR/soak.jsonl (the same lines), DIR/rtd.toml, rtd.log, sitl.log, rtd-stats.json.
"""
from __future__ import annotations

import json
import math
import select
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from runtime.procs import ChildProcess, child_env
from wire.mavlink import M, Link, heartbeat
from wire.telemetry import decode_funnel

from sitl.demo import _free_udp_port, daemon_config_for, toml_dumps
from sitl.scenario import load_scenario

TELEMETRY_HZ = 50.0
RSS_GROWTH_MB_H = 20.0       # more than this per hour of wall time (and > 5 MB in all) is a drift
P99_GROWTH = 2.0             # last window's tick p99 above this times the first window's is a drift ...
P99_MIN_US = 500.0           # ... if it also rose by more than this (scheduling noise on a shared CPU)
GCS_LIVE_S = 20.0            # rtd's GCS link must send telemetry within this before the SITL starts
DRAIN_S = 0.3                # after the SITL's END, rtd's telemetry is read this long (the last window's samples)


def rss_mb(pid: int) -> float:
    """Resident set size of `pid` (MB) from /proc; NaN when it is gone."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return math.nan


class Windows:
    """Telemetry samples -> one record per `window_s` of simulated (reference) time. Pure: no I/O."""

    def __init__(self, window_s: float, rate_hz: float):
        self.window_s = float(window_s)
        self.rate_hz = float(rate_hz)
        self.done: list[dict] = []
        self._reset(0.0, None, None)

    def _reset(self, t0: float, ticks0, failsafes0, wall0: float | None = None, t_base: float = 0.0):
        # t0: the window's start on the simulated-time grid; t_base, ticks0, fs0, wall0: the sample the
        # window's differences start from (the last one of the previous window, or the first one)
        self.t0, self.ticks0, self.fs0, self.wall0, self.t_base = t0, ticks0, failsafes0, wall0, t_base
        self.tick_us: list[float] = []
        self.tick_max = 0.0
        self.last = None

    def add(self, tel: dict, wall: float, rss: tuple[float, float]) -> dict | None:
        """One RT_FUNNEL sample at `wall`; returns the window it closed, if any."""
        t, ticks, fs = tel.get("t", math.nan), tel.get("ticks", math.nan), tel.get("failsafes", math.nan)
        if not math.isfinite(t) or not math.isfinite(ticks):
            return None
        if self.ticks0 is None:
            self._reset(math.floor(t / self.window_s) * self.window_s, ticks, fs, wall, t)
        closed = None
        if t >= self.t0 + self.window_s and self.last is not None:
            closed = self._close(rss)
            L = self.last
            self._reset(self.t0 + self.window_s * max(1, math.floor((t - self.t0) / self.window_s)),
                        L["ticks"], L["failsafes"], L["wall"], L["t"])
        for k in ("tick_us",):
            v = tel.get(k, math.nan)
            if math.isfinite(v):
                self.tick_us.append(v)
        m = tel.get("tick_us_max", math.nan)
        if math.isfinite(m):
            self.tick_max = max(self.tick_max, m)
        self.last = {"t": t, "ticks": ticks, "failsafes": fs, "wall": wall}
        return closed

    def _close(self, rss: tuple[float, float]) -> dict:
        last = self.last
        sim = last["t"] - self.t_base
        wall = last["wall"] - self.wall0 if self.wall0 is not None else math.nan
        h = np.asarray(self.tick_us) if self.tick_us else np.full(1, math.nan)
        ticks = int(last["ticks"] - self.ticks0)
        w = {"window": len(self.done), "sim_s": [round(self.t0, 3), round(last["t"], 3)],
             "wall_s": round(wall, 3), "rtf": round(sim / wall, 3) if wall > 0 else math.nan,
             "rtd_rss_mb": round(rss[0], 2), "sitl_rss_mb": round(rss[1], 2),
             "tick_us_p50": round(float(np.percentile(h, 50)), 1),
             "tick_us_p99": round(float(np.percentile(h, 99)), 1), "tick_us_max": round(self.tick_max, 1),
             "ticks": ticks, "tick_deficit": int(round(sim * self.rate_hz)) - ticks,
             "failsafes": int(last["failsafes"] - self.fs0) if math.isfinite(last["failsafes"]) else None,
             "samples": len(self.tick_us)}
        self.done.append(w)
        return w

    def finish(self, rss: tuple[float, float]) -> dict | None:
        """Close the open window (the end of the run) if it has at least two samples."""
        if self.last is None or self.last["t"] <= self.t0 or len(self.tick_us) < 2:
            return None
        return self._close(rss)


def summarize(windows: list[dict], sitl_stats: dict, rtd_stats: dict) -> dict:
    """The soak's verdict over its windows (pure)."""
    s: dict = {"windows": len(windows)}
    if windows:
        rss = np.array([w["rtd_rss_mb"] for w in windows])
        wall = np.cumsum([w["wall_s"] if math.isfinite(w["wall_s"]) else 0.0 for w in windows])
        slope = float(np.polyfit(wall / 3600.0, rss, 1)[0]) if len(windows) >= 3 and wall[-1] > wall[0] else 0.0
        s.update({"rtd_rss_mb_first": windows[0]["rtd_rss_mb"], "rtd_rss_mb_last": windows[-1]["rtd_rss_mb"],
                  "rtd_rss_mb_max": float(np.nanmax(rss)), "rtd_rss_growth_mb_per_h": round(slope, 2),
                  "sitl_rss_mb_last": windows[-1]["sitl_rss_mb"],
                  "tick_us_p99_first": windows[0]["tick_us_p99"], "tick_us_p99_last": windows[-1]["tick_us_p99"],
                  "tick_us_p50_last": windows[-1]["tick_us_p50"],
                  "tick_deficit": int(sum(w["tick_deficit"] for w in windows))})
    s.update({"sitl_steps": sitl_stats.get("steps"), "sim_s": sitl_stats.get("sim_s"),
              "wall_s": sitl_stats.get("wall_s"), "rtf": sitl_stats.get("rtf"),
              "missing_commands": sitl_stats.get("missing_commands"),
              "late_commands": sitl_stats.get("late_commands"),
              "latency_us_p50": sitl_stats.get("latency_us_p50"), "latency_us_p99": sitl_stats.get("latency_us_p99"),
              "rtd_ticks": rtd_stats.get("ticks"), "rtd_failsafes": rtd_stats.get("failsafes"),
              "rtd_loop_errors": rtd_stats.get("loop_errors"), "rtd_log_dropped": rtd_stats.get("log_dropped"),
              "rtd_maxrss_mb": rtd_stats.get("maxrss_mb"), "rtd_tick_us_p99": rtd_stats.get("tick_us_p99")})
    drift = []
    if windows:
        grew = s["rtd_rss_mb_last"] - s["rtd_rss_mb_first"]
        if s["rtd_rss_growth_mb_per_h"] > RSS_GROWTH_MB_H and grew > 5.0:
            drift.append(f"rtd RSS grows {s['rtd_rss_growth_mb_per_h']:.1f} MB/h")
        p0, p1 = s["tick_us_p99_first"], s["tick_us_p99_last"]
        if (math.isfinite(p0) and math.isfinite(p1) and len(windows) >= 2 and p1 > P99_GROWTH * p0
                and p1 - p0 > P99_MIN_US):
            drift.append(f"tick p99 {p0:.0f} -> {p1:.0f} us")
        if abs(s["tick_deficit"]) > len(windows):          # +-1 per window is the sampling edge
            drift.append(f"{s['tick_deficit']} ticks missing")
    if sitl_stats.get("missing_commands"):
        drift.append(f"{sitl_stats['missing_commands']} commands missing")
    if rtd_stats.get("failsafes"):
        drift.append(f"{rtd_stats['failsafes']} fail-safes")
    s["drift"] = drift
    return s


def run_soak(duration_s: float, window_s: float = 60.0, out: Path | None = None, scenario: str = "paper",
             controller: str = "blf", emit=None) -> dict:
    """Run the soak; `emit(dict)` gets every window line as it closes. Returns the summary."""
    sc = load_scenario(scenario).with_overrides(duration_s=duration_s)
    tmp = None
    if out is None:
        tmp = tempfile.TemporaryDirectory(prefix="rt-soak-")
        out = Path(tmp.name)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    env = child_env(Path(__file__).resolve().parent.parent)
    py = sys.executable
    lines: list[dict] = []
    emit = emit or (lambda d: None)
    sitl = rtd = gcs = None
    stats_path = out / "rtd-stats.json"
    try:
        # rtd first, and its GCS link live, then the SITL: in lockstep the SITL steps as fast as rtd answers
        # (rtf 50+), so a GCS joining after the start missed the first window's telemetry
        port, gport = _free_udp_port(), _free_udp_port()
        cfg = daemon_config_for(sc, scenario, controller, port, gport, out / "unused.npz", False)
        cfg["log"] = {"format": "kv"}                       # no per-tick log: it grows by design
        cfg["telemetry"] = {"rate_hz": TELEMETRY_HZ, "named_value_float": False}
        (out / "rtd.toml").write_text("# written by rt-sitl soak\n" + toml_dumps(cfg))
        rtd = ChildProcess([py, "-m", "daemon.main", "--config", str(out / "rtd.toml"), "--stats", str(stats_path)],
                           env=env, stderr_path=out / "rtd.log")
        gcs = Link(f"udpout:127.0.0.1:{gport}", "soak-gcs", 255, 190)
        live_by = time.monotonic() + GCS_LIVE_S
        live = False
        while not live:
            if time.monotonic() > live_by:
                raise RuntimeError(f"rtd's GCS link sent no telemetry within {GCS_LIVE_S:g} s (see {out / 'rtd.log'})")
            if rtd.poll() is not None:
                raise RuntimeError(f"rtd exited with status {rtd.poll()} (see {out / 'rtd.log'})")
            gcs.send(heartbeat(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE))
            if select.select([gcs], [], [], 0.2)[0]:
                live = any(decode_funnel(m) is not None for m in gcs.read())
        sitl = ChildProcess([py, "-m", "sitl.cli", "serve", "--scenario", scenario, "--seed", str(sc.seed),
                             "--duration", repr(sc.duration_s), "--url", f"udpin:127.0.0.1:{port}", "--mode",
                             "lockstep", "--ready", "--connect-timeout", "30"], env=env, stderr_path=out / "sitl.log")
        if sitl.wait_out("READY ", 30.0) is None:
            raise RuntimeError(f"rt-sitl serve did not start (see {out / 'sitl.log'})")
        win = Windows(window_s, sc.control_rate_hz)

        def read_telemetry(wait_s: float) -> None:
            """rtd's funnel telemetry readable within wait_s into the windows; each closed one emitted."""
            if select.select([gcs], [], [], wait_s)[0]:
                for m in gcs.read():
                    tel = decode_funnel(m)
                    if tel is not None:
                        w = win.add(tel, time.monotonic(), (rss_mb(rtd.pid), rss_mb(sitl.pid)))
                        if w is not None:
                            lines.append(w)
                            emit(w)
        budget = time.monotonic() + 60.0 + 2.0 * sc.duration_s
        next_hb = 0.0
        ended = None
        while ended is None:
            now = time.monotonic()
            if now > budget:
                raise RuntimeError(f"soak did not finish in time (see {out / 'sitl.log'}, {out / 'rtd.log'})")
            if rtd.poll() is not None:
                raise RuntimeError(f"rtd exited with status {rtd.poll()} (see {out / 'rtd.log'})")
            if now >= next_hb:
                gcs.send(heartbeat(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE))
                next_hb = now + 0.5
            read_telemetry(0.05)
            ended = sitl.wait_out("END ", 0.001)
        # the last window's telemetry may still be on its way (rtd sends on wall time; under load the run's
        # end can come before the window's second sample): read on for DRAIN_S, bounded
        drain_end = time.monotonic() + DRAIN_S
        while time.monotonic() < drain_end and rtd.poll() is None:
            read_telemetry(0.02)
        w = win.finish((rss_mb(rtd.pid), rss_mb(sitl.pid)))
        if w is not None:
            lines.append(w)
            emit(w)
        rtd_rc = rtd.terminate(15.0)
        done = sitl.wait_out("DONE ", 60.0)
        sitl_stats = json.loads(done) if done else {}
        try:
            sitl.p.wait(30)
        except subprocess.TimeoutExpired:
            pass
    finally:
        if gcs is not None:
            gcs.close()
        for p in (rtd, sitl):
            if p is not None:
                p.terminate(5.0)
    if rtd_rc != 0:
        raise RuntimeError(f"rtd exited with status {rtd_rc} (see {out / 'rtd.log'})")
    try:
        rtd_stats = json.loads(stats_path.read_text())
    except (OSError, ValueError):
        rtd_stats = {}
    summary = summarize(lines, sitl_stats, rtd_stats)
    with open(out / "soak.jsonl", "w") as f:
        for ln in lines + [{"summary": summary}]:
            f.write(json.dumps(ln) + "\n")
    if tmp is not None:
        tmp.cleanup()
    return summary


# ---- CLI --------------------------------------------------------------------------------------------------

def add_parser(sub):
    p = sub.add_parser("soak", help="lockstep rtd + SITL soak: RSS, tick p50/p99 per window, drift (JSON lines)")
    p.add_argument("--duration", type=float, required=True, help="simulated seconds")
    p.add_argument("--window", type=float, default=60.0, help="simulated seconds per report line (default 60)")
    p.add_argument("--out", type=Path, default=None, help="keep soak.jsonl, logs and rtd-stats.json here")
    p.add_argument("--scenario", default="paper", help="'paper' or a scenario TOML file")
    p.add_argument("--controller", default="blf", choices=("blf", "a", "b"))
    p.set_defaults(func=cmd_soak)


def cmd_soak(args) -> int:
    if not (math.isfinite(args.duration) and args.duration > 0 and math.isfinite(args.window) and args.window > 0):
        sys.stderr.write("rt-sitl soak: --duration and --window must be > 0\n")
        return 2

    def emit(d):
        sys.stdout.write(json.dumps(d) + "\n")
        sys.stdout.flush()
    try:
        s = run_soak(args.duration, args.window, args.out, args.scenario, args.controller, emit)
    except RuntimeError as e:
        sys.stderr.write(f"rt-sitl soak: {e}\n")
        return 1
    emit({"summary": s})
    return 1 if s["drift"] else 0
