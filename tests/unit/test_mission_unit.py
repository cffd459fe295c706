"""Mission files, operator scripts, the [mission] table, the route planning of missions, the vehicle side
of the protocol in-process (a stored upload while the law is not running), and the switch markers of the
plots."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from daemon.config import config_from_dict
from daemon.mission import MissionConfig, MissionManager, routes_from, validate_items
from sitl.scenario import load_scenario
from sitl.script import load_script
from tracking.laws import make_controller
from vehicle.params import ConfigError
from wire.mavlink import M, new_mav
from wire.mission import MissionItem, item_from_msg, item_int_msg
from wire.mission_file import MissionFileError, read_plan, read_wpl, write_wpl


WPL = "QGC WPL 110\n0\t1\t1\t16\t0\t0\t0\tnan\t2.0\t0.0\t4.0\t1\n1\t0\t1\t19\t10\t0\t0\t0\t6.0\t1.5\t4.0\t1\n"
PLAN = ('{"fileType": "Plan", "version": 1, "mission": {"items": ['
        '{"type": "SimpleItem", "command": 16, "frame": 1, "params": [0, 0, 0, null, 1.0, 2.0, 3.0]},'
        '{"type": "SimpleItem", "command": 178, "frame": 2, "params": [1, 0.3, -1, 0, 0, 0, 0]}]}}')


def test_mission_files_parse_and_round_trip():
    a = read_wpl(WPL)
    assert [(i.seq, i.command, i.x, i.y, i.z, i.param1) for i in a] == [(0, 16, 2.0, 0.0, 4.0, 0.0),
                                                                        (1, 19, 6.0, 1.5, 4.0, 10.0)]
    assert math.isnan(a[0].param4) and read_wpl(write_wpl(a))[1] == a[1]
    b = read_plan(PLAN)
    assert (b[0].x, b[0].y, b[0].z) == (1.0, 2.0, 3.0) and math.isnan(b[0].param4) and b[1].param2 == 0.3
    with pytest.raises(MissionFileError, match="SimpleItem"):
        read_plan(PLAN.replace('"SimpleItem", "command": 178', '"ComplexItem", "command": 178'))
    with pytest.raises(MissionFileError, match="12 fields"):
        read_wpl("QGC WPL 110\n0\t1\t1\t16\n")
    with pytest.raises(MissionFileError, match="sequence"):
        read_wpl(WPL.replace("\n1\t0", "\n5\t0"))


def test_mission_item_int_scales_local_xy_by_1e4():
    it = MissionItem(0, M.MAV_FRAME_LOCAL_NED, M.MAV_CMD_NAV_WAYPOINT, x=12.3456, y=-0.0001, z=4.0)
    msg = item_int_msg(it, 1, 191)
    assert (msg.x, msg.y) == (123456, -1)
    mav = new_mav(255, 190)
    back = mav.parse_char(msg.pack(mav))
    assert item_from_msg(back).x == pytest.approx(12.3456) and item_from_msg(back, 1e7).x == pytest.approx(0.0123456)


def test_mission_table_is_validated_naming_the_key():
    base = {"reference": {"type": "waypoints", "points": [[0, 0, 1], [5, 0, 1]], "speed": 0.2}}
    assert config_from_dict(dict(base, mission={"speed_m_s": 0.3})).mission.speed_m_s == 0.3
    with pytest.raises(ConfigError, match=r"^mission\.speed_m_s"):
        config_from_dict(dict(base, mission={"speed_m_s": 0.9}))
    with pytest.raises(ConfigError, match=r"^mission\.bogus"):
        config_from_dict(dict(base, mission={"bogus": 1}))


def test_routes_stop_where_the_items_say():
    wp = lambda x, y, hold=0.0, yaw=math.nan, cmd=M.MAV_CMD_NAV_WAYPOINT, p2=0.0, seq=0: MissionItem(  # noqa: E731
        seq, M.MAV_FRAME_LOCAL_NED, cmd, hold, p2, 0.0, yaw, x, y, 2.0)
    items = [wp(1, 0, seq=0), wp(5, 0, seq=1), wp(5, 4, seq=2, hold=3.0), wp(0, 0, cmd=M.MAV_CMD_DO_CHANGE_SPEED,
             p2=0.4, seq=3), wp(9, 4, seq=4), wp(9, 8, seq=5, yaw=1.0), wp(9, 12, seq=6, cmd=M.MAV_CMD_NAV_LOITER_UNLIM),
             wp(0, 12, seq=7)]
    r = routes_from(items, 0, MissionConfig())
    assert [x.seqs for x in r] == [(0,), (1, 2), (4, 5), (6,)]
    assert [x.speed for x in r] == [0.2, 0.2, 0.4, 0.4]
    assert r[1].stop.hold_s == 3.0 and r[2].stop.yaw == 1.0 and math.isinf(r[3].stop.hold_s)
    assert [x.seqs for x in routes_from(items, 4, MissionConfig())] == [(4,), (5,), (6,)]
    with pytest.raises(ValueError, match="max_accel"):
        validate_items(items, MissionConfig(max_accel_m_s2=0.05, max_speed_m_s=0.5))


def test_operator_script_loads_and_names_bad_keys(tmp_path):
    ev = load_script("sitl/scripts/operator-600s.toml")
    assert [e.kind for e in ev] == ["upload", "upload", "goto", "upload", "goto", "hold"]
    assert len(ev[1].items) == 5 and ev[2].target == (4.0, 6.0, 3.5) and ev[2].yaw == 1.0
    p = tmp_path / "s.toml"
    p.write_text('[[events]]\nt = 1.0\nkind = "goto"\nx = 1\ny = 2\n')
    with pytest.raises(ConfigError, match=r"events\[0\]\.z"):
        load_script(p)
    p.write_text('[[events]]\nt = 1.0\nkind = "hold"\nfile = "x"\n')
    with pytest.raises(ConfigError, match=r"events\[0\]\.file"):
        load_script(p)


class _Link:
    def __init__(self):
        self.sent = []

    def send(self, m):
        self.sent.append(m)


class _Links:
    def __init__(self):
        self.texts, self.sent = [], []

    def statustext(self, sev, text):
        self.texts.append(text)

    def send_all(self, m):
        self.sent.append(m)

    def send_telemetry(self, msgs):
        self.sent.extend(msgs)


def _msg(m, src=(255, 190)):
    """`m` as received: packed and parsed, so it has a source."""
    mav = new_mav(*src)
    return mav.parse_char(m.pack(mav))


def test_upload_while_the_law_is_not_running_is_stored_and_flown_at_the_first_active_tick():
    sc = load_scenario("sitl/scenarios/pipeline.toml")
    ctrl = make_controller("blf", sc.vehicle, sc.reference(), sc.boundaries, sc.controller_tables, period=sc.dt)
    safety = SimpleNamespace(output_enabled=False)
    eta = np.array([-0.3, 0.0, 4.0, 0.0, 0.0, 0.0])
    odom = SimpleNamespace(last_time_usec=0, state=lambda: (eta, np.zeros(6)))
    stats = SimpleNamespace(last_out=None)
    links, lk = _Links(), _Link()
    mm = MissionManager(MissionConfig(), ctrl, safety, odom, stats, links, 1, 191)
    items = [MissionItem(0, M.MAV_FRAME_LOCAL_NED, M.MAV_CMD_NAV_WAYPOINT, x=3.0, y=0.0, z=4.0),
             MissionItem(1, M.MAV_FRAME_LOCAL_NED, M.MAV_CMD_NAV_WAYPOINT, x=3.0, y=3.0, z=4.0)]
    mm.on_message(lk, _msg(M.MAVLink_mission_count_message(1, 191, 2, 0)), 0.0)
    for it in items:
        mm.on_message(lk, _msg(item_int_msg(it, 1, 191)), 0.0)
    mm.service(0.0)
    acks = [m for m in lk.sent if m.get_type() == "MISSION_ACK"]
    assert [a.type for a in acks] == [M.MAV_MISSION_ACCEPTED] and mm.intent == ("mission", 0)
    assert ctrl.switch_pending and any("stored" in t for t in links.texts)
    ref_before = ctrl.reference
    safety.output_enabled = True                       # armed: the first active tick applies the switch
    out = ctrl.step(0.0, eta, np.zeros(6))
    stats.last_out = out
    mm.service(0.01)
    assert ctrl.reference is not ref_before and not ctrl.switch_pending
    assert [r.accepted for r in mm.switch_log] == [True]
    assert len([m for m in lk.sent if m.get_type() == "MISSION_ACK"]) == 1      # no second ACK
    cur = [m for m in links.sent if m.get_type() == "MISSION_CURRENT"]
    assert cur and cur[-1].total == 2 and cur[-1].mission_state == M.MISSION_STATE_ACTIVE


def test_switch_times_are_the_funnel_restarts():
    from analysis.plot import switch_times
    t = np.arange(10.0)
    ro = np.array([3, 2.5, 2, 1.6, 2.2, 1.9, 1.7, 1.5, 1.4, 1.3])
    yb = np.array([.5, .4, .3, .25, .22, .2, .35, .3, .26, .24])
    assert switch_times({"t": t, "r_outer": ro, "yaw_bound": yb}).tolist() == [4.0, 6.0]


def test_limits_allow_float32_parameters_at_the_limit():
    """DO_CHANGE_SPEED 0.3 m/s arrives as float32 0.30000001: on 1 m turns that is the 0.3 rad/s limit, not above."""
    f32 = float(np.float32(0.3))
    mk = lambda seq, x, y, cmd=M.MAV_CMD_NAV_WAYPOINT, p2=0.0: MissionItem(  # noqa: E731
        seq, M.MAV_FRAME_LOCAL_NED, cmd, 0.0, p2, 0.0, math.nan, x, y, 2.0)
    items = [mk(0, 0, 0), mk(1, 0, 0, M.MAV_CMD_DO_CHANGE_SPEED, f32), mk(2, 6, 0), mk(3, 6, 4)]
    validate_items(items, MissionConfig())
    with pytest.raises(ValueError, match="yaw rate"):
        validate_items(items[:1] + [mk(1, 0, 0, M.MAV_CMD_DO_CHANGE_SPEED, 0.31)] + items[2:],
                       MissionConfig(max_accel_m_s2=0.2))
