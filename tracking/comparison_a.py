"""Comparison A: region boundary potential + RBF network, the paper's eq. (34) -- a RECONSTRUCTION.

The paper prints only the outline (34) and cites Ismail & Dunnigan 2011 [9] and Liu et al. 2021 [20]
for the rest; their full texts were not obtainable. The completion follows the region-reaching
template of Cheah, Hou & Slotine (Automatica 2009), as docs/comparisons.md sets out, and
every choice it needs is a named field of `ComparisonAGains` (see docs/comparisons.md).

Controlled DOFs x, y, z, yaw (roll and pitch are left to the restoring moments, K = M = 0, as for the
main law). Reduced body-frame model on nu_c = [u, v, w, r]:  M_c nu_c_dot + n_c = tau_c, with
M_c = M[c, c] and n_c = (C(nu) nu + D(nu) nu + g(eta))[c], c = (0, 1, 2, 5).

    e = eta1 - eta_d1,       f_b1 = 1/2 (||e||^2 - delta_a^2),     dxi_a = kappa max(0, f_b1) e     (34)
    e_psi = psi - psi_d,     f_b2 = 1/2 (e_psi^2 - delta_b^2),     dxi_b = kappa max(0, f_b2) e_psi (34)
    v_s = J^-1 (eta_d_dot - dxi)                                                                    (34)
        linear: R^T (eta_d1_dot - dxi_a); yaw: r_s with psi_dot(p, q, r_s) = psi_d_dot - dxi_b      (2)
    v~ = nu_c - v_s
    tau_c = W^T Phi(nu_c) + s_M M_c v_s_dot - K_d v~ - J_c^T K_p dxi - k_s sign(v~)                 (34)
    W_dot = -Gamma (Phi v~^T + sigma W)                                   (sigma-modification, [20])

Sign conventions resolved here (each a named field):
  - the network output W^T Phi estimates n_c (the printed `-W Phi` is the same with W -> -W);
  - the inertial feed-forward is `+M v_s_dot` (s_M = +1) for M nu_dot + n = tau; the printed `-M v_s_dot`
    makes V_dot indefinite (tests/test_comparison_laws.py shows both).
Lyapunov function of the reconstruction (reported as extra["V"]):
    V = 1/2 v~^T M_c v~ + K_p,xyz kappa/2 max(0, f_b1)^2 + K_p,psi kappa/2 max(0, f_b2)^2  (+ weight term)
    V_dot = -v~^T K_d v~ - k_s |v~|_1 - dxi^T K_p dxi  on the reduced nominal model with W^T Phi = n_c.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from vehicle.dynamics import _cross
from vehicle.kinematics import rotation, wrap_angle

from .controller import AdaptiveController, Boundaries

CONTROLLED = (0, 1, 2, 5)     # x/u, y/v, z/w, yaw/r


@dataclass(frozen=True)
class ComparisonAGains:
    """Table I defaults for comparison A; the rest are the reconstruction's named choices."""
    # ---- Table I ----
    delta_a: float = 0.5                                   # m, radius of the position region
    delta_b: float = 0.1                                   # rad, half-width of the yaw region
    kappa: float = 5.0
    k_s: float = 5.0                                       # sign() gain, N (N m for yaw)
    K_d: tuple[float, ...] = (50.0, 50.0, 50.0, 30.0)      # on v~ = [u, v, w, r] - v_s
    K_p: tuple[float, ...] = (5000.0, 5000.0, 5000.0, 1500.0)   # 100 diag(50, 50, 50, 15), on [x, y, z, psi]
    # ---- reconstruction choices (not in the paper) ----
    inertia_feedforward_sign: float = 1.0     # +1: `+M v_s_dot` (Lyapunov-consistent); -1: as printed
    sign_boundary_layer: float = 0.0          # 0: k_s sign(v~) as printed; > 0: k_s sat(v~ / layer)
    rbf_levels: tuple[float, ...] = (-1.0, -0.5, 0.0, 0.5, 1.0)   # centre levels over [-1, 1] (m/s, rad/s)
    rbf_layout: str = "diagonal"              # "diagonal": node j at level j on every input (Liu's book);
    #                                           "grid": every combination (len(levels)^4 nodes)
    rbf_width: float = 1.0                    # b in exp(-||x - c_j||^2 / (2 b^2)); 2 x the level spacing
    rbf_gamma: float = 20.0                   # Gamma (scalar), Liu's book
    rbf_sigma: float = 0.001                  # sigma-modification leakage
    use_nominal_model: bool = False           # False: as (34), the network learns all of C v + D v + g;
    #                                           True: add the nominal n_c, the network learns the rest
    adapt_when_saturated: bool = True         # False: hold the adaptive state on ticks after one whose
    #                                           allocation saturated (conditional integration, anti-windup)
    adapt_max_dt_s: float = 0.1               # an adaptation step never integrates over more than this

    def validate(self):
        for name in ("delta_a", "delta_b", "kappa"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be > 0")
        if not self.k_s >= 0:
            raise ValueError("k_s: must be >= 0")
        for name in ("K_d", "K_p"):
            v = getattr(self, name)
            if len(v) != 4 or not all(x > 0 for x in v):
                raise ValueError(f"{name}: expected 4 positive numbers [x, y, z, yaw]")
        if not self.K_p[0] == self.K_p[1] == self.K_p[2]:
            raise ValueError("K_p: the x, y, z entries must be equal (the sphere potential is isotropic; "
                             "otherwise J^T K_p dxi is not a gradient and the Lyapunov argument fails)")
        if self.inertia_feedforward_sign not in (1.0, -1.0):
            raise ValueError("inertia_feedforward_sign: must be +1 or -1")
        if not self.sign_boundary_layer >= 0:
            raise ValueError("sign_boundary_layer: must be >= 0")
        if len(self.rbf_levels) < 1:
            raise ValueError("rbf_levels: need at least one centre level")
        if self.rbf_layout not in ("diagonal", "grid"):
            raise ValueError("rbf_layout: must be 'diagonal' or 'grid'")
        if not self.rbf_width > 0:
            raise ValueError("rbf_width: must be > 0")
        if not self.rbf_gamma >= 0:
            raise ValueError("rbf_gamma: must be >= 0")
        if not self.rbf_sigma >= 0:
            raise ValueError("rbf_sigma: must be >= 0")
        if not self.adapt_max_dt_s > 0:
            raise ValueError("adapt_max_dt_s: must be > 0")


def rbf_centres(levels, n_in: int, layout: str) -> np.ndarray:
    """Centres (n_nodes, n_in): 'diagonal' puts node j at levels[j] on every input; 'grid' is the full
    tensor grid."""
    lv = np.asarray(levels, dtype=float)
    if layout == "diagonal":
        return np.repeat(lv[:, None], n_in, axis=1)
    return np.array(list(itertools.product(lv, repeat=n_in)), dtype=float)


def rbf_features(x: np.ndarray, centres: np.ndarray, width: float) -> np.ndarray:
    """Gaussian units Phi_j(x) = exp(-||x - c_j||^2 / (2 b^2))."""
    d = centres - x
    return np.exp(-np.einsum("ij,ij->i", d, d) / (2.0 * width * width))


def _sign(x: np.ndarray, layer: float) -> np.ndarray:
    if layer > 0:
        return np.clip(x / layer, -1.0, 1.0)
    return np.sign(x)


class ComparisonA(AdaptiveController):
    """Comparison A (reconstruction of eq. (34)); holds the RBF weights as its adaptive state."""

    name = "a"

    def __init__(self, model, reference, boundaries: Boundaries,
                 gains: ComparisonAGains = ComparisonAGains(), **kw):
        super().__init__(model, reference, boundaries, **kw)
        gains.validate()
        self.gains = gains
        c = list(CONTROLLED)
        self.M_c = model.M[np.ix_(c, c)].copy()
        self.K_d = np.asarray(gains.K_d, dtype=float)
        self.K_p = np.asarray(gains.K_p, dtype=float)
        self.centres = rbf_centres(gains.rbf_levels, 4, gains.rbf_layout)
        self.W_hat = np.zeros((len(self.centres), 4))

    def reset(self):
        super().reset()
        self.W_hat = np.zeros_like(self.W_hat)

    # ---- pure part: every signal of (34) at one state, no state change ----------------------------
    def signals(self, t, eta, nu, ref) -> dict:
        g = self.gains
        v, w = nu[:3], nu[3:]
        phi, theta, psi = eta[3], eta[4], eta[5]
        R = rotation(phi, theta, psi)
        cph, sph = math.cos(phi), math.sin(phi)
        cth, sth = math.cos(theta), math.sin(theta)
        phi_dot = w[0] + (sph * w[1] + cph * w[2]) * sth / cth         # eq. (2)
        theta_dot = cph * w[1] - sph * w[2]
        psi_dot = (sph * w[1] + cph * w[2]) / cth

        # region errors (34)
        e = eta[:3] - ref.p
        e_dot = R @ v - ref.v                                          # eq. (1)
        f1 = 0.5 * (float(e @ e) - g.delta_a ** 2)
        m1 = max(0.0, f1)
        f1_dot = float(e @ e_dot) if f1 > 0 else 0.0
        dxi_a = g.kappa * m1 * e
        dxi_a_dot = g.kappa * (f1_dot * e + m1 * e_dot)
        e_psi = wrap_angle(psi - ref.psi)
        e_psi_dot = psi_dot - ref.psi_dot
        f2 = 0.5 * (e_psi * e_psi - g.delta_b ** 2)
        m2 = max(0.0, f2)
        f2_dot = e_psi * e_psi_dot if f2 > 0 else 0.0
        dxi_b = g.kappa * m2 * e_psi
        dxi_b_dot = g.kappa * (f2_dot * e_psi + m2 * e_psi_dot)

        # reference velocity v_s = J^-1 (eta_d_dot - dxi) on the controlled DOFs, and its derivative
        q_lin = ref.v - dxi_a
        q_lin_dot = ref.a - dxi_a_dot
        vs_lin = R.T @ q_lin
        vs_lin_dot = -_cross(w, vs_lin) + R.T @ q_lin_dot            # d/dt R^T = -S(omega) R^T
        psi_r_dot = ref.psi_dot - dxi_b
        psi_r_ddot = ref.psi_ddot - dxi_b_dot
        F, G = cth / cph, sph / cph                                    # r_s = F psi_r_dot - G q
        F_dot = (-sth * theta_dot * cph + cth * sph * phi_dot) / (cph * cph)
        G_dot = phi_dot / (cph * cph)
        r_s = F * psi_r_dot - G * w[1]
        r_s_dot = F_dot * psi_r_dot + F * psi_r_ddot - G_dot * w[1]   # q_dot not fed forward (reduced model)
        v_s = np.array([vs_lin[0], vs_lin[1], vs_lin[2], r_s])
        v_s_dot = np.array([vs_lin_dot[0], vs_lin_dot[1], vs_lin_dot[2], r_s_dot])
        nu_c = np.array([v[0], v[1], v[2], w[2]])
        v_t = nu_c - v_s
        # J_c^T K_p dxi: translational R^T K_p dxi_a, yaw (c_phi / c_theta) K_p,psi dxi_b
        J_psi = cph / cth                                              # psi_dot - psi_r_dot = J_psi (r - r_s)
        jkd_lin = R.T @ (self.K_p[0] * dxi_a)
        JtKp_dxi = np.array([jkd_lin[0], jkd_lin[1], jkd_lin[2], J_psi * self.K_p[3] * dxi_b])

        V_s_vec = 0.5 * v_t * (self.M_c @ v_t)
        V_pos = float(np.sum(V_s_vec[:3])) + self.K_p[0] * 0.5 * g.kappa * m1 * m1
        V_yaw = float(V_s_vec[3]) + self.K_p[3] * 0.5 * g.kappa * m2 * m2
        return {"e": e, "e_psi": e_psi, "f_b1": f1, "f_b2": f2, "dxi_a": dxi_a, "dxi_b": dxi_b,
                "v_s": v_s, "v_s_dot": v_s_dot, "nu_c": nu_c, "v_t": v_t, "JtKp_dxi": JtKp_dxi,
                "J_psi": J_psi, "V_pos": V_pos, "V_yaw": V_yaw, "V": V_pos + V_yaw}

    def wrench_from(self, sig: dict, eta, nu, W_hat: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """tau_c of (34) from the signals and given weights; returns (wrench6, network output)."""
        g = self.gains
        W = self.W_hat if W_hat is None else W_hat
        Phi = rbf_features(sig["nu_c"], self.centres, g.rbf_width)
        f_hat = W.T @ Phi
        v_t = sig["v_t"]
        tau_c = (f_hat + g.inertia_feedforward_sign * (self.M_c @ sig["v_s_dot"]) - self.K_d * v_t
                 - sig["JtKp_dxi"] - g.k_s * _sign(v_t, g.sign_boundary_layer))
        if g.use_nominal_model:
            tau_c = tau_c + self.model.n_nominal(eta, nu)[list(CONTROLLED)]
        return np.array([tau_c[0], tau_c[1], tau_c[2], 0.0, 0.0, tau_c[3]]), f_hat

    def law(self, t, eta, nu, ref):
        g = self.gains
        sig = self.signals(t, eta, nu, ref)
        # adaptation over the tick interval (right-endpoint rule; the leakage implicit, so any sigma
        # Gamma h is stable); nothing is integrated on the first call
        h = self.adaptation_interval(t, g.adapt_max_dt_s, g.adapt_when_saturated)
        if h > 0 and g.rbf_gamma > 0:
            Phi = rbf_features(sig["nu_c"], self.centres, g.rbf_width)
            gh = g.rbf_gamma * h
            self.W_hat = (self.W_hat - gh * np.outer(Phi, sig["v_t"])) / (1.0 + gh * g.rbf_sigma)
        wrench, f_hat = self.wrench_from(sig, eta, nu)
        extra = {"V": sig["V"], "V1": sig["V_pos"], "V2": sig["V_yaw"], "f_b1": sig["f_b1"],
                 "f_b2": sig["f_b2"], "v_tilde": sig["v_t"], "rbf_out": f_hat,
                 "W_norm": float(np.linalg.norm(self.W_hat)), "guard": 0.0}
        return wrench, extra

