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
