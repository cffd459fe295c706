"""The SITL plant: the true vehicle (ODIN-class, BlueROV2 Heavy-class, ...), its thrusters, current and disturbances.

State x = [eta (6), nu (6)], integrated by classical RK4 at a fixed step `step_s` (default 5 ms, two
steps per 10 ms control period). Between calls to `advance` the thruster commands are held
(zero-order hold). Thrusters: signed-square map to a demanded force, saturated at the asymmetric
limits, dead band (or, driven by servo PWM, the vehicle file's [thrusters.pwm] curve), first-order lag f_dot = (f_cmd - f)/T, solved exactly over each step
(f(t0 + s) = f_cmd + (f(t0) - f_cmd) e^{-s/T}) and fed to the RK4 stages at their times. Current and the disturbance's
random part are held over each step and re-drawn on the step grid from their own seeded generators.
"""
from __future__ import annotations

import math

import numpy as np

from allocation import command_to_thrust, effectiveness, pwm_to_thrust
from vehicle.dynamics import FastModel
from vehicle.params import VehicleParams

from sitl.environment import Current, Disturbance


class Plant:
    def __init__(self, params: VehicleParams, eta0, nu0, current: Current, disturbance: Disturbance,
                 step_s: float = 0.005, thrust_scale: float = 1.0):
        self.params = params
        self.model = FastModel(params)
        th = params.thrusters
        self.B = effectiveness(th.positions, th.directions)
        self.n_thr = th.count
        self.thrust_scale = float(thrust_scale)
        self.fmax = th.max_forward_n * thrust_scale
        self.frev = th.max_reverse_n * thrust_scale
        self.T = th.time_constant_s
        self.dead_band = th.dead_band_n
        self.current = current
        self.disturbance = disturbance
        self.h = float(step_s)
        self.t = 0.0
        self.x = np.concatenate((np.asarray(eta0, float), np.asarray(nu0, float)))
        self.f = np.zeros(self.n_thr)        # actual thruster forces, N
        self._next_sample = 0.0
        self._current_ned = current.spec.frame == "ned"

    # ---- views ----------------------------------------------------------------------------------
    @property
    def eta(self) -> np.ndarray:
        return self.x[:6].copy()

    @property
    def nu(self) -> np.ndarray:
        return self.x[6:12].copy()

    @property
    def thrust(self) -> np.ndarray:
        return self.f.copy()

    def demanded_thrust(self, command: np.ndarray) -> np.ndarray:
        """Signed-square map with the asymmetric limits, then the dead band."""
        f = command_to_thrust(command, self.fmax, self.frev)
        f[np.abs(f) < self.dead_band] = 0.0
        return f

    def pwm_thrust(self, pwm: np.ndarray) -> np.ndarray:
        """Demanded thrust per thruster from servo PWM (us) through the vehicle file's [thrusters.pwm]
        curve (its own dead band; PWM 0 = no pulse = no thrust), times the scenario's thrust_scale."""
        curve = self.params.thrusters.pwm
        if curve is None:
            raise ValueError(f"vehicle {self.params.name!r} has no [thrusters.pwm] curve: it cannot be driven by PWM")
        return pwm_to_thrust(np.asarray(pwm, dtype=float), curve) * self.thrust_scale

    # ---- dynamics ---------------------------------------------------------------------------------
    def deriv(self, x: list, tau: list) -> list:
        """[eta_dot, nu_dot] in plain floats (one RK4 stage), tau the total body wrench."""
        phi, theta, psi = x[3], x[4], x[5]
        u, v, w, p, q, r = x[6:12]
        cph, sph = math.cos(phi), math.sin(phi)
        cth, sth = math.cos(theta), math.sin(theta)
        cps, sps = math.cos(psi), math.sin(psi)
        # R_B^E, eq. (1)
        R00, R01, R02 = cps * cth, cps * sth * sph - sps * cph, cps * sth * cph + sps * sph
        R10, R11, R12 = sps * cth, sps * sth * sph + cps * cph, sps * sth * cph - cps * sph
        R20, R21, R22 = -sth, cth * sph, cth * cph
        vc = self.current.vector
        if self._current_ned:
            # Fossen 8.2: a current fixed in NED, seen in the body: nu_c = R^T v_c, d/dt = -omega x nu_c
            c0 = R00 * vc[0] + R10 * vc[1] + R20 * vc[2]
            c1 = R01 * vc[0] + R11 * vc[1] + R21 * vc[2]
            c2 = R02 * vc[0] + R12 * vc[1] + R22 * vc[2]
            vcb = (c0, c1, c2)
            vcd = (-(q * c2 - r * c1), -(r * c0 - p * c2), -(p * c1 - q * c0))
        else:
            vcb, vcd = vc, None
        nud = self.model.nu_dot_fast(x, x[6:12], tau, vcb, vcd)
        tth = sth / cth
        return [R00 * u + R01 * v + R02 * w, R10 * u + R11 * v + R12 * w, R20 * u + R21 * v + R22 * w,
                p + (sph * q + cph * r) * tth, cph * q - sph * r, (sph * q + cph * r) / cth] + nud

    def advance(self, command: np.ndarray, duration: float) -> None:
        """Hold `command` (normalised, per thruster) for `duration` seconds."""
        self.advance_thrust(self.demanded_thrust(np.asarray(command, dtype=float)), duration)

    def advance_thrust(self, f_cmd: np.ndarray, duration: float) -> None:
        """Hold the demanded thrust `f_cmd` (N, per thruster, e.g. `pwm_thrust`) for `duration` seconds."""
        f_cmd = np.asarray(f_cmd, dtype=float)
        n = max(1, int(round(duration / self.h)))
        h = duration / n
        lag_half, lag_full = math.exp(-0.5 * h / self.T), math.exp(-h / self.T)
        # the lag is linear, so the thrusters' wrench is B f(t) = B f_cmd + (B f0 - B f_cmd) e^{-t/T}
        tc = (self.B @ f_cmd).tolist()
        tf = (self.B @ self.f).tolist()
        dist = self.disturbance
        deriv = self.deriv
        x = self.x.tolist()
        for _ in range(n):
            if self.t >= self._next_sample - 1e-12:
                dist.resample()
                self._next_sample += dist.spec.sample_period_s
            t = self.t
            # disturbance: sinusoids at the stage times, random part held over the step
            d0, dm, d1 = dist.force_list(t), dist.force_list(t + 0.5 * h), dist.force_list(t + h)
            tau0 = [tf[i] + d0[i] for i in range(6)]
            taum = [tc[i] + (tf[i] - tc[i]) * lag_half + dm[i] for i in range(6)]
            tf = [tc[i] + (tf[i] - tc[i]) * lag_full for i in range(6)]
            tau1 = [tf[i] + d1[i] for i in range(6)]
            h2 = 0.5 * h
            k1 = deriv(x, tau0)
            k2 = deriv([xi + h2 * ki for xi, ki in zip(x, k1)], taum)
            k3 = deriv([xi + h2 * ki for xi, ki in zip(x, k2)], taum)
            k4 = deriv([xi + h * ki for xi, ki in zip(x, k3)], tau1)
            h6 = h / 6.0
            x = [xi + h6 * (a + 2.0 * b + 2.0 * c + d) for xi, a, b, c, d in zip(x, k1, k2, k3, k4)]
            self.t = t + h
            self.current.step(h)
        self.x = np.array(x)
        self.f = f_cmd + (self.f - f_cmd) * lag_full ** n
