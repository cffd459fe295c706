"""State estimate for noisy and slow odometry (issue 14): predict on the nominal model, correct per axis.

Between the odometry and the law (docs/control-law.md, "Noisy and slow odometry"). The estimate
x_hat = (eta_hat, nu_hat) is carried from tick to tick on the law's own nominal model, the one the
observer (18)-(19) integrates, with the estimator's own disturbance state d_e:

    eta_dot = J(eta) nu                                           eq. (1)-(2) (Fossen 2.18, 2.28)
    nu_dot  = [M1^-1 (tau1 - n1); M2^-1 (tau2 - n2)] + d_e        eq. (4)
    tau     = the allocated wrench B f through the thrusters' first-order lag (time constant T)

(one Heun step per tick, the wrench the mean of the lagged one over the tick). At each odometry sample
(time t_s, possibly older than now: latency) it is corrected per axis by the gains of a Kalman filter of
x = (position, velocity, disturbance acceleration), y = (position, velocity):

    P^- = F P F^T + Q,   F = [[1, h, h^2/2], [0, 1, h], [0, 0, 1]]        (h: the sample interval)
    Q   = q_a (white acceleration on v) + q_d (random walk of d), K = P^- H^T (H P^- H^T + R)^-1,
    P   = (I - K H) P^-,   H = [I_2 0],   R = diag(sigma_p^2, sigma_v^2)  (the noise figures of [estimator])

on the translational axes (NED position, velocity rotated by R(Theta)) and on the rotational ones
(Euler angles, rates through T(Theta)); the three axes of each group share P (same figures), so two 3x3
recursions per sample. At a regular sample rate P converges to the discrete Riccati solution (the
steady-state gain); after an outage P has grown and the first samples pull the estimate in fast. A late
sample is compared with the estimate stored for its time t_s (history rows) and the correction carried to
now on F. The correction enters the law's estimate through a first-order lag (correction_spread_s), so
the law sees smooth increments, not a white jump per sample.

The kernels are plain float functions in the numba subset (as tracking/blf_float.py), so they run on
rtd's tick without numpy; `OdometryEstimator` holds their buffers, `EstimatingController` puts one in
front of any law. Pure math: no I/O, no clocks.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vehicle.dynamics import model_constants, n_terms_f

from .blf_float import wrap_angle_f as wrap_f
from .jit import JIT_ACTIVE, maybe_njit
from .latency import theta_bounds


# ---- layout of the estimator's state buffer E -------------------------------------------------------
E_STARTED = 0        # 1.0 once a sample initialised the estimate
E_T = 1              # time of the estimate
E_ETA = 2            # eta_hat (6)
E_NU = 8             # nu_hat (6)
E_TAU = 14           # the lagged wrench now (6)
E_TAU_C = 20         # the commanded (allocated) wrench the lag tends to (6)
E_D = 26             # the estimate's disturbance acceleration d (6): body [linear; angular]
E_PT = 32            # translational covariance (6: p00 p01 p02 p11 p12 p22)
E_PR = 38            # rotational covariance (6)
E_TS = 44            # time of the last sample used
E_HEAD = 45          # index of the newest history row
E_ROWS = 46          # number of valid history rows
E_PEND = 47          # correction not applied yet (12: eta, nu), spread over correction_spread_s
E_TSR = 59           # time of the last sample of the rotational axes (an AHRS stream faster than the DVL)
E_SIZE = 60

#: which axes a sample corrects (`correct`'s `parts`): position/velocity, attitude/rates, or both
PARTS_TRANSLATION = 1
PARTS_ROTATION = 2
PARTS_ALL = 3

#: the initial variance of the disturbance state: (1 m/s^2)^2, (1 rad/s^2)^2 (the first samples find it)
D0_T = 1.0
D0_R = 1.0

H_WIDTH = 13         # one history row: t, eta_hat (6), nu_hat (6)

# ---- layout of the wrench-effectiveness buffer A (effectiveness_time_s > 0; docs/control-law.md, "Latency")
A_G = 0              # the per-axis gains g_i = 1 + theta_i the prediction uses (6; 1 = the nominal model)
A_P = 6              # the variance of theta_i (6)
A_U = 12             # running integral of the nominal acceleration [M^-1 (tau - n)] (6)
A_TPREV = 18         # time of the previous sample per group (translation, rotation)
A_HAVE = 20          # per group: 0 no sample yet, 1 a previous sample, 2 also a previous interval
A_NU = 22            # the previous sample's body velocity and rates (6)
A_YP = 28            # the previous interval's mean measured acceleration (6)
A_AP = 34            # the previous interval's mean nominal acceleration (6)
A_SIZE = 40
U_WIDTH = 7          # one row of the running-integral ring: t, A_U (6); same rows as the history


@dataclass(frozen=True)
class EstimatorSpec:
    """[estimator]: the odometry pre-filter / state estimate (docs/control-law.md, "Noisy and slow odometry").

    The noise figures are the odometry's white noise (standard deviations); the process densities are the
    nominal model's acceleration error the filter allows for (white, spectral density q = value^2). Lower
    process noise: smoother estimate, slower to follow what the model misses."""
    enabled: bool = False
    position_noise_m: float = 0.01
    attitude_noise_rad: float = 0.002
    velocity_noise_m_s: float = 0.01
    rate_noise_rad_s: float = 0.005
    acceleration_noise_m_s2: float = 0.001          # sqrt(q_a), m/s^2/sqrt(Hz): white, on the velocity
    angular_acceleration_noise_rad_s2: float = 0.02   # sqrt(q_a) of the rotational axes, rad/s^2/sqrt(Hz)
    disturbance_rate_m_s3: float = 0.002            # sqrt(q_d), m/s^3/sqrt(Hz): random walk of d
    angular_disturbance_rate_rad_s3: float = 0.01   # sqrt(q_d) of the rotational axes
    history_s: float = 0.5                          # the oldest sample (latency) corrected in place
    correction_spread_s: float = 0.1                # position/velocity corrections enter over this time constant
    angular_correction_spread_s: float = 0.0        # the same for angles and rates
    effectiveness_time_s: float = 0.0               # online wrench effectiveness (1 + theta_i): memory, s; 0 = off
    model_uncertainty: float = 0.4                  # declared inertia error f: theta_i in [-f/(1+f), f/(1-f)]
    effectiveness_residual: float = 0.1             # the identified effectiveness's error the latency check assumes

    def validate(self):
        for k in ("position_noise_m", "attitude_noise_rad", "velocity_noise_m_s", "rate_noise_rad_s",
                  "acceleration_noise_m_s2", "angular_acceleration_noise_rad_s2", "disturbance_rate_m_s3",
                  "angular_disturbance_rate_rad_s3"):
            v = getattr(self, k)
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"{k}: must be > 0 and finite")
        if not 0 <= self.history_s <= 10.0:
            raise ValueError("history_s: must be in [0, 10]")
        for k in ("correction_spread_s", "angular_correction_spread_s"):
            if not 0 <= getattr(self, k) <= 10.0:
                raise ValueError(f"{k}: must be in [0, 10]")
        if not 0 <= self.effectiveness_time_s <= 1000.0:
            raise ValueError("effectiveness_time_s: must be in [0, 1000]")
        for k in ("model_uncertainty", "effectiveness_residual"):
            if not 0 <= getattr(self, k) < 1:
                raise ValueError(f"{k}: must be in [0, 1)")
        if self.effectiveness_time_s > 0 and self.history_s <= 0:
            raise ValueError("effectiveness_time_s: needs history_s > 0 (the increments between samples)")


# ---- the 3x3 covariance recursion per axis group -------------------------------------------------------
# state per axis x = (position, velocity, disturbance acceleration d), measured y = (position, velocity);
# P is symmetric, stored as (p00, p01, p02, p11, p12, p22)

@maybe_njit
def cov_predict(P, h, qa, qd):
    """P^- = F P F^T + Q over h: F = [[1, h, h^2/2], [0, 1, h], [0, 0, 1]]; Q: white acceleration of
    density qa on the velocity plus a random walk of d of density qd (Fossen 13.3, van Loan)."""
    p00, p01, p02, p11, p12, p22 = P
    h2 = h * h
    # F P
    a00 = p00 + h * p01 + 0.5 * h2 * p02
    a01 = p01 + h * p11 + 0.5 * h2 * p12
    a02 = p02 + h * p12 + 0.5 * h2 * p22
    a11 = p11 + h * p12
    a12 = p12 + h * p22
    a10 = p01 + h * p02
    a20, a21, a22 = p02, p12, p22
    # (F P) F^T
    n00 = a00 + h * a01 + 0.5 * h2 * a02
    n01 = a01 + h * a02
    n02 = a02
    n11 = a11 + h * a12
    n12 = a12
    n22 = a22
    h3, h4, h5 = h2 * h, h2 * h2, h2 * h2 * h
    return (n00 + qa * h3 / 3.0 + qd * h5 / 20.0, n01 + qa * h2 / 2.0 + qd * h4 / 8.0, n02 + qd * h3 / 6.0,
            n11 + qa * h + qd * h3 / 3.0, n12 + qd * h2 / 2.0, n22 + qd * h)


@maybe_njit
def cov_update(P, r0, r1):
    """K = P H^T (H P H^T + R)^-1, P+ = P - K H P with H = [[1, 0, 0], [0, 1, 0]], R = diag(r0, r1):
    ((k00, k01, k10, k11, k20, k21), P+)."""
    p00, p01, p02, p11, p12, p22 = P
    s00, s01, s11 = p00 + r0, p01, p11 + r1
    det = s00 * s11 - s01 * s01
    i00, i01, i11 = s11 / det, -s01 / det, s00 / det
    k00, k01 = p00 * i00 + p01 * i01, p00 * i01 + p01 * i11
    k10, k11 = p01 * i00 + p11 * i01, p01 * i01 + p11 * i11
    k20, k21 = p02 * i00 + p12 * i01, p02 * i01 + p12 * i11
    return ((k00, k01, k10, k11, k20, k21),
            (p00 - k00 * p00 - k01 * p01, p01 - k00 * p01 - k01 * p11, p02 - k00 * p02 - k01 * p12,
             p11 - k10 * p01 - k11 * p11, p12 - k10 * p02 - k11 * p12, p22 - k20 * p02 - k21 * p12))


def steady_state(h: float, qa: float, qd: float, r0: float, r1: float, n_max: int = 200000,
                 tol: float = 1e-13):
    """The recursion's fixed point at sample interval h (the discrete Riccati solution, update form):
    (P+ (6), K (6)). Construction-time helper (docs, tests)."""
    P = (r0, 0.0, 0.0, r1, 0.0, D0_T)
    K = (0.0,) * 6
    for _ in range(n_max):
        K, Pn = cov_update(cov_predict(P, h, qa, qd), r0, r1)
        done = all(abs(a - b) <= tol * max(abs(a), 1e-300) for a, b in zip(Pn, P))
        P = Pn
        if done:
            break
    return P, K


# ---- the nominal model ---------------------------------------------------------------------------------


@maybe_njit
def model_derivative(MC, MI, e0, e1, e2, e3, e4, e5, u, v, w, p, q, r, tau, d, g):
    """(eta_dot, nu_dot) of the nominal model: J(eta) nu (Fossen 2.18, 2.28) and
    g_i [M1^-1 (tau1 - n1); M2^-1 (tau2 - n2)]_i + d_i (eq. (4)); MI: M1^-1 then M2^-1, 9 each, row-major;
    g: the per-axis wrench effectiveness 1 + theta_i (all 1: the nominal model)."""
    cph, sph = math.cos(e3), math.sin(e3)
    cth, sth = math.cos(e4), math.sin(e4)
    cps, sps = math.cos(e5), math.sin(e5)
    x_dot = cps * cth * u + (cps * sth * sph - sps * cph) * v + (cps * sth * cph + sps * sph) * w
    y_dot = sps * cth * u + (sps * sth * sph + cps * cph) * v + (sps * sth * cph - cps * sph) * w
    z_dot = -sth * u + cth * sph * v + cth * cph * w
    tth = sth / cth
    phi_dot = p + sph * tth * q + cph * tth * r
    theta_dot = cph * q - sph * r
    psi_dot = (sph * q + cph * r) / cth
    n0, n1, n2, n3, n4, n5 = n_terms_f(MC, e3, e4, u, v, w, p, q, r, 0.0, 0.0, 0.0)
    a0, a1, a2 = tau[0] - n0, tau[1] - n1, tau[2] - n2
    b0, b1, b2 = tau[3] - n3, tau[4] - n4, tau[5] - n5
    return (x_dot, y_dot, z_dot, phi_dot, theta_dot, psi_dot,
            g[0] * (MI[0] * a0 + MI[1] * a1 + MI[2] * a2) + d[0],
            g[1] * (MI[3] * a0 + MI[4] * a1 + MI[5] * a2) + d[1],
            g[2] * (MI[6] * a0 + MI[7] * a1 + MI[8] * a2) + d[2],
            g[3] * (MI[9] * b0 + MI[10] * b1 + MI[11] * b2) + d[3],
            g[4] * (MI[12] * b0 + MI[13] * b1 + MI[14] * b2) + d[4],
            g[5] * (MI[15] * b0 + MI[16] * b1 + MI[17] * b2) + d[5])


@maybe_njit
def predict_step(E, h, MC, MI, T, W, A):
    """Carry the estimate in E over h on the nominal model (one Heun step; the wrench the mean of the
    lagged one over h: f(s) = f_c + (f_0 - f_c) e^{-s/T}, mean f_c + (f_0 - f_c) T/h (1 - e^{-h/T}),
    T = 0: no lag). W: a 6-float scratch buffer. A: the effectiveness buffer (A_*): its gains scale the
    model's wrench response, and the step's nominal velocity increment int [M^-1 (tau - n)] ds is added
    to its running integral A[A_U:]."""
    if h <= 0.0:
        return
    keep = math.exp(-h / T) if T > 0.0 else 0.0
    mean = (T / h) * (1.0 - keep) if T > 0.0 else 0.0
    for i in range(6):
        c = E[E_TAU_C + i]
        f0 = E[E_TAU + i]
        W[i] = c + (f0 - c) * mean
        E[E_TAU + i] = c + (f0 - c) * keep
    d = (E[E_D], E[E_D + 1], E[E_D + 2], E[E_D + 3], E[E_D + 4], E[E_D + 5])
    x0, x1, x2, x3, x4, x5 = E[E_ETA], E[E_ETA + 1], E[E_ETA + 2], E[E_ETA + 3], E[E_ETA + 4], E[E_ETA + 5]
    v0, v1, v2, v3, v4, v5 = E[E_NU], E[E_NU + 1], E[E_NU + 2], E[E_NU + 3], E[E_NU + 4], E[E_NU + 5]
    g = (A[A_G], A[A_G + 1], A[A_G + 2], A[A_G + 3], A[A_G + 4], A[A_G + 5])
    k = model_derivative(MC, MI, x0, x1, x2, x3, x4, x5, v0, v1, v2, v3, v4, v5, W, d, g)
    m = model_derivative(MC, MI, x0 + h * k[0], x1 + h * k[1], x2 + h * k[2], x3 + h * k[3],
                         x4 + h * k[4], x5 + h * k[5], v0 + h * k[6], v1 + h * k[7], v2 + h * k[8],
                         v3 + h * k[9], v4 + h * k[10], v5 + h * k[11], W, d, g)
    hh = 0.5 * h
    for i in range(6):
        E[E_ETA + i] = E[E_ETA + i] + hh * (k[i] + m[i])
        inc = hh * (k[6 + i] + m[6 + i])
        E[E_NU + i] = E[E_NU + i] + inc
        A[A_U + i] = A[A_U + i] + (inc - h * d[i]) / g[i]
    E[E_ETA + 5] = wrap_f(E[E_ETA + 5])
    E[E_T] = E[E_T] + h


@maybe_njit
def spread_step(E, h, tau_s, tau_r):
    """Apply the share 1 - e^{-h/tau} of the pending correction (all of it for tau = 0; tau_s: position
    and velocity, tau_r: angles and rates); what stays pending is carried over h on the model's F
    (position += h R dv, angles += h T dw) first."""
    if h > 0.0:
        R = _rot(E[E_ETA + 3], E[E_ETA + 4], E[E_ETA + 5])
        cph, sph = math.cos(E[E_ETA + 3]), math.sin(E[E_ETA + 3])
        cth, sth = math.cos(E[E_ETA + 4]), math.sin(E[E_ETA + 4])
        tth = sth / cth
        Tm = (1.0, sph * tth, cph * tth, 0.0, cph, -sph, 0.0, sph / cth, cph / cth)
        P = E_PEND
        for i in range(3):
            E[P + i] = E[P + i] + h * (R[3 * i] * E[P + 6] + R[3 * i + 1] * E[P + 7] + R[3 * i + 2] * E[P + 8])
            E[P + 3 + i] = E[P + 3 + i] + h * (Tm[3 * i] * E[P + 9] + Tm[3 * i + 1] * E[P + 10]
                                               + Tm[3 * i + 2] * E[P + 11])
    share = 1.0 - math.exp(-h / tau_s) if tau_s > 0.0 else 1.0
    share_r = 1.0 - math.exp(-h / tau_r) if tau_r > 0.0 else 1.0
    for i in range(12):
        c = (share_r if (3 <= i < 6 or i >= 9) else share) * E[E_PEND + i]
        E[E_ETA + i] = E[E_ETA + i] + c
        E[E_PEND + i] = E[E_PEND + i] - c
    E[E_ETA + 5] = wrap_f(E[E_ETA + 5])


@maybe_njit
def push_history(E, H, n_rows):
    """Store (t, eta_hat, nu_hat) with the pending correction as the newest row of the ring H (n_rows rows
    of H_WIDTH)."""
    if n_rows <= 0:
        return
    head = (int(E[E_HEAD]) + 1) % n_rows
    o = head * H_WIDTH
    H[o] = E[E_T]
    for i in range(12):
        H[o + 1 + i] = E[E_ETA + i] + E[E_PEND + i]
    E[E_HEAD] = float(head)
    E[E_ROWS] = float(min(int(E[E_ROWS]) + 1, n_rows))


@maybe_njit
def _rot(phi, theta, psi):
    cph, sph = math.cos(phi), math.sin(phi)
    cth, sth = math.cos(theta), math.sin(theta)
    cps, sps = math.cos(psi), math.sin(psi)
    return (cps * cth, cps * sth * sph - sps * cph, cps * sth * cph + sps * sph,
            sps * cth, sps * sth * sph + cps * cph, sps * sth * cph - cps * sph,
            -sth, cth * sph, cth * cph)


@maybe_njit
def _apply(X, o, dp, dv, dd, da, dw, dr, tau, R, Tm):
    """Add the correction (dp NED; dv, dd body; da Euler angles; dw, dr body rates) carried over tau on
    the model's F to the 12 floats X[o:o+12] = (eta, nu): v += tau dd, p += tau R (dv + tau/2 dd),
    and the same for the angles through T(Theta)."""
    t2 = 0.5 * tau * tau
    for i in range(3):
        X[o + i] = X[o + i] + dp[i] + (R[3 * i] * (tau * dv[0] + t2 * dd[0]) + R[3 * i + 1] * (tau * dv[1] + t2 * dd[1])
                                       + R[3 * i + 2] * (tau * dv[2] + t2 * dd[2]))
        X[o + 3 + i] = X[o + 3 + i] + da[i] + (Tm[3 * i] * (tau * dw[0] + t2 * dr[0])
                                               + Tm[3 * i + 1] * (tau * dw[1] + t2 * dr[1])
                                               + Tm[3 * i + 2] * (tau * dw[2] + t2 * dr[2]))
        X[o + 6 + i] = X[o + 6 + i] + dv[i] + tau * dd[i]
        X[o + 9 + i] = X[o + 9 + i] + dw[i] + tau * dr[i]
    X[o + 5] = wrap_f(X[o + 5])


@maybe_njit
def _gain_apply(K, M, e):
    """(K e per axis, mapped): e = (innovation a (3), innovation b in the axis frame (3)); returns the
    three corrections (row 0, 1, 2 of K) with rows 1 and 2 mapped by M (3x3 row-major: axis -> state frame)."""
    k00, k01, k10, k11, k20, k21 = K
    c0 = (k00 * e[0] + k01 * e[3], k00 * e[1] + k01 * e[4], k00 * e[2] + k01 * e[5])
    a1 = (k10 * e[0] + k11 * e[3], k10 * e[1] + k11 * e[4], k10 * e[2] + k11 * e[5])
    a2 = (k20 * e[0] + k21 * e[3], k20 * e[1] + k21 * e[4], k20 * e[2] + k21 * e[5])
    c1 = (M[0] * a1[0] + M[1] * a1[1] + M[2] * a1[2], M[3] * a1[0] + M[4] * a1[1] + M[5] * a1[2],
          M[6] * a1[0] + M[7] * a1[1] + M[8] * a1[2])
    c2 = (M[0] * a2[0] + M[1] * a2[1] + M[2] * a2[2], M[3] * a2[0] + M[4] * a2[1] + M[5] * a2[2],
          M[6] * a2[0] + M[7] * a2[1] + M[8] * a2[2])
    return c0, c1, c2



@maybe_njit
def correct_group(E, at_p, at_ts, ts, qa, qd, r1, r2):
    """One axis group's covariance at a sample taken at ts: predicted from the group's own last sample time
    E[at_ts] (never backwards), updated with the noise variances r1, r2, written back at E[at_p:at_p + 6];
    returns the group's gain (k00, k01, k10, k11, k20, k21)."""
    h = ts - E[at_ts]
    if h < 0.0:
        h = 0.0
    P = (E[at_p], E[at_p + 1], E[at_p + 2], E[at_p + 3], E[at_p + 4], E[at_p + 5])
    K, P = cov_update(cov_predict(P, h, qa, qd), r1, r2)
    for i in range(6):
        E[at_p + i] = P[i]
    if ts > E[at_ts]:
        E[at_ts] = ts
    return K

@maybe_njit
def correct(E, H, n_rows, ts, eta_m, nu_m, rp, rv, ra, rw, qat, qdt, qar, qdr, parts=3):
    """The correction by the sample (ts, eta_m, nu_m): innovations against the estimate stored for ts
    (the newest history row at or before ts; the oldest when ts is older), per-axis Kalman gains from the
    covariance recursion over the interval since the last sample, the correction carried to now and to
    the history rows after ts. rp, rv, ra, rw: noise variances; qa*, qd*: process densities. parts: the
    axes the sample carries (PARTS_*: a DVL fix corrects position and velocity, an AHRS/INS sample the
    attitude and rates, each group's covariance predicted over the interval since its own last sample).
    Returns the translational gain (k00, k01, k10, k11, k20, k21)."""
    do_t = (parts & 1) != 0
    do_r = (parts & 2) != 0
    KT = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    KR = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    if do_t:
        KT = correct_group(E, E_PT, E_TS, ts, qat, qdt, rp, rv)
    if do_r:
        KR = correct_group(E, E_PR, E_TSR, ts, qar, qdr, ra, rw)
    # the estimate at ts
    rows = int(E[E_ROWS])
    head = int(E[E_HEAD])
    j = -1
    oldest = -1
    for back in range(rows):
        r = (head - back) % n_rows
        oldest = r
        if H[r * H_WIDTH] <= ts + 1e-9:
            j = r
            break
    if j < 0:
        j = oldest
    if j < 0:                                   # no history (history_s = 0): the estimate now
        t_ref = E[E_T]
        x = (E[E_ETA] + E[E_PEND], E[E_ETA + 1] + E[E_PEND + 1], E[E_ETA + 2] + E[E_PEND + 2],
             E[E_ETA + 3] + E[E_PEND + 3], E[E_ETA + 4] + E[E_PEND + 4], E[E_ETA + 5] + E[E_PEND + 5],
             E[E_NU] + E[E_PEND + 6], E[E_NU + 1] + E[E_PEND + 7], E[E_NU + 2] + E[E_PEND + 8],
             E[E_NU + 3] + E[E_PEND + 9], E[E_NU + 4] + E[E_PEND + 10], E[E_NU + 5] + E[E_PEND + 11])
    else:
        o = j * H_WIDTH
        t_ref = H[o]
        x = (H[o + 1], H[o + 2], H[o + 3], H[o + 4], H[o + 5], H[o + 6],
             H[o + 7], H[o + 8], H[o + 9], H[o + 10], H[o + 11], H[o + 12])
    R = _rot(x[3], x[4], x[5])
    cph, sph = math.cos(x[3]), math.sin(x[3])
    cth, sth = math.cos(x[4]), math.sin(x[4])
    tth = sth / cth
    # T(Theta) (Fossen 2.29) and its inverse
    Tm = (1.0, sph * tth, cph * tth, 0.0, cph, -sph, 0.0, sph / cth, cph / cth)
    Ti = (1.0, 0.0, -sth, 0.0, cph, sph * cth, 0.0, -sph, cph * cth)
    Rt = (R[0], R[3], R[6], R[1], R[4], R[7], R[2], R[5], R[8])
    ev = (nu_m[0] - x[6], nu_m[1] - x[7], nu_m[2] - x[8])
    ew = (nu_m[3] - x[9], nu_m[4] - x[10], nu_m[5] - x[11])
    # per axis in NED (the velocity innovation R e_v), the velocity and d parts back to the body (R^T)
    et = (eta_m[0] - x[0], eta_m[1] - x[1], eta_m[2] - x[2],
          R[0] * ev[0] + R[1] * ev[1] + R[2] * ev[2], R[3] * ev[0] + R[4] * ev[1] + R[5] * ev[2],
          R[6] * ev[0] + R[7] * ev[1] + R[8] * ev[2])
    dp, dv, dd = _gain_apply(KT, Rt, et)
    # per Euler angle (the rate innovation T e_w), the rate and d parts back to body rates (T^-1)
    er = (wrap_f(eta_m[3] - x[3]), wrap_f(eta_m[4] - x[4]), wrap_f(eta_m[5] - x[5]),
          Tm[0] * ew[0] + Tm[1] * ew[1] + Tm[2] * ew[2], Tm[3] * ew[0] + Tm[4] * ew[1] + Tm[5] * ew[2],
          Tm[6] * ew[0] + Tm[7] * ew[1] + Tm[8] * ew[2])
    da, dw, dr = _gain_apply(KR, Ti, er)
    # carried to now and to the rows from the one used on
    _apply(E, E_PEND, dp, dv, dd, da, dw, dr, E[E_T] - t_ref, R, Tm)     # applied by spread_step
    for i in range(3):
        E[E_D + i] = E[E_D + i] + dd[i]
        E[E_D + 3 + i] = E[E_D + 3 + i] + dr[i]
    if j >= 0:
        for back in range(rows):
            r = (head - back) % n_rows
            tr = H[r * H_WIDTH]
            if tr < t_ref - 1e-12:
                break
            _apply(H, r * H_WIDTH + 1, dp, dv, dd, da, dw, dr, tr - t_ref, R, Tm)
    return KT


# ---- online wrench effectiveness (ours; docs/control-law.md, "Latency") -------------------------------
# The prediction over the latency window gives the law the response to its own recent commands on the
# nominal inertia; the plant's differs by theta = M_t^-1 M_n - I (per axis). Over the interval between two
# samples of a group (length h, body velocity or rates nu_m) the mean measured acceleration is
#     y = (nu_m(t_1) - nu_m(t_0)) / h = (1 + theta_i) a_i + b_i + noise,   a_i = (1/h) int [M^-1 (tau - n)]_i ds
# (eq. (4) on the plant; b_i the slow rest: current, tau_ed, damping error, which the law's command
# mostly cancels, so a_i is dominated by -b_i). The difference of two consecutive intervals removes b_i:
#     (y_k - y_{k-1}) - (a_k - a_{k-1}) = theta_i (a_k - a_{k-1}) + noise,
# a scalar regression per axis solved by recursive least squares with exponential forgetting. Roll and
# pitch keep g = 1: the law commands no moment there (their nominal acceleration is the restoring
# moment, and what the block-diagonal M1, M2 of eq. (4) drop, the m r_g coupling, is no effectiveness).

@maybe_njit
def ident_reset(A, pg0):
    """Gains 1 (the nominal model), variance pg0, no previous sample."""
    for i in range(A_SIZE):
        A[i] = 0.0
    for i in range(6):
        A[A_G + i] = 1.0
        A[A_P + i] = pg0


@maybe_njit
def ident_push(E, A, UH, n_rows):
    """Store (t, running integral) as the row of the ring UH the history row just pushed uses."""
    if n_rows <= 0:
        return
    o = int(E[E_HEAD]) * U_WIDTH
    UH[o] = E[E_T]
    for i in range(6):
        UH[o + 1 + i] = A[A_U + i]


@maybe_njit
def ident_integral_at(E, UH, n_rows, t):
    """The running integral of the newest ring row at or before t: (found, row offset)."""
    rows = int(E[E_ROWS])
    head = int(E[E_HEAD])
    for back in range(rows):
        r = (head - back) % n_rows
        if UH[r * U_WIDTH] <= t + 1e-9:
            return True, r * U_WIDTH
    return False, 0


@maybe_njit
def ident_update(E, A, UH, n_rows, ts, nu_m, parts, r_t, r_r, tau_f, lo, hi, pg0):
    """The regression step of each group the sample at ts carries (PARTS_*): the interval from the
    group's previous sample (when the ring still holds its time) to this one gives (y, a) per axis; with
    the previous interval's (y', a'),
        phi = a - a',  z = (y - y') - phi,  K = P phi / (r + P phi^2),  theta += K (z - theta phi),
        P = (1 - K phi) P / lambda,  lambda = e^{-h / tau_f}
    with theta clamped to [lo, hi] and P to pg0 (no wind-up without excitation). r_t, r_r: the noise
    variance taken for a velocity, a rate sample; the caller passes twice the figure's sigma^2, a factor-2
    margin (z's noise is 6 sigma^2 / h^2 for equal intervals; the update takes 6 r / h^2)."""
    for grp in range(2):
        if (parts & (grp + 1)) == 0:
            continue
        base = 3 * grp
        have = A[A_HAVE + grp]
        nxt = 1.0
        if have != 0.0 and ts > A[A_TPREV + grp] + 1e-9:
            ok0, o0 = ident_integral_at(E, UH, n_rows, A[A_TPREV + grp])
            ok1, o1 = ident_integral_at(E, UH, n_rows, ts)
            if ok0 and ok1 and o0 != o1:
                h = ts - A[A_TPREV + grp]
                lam = math.exp(-h / tau_f)
                r = 6.0 * (r_t if grp == 0 else r_r) / (h * h)
                for j in range(3):
                    i = base + j
                    if i == 3 or i == 4:        # roll, pitch: not commanded (the restoring moment only)
                        continue
                    a = (UH[o1 + 1 + i] - UH[o0 + 1 + i]) / h
                    y = (nu_m[i] - A[A_NU + i]) / h
                    if have == 2.0:
                        phi = a - A[A_AP + i]
                        z = (y - A[A_YP + i]) - phi
                        P = A[A_P + i]
                        k = P * phi / (r + P * phi * phi)
                        th = A[A_G + i] - 1.0
                        th = min(max(th + k * (z - th * phi), lo), hi)
                        A[A_G + i] = 1.0 + th
                        A[A_P + i] = min((1.0 - k * phi) * P / lam, pg0)
                    A[A_YP + i] = y
                    A[A_AP + i] = a
                nxt = 2.0
        for j in range(3):
            A[A_NU + base + j] = nu_m[base + j]
        A[A_TPREV + grp] = ts
        A[A_HAVE + grp] = nxt


def _buffer(size: int):
    return np.zeros(size) if JIT_ACTIVE else [0.0] * size


class OdometryEstimator:
    """The estimate between odometry and law. Per control tick: `advance(t)`; on a sample
    `sample(t_s, eta_m, nu_m)`; the law runs on `state()`; then `applied(tau)` with the allocated
    wrench (the model's input from now on). `model`: vehicle.dynamics.Model /
    FastModel of the law (its M1^-1, M2^-1, vehicle file); `period`: the control period (history rows)."""

    def __init__(self, spec: EstimatorSpec, model, period: float):
        self.spec = spec
        p = model.p
        mc = model_constants(p)
        self._MC = mc if JIT_ACTIVE else mc.tolist()
        MI = [float(x) for x in np.asarray(model.M1_inv, float).ravel()] + \
             [float(x) for x in np.asarray(model.M2_inv, float).ravel()]
        self._MI = np.array(MI) if JIT_ACTIVE else tuple(MI)
        self._T = float(p.thrusters.time_constant_s)
        self._var = (spec.position_noise_m ** 2, spec.velocity_noise_m_s ** 2, spec.attitude_noise_rad ** 2,
                     spec.rate_noise_rad_s ** 2)
        self._q = (spec.acceleration_noise_m_s2 ** 2, spec.disturbance_rate_m_s3 ** 2,
                   spec.angular_acceleration_noise_rad_s2 ** 2, spec.angular_disturbance_rate_rad_s3 ** 2)
        self.n_rows = int(math.ceil(spec.history_s / float(period))) + 2 if spec.history_s > 0 else 0
        self._W = _buffer(6)
        self._ident = spec.effectiveness_time_s > 0
        self._theta_lo, self._theta_hi = theta_bounds(spec.model_uncertainty)
        self.reset()

    def reset(self) -> None:
        """Forget the estimate: the next sample starts it."""
        self.E = _buffer(E_SIZE)
        self.H = _buffer(max(self.n_rows, 1) * H_WIDTH)
        self.E[E_HEAD] = -1.0
        self.gain = (0.0,) * 6
        self.A = _buffer(A_SIZE)
        self.UH = _buffer(max(self.n_rows, 1) * U_WIDTH)
        ident_reset(self.A, max(self._theta_lo ** 2, self._theta_hi ** 2))

    @property
    def started(self) -> bool:
        return self.E[E_STARTED] != 0.0

    @property
    def t(self) -> float:
        return float(self.E[E_T])

    def advance(self, t: float) -> None:
        """Carry the estimate to t on the nominal model and remember it for late samples."""
        if not self.started:
            return
        h = float(t) - self.E[E_T]
        predict_step(self.E, h, self._MC, self._MI, self._T, self._W, self.A)
        spread_step(self.E, h, self.spec.correction_spread_s, self.spec.angular_correction_spread_s)
        self.E[E_T] = float(t)
        push_history(self.E, self.H, self.n_rows)
        ident_push(self.E, self.A, self.UH, self.n_rows)

    def sample(self, t_s: float, eta_m, nu_m, parts: int = PARTS_ALL) -> None:
        """Correct by the odometry sample taken at t_s (<= the estimate's time). parts: the axes it
        carries (PARTS_TRANSLATION: a DVL fix, position and velocity; PARTS_ROTATION: an AHRS sample,
        attitude and rates; the other entries of eta_m, nu_m are not read). The first sample starts the
        estimate whole (attitude and position both)."""
        et = tuple(float(x) for x in eta_m)
        nt = tuple(float(x) for x in nu_m)
        E = self.E
        if not self.started:
            E[E_STARTED], E[E_T], E[E_TS], E[E_TSR] = 1.0, float(t_s), float(t_s), float(t_s)
            for i in range(6):
                E[E_ETA + i], E[E_NU + i] = et[i], nt[i]
            rp, rv, ra, rw = self._var
            for i, v in enumerate((rp, 0.0, 0.0, rv, 0.0, D0_T)):
                E[E_PT + i] = v
            for i, v in enumerate((ra, 0.0, 0.0, rw, 0.0, D0_R)):
                E[E_PR + i] = v
            push_history(E, self.H, self.n_rows)
            ident_push(E, self.A, self.UH, self.n_rows)
            if self._ident:
                self._identify(float(t_s), nt, PARTS_ALL)
            return
        rp, rv, ra, rw = self._var
        qat, qdt, qar, qdr = self._q
        k = correct(E, self.H, self.n_rows, float(t_s), et, nt, rp, rv, ra, rw, qat, qdt, qar, qdr, int(parts))
        if parts & PARTS_TRANSLATION:
            self.gain = k
        if self._ident:
            self._identify(float(t_s), nt, int(parts))
        if self.spec.correction_spread_s == 0.0 or self.spec.angular_correction_spread_s == 0.0:
            spread_step(E, 0.0, self.spec.correction_spread_s, self.spec.angular_correction_spread_s)  # all now

    def _identify(self, t_s: float, nu_m, parts: int) -> None:
        rp, rv, ra, rw = self._var
        ident_update(self.E, self.A, self.UH, self.n_rows, t_s, nu_m, parts, 2.0 * rv, 2.0 * rw,
                     self.spec.effectiveness_time_s, self._theta_lo, self._theta_hi,
                     max(self._theta_lo ** 2, self._theta_hi ** 2))

    def effectiveness(self):
        """The per-axis wrench effectiveness 1 + theta_i the prediction uses (6; all 1 when off)."""
        return np.array(self.A[A_G:A_G + 6], dtype=float)

    def applied(self, tau) -> None:
        """The wrench allocated at this tick: the thrusters' target from now on."""
        E = self.E
        for i in range(6):
            E[E_TAU_C + i] = float(tau[i])

    def disturbance(self):
        """The estimate's disturbance acceleration d (6, body [linear; angular])."""
        return np.array(self.E[E_D:E_D + 6], dtype=float)

    def state(self, pending: bool = False):
        """(eta_hat, nu_hat) as numpy arrays: what the law gets; pending=True: with the correction that
        has not entered yet (correction_spread_s)."""
        E = self.E
        eta = np.array(E[E_ETA:E_ETA + 6], dtype=float)
        nu = np.array(E[E_NU:E_NU + 6], dtype=float)
        if pending:
            eta = eta + np.array(E[E_PEND:E_PEND + 6], dtype=float)
            nu = nu + np.array(E[E_PEND + 6:E_PEND + 12], dtype=float)
        return eta, nu

    def covariances(self):
        """(translational, rotational) covariance (p00, p01, p02, p11, p12, p22) after the last sample."""
        E = self.E
        return tuple(float(x) for x in E[E_PT:E_PT + 6]), tuple(float(x) for x in E[E_PR:E_PR + 6])


class EstimatingController:
    """A law behind an OdometryEstimator: `step(t, eta, nu)` takes a sample (a repeat of the last one is
    no new sample: prediction only, as a wall-clock tick of rtd between ODOMETRY messages), runs the law
    on the estimate and feeds the estimator the law's allocated wrench. `step_sample` is the same tick with the sample's own time (latency, slow odometry). Every
    other attribute is the law's (reference, report, request_switch, ...); reset() resets both."""

    def __init__(self, ctrl, spec: EstimatorSpec):
        self.ctrl = ctrl
        self.estimator = OdometryEstimator(spec, ctrl.model, ctrl.period)
        self._last = None

    def __getattr__(self, name):
        return getattr(self.ctrl, name)

    def reset(self):
        self.ctrl.reset()
        self.estimator.reset()
        self._last = None

    def step(self, t, eta, nu):
        sample = (tuple(float(x) for x in eta), tuple(float(x) for x in nu))
        fresh = sample != self._last
        self._last = sample
        return self.step_sample(t, fresh, t, eta, nu)

    def step_sample(self, t, fresh, t_s, eta_m, nu_m, attitude=None):
        """One tick. attitude: None (the sample carries every axis) or (fresh_a, t_a) of an attitude/rate
        stream of its own (AHRS/INS): then eta_m[3:], nu_m[3:] are its sample taken at t_a and correct
        the rotational axes when fresh_a, and eta_m[:3], nu_m[:3] (position/velocity, taken at t_s)
        the translational ones when fresh."""
        est = self.estimator
        est.advance(t)
        if eta_m is not None:
            if attitude is None:
                if fresh:
                    est.sample(t_s, eta_m, nu_m)
            else:
                fresh_a, t_a = attitude
                if fresh_a and (est.started or not fresh):
                    est.sample(t_a, eta_m, nu_m, PARTS_ROTATION if est.started else PARTS_ALL)
                if fresh:
                    est.sample(t_s, eta_m, nu_m, PARTS_TRANSLATION if est.started else PARTS_ALL)
            if est.t < t:
                est.advance(t)
        eta_e, nu_e = est.state()
        out = self.ctrl.step(t, eta_e, nu_e)
        est.applied(out.achieved)
        return out


# ---- position outage: the translational covariance without samples (rtd's position-variance fail-safe) ---
# While no position sample arrives the estimate is the model's prediction and its translational covariance
# grows as P(T) = F(T) P F(T)^T + Q(T) (`cov_predict` over the whole gap T: F and Q of the white-acceleration
# / random-walk model compose exactly, so one step of T equals many small ones). Per axis
#
#     P_00(T) = a^T P a + q_a T^3/3 + q_d T^5/20,   a = (1, T, T^2/2)
#
# (docs/daemon.md, "Position outage"). rtd declares the position lost when 3 sqrt(P_00(T)) exceeds a limit;
# the outage a configuration allows is the T where that happens from the steady state (P just after a
# sample at the configured rate, `steady_state`).

def position_sigma3(P, age: float, qa: float, qd: float) -> float:
    """3 sqrt(P_00) of the translational covariance P (after a sample) carried `age` s without one."""
    return 3.0 * math.sqrt(max(0.0, cov_predict(P, max(0.0, float(age)), qa, qd)[0]))


def shell_margin(rho_inf1: float, eps_1b: float) -> float:
    """The final shell's margin around its centre: min(rho_inf1 - r_c, r_c - sqrt(eps_1b)) with
    r_c = sqrt((rho_inf1^2 + eps_1b) / 2), where V1 is smallest and the steady distance sits (0.412 m with
    Table I; the paper scenario's steady max 0.413 m): 0.088 m with Table I (the outer side)."""
    r_c = math.sqrt(0.5 * (rho_inf1 * rho_inf1 + eps_1b))
    return min(rho_inf1 - r_c, r_c - math.sqrt(eps_1b))


def outage_allowance(spec: EstimatorSpec, rate_hz: float, limit_m: float, t_max: float = 3600.0) -> float:
    """How long a position outage, from the steady state of position samples at `rate_hz`, keeps
    3 sqrt(P_00) <= `limit_m` (s; 0 when the steady state itself is above it, `t_max` when never reached).
    The first crossing: P_00(T) is scanned on a grid (it can dip first when the position and velocity
    errors are anti-correlated), then bisected."""
    qa, qd = spec.acceleration_noise_m_s2 ** 2, spec.disturbance_rate_m_s3 ** 2
    P, _ = steady_state(1.0 / float(rate_hz), qa, qd, spec.position_noise_m ** 2, spec.velocity_noise_m_s ** 2,
                        n_max=20000, tol=1e-10)
    if position_sigma3(P, 0.0, qa, qd) > limit_m:
        return 0.0
    lo, step = 0.0, 0.01
    while lo < t_max:
        hi = min(lo + step, t_max)
        if position_sigma3(P, hi, qa, qd) > limit_m:
            for _ in range(60):
                mid = 0.5 * (lo + hi)
                if position_sigma3(P, mid, qa, qd) > limit_m:
                    hi = mid
                else:
                    lo = mid
            return lo
        lo, step = hi, step * 1.1
    return t_max


class PositionCovariance:
    """The estimator's translational covariance recursion on its own (the same `cov_predict` /
    `cov_update` over the same figures as `OdometryEstimator`, started from the same P): fed with the times
    of the position samples, it gives 3 sqrt(P_00) at any later time. rtd keeps one beside the law, so the
    outage rule also runs while the law does not (fail-safe, disarmed) and clears on the first sample."""

    def __init__(self, spec: EstimatorSpec):
        self.qa, self.qd = spec.acceleration_noise_m_s2 ** 2, spec.disturbance_rate_m_s3 ** 2
        self.r0, self.r1 = spec.position_noise_m ** 2, spec.velocity_noise_m_s ** 2
        self.P = (self.r0, 0.0, 0.0, self.r1, 0.0, D0_T)
        self.t: float | None = None         # time of the last sample (the caller's clock, s)

    def sample(self, t: float) -> None:
        """A position sample taken at t (an older one than the last is taken at the last's time)."""
        t = float(t)
        if self.t is None:
            self.t = t
            return
        h = max(0.0, t - self.t)
        _, self.P = cov_update(cov_predict(self.P, h, self.qa, self.qd), self.r0, self.r1)
        self.t = max(self.t, t)

    def sigma3(self, t: float) -> float:
        """3 sqrt(P_00) at t (inf before the first sample)."""
        if self.t is None:
            return math.inf
        return position_sigma3(self.P, float(t) - self.t, self.qa, self.qd)
