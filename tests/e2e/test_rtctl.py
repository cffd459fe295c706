"""rtctl against real processes: `rt-sitl serve` (realtime) + `rtd` (wall clock) on 127.0.0.1, rtctl run as a
subprocess. Every process is started in its own session and killed on teardown; every wait has a deadline.

The daemon's own state is read two ways for comparison: a direct decode of its telemetry by a second GCS
client in this test (`decode_funnel`, same broadcast messages as rtctl receives), and its log (the
`stopped` event counters and the per-tick log)."""
from __future__ import annotations

import fcntl
import json
import math
import os
import pty
import re
import select
import signal
import socket
import struct
import subprocess
import termios
import threading
import time
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from runtime.events import parse_kv_line
from wire.mavlink import M, Link, heartbeat
from tracking.record import load_log
from wire.telemetry import DERIVED, FIELDS, decode_funnel
from sitl.demo import toml_dumps
from procs import PY, ROOT, Proc, env

RTCTL = [PY, "-m", "rtctl.cli"]



class Collector:
    """A second GCS client on rtd's link, decoding telemetry in a thread (bounded by `max_s`)."""

    def __init__(self, port: int, max_s: float = 120.0):
        self.link = Link(f"udpout:127.0.0.1:{port}", "test-gcs", 254, 190)
        self.funnels: list[dict] = []
        self.heartbeats: list = []
        self.texts: list[str] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, args=(max_s,), daemon=True)
        self._t.start()

    def _run(self, max_s):
        end = time.monotonic() + max_s
        next_hb = 0.0
        while not self._stop.is_set() and time.monotonic() < end:
            if time.monotonic() >= next_hb:
                self.link.send(heartbeat(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE))
                next_hb = time.monotonic() + 0.5
            if select.select([self.link], [], [], 0.05)[0]:
                for m in self.link.read():
                    f = decode_funnel(m)
                    with self._lock:
                        if f is not None:
                            self.funnels.append(f)
                        elif m.get_type() == "HEARTBEAT":
                            self.heartbeats.append(m)
                        elif m.get_type() == "STATUSTEXT":
                            self.texts.append(m.text if isinstance(m.text, str) else m.text.decode())

    def wait(self, pred, timeout: float):
        end = time.monotonic() + timeout
        seen = 0
        while time.monotonic() < end:
            with self._lock:
                new = self.funnels[seen:]
                seen = len(self.funnels)
            for f in new:
                if pred(f):
                    return f
            time.sleep(0.05)
        return None

    def by_ticks(self, ticks: int) -> dict | None:
        with self._lock:
            for f in reversed(self.funnels):
                if int(f["ticks"]) == ticks:
                    return f
        return None

    def close(self):
        self._stop.set()
        self._t.join(5)
        self.link.close()


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def rtd_config(vehicle_url: str, log_path: Path | None = None, **sections) -> dict:
    """The documented SITL configuration (daemon/config/sitl.toml) with free ports, the wall clock (the SITL
    runs in real time) and a 1 s freshness timeout (robust on a loaded test machine)."""
    cfg = tomllib.loads((ROOT / "daemon" / "config" / "sitl.toml").read_text())
    cfg["links"].update(vehicle=vehicle_url, gcs="udpin:127.0.0.1:0")
    cfg["loop"]["clock"] = "wall"
    cfg["safety"]["freshness_timeout_s"] = 1.0
    cfg["telemetry"]["rate_hz"] = 10.0
    cfg["log"]["path"] = str(log_path) if log_path else ""
    for k, v in sections.items():
        cfg.setdefault(k, {}).update(v)
    return cfg


def start_rtd(start, tmp: Path, cfg: dict, name: str = "rtd.toml"):
    p = tmp / name
    p.write_text(toml_dumps(cfg))
    rtd = start([PY, "-m", "daemon.main", "--config", str(p)])
    line = rtd.wait_err(r"event=link_open name=gcs", 20.0)
    assert line, "rtd did not start:\n" + "\n".join(rtd.err[-20:])
    return rtd, int(parse_kv_line(line)["local"].rsplit(":", 1)[1]), p


def start_pair(start, tmp: Path, scenario: str = "paper", log_path: Path | None = None, **sections):
    sitl = start([PY, "-m", "sitl.cli", "serve", "--scenario", scenario, "--url", "udpin:127.0.0.1:0",
                  "--mode", "realtime", "--duration", "300", "--ready", "--connect-timeout", "20"])
    ready = sitl.wait_out("READY ", 20.0)
    assert ready, "rt-sitl serve did not start:\n" + "\n".join(sitl.err[-20:])
    sport = int(json.loads(ready)["local"].rsplit(":", 1)[1])
    rtd, gport, cfg_path = start_rtd(start, tmp, rtd_config(f"udpout:127.0.0.1:{sport}", log_path, **sections))
    return sitl, rtd, gport, cfg_path


def rtctl(*args, timeout: float = 20.0):
    t0 = time.monotonic()
    r = subprocess.run(RTCTL + [str(a) for a in args], capture_output=True, text=True, timeout=timeout,
                       env=env(), cwd=str(ROOT))
    assert "Traceback" not in r.stderr, r.stderr
    return r, time.monotonic() - t0


def _same(a, b) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return a == b


# ---- the "inside" pair: paper scenario, shared by the tests below -------------------------------------------

@pytest.fixture(scope="module")
def inside(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("inside")
    started: list[Proc] = []

    def start(argv):
        pr = Proc(argv)
        started.append(pr)
        return pr

    col = None
    try:
        # test_arm_disarm_round_trip re-arms a vehicle that drifted while disarmed, with the absolute paper
        # reference restarting at t = 0: rtd's arm gate (outside the yaw funnel) and breach policy would
        # refuse / stop that, as they should on a vehicle; these tests are about rtctl, so both are off here
        sitl, rtd, gport, cfg_path = start_pair(start, tmp, arming={"check_funnel": False},
                                                safety={"breach_policy": "hold"})
        col = Collector(gport)
        assert col.wait(lambda f: f["mode"] == 1 and f["law_ticks"] > 30, 20.0), "rtd never became active"
        yield {"url": f"udpout:127.0.0.1:{gport}", "col": col, "rtd": rtd, "sitl": sitl, "config": cfg_path}
    finally:
        if col is not None:
            col.close()
        for pr in started:
            pr.kill()


def test_status_json_matches_daemon_telemetry(inside):
    col = inside["col"]
    r, _ = rtctl("status", "--json", "--connect", inside["url"])
    assert r.returncode == 0, r.stdout + r.stderr
    st = json.loads(r.stdout)
    assert st["schema"] == "rtctl.status/1" and st["verdict"] == "inside" and st["exit_code"] == 0
    assert st["problems"] == [] and st["system"] == 1 and st["component"] == 191
    # no bound on `dt`: it is mostly a fresh interpreter's start-up (10.8 s seen under load); rtctl's own wait
    # is bounded by its --timeout (fetch_snapshot), the run by rtctl()'s subprocess timeout
    # the same RT_FUNNEL array, decoded directly by this test's own client: every field identical
    tel = st["telemetry"]
    assert set(tel) == {f.key for f in FIELDS} | set(DERIVED)
    ref = col.by_ticks(tel["ticks"])
    assert ref is not None, "the test's client did not see the array rtctl reported"
    for k, v in ref.items():
        assert _same(tel[k], v if math.isfinite(v) else None), k
    # derived keys
    s, sh, yw = st["state"], st["shell"], st["yaw"]
    assert s["mode"] == "active" and s["armed"] is True and s["failsafe"] is False and s["failsafe_reason"] is None
    assert s["heartbeat_armed"] is True and s["system_status"] == "ACTIVE"
    assert sh["distance_m"] == ref["dist"] and sh["r_outer_m"] == ref["r_outer"] and sh["r_inner_m"] == ref["r_inner"]
    assert sh["r_inner_m"] < sh["distance_m"] < sh["r_outer_m"] and sh["inside"] is True
    band = ref["r_outer"] - ref["r_inner"]
    assert sh["band_m"] == pytest.approx(band)
    assert sh["margin_outer_pct"] == pytest.approx(100 * ref["margin_outer"] / band)
    assert sh["margin_inner_pct"] == pytest.approx(100 * ref["margin_inner"] / band)
    assert sh["margin_outer_pct"] + sh["margin_inner_pct"] == pytest.approx(100.0, abs=1e-3)
    assert sh["margin_outer_m"] == pytest.approx(sh["r_outer_m"] - sh["distance_m"], abs=1e-5)
    assert yw["abs_error_rad"] == abs(ref["yaw_err"]) and yw["bound_rad"] == ref["yaw_bound"] and yw["inside"]
    assert yw["margin_pct"] == pytest.approx(100 * ref["yaw_margin"] / ref["yaw_bound"])
    assert st["bounds"] == {"time_in_bounds_s": ref["time_in_bounds_s"], "violations": 0}
    assert st["observer"]["d1_hat_m_s2"] == [ref["d1_x"], ref["d1_y"], ref["d1_z"]]
    assert st["loop"]["rate_hz"] == ref["rate_hz"] and 80 < ref["rate_hz"] < 120
    assert st["loop"]["overruns"] == int(ref["overruns"]) and st["loop"]["tick_us"] == ref["tick_us"]
    assert st["odometry"]["age_s"] == ref["odom_age_s"] and st["odometry"]["rejected_total"] == 0
    assert st["odometry"]["rate_hz"] == ref["odom_rate_hz"]
    th = st["thrusters"]
    assert th["count"] == 8 and len(th["commands"]) == 8 and all(-1 <= c <= 1 for c in th["commands"])
    assert any(th["commands"]) and th["esc_available"] is False and "not available" in th["esc_note"]


def test_status_text_screen(inside):
    col = inside["col"]
    r, _ = rtctl("status", "--connect", inside["url"])
    assert r.returncode == 0, r.stdout + r.stderr
    out = r.stdout
    for head in ("verdict    INSIDE all boundaries (exit 0)", "state      ACTIVE", "fail-safe  none", "shell ",
                 "margin to outer", "yaw ", "bounds ", "observer ", "loop ", "odometry ", "thrusters ",
                 "ESC        not available"):
        assert head in out, (head, out)
    ticks = int(re.search(r"ticks (\d+) \(law", out).group(1))
    ref = col.by_ticks(ticks)
    assert ref is not None
    assert f"distance {ref['dist']:.3f} m" in out and f"outer {ref['r_outer']:.3f} m" in out
    assert f"inner {ref['r_inner']:.3f} m" in out and f"violations {int(ref['violations'])}" in out
    assert f"margin to outer {ref['margin_outer']:+.3f} m ({100 * ref['margin_outer'] / (ref['r_outer'] - ref['r_inner']):+.1f} %)" in out
    assert f"|error| {abs(ref['yaw_err']):.4f} rad  bound {ref['yaw_bound']:.4f} rad" in out
    # the URL taken from a daemon configuration file ([links] gcs, as on a vehicle: bound to 0.0.0.0)
    port = inside["url"].rsplit(":", 1)[1]
    cfg = inside["config"].with_name("field.toml")
    cfg.write_text(inside["config"].read_text().replace('gcs = "udpin:127.0.0.1:0"', f'gcs = "udpin:0.0.0.0:{port}"'))
    r2, _ = rtctl("status", "--json", "--config", cfg)
    assert r2.returncode == 0 and json.loads(r2.stdout)["connect"] == inside["url"], r2.stderr


def _pty_run(argv, timeout: float, until=None, on_match=None):
    """Run argv on a pseudo-terminal (140x40); returns (returncode, output). `until` (bytes regex) + `on_match`
    (called with the Popen) act once on the output; everything is bounded by `timeout`."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 140, 0, 0))
    child_env = env()
    child_env["TERM"] = "xterm-256color"
    child_env.pop("NO_COLOR", None)
    p = subprocess.Popen(argv, stdin=slave, stdout=slave, stderr=slave, env=child_env, cwd=str(ROOT),
                         start_new_session=True)
    os.close(slave)
    buf = b""
    end = time.monotonic() + timeout
    acted = False
    try:
        while time.monotonic() < end:
            if select.select([master], [], [], 0.1)[0]:
                try:
                    data = os.read(master, 65536)
                except OSError:          # EIO: the child closed the terminal
                    break
                if not data:
                    break
                buf += data
                if until is not None and not acted and re.search(until, buf):
                    acted = True
                    on_match(p)
            elif p.poll() is not None:
                break
        try:
            rc = p.wait(max(0.1, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            raise AssertionError(f"{argv[2:4]} still running after {timeout:g} s; its output:\n"
                                 f"{buf.decode(errors='replace')[-2000:]}") from None
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(5)
        os.close(master)
    return rc, buf.decode(errors="replace")


def test_watch_in_a_pty(inside):
    # bounds of a minute: a fresh rtctl process took 10 s to start on a loaded 2-core machine
    rc, out = _pty_run(RTCTL + ["watch", "--connect", inside["url"], "--count", "5", "--interval", "0.3"], 60.0)
    assert rc == 0, out[-3000:]
    assert "Traceback" not in out
    frames = re.findall(r"rtctl watch  #(\d+)", out)
    assert frames and int(frames[-1]) == 5, frames
    assert out.count("INSIDE all boundaries") >= 3            # redrawn with telemetry on most refreshes
    assert "\x1b[" in out and ("\x1b[1A" in out or "\x1b[2K" in out)   # a live, redrawn view, not a log
    assert re.search("shell      [\x1b\\[0-9;m]*[▁▂▃▄▅▆▇█]", out), "no sparkline"
    assert "% of the band from the inner sphere" in out
    # Ctrl-C (SIGINT, what the terminal sends) ends it cleanly: exit 0, cursor restored, no traceback
    rc, out = _pty_run(RTCTL + ["watch", "--connect", inside["url"], "--interval", "0.2"], 60.0,
                       until=rb"rtctl watch  #3", on_match=lambda p: p.send_signal(signal.SIGINT))
    assert rc == 0, out[-3000:]
    assert "Traceback" not in out and "KeyboardInterrupt" not in out
    assert "\x1b[?25h" in out


def test_arm_disarm_round_trip(inside):
    url, col, rtd = inside["url"], inside["col"], inside["rtd"]
    r, _ = rtctl("disarm", "--connect", url)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "disarm: ACCEPTED" in r.stdout and "rtd: disarmed" in r.stdout and "now: disarmed" in r.stdout
    assert col.wait(lambda f: f["mode"] == 0 and f["armed"] == 0, 5.0)
    r, _ = rtctl("status", "--json", "--connect", url)
    st = json.loads(r.stdout)
    assert r.returncode == 1 and st["verdict"] == "disarmed" and st["state"]["armed"] is False
    assert st["state"]["heartbeat_armed"] is False and st["state"]["system_status"] == "STANDBY"
    assert any("disarmed" in p for p in st["problems"])
    assert all(c == 0 for c in st["thrusters"]["commands"])          # neutral while disarmed
    r, _ = rtctl("arm", "--connect", url)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "arm: ACCEPTED" in r.stdout and "rtd: armed" in r.stdout and "now: armed, mode active" in r.stdout
    assert col.wait(lambda f: f["mode"] == 1 and f["armed"] == 1, 5.0)
    r, _ = rtctl("status", "--json", "--connect", url)
    assert json.loads(r.stdout)["state"]["mode"] == "active"
    # the daemon logged both commands as ACCEPTED (0) from rtctl's GCS identity
    cmds = [parse_kv_line(x) for x in rtd.err if "event=command" in x]
    assert [(float(c["param1"]), c["result"], c["source"]) for c in cmds[-2:]] == [(0.0, "0", "255/190"),
                                                                                  (1.0, "0", "255/190")]


# ---- a forced breach: the plant's thrusters at 5 % cannot follow the shrinking shell -------------------------

def test_breach_exit_code_failsafe_and_daemon_log(tmp_path):
    scen = tmp_path / "weak.toml"
    paper = resources.files("sitl").joinpath("scenarios/paper.toml").read_text()
    scen.write_text("thrust_scale = 0.05\n" + paper.replace('name = "paper"', 'name = "weak-thrusters"'))
    started: list[Proc] = []

    def start(argv):
        pr = Proc(argv)
        started.append(pr)
        return pr

    ticklog = tmp_path / "rtd-ticks.npz"
    col = None
    try:
        # breach policy "hold": this test is about how rtctl reports a violation while the law keeps running
        sitl, rtd, gport, _ = start_pair(start, tmp_path, str(scen), ticklog, safety={"breach_policy": "hold"})
        url = f"udpout:127.0.0.1:{gport}"
        col = Collector(gport)
        assert col.wait(lambda f: f["mode"] == 1 and f["violations"] >= 1 and f["margin_outer"] < 0, 25.0), \
            "the weak plant never left the shell"
        r, _ = rtctl("status", "--json", "--connect", url)
        st = json.loads(r.stdout)
        assert r.returncode == 1 and st["exit_code"] == 1 and st["verdict"] == "violated", r.stdout
        assert st["shell"]["inside"] is False and st["shell"]["margin_outer_m"] < 0
        assert st["shell"]["margin_outer_pct"] < 0 and st["bounds"]["violations"] >= 1
        assert any("outside the shell" in p for p in st["problems"])
        assert st["state"]["mode"] == "active" and st["state"]["failsafes"] == 0
        json_t, json_dist, json_viol = st["shell"]["t_s"], st["shell"]["distance_m"], st["bounds"]["violations"]
        r, _ = rtctl("status", "--connect", url)
        assert r.returncode == 1 and "BOUNDARY VIOLATED (exit 1)" in r.stdout and "OUTSIDE the shell" in r.stdout

        # plant gone: rtd trips the fail-safe (odometry stale > 1 s) -> exit 1, verdict failsafe, a reason
        sitl.kill()
        assert col.wait(lambda f: f["mode"] == 2, 5.0), "rtd did not trip the fail-safe"
        r, _ = rtctl("status", "--json", "--connect", url)
        st = json.loads(r.stdout)
        assert r.returncode == 1 and st["verdict"] == "failsafe" and st["state"]["failsafe"] is True
        assert st["state"]["failsafes"] == 1 and "odometry age" in st["state"]["failsafe_reason"]
        assert st["state"]["system_status"] == "CRITICAL"
        assert any("FAILSAFE odometry stale" in t for t in col.texts)

        # the daemon's own log agrees: violations counted, the per-tick row at the reported time
        assert rtd.terminate(10.0) == 0
        stopped = parse_kv_line(rtd.wait_err(r"event=stopped", 5.0))
        assert int(stopped["violations"]) >= json_viol >= 1 and int(stopped["failsafes"]) == 1
        log = load_log(ticklog)
        k = int(np.argmin(np.abs(log["t"] - json_t)))
        assert abs(log["t"][k] - json_t) < 1e-3
        assert log["dist"][k] == pytest.approx(json_dist, rel=1e-6) and log["boundary_breach"][k] == 1.0
    finally:
        if col is not None:
            col.close()
        for pr in started:
            pr.kill()
    # `rtctl plot` of that per-tick log: the figures of `rt-sitl plot`
    r, _ = rtctl("plot", ticklog, timeout=60)
    assert r.returncode == 0, r.stderr
    figs = [Path(x) for x in r.stdout.split()]
    assert [f.name for f in figs] == ["fig3_trajectory.png", "fig4_boundaries.png", "fig5_errors_commands.png",
                                      "funnel.png"]
    assert all(f.stat().st_size > 10000 for f in figs)


# ---- no daemon / no odometry ---------------------------------------------------------------------------------

def test_unreachable_exit_2_within_timeout():
    port = free_udp_port()               # nobody listens there
    r, dt = rtctl("status", "--connect", f"udpout:127.0.0.1:{port}", "--timeout", "1")
    assert r.returncode == 2 and dt < 4.0, (dt, r.stderr)
    assert "no answer from rtd" in r.stderr and r.stdout == ""
    r, dt = rtctl("status", "--json", "--connect", f"udpout:127.0.0.1:{port}", "--timeout", "0.5")
    assert r.returncode == 2 and json.loads(r.stdout)["verdict"] == "unreachable"
    r, dt = rtctl("arm", "--connect", f"udpout:127.0.0.1:{port}", "--timeout", "0.5")
    assert r.returncode == 2 and "no COMMAND_ACK" in r.stderr
    r, _ = rtctl("status", "--connect", "nonsense:1:2", "--timeout", "0.5")
    assert r.returncode == 2 and "bad connection URL" in r.stderr
    r, _ = rtctl("plot", "/nonexistent-run-dir")
    assert r.returncode == 1 and "not found" in r.stderr


def test_arm_refused_without_odometry(tmp_path):
    started: list[Proc] = []

    def start(argv):
        pr = Proc(argv)
        started.append(pr)
        return pr

    try:
        cfg = rtd_config(f"udpout:127.0.0.1:{free_udp_port()}", arming={"auto_arm": False, "arm_healthy_s": 0.5})
        rtd, gport, _ = start_rtd(start, tmp_path, cfg)
        url = f"udpout:127.0.0.1:{gport}"
        r, _ = rtctl("arm", "--connect", url)
        assert r.returncode == 1, r.stdout + r.stderr
        assert "arm: TEMPORARILY_REJECTED" in r.stdout and "arm rejected: odometry missing" in r.stdout
        assert "refused" in r.stderr
        r, _ = rtctl("status", "--json", "--connect", url)
        st = json.loads(r.stdout)
        assert r.returncode == 1 and st["verdict"] == "disarmed"
        assert st["shell"]["distance_m"] is None and st["odometry"]["age_s"] is None   # NaN/inf -> null
        assert st["thrusters"]["commands"] == [0.0] * 8
        r, _ = rtctl("disarm", "--connect", url)
        assert r.returncode == 0 and "disarm: ACCEPTED" in r.stdout
    finally:
        for pr in started:
            pr.kill()


# ---- in process: a fake rtd on a loopback socket (fail-safe reason, chunked STATUSTEXT, URL mapping) --------

def test_failsafe_reason_from_chunked_statustext_and_url_mapping():
    from wire import telemetry
    from wire.mavlink import statustexts
    from rtctl.client import DaemonClient, client_url_for, fetch_snapshot
    from rtctl.status import build_status, status_text

    assert client_url_for("udpin:0.0.0.0:14551") == "udpout:127.0.0.1:14551"
    assert client_url_for("udpin:10.0.0.2:14551") == "udpout:10.0.0.2:14551"
    assert client_url_for("udpout:127.0.0.1:14550") == "udpin:127.0.0.1:14550"
    assert client_url_for("/dev/ttyUSB0,57600") == "/dev/ttyUSB0,57600"

    fake = Link("udpin:127.0.0.1:0", "fake-rtd", 1, 191)
    port = int(fake.local_address.rsplit(":", 1)[1])
    c = DaemonClient(f"udpout:127.0.0.1:{port}")
    try:
        end = time.monotonic() + 5.0
        while not fake.clients and time.monotonic() < end:       # the client's HEARTBEAT registers it
            c.pump(0.02)
            if select.select([fake], [], [], 0.05)[0]:
                fake.read()
        assert fake.clients
        long = "rtd: FAILSAFE odometry rejected: quaternion (|q| = 0.5) for a long while; neutral"
        assert len(long) > 50
        for m in statustexts(M.MAV_SEVERITY_CRITICAL, long, chunk_id=7):
            fake.send(m)
        v = [math.nan] * len(FIELDS)
        ix = telemetry.INDEX
        v[ix["mode"]], v[ix["armed"]], v[ix["failsafes"]], v[ix["odom_age_s"]] = 2, 1, 1, 0.01
        for m in telemetry.build(v, 1, 1, [0.0] * 8):
            fake.send(m)
        end = time.monotonic() + 5.0
        while c.snap.funnel is None and time.monotonic() < end:
            c.pump(0.05)
        assert c.snap.funnel is not None
        st = build_status(c.snap)
        assert st["verdict"] == "failsafe" and st["exit_code"] == 1
        assert st["state"]["failsafe_reason"] == "odometry rejected: quaternion (|q| = 0.5) for a long while"
        assert st["state"]["failsafe_reason_source"] == "statustext"
        assert st["state"]["last_statustext"]["text"] == long
        assert st["state"]["last_statustext"]["severity"] == "CRITICAL"
        assert st["shell"]["distance_m"] is None and st["thrusters"]["commands"] == [0.0] * 8
        text = status_text(st)
        assert "fail-safe  ACTIVE: odometry rejected: quaternion" in text and "FAIL-SAFE (exit 1)" in text
        json.dumps(st, allow_nan=False)                           # NaN never reaches the JSON
    finally:
        c.close()
        fake.close()
    # a fake that only says HEARTBEAT: reachable, but no telemetry -> Unreachable with that message
    from rtctl.client import Unreachable
    fake = Link("udpin:127.0.0.1:0", "fake-rtd", 1, 191)
    port = int(fake.local_address.rsplit(":", 1)[1])
    stop = threading.Event()

    def serve():
        end = time.monotonic() + 5.0
        while not stop.is_set() and time.monotonic() < end:
            if select.select([fake], [], [], 0.05)[0]:
                fake.read()
            fake.send(heartbeat(M.MAV_TYPE_SUBMARINE, M.MAV_AUTOPILOT_GENERIC, 0, 0, M.MAV_STATE_STANDBY))

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    try:
        with pytest.raises(Unreachable, match="sent no RT_FUNNEL"):
            fetch_snapshot(f"udpout:127.0.0.1:{port}", timeout=0.6)
    finally:
        stop.set()
        th.join(5)
        fake.close()
