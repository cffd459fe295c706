"""A lean MAVLink 2 codec for the three messages of the control loop's hot path, with `struct`.

* ODOMETRY (#331): decode `decode_odometry(frame) -> Odometry | None` (rtd), encode `encode_odometry(...)`,
  `pack_odometry(mav, ...)` (rt-sitl serve)
* HIL_ACTUATOR_CONTROLS (#93): encode `encode_actuator_controls(...)`, `pack_actuator_controls(mav, ...)`
  (rtd), decode `decode_actuator_controls(frame) -> ActuatorControls | None` (rt-sitl serve)
* encode RC_CHANNELS_OVERRIDE (#70): `encode_rc_channels_override(...)`
* encode ATTITUDE_QUATERNION (#31): `encode_attitude_quaternion(...)`, `pack_attitude_quaternion(mav, ...)`
  (rt-sitl serve's attitude stream of the split-stream odometry)
* `decode(frame)`: the decoder of the frame's message id (ODOMETRY, HIL_ACTUATOR_CONTROLS), else None
* `skim_decoder(crc_extra, parse_ids)`: a `decode` that also takes any other message with a known CRC_EXTRA
  as a `Frame` (header fields only, CRC checked, payload not unpacked): what a reader that does not look at
  those messages (rt-sitl serve and rtd's telemetry) needs to count and credit them, at a CRC's cost

The frames are byte-identical to pymavlink's (`pymavlink.dialects.v20.common`, the codec for everything
else; tests/unit/test_fastlink.py proves it on random inputs): MAVLink 2 header, the payload in wire
order (fields sorted by type size, extensions last), trailing zero bytes of the payload truncated on
encode and zero-extended on decode, and the X.25 checksum (CRC-16/MCRF4XX) over header[1:] + payload +
CRC_EXTRA. Anything this codec does not handle is left to pymavlink: `decode_odometry` returns None for a
signed frame or any other incompatibility flag, a MAVLink 1 frame, another message, a bad length or a bad
CRC (the caller hands such a datagram to pymavlink, which parses or counts it), and
`pack_actuator_controls` packs with pymavlink when the link signs its outgoing frames.
Pure: no I/O.
"""
from __future__ import annotations

import binascii
import math
import struct
from typing import NamedTuple

STX_V2 = 0xFD
HEADER_LEN = 10                 # magic, len, incompat, compat, seq, sysid, compid, msgid (3 bytes)
IFLAG_SIGNED = 0x01

ODOMETRY_ID = 331
HIL_ACTUATOR_CONTROLS_ID = 93
RC_CHANNELS_OVERRIDE_ID = 70
ATTITUDE_QUATERNION_ID = 31
#: CRC_EXTRA of each message (the seed MAVLink derives from the message's definition in common.xml)
CRC_EXTRA = {ODOMETRY_ID: 91, HIL_ACTUATOR_CONTROLS_ID: 47, RC_CHANNELS_OVERRIDE_ID: 124,
             ATTITUDE_QUATERNION_ID: 246}

_HEADER = struct.Struct("<BBBBBBBHB")
# ODOMETRY in wire order: time_usec, x, y, z, q[4], vx, vy, vz, rollspeed, pitchspeed, yawspeed,
# pose_covariance[21], velocity_covariance[21] (skipped here), frame_id, child_frame_id, then the
# MAVLink 2 extensions reset_counter, estimator_type, quality (int8)
_ODOMETRY = struct.Struct("<Q13f168xBBBBb")
ODOMETRY_LEN = _ODOMETRY.size   # 233
# the encoder's three parts of the same payload: time_usec, x .. yawspeed | the two covariances | frame_id ..
_ODOMETRY_HEAD = struct.Struct("<Q13f")
_COVARIANCE = struct.Struct("<21f")
_ODOMETRY_TAIL = struct.Struct("<BBBBb")
# HIL_ACTUATOR_CONTROLS in wire order: time_usec, flags (uint64), controls[16], mode
_HIL_ACTUATOR_CONTROLS = struct.Struct("<QQ16fB")
HIL_ACTUATOR_CONTROLS_LEN = _HIL_ACTUATOR_CONTROLS.size     # 81
# RC_CHANNELS_OVERRIDE in wire order: chan1..8_raw, target_system, target_component, chan9..18_raw
_RC_CHANNELS_OVERRIDE = struct.Struct("<8HBB10H")
# ATTITUDE_QUATERNION in wire order: time_boot_ms, q1..q4, rollspeed, pitchspeed, yawspeed, then the MAVLink 2
# extension repr_offset_q[4] (zeros: no offset; cut with the other trailing zeros)
_ATTITUDE_QUATERNION = struct.Struct("<I7f4f")
_MAV_MODE_FLAG_SAFETY_ARMED = 128
_ZERO16 = (0.0,) * 16
#: ODOMETRY covariance "unknown" (first element NaN, wire.mavlink.NAN21), both covariances, packed once
_UNKNOWN_COVARIANCES = _COVARIANCE.pack(math.nan, *(0.0,) * 20) * 2
_MAV_ESTIMATOR_TYPE_NAIVE = 1

try:                            # the C CRC-16/MCRF4XX pymavlink itself uses (fastcrc is its dependency)
    from fastcrc.crc16 import mcrf4xx as _mcrf4xx
except ImportError:             # pragma: no cover - exercised by the tests through crc_x25_binascii
    _mcrf4xx = None

_REV8 = bytes(int(f"{i:08b}"[::-1], 2) for i in range(256))


def crc_x25_binascii(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/MCRF4XX (MAVLink's X.25 checksum: reflected poly 0x8408, init 0xFFFF, no final xor) from
    binascii's CRC-CCITT (poly 0x1021, not reflected): a reflected CRC is the bit-reversed CRC of the
    bit-reversed bytes with the bit-reversed initial value."""
    r = binascii.crc_hqx(data.translate(_REV8), int(f"{crc:016b}"[::-1], 2))
    return int(f"{r:016b}"[::-1], 2)


def crc_x25(data: bytes, crc: int = 0xFFFF) -> int:
    """MAVLink's X.25 checksum of `data` continuing from `crc`."""
    return _mcrf4xx(data, crc) if _mcrf4xx is not None else crc_x25_binascii(data, crc)


# the pymavlink-message accessors every lean message view answers (rtd and the SITL call them)
def _src_system(self) -> int:
    return self.src_system


def _src_component(self) -> int:
    return self.src_component


def _seq(self) -> int:
    return self.seq


class Odometry(NamedTuple):
    """The ODOMETRY fields rtd reads, with the attribute names and getters of pymavlink's message (so
    wire.odometry.check_odometry, odometry_state and the daemon's dispatch on get_msgId() take it as they
    take pymavlink's). Covariances are not decoded."""
    time_usec: int
    x: float
    y: float
    z: float
    q: tuple
    vx: float
    vy: float
    vz: float
    rollspeed: float
    pitchspeed: float
    yawspeed: float
    frame_id: int
    child_frame_id: int
    reset_counter: int
    estimator_type: int
    quality: int
    seq: int
    src_system: int
    src_component: int

    get_srcSystem, get_srcComponent, get_seq = _src_system, _src_component, _seq

    def get_type(self) -> str:
        return "ODOMETRY"

    def get_msgId(self) -> int:
        return ODOMETRY_ID


def message_id(frame) -> int:
    """The message id in the header of a MAVLink 2 frame (-1: not one)."""
    if len(frame) < HEADER_LEN or frame[0] != STX_V2:
        return -1
    return frame[7] | (frame[8] << 8) | (frame[9] << 16)


def _payload(frame, msg_id: int, crc_extra: bytes, size: int) -> bytes | None:
    """The payload of `frame` (exactly one unsigned MAVLink 2 frame of message `msg_id` with a good CRC)
    at the message's full length `size`: zero-extended when MAVLink 2 cut trailing zeros, cut when longer
    (a newer definition), as pymavlink decodes; None for anything else."""
    n = len(frame)
    if n < HEADER_LEN + 2 or frame[0] != STX_V2 or frame[2] != 0:
        return None
    if frame[7] | (frame[8] << 8) | (frame[9] << 16) != msg_id:
        return None
    plen = frame[1]
    end = HEADER_LEN + plen
    if n != end + 2:
        return None
    body = bytes(frame[1:end])
    if crc_x25(body + crc_extra) != frame[end] | (frame[end + 1] << 8):
        return None
    payload = body[HEADER_LEN - 1:]
    if plen < size:                                             # MAVLink 2: trailing zeros were cut
        return payload + bytes(size - plen)
    return payload[:size] if plen > size else payload


_ODOMETRY_EXTRA = bytes((CRC_EXTRA[ODOMETRY_ID],))
_HIL_ACTUATOR_CONTROLS_EXTRA = bytes((CRC_EXTRA[HIL_ACTUATOR_CONTROLS_ID],))


def decode_odometry(frame) -> Odometry | None:
    """One unsigned MAVLink 2 ODOMETRY frame (exactly the bytes of `frame`, e.g. one UDP datagram) ->
    its fields; None for anything else (not MAVLink 2, incompatibility flags set (signed), another
    message, length not matching, bad CRC): hand those bytes to pymavlink."""
    payload = _payload(frame, ODOMETRY_ID, _ODOMETRY_EXTRA, ODOMETRY_LEN)
    if payload is None:
        return None
    (t, x, y, z, q0, q1, q2, q3, vx, vy, vz, p, q, r, frame_id, child, reset, est,
     quality) = _ODOMETRY.unpack(payload)
    return Odometry(t, x, y, z, (q0, q1, q2, q3), vx, vy, vz, p, q, r, frame_id, child, reset, est, quality,
                    frame[4], frame[5], frame[6])


class ActuatorControls(NamedTuple):
    """HIL_ACTUATOR_CONTROLS (#93) with the attribute names and getters of pymavlink's message (what
    rt-sitl serve reads: its dispatch on get_msgId(), time_usec, controls, mode)."""
    time_usec: int
    controls: tuple
    mode: int
    flags: int
    seq: int
    src_system: int
    src_component: int

    get_srcSystem, get_srcComponent, get_seq = _src_system, _src_component, _seq

    def get_type(self) -> str:
        return "HIL_ACTUATOR_CONTROLS"

    def get_msgId(self) -> int:
        return HIL_ACTUATOR_CONTROLS_ID


def decode_actuator_controls(frame) -> ActuatorControls | None:
    """One unsigned MAVLink 2 HIL_ACTUATOR_CONTROLS frame (exactly the bytes of `frame`) -> its fields;
    None for anything else (as `decode_odometry`): hand those bytes to pymavlink."""
    payload = _payload(frame, HIL_ACTUATOR_CONTROLS_ID, _HIL_ACTUATOR_CONTROLS_EXTRA, HIL_ACTUATOR_CONTROLS_LEN)
    if payload is None:
        return None
    v = _HIL_ACTUATOR_CONTROLS.unpack(payload)
    return ActuatorControls(v[0], v[2:18], v[18], v[1], frame[4], frame[5], frame[6])


def decode(frame):
    """The lean decoder of the frame's message (ODOMETRY, HIL_ACTUATOR_CONTROLS) applied to it; None for
    any other message or anything those decoders refuse (hand the bytes to pymavlink)."""
    mid = message_id(frame)
    if mid == HIL_ACTUATOR_CONTROLS_ID:
        return decode_actuator_controls(frame)
    if mid == ODOMETRY_ID:
        return decode_odometry(frame)
    return None


def encode_frame(msg_id: int, payload: bytes, seq: int, src_system: int, src_component: int) -> bytes:
    """An unsigned MAVLink 2 frame of `payload` (in wire order, full length): trailing zero bytes cut
    (at least one byte kept), header, X.25 CRC with the message's CRC_EXTRA."""
    cut = payload.rstrip(b"\x00") or payload[:1]
    head = _HEADER.pack(STX_V2, len(cut), 0, 0, seq, src_system, src_component, msg_id & 0xFFFF, msg_id >> 16)
    body = head[1:] + cut
    crc = crc_x25(body + bytes((CRC_EXTRA[msg_id],)))
    return b"\xfd" + body + bytes((crc & 0xFF, crc >> 8))


def encode_actuator_controls(seq: int, src_system: int, src_component: int, time_usec: int, controls,
                             mode: int, flags: int) -> bytes:
    """HIL_ACTUATOR_CONTROLS (#93): controls (up to 16, padded with 0.0), mode (MAV_MODE_FLAG bits),
    flags (bit 0: lockstep)."""
    c = tuple(controls)
    if len(c) < 16:
        c = c + _ZERO16[len(c):]
    payload = _HIL_ACTUATOR_CONTROLS.pack(time_usec, flags, *c[:16], mode)
    return encode_frame(HIL_ACTUATOR_CONTROLS_ID, payload, seq, src_system, src_component)


def pack_actuator_controls(mav, time_usec: int, commands, armed: bool, lockstep: bool) -> bytes:
    """The frame of wire.mavlink.actuator_controls(time_usec, commands, armed, lockstep).pack(mav), with
    mav's seq and ids (mav.seq is not advanced, as with pymavlink's pack); pymavlink packs it when mav
    signs its outgoing frames."""
    if mav.signing.sign_outgoing:
        from .mavlink import actuator_controls
        return actuator_controls(time_usec, commands, armed, lockstep).pack(mav)
    c = commands.tolist() if hasattr(commands, "tolist") else [float(v) for v in commands]
    return encode_actuator_controls(mav.seq, mav.srcSystem, mav.srcComponent, int(time_usec), c,
                                    _MAV_MODE_FLAG_SAFETY_ARMED if armed else 0, 1 if lockstep else 0)


def encode_rc_channels_override(seq: int, src_system: int, src_component: int, target_system: int,
                                target_component: int, channels) -> bytes:
    """RC_CHANNELS_OVERRIDE (#70): channels = chan1_raw .. chan18_raw (PWM us; up to 18, the missing ones
    0: for chan9..18 "ignore", for chan1..8 "release to RC"; UINT16_MAX: ignore)."""
    ch = tuple(channels)
    if len(ch) > 18:
        raise ValueError("RC_CHANNELS_OVERRIDE: at most 18 channels")
    ch = ch + (0,) * (18 - len(ch))
    payload = _RC_CHANNELS_OVERRIDE.pack(*ch[:8], target_system, target_component, *ch[8:])
    return encode_frame(RC_CHANNELS_OVERRIDE_ID, payload, seq, src_system, src_component)


def encode_odometry(seq: int, src_system: int, src_component: int, time_usec: int, x: float, y: float,
                    z: float, q, vx: float, vy: float, vz: float, rollspeed: float, pitchspeed: float,
                    yawspeed: float, pose_covariance, velocity_covariance, frame_id: int, child_frame_id: int,
                    reset_counter: int = 0, estimator_type: int = 0, quality: int = 0) -> bytes:
    """ODOMETRY (#331), every field (the covariances: 21 floats each)."""
    payload = (_ODOMETRY_HEAD.pack(time_usec, x, y, z, *q, vx, vy, vz, rollspeed, pitchspeed, yawspeed)
               + _COVARIANCE.pack(*pose_covariance) + _COVARIANCE.pack(*velocity_covariance)
               + _ODOMETRY_TAIL.pack(frame_id, child_frame_id, reset_counter, estimator_type, quality))
    return encode_frame(ODOMETRY_ID, payload, seq, src_system, src_component)


def pack_odometry(mav, time_usec: int, eta, nu, frame_id: int, child_frame_id: int, quat) -> bytes:
    """The frame of wire.mavlink.odometry(time_usec, eta, nu, frame_id, child_frame_id, quat).pack(mav)
    (covariances unknown, estimator NAIVE, reset_counter and quality 0), with mav's seq and ids (mav.seq
    not advanced, as with pymavlink's pack); pymavlink packs it when mav signs its outgoing frames.
    eta, nu: 6 floats each (lists or arrays), quat: (w, x, y, z)."""
    if mav.signing.sign_outgoing:
        from .mavlink import odometry
        return odometry(time_usec, eta, nu, frame_id, child_frame_id, quat).pack(mav)
    payload = (_ODOMETRY_HEAD.pack(int(time_usec), eta[0], eta[1], eta[2], quat[0], quat[1], quat[2], quat[3],
                                   nu[0], nu[1], nu[2], nu[3], nu[4], nu[5])
               + _UNKNOWN_COVARIANCES
               + _ODOMETRY_TAIL.pack(frame_id, child_frame_id, 0, _MAV_ESTIMATOR_TYPE_NAIVE, 0))
    return encode_frame(ODOMETRY_ID, payload, mav.seq, mav.srcSystem, mav.srcComponent)


def encode_attitude_quaternion(seq: int, src_system: int, src_component: int, time_boot_ms: int, q, rates,
                               repr_offset_q=(0.0, 0.0, 0.0, 0.0)) -> bytes:
    """ATTITUDE_QUATERNION (#31): time_boot_ms (uint32), q = (q1..q4) = (w, x, y, z), rates = (rollspeed,
    pitchspeed, yawspeed) rad/s, repr_offset_q (the extension, default no offset)."""
    payload = _ATTITUDE_QUATERNION.pack(int(time_boot_ms), q[0], q[1], q[2], q[3], rates[0], rates[1], rates[2],
                                        *repr_offset_q)
    return encode_frame(ATTITUDE_QUATERNION_ID, payload, seq, src_system, src_component)


def pack_attitude_quaternion(mav, time_boot_ms: int, q, rates) -> bytes:
    """The frame of pymavlink's MAVLink_attitude_quaternion_message(time_boot_ms, *q, *rates).pack(mav), with
    mav's seq and ids (mav.seq not advanced, as with pymavlink's pack); pymavlink packs it when mav signs."""
    if mav.signing.sign_outgoing:
        from .mavlink import M
        return M.MAVLink_attitude_quaternion_message(int(time_boot_ms), *q, *rates).pack(mav)
    return encode_attitude_quaternion(mav.seq, mav.srcSystem, mav.srcComponent, time_boot_ms, q, rates)


class Frame(NamedTuple):
    """A valid frame whose payload was not unpacked (`skim_decoder`): the header's fields and the getters
    of pymavlink's message that a link's bookkeeping and a reader's dispatch use."""
    msg_id: int
    seq: int
    src_system: int
    src_component: int

    get_srcSystem, get_srcComponent, get_seq = _src_system, _src_component, _seq

    def get_type(self) -> str:
        return "SKIMMED"

    def get_msgId(self) -> int:
        return self.msg_id


def verify_frame(frame, crc_extra: int) -> Frame | None:
    """Exactly one unsigned MAVLink 2 frame with a good CRC (seeded with `crc_extra`, the CRC_EXTRA of its
    message id) -> its header as a `Frame`; None for anything else (hand the bytes to pymavlink)."""
    n = len(frame)
    if n < HEADER_LEN + 2 or frame[0] != STX_V2 or frame[2] != 0:
        return None
    end = HEADER_LEN + frame[1]
    if n != end + 2:
        return None
    if crc_x25(bytes(frame[1:end]) + bytes((crc_extra,))) != frame[end] | (frame[end + 1] << 8):
        return None
    return Frame(frame[7] | (frame[8] << 8) | (frame[9] << 16), frame[4], frame[5], frame[6])


def skim_decoder(crc_extra: dict, parse_ids=()):
    """A lean decoder for a link (`wire.mavlink` `lean_decode`) whose owner reads only some messages:
    ODOMETRY and HIL_ACTUATOR_CONTROLS decoded (`decode`), the ids in `parse_ids` left to pymavlink (None),
    any other id in `crc_extra` (message id -> CRC_EXTRA, e.g. from pymavlink's `mavlink_map`) verified and
    returned as a `Frame` without unpacking its payload. Ids outside `crc_extra`, signed frames, bad CRCs
    or lengths: None (pymavlink parses or counts them)."""
    parse = frozenset(parse_ids)
    extras = {int(k): int(v) for k, v in crc_extra.items() if int(k) not in parse}
    full = {HIL_ACTUATOR_CONTROLS_ID: decode_actuator_controls, ODOMETRY_ID: decode_odometry}

    def skim(frame):
        mid = message_id(frame)
        f = full.get(mid)
        if f is not None:
            return f(frame)
        extra = extras.get(mid)
        return None if extra is None else verify_frame(frame, extra)

    return skim
