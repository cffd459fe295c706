"""Fossen 6-DOF rigid-body and hydrodynamic model (paper eq. (3); Fossen 2011 ch. 3, 4, 6, 8).

M nu_dot + C_RB(nu) nu + C_A(nu_r) nu_r + D(nu_r) nu_r + g(eta) = tau, nu_r = nu - nu_c.
Each function below is one equation of the book. No I/O.
"""
from __future__ import annotations

import math

import numpy as np

from .jit import maybe_njit
from .kinematics import skew
from .params import VehicleParams


def inertia_about_co(p: VehicleParams) -> np.ndarray:
    """I_o = I_g - m S(r_g)^2 (parallel-axis theorem, Fossen 3.37)."""
    S = skew(p.r_g)
    return np.diag(p.inertia_cg) - p.mass * S @ S


def rigid_body_mass(p: VehicleParams) -> np.ndarray:
    """M_RB = [[m I, -m S(r_g)], [m S(r_g), I_o]] (Fossen 3.44)."""
    S = skew(p.r_g)
    M = np.zeros((6, 6))
    M[:3, :3] = p.mass * np.eye(3)
    M[:3, 3:] = -p.mass * S
    M[3:, :3] = p.mass * S
    M[3:, 3:] = inertia_about_co(p)
    return M


def added_mass(p: VehicleParams) -> np.ndarray:
    """M_A = diag(-X_udot, ..., -N_rdot) for a body with three planes of symmetry (Fossen 6.41)."""
    return np.diag(np.concatenate((p.added_linear, p.added_angular)))


def mass_matrix(p: VehicleParams) -> np.ndarray:
    """M = M_RB + M_A (Fossen 6.3)."""
    return rigid_body_mass(p) + added_mass(p)


def coriolis_rb(p: VehicleParams, nu: np.ndarray) -> np.ndarray:
    """C_RB(nu), linear-velocity-independent form (Fossen 3.60)."""
    w = nu[3:]
    Sw = skew(w)
    Sg = skew(p.r_g)
    C = np.zeros((6, 6))
    C[:3, :3] = p.mass * Sw
    C[:3, 3:] = -p.mass * Sw @ Sg
    C[3:, :3] = p.mass * Sg @ Sw
    C[3:, 3:] = -skew(inertia_about_co(p) @ w)
    return C


def coriolis_added(MA: np.ndarray, nu_r: np.ndarray) -> np.ndarray:
    """C_A(nu_r) = [[0, -S(A11 v + A12 w)], [-S(A11 v + A12 w), -S(A21 v + A22 w)]] (Fossen 6.43)."""
    a1 = MA[:3, :3] @ nu_r[:3] + MA[:3, 3:] @ nu_r[3:]
    a2 = MA[3:, :3] @ nu_r[:3] + MA[3:, 3:] @ nu_r[3:]
    C = np.zeros((6, 6))
    C[:3, 3:] = -skew(a1)
    C[3:, :3] = -skew(a1)
    C[3:, 3:] = -skew(a2)
    return C


def damping(p: VehicleParams, nu_r: np.ndarray) -> np.ndarray:
    """D(nu_r) = D_l + D_q |nu_r|, diagonal linear plus quadratic drag (Fossen 6.59-6.61)."""
    return np.diag(p.damping_linear + p.damping_quadratic * np.abs(nu_r))


def restoring(p: VehicleParams, eta: np.ndarray) -> np.ndarray:
    """g(eta) for a submerged body (Fossen 4.6)."""
    W, B = p.weight, p.buoyancy
    xg, yg, zg = p.r_g
    xb, yb, zb = p.r_b
    sph, cph = math.sin(eta[3]), math.cos(eta[3])
    sth, cth = math.sin(eta[4]), math.cos(eta[4])
    return np.array([
        (W - B) * sth,
        -(W - B) * cth * sph,
        -(W - B) * cth * cph,
        -(yg * W - yb * B) * cth * cph + (zg * W - zb * B) * cth * sph,
        (zg * W - zb * B) * sth + (xg * W - xb * B) * cth * cph,
        -(xg * W - xb * B) * cth * sph - (yg * W - yb * B) * sth,
    ])


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for 3-vectors (np.cross costs ~10 us a call; this ~1 us)."""
    a0, a1, a2 = a.tolist()
    b0, b1, b2 = b.tolist()
    return np.array((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0))


class Model:
    """A vehicle model with its constant matrices precomputed; the fast path for plant and controller.

    The terms are evaluated as vector products (identical to the matrix forms above, which the tests
    compare them against), since building 6x6 matrices dominates the cost at 100 Hz.
    """

    def __init__(self, p: VehicleParams):
        self.p = p
        self.M = mass_matrix(p)
        self.M_inv = np.linalg.inv(self.M)
        self.MA = added_mass(p)
        self.I_o = inertia_about_co(p)
        # paper eq. (4) blocks: translational and rotational inertia
        self.M1 = self.M[:3, :3].copy()
        self.M2 = self.M[3:, 3:].copy()
        self.M1_inv = np.linalg.inv(self.M1)
        self.M2_inv = np.linalg.inv(self.M2)
        self._dl = p.damping_linear
        self._dq = p.damping_quadratic

    def coriolis_rb_term(self, nu: np.ndarray) -> np.ndarray:
        """C_RB(nu) nu (Fossen 3.60 times nu): [m (w x v - w x (r_g x w)); m r_g x (w x v) + w x I_o w]."""
        m = self.p.mass
        v, w = nu[:3], nu[3:]
        rg = self.p.r_g
        wxv = _cross(w, v)
        top = m * (wxv - _cross(w, _cross(rg, w)))
        bot = m * _cross(rg, wxv) + _cross(w, self.I_o @ w)
        return np.concatenate((top, bot))

    def coriolis_added_term(self, nu_r: np.ndarray) -> np.ndarray:
        """C_A(nu_r) nu_r (Fossen 6.43 times nu_r): [w x a1; v x a1 + w x a2], a = M_A nu_r."""
        a = self.MA @ nu_r
        a1, a2 = a[:3], a[3:]
        v, w = nu_r[:3], nu_r[3:]
        return np.concatenate((_cross(w, a1), _cross(v, a1) + _cross(w, a2)))

    def damping_term(self, nu_r: np.ndarray) -> np.ndarray:
        """D(nu_r) nu_r (Fossen 6.59-6.61)."""
        return (self._dl + self._dq * np.abs(nu_r)) * nu_r

    def restoring_term(self, eta: np.ndarray) -> np.ndarray:
        return restoring(self.p, eta)

    def n_nominal(self, eta: np.ndarray, nu: np.ndarray) -> np.ndarray:
        """C(nu) nu + D(nu) nu + g(eta) with no current: the known part of the paper's eq. (4)."""
        return (self.coriolis_rb_term(nu) + self.coriolis_added_term(nu)
                + self.damping_term(nu) + self.restoring_term(eta))

    def nu_dot(self, eta: np.ndarray, nu: np.ndarray, tau: np.ndarray,
               nu_c: np.ndarray | None = None, nu_c_dot: np.ndarray | None = None) -> np.ndarray:
        """Solve Fossen (8.1) for nu_dot with current nu_c (body frame, 6-vector, zero angular part):
        M nu_dot = tau - C_RB(nu) nu - C_A(nu_r) nu_r - D(nu_r) nu_r - g(eta) + M_A nu_c_dot."""
        nu_r = nu if nu_c is None else nu - nu_c
        rhs = (tau - self.coriolis_rb_term(nu) - self.coriolis_added_term(nu_r)
               - self.damping_term(nu_r) - self.restoring_term(eta))
        if nu_c_dot is not None:
            rhs = rhs + self.MA @ nu_c_dot
        return self.M_inv @ rhs


class FastModel(Model):
    """The same equations as `Model.nu_dot`, in plain float arithmetic for the plant's RK4 stages
    (numpy's per-call overhead dominates for 3- and 6-vectors). Assumes diagonal M_A and damping, as
    the vehicle file defines them; tests check it against the matrix forms of Fossen's equations."""

    def __init__(self, p: VehicleParams):
        super().__init__(p)
        self._Mi = self.M_inv.tolist()
        self._ma = np.diag(self.MA).tolist()
        self._k = model_constants(p).tolist()   # plain floats: numpy scalars are 10x slower here

    def nu_dot_fast(self, eta, nu, tau, vc=(0.0, 0.0, 0.0), vc_dot=None):
        """eta, nu, tau: sequences of floats; vc: body-frame current (linear), vc_dot its derivative.
        Returns nu_dot as a list (Fossen 8.1 as in Model.nu_dot)."""
        ts = self.n_terms(eta, nu, vc)
        rhs = [tau[i] - ts[i] for i in range(6)]
        if vc_dot is not None:
            ma = self._ma
            rhs[0] += ma[0] * vc_dot[0]
            rhs[1] += ma[1] * vc_dot[1]
            rhs[2] += ma[2] * vc_dot[2]
        Mi = self._Mi
        return [Mi[i][0] * rhs[0] + Mi[i][1] * rhs[1] + Mi[i][2] * rhs[2] + Mi[i][3] * rhs[3]
                + Mi[i][4] * rhs[4] + Mi[i][5] * rhs[5] for i in range(6)]

    def n_nominal(self, eta, nu) -> np.ndarray:
        """C(nu) nu + D(nu) nu + g(eta), no current (paper eq. (4)); fast form of Model.n_nominal."""
        return np.array(self.n_terms(eta.tolist(), nu.tolist()))

    def n_terms(self, eta, nu, vc=(0.0, 0.0, 0.0)) -> list:
        """C_RB(nu) nu + C_A(nu_r) nu_r + D(nu_r) nu_r + g(eta) as a list of floats (Fossen 3.60, 6.43,
        6.59-6.61, 4.6), vc the body-frame current: `n_terms_f` on this vehicle's constants."""
        u, v, w, p, q, r = nu
        return list(n_terms_f(self._k, eta[3], eta[4], u, v, w, p, q, r, vc[0], vc[1], vc[2]))


# ---- the same equations as float functions (numba subset) ---------------------------------------------
# `model_constants(p)` packs the constant terms into one float array; the `*_f` functions read it by the
# offsets below and work on plain floats, so they run as Python or, under RT_JIT=1, compiled by numba
# (vehicle.jit). They assume diagonal M_A and damping, as the vehicle file defines them.

K_MASS = 0      # m
K_MINV = 1      # M^-1, 36 values row-major (Fossen 6.3)
K_IO = 37       # I_o, 9 values row-major (Fossen 3.37)
K_MA = 46       # diag(M_A), 6 values (Fossen 6.41)
K_DL = 52       # linear damping, 6 (Fossen 6.59)
K_DQ = 58       # quadratic damping, 6 (Fossen 6.61)
K_RG = 64       # r_g, 3
K_WB = 67       # W - B
K_GX = 68       # x_g W - x_b B
K_GY = 69       # y_g W - y_b B
K_GZ = 70       # z_g W - z_b B
N_MODEL_CONSTANTS = 71


def model_constants(p: VehicleParams) -> np.ndarray:
    """The constants of Fossen (8.1) for the `*_f` functions, as one float array (layout: K_*)."""
    MA = added_mass(p)
    if np.any(MA != np.diag(np.diag(MA))):
        raise ValueError("added mass: the float functions assume a diagonal M_A (Fossen 6.41)")
    k = np.zeros(N_MODEL_CONSTANTS)
    k[K_MASS] = p.mass
    k[K_MINV:K_MINV + 36] = np.linalg.inv(mass_matrix(p)).ravel()
    k[K_IO:K_IO + 9] = inertia_about_co(p).ravel()
    k[K_MA:K_MA + 6] = np.diag(MA)
    k[K_DL:K_DL + 6] = p.damping_linear
    k[K_DQ:K_DQ + 6] = p.damping_quadratic
    k[K_RG:K_RG + 3] = p.r_g
    W, B = float(p.weight), float(p.buoyancy)
    k[K_WB] = W - B
    k[K_GX] = p.r_g[0] * W - p.r_b[0] * B
    k[K_GY] = p.r_g[1] * W - p.r_b[1] * B
    k[K_GZ] = p.r_g[2] * W - p.r_b[2] * B
    return k


@maybe_njit
def n_terms_f(k, phi, theta, u, v, w, p, q, r, ucx, ucy, ucz):
    """C_RB(nu) nu + C_A(nu_r) nu_r + D(nu_r) nu_r + g(eta) as a 6-tuple of floats, nu_r = nu - nu_c with
    the (linear, body-frame) current (ucx, ucy, ucz); the float form of `FastModel.n_terms`."""
    m = k[K_MASS]
    xg, yg, zg = k[K_RG], k[K_RG + 1], k[K_RG + 2]
    # C_RB(nu) nu = [m (w x v - w x (r_g x w)); m r_g x (w x v) + w x I_o w]   (Fossen 3.60)
    c0 = q * w - r * v
    c1 = r * u - p * w
    c2 = p * v - q * u
    gw0 = yg * r - zg * q
    gw1 = zg * p - xg * r
    gw2 = xg * q - yg * p
    t0 = m * (c0 - (q * gw2 - r * gw1))
    t1 = m * (c1 - (r * gw0 - p * gw2))
    t2 = m * (c2 - (p * gw1 - q * gw0))
    h0 = k[K_IO] * p + k[K_IO + 1] * q + k[K_IO + 2] * r
    h1 = k[K_IO + 3] * p + k[K_IO + 4] * q + k[K_IO + 5] * r
    h2 = k[K_IO + 6] * p + k[K_IO + 7] * q + k[K_IO + 8] * r
    t3 = m * (yg * c2 - zg * c1) + (q * h2 - r * h1)
    t4 = m * (zg * c0 - xg * c2) + (r * h0 - p * h2)
    t5 = m * (xg * c1 - yg * c0) + (p * h1 - q * h0)
    # relative velocity nu_r = nu - nu_c (Fossen 8.1)
    ur, vr, wr = u - ucx, v - ucy, w - ucz
    a0, a1, a2 = k[K_MA] * ur, k[K_MA + 1] * vr, k[K_MA + 2] * wr
    b0, b1, b2 = k[K_MA + 3] * p, k[K_MA + 4] * q, k[K_MA + 5] * r
    # C_A(nu_r) nu_r = [w x a1; v_r x a1 + w x a2]   (Fossen 6.43)
    t0 += q * a2 - r * a1
    t1 += r * a0 - p * a2
    t2 += p * a1 - q * a0
    t3 += (vr * a2 - wr * a1) + (q * b2 - r * b1)
    t4 += (wr * a0 - ur * a2) + (r * b0 - p * b2)
    t5 += (ur * a1 - vr * a0) + (p * b1 - q * b0)
    # D(nu_r) nu_r = (D_l + D_q |nu_r|) nu_r   (Fossen 6.59-6.61)
    t0 += (k[K_DL] + k[K_DQ] * abs(ur)) * ur
    t1 += (k[K_DL + 1] + k[K_DQ + 1] * abs(vr)) * vr
    t2 += (k[K_DL + 2] + k[K_DQ + 2] * abs(wr)) * wr
    t3 += (k[K_DL + 3] + k[K_DQ + 3] * abs(p)) * p
    t4 += (k[K_DL + 4] + k[K_DQ + 4] * abs(q)) * q
    t5 += (k[K_DL + 5] + k[K_DQ + 5] * abs(r)) * r
    # g(eta)   (Fossen 4.6)
    sph, cph = math.sin(phi), math.cos(phi)
    sth, cth = math.sin(theta), math.cos(theta)
    WB, gx, gy, gz = k[K_WB], k[K_GX], k[K_GY], k[K_GZ]
    t0 += WB * sth
    t1 += -WB * cth * sph
    t2 += -WB * cth * cph
    t3 += -gy * cth * cph + gz * cth * sph
    t4 += gz * sth + gx * cth * cph
    t5 += -gx * cth * sph - gy * sth
    return t0, t1, t2, t3, t4, t5


@maybe_njit
def nu_dot_f(k, phi, theta, u, v, w, p, q, r, tau, to, ucx, ucy, ucz, udx, udy, udz, out, oo):
    """Fossen (8.1) solved for nu_dot, written to out[oo:oo+6]:
    M nu_dot = tau - C_RB(nu) nu - C_A(nu_r) nu_r - D(nu_r) nu_r - g(eta) + M_A nu_c_dot,
    tau = tau[to:to+6]; body-frame current (ucx, ucy, ucz), its derivative (udx, udy, udz)."""
    t0, t1, t2, t3, t4, t5 = n_terms_f(k, phi, theta, u, v, w, p, q, r, ucx, ucy, ucz)
    r0 = tau[to] - t0 + k[K_MA] * udx
    r1 = tau[to + 1] - t1 + k[K_MA + 1] * udy
    r2 = tau[to + 2] - t2 + k[K_MA + 2] * udz
    r3 = tau[to + 3] - t3
    r4 = tau[to + 4] - t4
    r5 = tau[to + 5] - t5
    for i in range(6):
        b = K_MINV + 6 * i
        out[oo + i] = (k[b] * r0 + k[b + 1] * r1 + k[b + 2] * r2 + k[b + 3] * r3
                       + k[b + 4] * r4 + k[b + 5] * r5)
