"""Benchmark (slow, figures printed, no timing assertions): rtd's control loop under floods, beside the
undisturbed baseline measured in the same run.

    baseline        100 Hz ODOMETRY on the vehicle link, nothing on the GCS port
    gcs flood       + 5000 fake one-HEARTBEAT clients and a 20 kHz junk flood on the GCS port
    vehicle flood   20 kHz *valid* ODOMETRY on the vehicle link (issue 15 item 7)

The thruster commands (HIL_ACTUATOR_CONTROLS) are timed where they arrive, at the fake vehicle; overruns /
skipped periods and rtd's own `rate_hz` come from its telemetry after each phase. Floods run in child
processes (no GIL shared with the measuring side); the vehicle flood sends from the fake vehicle's own
socket (passed to the child), as rtd's udpout vehicle link accepts datagrams only from its peer.

Run: ./tasks test tests/e2e/test_bench_flood.py -m slow -s
"""
from __future__ import annotations

import json
import math
import os
import select
import socket
import subprocess
import time

import numpy as np
import pytest

from procs import PY, ROOT, env
from tests.e2e.test_e2e_mavlink import daemon_cfg, start_daemon
from wire import telemetry
from wire.mavlink import M, Link, heartbeat, new_mav, odometry

PHASE_S = 5.0
ETA = np.array([1.0, 1.0, 1.4, 0.17, 0.17, -0.35])

FLOODER = r"""
import os, random, socket, sys, time
sys.path.insert(0, sys.argv[1])
from wire.mavlink import M, heartbeat, new_mav, odometry
import numpy as np
mode, port, rate, dur = sys.argv[2], int(sys.argv[3]), float(sys.argv[4]), float(sys.argv[5])
dest = ("127.0.0.1", port)
rnd = random.Random(1)
t0 = time.perf_counter()
sent = clients = 0
if mode == "gcs":
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    junk = [bytes([0xFD]) + rnd.randbytes(rnd.randint(20, 280)) for _ in range(64)]
    hb = heartbeat(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE)
    fakes_per_s = 5000 / dur
    while True:
        el = time.perf_counter() - t0
        if el >= dur:
            break
        while sent < rate * el:
            s.sendto(junk[sent & 63], dest)
            sent += 1
        while clients < min(5000, fakes_per_s * el):
            c = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            c.sendto(hb.pack(new_mav(1 + clients % 250, 190)), dest)
            c.close()
            clients += 1
        time.sleep(0.0002)
else:
    s = socket.socket(fileno=int(sys.argv[6]))
    mav = new_mav(1, 197)
    eta, nu = np.array([1.0, 1.0, 1.4, 0.17, 0.17, -0.35]), np.zeros(6)
    base = int(sys.argv[7])
    while True:
        el = time.perf_counter() - t0
        if el >= dur:
            break
        while sent < rate * el:
            buf = odometry(base + int((time.perf_counter() - t0) * 1e6) + sent, eta, nu).pack(mav)
            mav.seq = (mav.seq + 1) % 256
            s.sendto(buf, dest)
            sent += 1
        time.sleep(0.0002)
print(f"SENT {sent} CLIENTS {clients} S {time.perf_counter() - t0:.3f}", flush=True)
"""


class Vehicle:
    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.mav_rx = new_mav(255, 1)
        self.mav_tx = new_mav(1, 197)
        self.peer = None
        self.t0 = time.perf_counter()

    def usec(self) -> int:
        return int((time.perf_counter() - self.t0) * 1e6)

    def drain(self) -> None:
        while True:
            try:
                self.sock.recvfrom(65535)
            except BlockingIOError:
                return

    def run(self, dur: float, odom_hz: float | None) -> list[float]:
        """Receive commands for `dur` s (their arrival times), sending ODOMETRY at `odom_hz` if given."""
        arrivals = []
        end = time.perf_counter() + dur
        next_odom = time.perf_counter()
        while True:
            now = time.perf_counter()
            if now >= end:
                break
            if odom_hz and self.peer and now >= next_odom:
                buf = odometry(self.usec(), ETA, np.zeros(6)).pack(self.mav_tx)
                self.mav_tx.seq = (self.mav_tx.seq + 1) % 256
                self.sock.sendto(buf, self.peer)
                next_odom += 1.0 / odom_hz
            wait = min(end, next_odom if odom_hz else end) - now
            if select.select([self.sock], [], [], max(0.0, min(wait, 0.01)))[0]:
                while True:
                    try:
                        data, addr = self.sock.recvfrom(65535)
                    except BlockingIOError:
                        break
                    t = time.perf_counter()
                    self.peer = self.peer or addr
                    for m in self.mav_rx.parse_buffer(data) or []:
                        if m.get_type() == "HIL_ACTUATOR_CONTROLS":
                            arrivals.append(t)
        return arrivals


def telemetry_now(gport: int) -> dict | None:
    lk = Link(f"udpout:127.0.0.1:{gport}", "bench", 254, 190)
    try:
        end = time.monotonic() + 3.0
        nxt = 0.0
        while time.monotonic() < end:
            if time.monotonic() > nxt:
                lk.send(heartbeat(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE))
                nxt = time.monotonic() + 0.3
            if select.select([lk], [], [], 0.05)[0]:
                for m in lk.read():
                    f = telemetry.decode_funnel(m)
                    if f is not None:
                        return f
        return None
    finally:
        lk.close()


def figures(arr: list[float], dur: float) -> dict:
    a = np.asarray(arr)
    gaps = np.diff(a) * 1e3 if a.size > 1 else np.array([np.nan])
    span = float(a[-1] - a[0]) if a.size > 1 else math.nan
    return {"commands": int(a.size), "rate_hz": round((a.size - 1) / span, 1),
            "gap_ms_p50": round(float(np.percentile(gaps, 50)), 2),
            "gap_ms_p99": round(float(np.percentile(gaps, 99)), 2), "gap_ms_max": round(float(gaps.max()), 2)}


@pytest.mark.slow
def test_bench_floods_do_not_delay_the_tick(procs, tmp_path):
    veh = Vehicle()
    cfg = daemon_cfg(f"udpout:127.0.0.1:{veh.port}", loop={"clock": "wall", "rate_hz": 100.0},
                     safety={"freshness_timeout_s": 0.5, "recovery_s": 0.2, "max_time_jump_s": 5.0})
    stats_path = tmp_path / "stats.json"
    base = os.environ.get("RT_BENCH_ROOT")      # another checkout's rtd (e.g. main) for before/after figures
    rtd_start = procs if not base else (lambda argv: procs(["env", f"PYTHONPATH={base}", *argv[:1], "-P", *argv[1:]]))
    rtd, gport = start_daemon(rtd_start, tmp_path, cfg, args=("--stats", str(stats_path)))
    rows = {}
    try:
        veh.run(3.0, 100.0)                                  # settle: peer known, armed, law running
        for name in ("baseline", "gcs_flood", "vehicle_flood"):
            before = telemetry_now(gport)
            child = None
            if name == "gcs_flood":
                child = subprocess.Popen([PY, "-c", FLOODER, str(ROOT), "gcs", str(gport), "20000", str(PHASE_S)],
                                         stdout=subprocess.PIPE, text=True, env=env())
            elif name == "vehicle_flood":
                rtd_port = veh.peer[1]
                child = subprocess.Popen([PY, "-c", FLOODER, str(ROOT), "veh", str(rtd_port), "20000",
                                          str(PHASE_S), str(veh.sock.fileno()), str(veh.usec() + 20000)],
                                         stdout=subprocess.PIPE, text=True, env=env(), pass_fds=(veh.sock.fileno(),))
                # the child owns the odometry stream now; the parent only listens
            time.sleep(0.3 if child else 0.0)
            veh.drain()                                       # commands queued meanwhile: not timed
            arr = veh.run(PHASE_S - 0.6 if child else PHASE_S, None if name == "vehicle_flood" else 100.0)
            sent = ""
            if child is not None:
                out, _ = child.communicate(timeout=30)
                sent = out.strip()
            veh.run(1.0, 100.0)
            after = telemetry_now(gport)
            row = figures(arr, PHASE_S - 0.6 if child else PHASE_S)
            if before and after:
                row.update(overruns=int(after["overruns"] - before["overruns"]),
                           skipped=None if math.isnan(after["skipped"]) else int(after["skipped"] - before["skipped"]),
                           reported_rate_hz=round(after["rate_hz"], 1), mode=int(after["mode"]),
                           bad_frames=int(after["bad_frames"]), gcs_clients=int(after["gcs_clients"]))
            row["flood"] = sent
            rows[name] = row
    finally:
        assert rtd.terminate(10.0) == 0
    stats = json.loads(stats_path.read_text())
    print("\nFLOOD BENCH (rtd 100 Hz wall clock; commands timed at the vehicle):")
    for k, v in rows.items():
        print(f"  {k:14s} {json.dumps(v)}")
    print(f"  rtd{' (' + base + ')' if base else ''}: overruns {stats['overruns']} skipped {stats['skipped']} "
          f"ticks {stats['ticks']} tick_us p50/p99 {stats['tick_us_p50']}/{stats['tick_us_p99']} "
          f"gcs {stats['links']['gcs']}")
    assert all(r["commands"] > 0 for r in rows.values())
    assert "SENT" in rows["gcs_flood"]["flood"] and "SENT" in rows["vehicle_flood"]["flood"]
