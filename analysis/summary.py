"""Run metrics from a log (one implementation for in-process runs, the demo and comparisons)."""
from __future__ import annotations

import numpy as np


def summarize(log: dict, dt: float) -> dict:
    t = log["t"]
    dist, r_in, r_out = log["dist"], log["r_inner"], log["r_outer"]
    yaw, yb = np.abs(log["yaw_err"]), log["yaw_bound"]
    excess = np.maximum.reduce([dist - r_out, r_in - dist, np.zeros_like(dist)])
    outside = (dist <= r_in) | (dist >= r_out)
    yaw_excess = np.maximum(yaw - yb, 0.0)
    yaw_out = yaw >= yb
    n_thr = sum(1 for k in log if k.startswith("f") and k[1:].isdigit())
    F = np.column_stack([log[f"f{i + 1}"] for i in range(n_thr)]) if n_thr else np.zeros((len(t), 1))
    duration = float(t[-1] - t[0] + dt) if len(t) else 0.0
    half = t >= t[0] + 0.5 * duration if len(t) else np.zeros(0, bool)
    tv = float(np.mean(np.sum(np.abs(np.diff(F, axis=0)), axis=1)) / dt) if len(t) > 1 else 0.0
    return {
        "duration_s": round(duration, 6),
        "ticks": int(len(t)),
        "dbcd_outside_s": float(np.count_nonzero(outside) * dt),
        "dbcd_max_excess_m": float(np.max(excess)) if len(t) else 0.0,
        "yaw_outside_s": float(np.count_nonzero(yaw_out) * dt),
        "yaw_max_excess_rad": float(np.max(yaw_excess)) if len(t) else 0.0,
        "steady_dbcd_max_m": float(np.max(dist[half])) if np.any(half) else float("nan"),
        "steady_dbcd_mean_m": float(np.mean(dist[half])) if np.any(half) else float("nan"),
        "steady_yaw_max_rad": float(np.max(yaw[half])) if np.any(half) else float("nan"),
        "min_outer_margin_m": float(np.min(r_out - dist)) if len(t) else float("nan"),
        "min_inner_margin_m": float(np.min(dist - r_in)) if len(t) else float("nan"),
        "min_yaw_margin_rad": float(np.min(yb - yaw)) if len(t) else float("nan"),
        "thrust_rms_n": float(np.sqrt(np.mean(F ** 2))),
        "thrust_tv_n_per_s": tv,
        "saturated_fraction": float(np.mean(log["saturated"])) if len(t) else 0.0,
        "guard_ticks": int(np.sum(log["guard"])),
        "reference_jumps": int(np.sum(log["ref_jump"])),
        "nonfinite_ticks": int(np.sum(log["nonfinite"])),
    }


def boundary_side_times(log: dict, dt: float) -> dict:
    """The two sides of dbcd_outside_s: time at or above the outer boundary sqrt(eps_1a(t)) and time at
    or below the inner one sqrt(eps_1b). Laws A and B have no inner boundary (their regions are a ball
    and a box), so for them the second is not a violation of their own objective."""
    d, r_in, r_out = log["dist"], log["r_inner"], log["r_outer"]
    return {"dbcd_above_outer_s": float(np.count_nonzero(d >= r_out) * dt),
            "dbcd_below_inner_s": float(np.count_nonzero(d <= r_in) * dt)}
