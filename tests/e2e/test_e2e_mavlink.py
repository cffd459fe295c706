"""End-to-end: real rtd / rt-sitl processes, real UDP sockets on 127.0.0.1, bounded in time.

Every process is started in its own session and killed on teardown; every wait has a deadline."""
from __future__ import annotations

import json
import math
import os
import re
import select
import signal
import socket
import subprocess
import time
from pathlib import Path

import numpy as np

from wire import telemetry
from runtime.events import parse_kv_line
from wire.mavlink import M, Link, command_long_arm, heartbeat, new_mav, odometry
from sitl.demo import toml_dumps
from procs import PY, ROOT, env

PERIOD = 0.01
TIMEOUT = 0.2




def daemon_cfg(vehicle_url: str, **sections) -> dict:
    d = {
        "vehicle": "odin",
        "links": {"vehicle": vehicle_url, "gcs": "udpin:127.0.0.1:0"},
        "loop": {"rate_hz": 100.0, "clock": "lockstep"},
        "safety": {"freshness_timeout_s": TIMEOUT, "recovery_s": 0.05},
        "arming": {"auto_arm": True, "arm_healthy_s": 0.0},
        "telemetry": {"rate_hz": 20.0, "heartbeat_hz": 5.0},
        "log": {"format": "kv"},
        "controller": {"type": "blf"},
        "reference": {"type": "paper_dubins", "frame": "paper", "z_d": -2.0},
    }
    for k, v in sections.items():
        d.setdefault(k, {}).update(v)
    return d


STATS_KEYS = {"tick_us_p50", "tick_us_p99", "ticks", "law_ticks", "watchdog_ticks", "odom_rx", "rejected",
              "time_base_changes", "backlog_corrections", "offset_rebases", "bad_frames", "links", "overruns",
              "skipped", "failsafes", "violations", "loop_errors", "loop_errors_by", "log_dropped",
              "time_in_bounds_s", "outputs", "maxrss_mb"}       # docs/daemon.md, `rtd --stats`


def start_daemon(procs, tmp_path: Path, cfg: dict, name="rtd.toml", args=()):
    p = tmp_path / name
    p.write_text(toml_dumps(cfg))
    pr = procs([PY, "-m", "daemon.main", "--config", str(p), *args])
    line = pr.wait_err(r"event=link_open name=gcs", 20.0)
    assert line, "rtd did not start:\n" + "\n".join(pr.err_lines[-20:])
    gport = int(parse_kv_line(line)["local"].rsplit(":", 1)[1])
    return pr, gport


class Gcs:
    """A ground-station client on rtd's GCS link (udpout to its udpin port)."""

    def __init__(self, port: int):
        self.link = Link(f"udpout:127.0.0.1:{port}", "gcs-client", 255, 190)
        self.msgs: list = []
        self.hello()

    def hello(self):
        self.link.send(heartbeat(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE))

    def pump(self, timeout: float):
        if select.select([self.link], [], [], timeout)[0]:
            new = self.link.read()
            self.msgs.extend((time.monotonic(), m) for m in new)
            return new
        return []

    def wait(self, pred, timeout: float):
        end = time.monotonic() + timeout
        next_hb = 0.0
        while time.monotonic() < end:
            if time.monotonic() > next_hb:
                self.hello()
                next_hb = time.monotonic() + 0.5
            for m in self.pump(min(0.05, max(0.0, end - time.monotonic()))):
                if pred(m):
                    return m
        return None

    def close(self):
        self.link.close()


def txt(m) -> str:
    t = m.text
    return t.decode(errors="replace") if isinstance(t, (bytes, bytearray)) else str(t)


def is_type(t):
    return lambda m: m.get_type() == t


def funnel_of(m):
    return telemetry.decode_funnel(m)


# ---- 1. the demo in lockstep vs the in-process run -------------------------------------------------------

DEMO_S = 20.0


def test_demo_lockstep_matches_in_process(tmp_path):
    """`rt-sitl demo` (two processes over UDP) holds the funnel and matches the in-process run.

    Not bit-identical: ODOMETRY carries float32, so the daemon sees the state rounded to ~1e-7 relative
    (and Euler angles through a float32 quaternion); the super-twisting observer and the saturating
    allocation amplify that into ~1e-5 m / ~1e-3 rad trajectory differences that stay bounded. Tolerances:
    funnel times exact (0), distances 5e-3 m, yaw 1e-3 rad, thrust RMS 1 %."""
    from sitl.run import run_closed_loop
    from sitl.scenario import load_scenario

    out = tmp_path / "demo"
    r = subprocess.run([PY, "-m", "sitl.cli", "demo", "--out", str(out), "--duration", str(DEMO_S), "--no-plot"],
                       capture_output=True, text=True, timeout=120, env=env(), cwd=str(ROOT))
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["mode"] == "lockstep" and s["ticks"] == int(DEMO_S * 100)
    assert s["dbcd_outside_s"] == 0.0 and s["yaw_outside_s"] == 0.0
    assert s["late_commands"] == 0 and s["missing_commands"] == 0 and s["daemon_failsafes"] == 0
    assert s["daemon_rows_matched"] == s["ticks"]
    # rtd's statistics (rtd --stats JSON, read by the demo)
    assert s["daemon_law_ticks"] == s["ticks"] <= s["daemon_ticks"] and s["daemon_maxrss_mb"] > 0
    assert s["daemon_odometry_rejected"] == 0 and (out / "rtd-stats.json").exists()
    assert (out / "log.npz").exists()

    _, ref = run_closed_loop(load_scenario("paper").with_overrides(duration_s=DEMO_S), "blf")
    # same keys as the in-process run (+ more), but its field-condition keys (sitl.run.FIELD_KEYS)
    from sitl.run import FIELD_KEYS
    assert set(ref) - {"wall_s"} - set(FIELD_KEYS) <= set(s)
    for k in ("duration_s", "ticks", "dbcd_outside_s", "yaw_outside_s", "reference_jumps", "nonfinite_ticks"):
        assert s[k] == ref[k], k
    for k in ("steady_dbcd_max_m", "steady_dbcd_mean_m", "min_outer_margin_m", "min_inner_margin_m"):
        assert abs(s[k] - ref[k]) < 5e-3, (k, s[k], ref[k])
    for k in ("steady_yaw_max_rad", "min_yaw_margin_rad"):
        assert abs(s[k] - ref[k]) < 1e-3, (k, s[k], ref[k])
    assert abs(s["thrust_rms_n"] - ref["thrust_rms_n"]) < 0.01 * ref["thrust_rms_n"]
    assert abs(s["saturated_fraction"] - ref["saturated_fraction"]) < 0.02


# ---- 2. kill the SITL mid-run ---------------------------------------------------------------------------

def test_kill_sitl_goes_neutral_within_one_tick(procs, tmp_path):
    sitl = procs([PY, "-m", "sitl.cli", "serve", "--url", "udpin:127.0.0.1:0", "--duration", "120", "--ready",
                  "--connect-timeout", "20"])
    ready = sitl.wait_out("READY ", 20.0)
    assert ready, "SITL did not start"
    sport = int(json.loads(ready)["local"].rsplit(":", 1)[1])
    stats_path = tmp_path / "stats" / "rtd-stats.json"
    stats_path.parent.mkdir()
    rtd, gport = start_daemon(procs, tmp_path, daemon_cfg(f"udpout:127.0.0.1:{sport}"),
                              args=("--stats", str(stats_path)))
    gcs = Gcs(gport)
    try:
        hb = gcs.wait(lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == 1
                      and m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, 15.0)
        assert hb is not None, "daemon never became active"
        assert hb.type == M.MAV_TYPE_ONBOARD_CONTROLLER and hb.autopilot == M.MAV_AUTOPILOT_INVALID
        assert hb.system_status == M.MAV_STATE_ACTIVE
        f = gcs.wait(lambda m: (funnel_of(m) or {}).get("law_ticks", 0) > 100, 10.0)
        assert f is not None
        live = gcs.wait(lambda m: m.get_type() == "ACTUATOR_OUTPUT_STATUS" and any(m.actuator[:8]), 5.0)
        assert live is not None, "commands were never non-neutral while active"

        gcs.msgs.clear()
        t_kill = time.monotonic()
        os.killpg(sitl.p.pid, signal.SIGKILL)
        sitl.p.wait(5)
        # take over the dead SITL's port to see what rtd keeps sending to the vehicle
        sniff = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sniff.bind(("127.0.0.1", sport))
        sniff.setblocking(False)
        try:
            st = gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and "FAILSAFE" in txt(m), 3.0)
            t_st = time.monotonic()
            assert st is not None, "no FAILSAFE STATUSTEXT"
            assert st.severity == M.MAV_SEVERITY_CRITICAL
            text = txt(st)
            age = float(re.search(r"stale ([0-9.]+) s", text).group(1))
            # within one tick after the timeout (+ 5 ms for the OS scheduling the watchdog's wakeup)
            assert TIMEOUT - 5e-4 <= age <= TIMEOUT + PERIOD + 0.005, text   # age is printed to 1 ms
            assert TIMEOUT - 0.02 <= t_st - t_kill <= TIMEOUT + 0.25
            # neutral from now on: on the vehicle link ...
            mav = new_mav(9, 9)

            def sniffed(duration):
                got = []
                end = time.monotonic() + duration
                while True:
                    if select.select([sniff], [], [], max(0.0, min(0.05, end - time.monotonic())))[0]:
                        for m in mav.parse_buffer(sniff.recv(65535)) or []:
                            if m.get_type() == "HIL_ACTUATOR_CONTROLS":
                                got.append(m)
                    elif time.monotonic() >= end:
                        return got

            before = sniffed(0.0)          # queued before the STATUSTEXT was read (may hold one answer
            assert before and not any(before[-1].controls)   # to the SITL's last odometry); last: neutral
            cmds = sniffed(0.3)
            assert len(cmds) >= 10, "rtd stopped sending (it should keep sending neutral)"
            assert all(not any(m.controls) and not (m.mode & M.MAV_MODE_FLAG_SAFETY_ARMED) for m in cmds)
            # ... and in its telemetry
            aos = gcs.wait(lambda m: m.get_type() == "ACTUATOR_OUTPUT_STATUS", 2.0)
            assert aos is not None and not any(aos.actuator)
            hb = gcs.wait(lambda m: m.get_type() == "HEARTBEAT", 2.0)
            assert hb.custom_mode == 2 and hb.system_status == M.MAV_STATE_CRITICAL
        finally:
            sniff.close()
        # SIGTERM: clean stop, neutral, exit 0
        rtd.p.send_signal(signal.SIGTERM)
        assert rtd.p.wait(10) == 0
        line = rtd.wait_err(r"event=stopped neutral_sent=true", 5.0)
        assert line
        # --stats: the same end-of-run statistics as JSON (atomic: no temporary file left)
        stopped = parse_kv_line(line)
        stats = json.loads(stats_path.read_text())
        assert [p.name for p in stats_path.parent.iterdir()] == [stats_path.name]
        assert STATS_KEYS <= set(stats), STATS_KEYS - set(stats)
        assert stats["ticks"] == int(stopped["ticks"]) and stats["law_ticks"] == int(stopped["law_ticks"]) > 100
        assert stats["failsafes"] == int(stopped["failsafes"]) >= 1
        assert stats["maxrss_mb"] == float(stopped["maxrss_mb"]) > 0 and stats["tick_us_p50"] > 0
        assert stats["outputs"]["mavlink"]["sent"] >= stats["ticks"] and "vehicle" in stats["links"]
    finally:
        gcs.close()


# ---- helpers for a test-driven vehicle link ---------------------------------------------------------------

class FakeVehicle:
    """Plays the sensor side: rtd's vehicle link is udpout to this socket."""

    def __init__(self):
        self.link = Link("udpin:127.0.0.1:0", "fake-vehicle", 1, 197)
        self.port = int(self.link.local_address.rsplit(":", 1)[1])
        self.mav = new_mav(1, 197)
        self.cmds: list = []

    def wait_peer(self, timeout=20.0):
        end = time.monotonic() + timeout
        while not self.link.clients and time.monotonic() < end:
            if select.select([self.link], [], [], 0.1)[0]:
                self.collect()
        assert self.link.clients, "rtd never contacted the vehicle link"
        return next(iter(self.link.clients))

    def collect(self):
        for m in self.link.read():
            if m.get_type() == "HIL_ACTUATOR_CONTROLS":
                self.cmds.append(m)

    def raw(self, data: bytes):
        addr = next(iter(self.link.clients))
        self.link._sock.sendto(data, addr)

    def frame(self, t_us, eta, nu, **kw) -> bytes:
        buf = odometry(t_us, eta, nu, **kw).pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf

    def step(self, t_us, eta, nu, expect_answer=True, timeout=2.0, **kw):
        """Send one ODOMETRY; in lockstep rtd answers it (same time_usec)."""
        self.raw(self.frame(t_us, eta, nu, **kw))
        if not expect_answer:
            return None
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if select.select([self.link], [], [], 0.05)[0]:
                n0 = len(self.cmds)
                self.collect()
                for m in self.cmds[n0:]:
                    if m.time_usec == t_us:
                        return m
        raise AssertionError(f"no command answering time_usec {t_us}")

    def close(self):
        self.link.close()


ETA0 = np.array([1.0, 1.0, 1.4, 0.17, 0.17, -0.35])     # the paper's start, roughly (NED)
NU0 = np.zeros(6)


# ---- 3. malformed input ---------------------------------------------------------------------------------

def test_malformed_input_rejected_counted_never_crashes(procs, tmp_path):
    veh = FakeVehicle()
    # rtd's watchdog judges odometry freshness on the wall clock, also in lockstep: this test pauses between
    # its steps (on a loaded machine for longer than TIMEOUT), and each insane frame must trip its own
    # fail-safe, not a staleness one, so its freshness timeout is long
    cfg = daemon_cfg(f"udpout:127.0.0.1:{veh.port}", safety={"freshness_timeout_s": 5.0})
    rtd, gport = start_daemon(procs, tmp_path, cfg)
    gcs = Gcs(gport)
    try:
        veh.wait_peer()
        k = 0

        last_ok = 0

        def ok_step():
            nonlocal k, last_ok
            m = veh.step(k * 10000, ETA0, NU0)
            last_ok = k * 10000
            k += 1
            return m

        for _ in range(5):
            ok_step()
        good = veh.frame(k * 10000, ETA0, NU0)
        bad_crc = bytearray(good)
        bad_crc[-2] ^= 0xA5
        payload_flip = bytearray(good)
        payload_flip[15] ^= 0x01
        rng = np.random.default_rng(3)
        junk = [b"", b"\xfd", b"hello world", bytes(bad_crc), bytes(payload_flip), good[:25],
                good[:-1], rng.bytes(300), rng.bytes(60000), b"\xfe\x09" + rng.bytes(20),
                b"\xfd\x05\x00\x00\x00\x01\x01\xff\xff\xff" + rng.bytes(7)]   # unknown msg id 0xffffff
        for dg in junk:
            veh.raw(dg)
        ok_step()
        # insane ODOMETRY: answered with neutral (lockstep), counted, fail-safe
        nan_eta = ETA0.copy()
        nan_eta[0] = math.nan
        for kw in ({"eta": nan_eta}, {"nu": np.array([0, 0, 0, 0, 0, math.inf])},
                   {"quat": (0.5, 0.5, 0.5, 0.0)}, {"frame_id": M.MAV_FRAME_BODY_NED},
                   {"child_frame_id": M.MAV_FRAME_LOCAL_NED}, {"nu": np.array([9.0, 0, 0, 0, 0, 0])}):
            e = kw.pop("eta", ETA0)
            n = kw.pop("nu", NU0)
            m = veh.step(k * 10000, e, n, **kw)
            assert not any(m.controls) and not m.mode & M.MAV_MODE_FLAG_SAFETY_ARMED
            k += 1
        # out-of-order / duplicate time_usec: ignored (no tick, no answer)
        veh.step(last_ok, ETA0, NU0, expect_answer=False)          # duplicate
        veh.step(last_ok - 20000, ETA0, NU0, expect_answer=False)  # older
        # healthy again: control resumes after recovery_s (0.05 s of simulated time)
        resumed = None
        for _ in range(40):
            m = ok_step()
            if m.mode & M.MAV_MODE_FLAG_SAFETY_ARMED and any(m.controls):
                resumed = m
                break
        assert resumed is not None, "control did not resume after healthy odometry"
        assert rtd.p.poll() is None, "rtd died"
        for m in veh.cmds:
            c = np.array(m.controls)
            assert np.all(np.isfinite(c)) and np.all(np.abs(c) <= 1.0)
        # the GCS client has not read since its hello: its socket holds every funnel rtd sent since, in order
        # (on a loaded machine some from between the rejections and the resume, mode 2): wait for the first one
        # that shows all the rejections counted *and* control resumed (mode 1)
        last: dict = {}

        def counted_and_resumed(m):
            fm = funnel_of(m)
            if fm is None:
                return False
            last.update(fm)
            return fm["law_ticks"] > 0 and fm["rej_total"] >= 8 and fm["mode"] == 1

        f = gcs.wait(counted_and_resumed, 15.0)
        assert f is not None, f"telemetry never showed the rejections with control resumed; last funnel: {last}"
        d = funnel_of(f)
        assert d["rej_nonfinite"] >= 2 and d["rej_quaternion"] >= 1 and d["rej_frame"] >= 2
        assert d["rej_limits"] >= 1 and d["rej_time"] >= 2
        assert d["bad_frames"] >= 6
        assert d["failsafes"] >= 1 and d["mode"] == 1
        st = [m for _, m in gcs.msgs if m.get_type() == "STATUSTEXT"]
        assert any("FAILSAFE" in txt(m) and "nonfinite" in txt(m) for m in st), [txt(m) for m in st]
    finally:
        gcs.close()
        veh.close()
    rtd.p.send_signal(signal.SIGTERM)
    assert rtd.p.wait(10) == 0


# ---- 4. a disarmed daemon never sends thrust; arm/disarm on the GCS link -----------------------------------

def test_disarmed_never_sends_thrust_and_arming_over_gcs(procs, tmp_path):
    veh = FakeVehicle()
    # check_funnel off: the arm below is deliberately far from the reference (the law pushes hard)
    cfg = daemon_cfg(f"udpout:127.0.0.1:{veh.port}", arming={"auto_arm": False, "arm_healthy_s": 0.1,
                                                              "check_funnel": False})
    rtd, gport = start_daemon(procs, tmp_path, cfg)
    gcs = Gcs(gport)
    try:
        veh.wait_peer()
        # arm before any odometry: rejected with a reason
        gcs.link.send(command_long_arm(True))
        ack = gcs.wait(is_type("COMMAND_ACK"), 5.0)
        assert ack is not None and ack.command == M.MAV_CMD_COMPONENT_ARM_DISARM
        assert ack.result == M.MAV_RESULT_TEMPORARILY_REJECTED
        assert ack.target_system == 255 and ack.target_component == 190
        far = ETA0.copy()
        far[:3] += [2.0, -1.5, 1.0]                  # the law would push hard
        k = 0
        for _ in range(60):
            m = veh.step(k * 10000, far, NU0)
            k += 1
            assert not any(m.controls) and not m.mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        aos = gcs.wait(is_type("ACTUATOR_OUTPUT_STATUS"), 3.0)
        assert aos is not None and not any(aos.actuator)
        hb = gcs.wait(is_type("HEARTBEAT"), 3.0)
        assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED and hb.custom_mode == 0
        # arm over the GCS link (odometry healthy 0.6 s > 0.1 s)
        gcs.msgs.clear()
        gcs.link.send(command_long_arm(True))
        ack = gcs.wait(is_type("COMMAND_ACK"), 5.0)
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
        m = veh.step(k * 10000, far, NU0)
        k += 1
        assert m.mode & M.MAV_MODE_FLAG_SAFETY_ARMED and np.abs(m.controls[:8]).max() > 0.05
        # disarm: neutral again
        gcs.link.send(command_long_arm(False))
        ack = gcs.wait(is_type("COMMAND_ACK"), 5.0)
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
        for _ in range(20):
            m = veh.step(k * 10000, far, NU0)
            k += 1
            assert not any(m.controls) and not m.mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        # a command for another component is ignored (no ACK)
        gcs.msgs.clear()
        gcs.link.send(command_long_arm(True, target_component=1))
        assert gcs.wait(is_type("COMMAND_ACK"), 0.5) is None
        m = veh.step(k * 10000, far, NU0)
        assert not any(m.controls)
    finally:
        gcs.close()
        veh.close()
    rtd.p.send_signal(signal.SIGTERM)
    assert rtd.p.wait(10) == 0


# ---- 5. wall clock: fixed rate, stale odometry, SIGTERM ------------------------------------------------------

def test_wall_clock_rate_stale_failsafe_and_sigterm(procs, tmp_path):
    veh = FakeVehicle()
    cfg = daemon_cfg(f"udpout:127.0.0.1:{veh.port}", loop={"clock": "wall"})
    rtd, gport = start_daemon(procs, tmp_path, cfg)
    gcs = Gcs(gport)
    try:
        veh.wait_peer()
        veh.cmds.clear()
        t0 = time.monotonic()
        k = 0
        while time.monotonic() - t0 < 0.6:           # odometry at ~100 Hz for 0.6 s
            veh.raw(veh.frame(k * 10000, ETA0, NU0))
            k += 1
            end = time.monotonic() + 0.01
            while time.monotonic() < end:
                if select.select([veh.link], [], [], max(0.0, end - time.monotonic()))[0]:
                    veh.collect()
        n = len(veh.cmds)
        assert 30 <= n <= 90, n                      # ~60 ticks at 100 Hz (loose: shared CI machine)
        assert any(m.mode & M.MAV_MODE_FLAG_SAFETY_ARMED and any(m.controls) for m in veh.cmds)
        # stop the odometry: fail-safe after the timeout, neutral, STATUSTEXT
        st = gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and "FAILSAFE" in txt(m), 3.0)
        assert st is not None and "stale" in txt(st)
        age = float(re.search(r"stale ([0-9.]+) s", txt(st)).group(1))
        assert TIMEOUT - 5e-4 <= age <= TIMEOUT + PERIOD + 0.005   # age is printed to 1 ms
        veh.collect()                                # commands queued before the STATUSTEXT was read
        assert not any(veh.cmds[-1].controls)        # the fail-safe tick sent neutral before saying so
        veh.cmds.clear()
        end = time.monotonic() + 0.2
        while time.monotonic() < end:
            if select.select([veh.link], [], [], 0.02)[0]:
                veh.collect()
        assert len(veh.cmds) >= 5 and all(not any(m.controls) for m in veh.cmds)
        # SIGTERM: the last commands are neutral, exit 0 promptly
        veh.cmds.clear()
        rtd.p.send_signal(signal.SIGTERM)
        assert rtd.p.wait(5) == 0
        end = time.monotonic() + 0.3
        while time.monotonic() < end:
            if select.select([veh.link], [], [], 0.02)[0]:
                veh.collect()
        assert veh.cmds and not any(veh.cmds[-1].controls)
    finally:
        gcs.close()
        veh.close()


# ---- 6. the demo in real time (both processes on the wall clock) --------------------------------------------

def test_demo_realtime_short(tmp_path):
    out = tmp_path / "rt"
    r = subprocess.run([PY, "-m", "sitl.cli", "demo", "--out", str(out), "--duration", "3", "--realtime",
                        "--no-plot"], capture_output=True, text=True, timeout=60, env=env(), cwd=str(ROOT))
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["mode"] == "realtime" and s["sitl_steps"] == 300
    assert 0.7 <= s["sitl_rtf"] <= 1.05                  # paced by the wall clock
    assert s["dbcd_outside_s"] == 0.0 and s["yaw_outside_s"] == 0.0
    assert s["daemon_law_ticks"] > 200
