"""Reference trajectories eta_d(t) with exact first and second derivatives.

A reference gives position p_d (NED), its velocity and acceleration, and the desired yaw with its rate and
acceleration. Derivatives are one-sided from the right at segment joins. Where a join has a velocity jump
(the paper's Dubins (33) does, at every join), `jumps` lists its time: the controller flags the tick that
crosses one (`reference_jump`) and the jump shows in the log; the Dirac impulse in the acceleration is
not applied (it has no finite value), so alpha_1 steps there and z_3 absorbs it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass
class RefSample:
    p: np.ndarray        # position NED, m
    v: np.ndarray        # velocity, m/s
    a: np.ndarray        # acceleration, m/s^2
    psi: float           # desired yaw, rad
    psi_dot: float
    psi_ddot: float
    segment: int


# Paper frame -> NED: the paper's z points up (z_d = -2 for a vehicle below the surface would be above it
# in NED), so we rotate by pi about x: (x, y, z) -> (x, -y, -z), (phi, theta, psi) -> (phi, -theta, -psi).
# Distances and |yaw error| are invariant under this proper rotation.
PAPER_TO_NED = np.array([1.0, -1.0, -1.0])


def paper_eta_to_ned(eta: np.ndarray) -> np.ndarray:
    e = np.asarray(eta, dtype=float)
    return np.array([e[0], -e[1], -e[2], e[3], -e[4], -e[5]])


class PaperDubins:
    """The paper's 3-D Dubins reference, eq. (33), in its own frame, mapped to NED.

    Ten 20 s segments: straight legs at 0.2 m/s and semicircles of radius 1 m at 0.05 pi rad/s
    (speed 0.157 m/s); desired yaw turns through pi on each semicircle with a 1 - cos profile.
    """

    period = 20.0
    w = 0.05 * math.pi

    def __init__(self, to_ned: bool = True, z_d: float = -2.0):
        self.to_ned = to_ned
        self.z_d = z_d
        self.jumps = [20.0 * k for k in range(1, 10)]

    def _paper(self, t: float):
        w = self.w
        k = min(int(max(t, 0.0) // self.period), 9)
        tau = t - 20.0 * k
        x = y = xd = yd = xdd = ydd = 0.0
        psi = psid = psidd = 0.0
        c, s = math.cos(w * tau), math.sin(w * tau)
        if k == 0:
            x, y = 0.0, 1.0
        elif k in (1, 5, 9):
            x, y, xd = 0.2 * tau, 1.0 + (k // 4) * 4.0, 0.2
        elif k in (2, 6):
            y0 = 2.0 if k == 2 else 6.0
            x, xd, xdd = s + 4.0, w * c, -w * w * s
            y, yd, ydd = -c + y0, w * s, w * w * c
            psi = 0.5 * math.pi * (1.0 - c)
            psid = 0.5 * math.pi * w * s
            psidd = 0.5 * math.pi * w * w * c
        elif k in (3, 7):
            x, xd, y = -0.2 * tau + 4.0, -0.2, 3.0 if k == 3 else 7.0
            psi = math.pi
        elif k in (4, 8):
            y0 = 4.0 if k == 4 else 8.0
            x, xd, xdd = -s, -w * c, w * w * s
            y, yd, ydd = -c + y0, w * s, w * w * c
            psi = math.pi - 0.5 * math.pi * (1.0 - c)
            psid = -0.5 * math.pi * w * s
            psidd = -0.5 * math.pi * w * w * c
        return k, (x, y, self.z_d), (xd, yd, 0.0), (xdd, ydd, 0.0), psi, psid, psidd

    def sample(self, t: float) -> RefSample:
        k, p, v, a, psi, psid, psidd = self._paper(t)
        if self.to_ned:
            f = PAPER_TO_NED
            return RefSample(np.array(p) * f, np.array(v) * f, np.array(a) * f,
                             -psi, -psid, -psidd, k)
        return RefSample(np.array(p), np.array(v), np.array(a), psi, psid, psidd, k)


class Waypoints:
    """Waypoints (NED) joined by straight legs and circular-arc turns of a given radius, at constant speed.

    Each interior corner is replaced by the arc of radius `turn_radius` tangent to both legs (in the plane
    of the two legs), so velocity is continuous in direction and magnitude; acceleration steps at the arc
    ends (listed in `jumps` only when the velocity itself jumps: at the start, from rest, if
    `start_from_rest` is false the vehicle is asked to be moving from t = 0). Yaw: 'path' follows the
    horizontal direction of travel (held on vertical legs), or a fixed value. After the last waypoint the
    reference holds there.
    """

    def __init__(self, points, speed: float, turn_radius: float, yaw="path", start_time: float = 0.0):
        pts = np.asarray(points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 2:
            raise ValueError("waypoints: need at least two [x, y, z] points")
        if not speed > 0:
            raise ValueError("waypoints: speed must be > 0")
        if not turn_radius >= 0:
            raise ValueError("waypoints: turn_radius must be >= 0")
        self.speed = float(speed)
        self.t0 = float(start_time)
        self.fixed_yaw = None if yaw == "path" else float(yaw)
        self.pieces = []   # (kind, length, data)
        self._build(pts, float(turn_radius))
        self.length = sum(pc[1] for pc in self.pieces)
        self.duration = self.length / self.speed
        self.jumps = [self.t0, self.t0 + self.duration]
        # precompute cumulative arc length
        self._s0 = np.cumsum([0.0] + [pc[1] for pc in self.pieces[:-1]])
        first_dir = self.pieces[0][2][1]
        self._yaw0 = math.atan2(first_dir[1], first_dir[0]) if np.hypot(first_dir[0], first_dir[1]) > 1e-9 else 0.0

    def _build(self, pts, R):
        start = pts[0]
        for i in range(1, len(pts)):
            a, b = pts[i - 1], pts[i]
            d_in = b - a
            L_in = np.linalg.norm(d_in)
            if L_in < 1e-9:
                raise ValueError(f"waypoints: points {i - 1} and {i} coincide")
            u_in = d_in / L_in
            if i == len(pts) - 1:
                self._line(start, b, u_in)
                break
            d_out = pts[i + 1] - b
            L_out = np.linalg.norm(d_out)
            if L_out < 1e-9:
                raise ValueError(f"waypoints: points {i} and {i + 1} coincide")
            u_out = d_out / L_out
            cosang = float(np.clip(u_in @ u_out, -1.0, 1.0))
            turn = math.acos(cosang)           # heading change at the corner
            if R <= 0 or turn < 1e-6:
                self._line(start, b, u_in)
                start = b
                continue
            if turn > math.pi - 1e-6:
                raise ValueError(f"waypoints: reversal at point {i} cannot be joined by an arc")
            tlen = R * math.tan(turn / 2.0)    # tangent length from the corner
            if tlen > min(np.linalg.norm(b - start), L_out / 2.0) + 1e-9:
                raise ValueError(f"waypoints: turn radius too large for the legs at point {i}")
            p_in = b - u_in * tlen
            p_out = b + u_out * tlen
            self._line(start, p_in, u_in)
            # arc centre: from p_in, towards the inside of the turn
            n = u_out - cosang * u_in
            n /= np.linalg.norm(n)
            centre = p_in + R * n
            self.pieces.append(("arc", R * turn, (centre, u_in, n, R, turn)))
            start = p_out

    def _line(self, a, b, u):
        L = float(np.linalg.norm(b - a))
        if L > 1e-9:
            self.pieces.append(("line", L, (a, u)))

    def _pos(self, s: float):
        """Position and derivatives w.r.t. arc length (p, p', p'', p''')."""
        s = min(max(s, 0.0), self.length)
        i = int(np.searchsorted(self._s0, s, side="right") - 1)
        i = min(max(i, 0), len(self.pieces) - 1)
        kind, L, data = self.pieces[i]
        sl = s - self._s0[i]
        z = np.zeros(3)
        if kind == "line":
            a, u = data
            return a + u * sl, u, z, z, i
        centre, u_in, n, R, _ = data
        th = sl / R
        c, sn = math.cos(th), math.sin(th)
        # p = centre + R(-cos th n + sin th u_in): starts at p_in = centre - R n, tangent u_in
        p = centre + R * (-c * n + sn * u_in)
        d1 = sn * n + c * u_in
        d2 = (c * n - sn * u_in) / R
        d3 = (-sn * n - c * u_in) / (R * R)
        return p, d1, d2, d3, i

    def sample(self, t: float) -> RefSample:
        tau = t - self.t0
        U = self.speed
        moving = 0.0 <= tau < self.duration
        s = min(max(tau, 0.0), self.duration) * U
        p, d1, d2, d3, i = self._pos(s)
        if moving:
            v, a, j = d1 * U, d2 * U * U, d3 * U ** 3
        else:
            v = a = j = np.zeros(3)
            i = -1 if tau < 0 else len(self.pieces)
        if self.fixed_yaw is not None:
            return RefSample(p, v, a, self.fixed_yaw, 0.0, 0.0, i)
        # heading of the horizontal direction of travel (uses the unit tangent, defined even when stopped)
        hx, hy = d1[0], d1[1]
        h2 = hx * hx + hy * hy
        if h2 < 1e-12:
            return RefSample(p, v, a, self._yaw0, 0.0, 0.0, i)
        psi = math.atan2(hy, hx)
        if not moving:
            return RefSample(p, v, a, psi, 0.0, 0.0, i)
        vx, vy, ax, ay, jx, jy = v[0], v[1], a[0], a[1], j[0], j[1]
        hv = vx * vx + vy * vy
        num = vx * ay - vy * ax
        psid = num / hv
        psidd = (vx * jy - vy * jx) / hv - num * 2.0 * (vx * ax + vy * ay) / (hv * hv)
        return RefSample(p, v, a, psi, psid, psidd, i)



class AnchoredReference:
    """A reference given relative to the vehicle's pose at arm (``frame = "armed_pose"``).

    `anchor(eta)` fixes the origin to the position eta[:3] and the heading psi_0 = eta[5]; from then on
    p_d(t) = p_0 + R_z(psi_0) p_rel(t) (and its derivatives rotated alike), psi_d = psi_0 + psi_rel(t):
    a rotation about the NED z axis (Fossen 2.18 with phi = theta = 0). Roll and pitch of the arm pose are
    not used (the reference's depth axis stays vertical). Time is the time since arm (the loop's mission
    time). Sampling before the first `anchor` raises: such a reference has no place in the world yet."""

    def __init__(self, inner):
        self.inner = inner
        self.jumps = list(getattr(inner, "jumps", []))
        self.origin: np.ndarray | None = None
        self.psi0 = 0.0
        self._R = np.eye(3)

    @property
    def anchored(self) -> bool:
        return self.origin is not None

    def anchor(self, eta) -> None:
        e = np.asarray(eta, dtype=float)
        if e.shape != (6,) or not np.all(np.isfinite(e)):
            raise ValueError("armed_pose: the anchor pose must be 6 finite numbers")
        self.origin = e[:3].copy()
        self.psi0 = float(e[5])
        c, s = math.cos(self.psi0), math.sin(self.psi0)
        self._R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def anchored_at(self, eta) -> "AnchoredReference":
        """A copy anchored at `eta` (this one unchanged): what the reference would be after an arm there."""
        r = AnchoredReference(self.inner)
        r.anchor(eta)
        return r

    def sample(self, t: float) -> RefSample:
        if self.origin is None:
            raise RuntimeError("armed_pose reference sampled before the vehicle armed (no anchor pose)")
        s = self.inner.sample(t)
        R = self._R
        return RefSample(self.origin + R @ s.p, R @ s.v, R @ s.a, self.psi0 + s.psi, s.psi_dot, s.psi_ddot,
                         s.segment)


def is_anchored(reference) -> bool:
    """True for a reference whose origin is the pose at arm (it must be anchored before use)."""
    return isinstance(reference, AnchoredReference)


def reference_from_table(table: dict, where: str = "reference"):
    """Build a reference from a scenario/config table; errors name the key."""
    from vehicle.params import ConfigError

    if not isinstance(table, dict):
        raise ConfigError(f"{where}: expected a table")
    kind = table.get("type")
    if kind == "paper_dubins":
        unknown = set(table) - {"type", "frame", "z_d"}
        if unknown:
            raise ConfigError(f"{where}.{sorted(unknown)[0]}: unknown key for type 'paper_dubins'")
        frame = table.get("frame", "paper")
        if frame not in ("paper", "ned", "armed_pose"):
            raise ConfigError(f"{where}.frame: must be 'paper' (mapped to NED), 'ned' or 'armed_pose' "
                              "(mapped to NED, relative to the pose at arm)")
        z_d = table.get("z_d", -2.0)
        if isinstance(z_d, bool) or not isinstance(z_d, (int, float)) or not math.isfinite(z_d):
            raise ConfigError(f"{where}.z_d: expected a finite number")
        ref = PaperDubins(to_ned=frame != "ned", z_d=float(z_d))
        return AnchoredReference(ref) if frame == "armed_pose" else ref
    if kind == "waypoints":
        unknown = set(table) - {"type", "points", "speed", "turn_radius", "yaw", "start_time", "frame"}
        if unknown:
            raise ConfigError(f"{where}.{sorted(unknown)[0]}: unknown key for type 'waypoints'")
        frame = table.get("frame", "ned")
        if frame not in ("ned", "armed_pose"):
            raise ConfigError(f"{where}.frame: must be 'ned' or 'armed_pose' (points relative to the position "
                              "and heading at arm: x forward, y right, z down)")
        for key in ("points", "speed"):
            if key not in table:
                raise ConfigError(f"{where}.{key}: missing")
        yaw = table.get("yaw", "path")
        for key in ("speed", "turn_radius", "start_time") + (() if yaw == "path" else ("yaw",)):
            v = table.get(key, 0.0)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"{where}.{key}: expected a finite number, got {v!r}")
        try:
            ref = Waypoints(table["points"], float(table["speed"]), float(table.get("turn_radius", 0.0)),
                            yaw=yaw if yaw == "path" else float(yaw),
                            start_time=float(table.get("start_time", 0.0)))
        except (TypeError, ValueError) as e:
            raise ConfigError(f"{where}: {e}") from None
        return AnchoredReference(ref) if frame == "armed_pose" else ref
    raise ConfigError(f"{where}.type: expected 'paper_dubins' or 'waypoints', got {kind!r}")
