"""The mission protocol edge cases against a real rtd process, with raw pymavlink messages: timeouts,
out-of-order requests, duplicates, partial uploads, cancel, refusals with their MAV_MISSION_RESULT, lost
ACK, download, clear, set current, guided and hold. The test plays the vehicle's odometry source (rtd in
lockstep runs its law on every ODOMETRY) and the ground station. Each case records what rtd answered
(`TRANSCRIPT`, printed at the end: `pytest -s`)."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

from wire.mavlink import M, Link, heartbeat
from wire.mission import MISSION, MissionClient, MissionItem, RESULT_NAMES, item_from_msg, item_int_msg, position_target
from test_e2e_mavlink import FakeVehicle, daemon_cfg, start_daemon

ETA = np.array([0.0, 0.0, 2.0, 0.0, 0.0, 0.0])
TIMEOUT_S, RETRIES = 0.2, 3
TRANSCRIPT: list[str] = []


def wp(x, y, z, hold=0.0, yaw=math.nan, seq=0, frame=M.MAV_FRAME_LOCAL_NED, command=M.MAV_CMD_NAV_WAYPOINT,
       p2=0.0):
    return MissionItem(seq, frame, command, hold, p2, 0.0, yaw, x, y, z)


MISSION_A = [wp(2.0, 0.0, 2.0), wp(6.0, 0.0, 2.0), wp(6.0, 4.0, 2.5), wp(2.0, 4.0, 2.5, hold=3.0)]


class Rig:
    """rtd (lockstep) + the odometry source + one GCS link; `recv` keeps odometry flowing at 100 Hz."""

    def __init__(self, procs, tmp_path):
        self.veh = FakeVehicle()
        cfg = daemon_cfg(f"udpout:127.0.0.1:{self.veh.port}",
                         reference={"type": "waypoints", "points": [[0.5, 0.0, 2.0], [10.5, 0.0, 2.0]],
                                    "speed": 0.01, "turn_radius": 0.0},
                         mission={"item_timeout_s": TIMEOUT_S, "max_retries": RETRIES, "max_items": 20,
                                  "progress_hz": 5.0},
                         telemetry={"rate_hz": 5.0, "heartbeat_hz": 2.0})
        cfg["reference"].pop("frame", None)
        cfg["reference"].pop("z_d", None)
        self.proc, gport = start_daemon(procs, tmp_path, cfg)
        self.veh.wait_peer()
        self.gcs = Link(f"udpout:127.0.0.1:{gport}", "gcs", 255, 190)
        self.t_us = 0
        self.next_odom = 0.0
        self.msgs: list = []
        self.gcs.send(heartbeat(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE))
        self.client = MissionClient(self.gcs, 1, 191, recv=self.recv)

    def recv(self, timeout: float) -> list:
        end = time.monotonic() + timeout
        out = []
        while True:
            now = time.monotonic()
            if now >= self.next_odom:
                self.t_us += 10_000
                self.veh.raw(self.veh.frame(self.t_us, ETA, np.zeros(6)))
                self.next_odom = now + 0.01
                self.veh.collect()
            import select
            if select.select([self.gcs], [], [], max(0.0, min(0.01, end - time.monotonic())))[0]:
                new = [m for m in self.gcs.read() if m.get_srcComponent() == 191]
                self.msgs.extend(new)
                out.extend(new)
            if time.monotonic() >= end:
                return out

    def wait(self, pred, timeout: float = 3.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for m in self.recv(0.02):
                if pred(m):
                    return m
        return None

    def send(self, msg):
        self.gcs.send(msg)

    def mission_msgs(self, timeout: float) -> list:
        """Every mission-protocol message rtd sends within `timeout`."""
        keep = ("MISSION_REQUEST_INT", "MISSION_ACK", "MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_CURRENT")
        return [m for m in self.recv(timeout) if m.get_type() in keep and m.get_type() != "MISSION_CURRENT"]

    def download(self) -> list[MissionItem]:
        r = self.client.download(timeout=5.0)
        assert r.result == M.MAV_MISSION_ACCEPTED, r.log
        return r.items


def said(msgs) -> str:
    out = []
    for m in msgs:
        t = m.get_type()
        if t == "MISSION_ACK":
            out.append(f"MISSION_ACK {RESULT_NAMES.get(m.type, m.type).removeprefix('MAV_MISSION_')}")
        elif t == "MISSION_REQUEST_INT":
            out.append(f"MISSION_REQUEST_INT {m.seq}")
        else:
            out.append(t)
    return ", ".join(out) or "nothing"


def note(case: str, answer: str):
    TRANSCRIPT.append(f"{case:<46} -> {answer}")


@pytest.fixture
def rig(procs, tmp_path):
    r = Rig(procs, tmp_path)
    yield r
    r.gcs.close()
    r.veh.close()


def count(n, mt=MISSION):
    return M.MAVLink_mission_count_message(1, 191, n, mt)


def test_mission_protocol_edge_cases(rig):
    # running law: the odometry source makes rtd tick
    assert rig.wait(lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == 1, 10.0), "law never ran"
    # 1. a normal upload, then download: the same items (x, y at 1e-4 m: the spec's local scale)
    up = rig.client.upload(MISSION_A, timeout=5.0, retry_s=1.0)
    note("upload 4 waypoints", " / ".join(up.log))
    assert up.result == M.MAV_MISSION_ACCEPTED, up.log
    assert [line for line in up.log if line.startswith("<- MISSION_REQUEST_INT")] == \
        [f"<- MISSION_REQUEST_INT seq={i}" for i in range(4)]
    got = rig.download()
    assert [(round(i.x, 4), round(i.y, 4), i.z, i.param1) for i in got] == \
        [(i.x, i.y, i.z, i.param1) for i in MISSION_A]
    reached = rig.wait(lambda m: m.get_type() == "MISSION_CURRENT", 3.0)
    assert reached is not None and reached.total == 4 and reached.mission_state == M.MISSION_STATE_ACTIVE

    def items(mission, seqs):
        for s in seqs:
            rig.send(item_int_msg(MissionItem(**{**mission[s].__dict__, "seq": s}), 1, 191))

    # 2. partial upload, then silence: re-requested every item_timeout_s, max_retries times, then CANCELLED
    rig.send(count(3))
    first = rig.mission_msgs(0.1)
    items(MISSION_A, [0])
    t0 = time.monotonic()
    ans = rig.mission_msgs(TIMEOUT_S * (RETRIES + 2))
    el = time.monotonic() - t0
    note("partial upload (item 0 of 3, then silence)", said(first + ans))
    assert [m.seq for m in ans if m.get_type() == "MISSION_REQUEST_INT"] == [1] * (1 + RETRIES)
    assert ans[-1].get_type() == "MISSION_ACK" and ans[-1].type == M.MAV_MISSION_OPERATION_CANCELLED
    print(f"timeout case: {el:.2f} s until the cancel")

    # 3. out of order: item 2 sent when 0 was asked -> 0 asked again, transfer goes on
    rig.send(count(3))
    rig.mission_msgs(0.1)
    items(MISSION_A, [2])
    ans = rig.mission_msgs(0.1)
    note("out-of-order item (2 when 0 asked)", said(ans))
    assert [m.seq for m in ans if m.get_type() == "MISSION_REQUEST_INT"] == [0]
    items(MISSION_A, [0, 0])          # 4. a duplicate: 1 is asked again, once per copy
    ans = rig.mission_msgs(0.1)
    note("duplicate item 0", said(ans))
    assert [m.seq for m in ans if m.get_type() == "MISSION_REQUEST_INT"] == [1, 1]
    # 5. cancel by the ground station: MISSION_ACK CANCELLED mid-transfer -> no more requests, no answer
    rig.send(M.MAVLink_mission_ack_message(1, 191, M.MAV_MISSION_OPERATION_CANCELLED, MISSION))
    ans = rig.mission_msgs(TIMEOUT_S * 3)
    note("cancel mid-transfer (GCS MISSION_ACK CANCELLED)", said(ans))
    assert ans == []
    assert [i.x for i in rig.download()] == [i.x for i in MISSION_A], "the running mission changed"

    # 6. refusals, each with its result; the running mission stays
    bad = {
        "NO_SPACE (count 21 > max_items 20)": ([wp(1, 0, 2)] * 21, M.MAV_MISSION_NO_SPACE),
        "unsupported command (NAV_LAND)": ([wp(3, 0, 2), wp(4, 0, 2, command=M.MAV_CMD_NAV_LAND)],
                                           M.MAV_MISSION_UNSUPPORTED),
        "global frame": ([wp(3, 0, 2, frame=M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)], M.MAV_MISSION_UNSUPPORTED_FRAME),
        "x beyond max_distance_m": ([wp(3, 0, 2), wp(900, 0, 2)], M.MAV_MISSION_INVALID_PARAM5_X),
        "z NaN": ([wp(3, 0, math.nan)], M.MAV_MISSION_INVALID_PARAM7),
        "negative hold time": ([wp(3, 0, 2, hold=-1.0)], M.MAV_MISSION_INVALID_PARAM1),
        "DO_CHANGE_SPEED 2 m/s > max_speed": ([wp(3, 0, 2), wp(0, 0, 0, command=M.MAV_CMD_DO_CHANGE_SPEED,
                                                               p2=2.0), wp(5, 0, 2)], M.MAV_MISSION_INVALID_PARAM2),
        "reversal on a turn": ([wp(3, 0, 2), wp(6, 0, 2), wp(3, 0.01, 2)], M.MAV_MISSION_INVALID),
        "turn radius too large for 0.5 m legs": ([wp(3, 0, 2), wp(3.5, 0, 2), wp(3.5, 0.5, 2), wp(4, 0.5, 2)],
                                                 M.MAV_MISSION_INVALID),
    }
    for name, (mission, result) in bad.items():
        r = rig.client.upload(mission, timeout=5.0)
        note(f"refused: {name}", r.result_name.removeprefix("MAV_MISSION_"))
        assert r.result == result, (name, r.log)
    r = rig.client.download(timeout=5.0)
    assert [i.x for i in r.items] == [i.x for i in MISSION_A], "a refused upload changed the mission"
    rig.send(count(2, M.MAV_MISSION_TYPE_FENCE))
    ans = rig.mission_msgs(0.2)
    note("fence upload (MISSION_COUNT type FENCE)", said(ans))
    assert ans and ans[0].type == M.MAV_MISSION_UNSUPPORTED

    # 7. our ACK lost: the ground station sends the last item again -> the ACK again
    mission_b = [wp(1.0, 1.0, 2.0), wp(4.0, 1.0, 2.0)]
    assert rig.client.upload(mission_b, timeout=5.0).result == M.MAV_MISSION_ACCEPTED
    items(mission_b, [1])
    ans = rig.mission_msgs(0.2)
    note("last item repeated after the ACK (ACK lost)", said(ans))
    assert [m.type for m in ans if m.get_type() == "MISSION_ACK"] == [M.MAV_MISSION_ACCEPTED]

    # 8. set current, download of a missing item, clear
    rig.send(M.MAVLink_mission_set_current_message(1, 191, 1))
    cur = rig.wait(lambda m: m.get_type() == "MISSION_CURRENT" and m.seq == 1, 3.0)
    note("MISSION_SET_CURRENT 1", "MISSION_CURRENT seq 1" if cur else "nothing")
    assert cur is not None
    rig.send(M.MAVLink_mission_request_int_message(1, 191, 7, MISSION))
    ans = rig.mission_msgs(0.2)
    note("MISSION_REQUEST_INT 7 of a 2-item mission", said(ans))
    assert ans and ans[0].get_type() == "MISSION_ACK" and ans[0].type == M.MAV_MISSION_INVALID_SEQUENCE

    # 9. guided: a velocity setpoint is refused (no echo), a position + yaw target moves the reference
    vel = position_target(3.0, 2.0, 2.0, 0.5)
    vel.type_mask &= ~M.POSITION_TARGET_TYPEMASK_VX_IGNORE
    rig.send(vel)
    t = rig.wait(lambda m: m.get_type() == "STATUSTEXT" and b"guided refused" in bytes(m.text, "ascii")
                 if isinstance(m.text, str) else b"guided refused" in m.text, 2.0)
    note("SET_POSITION_TARGET with velocity used", "STATUSTEXT guided refused" if t else "nothing")
    assert t is not None
    rig.send(position_target(3.0, 2.0, 2.0, 0.5))
    echo = rig.wait(lambda m: m.get_type() == "POSITION_TARGET_LOCAL_NED", 2.0)
    note("SET_POSITION_TARGET position + yaw", "POSITION_TARGET_LOCAL_NED echo" if echo else "nothing")
    assert echo is not None and (echo.x, echo.y, echo.z) == (3.0, 2.0, 2.0) and abs(echo.yaw - 0.5) < 1e-6
    cur = rig.wait(lambda m: m.get_type() == "MISSION_CURRENT", 3.0)
    assert cur.mission_state == M.MISSION_STATE_PAUSED

    # 10. hold: COMMAND_LONG NAV_LOITER_UNLIM -> COMMAND_ACK ACCEPTED once the controller switched
    rig.send(M.MAVLink_command_long_message(1, 191, M.MAV_CMD_NAV_LOITER_UNLIM, 0, 0, 0, 0, 0, 0, 0, 0))
    ack = rig.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == M.MAV_CMD_NAV_LOITER_UNLIM, 2.0)
    note("COMMAND_LONG NAV_LOITER_UNLIM (hold)", f"COMMAND_ACK {ack.result}" if ack else "nothing")
    assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED

    rig.send(M.MAVLink_mission_clear_all_message(1, 191, MISSION))
    ack = rig.wait(lambda m: m.get_type() == "MISSION_ACK", 2.0)
    note("MISSION_CLEAR_ALL", said([ack]) if ack else "nothing")
    assert ack.type == M.MAV_MISSION_ACCEPTED and rig.client.download(timeout=5.0).items == []
    print("\n" + "\n".join(TRANSCRIPT))
    # every switch rtd made held the law's feasibility condition: no refusal logged
    assert not rig.proc.err_match(r"event=reference_switch .*accepted=False")
