"""ODOMETRY (#331) as rtd reads it: sanity checks and the state (eta, nu) it carries. Pure: no I/O, no clocks."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vehicle.kinematics import quaternion_to_euler

# rejection reasons (also telemetry counters)
REJ_NONFINITE = "nonfinite"
REJ_QUATERNION = "quaternion"
REJ_FRAME = "frame"
REJ_LIMITS = "limits"
REJ_TIME = "time"           # time_usec not increasing (duplicate / out of order)
REJ_QUALITY = "quality"     # quality == -1: the source says its odometry failed
REJ_SYSTEM = "system"       # not from links.odometry_system
REJECT_REASONS = (REJ_NONFINITE, REJ_QUATERNION, REJ_FRAME, REJ_LIMITS, REJ_TIME, REJ_QUALITY, REJ_SYSTEM)
INSANE = frozenset({REJ_NONFINITE, REJ_QUATERNION, REJ_FRAME, REJ_LIMITS, REJ_QUALITY})


@dataclass(frozen=True)
class OdometryLimits:
    max_speed_m_s: float = 3.0
    max_rate_rad_s: float = 3.0
    max_position_m: float = 10000.0
    quaternion_tolerance: float = 0.01
    frame_ids: tuple = (1, 20)
    child_frame_ids: tuple = (12,)
    system_id: int = 0

    @classmethod
    def from_config(cls, safety, system_id: int = 0) -> "OdometryLimits":
        return cls(safety.max_speed_m_s, safety.max_rate_rad_s, safety.max_position_m,
                   safety.quaternion_tolerance, tuple(safety.frame_ids), tuple(safety.child_frame_ids),
                   system_id)


def check_odometry(m, last_time_usec: int | None, last_reset: int | None,
                   lim: OdometryLimits, max_jump_usec: int | None = None) -> str | None:
    """None if ODOMETRY `m` is usable, else the rejection reason (see REJECT_REASONS, detail after ': ').

    time_usec must increase strictly, and by at most `max_jump_usec` (None: unbounded), except across a
    change of reset_counter (the source restarted: a new time base).

    rtd's hot path (one call per ODOMETRY): the 13 values are read once into locals and tested finite by
    one sum (a NaN or an infinity makes it so; only then are they looked at one by one, since finite
    doubles can also overflow it); the norms are the reference's expressions, so every decision and
    reason equals `check_odometry_reference`'s."""
    if lim.system_id and m.get_srcSystem() != lim.system_id:
        return f"{REJ_SYSTEM}: from system {m.get_srcSystem()}"
    if m.frame_id not in lim.frame_ids:
        return f"{REJ_FRAME}: frame_id {m.frame_id}"
    if m.child_frame_id not in lim.child_frame_ids:
        return f"{REJ_FRAME}: child_frame_id {m.child_frame_id}"
    q0, q1, q2, q3 = m.q
    x, y, z, vx, vy, vz = m.x, m.y, m.z, m.vx, m.vy, m.vz
    p, q, r = m.rollspeed, m.pitchspeed, m.yawspeed
    s = x + y + z + q0 + q1 + q2 + q3 + vx + vy + vz + p + q + r
    if s - s != 0.0:                          # NaN: a field is NaN or infinite, or the sum overflowed
        for v in (x, y, z, q0, q1, q2, q3, vx, vy, vz, p, q, r):
            if not math.isfinite(v):
                return f"{REJ_NONFINITE}: field not finite"
    if getattr(m, "quality", 0) == -1:
        return f"{REJ_QUALITY}: source reports failure"
    n = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
    if abs(n - 1.0) > lim.quaternion_tolerance:
        return f"{REJ_QUATERNION}: |q| = {n:.4g}"
    if math.sqrt(vx * vx + vy * vy + vz * vz) > lim.max_speed_m_s:
        return f"{REJ_LIMITS}: speed"
    if math.sqrt(p * p + q * q + r * r) > lim.max_rate_rad_s:
        return f"{REJ_LIMITS}: angular rate"
    if math.sqrt(x * x + y * y + z * z) > lim.max_position_m:
        return f"{REJ_LIMITS}: position"
    if last_time_usec is not None:
        t = m.time_usec
        if t <= last_time_usec:
            if last_reset is None or m.reset_counter == last_reset:
                return f"{REJ_TIME}: time_usec {t} <= {last_time_usec}"
        if (max_jump_usec is not None and t - last_time_usec > max_jump_usec
                and (last_reset is None or m.reset_counter == last_reset)):
            return f"{REJ_TIME}: time_usec jumps +{(t - last_time_usec) * 1e-6:.6g} s"
    return None


def check_odometry_reference(m, last_time_usec: int | None, last_reset: int | None,
                   lim: OdometryLimits, max_jump_usec: int | None = None) -> str | None:
    """`check_odometry` written plainly, field by field: the reference its fast form is tested against
    (tests/unit/test_odometry_float.py: the same decision and reason on random and bad messages)."""
    if lim.system_id and m.get_srcSystem() != lim.system_id:
        return f"{REJ_SYSTEM}: from system {m.get_srcSystem()}"
    if m.frame_id not in lim.frame_ids:
        return f"{REJ_FRAME}: frame_id {m.frame_id}"
    if m.child_frame_id not in lim.child_frame_ids:
        return f"{REJ_FRAME}: child_frame_id {m.child_frame_id}"
    q = m.q
    vals = (m.x, m.y, m.z, q[0], q[1], q[2], q[3], m.vx, m.vy, m.vz, m.rollspeed, m.pitchspeed, m.yawspeed)
    for v in vals:
        if not math.isfinite(v):
            return f"{REJ_NONFINITE}: field not finite"
    if getattr(m, "quality", 0) == -1:
        return f"{REJ_QUALITY}: source reports failure"
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if abs(n - 1.0) > lim.quaternion_tolerance:
        return f"{REJ_QUATERNION}: |q| = {n:.4g}"
    if math.sqrt(m.vx * m.vx + m.vy * m.vy + m.vz * m.vz) > lim.max_speed_m_s:
        return f"{REJ_LIMITS}: speed"
    wp, wq, wr = m.rollspeed, m.pitchspeed, m.yawspeed
    if math.sqrt(wp * wp + wq * wq + wr * wr) > lim.max_rate_rad_s:
        return f"{REJ_LIMITS}: angular rate"
    if math.sqrt(m.x * m.x + m.y * m.y + m.z * m.z) > lim.max_position_m:
        return f"{REJ_LIMITS}: position"
    if last_time_usec is not None and m.time_usec <= last_time_usec:
        if last_reset is None or m.reset_counter == last_reset:
            return f"{REJ_TIME}: time_usec {m.time_usec} <= {last_time_usec}"
    if (max_jump_usec is not None and last_time_usec is not None and m.time_usec - last_time_usec > max_jump_usec
            and (last_reset is None or m.reset_counter == last_reset)):
        return f"{REJ_TIME}: time_usec jumps +{(m.time_usec - last_time_usec) * 1e-6:.6g} s"
    return None


# ---- split streams: attitude (ATTITUDE_QUATERNION) and position (ODOMETRY, q[0] = NaN) judged apart -------

class AttitudeSample:
    """An ATTITUDE_QUATERNION (#31) seen as one sample of the attitude stream: time_usec = time_boot_ms *
    1000 (the source clock the position stream's ODOMETRY time_usec shares), reset_counter 0 (the message
    has none: a new time base is confirmed like a time jump), q = (q1, q2, q3, q4) = (w, x, y, z) NED ->
    body, rollspeed / pitchspeed / yawspeed the body rates."""
    __slots__ = ("time_usec", "reset_counter", "q", "rollspeed", "pitchspeed", "yawspeed", "_src", "_comp")

    def __init__(self, m):
        self.time_usec = int(m.time_boot_ms) * 1000
        self.reset_counter = 0
        self.q = (m.q1, m.q2, m.q3, m.q4)
        self.rollspeed, self.pitchspeed, self.yawspeed = m.rollspeed, m.pitchspeed, m.yawspeed
        self._src, self._comp = m.get_srcSystem(), m.get_srcComponent()

    def get_srcSystem(self) -> int:
        return self._src

    def get_srcComponent(self) -> int:
        return self._comp

    def get_msgId(self) -> int:
        return 31                               # MAVLINK_MSG_ID_ATTITUDE_QUATERNION


def check_time(t: int, reset: int, last_time_usec: int | None, last_reset: int | None,
               max_jump_usec: int | None) -> str | None:
    """`check_odometry`'s time rule on its own: strictly increasing, by at most `max_jump_usec`, within one
    reset_counter (None: usable)."""
    if last_time_usec is None:
        return None
    same = last_reset is None or reset == last_reset
    if t <= last_time_usec and same:
        return f"{REJ_TIME}: time_usec {t} <= {last_time_usec}"
    if max_jump_usec is not None and t - last_time_usec > max_jump_usec and same:
        return f"{REJ_TIME}: time_usec jumps +{(t - last_time_usec) * 1e-6:.6g} s"
    return None


def check_attitude_part(a, last_time_usec: int | None, last_reset: int | None,
                        lim: OdometryLimits, max_jump_usec: int | None = None) -> str | None:
    """The attitude stream's sample `a` (an `AttitudeSample`): `check_odometry`'s checks of the parts it
    carries (source system, finite quaternion and rates, |q|, rate limit, time), same reasons."""
    if lim.system_id and a.get_srcSystem() != lim.system_id:
        return f"{REJ_SYSTEM}: from system {a.get_srcSystem()}"
    q0, q1, q2, q3 = a.q
    p, q, r = a.rollspeed, a.pitchspeed, a.yawspeed
    for v in (q0, q1, q2, q3, p, q, r):
        if not math.isfinite(v):
            return f"{REJ_NONFINITE}: field not finite"
    n = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
    if abs(n - 1.0) > lim.quaternion_tolerance:
        return f"{REJ_QUATERNION}: |q| = {n:.4g}"
    if math.sqrt(p * p + q * q + r * r) > lim.max_rate_rad_s:
        return f"{REJ_LIMITS}: angular rate"
    return check_time(a.time_usec, a.reset_counter, last_time_usec, last_reset, max_jump_usec)


def check_position_part(m, last_time_usec: int | None, last_reset: int | None,
                        lim: OdometryLimits, max_jump_usec: int | None = None) -> str | None:
    """The position stream's ODOMETRY `m` (q[0] = NaN: no attitude; rates NaN): `check_odometry`'s checks of
    the parts it carries (system, frame ids, finite position and velocity, quality, speed and position
    limits, time), same reasons; its quaternion and rates are not read."""
    if lim.system_id and m.get_srcSystem() != lim.system_id:
        return f"{REJ_SYSTEM}: from system {m.get_srcSystem()}"
    if m.frame_id not in lim.frame_ids:
        return f"{REJ_FRAME}: frame_id {m.frame_id}"
    if m.child_frame_id not in lim.child_frame_ids:
        return f"{REJ_FRAME}: child_frame_id {m.child_frame_id}"
    x, y, z, vx, vy, vz = m.x, m.y, m.z, m.vx, m.vy, m.vz
    for v in (x, y, z, vx, vy, vz):
        if not math.isfinite(v):
            return f"{REJ_NONFINITE}: field not finite"
    if getattr(m, "quality", 0) == -1:
        return f"{REJ_QUALITY}: source reports failure"
    if math.sqrt(vx * vx + vy * vy + vz * vz) > lim.max_speed_m_s:
        return f"{REJ_LIMITS}: speed"
    if math.sqrt(x * x + y * y + z * z) > lim.max_position_m:
        return f"{REJ_LIMITS}: position"
    return check_time(m.time_usec, m.reset_counter, last_time_usec, last_reset, max_jump_usec)


def split_state_f(pos, att) -> tuple[tuple, tuple]:
    """(eta, nu) of a position sample (ODOMETRY) and an attitude sample (`AttitudeSample`) as tuples of
    floats: `odometry_state_f` with the position and velocity of one and the attitude and rates of the other."""
    w, x, y, z = att.q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    phi, theta, psi = quaternion_to_euler(w / n, x / n, y / n, z / n)     # Fossen (2.75)
    return ((pos.x, pos.y, pos.z, phi, theta, psi),
            (pos.vx, pos.vy, pos.vz, att.rollspeed, att.pitchspeed, att.yawspeed))


def reason_key(reason: str) -> str:
    return reason.split(":", 1)[0]


def odometry_state_f(m) -> tuple[tuple, tuple]:
    """`odometry_state` as two tuples of floats (rtd's hot path: no arrays), equal to it element by element."""
    w, x, y, z = m.q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    phi, theta, psi = quaternion_to_euler(w / n, x / n, y / n, z / n)     # Fossen (2.75)
    return (m.x, m.y, m.z, phi, theta, psi), (m.vx, m.vy, m.vz, m.rollspeed, m.pitchspeed, m.yawspeed)


def odometry_state(m) -> tuple[np.ndarray, np.ndarray]:
    """(eta, nu) from a checked ODOMETRY: NED position + ZYX Euler angles, body velocities and rates."""
    q = m.q
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    phi, theta, psi = quaternion_to_euler(q[0] / n, q[1] / n, q[2] / n, q[3] / n)
    eta = np.array((m.x, m.y, m.z, phi, theta, psi))
    nu = np.array((m.vx, m.vy, m.vz, m.rollspeed, m.pitchspeed, m.yawspeed))
    return eta, nu
