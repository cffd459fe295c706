"""Actuator effectiveness: the geometry part of allocation (PX4's split).

Column i of B is the wrench [f; r x f] of thruster i at unit thrust along its direction
(Fossen 11.2.1, tau = T(alpha) K u). Rows X Y Z K M N in body FRD about the origin CO.
"""
from __future__ import annotations

import numpy as np


def effectiveness(positions: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """B (6 x n): tau = B f for thruster forces f (N)."""
    pos = np.asarray(positions, dtype=float)
    d = np.asarray(directions, dtype=float)
    return np.vstack((d.T, np.cross(pos, d).T))
