"""ArduPilot as odometry source and thruster sink: the pure pieces (wire.ardupilot), the PWM map, the
RC-override output, the autopilot session, the odometry source, config keys.

Real sockets on 127.0.0.1 only where a link is needed; fake clocks; every loop bounded."""
from __future__ import annotations

import math

import numpy as np
import pytest

from daemon.ardupilot import AutopilotSession
from daemon.config import config_from_dict, parse_output
from daemon.odometry_input import NO_EKF_ORIGIN, ArduPilotOdometry, OdometryInput, SourceState
from daemon.outputs import RcOverrideOutput, SignedSquarePwm
from daemon.safety import Mode
from tests.unit.test_daemon_unit import base_config, with_key
from vehicle.kinematics import euler_to_quaternion, rotation
from vehicle.params import ConfigError
from wire import ardupilot as ap
from wire.mavlink import Link, dialect_module, new_mav
from wire.odometry import OdometryLimits, check_odometry
from wire.telemetry import Fault

A = dialect_module("ardupilotmega")


def wire_msg(msg, sysid=1, comp=1):
    """`msg` as received: packed with (sysid, comp) and parsed back (header fields set)."""
    mav = new_mav(sysid, comp, "ardupilotmega")
    return mav.parse_buffer(msg.pack(mav))[0]


# ---- rotation and join ------------------------------------------------------------------------------------

def random_quaternions(n, seed=3):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_quaternion_matrix_is_a_rotation_and_matches_the_euler_one():
    rng = np.random.default_rng(1)
    for _ in range(200):
        phi, th, psi = rng.uniform(-3.1, 3.1), rng.uniform(-1.5, 1.5), rng.uniform(-3.1, 3.1)
        R = ap.quaternion_matrix(*euler_to_quaternion(phi, th, psi))
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.linalg.det(R) == pytest.approx(1.0)
        assert np.allclose(R, rotation(phi, th, psi), atol=1e-12)


def test_ned_to_body_preserves_length_and_inverts():
    rng = np.random.default_rng(2)
    for q in random_quaternions(200):
        v = rng.normal(size=3) * 2.0
        vb = ap.ned_to_body(q, v)
        assert np.linalg.norm(vb) == pytest.approx(np.linalg.norm(v), rel=1e-12)
        assert np.allclose(ap.quaternion_matrix(*q) @ vb, v, atol=1e-12)      # p_dot = R nu_1


def test_heading_east_moving_north_is_sideways_to_port():
    q = euler_to_quaternion(0.0, 0.0, math.pi / 2)        # nose east
    assert np.allclose(ap.ned_to_body(q, (1.0, 0.0, 0.0)), (0.0, -1.0, 0.0), atol=1e-12)
    assert np.allclose(ap.ned_to_body(q, (0.0, 1.0, 0.0)), (1.0, 0.0, 0.0), atol=1e-12)


def att(t, q=(1.0, 0.0, 0.0, 0.0), rates=(0.0, 0.0, 0.1)):
    return ap.Attitude(t, tuple(q), tuple(rates))


def pos(t, p=(1.0, 2.0, 3.0), v=(0.5, 0.0, 0.0)):
    return ap.Position(t, tuple(p), tuple(v))


def test_join_pairs_equal_times_and_rotates():
    j = ap.OdometryJoin(tolerance_ms=5)
    q = euler_to_quaternion(0.0, 0.0, math.pi / 2)
    assert j.add_attitude(att(100, q)) is None
    out = j.add_position(pos(100))
    assert out is not None and out.time_boot_ms == 100 and out.dt_ms == 0
    assert np.allclose(out.v_body, (0.0, -0.5, 0.0)) and out.p == (1.0, 2.0, 3.0) and out.rates == (0.0, 0.0, 0.1)
    f = ap.odometry_fields(out)
    assert f["time_usec"] == 100_000 and f["frame_id"] == 1 and f["child_frame_id"] == 12


def test_join_tolerance_order_and_monotonic_output():
    j = ap.OdometryJoin(tolerance_ms=5)
    assert j.add_position(pos(200)) is None
    assert j.add_attitude(att(207)) is None              # 7 ms apart: no pair
    out = j.add_position(pos(209))                       # 2 ms from the attitude: paired
    assert out is not None and out.time_boot_ms == 207 and out.dt_ms == 2
    assert j.add_attitude(att(205)) is None              # older than the last output: never given
    assert j.add_position(pos(205)) is None
    assert j.pairs == 1
    assert j.add_attitude(att(210)) is None and j.add_position(pos(210)) is not None
    # several candidates: the nearest one pairs
    j.add_position(pos(300))
    j.add_position(pos(303))
    assert j.add_attitude(att(302)).dt_ms == 1


def test_join_buffers_are_bounded_and_a_reboot_clears_them():
    j = ap.OdometryJoin(tolerance_ms=2, depth=4)
    for k in range(20):                                  # attitude only (no EKF origin): nothing pairs
        assert j.add_attitude(att(1000 + 10 * k)) is None
    assert len(j.att) == 4 and j.unpaired == 16
    j.add_attitude(att(5000))
    assert j.add_position(pos(5000)) is not None
    assert j.add_attitude(att(50)) is None               # time went back 5 s: reboot, buffers cleared
    assert j.add_position(pos(50)) is not None and j.last_ms == 50


def test_joined_non_finite_is_rejected_by_the_odometry_checks():
    src = ArduPilotOdometry(5)
    lim = OdometryLimits()
    good_a = A.MAVLink_attitude_quaternion_message(10, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    good_p = A.MAVLink_local_position_ned_message(10, 0.0, 0.0, 1.0, 0.1, 0.0, 0.0)
    src.on_message(wire_msg(good_a))
    o = src.on_message(wire_msg(good_p))
    assert o is not None and check_odometry(o, None, None, lim) is None
    assert o.get_srcSystem() == 1                        # links.odometry_system applies to the autopilot
    for bad_a, bad_p in ((A.MAVLink_attitude_quaternion_message(20, math.nan, 0, 0, 0, 0, 0, 0), good_p),
                         (good_a, A.MAVLink_local_position_ned_message(20, 0.0, math.inf, 1.0, 0, 0, 0)),
                         (A.MAVLink_attitude_quaternion_message(20, 0.0, 0.0, 0.0, 0.0, 0, 0, 0), good_p)):
        bad_a.time_boot_ms = bad_p.time_boot_ms = 20 + src.join.pairs
        src.on_message(wire_msg(bad_a))
        o = src.on_message(wire_msg(bad_p))
        assert o is not None and check_odometry(o, None, None, lim) is not None


def test_no_ekf_origin_is_a_clear_state_and_fault():
    inp = OdometryInput(OdometryLimits(), 0.2, 10**6, lockstep=False)
    inp.source = ArduPilotOdometry(5)
    assert inp.fault(0.0).code == Fault.ODOM_MISSING and "ATTITUDE_QUATERNION" in inp.fault(0.0).text
    for k in range(5):
        assert inp.source.on_message(wire_msg(A.MAVLink_attitude_quaternion_message(10 * k, 1, 0, 0, 0, 0, 0, 0))) is None
    assert inp.source.state == SourceState.NO_ORIGIN and inp.source.state_change() == SourceState.NO_ORIGIN
    assert inp.source.state_change() is None             # once per change
    assert inp.fault(0.0) is NO_EKF_ORIGIN and "no EKF origin" in NO_EKF_ORIGIN.text


# ---- parameters and overrides -------------------------------------------------------------------------------

def test_passthrough_problems_name_each_parameter():
    params = {f"SERVO{i}_FUNCTION": 32.0 + i for i in range(1, 9)}
    probs = ap.passthrough_problems(range(1, 9), range(9, 17), params)
    assert len(probs) == 8 and probs[0] == "SERVO1_FUNCTION = 33 (motor 1), thruster 1 needs 59 (RCIN9)"
    params.update({f"SERVO{i}_FUNCTION": 58.0 + i for i in range(1, 9)})
    assert ap.passthrough_problems(range(1, 9), range(9, 17), params) == []
    del params["SERVO3_FUNCTION"]
    assert ap.passthrough_problems(range(1, 9), range(9, 17), params) == ["SERVO3_FUNCTION not read from the autopilot"]
    with pytest.raises(ValueError):
        ap.rcin_function(17)


def test_gcs_sysid_prefers_the_new_name_and_falls_back_after_tries():
    assert ap.gcs_sysid({"MAV_GCS_SYSID": 255.0, "SYSID_MYGCS": 1.0}, 0) == ("MAV_GCS_SYSID", 255.0)
    assert ap.gcs_sysid({"SYSID_MYGCS": 254.0}, 2) is None
    assert ap.gcs_sysid({"SYSID_MYGCS": 254.0}, 3) == ("SYSID_MYGCS", 254.0)
    assert ap.gcs_sysid_problem(("MAV_GCS_SYSID", 255.0), 255) is None
    assert "only from system 255" in ap.gcs_sysid_problem(("MAV_GCS_SYSID", 255.0), 254)


def test_override_channels_ignore_and_release_semantics():
    vals = ap.override_channels(range(9, 17), [1500 + i for i in range(8)])
    assert vals[:8] == [ap.UINT16_MAX] * 8 and vals[8:16] == list(range(1500, 1508)) and vals[16:] == [0, 0]
    rel = ap.override_channels(range(9, 17), (), release=True)
    assert rel[8:16] == [ap.UINT16_MAX - 1] * 8 and rel[:8] == [ap.UINT16_MAX] * 8
    low = ap.override_channels([1, 2], (), release=True)
    assert low[:2] == [0, 0] and low[2:8] == [ap.UINT16_MAX] * 6     # channels 1-8: 0 releases


def sitl_thrust(pwm):
    """ArduSub's SITL thruster (SIM_Submarine): 51.48 N out|out|, out = (pwm - 1500) / 400, deadband 1475-1525."""
    out = (np.asarray(pwm, float) - 1500.0) / 400.0
    f = 51.48 * out * np.abs(out)
    return np.where(np.abs(np.asarray(pwm) - 1500) <= 25, 0.0, f)


def test_signed_square_pwm_inverts_the_sitl_thruster():
    c = SignedSquarePwm()
    f = np.linspace(-51.48, 51.48, 401)
    pwm = c(f)
    assert np.all(np.diff(pwm) >= 0) and pwm.min() == 1100 and pwm.max() == 1900
    big = np.abs(f) > 0.25                                       # beyond the deadband's thrust
    assert np.allclose(sitl_thrust(pwm)[big], f[big], rtol=0.02, atol=0.15)
    assert np.all(pwm[np.abs(f) < 0.2] == 1500)                  # inside the deadband: neutral
    assert list(c(np.array([0.0, np.nan, 1e9, -1e9]))) == [1500, 1500, 1900, 1100]


class StubSession:
    def __init__(self, armed=True, target=(1, 1)):
        self.target = target
        self._armed = armed

    def armed(self, now):
        return self._armed

    def heard(self, now):
        return self.target is not None


class SinkLink:
    dialect = "ardupilotmega"

    def __init__(self):
        self.frames = []
        self.mav = new_mav(1, 191, "ardupilotmega")

    def send(self, msg):
        return self.write(msg.pack(self.mav))

    def write(self, buf):
        self.frames.append(buf)
        return True

    def decoded(self):
        mav = new_mav(0, 0, "ardupilotmega")
        return [mav.parse_buffer(b)[0] for b in self.frames]


def rc_output(session, n=8, fmax=51.48, frev=51.48):
    link = SinkLink()
    o = RcOverrideOutput(link, session, range(9, 9 + n), 255, 191, fmax, frev)
    return o, link


def test_rc_output_live_only_when_both_armed_neutral_in_failsafe_release_disarmed():
    s = StubSession(armed=True)
    o, link = rc_output(s)
    mode = {"m": Mode.ACTIVE}
    o.mode = lambda: mode["m"]
    cmd = np.array([1.0, -1.0, 0.5, 0.0, 0.1, -0.5, 0.0, 0.0])
    o.send(cmd, 0, True)
    m = link.decoded()[-1]
    assert m.get_srcSystem() == 255 and m.target_system == 1 and m.target_component == 1
    live = [getattr(m, f"chan{i}_raw") for i in range(9, 17)]
    assert live[0] == 1900 and live[1] == 1100 and live[3] == 1500 and 1500 < live[2] < 1900
    assert np.allclose(sitl_thrust(live[2]), 51.48 * 0.25, rtol=0.02)      # command 0.5 = 1/4 thrust
    s._armed = False                                     # autopilot disarmed: neutral even if rtd is live
    o.send(cmd, 0, True)
    assert [getattr(link.decoded()[-1], f"chan{i}_raw") for i in range(9, 17)] == [1500] * 8
    assert o.fault(0.0).code == Fault.AUTOPILOT and "disarmed" in o.fault(0.0).text
    s._armed = True
    mode["m"] = Mode.FAILSAFE                            # rtd fail-safe: neutral
    o.send(np.zeros(8), 0, False)
    assert [getattr(link.decoded()[-1], f"chan{i}_raw") for i in range(9, 17)] == [1500] * 8
    mode["m"] = Mode.DISARMED                            # disarmed: released
    o.send(np.zeros(8), 0, False)
    assert [getattr(link.decoded()[-1], f"chan{i}_raw") for i in range(9, 17)] == [ap.UINT16_MAX - 1] * 8
    n = len(link.frames)
    o.close()                                            # exit: released again
    assert len(link.frames) == n + 3 and link.decoded()[-1].chan9_raw == ap.UINT16_MAX - 1
    assert o.counters()["live"] == 1


def test_rc_output_sends_nothing_before_the_autopilot_is_known():
    o, link = rc_output(StubSession(target=None))
    o.send(np.ones(8), 0, True)
    o.close()
    assert link.frames == [] and o.counters()["skipped_no_target"] == 1
    assert o.fault(0.0).code == Fault.AUTOPILOT


# ---- the session on a real socket ----------------------------------------------------------------------------

def hb(armed: bool, autopilot=3, mav_type=12):
    base = A.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (A.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    return A.MAVLink_heartbeat_message(mav_type, autopilot, base, 19, 4, 3)


def test_session_target_armed_params_streams():
    sink = SinkLink()
    s = AutopilotSession(sink, stream_rate_hz=100.0, restream_after_s=0.5, channels=range(9, 17),
                         servo_outputs=range(1, 9), system_id=255)
    s.service(0.0)
    assert sink.frames == []                              # nobody to ask yet
    s.on_message(wire_msg(hb(False, autopilot=8, mav_type=6), sysid=255), 0.0)   # a GCS: not the autopilot
    assert s.target is None
    s.on_message(wire_msg(hb(False), sysid=1, comp=1), 0.0)
    assert s.target == (1, 1) and not s.armed(0.0) and s.arm_refusal(0.0).startswith("autopilot parameters not read")
    s.on_message(wire_msg(hb(True)), 1.0)
    assert s.armed(1.0) and not s.armed(5.0)              # a HEARTBEAT older than 3 s: not heard
    s.service(1.0)
    sent = sink.decoded()
    reqs = [m for m in sent if m.get_type() == "COMMAND_LONG"]
    assert [(int(m.param1), m.param2) for m in reqs] == [(31, 10000.0), (32, 10000.0)]
    names = sorted(m.param_id for m in sent if m.get_type() == "PARAM_REQUEST_READ")
    assert names == sorted([f"SERVO{i}_FUNCTION" for i in range(1, 9)] + ["MAV_GCS_SYSID"])
    # streams arrive: no new request; one stops: asked again (at most once a second)
    s.on_message(wire_msg(A.MAVLink_attitude_quaternion_message(1, 1, 0, 0, 0, 0, 0, 0)), 1.2)
    s.on_message(wire_msg(A.MAVLink_local_position_ned_message(1, 0, 0, 0, 0, 0, 0)), 1.2)
    n = len(sink.frames)
    s.service(1.5)
    assert not any(m.get_type() == "COMMAND_LONG" for m in sink.decoded()[n:])
    s.on_message(wire_msg(A.MAVLink_attitude_quaternion_message(2, 1, 0, 0, 0, 0, 0, 0)), 2.1)
    s.service(2.2)                                        # position silent for 1 s: re-requested
    again = [m for m in sink.decoded()[n:] if m.get_type() == "COMMAND_LONG"]
    assert [int(m.param1) for m in again] == [32]
    # parameters answered: the passthrough is judged
    for i in range(1, 9):
        s.on_message(wire_msg(A.MAVLink_param_value_message(f"SERVO{i}_FUNCTION".encode(), 32.0 + i, 9, 20, i)), 2.3)
    s.on_message(wire_msg(A.MAVLink_param_value_message(b"MAV_GCS_SYSID", 255.0, 9, 20, 0)), 2.3)
    why = s.arm_refusal(2.3)
    assert why.startswith("RC passthrough not set up: SERVO1_FUNCTION = 33 (motor 1)") and "--setup-autopilot" in why
    for i in range(1, 9):
        s.on_message(wire_msg(A.MAVLink_param_value_message(f"SERVO{i}_FUNCTION".encode(), 58.0 + i, 9, 20, i)), 2.4)
    assert s.arm_refusal(2.4) is None
    s.on_message(wire_msg(A.MAVLink_param_value_message(b"MAV_GCS_SYSID", 1.0, 9, 20, 0)), 2.5)
    assert "MAV_GCS_SYSID = 1: the autopilot accepts RC overrides only from system 1" in s.arm_refusal(2.5)


def test_session_falls_back_to_sysid_mygcs_on_older_firmware():
    sink = SinkLink()
    s = AutopilotSession(sink, channels=[9], servo_outputs=[1], system_id=255)
    s.on_message(wire_msg(hb(True)), 0.0)
    for k in range(4):                                    # MAV_GCS_SYSID never answered
        s.on_message(wire_msg(hb(True)), float(k))
        s.service(float(k) + 0.01)
    asked = [m.param_id for m in sink.decoded() if m.get_type() == "PARAM_REQUEST_READ"]
    assert asked.count("MAV_GCS_SYSID") == 4 and "SYSID_MYGCS" in asked
    s.on_message(wire_msg(A.MAVLink_param_value_message(b"SYSID_MYGCS", 255.0, 9, 20, 0)), 3.5)
    s.on_message(wire_msg(A.MAVLink_param_value_message(b"SERVO1_FUNCTION", 59.0, 9, 20, 0)), 3.5)
    assert s.arm_refusal(3.5) is None


def test_ardupilot_dialect_parses_ardupilot_messages():
    rx = Link("udpin:127.0.0.1:0", "rx", dialect="ardupilotmega")
    rx_common = Link("udpin:127.0.0.1:0", "rx2")
    tx = Link(f"udpout:{rx.local_address}", "tx", 1, 1, dialect="ardupilotmega")
    tx2 = Link(f"udpout:{rx_common.local_address}", "tx2", 1, 1, dialect="ardupilotmega")
    try:
        for t in (tx, tx2):
            t.send(A.MAVLink_ahrs2_message(0.1, 0.0, 0.3, 0.0, 0, 0))
        import select
        got = []
        for _ in range(50):
            if select.select([rx], [], [], 0.05)[0]:
                got += rx.read()
            if got:
                break
        assert [m.get_type() for m in got] == ["AHRS2"] and rx.rx_errors == {}
        for _ in range(50):
            if select.select([rx_common], [], [], 0.05)[0]:
                rx_common.read()
            if rx_common.rx_errors:
                break
        assert rx_common.rx_errors == {"unknown_msg": 1}        # the common dialect does not know it
    finally:
        for lk in (rx, rx_common, tx, tx2):
            lk.close()


# ---- configuration -------------------------------------------------------------------------------------------

def rc_config(**over):
    d = base_config()
    d = with_key(d, "output", "rc_override")
    d = with_key(d, "loop.clock", "wall")
    d = with_key(d, "odometry.source", "ardupilot")
    d = with_key(d, "rc_override.channels", [9, 10, 11, 12, 13, 14, 15, 16])
    for k, v in over.items():
        d = with_key(d, k.replace("__", "."), v)
    return d


def test_output_spellings():
    assert parse_output("both") == ("mavlink", "can")
    assert parse_output("rc_override+can") == ("rc_override", "can")
    assert parse_output(["can", "rc_override"]) == ("rc_override", "can")
    for bad in ("rc", ["can", "can"], 3, []):
        with pytest.raises(ValueError):
            parse_output(bad)


def test_rc_config_valid_and_outputs():
    cfg = config_from_dict(rc_config())
    assert cfg.outputs == ("rc_override",) and cfg.output == "rc_override" and cfg.ardupilot
    assert cfg.rc_override.outputs_for(8) == tuple(range(1, 9)) and cfg.stream_rate_hz == 100.0
    cfg = config_from_dict(with_key(rc_config(), "odometry.stream_rate_hz", 50.0))
    assert cfg.stream_rate_hz == 50.0


@pytest.mark.parametrize("key,value,named", [
    ("rc_override.channels", [9, 10], "rc_override.channels"),
    ("rc_override.channels", [9, 9, 11, 12, 13, 14, 15, 16], "rc_override.channels"),
    ("rc_override.channels", [9, 10, 11, 12, 13, 14, 15, 17], "rc_override.channels"),
    ("rc_override.servo_outputs", [1, 2, 3], "rc_override.servo_outputs"),
    ("rc_override.system_id", 0, "rc_override.system_id"),
    ("rc_override.bogus", 1, "rc_override.bogus"),
    ("odometry.source", "px4", "odometry.source"),
    ("odometry.stream_rate_hz", 400.0, "odometry.stream_rate_hz"),
    ("loop.clock", "lockstep", "loop.clock"),
    ("output", "rc_override+mavlink", "output"),
    ("safety.breach_policy", "pray", "safety.breach_policy"),
    ("safety.breach_grace_s", -1.0, "safety.breach_grace_s"),
    ("safety.divergence_saturation", 1.5, "safety.divergence_saturation"),
    ("reference.frame", "vehicle", "reference.frame"),
])
def test_new_config_errors_name_the_key(key, value, named):
    with pytest.raises(ConfigError) as e:
        config_from_dict(with_key(rc_config(), key, value))
    assert str(e.value).startswith(named), str(e.value)


def test_rc_override_table_needs_the_output():
    d = with_key(base_config(), "rc_override.channels", [9])
    with pytest.raises(ConfigError, match="^rc_override: an"):
        config_from_dict(d)


def test_shipped_ardusub_example_validates(tmp_path):
    """daemon/config/ardusub-example.toml: every key valid; its vehicle file is the BlueROV2-Heavy one, which
    is checked too once it exists (until then ODIN's stands in, only to validate the rest)."""
    import tomllib
    from pathlib import Path
    from daemon.config import load_config
    p = Path(__file__).resolve().parents[2] / "daemon" / "config" / "ardusub-example.toml"
    d = tomllib.loads(p.read_text())
    if not (p.parent / d["vehicle"]).exists():
        d["vehicle"] = "odin"
    cfg = config_from_dict(d, str(p), p.parent)
    assert cfg.outputs == ("rc_override",) and cfg.odometry.source == "ardupilot"
    assert cfg.rc_override.channels == tuple(range(9, 17)) and cfg.safety.breach_policy == "neutral"
    assert reference_is_anchored(cfg)
    if d["vehicle"] != "odin":
        assert load_config(p).vehicle.thrusters.count == 8


def reference_is_anchored(cfg) -> bool:
    from tracking.reference import is_anchored
    return is_anchored(cfg.reference())


def test_refused_arms_reread_the_parameters_at_most_once_a_second():
    sink = SinkLink()
    s = AutopilotSession(sink, want_streams=False, channels=[9], servo_outputs=[1], system_id=255)
    s.on_message(wire_msg(hb(True)), 0.0)
    s.on_message(wire_msg(A.MAVLink_param_value_message(b"SERVO1_FUNCTION", 33.0, 9, 20, 0)), 0.0)
    s.on_message(wire_msg(A.MAVLink_param_value_message(b"MAV_GCS_SYSID", 255.0, 9, 20, 0)), 0.0)

    def reads():
        return sum(1 for m in sink.decoded() if m.get_type() == "PARAM_REQUEST_READ")
    for k in range(100):                                   # 100 refusals (auto-arm asks every tick)
        t = 0.1 + k * 0.005
        assert s.arm_refusal(t).startswith("RC passthrough not set up")
        s.service(t)
    assert reads() == 2 * 1                                # one re-read of both within 0.5 s
    s.arm_refusal(1.2)
    s.service(1.2)
    assert reads() == 4


def test_join_tolerance_must_be_at_most_half_the_stream_period():
    with pytest.raises(ConfigError, match="^odometry.join_tolerance_ms: must be at most half"):
        config_from_dict(with_key(rc_config(), "odometry.join_tolerance_ms", 6))   # 100 Hz: 5 ms is half
    cfg = config_from_dict(with_key(with_key(rc_config(), "odometry.join_tolerance_ms", 8),
                                    "odometry.stream_rate_hz", 50.0))
    assert cfg.odometry.join_tolerance_ms == 8


def test_rtd_heartbeats_as_a_companion_next_to_an_ardupilot():
    from daemon.loop import Daemon
    from daemon.assemble import open_links
    cfg = config_from_dict(rc_config(links__vehicle="udpin:127.0.0.1:0", links__gcs=""))
    links = open_links(cfg)
    dm = Daemon(cfg, links, [])
    try:
        assert links.vehicle.dialect == "ardupilotmega"
        sent = []
        links.vehicle.send = lambda m: sent.append(m) or True
        dm.feed.heartbeat()
        assert sent[-1].type == A.MAV_TYPE_ONBOARD_CONTROLLER and sent[-1].autopilot == A.MAV_AUTOPILOT_INVALID
    finally:
        dm.close()
