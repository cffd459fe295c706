"""The one record schema of a control tick: what the daemon logs, the in-process run writes, and plots,
summaries, rtctl and tests read. A log is a 2-D float array with these columns (flags as 0/1)."""
from __future__ import annotations

import numpy as np

from .controller import ControlOutput

_DOF = ("x", "y", "z", "k", "m", "n")


def columns(n_thrusters: int) -> list[str]:
    return (
        ["t", "ref_x", "ref_y", "ref_z", "ref_vx", "ref_vy", "ref_vz", "ref_psi", "ref_psi_dot",
         "x", "y", "z", "phi", "theta", "psi", "u", "v", "w", "p", "q", "r",
         "e_x", "e_y", "e_z", "dist", "r_inner", "r_outer", "yaw_err", "yaw_bound",
         "d1_x", "d1_y", "d1_z", "d2_p", "d2_q", "d2_r"]
        + [f"tau_{d}" for d in _DOF] + [f"ach_{d}" for d in _DOF]
        + [f"f{i + 1}" for i in range(n_thrusters)] + [f"u{i + 1}" for i in range(n_thrusters)]
        + ["saturated", "boundary_breach", "yaw_breach", "guard", "ref_jump", "nonfinite", "V1", "V2"]
    )


def row(out: ControlOutput, eta: np.ndarray, nu: np.ndarray) -> np.ndarray:
    r = out.ref
    head = [out.t, r.p[0], r.p[1], r.p[2], r.v[0], r.v[1], r.v[2], r.psi, r.psi_dot]
    mid = [out.distance, out.r_inner, out.r_outer, out.yaw_error, out.yaw_bound]
    flags = [out.saturated, out.boundary_breach, out.yaw_breach, out.guard_active, out.reference_jump,
             out.nonfinite, out.extra.get("V1", np.nan), out.extra.get("V2", np.nan)]
    return np.concatenate((head, eta, nu, out.z_a1, mid, out.d1_hat, out.d2_hat, out.wrench,
                           out.achieved, out.thrust, out.command, np.asarray(flags, dtype=float)))


class Log:
    """Preallocated, growable table of rows."""

    def __init__(self, n_thrusters: int, capacity: int = 1024):
        self.columns = columns(n_thrusters)
        self.index = {c: i for i, c in enumerate(self.columns)}
        self._data = np.empty((capacity, len(self.columns)))
        self.n = 0

    def append(self, values: np.ndarray) -> None:
        if self.n == self._data.shape[0]:
            self._data = np.concatenate((self._data, np.empty_like(self._data)))
        self._data[self.n] = values
        self.n += 1

    @property
    def data(self) -> np.ndarray:
        return self._data[: self.n]

    def col(self, name: str) -> np.ndarray:
        return self.data[:, self.index[name]]

    def save(self, path) -> None:
        np.savez_compressed(path, data=self.data, columns=np.array(self.columns))


def load_log(path) -> dict[str, np.ndarray]:
    """Load a saved log as {column: array}."""
    with np.load(path) as z:
        cols = [str(c) for c in z["columns"]]
        data = z["data"]
    return {c: data[:, i] for i, c in enumerate(cols)}
