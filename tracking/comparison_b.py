"""Comparison B: per-DOF backstepping region control, the paper's eq. (35) -- a RECONSTRUCTION.

The paper prints (35) and cites Zhang, Liu & Wang 2017 [26] for the functions in it; that text was not
obtainable. The completion is set out in docs/comparisons.md, every choice a named field of
`ComparisonBGains` (see docs/comparisons.md).

Controlled DOFs x, y, z, yaw (roll and pitch left to the restoring moments, K = M = 0). Earth-frame
model of Fossen restricted to those DOFs, c = (0, 1, 2, 5):
    M_eta = J^-T M J^-1,  C_eta eta_dot + D_eta eta_dot + g_eta = J^-T (C nu + D nu + g - M J^-1 J_dot nu)
    M_eta[c, c] eta_c_ddot + (C_eta eta_dot + D_eta eta_dot + g_eta)[c] = (J^-T tau)[c]
Per DOF i with region half-width eps_i:  d_i(z) = max(0, |z_i| - eps_i),  sgn_eps(z)_i = sign(z_i) where
|z_i| > eps_i else 0,  P_n,eps(z) = diag(d_i^n).

    z1 = eta_c - eta_R (yaw wrapped),  z2 = eta_c_dot - alpha_1
    alpha_1 = -(g1 + 1/4)(k P3(z1) + P2(z1)) sgn(z1) + eta_R_dot - (eps_2 + sigma) sgn(z1)            (35)
    Theta   = M_eta alpha_1_dot - (g2 + 1) M_eta P1(z2) sgn(z2) + C_eta eta_dot + D_eta eta_dot + g_eta (35)
    tau_eta = Theta - rho3 ||Theta|| sgn(z2) - M_eta (rho0 + rho1 ||eta_dot|| + rho2 ||eta_dot||^2) sgn(z2)
    rho0_dot = Gamma_0 (k P2(z2) + P1(z2)) 1,  rho1_dot = ... ||eta_dot||,  rho2_dot = ... ||eta_dot||^2
    rho3_dot = Gamma_3 M_eta^-1 (k P2(z2) + P1(z2)) 1 ||Theta||                                        (35)
(the printed `D_eta eta` is read as `D_eta eta_dot`; the rho updates act per DOF on the vector of ones.)
The sgn(z1) and (k P3 + P2) sgn(z1) factors are the gradient of V_z1 = sum k/4 d^4 + 1/3 d^3, and
(k P2 + P1) sgn(z2) that of V_z2 = sum k/3 d^3 + 1/2 d^2; V = V_z1 + V_z2 is reported as extra["V"].
Body wrench: X, Y, Z = R^T tau_eta[xyz]; K = M = 0; N solves (J^-T tau)_psi = c_theta c_phi N = tau_eta_psi.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vehicle.kinematics import rotation, skew, wrap_angle

from .controller import AdaptiveController, Boundaries

CONTROLLED = (0, 1, 2, 5)
_S3_6 = math.sqrt(3.0) / 6.0


@dataclass(frozen=True)
class ComparisonBGains:
    """Table I defaults for comparison B; the rest are the reconstruction's named choices."""
    # ---- Table I ----
    eps_1: tuple[float, ...] = (_S3_6, _S3_6, _S3_6, 0.1)     # m, m, m, rad
    g1: float = 2.0
    eps_2: tuple[float, ...] = (0.3, 0.3, 0.3, 0.3)           # m/s x3, rad/s
    g2: float = 5.0
    Gamma_0: tuple[float, ...] = (0.1, 0.1, 0.1, 0.01)        # 0.1 diag(1, 1, 1, 0.1)
    Gamma_1: tuple[float, ...] = (0.1, 0.1, 0.1, 0.01)
    Gamma_2: tuple[float, ...] = (0.1, 0.1, 0.1, 0.01)
    Gamma_3: tuple[float, ...] = (0.01, 0.01, 0.01, 0.001)    # 0.01 diag(1, 1, 1, 0.1)
    k: float = 1.0
    # ---- reconstruction choices (not in the paper) ----
    sigma: float = 0.05                 # the positive constant in alpha_1 (m/s, rad/s for yaw)
    sgn_boundary_layer: float = 0.0     # 0: sgn_eps as printed (steps at the region edge);
    #                                     > 0: the switching terms use sat(d / layer) sign(z)
    theta_norm: str = "vector"          # "vector": rho3 ||Theta|| as printed; "per_dof": rho3_i |Theta_i|
    rho_init: float = 0.0               # initial value of every rho_hat entry
    rho_leakage: float = 0.0            # 0: the rho updates as printed; > 0: - leakage * rho_hat added
    adapt_when_saturated: bool = True         # False: hold the adaptive state on ticks after one whose
    #                                           allocation saturated (conditional integration, anti-windup)
    adapt_max_dt_s: float = 0.1         # an adaptation step never integrates over more than this

    def validate(self):
        for name in ("eps_1", "eps_2", "Gamma_0", "Gamma_1", "Gamma_2", "Gamma_3"):
            v = getattr(self, name)
            if len(v) != 4:
                raise ValueError(f"{name}: expected 4 numbers [x, y, z, yaw]")
            if name.startswith("eps") and not all(x > 0 for x in v):
                raise ValueError(f"{name}: region half-widths must be > 0")
            if name.startswith("Gamma") and not all(x >= 0 for x in v):
                raise ValueError(f"{name}: adaptation gains must be >= 0")
        for name in ("g1", "g2", "k", "sigma"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be > 0")
        for name in ("sgn_boundary_layer", "rho_init", "rho_leakage"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name}: must be >= 0")
        if not self.adapt_max_dt_s > 0:
            raise ValueError("adapt_max_dt_s: must be > 0")
        if self.theta_norm not in ("vector", "per_dof"):
            raise ValueError("theta_norm: must be 'vector' or 'per_dof'")


# ---- per-DOF region functions of [26] (as docs/comparisons.md reads them) ----------------------

def dead(z: np.ndarray, eps: np.ndarray) -> np.ndarray:
    """d_i = max(0, |z_i| - eps_i)."""
    return np.maximum(np.abs(z) - eps, 0.0)


def sgn_eps(z: np.ndarray, eps: np.ndarray) -> np.ndarray:
    """sign(z_i) where |z_i| > eps_i, else 0."""
    return np.where(np.abs(z) > eps, np.sign(z), 0.0)


def V_z1(z: np.ndarray, eps: np.ndarray, k: float) -> float:
    d = dead(z, eps)
    return float(np.sum(k / 4.0 * d ** 4 + d ** 3 / 3.0))


def V_z2(z: np.ndarray, eps: np.ndarray, k: float) -> float:
    d = dead(z, eps)
    return float(np.sum(k / 3.0 * d ** 3 + 0.5 * d ** 2))


def grad_V_z1(z, eps, k):
    """(k P3 + P2) sgn_eps(z), the factor in alpha_1 of (35)."""
    d = dead(z, eps)
    return (k * d ** 3 + d ** 2) * sgn_eps(z, eps)


def grad_V_z2(z, eps, k):
    """(k P2 + P1) sgn_eps(z)."""
    d = dead(z, eps)
    return (k * d ** 2 + d) * sgn_eps(z, eps)


def _switch(z, eps, layer):
    """The switching factor sgn_eps(z), optionally with a boundary layer; returns (value, d/dz)."""
    if layer > 0:
        d = dead(z, eps)
        val = np.minimum(d / layer, 1.0) * np.sign(z)
        der = np.where((d > 0) & (d < layer), 1.0 / layer, 0.0)
        return val, der
    return sgn_eps(z, eps), np.zeros_like(z)


def earth_frame_terms(model, eta, nu):
    """Fossen's earth-frame model: (M_eta, C_eta eta_dot + D_eta eta_dot + g_eta, J^-1) at one state."""
    v, w = nu[:3], nu[3:]
    phi, theta, psi = eta[3], eta[4], eta[5]
    R = rotation(phi, theta, psi)
    cph, sph = math.cos(phi), math.sin(phi)
    cth, sth = math.cos(theta), math.sin(theta)
    T_inv = np.array([[1.0, 0.0, -sth], [0.0, cph, cth * sph], [0.0, -sph, cth * cph]])   # eq. (2)^-1
    phi_dot = w[0] + (sph * w[1] + cph * w[2]) * sth / cth
    theta_dot = cph * w[1] - sph * w[2]
    # T_dot (eq. (2) differentiated), for J^-1 J_dot nu = [omega x v, T^-1 T_dot omega]
    tth, sec2 = sth / cth, 1.0 / (cth * cth)
    T_dot = np.array([
        [0.0, cph * phi_dot * tth + sph * theta_dot * sec2, -sph * phi_dot * tth + cph * theta_dot * sec2],
        [0.0, -sph * phi_dot, -cph * phi_dot],
        [0.0, (cph * phi_dot * cth + sph * sth * theta_dot) * sec2,
         (-sph * phi_dot * cth + cph * sth * theta_dot) * sec2],
    ])
    J_inv = np.zeros((6, 6))
    J_inv[:3, :3] = R.T
    J_inv[3:, 3:] = T_inv
    M_eta = J_inv.T @ model.M @ J_inv
    JiJd_nu = np.concatenate((skew(w) @ v, T_inv @ (T_dot @ w)))
    bias = J_inv.T @ (model.n_nominal(eta, nu) - model.M @ JiJd_nu)
    return M_eta, bias, J_inv


class ComparisonB(AdaptiveController):
    """Comparison B (reconstruction of eq. (35)); holds rho_hat_0..3 (per DOF) as its adaptive state."""

    name = "b"

    def __init__(self, model, reference, boundaries: Boundaries,
                 gains: ComparisonBGains = ComparisonBGains(), **kw):
        super().__init__(model, reference, boundaries, **kw)
        gains.validate()
        self.gains = gains
        self.eps1 = np.asarray(gains.eps_1, dtype=float)
        self.eps2 = np.asarray(gains.eps_2, dtype=float)
        self.Gam = np.array([gains.Gamma_0, gains.Gamma_1, gains.Gamma_2, gains.Gamma_3], dtype=float)
        self.rho = np.full((4, 4), gains.rho_init)     # rows rho_hat_0..3, columns x, y, z, yaw

    def reset(self):
        super().reset()
        self.rho = np.full((4, 4), self.gains.rho_init)

    # ---- pure part -----------------------------------------------------------------------------
    def signals(self, t, eta, nu, ref) -> dict:
        g = self.gains
        c = list(CONTROLLED)
        R = rotation(eta[3], eta[4], eta[5])
        cph, sph = math.cos(eta[3]), math.sin(eta[3])
        cth = math.cos(eta[4])
        w = nu[3:]
        psi_dot = (sph * w[1] + cph * w[2]) / cth                     # eq. (2)
        eta_c_dot = np.concatenate((R @ nu[:3], [psi_dot]))
        z1 = np.concatenate((eta[:3] - ref.p, [wrap_angle(eta[5] - ref.psi)]))
        etaR_dot = np.concatenate((ref.v, [ref.psi_dot]))
        etaR_ddot = np.concatenate((ref.a, [ref.psi_ddot]))
        z1_dot = eta_c_dot - etaR_dot

        # alpha_1 (35) and its derivative (a.e.: the step of sgn_eps at the region edge is not a rate)
        d1 = dead(z1, self.eps1)
        G1 = grad_V_z1(z1, self.eps1, g.k)
        sw1, sw1_der = _switch(z1, self.eps1, g.sgn_boundary_layer)
        alpha1 = -(g.g1 + 0.25) * G1 + etaR_dot - (self.eps2 + g.sigma) * sw1
        G1_dot = (3.0 * g.k * d1 ** 2 + 2.0 * d1) * z1_dot              # d/dt (k d^3 + d^2) sgn
        alpha1_dot = -(g.g1 + 0.25) * G1_dot + etaR_ddot - (self.eps2 + g.sigma) * sw1_der * z1_dot
        z2 = eta_c_dot - alpha1
        d2 = dead(z2, self.eps2)
        s2 = sgn_eps(z2, self.eps2)
        sw2, _ = _switch(z2, self.eps2, g.sgn_boundary_layer)

        M_eta, bias, _ = earth_frame_terms(self.model, eta, nu)
        M_c = M_eta[np.ix_(c, c)]
        bias_c = bias[c]
        Theta = M_c @ alpha1_dot - (g.g2 + 1.0) * (M_c @ (d2 * s2)) + bias_c
        nd = float(np.linalg.norm(eta_c_dot))
        V1p = V_z1(z1[:3], self.eps1[:3], g.k) + V_z2(z2[:3], self.eps2[:3], g.k)
        V2p = V_z1(z1[3:], self.eps1[3:], g.k) + V_z2(z2[3:], self.eps2[3:], g.k)
        return {"z1": z1, "z2": z2, "z1_dot": z1_dot, "d1": d1, "d2": d2, "G1": G1,
                "G2": grad_V_z2(z2, self.eps2, g.k), "sw2": sw2, "alpha1": alpha1,
                "alpha1_dot": alpha1_dot, "eta_c_dot": eta_c_dot, "M_c": M_c, "bias_c": bias_c,
                "Theta": Theta, "eta_dot_norm": nd, "V1": V1p, "V2": V2p, "V": V1p + V2p}

    def tau_eta(self, sig: dict, rho: np.ndarray | None = None) -> np.ndarray:
        """tau_eta[c] of (35) for the given rho_hat (rows 0..3)."""
        r = self.rho if rho is None else rho
        Theta, sw2, nd = sig["Theta"], sig["sw2"], sig["eta_dot_norm"]
        robust = (r[3] * self._theta_mag(Theta) * sw2
                  + sig["M_c"] @ ((r[0] + r[1] * nd + r[2] * nd * nd) * sw2))
        return Theta - robust

    def wrench_from(self, sig: dict, eta) -> np.ndarray:
        te = self.tau_eta(sig)
        R = rotation(eta[3], eta[4], eta[5])
        tau1 = R.T @ te[:3]
        N = te[3] / (math.cos(eta[3]) * math.cos(eta[4]))               # (J^-T tau)_psi = c_th c_ph N
        return np.array([tau1[0], tau1[1], tau1[2], 0.0, 0.0, N])

    def _theta_mag(self, Theta):
        if self.gains.theta_norm == "per_dof":
            return np.abs(Theta)
        return float(np.linalg.norm(Theta))

    def rho_dot(self, sig: dict) -> np.ndarray:
        """The adaptation laws of (35), per DOF (rows rho_hat_0..3)."""
        d2 = sig["d2"]
        k = self.gains.k
        base = k * d2 ** 2 + d2                                         # (k P2 + P1) 1
        nd = sig["eta_dot_norm"]
        nT = self._theta_mag(sig["Theta"])
        out = np.empty((4, 4))
        out[0] = self.Gam[0] * base
        out[1] = self.Gam[1] * base * nd
        out[2] = self.Gam[2] * base * nd * nd
        out[3] = self.Gam[3] * (np.linalg.solve(sig["M_c"], base) * nT)
        return out

    def law(self, t, eta, nu, ref):
        g = self.gains
        sig = self.signals(t, eta, nu, ref)
        h = self.adaptation_interval(t, g.adapt_max_dt_s, g.adapt_when_saturated)
        if h > 0:
            # right-endpoint rule over the tick interval; leakage (if any) implicit
            self.rho = (self.rho + h * self.rho_dot(sig)) / (1.0 + h * g.rho_leakage)
        wrench = self.wrench_from(sig, eta)
        extra = {"V": sig["V"], "V1": sig["V1"], "V2": sig["V2"], "z1": sig["z1"], "z2": sig["z2"],
                 "alpha1": sig["alpha1"], "rho_hat": self.rho.copy(), "guard": 0.0}
        return wrench, extra

