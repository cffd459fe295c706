"""Finite-time disturbance observer, paper eq. (18)-(19) (super-twisting form, Moreno & Osorio 2008).

    v_hat_dot = M^-1 (tau - n(eta, nu)) + d_hat + k1 |v_tilde|^1/2 sign(v_tilde) + k2 v_tilde
    d_hat_dot = k3 sign(v_tilde) + k4 v_tilde,            v_tilde = v - v_hat

applied per component to the translational (k1..k4) and rotational (p1..p4) velocities. d_hat estimates
d = M^-1 tau_d, the lumped disturbance and model error.

Discretisation: implicit (backward) Euler of the set-valued sign, as Acary & Brogliato (2010) for
super-twisting. With the prediction e* = v_k - v_hat_{k-1} - h f_{k-1} - h d_hat_{k-1}, the new error
e = v_k - v_hat_k solves, per component,
    (1 + h k2 + h^2 k4) e + h k1 |e|^1/2 sign(e) + h^2 k3 sigma = e*,   sigma in sign(e),
which has one solution in closed form: e = 0 with sigma = e*/(h^2 k3) when |e*| <= h^2 k3, otherwise a
quadratic in |e|^1/2. An explicit Euler step of sign() at 100 Hz makes d_hat flip by h k3 every tick
around the sliding set (numerical chattering); the implicit step settles on it exactly.
"""
from __future__ import annotations

import math

import numpy as np


class SuperTwistingObserver:
    """Per-component observer; the gains k1..k4 are scalars or one value per component (the BLF law
    runs one 6-component instance: k on the linear velocities, p on the angular rates)."""

    def __init__(self, n: int, k1, k2, k3, k4):
        self.n = n
        self.k = tuple(np.broadcast_to(np.asarray(k, dtype=float), (n,)).tolist() for k in (k1, k2, k3, k4))
        self.reset()

    def reset(self, v0: np.ndarray | None = None):
        self.v_hat = None if v0 is None else np.array(v0, dtype=float)
        self.d_hat = np.zeros(self.n)
        self.v_tilde = np.zeros(self.n)

    def update(self, v: np.ndarray, f_prev: np.ndarray, h: float) -> np.ndarray:
        """One implicit-Euler step to the new measurement v, with f_prev = M^-1 (tau - n) over the last
        interval of length h. Returns d_hat."""
        v = np.asarray(v, dtype=float)
        if self.v_hat is None or h <= 0.0:
            self.v_hat = v.copy()
            return self.d_hat
        K1, K2, K3, K4 = self.k
        e_star = (v - self.v_hat - h * (f_prev + self.d_hat)).tolist()
        e = [0.0] * self.n
        dd = [0.0] * self.n
        hh = h * h
        for i, es in enumerate(e_star):
            k1, k2, k3, k4 = K1[i], K2[i], K3[i], K4[i]
            c0 = hh * k3
            mag = abs(es)
            if mag <= c0:                       # on the sliding set: e = 0, sigma = e*/(h^2 k3)
                dd[i] = h * k3 * (es / c0) if c0 > 0 else 0.0
                continue
            A = 1.0 + h * k2 + hh * k4
            B = h * k1
            c = mag - c0
            # A y^2 + B y - c = 0 with y = |e|^1/2 >= 0 (rationalised root, no cancellation)
            y = 2.0 * c / (B + math.sqrt(B * B + 4.0 * A * c)) if B > 0 else math.sqrt(c / A)
            sg = 1.0 if es > 0 else -1.0
            e[i] = sg * y * y
            dd[i] = h * (k3 * sg + k4 * e[i])
        e_arr = np.array(e)
        self.d_hat = self.d_hat + np.array(dd)
        self.v_hat = v - e_arr
        self.v_tilde = e_arr
        return self.d_hat
