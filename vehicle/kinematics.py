"""Kinematics of a marine craft: Euler-angle rotations, eq. (1)-(2) of the paper (Fossen 2011, 2.18, 2.28).

eta = [x, y, z, phi, theta, psi] in NED, nu = [u, v, w, p, q, r] in body FRD.
"""
from __future__ import annotations

import math

import numpy as np


def wrap_angle(a: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    w = math.fmod(a + math.pi, 2.0 * math.pi)
    if w <= 0.0:
        w += 2.0 * math.pi
    return w - math.pi


def skew(a) -> np.ndarray:
    """S(a) with S(a) b = a x b (Fossen 2.10)."""
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def rotation(phi: float, theta: float, psi: float) -> np.ndarray:
    """R_B^E, body to NED, eq. (1) (Fossen 2.18)."""
    cph, sph = math.cos(phi), math.sin(phi)
    cth, sth = math.cos(theta), math.sin(theta)
    cps, sps = math.cos(psi), math.sin(psi)
    return np.array([
        [cps * cth, cps * sth * sph - sps * cph, cps * sth * cph + sps * sph],
        [sps * cth, sps * sth * sph + cps * cph, sps * sth * cph - cps * sph],
        [-sth, cth * sph, cth * cph],
    ])


def euler_rate_matrix(phi: float, theta: float) -> np.ndarray:
    """R_2 = T(eta_2): eta_2_dot = R_2 omega, eq. (2) (Fossen 2.28). Singular at theta = +-pi/2."""
    cph, sph = math.cos(phi), math.sin(phi)
    cth, tth = math.cos(theta), math.tan(theta)
    return np.array([
        [1.0, sph * tth, cph * tth],
        [0.0, cph, -sph],
        [0.0, sph / cth, cph / cth],
    ])


def eta_dot(eta: np.ndarray, nu: np.ndarray) -> np.ndarray:
    """eta_dot = J(eta) nu, eq. (1)-(2)."""
    R = rotation(eta[3], eta[4], eta[5])
    T = euler_rate_matrix(eta[3], eta[4])
    return np.concatenate((R @ nu[:3], T @ nu[3:]))


def nu_from_eta_dot(eta: np.ndarray, etad: np.ndarray) -> np.ndarray:
    """Inverse of eq. (1)-(2): nu = J(eta)^-1 eta_dot."""
    R = rotation(eta[3], eta[4], eta[5])
    T = euler_rate_matrix(eta[3], eta[4])
    return np.concatenate((R.T @ etad[:3], np.linalg.solve(T, etad[3:])))


def euler_to_quaternion(phi: float, theta: float, psi: float) -> tuple[float, float, float, float]:
    """ZYX Euler angles to unit quaternion (w, x, y, z), body to NED (Fossen 2.64 convention)."""
    cr, sr = math.cos(phi / 2), math.sin(phi / 2)
    cp, sp = math.cos(theta / 2), math.sin(theta / 2)
    cy, sy = math.cos(psi / 2), math.sin(psi / 2)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def quaternion_to_euler(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """Unit quaternion (w, x, y, z) to ZYX Euler angles (phi, theta, psi) (Fossen 2.75)."""
    phi = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = 2.0 * (w * y - z * x)
    theta = math.asin(max(-1.0, min(1.0, s)))
    psi = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return phi, theta, psi
