"""End-to-end over CAN: real rtd / rt-sitl processes, DroneCAN over the slcan adapter emulation on 127.0.0.1.

* the demo with thruster commands over CAN holds the funnel and matches the MAVLink demo; every frame rtd
  sent decodes with dronecan's own parser into the commands of rtd's per-tick log;
* garbage and frames from other nodes reaching the SITL: counted, never taken for a command;
* rtd with output = "both": ESC status in the GCS telemetry (ESC_STATUS / ESC_INFO), a silent ESC and an
  ESC reporting errors flagged, the adapter going away: reported, fail-safe (failsafe_on_link_loss),
  neutral on MAVLink, recovery when it comes back; rtctl shows the reason from the `fault` code;
* python-can's own ``can.logger`` on the emulated adapter beside rtd (the bus carries every host's frames): it logs
  rtd's RawCommand, NodeStatus and ArmingStatus and the ESCs' esc.Status; NodeStatus says OK / OPERATIONAL while
  active and ERROR with the fail-safe's reason in its vendor status code once odometry stops;
* configuration errors name the can.<key>; SocketCAN vcan only where `ip link add ... type vcan` works.

Every process runs in its own session and is killed (by pid) on teardown; every wait has a deadline."""
from __future__ import annotations

import json
import select
import signal
import socket
import subprocess
import time
from pathlib import Path

import dronecan
import numpy as np
import pytest

from wire import telemetry
from wire.dronecan import (ARMING_STATUS_DTID, NODE_STATUS_DTID, RAW_COMMAND_DTID, encode_message_frames,
                           encode_raw_command_frames)
from daemon.config import config_from_dict
from runtime.events import parse_kv_line
from wire.mavlink import M, Link, heartbeat, new_mav, odometry
from tracking.record import load_log
from sitl.can_commands import load_capture
from sitl.can_esc import EmulatedEscs
from sitl.demo import toml_dumps
from sitl.slcan_server import SlcanServer
from vehicle.params import ConfigError
from procs import PY, ROOT, env

DEMO_S = 20.0
OUR_NODE = 10
#: deadline of a wait for an event (a 2-core machine shared with other jobs: each hop, ESC emulation in this
#: test -> rtd -> telemetry, runs when its process gets the CPU); a wait ends as soon as its event is seen
EVENT_S = 10.0




def wait_for(pred, timeout: float, step=None, sleep_s: float = 0.005):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if step is not None:
            step()
        v = pred()
        if v:
            return v
        time.sleep(sleep_s)
    return None


def dronecan_transfers(msgs):
    """Reassemble + decode with dronecan's own TransferManager / Transfer.from_frames (raises on a bad one)."""
    tm = dronecan.transport.TransferManager()
    out = []
    for m in msgs:
        assert m.is_extended_id and 1 <= len(m.data) <= 8, m
        frames = tm.receive_frame(dronecan.transport.Frame(m.arbitration_id, bytes(m.data)))
        if frames:
            t = dronecan.transport.Transfer()
            t.from_frames(frames)
            out.append((t, len(frames)))
    assert not tm.active_transfers, "unterminated transfer in the capture"
    return out


def slcan_line(m) -> bytes:
    """The line a host writes to an slcan adapter for classic frame `m` (python-can's format)."""
    data = bytes(m.data)
    if m.is_extended_id:
        return b"T%08X%d%s\r" % (m.arbitration_id, len(data), data.hex().upper().encode())
    return b"t%03X%d%s\r" % (m.arbitration_id, len(data), data.hex().upper().encode())


# ---- 1. the demo over CAN ----------------------------------------------------------------------------------

def _demo(out: Path, *extra) -> dict:
    r = subprocess.run([PY, "-m", "sitl.cli", "demo", "--out", str(out), "--duration", str(DEMO_S), "--no-plot",
                        *extra], capture_output=True, text=True, timeout=120, env=env(), cwd=str(ROOT))
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads((out / "summary.json").read_text())


def test_can_demo_holds_funnel_matches_mavlink_and_every_frame_decodes(tmp_path):
    s = _demo(tmp_path / "can", "--output", "can")
    assert s["mode"] == "lockstep" and s["output"] == "can" and s["ticks"] == int(DEMO_S * 100)
    assert s["dbcd_outside_s"] == 0.0 and s["yaw_outside_s"] == 0.0
    assert s["late_commands"] == 0 and s["missing_commands"] == 0 and s["daemon_failsafes"] == 0
    assert s["daemon_rows_matched"] == s["ticks"] and s["can_commands_rx"] == s["ticks"]
    assert s["can_garbage_rx"] == 0 and s["can_rejected_source"] == 0 and s["daemon_can_bus_errors"] == 0
    # ESC status flowed back to rtd (20 Hz per ESC on the wall clock)
    assert s["can_status_sent"] > 0 and s["daemon_can_status_rx"] > 0.8 * s["can_status_sent"]

    # the same seed over MAVLink: funnel metrics agree closely (commands quantised to 1/8191 on CAN vs
    # float32 on MAVLink; the observer amplifies such roundings a little, as between MAVLink and in-process)
    m = _demo(tmp_path / "mav")
    for k in ("duration_s", "ticks", "dbcd_outside_s", "yaw_outside_s", "reference_jumps", "nonfinite_ticks"):
        assert s[k] == m[k], k
    for k in ("steady_dbcd_max_m", "steady_dbcd_mean_m", "min_outer_margin_m", "min_inner_margin_m"):
        assert abs(s[k] - m[k]) < 5e-3, (k, s[k], m[k])
    for k in ("steady_yaw_max_rad", "min_yaw_margin_rad"):
        assert abs(s[k] - m[k]) < 1e-3, (k, s[k], m[k])
    assert abs(s["thrust_rms_n"] - m["thrust_rms_n"]) < 0.01 * m["thrust_rms_n"]

    # every frame rtd put on the bus, as the SITL's adapter received it, decoded by dronecan's own parser
    frames = load_capture(tmp_path / "can" / "can-frames.npz")
    assert frames and all((f.arbitration_id & 0x7F) == OUR_NODE for f in frames)
    transfers = dronecan_transfers(frames)
    raw = [t for t, _ in transfers if t.data_type_id == RAW_COMMAND_DTID]
    ns = [t for t, _ in transfers if t.data_type_id == NODE_STATUS_DTID]
    arming = [t for t, _ in transfers if t.data_type_id == ARMING_STATUS_DTID]
    assert len(raw) + len(ns) + len(arming) == len(transfers)
    assert all(n == 3 for t, n in transfers if t.data_type_id == RAW_COMMAND_DTID)   # 8 thrusters: multi-frame
    # one per tick, then (those that arrived before the SITL saved its capture) the 3 neutral ones at SIGTERM
    assert s["ticks"] <= len(raw) <= s["ticks"] + 3
    assert [t.transfer_id for t in raw] == [k % 32 for k in range(len(raw))]
    assert all(t.transfer_priority == 8 and t.source_node_id == OUR_NODE for t in raw)
    # NodeStatus / ArmingStatus say what rtd did: armed and active (auto-arm) for the whole run, no fail-safe
    active = [t for t in ns if t.payload.vendor_specific_status_code == 0x0100]       # Mode.ACTIVE << 8 | NONE
    assert len(active) >= len(ns) - 3 and all(t.payload.health == 0 and t.payload.mode == 0 for t in active)
    assert all(t.payload.health <= 1 for t in ns)                # never ERROR / CRITICAL: no fail-safe
    assert len(arming) >= len(ns) - 1 and arming[-1].payload.status == 255
    # ... and they are the commands of rtd's per-tick log (one row per law tick), then neutral
    dlog = load_log(tmp_path / "can" / "daemon-log.npz")
    u = np.column_stack([dlog[f"u{i + 1}"] for i in range(8)])
    assert u.shape[0] == s["ticks"]
    expected = np.rint(np.clip(u, -1, 1) * 8191).astype(int)
    got = np.array([list(t.payload.cmd) for t in raw])
    assert got.shape == (len(raw), 8)
    np.testing.assert_array_equal(got[: s["ticks"]], expected)
    assert not got[s["ticks"]:].any()
    assert np.abs(got[: s["ticks"]]).max() > 2000      # not a neutral run


# ---- 2. garbage and foreign nodes reaching the SITL ---------------------------------------------------------

def test_sitl_counts_garbage_and_foreign_frames_never_takes_them_for_commands(procs, tmp_path):
    steps = 60
    truth = tmp_path / "truth.npz"
    sitl = procs([PY, "-m", "sitl.cli", "serve", "--url", "udpin:127.0.0.1:0", "--duration", str(steps / 100),
                  "--commands", "can", "--ready", "--connect-timeout", "20", "--timeout", "2",
                  "--no-sensor-errors", "--record", str(truth)])
    ready = sitl.wait_out("READY ", 20.0)
    assert ready, "SITL did not start:\n" + "\n".join(sitl.err[-20:])
    info = json.loads(ready)
    assert info["commands"] == "can" and info["can_transport"] == "slcan"
    assert info["can_url"] == f"socket://127.0.0.1:{info['can_port']}"
    mav_port = int(info["local"].rsplit(":", 1)[1])
    veh = Link(f"udpout:127.0.0.1:{mav_port}", "test-daemon", 1, 191)
    tcp = socket.create_connection(("127.0.0.1", info["can_port"]), timeout=5.0)
    tcp.setblocking(False)
    replies = bytearray()

    def drain_tcp():
        while select.select([tcp], [], [], 0)[0]:
            data = tcp.recv(65536)
            if not data:
                return
            replies.extend(data)

    try:
        tcp.sendall(b"C\rS8\rO\r")                       # what python-can does: close, bitrate, open
        veh.send(heartbeat(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE))
        sent_u = []
        rng = np.random.default_rng(7)
        tid = 0
        for k in range(steps):
            odo = None
            end = time.monotonic() + 10.0
            while odo is None and time.monotonic() < end:
                if select.select([veh], [], [], 0.05)[0]:
                    odo = next((m for m in veh.read() if m.get_type() == "ODOMETRY"), None)
                drain_tcp()
            assert odo is not None, f"no ODOMETRY for step {k}"
            assert odo.time_usec == k * 10000
            u = np.round(rng.uniform(-1, 1, 8), 3)
            good = encode_raw_command_frames(u, OUR_NODE, 8, tid)
            junk = [b"T1234\r", b"Qgarbage\r", b"\xff\xfe\xfd\r", b"t12\r", b"T1FFFFFFF9" + b"00" * 9 + b"\r",
                    b"t1232AABB\r",                                     # 11-bit frame
                    b"R0C1E0A0A0\r",                                    # remote frame
                    slcan_line(good[1])]                                # continuation without its start
            bad_crc = encode_raw_command_frames(-u, OUR_NODE, 8, (tid + 16) % 32)   # our node id, bad CRC
            bad_crc[0].data = bytes([bad_crc[0].data[0] ^ 0xFF]) + bytes(bad_crc[0].data[1:])
            transfers = b"".join(slcan_line(f) for f in
                                 encode_raw_command_frames(-u, 77, 8, tid)          # RawCommand, foreign node
                                 + encode_message_frames(dronecan.uavcan.equipment.esc.Status(esc_index=0, rpm=1),
                                                         11, 16, tid)               # another type, node 11
                                 + bad_crc)
            if k % 2:
                junk.reverse()
                tcp.sendall(transfers + b"".join(junk))
            else:
                tcp.sendall(b"".join(junk) + transfers)
            tcp.sendall(b"".join(slcan_line(f) for f in good))   # the answer: last, after all the junk
            sent_u.append(u)
            tid = (tid + 1) % 32
        done = sitl.wait_out("DONE ", 20.0)
        assert done, "SITL did not finish:\n" + "\n".join(sitl.err[-20:])
        assert sitl.p.wait(10) == 0
    finally:
        tcp.close()
        veh.close()
    st = json.loads(done)
    c = st["can"]
    assert st["steps"] == steps and st["missing_commands"] == 0 and st["commands_rx"] == steps
    assert c["commands_rx"] == steps                      # exactly our good transfers
    assert c["rejected_source"] == steps                  # node 77's RawCommand, every step
    assert c["bad_lines"] >= 5 * steps                    # malformed slcan lines answered with BELL
    assert c["garbage_rx"] >= 4 * steps                   # 11-bit, remote, orphan continuation, bad CRC, ...
    assert c["transfer_errors"] >= steps                  # the bad-CRC transfer of our own node id
    assert c["other_rx"] >= steps                         # esc.Status from node 11
    assert b"\a" in replies and b"Z\r" in replies
    rec = np.load(truth)
    np.testing.assert_allclose(rec["command"], np.rint(np.array(sent_u) * 8191) / 8191, atol=1e-12)


# ---- 3. output = "both": ESC telemetry, silent ESC, adapter gone, fail-safe, recovery ------------------------

class FakeVehicle:
    """The sensor side of rtd's vehicle link (rtd sends udpout to this socket)."""

    def __init__(self):
        self.link = Link("udpin:127.0.0.1:0", "fake-vehicle", 1, 197)
        self.port = int(self.link.local_address.rsplit(":", 1)[1])
        self.mav = new_mav(1, 197)
        self.k = 0

    def wait_peer(self, timeout=20.0):
        end = time.monotonic() + timeout
        while not self.link.clients and time.monotonic() < end:
            if select.select([self.link], [], [], 0.1)[0]:
                self.link.read()
        assert self.link.clients, "rtd never contacted the vehicle link"

    def step(self, eta, nu, service, timeout=EVENT_S):
        """One ODOMETRY; returns rtd's HIL_ACTUATOR_CONTROLS answer (lockstep). `service()` runs meanwhile."""
        t_us = self.k * 10000
        self.k += 1
        buf = odometry(t_us, eta, nu).pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.link._sock.sendto(buf, next(iter(self.link.clients)))
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            service()
            if select.select([self.link], [], [], 0.005)[0]:
                for m in self.link.read():
                    if m.get_type() == "HIL_ACTUATOR_CONTROLS" and m.time_usec == t_us:
                        return m
        raise AssertionError(f"no command answering time_usec {t_us}")

    def close(self):
        self.link.close()


class Gcs:
    def __init__(self, port: int):
        self.link = Link(f"udpout:127.0.0.1:{port}", "gcs-client", 255, 190)
        self.next_hb = 0.0
        self.texts: list[str] = []
        self.funnel: dict | None = None
        self.esc_status: dict[int, object] = {}
        self.esc_info: dict[int, object] = {}

    def pump(self):
        now = time.monotonic()
        if now >= self.next_hb:
            self.link.send(heartbeat(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE))
            self.next_hb = now + 0.5
        if select.select([self.link], [], [], 0)[0]:
            for m in self.link.read():
                t = m.get_type()
                if t == "STATUSTEXT":
                    self.texts.append(m.text.decode(errors="replace") if isinstance(m.text, bytes) else m.text)
                elif t == "ESC_STATUS":
                    self.esc_status[m.index] = m
                elif t == "ESC_INFO":
                    self.esc_info[m.index] = m
                else:
                    f = telemetry.decode_funnel(m)
                    if f is not None:
                        self.funnel = f

    def close(self):
        self.link.close()


ETA0 = np.array([1.0, 1.0, 1.4, 0.17, 0.17, -0.35])
NU0 = np.zeros(6)


def test_both_outputs_esc_telemetry_link_loss_failsafe_and_recovery(procs, tmp_path):
    server = SlcanServer(port=0).start()
    port = server.port
    # temp_tau_s=0: the winding temperature stays at ambient (288 K), the value the ESC_INFO check expects; its
    # first-order model runs on the wall clock and passed 20 degC at full thrust when the test ran slowly
    escs = EmulatedEscs(8, node_id=list(range(60, 68)), accept_from={OUR_NODE}, status_rate_hz=20.0,
                        temp_tau_s=0.0)
    silent = set()                                      # ESC node ids whose Status frames are dropped
    veh = FakeVehicle()
    cfg = {
        "vehicle": "odin", "output": "both",
        "links": {"vehicle": f"udpout:127.0.0.1:{veh.port}", "gcs": "udpin:127.0.0.1:0"},
        "loop": {"rate_hz": 100.0, "clock": "lockstep"},
        "safety": {"freshness_timeout_s": 5.0, "recovery_s": 0.05},   # the test pauses between steps
        "arming": {"auto_arm": True, "arm_healthy_s": 0.0},
        "telemetry": {"rate_hz": 20.0, "heartbeat_hz": 5.0},
        "log": {"format": "kv"},
        "controller": {"type": "blf"},
        "reference": {"type": "paper_dubins", "frame": "paper", "z_d": -2.0},
        "can": {"interface": "slcan", "channel": server.url, "sleep_after_open": 0.0, "bitrate": 1000000,
                "node_id": OUR_NODE, "failsafe_on_link_loss": True, "status_timeout_s": 0.3,
                "error_hold_s": 1.0, "reopen_interval_s": 0.2,
                # the test plays the ESCs between its own steps, irregularly on a loaded machine: ESC silence is
                # judged on a longer time than one ESC's staleness (test_can_link covers the silence rule)
                "silence_timeout_s": 3.0},
    }
    (tmp_path / "rtd.toml").write_text(toml_dumps(cfg))
    rtd = procs([PY, "-m", "daemon.main", "--config", str(tmp_path / "rtd.toml")])
    srv = {"s": server}

    def send(m):
        if (m.arbitration_id & 0x7F) not in silent:
            srv["s"].send(m)

    gcs = None
    try:
        assert wait_for(lambda: rtd.err_match(r"event=link_open name=gcs"), 20.0), "\n".join(rtd.err[-20:])
        gport = int(parse_kv_line(rtd.err_match(r"event=link_open name=gcs"))["local"].rsplit(":", 1)[1])
        assert "link_ok=true" in rtd.err_match(r"event=can_open")
        gcs = Gcs(gport)
        veh.wait_peer()

        def service():
            escs.service(srv["s"].recv, send, time.monotonic())
            gcs.pump()

        def pump(seconds):
            wait_for(lambda: False, seconds, step=service)

        lsb = 1.01 / 8191                               # float32 (MAVLink) vs 1/8191 (CAN) rounding

        last_step = [time.monotonic()]

        def step():
            seq0 = escs.latest_commands()[2]
            m = veh.step(ETA0, NU0, service)
            last_step[0] = time.monotonic()
            assert wait_for(lambda: escs.latest_commands()[2] > seq0, EVENT_S, step=service) or not srv["s"].connected
            return m

        def service_fresh():
            """service(), and a step once the last is 1 s old: rtd judges odometry freshness on the wall clock
            (5 s here, the most it allows), and the waits of phases A-B outlasted that on a loaded machine
            (a stale fail-safe first, so no CAN one in phase C)"""
            service()
            if time.monotonic() - last_step[0] > 1.0:
                step()

        # A. healthy: both outputs carry the same commands (CAN quantised to 1/8191)
        for _ in range(30):
            m = step()
            u_can = escs.latest_commands()[0]
            assert m.mode & M.MAV_MODE_FLAG_SAFETY_ARMED
            np.testing.assert_allclose(u_can, np.array(m.controls[:8]), atol=lsb)
        assert np.abs(u_can).max() > 0.05
        # ESC_STATUS / ESC_INFO (index 0 and 4) with what the ESCs report
        assert wait_for(lambda: gcs.funnel and gcs.funnel["esc_status_rx"] > 16 and gcs.funnel["can_link"] == 1
                        and gcs.funnel["esc_fault_mask"] == 0 and set(gcs.esc_info) == {0, 4}
                        and gcs.esc_info[0].info == 0xFF, EVENT_S, step=service_fresh), gcs.funnel
        u_can = escs.latest_commands()[0]               # (service_fresh may have stepped)
        # the ESCs report the last command in their next Status, rtd forwards it in its next ESC_STATUS: wait for
        # it (each hop runs when its process gets the CPU; a fixed pause was too short under load)
        want = np.round(3000 * u_can)

        def esc_rpm():
            st = [gcs.esc_status.get(i) for i in (0, 4)]
            return None if None in st else np.array(st[0].rpm + st[1].rpm)
        wait_for(lambda: esc_rpm() is not None and np.all(np.abs(esc_rpm() - want) <= 1), EVENT_S, step=service)
        st = {i: gcs.esc_status[i] for i in (0, 4)}
        np.testing.assert_allclose(esc_rpm(), want, atol=1)
        assert all(v == 48.0 for v in st[0].voltage + st[4].voltage)
        info = gcs.esc_info[0]
        assert info.count == 8 and info.connection_type == 4 and info.failure_flags == [0, 0, 0, 0]
        assert all(1400 < t < 2000 for t in info.temperature)          # ~15 degC (288 K on the bus), in cdegC
        assert gcs.funnel["fault"] == 0 and gcs.funnel["mode"] == 1

        # B. ESC of thruster 3 goes silent, ESC of thruster 6 reports errors: flagged
        silent.add(62)
        escs.inject_error(5, 3)
        assert wait_for(lambda: gcs.funnel["esc_fault_mask"] == (1 << 2) | (1 << 5)
                        and not gcs.esc_info[0].info & (1 << 2)
                        and gcs.esc_info[4].failure_flags[1] == 64 and gcs.esc_info[4].error_count[1] == 3,
                        EVENT_S, step=service_fresh), (gcs.funnel["esc_fault_mask"], gcs.esc_info[4])
        assert gcs.esc_info[0].info & (1 << 5) and gcs.funnel["mode"] == 1    # flags only: control goes on
        silent.clear()
        assert wait_for(lambda: gcs.funnel["esc_fault_mask"] == 0, EVENT_S, step=service_fresh)   # error hold 1 s

        # C. the adapter goes away (server gone, port closed): reported, fail-safe, neutral on MAVLink
        n_texts = len(gcs.texts)                        # only what rtd says from now on (not an earlier text)
        server.stop()
        assert wait_for(lambda: any("CAN link lost" in t for t in gcs.texts[n_texts:]), EVENT_S, step=service), \
            gcs.texts
        m = veh.step(ETA0, NU0, service)
        assert not any(m.controls) and not m.mode & M.MAV_MODE_FLAG_SAFETY_ARMED, (m.controls, gcs.texts)
        assert wait_for(lambda: any(t.startswith("rtd: FAILSAFE CAN link lost") for t in gcs.texts[n_texts:]),
                        EVENT_S, step=service), gcs.texts
        for _ in range(20):
            m = veh.step(ETA0, NU0, service)
            assert not any(m.controls) and not m.mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        assert wait_for(lambda: gcs.funnel["mode"] == 2 and gcs.funnel["fault"] == telemetry.Fault.CAN_LINK
                        and gcs.funnel["can_link"] == 0 and gcs.funnel["esc_fault_mask"] == 0xFF, EVENT_S,
                        step=service), gcs.funnel
        assert gcs.funnel["cmd_tx_errors"] > 0
        # rtctl, connected after the trip, tells why from the telemetry alone
        rc = subprocess.Popen([PY, "-m", "rtctl.cli", "status", "--json", "--connect", f"udpout:127.0.0.1:{gport}",
                               "--timeout", "5"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env(),
                              cwd=str(ROOT), start_new_session=True)
        try:
            assert wait_for(lambda: rc.poll() is not None, 20.0, step=service), "rtctl did not finish"
            out, err = rc.communicate(timeout=5)
        finally:
            if rc.poll() is None:
                rc.kill()
        js = json.loads(out)
        assert rc.returncode == 1 and js["verdict"] == "failsafe", out + err
        assert js["state"]["fault_code"] == 5 and js["state"]["fault"] == "CAN link lost"
        assert js["state"]["failsafe_reason"].startswith("CAN link lost")
        th = js["thrusters"]
        assert th["can_link"] is False and th["esc_available"] and len(th["esc"]) == 8
        assert all(e["online"] is False for e in th["esc"]) and th["esc_fault_mask"] == 0xFF
        assert any("CAN link to the ESCs down (fail-safe)" in p for p in js["problems"])
        assert rtd.p.poll() is None, "rtd died"

        # D. the adapter is back on the same port: link restored, control resumes after recovery_s
        server = srv["s"] = SlcanServer(port=port).start()
        assert wait_for(lambda: any("CAN link restored" in t for t in gcs.texts), EVENT_S, step=service), gcs.texts
        resumed = None
        for _ in range(30):
            seq0 = escs.latest_commands()[2]
            m = step()                                  # each tick's RawCommand reaches the new adapter
            assert escs.latest_commands()[2] == seq0 + 1
            np.testing.assert_allclose(escs.latest_commands()[0], np.array(m.controls[:8]), atol=lsb)
            if m.mode & M.MAV_MODE_FLAG_SAFETY_ARMED and any(m.controls):
                resumed = m
                break
        assert resumed is not None, "control did not resume"
        # the STATUSTEXT goes out off the hot path, after that tick's answer: wait for it (bounded)
        assert wait_for(lambda: any(t.startswith("rtd: recovered") for t in gcs.texts), EVENT_S, step=service), \
            gcs.texts
        rtd.p.send_signal(signal.SIGTERM)
        assert rtd.p.wait(10) == 0
        stopped = parse_kv_line(wait_for(lambda: rtd.err_match(r"event=stopped"), EVENT_S))
        assert stopped["outputs.can.link_ok"] == "true" and int(stopped["outputs.can.dev_reopens"]) >= 1
        assert rtd.err_match(r"event=can_link_lost .*failsafe=true")
        assert rtd.err_match(r"event=can_link_restored")
    finally:
        if gcs is not None:
            gcs.close()
        veh.close()
        srv["s"].stop()


# ---- 3b. python-can's own logger on the same emulated bus: rtd's frames, NodeStatus through a fail-safe ------

def _log_transfers(path: Path):
    """(transfer, arrival timestamp) of every DroneCAN transfer in a python-can log file, per source node."""
    import can
    msgs = [m for m in can.LogReader(str(path)) if m.is_extended_id and not m.is_error_frame]
    tm = dronecan.transport.TransferManager()
    out = []
    for m in msgs:
        frames = tm.receive_frame(dronecan.transport.Frame(m.arbitration_id, bytes(m.data)))
        if frames:
            t = dronecan.transport.Transfer()
            t.from_frames(frames)
            out.append((t, m.timestamp))
    return msgs, out


def test_python_can_logger_on_the_emulated_bus_sees_rtd_commands_and_truthful_node_status(procs, tmp_path):
    server = SlcanServer(port=0).start()
    escs = EmulatedEscs(8, node_id=60, accept_from={OUR_NODE}, status_rate_hz=10.0)
    veh = FakeVehicle()
    # this test is the odometry source (50 Hz from its own loop): on a loaded machine its loop stalls for a few
    # hundred ms, which a 0.3 s freshness timeout took for lost odometry (a real fail-safe in phase A). Phase B
    # (odometry stopped) is judged from fresh_s + 0.5 s after the stop on
    fresh_s = 1.0
    cfg = {
        "vehicle": "odin", "output": "can",
        "links": {"vehicle": f"udpout:127.0.0.1:{veh.port}"},
        "loop": {"rate_hz": 50.0, "clock": "wall"},
        "safety": {"freshness_timeout_s": fresh_s, "recovery_s": 0.1},
        "arming": {"auto_arm": True, "arm_healthy_s": 0.0},
        "log": {"format": "kv"},
        "controller": {"type": "blf"},
        "reference": {"type": "paper_dubins", "frame": "paper", "z_d": -2.0},
        "can": {"interface": "slcan", "channel": server.url, "sleep_after_open": 0.0, "bitrate": 1000000,
                "node_id": OUR_NODE, "status_timeout_s": 1.0},
    }
    (tmp_path / "rtd.toml").write_text(toml_dumps(cfg))
    log_path = tmp_path / "bus.log"
    try:
        logger = procs([PY, "-m", "can.logger", "-i", "slcan", "-c", server.url, "-b", "1000000",
                        "--bus-kwargs", "sleep_after_open=0", "-f", str(log_path)])   # starts beside rtd
        rtd = procs([PY, "-m", "daemon.main", "--config", str(tmp_path / "rtd.toml")])
        assert server.wait_open(20.0, clients=2), ("rtd or can.logger did not open its channel:\n"
                                                   + "\n".join(rtd.err[-20:] + logger.err[-20:]))
        veh.wait_peer()
        mav = veh.mav
        peer = next(iter(veh.link.clients))

        def run(seconds, odometry_on):
            end = time.monotonic() + seconds
            nxt = time.monotonic()
            while time.monotonic() < end:
                escs.service(server.recv, server.send, time.monotonic())
                if odometry_on and time.monotonic() >= nxt:
                    veh.link._sock.sendto(odometry(int(time.monotonic() * 1e6), ETA0, NU0).pack(mav), peer)
                    mav.seq = (mav.seq + 1) % 256
                    nxt += 0.02
                if select.select([veh.link], [], [], 0.002)[0]:
                    veh.link.read()

        t_start = time.time()
        run(2.2, True)                                   # A. healthy: armed (auto), active
        t_stop = time.time()
        run(fresh_s + 2.0, False)                        # B. odometry stops: fail-safe, neutral
        logger.p.send_signal(signal.SIGINT)              # python-can's logger stops and closes its file on ^C
        assert logger.p.wait(30) is not None             # (10 s ran out once on a loaded 2-core machine)
        rtd.p.send_signal(signal.SIGTERM)
        assert rtd.p.wait(10) == 0
    finally:
        veh.close()
        server.stop()
    msgs, transfers = _log_transfers(log_path)
    ours = [(t, ts) for t, ts in transfers if t.source_node_id == OUR_NODE]
    raw = [t for t, _ in ours if t.data_type_id == RAW_COMMAND_DTID]
    ns = [(t.payload, ts) for t, ts in ours if t.data_type_id == NODE_STATUS_DTID]
    arming = [(t.payload.status, ts) for t, ts in ours if t.data_type_id == ARMING_STATUS_DTID]
    esc_status = [t for t, _ in transfers if t.source_node_id == 60 and t.data_type_id == 1034]
    print(f"can.logger: {len(msgs)} frames, {len(raw)} RawCommand, {len(ns)} NodeStatus, {len(arming)} "
          f"ArmingStatus from rtd, {len(esc_status)} esc.Status from the SITL's ESCs")
    assert len(raw) > 100 and any(any(t.payload.cmd) for t in raw)        # the law's commands, then neutral
    assert len(esc_status) > 10                                           # the ESC emulation's frames too
    armed = [a for a, ts in arming if ts > t_start + 0.3]
    assert armed and all(a == 255 for a in armed)                # armed from the first odometry on, fail-safe too
    assert all(a == 0 for a, ts in arming if ts < t_start)       # disarmed before
    before = [p for p, ts in ns if ts < t_start]          # rtd up, no odometry yet: disarmed, a fault present
    healthy = [p for p, ts in ns if t_start + 0.3 < ts < t_stop]
    tripped = [p for p, ts in ns if ts > t_stop + fresh_s + 0.5]     # NodeStatus is 1 Hz: >= 1 in 1.5 s
    assert all((p.health, p.mode) == (1, 2) for p in before), [(p.health, p.mode) for p in before]
    assert healthy and all((p.health, p.mode) == (0, 0) for p in healthy), [(p.health, p.mode) for p in healthy]
    assert any(p.vendor_specific_status_code == 0x0100 for p in healthy)  # ACTIVE, no fault
    assert tripped and all(p.health == 2 and p.mode == 0 for p in tripped)   # ERROR while neutral
    assert {p.vendor_specific_status_code >> 8 for p in tripped} == {2}      # FAILSAFE ...
    assert {p.vendor_specific_status_code & 0xFF for p in tripped} <= {int(telemetry.Fault.ODOM_STALE),
                                                                        int(telemetry.Fault.ODOM_MISSING)}
    assert not any(any(t.payload.cmd) for t in raw[-20:])                 # ... and neutral commands


# ---- 4. configuration ------------------------------------------------------------------------------------

def _cfg(**can):
    return {"vehicle": "odin", "output": "can", "reference": {"type": "paper_dubins", "frame": "paper", "z_d": -2.0},
            "can": can}


@pytest.mark.parametrize("table, key", [
    ({}, "can.channel"),
    ({"channel": "can0", "interface": "sockitcan"}, "can.interface"),
    ({"channel": "can0", "node_id": 0}, "can.node_id"),
    ({"channel": "can0", "node_id": True}, "can.node_id"),
    ({"channel": "can0", "priority": 32}, "can.priority"),
    ({"channel": "can0", "esc_indices": [0, 1, 2]}, "can.esc_indices"),
    ({"channel": "can0", "esc_indices": [0, 1, 2, 3, 4, 5, 6, 6]}, "can.esc_indices"),
    ({"channel": "can0", "esc_indices": [0, 1, 2, 3, 4, 5, 6, 20]}, "can.esc_indices"),
    ({"channel": "can0", "status_timeout_s": 0}, "can.status_timeout_s"),
    ({"channel": "can0", "failsafe_on_link_loss": 1}, "can.failsafe_on_link_loss"),
    ({"channel": "can0", "sleep_after_open": 0}, "can.sleep_after_open"),      # socketcan: no such argument
    ({"channel": "can0", "bitrate": "1M"}, "can.bitrate"),
    ({"channel": "can0", "bus_options": {"channel": "x"}}, "can.bus_options.channel"),
    ({"channel": "can0", "nodeid": 10}, "can.nodeid"),
])
def test_can_config_errors_name_the_key(table, key):
    with pytest.raises(ConfigError) as e:
        config_from_dict(_cfg(**table))
    assert str(e.value).startswith(key + ":"), str(e.value)


def test_can_config_ok_and_rtd_check_exit_2(tmp_path):
    cfg = config_from_dict(_cfg(interface="slcan", channel="/dev/ttyACM0", sleep_after_open=0.0, tty_baudrate=115200,
                                node_id=12, esc_indices=[7, 6, 5, 4, 3, 2, 1, 0], failsafe_on_link_loss=True))
    assert cfg.output == "can" and cfg.can["node_id"] == 12
    bad = _cfg(channel="can0", priority=99)
    (tmp_path / "bad.toml").write_text(toml_dumps(bad))
    r = subprocess.run([PY, "-m", "daemon.main", "--config", str(tmp_path / "bad.toml"), "--check"],
                       capture_output=True, text=True, timeout=60, env=env(), cwd=str(ROOT))
    assert r.returncode == 2 and "rtd: configuration error: can.priority:" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


# ---- 5. SocketCAN vcan (where the kernel has it) -------------------------------------------------------------

def _make_vcan(name):
    try:
        r = subprocess.run(["ip", "link", "add", "dev", name, "type", "vcan"], capture_output=True, text=True,
                           timeout=10)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"cannot run ip: {exc}"
    if r.returncode != 0:
        return (r.stderr or r.stdout).strip() or f"exit {r.returncode}"
    subprocess.run(["ip", "link", "set", "up", name], capture_output=True, timeout=10)
    return None


def test_lockstep_over_socketcan_vcan(procs, tmp_path):
    name = "vcantest"
    err = _make_vcan(name)
    if err is not None:
        pytest.skip(f"'ip link add dev {name} type vcan' failed (no vcan support here): {err}")
    try:
        sitl = procs([PY, "-m", "sitl.cli", "serve", "--url", "udpin:127.0.0.1:0", "--duration", "3", "--ready",
                      "--commands", "can", "--can-transport", "socketcan", "--can-channel", name,
                      "--connect-timeout", "20"])
        ready = sitl.wait_out("READY ", 20.0)
        assert ready and json.loads(ready)["can_channel"] == name
        sport = int(json.loads(ready)["local"].rsplit(":", 1)[1])
        cfg = {"vehicle": "odin", "output": "can",
               "links": {"vehicle": f"udpout:127.0.0.1:{sport}", "gcs": ""},
               "loop": {"clock": "lockstep"}, "arming": {"auto_arm": True, "arm_healthy_s": 0.0},
               "reference": {"type": "paper_dubins", "frame": "paper", "z_d": -2.0},
               "can": {"interface": "socketcan", "channel": name}}
        (tmp_path / "rtd.toml").write_text(toml_dumps(cfg))
        rtd = procs([PY, "-m", "daemon.main", "--config", str(tmp_path / "rtd.toml")])
        done = sitl.wait_out("DONE ", 60.0)
        assert done, "\n".join(sitl.err[-20:] + rtd.err[-20:])
        st = json.loads(done)
        assert st["steps"] == 300 and st["missing_commands"] == 0 and st["can"]["commands_rx"] == 300
        rtd.p.send_signal(signal.SIGTERM)
        assert rtd.p.wait(10) == 0
    finally:
        subprocess.run(["ip", "link", "del", name], capture_output=True, timeout=10)
