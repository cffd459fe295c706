"""Thrust <-> normalised command map: signed square (thrust ~ propeller speed^2).

u in [-1, 1]; f = F_fwd u|u| for u >= 0, f = F_rev u|u| for u < 0 (asymmetric limits).
"""
from __future__ import annotations

import numpy as np


def thrust_to_command(f: np.ndarray, max_forward: float, max_reverse: float) -> np.ndarray:
    f = np.asarray(f, dtype=float)
    scale = np.where(f >= 0.0, max_forward, max_reverse)
    u = np.copysign(np.sqrt(np.minimum(np.abs(f) / scale, 1.0)), f)   # inf -> +-1
    u[np.isnan(u)] = 0.0
    return u


def command_to_thrust(u: np.ndarray, max_forward: float, max_reverse: float) -> np.ndarray:
    u = np.asarray(u, dtype=float)
    u = np.clip(np.where(np.isfinite(u), u, 0.0), -1.0, 1.0)
    scale = np.where(u >= 0.0, max_forward, max_reverse)
    return scale * u * np.abs(u)
