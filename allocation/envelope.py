"""Current envelope: the largest steady current, per direction, the thrusters can hold (issue 14).

Holding station (nu = 0) in a steady irrotational current v_c = V d (body frame, unit direction d), the
relative velocity is nu_r = -[V d; 0] and Fossen (8.1) at rest asks the thrusters for

    tau(V) = C_A(nu_r) nu_r + D(nu_r) nu_r + g(eta_0)            (Fossen 8.1, 6.43, 6.59-6.61, 4.6)

(C_RB(nu) nu = 0 at nu = 0; g at level attitude). The limit V*(d) is the largest V for which
tau(V) / (1 - margin) is delivered in full by the allocation the controller uses (allocation/solver.py:
pseudo-inverse, null-space centring, priority groups; `achieved == demanded`), found by bisection: tau
grows monotonically with V along each axis (linear plus quadratic damping), so feasibility is an
interval [0, V*]. The margin leaves that fraction of the thrust to the control law (transients, the
disturbance's other parts, model error).

Directions are body-frame. For a current fixed in NED (Fossen's choice) the vehicle turns under it, so the
limit that holds whatever the heading is the minimum over the horizontal directions (`horizontal_min`).
Pure math: no I/O.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vehicle.dynamics import Model

from . import allocator_for

AXES = {"+x": (1.0, 0.0, 0.0), "-x": (-1.0, 0.0, 0.0), "+y": (0.0, 1.0, 0.0), "-y": (0.0, -1.0, 0.0),
        "+z": (0.0, 0.0, 1.0), "-z": (0.0, 0.0, -1.0)}


@dataclass(frozen=True)
class CurrentEnvelope:
    margin: float
    axes: dict                  # name (+x, -x, +y, -y, +z down, -z up) -> V* m/s
    horizontal_min: float       # min of V* over horizontal directions (every `step_deg`)
    horizontal_min_deg: float   # the direction (deg from +x towards +y) where it is smallest
    step_deg: float

    def as_dict(self) -> dict:
        return {"margin": self.margin, "axes_m_s": {k: round(v, 3) for k, v in self.axes.items()},
                "horizontal_min_m_s": round(self.horizontal_min, 3),
                "horizontal_min_direction_deg": self.horizontal_min_deg}


def required_wrench(model: Model, direction, speed: float) -> np.ndarray:
    """tau(V) holding station in a current `speed` along body-frame `direction`."""
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)
    nu_r = np.concatenate((-speed * d, np.zeros(3)))
    return (model.coriolis_added_term(nu_r) + model.damping_term(nu_r)
            + model.restoring_term(np.zeros(6)))


def holds(allocator, tau: np.ndarray, tol: float = 1e-6) -> bool:
    r = allocator.allocate(tau)
    return bool(np.allclose(r.achieved, tau, atol=tol * (1.0 + float(np.abs(tau).max()))))


def limit_along(model: Model, allocator, direction, margin: float, v_max: float = 10.0,
                tol: float = 1e-4) -> float:
    """V* along `direction` (bisection to tol m/s; v_max when even that is held)."""
    scale = 1.0 / (1.0 - margin)
    if not holds(allocator, scale * required_wrench(model, direction, 0.0)):
        return 0.0
    if holds(allocator, scale * required_wrench(model, direction, v_max)):
        return v_max
    lo, hi = 0.0, v_max
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        if holds(allocator, scale * required_wrench(model, direction, mid)):
            lo = mid
        else:
            hi = mid
    return lo


def current_envelope(params, margin: float = 0.2, step_deg: float = 15.0, available=None) -> CurrentEnvelope:
    """The envelope of a vehicle file (vehicle.params.VehicleParams), optionally with thrusters dropped."""
    if not 0 <= margin < 1:
        raise ValueError("margin: must be in [0, 1)")
    model = Model(params)
    alloc = allocator_for(params.thrusters, available=available)
    axes = {k: limit_along(model, alloc, d, margin) for k, d in AXES.items()}
    best = (math.inf, 0.0)
    for deg in np.arange(0.0, 360.0, step_deg):
        a = math.radians(float(deg))
        v = limit_along(model, alloc, (math.cos(a), math.sin(a), 0.0), margin)
        if v < best[0]:
            best = (v, float(deg))
    return CurrentEnvelope(margin, axes, best[0], best[1], step_deg)


def current_direction(alpha: float, beta: float) -> tuple:
    """Unit direction of v_c = V [cos a cos b, sin b, sin a cos b] (paper section IV)."""
    return (math.cos(alpha) * math.cos(beta), math.sin(beta), math.sin(alpha) * math.cos(beta))
