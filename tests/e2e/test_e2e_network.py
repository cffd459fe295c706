"""rtd as a citizen of a MAVLink network, against real processes on 127.0.0.1: signing (unsigned, wrong key,
replayed, broadcast: no effect, counted; the key: accepted; replay refused after a restart), rtctl with the
right / wrong key, ACK only to the sender, bounded client table, STATUSTEXT rate limit, vehicle-link peer
lock, and `rtctl status` with no argument during `rt-sitl demo --realtime`.

Every process is started in its own session and killed on teardown; every wait has a deadline."""
from __future__ import annotations

import json
import re
import select
import socket
import subprocess
import time
from pathlib import Path

import numpy as np

from procs import PY, ROOT, Proc, env
from tests.e2e.test_e2e_mavlink import daemon_cfg, start_daemon
from wire import telemetry
from wire.mavlink import M, Link, heartbeat, new_mav, odometry
from wire.signing import SigningState, load_key

RTCTL = [PY, "-m", "rtctl.cli"]
FORCE_ARM = dict(command=M.MAV_CMD_COMPONENT_ARM_DISARM, p1=1.0, p2=21196.0)
DISARM = dict(command=M.MAV_CMD_COMPONENT_ARM_DISARM, p1=0.0, p2=0.0)


def cmd(command, p1=0.0, p2=0.0, ts=1, tc=191):
    return M.MAVLink_command_long_message(ts, tc, command, 0, p1, p2, 0, 0, 0, 0, 0)


def hb():
    return heartbeat(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE)


def rtctl(*args, timeout=20.0, extra_env=None):
    e = env()
    e.pop("RTCTL_SIGNING_KEY", None)
    if extra_env:
        e.update(extra_env)
    r = subprocess.run(RTCTL + [str(a) for a in args], capture_output=True, text=True, timeout=timeout, env=e,
                       cwd=str(ROOT))
    assert "Traceback" not in r.stderr, r.stderr
    return r


class Client:
    """A GCS client (udpout to rtd's GCS port), signed with `key` if given; collects what it receives."""

    def __init__(self, port: int, sys_id: int = 250, key: bytes | None = None):
        self.link = Link(f"udpout:127.0.0.1:{port}", f"client{sys_id}", sys_id, 190,
                         signing=SigningState(key) if key is not None else None)
        self.msgs: list = []

    def send(self, m):
        self.link.send(m)

    def pump(self, dur: float):
        end = time.monotonic() + dur
        while time.monotonic() < end:
            if select.select([self.link], [], [], 0.02)[0]:
                self.msgs.extend(self.link.read())
        return self.msgs

    def funnel(self, dur: float = 1.5) -> dict | None:
        self.send(hb())
        n0 = len(self.msgs)
        end = time.monotonic() + dur
        while time.monotonic() < end:
            self.pump(0.1)
            fs = [f for f in map(telemetry.decode_funnel, self.msgs[n0:]) if f is not None]
            if fs:
                return fs[-1]
        return None

    def funnel_until(self, pred, timeout: float = 15.0) -> dict | None:
        """The first funnel telemetry satisfying `pred` within `timeout` (else the last one seen, or None).
        A funnel read right after sending may predate rtd's reading of what was sent (rtd lags on a loaded
        machine): wait for the state the assertion needs, e.g. a counter that says the frames were read."""
        last = None
        end = time.monotonic() + timeout
        next_hb = 0.0
        while time.monotonic() < end:
            if time.monotonic() >= next_hb:                   # stay a served client
                self.send(hb())
                next_hb = time.monotonic() + 0.5
            n0 = len(self.msgs)
            self.pump(0.1)
            for f in filter(None, map(telemetry.decode_funnel, self.msgs[n0:])):
                last = f
                if pred(f):
                    return f
        return last

    def of_type(self, t):
        return [m for m in self.msgs if m.get_type() == t]

    def close(self):
        self.link.close()


def raw_udp(port: int):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s, ("127.0.0.1", port)


def stats_of(path: Path) -> dict:
    return json.loads(path.read_text())


def test_signing_end_to_end_attacks_counted_key_accepted_replay_refused_after_restart(procs, tmp_path):
    keyf = tmp_path / "rtd.key"
    keyf.write_text("field team passphrase\n")
    key = load_key(keyf)
    cfg = daemon_cfg("udpout:127.0.0.1:9", loop={"clock": "wall"}, arming={"auto_arm": False},
                     signing={"key_file": str(keyf)})
    st1 = tmp_path / "stats1.json"
    rtd, gport = start_daemon(procs, tmp_path, cfg, args=("--stats", str(st1)))
    assert rtd.wait_err(r"event=signing_on", 5.0)
    good = Client(gport, 200, key)
    try:
        f = good.funnel(5.0)
        assert f is not None and f["armed"] == 0
        # attacks: unsigned (MAVLink 2 and the arm of a MAVLink 1 sender alike), another key, broadcast
        plain = Client(gport, 201)
        wrong = Client(gport, 202, bytes(32))
        for _ in range(10):
            for c in (plain, wrong):
                c.send(hb())
                c.send(cmd(**FORCE_ARM))
            good.send(cmd(**FORCE_ARM, ts=0, tc=0))        # signed with the key, but a broadcast
        v1 = new_mav(203, 190)
        s, dest = raw_udp(gport)
        from pymavlink.dialects.v10 import common as mavlink1
        m1 = mavlink1.MAVLink(None, srcSystem=203, srcComponent=190)
        s.sendto(mavlink1.MAVLink_command_long_message(1, 191, 400, 0, 1, 21196, 0, 0, 0, 0, 0).pack(m1), dest)
        f = good.funnel_until(lambda f: f["auth_rejected"] >= 41)       # every attack frame read by now
        assert f["armed"] == 0 and f["auth_rejected"] >= 41, f
        assert plain.pump(0.3) == [] and wrong.pump(0.1) == []         # unauthenticated: not served at all
        # the key: accepted, ACK to this client
        arm_frame = good.link.pack(cmd(**FORCE_ARM))
        good.link.write(arm_frame)
        f = good.funnel_until(lambda f: f["armed"] == 1)
        assert f["armed"] == 1, f
        assert [a.result for a in good.of_type("COMMAND_ACK")] == [M.MAV_RESULT_ACCEPTED]
        # replay of a recorded signed disarm: no effect
        disarm_frame = good.link.pack(cmd(**DISARM))
        good.link.write(disarm_frame)
        assert good.funnel_until(lambda f: f["armed"] == 0)["armed"] == 0
        good.send(cmd(**FORCE_ARM))
        f = good.funnel_until(lambda f: f["armed"] == 1)
        assert f["armed"] == 1, f
        n_auth = f["auth_rejected"]
        for _ in range(5):
            good.link.write(disarm_frame)
        f = good.funnel_until(lambda f: f["auth_rejected"] >= n_auth + 5)   # the five replays read (refused)
        assert f["auth_rejected"] >= n_auth + 5 and f["armed"] == 1, f
        # rtctl: right key works, wrong key fails clearly, no key fails
        r = rtctl("disarm", "--connect", f"udpout:127.0.0.1:{gport}", "--signing-key", keyf)
        assert r.returncode == 0 and "disarm: ACCEPTED" in r.stdout, r.stdout + r.stderr
        badkey = tmp_path / "bad.key"
        badkey.write_text("not the passphrase\n")
        r = rtctl("status", "--connect", f"udpout:127.0.0.1:{gport}", "--timeout", "1",
                  extra_env={"RTCTL_SIGNING_KEY": str(badkey)})
        assert r.returncode == 2 and "signed with its own key" in r.stderr, r.stderr
        r = rtctl("arm", "--force", "--connect", f"udpout:127.0.0.1:{gport}", "--timeout", "1")
        assert r.returncode == 2 and "--signing-key" in r.stderr
        r = rtctl("status", "--json", "--connect", f"udpout:127.0.0.1:{gport}",
                  extra_env={"RTCTL_SIGNING_KEY": str(keyf)})
        assert r.returncode == 1 and json.loads(r.stdout)["state"]["armed"] is False      # reachable, disarmed
        s.close()
        plain.close()
        wrong.close()
    finally:
        good.close()
    assert rtd.terminate(10.0) == 0
    stats = stats_of(st1)
    rej = stats["bad_frames"]["gcs"]
    assert rej["unsigned"] >= 21 and rej["bad_signature"] >= 20 and rej["replay"] >= 5, rej
    assert stats["commands"]["ignored_broadcast"] == 10
    # restart on the same state file: the recorded arm frame is a replay
    rtd2, gport2 = start_daemon(procs, tmp_path, dict(cfg), name="rtd2.toml",
                                args=("--stats", str(tmp_path / "stats2.json")))
    s, dest = raw_udp(gport2)
    try:
        for _ in range(3):
            s.sendto(arm_frame, dest)
            time.sleep(0.05)
        c = Client(gport2, 200, key)
        f = c.funnel_until(lambda f: f["auth_rejected"] >= 3)             # the three replays read (refused)
        assert f is not None and f["auth_rejected"] >= 3 and f["armed"] == 0, f
        c.close()
    finally:
        s.close()
    assert rtd2.terminate(10.0) == 0
    assert stats_of(tmp_path / "stats2.json")["bad_frames"]["gcs"]["replay"] >= 3


def test_unsigned_rtd_ack_to_sender_clients_bounded_statustext_limited(procs, tmp_path):
    cfg = daemon_cfg("udpout:127.0.0.1:9", loop={"clock": "wall"}, arming={"auto_arm": False},
                     links={"max_gcs_clients": 4}, telemetry={"statustext_rate_hz": 2.0, "statustext_burst": 5})
    st = tmp_path / "stats.json"
    rtd, gport = start_daemon(procs, tmp_path, cfg, args=("--stats", str(st)))
    assert rtd.wait_err(r"event=signing_off", 5.0)
    a, b = Client(gport, 210), Client(gport, 211)
    fakes = []
    try:
        for c in (a, b):
            c.send(hb())
        a.pump(0.5)
        b.pump(0.1)
        assert any("anyone on the GCS link can arm" in "".join(
            (m.text if isinstance(m.text, str) else m.text.decode()) for m in a.of_type("STATUSTEXT")) for _ in [0])
        a.msgs.clear()
        b.msgs.clear()
        a.send(cmd(**FORCE_ARM))
        a.pump(0.5)
        b.pump(0.3)
        assert [x.result for x in a.of_type("COMMAND_ACK")] == [M.MAV_RESULT_ACCEPTED]
        assert b.of_type("COMMAND_ACK") == []                           # ACK only to the sender
        # broadcast disarm: ignored, no answer
        b.send(cmd(**DISARM, ts=0, tc=0))
        f = a.funnel(1.5)
        assert f["armed"] == 1 and b.of_type("COMMAND_ACK") == []
        # 200 requests that rtd refuses (param1 = 0.5: DENIED): 200 ACKs to the sender, STATUSTEXT bounded
        a.send(cmd(**DISARM))
        a.pump(0.3)
        a.msgs.clear()
        for _ in range(60):
            a.send(cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0))            # not healthy: arm rejected + text
        a.pump(1.0)
        assert len(a.of_type("COMMAND_ACK")) == 60
        assert len(a.of_type("STATUSTEXT")) <= 5 + 2 * 1.5 + 1
        # 30 one-heartbeat clients: at most 4 served
        for k in range(30):
            s, dest = raw_udp(gport)
            s.sendto(hb().pack(new_mav(100 + k, 190)), dest)
            fakes.append(s)
        f = a.funnel(1.5)
        assert f is not None and f["gcs_clients"] <= 4
    finally:
        for c in (a, b):
            c.close()
        for s in fakes:
            s.close()
    assert rtd.terminate(10.0) == 0
    stats = stats_of(st)
    assert stats["statustext"]["dropped"] >= 50
    assert stats["links"]["gcs"]["clients_dropped"] >= 26
    assert stats["commands"]["ignored_broadcast"] == 1


def test_udpin_vehicle_link_locked_to_its_first_peer(procs, tmp_path):
    cfg = daemon_cfg("udp:127.0.0.1:0", loop={"clock": "lockstep"})     # udp: = udpin: (gcs is udpin:...:0)
    cfg["links"]["gcs"] = "udpin:127.0.0.1:0"
    st = tmp_path / "stats.json"
    p = tmp_path / "rtd.toml"
    from sitl.demo import toml_dumps
    p.write_text(toml_dumps(cfg))
    rtd = procs([PY, "-m", "daemon.main", "--config", str(p), "--stats", str(st)])
    line = rtd.wait_err(r"event=link_open name=vehicle", 20.0)
    assert line
    vport = int(re.search(r"local=[\d.]+:(\d+)", line).group(1))
    eta, nu = np.array([1.0, 1.0, 1.4, 0.17, 0.17, -0.35]), np.zeros(6)
    a = Link(f"udpout:127.0.0.1:{vport}", "veh-a", 1, 197)
    b = Link(f"udpout:127.0.0.1:{vport}", "veh-b", 1, 197)
    try:
        got_a, got_b = [], []
        for k in range(30):
            a.send(odometry(k * 10000, eta, nu))
            b.send(odometry(k * 10000 + 5000, eta, nu))      # the intruder, interleaved
            end = time.monotonic() + 0.5
            while time.monotonic() < end:
                r, _, _ = select.select([a, b], [], [], 0.05)
                got_a += [m for m in a.read() if m.get_type() == "HIL_ACTUATOR_CONTROLS"] if a in r else []
                got_b += [m for m in b.read() if m.get_type() == "HIL_ACTUATOR_CONTROLS"] if b in r else []
                if got_a and got_a[-1].time_usec == k * 10000:
                    break
        assert len(got_a) >= 25 and got_b == []
        assert all(m.time_usec % 10000 == 0 for m in got_a)     # only a's odometry was answered
    finally:
        a.close()
        b.close()
    assert rtd.terminate(10.0) == 0
    stats = stats_of(st)
    assert stats["links"]["vehicle"]["peer_rejected"] >= 25 and stats["odom_rx"] <= 30


def test_rtctl_status_without_arguments_during_a_realtime_demo(tmp_path):
    out = tmp_path / "demo"
    # the demo runs to its end (its children are in their own sessions: killing it early would orphan them)
    demo = Proc([PY, "-m", "sitl.cli", "demo", "--out", str(out), "--duration", "10", "--realtime", "--no-plot"])
    try:
        line = demo.wait_err(r"watch with:", 60.0)
        assert line, "\n".join(demo.err[-20:])
        port = int(re.search(r"GCS link 127\.0\.0\.1:(\d+)", line).group(1))
        args = ("status", "--json") if port == 14551 else ("status", "--json", "--connect",
                                                          f"udpout:127.0.0.1:{port}")
        if port == 14551:
            assert "rtctl status" in line and "--url" not in line
        rc = None
        for _ in range(20):                                   # until the law runs inside the shell
            r = rtctl(*args)
            rc = r.returncode
            if rc == 0:
                break
            time.sleep(0.5)
        assert rc == 0, r.stdout + r.stderr
        assert json.loads(r.stdout)["verdict"] == "inside"
        demo.p.wait(90)
        assert demo.p.returncode == 0, "\n".join(demo.err[-20:])
    finally:
        demo.kill()


def test_signed_demo_rtctl_with_the_key_from_the_environment(tmp_path):
    key = tmp_path / "demo.key"
    key.write_text("demo passphrase\n")
    out = tmp_path / "demo"
    demo = Proc([PY, "-m", "sitl.cli", "demo", "--out", str(out), "--duration", "8", "--realtime", "--no-plot",
                 "--signing-key", str(key)])
    try:
        line = demo.wait_err(r"watch with:", 60.0)
        assert line and f"--signing-key {key}" in line, "\n".join(demo.err[-20:])
        port = int(re.search(r"GCS link 127\.0\.0\.1:(\d+)", line).group(1))
        url = () if port == 14551 else ("--connect", f"udpout:127.0.0.1:{port}")
        r = rtctl("status", "--timeout", "1", *url)                          # no key: silence, a hint
        assert r.returncode == 2 and "--signing-key" in r.stderr, r.stderr
        rc = None
        for _ in range(20):
            r = rtctl("status", "--json", *url, extra_env={"RTCTL_SIGNING_KEY": str(key)})
            rc = r.returncode
            if rc == 0:
                break
            time.sleep(0.5)
        assert rc == 0, r.stdout + r.stderr
        demo.p.wait(90)
        assert demo.p.returncode == 0, "\n".join(demo.err[-20:])
        cfg = (out / "rtd.toml").read_text()
        assert "[signing]" in cfg and (out / "signing-state.json").exists()
    finally:
        demo.kill()
