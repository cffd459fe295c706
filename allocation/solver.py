"""Allocation solver: weighted pseudo-inverse with prioritised saturation handling.

Unsaturated: f = W^-1 B^T (B W^-1 B^T)^-1 tau (minimum weighted-norm solution), exact.
Saturated: the wrench is split into priority groups (default: heave, roll, pitch, yaw first; surge and
sway second). First the null space of B is used to centre the thrusts inside the asymmetric limits;
then each group, in priority order, is scaled by the largest factor in [0, 1] that keeps every thruster
inside its limits given the groups already placed. Direction within a group is kept, so a saturated
surge/sway demand shrinks along its own direction while heave and yaw are delivered in full whenever
they are feasible on their own.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DOF_NAMES = ("x", "y", "z", "roll", "pitch", "yaw")
DEFAULT_PRIORITY = (("z", "roll", "pitch", "yaw"), ("x", "y"))


@dataclass
class AllocationResult:
    thrust: np.ndarray        # per-thruster force, N, inside [lower, upper]
    achieved: np.ndarray      # B @ thrust
    saturated: bool
    group_scale: tuple        # factor applied to each priority group


class Allocator:
    """available: per-thruster mask (default all True). A thruster marked unavailable (failed ESC, an
    operator command, the config) is dropped: its column takes no part in the pseudo-inverse, its force is
    held at 0 (limits [0, 0]) and the rest re-solve the wrench on their own (`with_available`)."""

    def __init__(self, B: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                 weights: np.ndarray | None = None, priority=DEFAULT_PRIORITY, available=None):
        self.B = np.asarray(B, dtype=float)
        n = self.B.shape[1]
        self.configured_lower = np.asarray(lower, dtype=float)
        self.configured_upper = np.asarray(upper, dtype=float)
        if np.any(self.configured_lower >= self.configured_upper):
            raise ValueError("allocation: lower limits must be below upper limits")
        self.available = np.ones(n, dtype=bool) if available is None else np.asarray(available, dtype=bool)
        if self.available.shape != (n,):
            raise ValueError(f"allocation: available: expected {n} flags, got {self.available.shape}")
        on = self.available
        self.lower = np.where(on, self.configured_lower, 0.0)
        self.upper = np.where(on, self.configured_upper, 0.0)
        self.weights = np.ones(n) if weights is None else np.asarray(weights, dtype=float)
        self.priority = priority
        # weighted pseudo-inverse (Fossen 11.2.2) of the available columns: B_W^+ = W^-1 B^T (B W^-1 B^T)^+,
        # rows of unavailable thrusters zero
        Bm = self.B * on
        Winv = np.diag(np.where(on, 1.0 / self.weights, 0.0))
        self.B_pinv = Winv @ Bm.T @ np.linalg.pinv(Bm @ Winv @ Bm.T)
        self.null_proj = np.diag(on.astype(float)) - self.B_pinv @ Bm
        centre = 0.5 * (self.lower + self.upper)
        self.centre_offset = self.null_proj @ centre        # null-space shift towards the range centre
        self.groups = []
        for g in priority:
            idx = [DOF_NAMES.index(name) for name in g]
            mask = np.zeros(6)
            mask[idx] = 1.0
            self.groups.append(mask)
        covered = np.sum(self.groups, axis=0)
        if np.any(covered != 1.0):
            raise ValueError("allocation: priority groups must cover each DOF exactly once")

    def with_available(self, available) -> "Allocator":
        """The same thrusters with another availability mask (re-solved on the available ones)."""
        return Allocator(self.B, self.configured_lower, self.configured_upper, self.weights, self.priority,
                         available)

    def reachable(self, tol: float = 1e-9) -> tuple:
        """Per DOF (DOF_NAMES order): can the available thrusters produce a wrench along it alone?
        (e_k in the range of B restricted to the available columns: B B^+ e_k = e_k)."""
        P = (self.B * self.available) @ self.B_pinv
        return tuple(bool(np.abs(P[:, k] - np.eye(6)[:, k]).max() < tol) for k in range(6))

    def allocate(self, tau: np.ndarray) -> AllocationResult:
        tau = np.asarray(tau, dtype=float)
        f = self.B_pinv @ tau
        if (f >= self.lower).all() and (f <= self.upper).all():
            return AllocationResult(f, self.B @ f, False, tuple(1.0 for _ in self.groups))
        f = self.centre_offset.copy()
        f = np.clip(f, self.lower, self.upper)
        scales = []
        for mask in self.groups:
            df = self.B_pinv @ (tau * mask)
            lam = self._max_scale(f, df)
            f = f + lam * df
            scales.append(lam)
        f = np.clip(f, self.lower, self.upper)   # guards rounding only
        achieved = self.B @ f
        return AllocationResult(f, achieved, True, tuple(scales))

    def _max_scale(self, f: np.ndarray, df: np.ndarray) -> float:
        """Largest lam in [0, 1] with lower <= f + lam df <= upper (f itself is feasible)."""
        room = np.where(df > 0.0, self.upper - f, self.lower - f)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(np.abs(df) > 1e-12, room / df, np.inf)
        return min(1.0, max(0.0, float(ratio.min())))
