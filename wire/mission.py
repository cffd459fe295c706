"""The MAVLink mission protocol as rtd speaks it: mission items as values, their MISSION_ITEM_INT /
MISSION_ITEM encoding, and a ground-station client (upload, download) used by rtctl, rt-sitl's scripted
runs and the tests. The vehicle side is daemon/mission.py; docs/operating.md#missions describes both.

Local frames: MISSION_ITEM_INT carries x and y as integers, metres * 1e4 for local frames in the
protocol's definition (`INT_XY_SCALE_SPEC`); MAVProxy (its `wp_to_mission_item_int`) and ArduPilot scale
every positional item by 1e7 whatever the frame (`INT_XY_SCALE_MAVPROXY`). rtd uses the spec's scale
unless `mission.int_xy_scale` says otherwise; MISSION_ITEM (floats, metres) is unambiguous.
"""
from __future__ import annotations

import math
import select
import time
from dataclasses import dataclass, field, replace

from .mavlink import M

INT_XY_SCALE_SPEC = 1e4
INT_XY_SCALE_MAVPROXY = 1e7
MISSION = M.MAV_MISSION_TYPE_MISSION

#: NAMED_VALUE_FLOAT names rtd sends with its telemetry while a mission / target is flown
NVF_WP_DIST = "wp_dist"            # m, vehicle to the current item's point (or the guided / hold point)
NVF_PROGRESS = "mis_prog"          # 0..1, time along the planned reference

RESULT_NAMES = {getattr(M, k): k for k in dir(M) if k.startswith("MAV_MISSION_") and not k.startswith(
    ("MAV_MISSION_TYPE", "MAV_MISSION_RESULT_ENUM"))}
STATE_NAMES = {getattr(M, k): k.removeprefix("MISSION_STATE_").lower() for k in dir(M)
               if k.startswith("MISSION_STATE_") and k != "MISSION_STATE_ENUM_END"}
NAV_COMMANDS = (M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_TIME, M.MAV_CMD_NAV_LOITER_UNLIM)

#: The armed-pose frame of rtd's missions and guided targets: MAV_FRAME_LOCAL_FRD, "FRD local tangent frame
#: (x: Forward, y: Right, z: Down) with origin fixed relative to earth; the forward axis is aligned to the
#: front of the vehicle in the horizontal plane". rtd fixes that origin and forward axis at the vehicle's
#: pose at the last arm (docs/operating.md#missions-in-the-armed-pose-frame). Not LOCAL_OFFSET_NED (origin
#: travels with the vehicle, axes north-east) nor BODY_FRD / BODY_OFFSET_NED (origin and axes travel with it).
ARMED_POSE_FRAME = M.MAV_FRAME_LOCAL_FRD
#: the frames of positional items and guided targets rtd accepts
POSITION_FRAMES = (M.MAV_FRAME_LOCAL_NED, ARMED_POSE_FRAME)
FRAME_NAMES = {M.MAV_FRAME_LOCAL_NED: "ned", ARMED_POSE_FRAME: "armed_pose", M.MAV_FRAME_MISSION: "mission"}
#: rtctl's --frame names
FRAME_BY_NAME = {"ned": M.MAV_FRAME_LOCAL_NED, "armed_pose": ARMED_POSE_FRAME}


def frame_name(frame: int) -> str:
    """'ned', 'armed_pose', 'mission', or the MAV_FRAME enum name of another frame."""
    if frame in FRAME_NAMES:
        return FRAME_NAMES[frame]
    e = M.enums["MAV_FRAME"].get(frame)
    return e.name if e is not None else str(frame)


@dataclass(frozen=True)
class MissionItem:
    """One mission item; x, y, z in metres for local frames (NED)."""
    seq: int
    frame: int
    command: int
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    current: int = 0
    autocontinue: int = 1
    mission_type: int = MISSION

    @property
    def is_nav(self) -> bool:
        return self.command in NAV_COMMANDS

    @property
    def point(self) -> tuple[float, float, float]:
        return (self.x, self.y, self.z)


def in_frame(items: list[MissionItem], frame: int) -> list[MissionItem]:
    """`items` with every positional item in a local frame rtd flies (POSITION_FRAMES) given `frame`
    instead, numbers unchanged (rtctl mission upload --frame: the same survey flown from the arm pose).
    Items in other frames are left for rtd to judge."""
    return [replace(it, frame=frame) if it.is_nav and it.frame in POSITION_FRAMES else it for it in items]


def is_local(frame: int) -> bool:
    return frame in (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_OFFSET_NED, M.MAV_FRAME_LOCAL_ENU,
                     M.MAV_FRAME_LOCAL_FRD, M.MAV_FRAME_LOCAL_FLU, M.MAV_FRAME_BODY_NED, M.MAV_FRAME_BODY_FRD,
                     M.MAV_FRAME_BODY_OFFSET_NED)


def item_from_msg(m, int_xy_scale: float = INT_XY_SCALE_SPEC) -> MissionItem:
    """A received MISSION_ITEM_INT (x, y scaled: local frames by `int_xy_scale`, global by 1e7) or
    MISSION_ITEM (floats)."""
    x, y = float(m.x), float(m.y)
    if m.get_type() == "MISSION_ITEM_INT":
        if m.x == 0x7FFFFFFF or m.y == 0x7FFFFFFF:        # INT32_MAX: "not given"
            x = math.nan if m.x == 0x7FFFFFFF else x
            y = math.nan if m.y == 0x7FFFFFFF else y
        scale = int_xy_scale if is_local(m.frame) else 1e7
        x, y = x / scale, y / scale
    return MissionItem(int(m.seq), int(m.frame), int(m.command), float(m.param1), float(m.param2),
                       float(m.param3), float(m.param4), x, y, float(m.z), int(m.current), int(m.autocontinue),
                       int(getattr(m, "mission_type", MISSION)))


def _scaled(v: float, scale: float) -> int:
    if not math.isfinite(v):
        return 0x7FFFFFFF
    return max(-0x7FFFFFFF, min(0x7FFFFFFE, int(round(v * scale))))


def item_int_msg(it: MissionItem, target_system: int, target_component: int,
                 int_xy_scale: float = INT_XY_SCALE_SPEC):
    scale = int_xy_scale if is_local(it.frame) else 1e7
    return M.MAVLink_mission_item_int_message(
        target_system, target_component, it.seq, it.frame, it.command, it.current, it.autocontinue,
        it.param1, it.param2, it.param3, it.param4, _scaled(it.x, scale), _scaled(it.y, scale), it.z,
        it.mission_type)


def item_float_msg(it: MissionItem, target_system: int, target_component: int):
    return M.MAVLink_mission_item_message(
        target_system, target_component, it.seq, it.frame, it.command, it.current, it.autocontinue,
        it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z, it.mission_type)


# ---- ground-station side ------------------------------------------------------------------------------------

@dataclass
class TransferOutcome:
    result: int | None                    # MAV_MISSION_RESULT of the vehicle's MISSION_ACK; None: none came
    items: list[MissionItem] = field(default_factory=list)     # download: the items received
    log: list[str] = field(default_factory=list)                # what was sent and received, in order
    elapsed_s: float = 0.0

    @property
    def result_name(self) -> str:
        return "no answer" if self.result is None else RESULT_NAMES.get(self.result, str(self.result))


def _recv(link, timeout: float) -> list:
    if select.select([link], [], [], max(0.0, timeout))[0]:
        return link.read()
    return []


class MissionClient:
    """Mission transfers with one vehicle component over a `wire.mavlink.Link`. `recv(timeout)` returns the
    messages received (default: select + read on the link); every other message is handed to `other`."""

    def __init__(self, link, target_system: int = 1, target_component: int = 191, recv=None, other=None,
                 int_xy_scale: float = INT_XY_SCALE_SPEC):
        self.link = link
        self.ts, self.tc = int(target_system), int(target_component)
        self.recv = recv or (lambda timeout: _recv(link, timeout))
        self.other = other or (lambda m: None)
        self.scale = float(int_xy_scale)

    def _from_vehicle(self, m) -> bool:
        return m.get_srcSystem() == self.ts and m.get_srcComponent() == self.tc

    def upload(self, items: list[MissionItem], timeout: float = 10.0, retry_s: float = 1.5) -> TransferOutcome:
        """MISSION_COUNT, then each item the vehicle requests (MISSION_REQUEST_INT -> MISSION_ITEM_INT,
        MISSION_REQUEST -> MISSION_ITEM), until its MISSION_ACK; MISSION_COUNT is resent after `retry_s`
        without a request."""
        out = TransferOutcome(None)
        t0 = time.monotonic()
        end = t0 + timeout
        last_rx = -math.inf
        items = [MissionItem(**{**it.__dict__, "seq": i}) for i, it in enumerate(items)]
        while time.monotonic() < end:
            now = time.monotonic()
            if now - last_rx >= retry_s:
                self.link.send(M.MAVLink_mission_count_message(self.ts, self.tc, len(items), MISSION))
                out.log.append(f"-> MISSION_COUNT count={len(items)}")
                last_rx = now
            for m in self.recv(min(0.05, end - now)):
                if not self._from_vehicle(m):
                    continue
                t = m.get_type()
                if t in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and m.mission_type == MISSION:
                    last_rx = time.monotonic()
                    out.log.append(f"<- {t} seq={m.seq}")
                    if 0 <= m.seq < len(items):
                        it = items[m.seq]
                        self.link.send(item_int_msg(it, self.ts, self.tc, self.scale) if t == "MISSION_REQUEST_INT"
                                       else item_float_msg(it, self.ts, self.tc))
                        out.log.append(f"-> {'MISSION_ITEM_INT' if t == 'MISSION_REQUEST_INT' else 'MISSION_ITEM'} "
                                       f"seq={m.seq}")
                elif t == "MISSION_ACK" and m.mission_type == MISSION:
                    out.result = int(m.type)
                    out.log.append(f"<- MISSION_ACK {out.result_name}")
                    out.elapsed_s = time.monotonic() - t0
                    return out
                else:
                    self.other(m)
        out.elapsed_s = time.monotonic() - t0
        return out

    def download(self, timeout: float = 10.0, retry_s: float = 1.0, use_int: bool = True) -> TransferOutcome:
        """MISSION_REQUEST_LIST, MISSION_COUNT, then MISSION_REQUEST_INT for each item, MISSION_ACK ACCEPTED."""
        out = TransferOutcome(None)
        t0 = time.monotonic()
        end = t0 + timeout
        count = None
        got: dict[int, MissionItem] = {}
        last = -math.inf
        while time.monotonic() < end:
            now = time.monotonic()
            if now - last >= retry_s:
                last = now
                if count is None:
                    self.link.send(M.MAVLink_mission_request_list_message(self.ts, self.tc, MISSION))
                    out.log.append("-> MISSION_REQUEST_LIST")
                else:
                    nxt = min(set(range(count)) - set(got))
                    req = M.MAVLink_mission_request_int_message if use_int else M.MAVLink_mission_request_message
                    self.link.send(req(self.ts, self.tc, nxt, MISSION))
                    out.log.append(f"-> MISSION_REQUEST{'_INT' if use_int else ''} seq={nxt}")
            for m in self.recv(min(0.05, end - now)):
                if not self._from_vehicle(m):
                    continue
                t = m.get_type()
                if t == "MISSION_COUNT" and m.mission_type == MISSION and count is None:
                    count = int(m.count)
                    out.log.append(f"<- MISSION_COUNT count={count}")
                    last = -math.inf
                elif t in ("MISSION_ITEM_INT", "MISSION_ITEM") and count is not None and m.mission_type == MISSION:
                    out.log.append(f"<- {t} seq={m.seq}")
                    got[int(m.seq)] = item_from_msg(m, self.scale)
                    last = -math.inf
                elif t == "MISSION_ACK" and m.mission_type == MISSION:
                    out.result = int(m.type)
                    out.log.append(f"<- MISSION_ACK {out.result_name}")
                    out.elapsed_s = time.monotonic() - t0
                    return out
                else:
                    self.other(m)
            if count is not None and len(got) == count:
                self.link.send(M.MAVLink_mission_ack_message(self.ts, self.tc, M.MAV_MISSION_ACCEPTED, MISSION))
                out.log.append("-> MISSION_ACK MAV_MISSION_ACCEPTED")
                out.result = M.MAV_MISSION_ACCEPTED
                out.items = [got[i] for i in range(count)]
                break
        out.elapsed_s = time.monotonic() - t0
        return out


def position_target(x: float, y: float, z: float, yaw: float | None, target_system: int = 1,
                    target_component: int = 191, time_boot_ms: int = 0, frame: int = M.MAV_FRAME_LOCAL_NED):
    """SET_POSITION_TARGET_LOCAL_NED with position (and yaw, unless None) used, everything else ignored;
    `frame` MAV_FRAME_LOCAL_NED or ARMED_POSE_FRAME (x forward, y right, z down from the pose at arm)."""
    mask = (M.POSITION_TARGET_TYPEMASK_VX_IGNORE | M.POSITION_TARGET_TYPEMASK_VY_IGNORE
            | M.POSITION_TARGET_TYPEMASK_VZ_IGNORE | M.POSITION_TARGET_TYPEMASK_AX_IGNORE
            | M.POSITION_TARGET_TYPEMASK_AY_IGNORE | M.POSITION_TARGET_TYPEMASK_AZ_IGNORE
            | M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
            | (M.POSITION_TARGET_TYPEMASK_YAW_IGNORE if yaw is None else 0))
    return M.MAVLink_set_position_target_local_ned_message(
        time_boot_ms, target_system, target_component, frame, mask, x, y, z, 0, 0, 0, 0, 0, 0,
        0.0 if yaw is None else yaw, 0.0)
