"""rtd (a real process, wall clock) on split streams: a fake bridge on 127.0.0.1 (pymavlink) sends
ATTITUDE_QUATERNION at 50 Hz and the position ODOMETRY (q[0] = NaN) at 5 Hz with gaps; rtd stays active
through a short gap and fail-safes on a long one (the position-variance rule, docs/daemon.md *Position
outage*), and recovers when the position returns. Every wait is bounded."""
from __future__ import annotations

import math
import re
import select
import time

from daemon.config import config_from_dict
from wire.mavlink import NAN21, M, Link, new_mav
from vehicle.kinematics import euler_to_quaternion

from test_e2e_mavlink import FakeVehicle, Gcs, daemon_cfg, start_daemon, txt

LIMIT_M = 0.03            # estimator.max_position_uncertainty_m: allows ~1.4 s at 5 Hz with the INS figures
ETA = (1.0, 1.0, 1.4, 0.17, 0.17, -0.35)


class Bridge(FakeVehicle):
    """The vehicle side (test_e2e_mavlink's fake vehicle: rtd's vehicle link is udpout to its socket) sending
    attitude and position streams."""

    def __init__(self):
        super().__init__()
        self.t0 = time.monotonic()
        self.q = [float(c) for c in euler_to_quaternion(*ETA[3:])]

    def send(self, m):
        addr = next(iter(self.link.clients))
        self.link._sock.sendto(m.pack(self.mav), addr)
        self.mav.seq = (self.mav.seq + 1) % 256

    def run(self, seconds: float, position: bool, gcs: Gcs, until=None):
        """Stream for `seconds` (the position too when `position`); stop early when `until(msg)` holds for
        a GCS message (returned)."""
        end = time.monotonic() + seconds
        next_att = next_pos = time.monotonic()
        while time.monotonic() < end:
            now = time.monotonic()
            ms = int((now - self.t0) * 1000)
            if position and now >= next_pos:
                self.send(M.MAVLink_odometry_message(ms * 1000, 1, 12, *ETA[:3], [math.nan, 0.0, 0.0, 0.0],
                                                     0.0, 0.0, 0.0, math.nan, math.nan, math.nan, NAN21, NAN21))
                next_pos += 0.2
            if now >= next_att:
                self.send(M.MAVLink_attitude_quaternion_message(ms, *self.q, 0.0, 0.0, 0.0))
                next_att += 0.02
            if select.select([self.link], [], [], 0.0)[0]:
                self.collect()
            for m in gcs.pump(max(0.0, min(next_att, end) - time.monotonic())):
                if until is not None and until(m):
                    return m
        return None

    def close(self):
        self.link.close()


def failsafe(m) -> bool:
    return m.get_type() == "STATUSTEXT" and "FAILSAFE" in txt(m)


def live(cmds) -> bool:
    return any(c.mode & M.MAV_MODE_FLAG_SAFETY_ARMED and any(c.controls) for c in cmds)


def test_split_streams_short_gap_carried_long_gap_failsafe(procs, tmp_path):
    br = Bridge()
    cfg = daemon_cfg(f"udpout:127.0.0.1:{br.port}", loop={"clock": "wall", "rate_hz": 50.0},
                     safety={"breach_grace_s": 10.0, "divergence_growth_m": 1000.0, "recovery_s": 0.3},
                     arming={"check_funnel": False},
                     odometry={"streams": "split", "rate_hz": 5.0},
                     estimator={"enabled": True, "max_position_uncertainty_m": LIMIT_M})
    allow = config_from_dict(cfg).outage_allowance_s()
    assert 1.0 < allow < 2.0
    rtd, gport = start_daemon(procs, tmp_path, cfg)
    gcs = Gcs(gport)
    try:
        br.wait_peer()
        assert br.run(2.0, True, gcs, failsafe) is None           # streaming: armed, live, no fail-safe
        assert live(br.cmds[-20:]), "rtd did not go live on the split streams"
        assert br.run(0.5, False, gcs, failsafe) is None          # a short gap: carried by the estimate
        assert live(br.cmds[-10:])
        assert br.run(1.5, True, gcs, failsafe) is None
        t_gap = time.monotonic()
        st = br.run(allow + 2.0, False, gcs, failsafe)             # a long gap: the position is lost
        assert st is not None, "no fail-safe on a long position gap"
        waited = time.monotonic() - t_gap
        gcs.pump(0.2)                                              # the rest of its chunks
        text = "".join(txt(m) for _, m in sorted(((m.chunk_seq, m) for _, m in gcs.msgs
                                                 if m.get_type() == "STATUSTEXT" and m.id == st.id and st.id),
                                                key=lambda c: c[0])) or txt(st)
        assert "position lost: uncertainty" in text and f"limit {LIMIT_M:.4f} m" in text, text
        age = float(re.search(r"\(([0-9.]+) s without position\)", text).group(1))
        assert 0.8 * allow <= age <= allow + 0.5 and waited >= 0.8 * allow, (age, waited, allow)
        br.cmds.clear()
        br.run(0.3, False, gcs)
        assert br.cmds and not live(br.cmds)                      # neutral while lost
        rec = br.run(3.0, True, gcs, lambda m: m.get_type() == "STATUSTEXT" and "recovered" in txt(m))
        assert rec is not None, "no recovery when the position returned"
    finally:
        gcs.close()
        br.close()
