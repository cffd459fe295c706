"""Missions and guided targets in the armed-pose frame (MAV_FRAME_LOCAL_FRD: x forward along the heading at
arm, y right, z down, from the position at arm), with the real loop (lockstep, fake clock, loopback links):
refused before the first arm, converted to NED with the pose of the last arm, downloaded as uploaded, flown
again from a new arm pose after a re-arm. The conversion itself (tracking.reference.ArmPose) is Fossen 2.18
with phi = theta = 0."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from daemon.mission import MissionConfig, MissionError, items_in_ned, validate_items
from daemon.safety import Mode
from tests.unit.test_daemon_unit import ETA, NU, feed, make_daemon
from tracking.reference import ArmPose
from vehicle.kinematics import wrap_angle
from wire.mavlink import M, new_mav
from wire.mission import ARMED_POSE_FRAME, MissionItem, in_frame, item_int_msg, position_target
from wire.mission_file import read_plan, read_wpl, write_wpl

FRD = ARMED_POSE_FRAME
#: a survey relative to the arm pose: 2 m ahead, then 2 m ahead and 3 m right (0.5 m deeper), holding there
SURVEY = [MissionItem(0, FRD, M.MAV_CMD_NAV_WAYPOINT, param4=math.nan, x=2.0, y=0.0, z=0.0),
          MissionItem(1, FRD, M.MAV_CMD_NAV_WAYPOINT, param4=math.nan, x=2.0, y=3.0, z=0.5),
          MissionItem(2, FRD, M.MAV_CMD_NAV_LOITER_UNLIM, param4=0.5, x=2.0, y=3.0, z=0.5)]


def test_arm_pose_conversion_is_a_rotation_by_the_heading_at_arm():
    pose = ArmPose(10.0, -4.0, 3.0, math.pi / 2)            # heading east
    assert np.allclose(pose.point_to_ned((2.0, 0.0, 0.0)), (10.0, -2.0, 3.0))    # forward = east
    assert np.allclose(pose.point_to_ned((0.0, 1.0, 0.5)), (9.0, -4.0, 3.5))     # right = south
    assert pose.yaw_to_ned(0.25) == pytest.approx(math.pi / 2 + 0.25)
    p = ArmPose.from_eta(ETA)                               # roll and pitch at arm are not used
    assert (p.x, p.y, p.z, p.psi) == (ETA[0], ETA[1], ETA[2], ETA[5])
    q = (1.3, -0.7, 0.2)
    assert np.allclose(p.point_from_ned(p.point_to_ned(q)), q)
    assert np.linalg.norm(np.subtract(p.point_to_ned(q), p.origin)) == pytest.approx(np.linalg.norm(q))
    with pytest.raises(ValueError, match="6 finite"):
        ArmPose.from_eta([0, 0, math.nan, 0, 0, 0])


def test_validation_needs_an_arm_pose_and_judges_the_ned_points():
    cfg = MissionConfig()
    with pytest.raises(MissionError, match="no arm pose yet") as e:
        validate_items(SURVEY, cfg, None)
    assert e.value.result == M.MAV_MISSION_UNSUPPORTED_FRAME
    speed = MissionItem(0, FRD, M.MAV_CMD_DO_CHANGE_SPEED, param2=0.3)         # no point: needs no pose
    with pytest.raises(MissionError, match="item 1: no arm pose yet"):
        validate_items([speed] + [replace(it, seq=it.seq + 1) for it in SURVEY], cfg, None)
    validate_items(SURVEY, cfg, ArmPose(1.0, 2.0, 3.0, 1.0))
    validate_items([speed, replace(SURVEY[0], seq=1, frame=M.MAV_FRAME_LOCAL_NED)], cfg, None)
    with pytest.raises(MissionError, match="NED x = 201") as e:     # 2 m ahead of a pose 199 m north
        validate_items(SURVEY, cfg, ArmPose(199.0, 0.0, 3.0, 0.0))
    assert e.value.result == M.MAV_MISSION_INVALID_PARAM5_X
    with pytest.raises(MissionError, match="frame MAV_FRAME_BODY_FRD") as e:
        validate_items([MissionItem(0, M.MAV_FRAME_BODY_FRD, M.MAV_CMD_NAV_WAYPOINT, x=1.0)], cfg, None)
    assert e.value.result == M.MAV_MISSION_UNSUPPORTED_FRAME
    ned = items_in_ned(SURVEY, ArmPose(1.0, 2.0, 3.0, math.pi), cfg)
    assert [it.frame for it in ned] == [M.MAV_FRAME_LOCAL_NED] * 3
    assert np.allclose([it.point for it in ned], [(-1.0, 2.0, 3.0), (-1.0, -1.0, 3.5), (-1.0, -1.0, 3.5)])
    assert math.isnan(ned[0].param4) and ned[2].param4 == pytest.approx(math.pi + 0.5)


def test_mission_files_and_rtctl_frame_override_carry_the_frame():
    wpl = write_wpl(SURVEY)
    assert wpl.splitlines()[1].split("\t")[2] == "20"
    assert [it.frame for it in read_wpl(wpl)] == [FRD] * 3
    plan = ('{"fileType": "Plan", "mission": {"items": [{"type": "SimpleItem", "command": 16, "frame": 20, '
            '"params": [0, 0, 0, null, 2.0, 0.0, 0.0]}]}}')
    assert read_plan(plan)[0].frame == FRD
    speed = MissionItem(1, M.MAV_FRAME_MISSION, M.MAV_CMD_DO_CHANGE_SPEED, param2=0.3)
    ned = [MissionItem(0, M.MAV_FRAME_LOCAL_NED, M.MAV_CMD_NAV_WAYPOINT, x=1.0), speed]
    assert [it.frame for it in in_frame(ned, FRD)] == [FRD, M.MAV_FRAME_MISSION]


class _Link:
    """A ground station's link as rtd's loop sees it (answers recorded)."""
    name = "gcs"
    signing = None

    def __init__(self):
        self.sent = []

    def send(self, m):
        self.sent.append(m)

    def send_to(self, peer, m):
        self.sent.append(m)

    def of(self, kind):
        return [m for m in self.sent if m.get_type() == kind]


def _rx(m):
    mav = new_mav(255, 190)
    return mav.parse_char(m.pack(mav))


def _upload(dm, lk, items, now):
    mm = dm.mission
    mm.on_message(lk, _rx(M.MAVLink_mission_count_message(1, 191, len(items), 0)), now)
    for it in items:
        mm.on_message(lk, _rx(item_int_msg(it, 1, 191)), now)
    mm.service(now)


def _texts(dm):
    return [t for _, t in dm.links.vehicle.statustexts()]


def _arm_at(dm, clock, k, eta):
    """COMMAND_LONG ARM_DISARM through the loop, then the first law tick after the arm (its pose)."""
    lk = _Link()
    dm.on_command(lk, _rx(M.MAVLink_command_long_message(1, 191, M.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                         1, 0, 0, 0, 0, 0, 0)))
    assert [a.result for a in lk.of("COMMAND_ACK")] == [M.MAV_RESULT_ACCEPTED]
    clock.t += 0.001
    feed(dm, clock, k, eta, NU)                      # the first law tick after the arm: the arm pose
    assert dm.safety.mode == Mode.ACTIVE


def _planned_points(dm):
    """The NED point the planned reference is at when it reaches each item (before the blend: `new`)."""
    ref = dm.ctrl.reference
    return {seq: ref.new.sample(t).p for t, seq in ref.marks}


@pytest.mark.parametrize("config_ref", ["ned", "armed_pose"])
def test_armed_pose_mission_refused_before_arm_then_flown_from_each_arm_pose(config_ref):
    # the configured reference: 0.5 m from the vehicle (ETA), absolute or anchored at the arm (a switch needs
    # an error outside the inner sphere sqrt(eps_1b) = 0.3 m, docs/control-law.md)
    start = [[1.5, -2.0, 2.5], [1.51, -2.0, 2.5]] if config_ref == "ned" else [[0, 0.5, 0], [0.01, 0.5, 0]]
    ref = {"type": "waypoints", "frame": config_ref, "points": start, "speed": 0.001,
           "yaw": 2.9 if config_ref == "ned" else 0.0}
    dm, clock, cap = make_daemon(arming__auto_arm=False, arming__arm_healthy_s=0.0, reference=ref)
    lk = _Link()
    try:
        for k in range(3):
            clock.t += 0.001
            feed(dm, clock, k)
        _upload(dm, lk, SURVEY, clock())                 # never armed: no frame to put it in
        assert [a.type for a in lk.of("MISSION_ACK")] == [M.MAV_MISSION_UNSUPPORTED_FRAME]
        assert any("mission refused: UNSUPPORTED_FRAME: item 0: no arm pose yet" in t for t in _texts(dm))
        assert dm.mission.items == [] and dm.mission.arm_pose is None
        dm.mission.on_message(lk, _rx(position_target(1.0, 0.0, 0.0, None, frame=FRD)), clock())
        assert lk.of("POSITION_TARGET_LOCAL_NED") == [] and any("guided refused: no arm pose" in t for t in _texts(dm))

        eta1 = ETA.copy()                                # (1, -2, 2.5), heading 2.9 rad
        _arm_at(dm, clock, 3, eta1)
        pose1 = dm.mission.arm_pose                      # the pose as the odometry carried it (float32)
        assert np.allclose((pose1.x, pose1.y, pose1.z, pose1.psi), eta1[[0, 1, 2, 5]], atol=1e-5)
        _upload(dm, lk, SURVEY, clock())
        clock.t += 0.001
        feed(dm, clock, 4, eta1, NU)                     # the switch is applied in this tick's step
        dm.mission.service(clock())
        assert [a.type for a in lk.of("MISSION_ACK")][-1] == M.MAV_MISSION_ACCEPTED, _texts(dm)
        pts = _planned_points(dm)
        for it in SURVEY[:2]:
            assert np.allclose(pts[it.seq], pose1.point_to_ned(it.point), atol=1e-9), it.seq
        end = dm.ctrl.reference.sample(1e6)              # holding at the last item, its yaw from the arm heading
        assert np.allclose(end.p, pose1.point_to_ned(SURVEY[2].point))
        assert abs(wrap_angle(end.psi - pose1.psi - 0.5)) < 1e-9
        # the download is the mission as uploaded: frame and numbers relative to the arm pose
        dm.mission.on_message(lk, _rx(M.MAVLink_mission_request_list_message(1, 191, 0)), clock())
        for s in range(3):
            dm.mission.on_message(lk, _rx(M.MAVLink_mission_request_int_message(1, 191, s, 0)), clock())
        got = lk.of("MISSION_ITEM_INT")
        assert [(g.frame, g.x / 1e4, g.y / 1e4, g.z) for g in got] == [(FRD, it.x, it.y, it.z) for it in SURVEY]
        assert got[2].param4 == pytest.approx(0.5)
        # a guided target in the frame: converted with the same pose, echoed in the frame it was given in
        dm.mission.on_message(lk, _rx(position_target(1.0, -1.0, 0.2, 0.3, frame=FRD)), clock())
        clock.t += 0.001
        feed(dm, clock, 5, eta1, NU)
        dm.mission.service(clock())
        echo = lk.of("POSITION_TARGET_LOCAL_NED")[-1]
        assert (echo.coordinate_frame, round(echo.x, 4), round(echo.y, 4)) == (FRD, 1.0, -1.0)
        g = dm.ctrl.reference.sample(1e6)
        assert np.allclose(g.p, pose1.point_to_ned((1.0, -1.0, 0.2)), atol=1e-6)
        assert abs(wrap_angle(g.psi - pose1.psi - 0.3)) < 1e-6
        dm.mission.on_message(lk, _rx(M.MAVLink_mission_set_current_message(1, 191, 1)), clock())
        clock.t += 0.001
        feed(dm, clock, 6, eta1, NU)
        dm.mission.service(clock())
        assert dm.mission.intent == ("mission", 1)

        # disarm, drift, arm again elsewhere with another heading: the mission is flown from the new pose
        # (the resume is a switch from the running reference: the new pose must be inside its funnels)
        dm.safety.disarm()
        eta2 = np.array([1.8, -1.2, 2.2, 0.0, 0.0, 2.6])
        for k in range(7, 10):
            clock.t += 0.001
            feed(dm, clock, k, eta2, NU)
        _arm_at(dm, clock, 10, eta2)
        pose2 = dm.mission.arm_pose
        assert np.allclose((pose2.x, pose2.y, pose2.z, pose2.psi), eta2[[0, 1, 2, 5]], atol=1e-5)
        dm.mission.service(clock())
        assert dm.mission.intent[0] == "mission"
        pts = _planned_points(dm)
        assert np.allclose(pts[1], pose2.point_to_ned(SURVEY[1].point), atol=1e-9)
        assert not any("law exception" in t for t in _texts(dm))
        assert dm.safety.mode == Mode.ACTIVE
    finally:
        dm.close()
