"""wire/fastlink.py against pymavlink: frames byte-identical on random inputs (seq, ids, field values,
payload truncation), ODOMETRY decoded to the same fields (zero extension of truncated payloads), and
everything else (bad CRC, signed, other messages, MAVLink 1, two frames, cut frames) left to pymavlink."""
import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as M

from wire import fastlink as fl
from wire.mavlink import actuator_controls, new_mav, odometry
from wire.odometry import OdometryLimits, check_odometry, odometry_state

u8 = st.integers(0, 255)
u16 = st.integers(0, 65535)
u64 = st.integers(0, 2 ** 64 - 1)
# any float32 value (NaN and inf included), and often exact zeros (they exercise the truncation)
f32 = st.one_of(st.just(0.0), st.floats(width=32, allow_nan=True, allow_infinity=True))
SETTINGS = settings(max_examples=300, deadline=None)


def _mav(seq, sysid, compid):
    mav = new_mav(sysid, compid)
    mav.seq = seq
    return mav


def _same(a, b):
    return a == b or (isinstance(a, float) and math.isnan(a) and math.isnan(b))


def test_crc_extra_is_pymavlinks():
    assert fl.CRC_EXTRA == {cls.id: cls.crc_extra for cls in (
        M.MAVLink_odometry_message, M.MAVLink_hil_actuator_controls_message, M.MAVLink_rc_channels_override_message,
        M.MAVLink_attitude_quaternion_message)}


@SETTINGS
@given(st.binary(max_size=300), u16)
def test_crc_is_pymavlinks_x25(data, seed):
    want = M._x25crc_slow(data)      # pymavlink's pure-Python CRC-16/MCRF4XX
    want.crc = seed
    want.accumulate(data)
    assert fl.crc_x25(data, seed) == want.crc
    assert fl.crc_x25_binascii(data, seed) == want.crc


def test_crc_check_value():
    assert fl.crc_x25(b"123456789") == 0x6F91 == fl.crc_x25_binascii(b"123456789")   # CRC-16/MCRF4XX


@SETTINGS
@given(u8, u8, u8, u64, st.lists(f32, min_size=0, max_size=16), u8, u64)
def test_actuator_controls_frame_is_pymavlinks(seq, sysid, compid, time_usec, controls, mode, flags):
    mav = _mav(seq, sysid, compid)
    want = M.MAVLink_hil_actuator_controls_message(time_usec, (controls + [0.0] * 16)[:16], mode, flags).pack(mav)
    assert fl.encode_actuator_controls(seq, sysid, compid, time_usec, controls, mode, flags) == want


@SETTINGS
@given(u8, u8, u8, st.integers(0, 2 ** 63), st.lists(st.floats(-1.0, 1.0), min_size=8, max_size=8),
       st.booleans(), st.booleans())
def test_pack_actuator_controls_is_the_daemons_message(seq, sysid, compid, time_usec, cmd, armed, lockstep):
    mav = _mav(seq, sysid, compid)
    u = np.array(cmd)
    want = actuator_controls(time_usec, u, armed, lockstep).pack(mav)
    assert fl.pack_actuator_controls(mav, time_usec, u, armed, lockstep) == want
    assert mav.seq == seq                        # as pymavlink's pack: the caller advances seq


def test_pack_actuator_controls_signs_with_pymavlink():
    mav = _mav(5, 1, 191)
    mav.signing.secret_key = bytes(range(32))
    mav.signing.sign_outgoing = True
    buf = fl.pack_actuator_controls(mav, 1000, np.zeros(8), True, True)
    assert buf[2] & fl.IFLAG_SIGNED
    rx = new_mav(1, 197)
    rx.signing.secret_key = bytes(range(32))
    m = rx.parse_buffer(buf)[0]
    assert m.get_type() == "HIL_ACTUATOR_CONTROLS" and m._signed and m.time_usec == 1000


@SETTINGS
@given(u8, u8, u8, u8, u8, st.lists(u16, min_size=0, max_size=18))
def test_rc_channels_override_frame_is_pymavlinks(seq, sysid, compid, tsys, tcomp, channels):
    mav = _mav(seq, sysid, compid)
    ch = channels + [0] * (18 - len(channels))
    want = M.MAVLink_rc_channels_override_message(tsys, tcomp, *ch).pack(mav)
    assert fl.encode_rc_channels_override(seq, sysid, compid, tsys, tcomp, channels) == want


def test_rc_channels_override_rejects_more_than_18_channels():
    with pytest.raises(ValueError, match="18"):
        fl.encode_rc_channels_override(0, 1, 1, 1, 1, [1500] * 19)


odometry_fields = st.fixed_dictionaries({
    "time_usec": u64, "frame_id": u8, "child_frame_id": u8, "x": f32, "y": f32, "z": f32,
    "q": st.lists(f32, min_size=4, max_size=4), "vx": f32, "vy": f32, "vz": f32,
    "rollspeed": f32, "pitchspeed": f32, "yawspeed": f32,
    "pose_covariance": st.lists(f32, min_size=21, max_size=21),
    "velocity_covariance": st.lists(f32, min_size=21, max_size=21),
    "reset_counter": st.one_of(st.just(0), u8), "estimator_type": st.one_of(st.just(0), u8),
    "quality": st.one_of(st.just(0), st.integers(-128, 127)),
})
DECODED = ("time_usec", "x", "y", "z", "vx", "vy", "vz", "rollspeed", "pitchspeed", "yawspeed", "frame_id",
           "child_frame_id", "reset_counter", "estimator_type", "quality")


@settings(max_examples=100, deadline=None)
@given(u8, u8, u8, odometry_fields)
def test_odometry_decodes_as_pymavlink(seq, sysid, compid, f):
    buf = M.MAVLink_odometry_message(**f).pack(_mav(seq, sysid, compid))
    want = new_mav(1, 191).parse_buffer(buf)[0]
    assert want.get_type() == "ODOMETRY"
    got = fl.decode_odometry(buf)
    assert got is not None
    for name in DECODED:
        assert _same(getattr(got, name), getattr(want, name)), name
    assert all(_same(a, b) for a, b in zip(got.q, want.q))
    assert (got.seq, got.get_srcSystem(), got.get_srcComponent()) == (seq, sysid, compid)
    assert (got.get_msgId(), got.get_type(), got.get_seq()) == (want.get_msgId(), want.get_type(), want.get_seq())
    assert (want.get_seq(), want.get_srcSystem(), want.get_srcComponent()) == (seq, sysid, compid)


def test_a_truncated_odometry_payload_is_zero_extended():
    f = dict(time_usec=7, frame_id=1, child_frame_id=12, x=1.0, y=2.0, z=3.0, q=[1.0, 0.0, 0.0, 0.0], vx=0.0,
             vy=0.0, vz=0.0, rollspeed=0.0, pitchspeed=0.0, yawspeed=0.0, pose_covariance=[0.0] * 21,
             velocity_covariance=[0.0] * 21, reset_counter=0, estimator_type=0, quality=0)
    buf = M.MAVLink_odometry_message(**f).pack(_mav(0, 1, 197))
    assert buf[1] < fl.ODOMETRY_LEN                          # pymavlink cut the trailing zeros
    got = fl.decode_odometry(buf)
    assert (got.x, got.frame_id, got.child_frame_id, got.quality, got.q) == (1.0, 1, 12, 0, (1.0, 0.0, 0.0, 0.0))


def test_decoded_odometry_passes_the_daemons_checks_like_pymavlinks():
    eta = np.array([1.0, -2.0, 3.0, 0.1, -0.2, 2.5])
    nu = np.array([0.1, -0.2, 0.3, 0.01, 0.02, -0.03])
    lim = OdometryLimits(system_id=1)
    for k, (e, n) in enumerate(((eta, nu), (eta, nu * 100.0), (eta * np.nan, nu))):
        buf = odometry(1000 + k, e, n).pack(_mav(k, 1, 197))
        ours, theirs = fl.decode_odometry(buf), new_mav(1, 191).parse_buffer(buf)[0]
        assert check_odometry(ours, None, None, lim) == check_odometry(theirs, None, None, lim)
    buf = odometry(5000, eta, nu).pack(_mav(9, 1, 197))
    ours, theirs = fl.decode_odometry(buf), new_mav(1, 191).parse_buffer(buf)[0]
    assert check_odometry(ours, 4000, 0, lim) is None
    assert check_odometry(ours, 6000, 0, lim) == check_odometry(theirs, 6000, 0, lim) is not None
    for a, b in zip(odometry_state(ours), odometry_state(theirs)):
        np.testing.assert_array_equal(a, b)


def _odometry_frame(**kw):
    return odometry(123, np.array([1.0, 2.0, 3.0, 0.1, 0.2, 0.3]), np.full(6, 0.1)).pack(_mav(3, 1, 197), **kw)


def test_what_the_lean_decoder_leaves_to_pymavlink():
    good = _odometry_frame()
    assert fl.decode_odometry(good) is not None
    assert fl.decode_odometry(bytearray(good)) is not None
    bad_crc = bytearray(good)
    bad_crc[20] ^= 0x01
    assert fl.decode_odometry(bytes(bad_crc)) is None
    assert fl.decode_odometry(good[:-1]) is None                      # cut
    assert fl.decode_odometry(good + good) is None                    # two frames in one datagram
    assert fl.decode_odometry(good[:5]) is None
    assert fl.decode_odometry(b"") is None
    hb = M.MAVLink_heartbeat_message(1, 2, 3, 4, 5, 3)
    assert fl.decode_odometry(hb.pack(_mav(0, 1, 1))) is None                          # another message
    assert fl.decode_odometry(hb.pack(_mav(0, 1, 1), force_mavlink1=True)) is None     # MAVLink 1
    signer = _mav(3, 1, 197)
    signer.signing.secret_key = bytes(32)
    signer.signing.sign_outgoing = True
    signed = odometry(123, np.zeros(6), np.zeros(6)).pack(signer)
    assert signed[2] & fl.IFLAG_SIGNED and fl.decode_odometry(signed) is None         # signed: pymavlink
    other_flag = bytearray(good)             # an incompatibility flag this codec does not know, valid CRC
    other_flag[2] = 0x02
    other_flag[-2:] = struct.pack("<H", fl.crc_x25(bytes(other_flag[1:-2]) + bytes((91,))))
    assert fl.decode_odometry(bytes(other_flag)) is None


def test_a_longer_odometry_payload_is_cut_to_the_known_fields():
    """A payload longer than ODOMETRY's (a newer definition with more extensions): pymavlink decodes the
    known fields, so does the lean decoder."""
    payload = struct.pack("<Q13f168xBBBBb", 42, *([0.5] * 13), 1, 12, 0, 0, 0) + b"\x07\x07"
    head = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 1, 1, 197, 331 & 0xFFFF, 331 >> 16)
    crc = fl.crc_x25(head[1:] + payload + bytes((91,)))
    buf = head + payload + struct.pack("<H", crc)
    want = new_mav(1, 191).parse_buffer(buf)[0]
    got = fl.decode_odometry(buf)
    assert want.get_type() == "ODOMETRY" and got is not None
    assert (got.time_usec, got.x, got.child_frame_id) == (want.time_usec, want.x, want.child_frame_id) == (42, 0.5, 12)


# ---- the SITL's pair: ODOMETRY encoded, HIL_ACTUATOR_CONTROLS decoded ---------------------------------------

@settings(max_examples=200, deadline=None)
@given(u8, u8, u8, odometry_fields)
def test_odometry_frame_is_pymavlinks(seq, sysid, compid, f):
    want = M.MAVLink_odometry_message(**f).pack(_mav(seq, sysid, compid))
    got = fl.encode_odometry(seq, sysid, compid, f["time_usec"], f["x"], f["y"], f["z"], f["q"], f["vx"], f["vy"],
                             f["vz"], f["rollspeed"], f["pitchspeed"], f["yawspeed"], f["pose_covariance"],
                             f["velocity_covariance"], f["frame_id"], f["child_frame_id"], f["reset_counter"],
                             f["estimator_type"], f["quality"])
    assert got == want


state6 = st.lists(st.one_of(st.just(0.0), st.floats(-1e6, 1e6)), min_size=6, max_size=6)


@SETTINGS
@given(u8, u8, u8, st.integers(0, 2 ** 63), state6, state6, st.sampled_from([M.MAV_FRAME_LOCAL_NED,
                                                                           M.MAV_FRAME_LOCAL_FRD]))
def test_pack_odometry_is_the_sitls_message(seq, sysid, compid, time_usec, eta, nu, frame_id):
    """rt-sitl serve's ODOMETRY: what wire.mavlink.odometry(...).pack gives, from lists and from arrays."""
    from vehicle.kinematics import euler_to_quaternion

    quat = euler_to_quaternion(*eta[3:])
    mav = _mav(seq, sysid, compid)
    want = odometry(time_usec, np.array(eta), np.array(nu), frame_id, M.MAV_FRAME_BODY_FRD, quat).pack(mav)
    assert fl.pack_odometry(mav, time_usec, eta, nu, frame_id, M.MAV_FRAME_BODY_FRD, quat) == want
    assert fl.pack_odometry(mav, time_usec, np.array(eta), np.array(nu), frame_id, M.MAV_FRAME_BODY_FRD,
                            quat) == want
    assert mav.seq == seq                        # as pymavlink's pack: the caller advances seq


def test_pack_odometry_signs_with_pymavlink():
    mav = _mav(5, 1, 197)
    mav.signing.secret_key = bytes(range(32))
    mav.signing.sign_outgoing = True
    buf = fl.pack_odometry(mav, 1000, [1.0] * 6, [0.0] * 6, M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_BODY_FRD,
                           (1.0, 0.0, 0.0, 0.0))
    assert buf[2] & fl.IFLAG_SIGNED
    rx = new_mav(1, 191)
    rx.signing.secret_key = bytes(range(32))
    m = rx.parse_buffer(buf)[0]
    assert m.get_type() == "ODOMETRY" and m._signed and m.time_usec == 1000


# ---- the SITL's attitude stream (split-stream odometry): ATTITUDE_QUATERNION encoded ---------------------------

@SETTINGS
@given(u8, u8, u8, st.integers(0, 2 ** 32 - 1), st.lists(f32, min_size=4, max_size=4),
       st.lists(f32, min_size=3, max_size=3), st.lists(f32, min_size=4, max_size=4))
def test_attitude_quaternion_frame_is_pymavlinks(seq, sysid, compid, time_boot_ms, q, rates, offset):
    want = M.MAVLink_attitude_quaternion_message(time_boot_ms, *q, *rates, offset).pack(_mav(seq, sysid, compid))
    assert fl.encode_attitude_quaternion(seq, sysid, compid, time_boot_ms, q, rates, offset) == want
    mav = _mav(seq, sysid, compid)
    want0 = M.MAVLink_attitude_quaternion_message(time_boot_ms, *q, *rates).pack(_mav(seq, sysid, compid))
    assert fl.pack_attitude_quaternion(mav, time_boot_ms, q, rates) == want0
    assert mav.seq == seq                        # as pymavlink's pack: the caller advances seq
    m = new_mav(1, 191).parse_buffer(want0)[0]   # and pymavlink reads it back (truncated extension included)
    assert m.get_type() == "ATTITUDE_QUATERNION" and m.time_boot_ms == time_boot_ms
    assert all(_same(a, float(np.float32(b))) for a, b in zip((m.q1, m.q2, m.q3, m.q4), q))


def test_pack_attitude_quaternion_signs_with_pymavlink():
    mav = _mav(7, 1, 197)
    mav.signing.secret_key = bytes(range(32))
    mav.signing.sign_outgoing = True
    buf = fl.pack_attitude_quaternion(mav, 1234, (1.0, 0.0, 0.0, 0.0), (0.1, 0.2, 0.3))
    assert buf[2] & fl.IFLAG_SIGNED
    rx = new_mav(1, 191)
    rx.signing.secret_key = bytes(range(32))
    m = rx.parse_buffer(buf)[0]
    assert m.get_type() == "ATTITUDE_QUATERNION" and m._signed and m.time_boot_ms == 1234


@SETTINGS
@given(u8, u8, u8, u64, st.lists(f32, min_size=16, max_size=16), u8, u64)
def test_actuator_controls_decode_as_pymavlink(seq, sysid, compid, time_usec, controls, mode, flags):
    buf = M.MAVLink_hil_actuator_controls_message(time_usec, controls, mode, flags).pack(_mav(seq, sysid, compid))
    want = new_mav(1, 197).parse_buffer(buf)[0]
    assert want.get_type() == "HIL_ACTUATOR_CONTROLS"
    got = fl.decode_actuator_controls(buf)
    assert got is not None and isinstance(fl.decode(buf), fl.ActuatorControls)
    assert (got.time_usec, got.mode, got.flags) == (want.time_usec, want.mode, want.flags)
    assert len(got.controls) == 16 and all(_same(a, b) for a, b in zip(got.controls, want.controls))
    assert (got.get_seq(), got.get_srcSystem(), got.get_srcComponent()) == (seq, sysid, compid)
    assert (got.get_msgId(), got.get_type()) == (want.get_msgId(), want.get_type())


def test_a_truncated_actuator_controls_payload_is_zero_extended():
    buf = fl.encode_actuator_controls(1, 1, 191, 20_000, [0.5, -0.25], 0, 0)
    assert buf[1] < fl.HIL_ACTUATOR_CONTROLS_LEN
    got = fl.decode_actuator_controls(buf)
    assert (got.time_usec, got.controls, got.mode, got.flags) == (20_000, (0.5, -0.25) + (0.0,) * 14, 0, 0)


def test_a_longer_actuator_controls_payload_is_cut_to_the_known_fields():
    payload = struct.pack("<QQ16fB", 42, 1, *([0.5] * 16), 128) + b"\x07"
    head = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 1, 1, 191, 93, 0)
    buf = head + payload + struct.pack("<H", fl.crc_x25(head[1:] + payload + bytes((47,))))
    want = new_mav(1, 197).parse_buffer(buf)[0]
    got = fl.decode_actuator_controls(buf)
    assert want.get_type() == "HIL_ACTUATOR_CONTROLS" and got is not None
    assert (got.time_usec, got.flags, got.mode, got.controls[0]) == (want.time_usec, want.flags, want.mode,
                                                                     want.controls[0]) == (42, 1, 128, 0.5)


def test_what_the_lean_command_decoder_leaves_to_pymavlink():
    good = fl.encode_actuator_controls(3, 1, 191, 10_000, [0.1] * 8, 128, 1)
    assert fl.decode_actuator_controls(good) is not None
    assert fl.decode_actuator_controls(bytearray(good)) is not None
    for i in (1, 12, len(good) - 3, len(good) - 1):              # length, payload, CRC bytes damaged
        bad = bytearray(good)
        bad[i] ^= 0x01
        assert fl.decode_actuator_controls(bytes(bad)) is None, i
    assert fl.decode_actuator_controls(good[:-1]) is None                  # cut: wrong length
    assert fl.decode_actuator_controls(good + b"\x00") is None             # a byte too many
    assert fl.decode_actuator_controls(good + good) is None                # two frames in one datagram
    assert fl.decode_actuator_controls(good[:9]) is None and fl.decode_actuator_controls(b"") is None
    assert fl.decode_actuator_controls(_odometry_frame()) is None          # another message
    hil = M.MAVLink_hil_actuator_controls_message(1, [0.0] * 16, 0, 0)
    assert fl.decode_actuator_controls(hil.pack(_mav(0, 1, 1), force_mavlink1=True)) is None   # MAVLink 1
    signer = _mav(3, 1, 191)
    signer.signing.secret_key = bytes(32)
    signer.signing.sign_outgoing = True
    signed = actuator_controls(10_000, np.zeros(8), True, True).pack(signer)
    assert signed[2] & fl.IFLAG_SIGNED and fl.decode_actuator_controls(signed) is None
    other_flag = bytearray(good)
    other_flag[2] = 0x02
    other_flag[-2:] = struct.pack("<H", fl.crc_x25(bytes(other_flag[1:-2]) + bytes((47,))))
    assert fl.decode_actuator_controls(bytes(other_flag)) is None
    wrong_extra = bytearray(good)             # a CRC over the right bytes with another message's CRC_EXTRA
    wrong_extra[-2:] = struct.pack("<H", fl.crc_x25(bytes(good[1:-2]) + bytes((91,))))
    assert fl.decode_actuator_controls(bytes(wrong_extra)) is None


def test_decode_takes_the_decoder_of_the_message_id():
    odo, hil = _odometry_frame(), fl.encode_actuator_controls(0, 1, 191, 5, [0.2], 0, 1)
    assert isinstance(fl.decode(odo), fl.Odometry) and fl.decode(odo) == fl.decode_odometry(odo)
    assert isinstance(fl.decode(hil), fl.ActuatorControls)
    hb = M.MAVLink_heartbeat_message(1, 2, 3, 4, 5, 3).pack(_mav(0, 1, 1))
    assert fl.decode(hb) is None and fl.decode(b"") is None and fl.decode(b"\xfe" * 20) is None
    assert fl.message_id(hb) == 0 and fl.message_id(hil) == 93 and fl.message_id(b"\x00" * 12) == -1


# ---- the skim decoder: other messages verified and counted, not unpacked -----------------------------------

SKIM_EXTRA = {mid: cls.crc_extra for mid, cls in M.mavlink_map.items()}


def test_the_skim_decoder_verifies_other_messages_and_leaves_the_rest_to_pymavlink():
    skim = fl.skim_decoder(SKIM_EXTRA, (M.MAVLINK_MSG_ID_STATUSTEXT,))
    nvf = M.MAVLink_named_value_float_message(1234, b"dbcd", 0.25).pack(_mav(7, 1, 191))
    f = skim(nvf)
    assert isinstance(f, fl.Frame) and f.get_msgId() == M.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT
    assert (f.get_seq(), f.get_srcSystem(), f.get_srcComponent()) == (7, 1, 191)
    assert isinstance(skim(_odometry_frame()), fl.Odometry)                            # decoded in full
    hil = fl.encode_actuator_controls(1, 1, 191, 5, [0.5], 128, 1)
    assert isinstance(skim(hil), fl.ActuatorControls)
    bad = bytearray(nvf)
    bad[12] ^= 0x01
    assert skim(bytes(bad)) is None and skim(nvf[:-1]) is None and skim(nvf + nvf) is None   # pymavlink counts
    st_frame = M.MAVLink_statustext_message(6, b"hello").pack(_mav(0, 1, 191))
    assert skim(st_frame) is None                                                     # read in full: pymavlink
    hb = M.MAVLink_heartbeat_message(1, 2, 3, 4, 5, 3)
    assert isinstance(skim(hb.pack(_mav(0, 1, 1))), fl.Frame)
    assert skim(hb.pack(_mav(0, 1, 1), force_mavlink1=True)) is None                  # MAVLink 1
    unknown = bytearray(hb.pack(_mav(0, 1, 1)))
    unknown[7:10] = (60000).to_bytes(3, "little")                                      # no CRC_EXTRA known
    assert skim(bytes(unknown)) is None
    signer = _mav(3, 1, 191)
    signer.signing.secret_key = bytes(32)
    signer.signing.sign_outgoing = True
    assert skim(M.MAVLink_named_value_float_message(1, b"x", 0.0).pack(signer)) is None   # signed
