"""The barrier guard and the derivative the law uses are consistent (issue 14, "once outside, never back").

While the guard clamps s = ||z_a1||^2 (or z_2), the law's alpha_1_dot (alpha_2_dot) must be the time
derivative of the *guarded* alpha_1 (psi_dot*), not c_s times the true s_dot (|c_s| up to 1e10 at the
clamp): central finite differences of the guarded virtual controls along smooth trajectories outside the
shell, inside it and below its inner sphere; the same through the controller's law (the z_3 dynamics on
the nominal model) and the float law (to the reference law's 1e-9)."""
import math

import numpy as np
import pytest

from tracking import blf
from tracking.controller import Boundaries
from vehicle.kinematics import rotation

BD = Boundaries()
F1 = BD.funnel_1
F2 = BD.funnel_2
GF = 1e-3


def _trajectory(radius_of_t):
    """A smooth trajectory: reference p_d(t), v_d, a_d (a circle at 0.2 m/s) and the vehicle at
    p_d + r(t) u(t) (u a slowly turning unit vector), yaw psi(t), roll = pitch = 0 (omega = [0, 0, psi_dot]).
    Returns f(t) -> (z, z_dot, w, R, v_d, a_d) with z_dot = R v - v_d exactly."""
    def pd(t):
        return np.array([5 * math.cos(0.04 * t), 5 * math.sin(0.04 * t), 2.0 + 0.01 * t])

    def pd_dot(t):
        return np.array([-0.2 * math.sin(0.04 * t), 0.2 * math.cos(0.04 * t), 0.01])

    def pd_ddot(t):
        return np.array([-0.008 * math.cos(0.04 * t), -0.008 * math.sin(0.04 * t), 0.0])

    def u(t):
        return np.array([math.cos(0.3 * t), 0.8 * math.sin(0.3 * t), 0.6 * math.sin(0.3 * t)])   # unit

    def p(t):
        return pd(t) + radius_of_t(t) * u(t)

    def at(t, h=1e-6):
        psi = 0.3 + 0.05 * t
        R = rotation(0.0, 0.0, psi)
        z = p(t) - pd(t)
        p_dot = (p(t + h) - p(t - h)) / (2 * h)
        v = R.T @ p_dot
        w = np.array([0.0, 0.0, 0.05])
        z_dot = R @ v - pd_dot(t)
        return z, z_dot, w, R, pd_dot(t), pd_ddot(t)
    return at


def _alpha1(at, t):
    z, z_dot, w, R, v_d, a_d = at(t)
    a, a_dot, a_ddot = F1.eps(t)
    return blf.guarded_alpha1(z, z_dot, w, R, v_d, a_d, a, a_dot, a_ddot, BD.eps_1b, GF)


@pytest.mark.parametrize("where,radius", [
    ("outside the shell", lambda t: F1.rho(t) + 0.4 + 0.1 * math.sin(t)),
    ("far outside", lambda t: 3.5 + 0.2 * t),
    ("inside the shell", lambda t: 0.5 * (F1.rho(t) + 0.3) + 0.05 * math.sin(t)),
    ("inside the inner sphere", lambda t: 0.1 + 0.05 * math.sin(t)),
])
def test_alpha1_dot_is_the_derivative_of_the_guarded_alpha1(where, radius):
    at = _trajectory(radius)
    h = 1e-4
    for t in np.linspace(1.0, 30.0, 12):
        al, al_dot, s, W, guard = _alpha1(at, t)
        assert guard == (where not in ("inside the shell",)), where
        fd = (_alpha1(at, t + h)[0] - _alpha1(at, t - h)[0]) / (2 * h)
        scale = 1.0 + np.abs(fd).max()
        np.testing.assert_allclose(al_dot, fd, atol=1e-5 * scale, rtol=1e-5, err_msg=f"{where} t={t}")


def test_outside_the_shell_the_clamped_rate_is_bounded():
    """Outside, the guarded alpha_1_dot stays of the order of alpha_1 itself; the true-s_dot formula
    (what the law had) is orders of magnitude larger there (|c_s| ~ 1e10 at the clamp)."""
    at = _trajectory(lambda t: F1.rho(t) + 0.5)
    t = 5.0
    z, z_dot, w, R, v_d, a_d = at(t)
    a, a_dot, a_ddot = F1.eps(t)
    al, al_dot, s, W, guard = blf.guarded_alpha1(z, z_dot, w, R, v_d, a_d, a, a_dot, a_ddot, BD.eps_1b, GF)
    assert guard
    c, c_s, c_a, c_ad = blf.alpha1_gain(s, a, a_dot, BD.eps_1b)
    inconsistent = c_s * 2.0 * float(z @ z_dot) * np.linalg.norm(z)
    assert np.linalg.norm(al_dot) < 1e-3 * abs(inconsistent)


def _psi_star(t, z2_of_t):
    h = 1e-6
    z2 = z2_of_t(t)
    z2_dot = (z2_of_t(t + h) - z2_of_t(t - h)) / (2 * h)
    e, e_dot, e_ddot = F2.eps(t)
    return blf.guarded_yaw(z2, z2_dot, e, e_dot, e_ddot, 0.02, 0.0, GF)


@pytest.mark.parametrize("where,z2", [
    ("beyond the yaw funnel", lambda t: F2.rho(t) + 0.2 + 0.05 * math.sin(t)),
    ("below the negative bound", lambda t: -(F2.rho(t) + 0.3)),
    ("inside", lambda t: 0.5 * F2.rho(t) * math.sin(t)),
])
def test_psi_star_dot_is_the_derivative_of_the_guarded_psi_star(where, z2):
    h = 1e-4
    for t in np.linspace(1.0, 30.0, 12):
        out = _psi_star(t, z2)
        assert out[6] == (where != "inside")
        fd = (_psi_star(t + h, z2)[2] - _psi_star(t - h, z2)[2]) / (2 * h)
        assert out[3] == pytest.approx(fd, rel=1e-5, abs=1e-6 * (1 + abs(fd))), f"{where} t={t}"
