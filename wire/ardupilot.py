"""ArduPilot (ArduSub) as an odometry source and thruster sink: pure logic, no I/O, no clocks.

Odometry: ArduSub sends no ODOMETRY (#331). It streams ATTITUDE_QUATERNION (#31: attitude quaternion
body -> NED and the body rates p, q, r) and LOCAL_POSITION_NED (#32: NED position and NED velocity) when
asked with MAV_CMD_SET_MESSAGE_INTERVAL; the latter only once its EKF has an origin. `OdometryJoin` pairs
the two by `time_boot_ms` and gives one `JoinedOdometry` per pair, with the velocity rotated into the
body frame: nu_1 = R(q)^T p_dot_ned (Fossen 2.18: p_dot = R nu_1). `odometry_fields`
turns it into the fields of an ODOMETRY, so rtd's ODOMETRY checks judge it unchanged.

Thrusters: with `SERVOn_FUNCTION = 50 + k` (RCINk passthrough, k = 9..16 -> 59..66) an output follows RC
channel k, which RC_CHANNELS_OVERRIDE from the GCS system id sets. `passthrough_problems` and
`gcs_sysid_problem` judge the parameters read from the autopilot; `override_channels` builds the 18
channel values of one RC_CHANNELS_OVERRIDE with ArduPilot's "ignore" / "release" semantics
(GCS_MAVLINK::handle_rc_channels_override: channels 1-8: UINT16_MAX ignore, 0 release; channels 9-18:
0 or UINT16_MAX ignore, UINT16_MAX - 1 release).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

UINT16_MAX = 65535
RC_CHANNELS = 18                  # RC_CHANNELS_OVERRIDE carries chan1_raw .. chan18_raw
RCIN_FUNCTION_BASE = 50           # SRV_Channel::k_rcin1 = 51 ... k_rcin16 = 66
MOTOR_FUNCTION_BASE = 32          # SRV_Channel::k_motor1 = 33 ... k_motor8 = 40
GCS_SYSID_PARAMS = ("MAV_GCS_SYSID", "SYSID_MYGCS")   # this firmware's name, then older firmware's


def rcin_function(channel: int) -> int:
    """SERVOn_FUNCTION value of the RC-input passthrough of RC channel `channel` (1..16)."""
    if not 1 <= channel <= 16:
        raise ValueError(f"RC passthrough exists for channels 1..16, not {channel}")
    return RCIN_FUNCTION_BASE + channel


def function_name(value: float) -> str:
    """Readable name of a SERVOn_FUNCTION value (for messages)."""
    v = int(value)
    if v == 0:
        return "disabled"
    if MOTOR_FUNCTION_BASE < v <= MOTOR_FUNCTION_BASE + 8:
        return f"motor {v - MOTOR_FUNCTION_BASE}"
    if RCIN_FUNCTION_BASE < v <= RCIN_FUNCTION_BASE + 16:
        return f"RCIN{v - RCIN_FUNCTION_BASE}"
    return f"function {v}"


def servo_param(output: int) -> str:
    return f"SERVO{int(output)}_FUNCTION"


def passthrough_problems(servo_outputs, channels, params: dict) -> list[str]:
    """What is wrong with the passthrough of thruster i: output servo_outputs[i] must follow RC channel
    channels[i] (SERVOn_FUNCTION = 50 + channel). `params` maps parameter names to the values read; a
    missing entry is reported as not read. Empty list: all set up."""
    out = []
    for i, (o, ch) in enumerate(zip(servo_outputs, channels)):
        name = servo_param(o)
        want = rcin_function(ch)
        if name not in params:
            out.append(f"{name} not read from the autopilot")
            continue
        have = params[name]
        if not (isinstance(have, (int, float)) and math.isfinite(have) and int(have) == want):
            out.append(f"{name} = {have:g} ({function_name(have)}), thruster {i + 1} needs {want} (RCIN{ch})")
    return out


def gcs_sysid(params: dict, primary_tries: int, give_up_after: int = 3) -> tuple[str, float] | None:
    """(name, value) of the autopilot's GCS system id parameter: MAV_GCS_SYSID when it answered, else
    SYSID_MYGCS once MAV_GCS_SYSID went unanswered `give_up_after` times (older firmware). None: not known."""
    if GCS_SYSID_PARAMS[0] in params:
        return GCS_SYSID_PARAMS[0], params[GCS_SYSID_PARAMS[0]]
    if GCS_SYSID_PARAMS[1] in params and primary_tries >= give_up_after:
        return GCS_SYSID_PARAMS[1], params[GCS_SYSID_PARAMS[1]]
    return None


def gcs_sysid_problem(found: tuple[str, float] | None, system_id: int) -> str | None:
    if found is None:
        return f"{GCS_SYSID_PARAMS[0]} / {GCS_SYSID_PARAMS[1]} not read from the autopilot"
    name, value = found
    if int(value) != int(system_id):
        return (f"{name} = {value:g}: the autopilot accepts RC overrides only from system {value:g}, "
                f"rc_override.system_id is {system_id}")
    return None


def override_channels(channels, pwm, release: bool = False) -> list[int]:
    """chan1_raw .. chan18_raw of one RC_CHANNELS_OVERRIDE: `pwm[i]` on `channels[i]` (1-based), or the
    release value there with `release`; every other channel "ignore"."""
    vals = [UINT16_MAX] * 8 + [0] * (RC_CHANNELS - 8)
    for i, ch in enumerate(channels):
        if release:
            vals[ch - 1] = 0 if ch <= 8 else UINT16_MAX - 1
        else:
            vals[ch - 1] = int(pwm[i])
    return vals


# ---- odometry: ATTITUDE_QUATERNION + LOCAL_POSITION_NED --------------------------------------------------

def quaternion_matrix(w: float, x: float, y: float, z: float) -> np.ndarray:
    """R(q) body -> NED of a unit quaternion (Fossen 2.72); q is normalised first."""
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def ned_to_body(q, v_ned) -> np.ndarray:
    """Body-frame linear velocity nu_1 = R(q)^T p_dot (Fossen 2.18)."""
    return quaternion_matrix(*q).T @ np.asarray(v_ned, dtype=float)


@dataclass(frozen=True)
class Attitude:
    time_boot_ms: int
    q: tuple                      # (w, x, y, z), body -> NED
    rates: tuple                  # (p, q, r), rad/s, body


@dataclass(frozen=True)
class Position:
    time_boot_ms: int
    p: tuple                      # (x, y, z) NED, m
    v: tuple                      # (vx, vy, vz) NED, m/s


@dataclass(frozen=True)
class JoinedOdometry:
    time_boot_ms: int             # of the attitude sample
    dt_ms: int                    # position time - attitude time
    q: tuple
    p: tuple
    v_body: tuple
    rates: tuple


def attitude_of(m) -> Attitude:
    return Attitude(int(m.time_boot_ms), (m.q1, m.q2, m.q3, m.q4), (m.rollspeed, m.pitchspeed, m.yawspeed))


def position_of(m) -> Position:
    return Position(int(m.time_boot_ms), (m.x, m.y, m.z), (m.vx, m.vy, m.vz))


def _finite(vals) -> bool:
    return all(math.isfinite(v) for v in vals)


def join(att: Attitude, pos: Position) -> JoinedOdometry:
    """One odometry sample of an attitude and a position sample. Non-finite inputs stay non-finite
    (the ODOMETRY checks reject them); a quaternion of norm 0 gives NaN velocities."""
    q = att.q
    if _finite(q) and _finite(pos.v) and sum(c * c for c in q) > 0.0:
        vb = tuple(float(c) for c in ned_to_body(q, pos.v))
    else:
        vb = (math.nan,) * 3
    return JoinedOdometry(att.time_boot_ms, pos.time_boot_ms - att.time_boot_ms, tuple(q), tuple(pos.p), vb,
                          tuple(att.rates))


class OdometryJoin:
    """Pairs ATTITUDE_QUATERNION and LOCAL_POSITION_NED samples by time_boot_ms.

    Each sample waits (the last `depth` of each kind) for a partner whose time_boot_ms is within
    `tolerance_ms` (the nearest one; equal times first). A pair is given once, only if it is newer than
    the last pair given (time of the attitude sample), so output time increases strictly. Samples whose
    time goes backwards by more than `reboot_ms` clear the buffers (the autopilot rebooted)."""

    def __init__(self, tolerance_ms: int = 5, depth: int = 8, reboot_ms: int = 1000):
        self.tolerance_ms = int(tolerance_ms)
        self.depth = int(depth)
        self.reboot_ms = int(reboot_ms)
        self.att: list[Attitude] = []
        self.pos: list[Position] = []
        self.last_ms: int | None = None
        self.pairs = 0
        self.unpaired = 0             # samples dropped from a full buffer without a partner

    def _reboot_check(self, t: int):
        if self.last_ms is not None and t < self.last_ms - self.reboot_ms:
            self.att.clear()
            self.pos.clear()
            self.last_ms = None

    def add_attitude(self, a: Attitude) -> JoinedOdometry | None:
        self._reboot_check(a.time_boot_ms)
        best = self._nearest(self.pos, a.time_boot_ms)
        if best is not None:
            self.pos.remove(best)
            return self._emit(a, best)
        self._push(self.att, a)
        return None

    def add_position(self, p: Position) -> JoinedOdometry | None:
        self._reboot_check(p.time_boot_ms)
        best = self._nearest(self.att, p.time_boot_ms)
        if best is not None:
            self.att.remove(best)
            return self._emit(best, p)
        self._push(self.pos, p)
        return None

    def _nearest(self, buf, t: int):
        best, bd = None, None
        for s in buf:
            d = abs(s.time_boot_ms - t)
            if d <= self.tolerance_ms and (bd is None or d < bd):
                best, bd = s, d
        return best

    def _push(self, buf, s):
        buf.append(s)
        if len(buf) > self.depth:
            buf.pop(0)
            self.unpaired += 1

    def _emit(self, a: Attitude, p: Position) -> JoinedOdometry | None:
        if self.last_ms is not None and a.time_boot_ms <= self.last_ms:
            return None
        self.last_ms = a.time_boot_ms
        # older samples can no longer pair into a newer output
        self.att = [s for s in self.att if s.time_boot_ms > a.time_boot_ms]
        self.pos = [s for s in self.pos if s.time_boot_ms > a.time_boot_ms - self.tolerance_ms]
        self.pairs += 1
        return join(a, p)


def odometry_fields(j: JoinedOdometry) -> dict:
    """The ODOMETRY (#331) fields of a joined sample: frame LOCAL_NED (1), child BODY_FRD (12),
    time_usec = time_boot_ms * 1000 (the autopilot's boot clock)."""
    return dict(time_usec=int(j.time_boot_ms) * 1000, frame_id=1, child_frame_id=12,
                x=j.p[0], y=j.p[1], z=j.p[2], q=list(j.q),
                vx=j.v_body[0], vy=j.v_body[1], vz=j.v_body[2],
                rollspeed=j.rates[0], pitchspeed=j.rates[1], yawspeed=j.rates[2])
