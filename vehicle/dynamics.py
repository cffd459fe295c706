"""Fossen 6-DOF rigid-body and hydrodynamic model (paper eq. (3); Fossen 2011 ch. 3, 4, 6, 8).

M nu_dot + C_RB(nu) nu + C_A(nu_r) nu_r + D(nu_r) nu_r + g(eta) = tau, nu_r = nu - nu_c.
Each function below is one equation of the book. No I/O.
"""
from __future__ import annotations

import math

import numpy as np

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
