"""Sampled-data check of the BLF law's gains against the control rate (issue 14, "Rates").

Near its steady state the closed loop of each channel is a stiff linear system (docs/control-law.md,
"Rates"); the law is evaluated once per control period h and held, so its fastest mode lambda_f must
satisfy h |lambda_f| <= H_MAX (forward-Euler stability needs < 2; H_MAX = 4/3 leaves room for the
thrusters' lag and the observer). Translational channel, linearised about the sphere s = m of least V1
with the shell at its final size (a = rho_inf1^2: the band is narrowest and the loop stiffest then),
x = s - m and y = the radial component of z_3:

    x_dot = lambda_1 x + 2 r y,             lambda_1 = 2 m c_s(m) = -(a+b)(a+b+4)/(a-b)^2      (14)
    y_dot = -2 W_s(m) r x - beta_1 y,       W_s(m) = dW/ds at m = 8/(a-b)^2, r = sqrt(m)      (24)

Yaw, about z_2 = 0 with e = rho_inf2^2: z_2_dot = g z_2 + z_4, g = -1 - 1/(2e) (15), and
z_4_dot = -2 W2 z_2 - beta_2 z_4, W2 = 1/e (25). lambda_f is the eigenvalue of largest magnitude of the
2x2 matrix. Table I: -53.6 s^-1 (translation), -46.7 s^-1 (yaw): minimum rate 40 Hz.
Pure math: no I/O.
"""
from __future__ import annotations

import numpy as np

H_MAX = 4.0 / 3.0


def translational_matrix(boundaries, beta_1: float) -> np.ndarray:
    a, b = boundaries.rho_inf1 ** 2, boundaries.eps_1b
    m = 0.5 * (a + b)
    r = np.sqrt(m)
    lam1 = -(a + b) * (a + b + 4.0) / (a - b) ** 2
    Ws = 8.0 / (a - b) ** 2
    return np.array([[lam1, 2.0 * r], [-2.0 * Ws * r, -beta_1]])


def yaw_matrix(boundaries, beta_2: float) -> np.ndarray:
    e = boundaries.rho_inf2 ** 2
    return np.array([[-1.0 - 1.0 / (2.0 * e), 1.0], [-2.0 / e, -beta_2]])


def fastest_modes(boundaries, gains) -> tuple[float, float]:
    """|lambda_f| of the translational and the yaw channel, s^-1."""
    lt = np.abs(np.linalg.eigvals(translational_matrix(boundaries, gains.beta_1))).max()
    ly = np.abs(np.linalg.eigvals(yaw_matrix(boundaries, gains.beta_2))).max()
    return float(lt), float(ly)


def minimum_rate_hz(boundaries, gains) -> float:
    """The lowest control rate for which h |lambda_f| <= H_MAX in both channels."""
    return max(fastest_modes(boundaries, gains)) / H_MAX


# ---- the check inverted: the narrowest final band for a given rate ----------------------------------------
# Both channels' |lambda_f| fall monotonically as their final band widens (a = rho_inf1^2 or e = rho_inf2^2
# grows): lambda_1 -> -1, W_s -> 0, so the translational matrix tends to [[-1, 2r], [0, -beta_1]] and
# |lambda_f| to max(1, beta_1); the yaw matrix likewise to max(1, beta_2). A rate f is reachable by widening
# iff H_MAX f > max(1, beta); the narrowest band is then found by bisection, rounded up to BAND_STEP.

BAND_STEP = 1e-3            # m (rho_inf1) and rad (rho_inf2): the widened band is rounded up to this
# The band a widened loop runs on: h |lambda_f| <= H_SMOOTH = 1, where the held (forward-Euler) pole
# 1 - h |lambda_f| of the fastest mode stays >= 0: the held command does not alternate from tick to tick.
# Between 1 and H_MAX the loop is stable but its fastest mode alternates: measured at 20 Hz (field-20hz,
# seeds 0-4) the band of H_MAX chattered (40-60 % saturated, 4-5 s outside on one seed), h |lambda_f| =
# 0.8-0.9 did not (docs/control-law.md, "Rates").
H_SMOOTH = 1.0


def translational_mode(rho_inf1: float, eps_1b: float, beta_1: float) -> float:
    """|lambda_f| of the translational channel, s^-1, eq. (14), (24) linearised (see the module doc)."""
    a, b = rho_inf1 ** 2, eps_1b
    m = 0.5 * (a + b)
    lam1 = -(a + b) * (a + b + 4.0) / (a - b) ** 2
    Ws = 8.0 / (a - b) ** 2
    M = np.array([[lam1, 2.0 * np.sqrt(m)], [-2.0 * Ws * np.sqrt(m), -beta_1]])
    return float(np.abs(np.linalg.eigvals(M)).max())


def yaw_mode(rho_inf2: float, beta_2: float) -> float:
    """|lambda_f| of the yaw channel, s^-1, eq. (15), (25) linearised about z_2 = 0."""
    e = rho_inf2 ** 2
    M = np.array([[-1.0 - 1.0 / (2.0 * e), 1.0], [-2.0 / e, -beta_2]])
    return float(np.abs(np.linalg.eigvals(M)).max())


def _narrowest(mode, lo: float, limit: float, floor: float) -> float | None:
    """The smallest x > lo with mode(x) <= limit (mode falls monotonically to `floor` as x grows), rounded
    up to BAND_STEP; None when limit <= floor (no band reaches it)."""
    if limit <= floor * (1.0 + 1e-9):
        return None
    hi = max(2.0 * lo, lo + BAND_STEP)
    while mode(hi) > limit:
        hi *= 2.0
        if hi > 1e6:
            return None
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mode(mid) > limit:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-7:
            break
    x = np.ceil(hi / BAND_STEP - 1e-9) * BAND_STEP
    x = x if mode(x) <= limit else x + BAND_STEP
    return round(float(x), 9)


def narrowest_rho_inf1(eps_1b: float, beta_1: float, rate_hz: float, h_max: float = H_MAX) -> float | None:
    """The narrowest final outer radius rho_inf1 (m) at this eps_1b for which h |lambda_f| <= h_max at
    rate_hz; None when beta_1 (or the limit 1 s^-1 of a wide band) is too fast for the rate at any band."""
    return _narrowest(lambda r: translational_mode(r, eps_1b, beta_1), np.sqrt(eps_1b) * (1.0 + 1e-9),
                      h_max * rate_hz, max(1.0, beta_1))


def narrowest_rho_inf2(beta_2: float, rate_hz: float, h_max: float = H_MAX) -> float | None:
    """The narrowest final yaw band rho_inf2 (rad) for which h |lambda_f| <= h_max at rate_hz; None when
    beta_2 (or 1 s^-1) is too fast for the rate at any band."""
    return _narrowest(lambda r: yaw_mode(r, beta_2), 1e-6, h_max * rate_hz, max(1.0, beta_2))


def band_for_rate(boundaries, gains, rate_hz: float, h_max: float = H_MAX) -> tuple[float | None, float | None]:
    """(rho_inf1, rho_inf2) with h |lambda_f| <= h_max at rate_hz: each channel's configured value when it
    passes, else its narrowest passing value (None: no band passes, the channel's beta must come down)."""
    lt, ly = fastest_modes(boundaries, gains)
    limit = h_max * rate_hz
    r1 = (boundaries.rho_inf1 if lt <= limit
          else narrowest_rho_inf1(boundaries.eps_1b, gains.beta_1, rate_hz, h_max))
    r2 = boundaries.rho_inf2 if ly <= limit else narrowest_rho_inf2(gains.beta_2, rate_hz, h_max)
    return r1, r2


# ---- odometry slower than the control loop: the prediction error against the band's margin --------------
# With the law on the estimator's prediction between samples (tracking/estimator.py, exact odometry
# corrects it at each sample), the estimate drifts from the true state by what the nominal model misses.
# An unmodeled acceleration a_u held over one odometry interval T leaves the prediction
#     e(T) = a_u T^2 / 2                                  (double integral of (1)-(2), (4) over T)
# and the law then steers the estimate, not the vehicle: the true error stays in the band while
# e(T) <= the band's margin at steady state. Translational margin: the steady sphere r_m = sqrt(m),
# m = (rho_inf1^2 + eps_1b)/2, to the nearer wall: min(rho_inf1 - r_m, r_m - sqrt(eps_1b)); yaw: rho_inf2.
# a_u is bounded by the model error times the largest acceleration the thrusters give (what the law may
# command and the model gets wrong by that fraction): a_u = delta a_max, delta = MODEL_ERROR.
#     f_min = 1/T_max = sqrt(a_u / (2 margin))

MODEL_ERROR = 0.4           # the nominal model's error the check allows for: the paper's +-40 % (section IV)


def band_margins(boundaries) -> tuple[float, float]:
    """(translational margin m, yaw margin rad) at the steady state of the final band."""
    r_m = np.sqrt(0.5 * (boundaries.rho_inf1 ** 2 + boundaries.eps_1b))
    return float(min(boundaries.rho_inf1 - r_m, r_m - np.sqrt(boundaries.eps_1b))), float(boundaries.rho_inf2)


def minimum_sample_rate_hz(margin: float, a_u: float) -> float:
    """The lowest sample rate whose prediction error a_u T^2 / 2 over one interval stays within margin."""
    return float(np.sqrt(a_u / (2.0 * margin)))


def minimum_odometry_rates_hz(boundaries, accel_m_s2: float, yaw_accel_rad_s2: float,
                              model_error: float = MODEL_ERROR) -> tuple[float, float]:
    """(position rate, attitude rate) minima in Hz: the position/velocity samples against the translational
    margin with a_u = model_error accel_m_s2, the attitude samples against rho_inf2 with model_error
    yaw_accel_rad_s2 (accel: the largest the thrusters give, e.g. tracking.feasibility at margin 0)."""
    m1, m2 = band_margins(boundaries)
    return (minimum_sample_rate_hz(m1, model_error * accel_m_s2),
            minimum_sample_rate_hz(m2, model_error * yaw_accel_rad_s2))
