"""The SITL plant: the true ODIN-class vehicle, its thrusters, current and disturbances.

State x = [eta (6), nu (6), f (n thrusters)], integrated by classical RK4 at a fixed step `step_s`
(default 5 ms, two steps per 10 ms control period). Between calls to `advance` the thruster commands
are held (zero-order hold). Thrusters: signed-square map to a demanded force, saturated at the
asymmetric limits, dead band, first-order lag f_dot = (f_cmd - f)/T. Current and the disturbance's
random part are held over each step and re-drawn on the step grid from their own seeded generators.
"""
from __future__ import annotations

import numpy as np

from allocation import command_to_thrust, effectiveness
from vehicle.dynamics import Model
from vehicle.dynamics import _cross
from vehicle.kinematics import euler_rate_matrix, rotation
from vehicle.params import VehicleParams

from .environment import Current, Disturbance


class Plant:
    def __init__(self, params: VehicleParams, eta0, nu0, current: Current, disturbance: Disturbance,
                 step_s: float = 0.005, thrust_scale: float = 1.0):
        self.params = params
        self.model = Model(params)
        th = params.thrusters
        self.B = effectiveness(th.positions, th.directions)
        self.n_thr = th.count
        self.fmax = th.max_forward_n * thrust_scale
        self.frev = th.max_reverse_n * thrust_scale
        self.T = th.time_constant_s
        self.dead_band = th.dead_band_n
        self.current = current
        self.disturbance = disturbance
        self.h = float(step_s)
        self.t = 0.0
        self.x = np.concatenate((np.asarray(eta0, float), np.asarray(nu0, float), np.zeros(self.n_thr)))
        self._next_sample = 0.0
        self._f_cmd = np.zeros(self.n_thr)

    # ---- views ----------------------------------------------------------------------------------
    @property
    def eta(self) -> np.ndarray:
        return self.x[:6].copy()

    @property
    def nu(self) -> np.ndarray:
        return self.x[6:12].copy()

    @property
    def thrust(self) -> np.ndarray:
        return self.x[12:].copy()

    def demanded_thrust(self, command: np.ndarray) -> np.ndarray:
        f = command_to_thrust(command, self.fmax, self.frev)
        return np.where(np.abs(f) < self.dead_band, 0.0, f)

    # ---- dynamics ---------------------------------------------------------------------------------
    def deriv(self, t: float, x: np.ndarray, tau_d: np.ndarray) -> np.ndarray:
        eta, nu, f = x[:6], x[6:12], x[12:]
        R = rotation(eta[3], eta[4], eta[5])
        T = euler_rate_matrix(eta[3], eta[4])
        vc = self.current.vector
        nu_c = np.zeros(6)
        nu_c_dot = None
        if self.current.spec.frame == "ned":
            nu_c[:3] = R.T @ vc                           # Fossen 8.2: current in NED seen in the body
            nu_c_dot = np.zeros(6)
            nu_c_dot[:3] = -_cross(nu[3:], nu_c[:3])    # d/dt (R^T v_c) for a constant NED current
        else:
            nu_c[:3] = vc
        tau = self.B @ f + tau_d
        nud = self.model.nu_dot(eta, nu, tau, nu_c, nu_c_dot)
        etad = np.concatenate((R @ nu[:3], T @ nu[3:]))   # eq. (1)-(2)
        fd = (self._f_cmd - f) / self.T                   # thruster first-order lag
        return np.concatenate((etad, nud, fd))

    def advance(self, command: np.ndarray, duration: float) -> None:
        """Hold `command` (normalised, per thruster) for `duration` seconds."""
        self._f_cmd = self.demanded_thrust(np.asarray(command, dtype=float))
        n = max(1, int(round(duration / self.h)))
        h = duration / n
        for _ in range(n):
            if self.t >= self._next_sample - 1e-12:
                self.disturbance.resample()
                self._next_sample += self.disturbance.spec.sample_period_s
            t, x = self.t, self.x
            # the disturbance's sinusoids are evaluated at the RK4 stage times; its random part is held
            k1 = self.deriv(t, x, self.disturbance.force(t))
            tm = t + 0.5 * h
            dm = self.disturbance.force(tm)
            k2 = self.deriv(tm, x + 0.5 * h * k1, dm)
            k3 = self.deriv(tm, x + 0.5 * h * k2, dm)
            k4 = self.deriv(t + h, x + h * k3, self.disturbance.force(t + h))
            self.x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            self.t = t + h
            self.current.step(h)
