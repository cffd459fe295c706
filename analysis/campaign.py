"""Statistics and figures of a Monte-Carlo / grid campaign (`rt-sitl campaign`).

A campaign row is one closed-loop run: its swept parameters, the metrics of `analysis.summary.summarize`
and `violation` (any time outside either funnel, or a non-finite tick, or a failed run). Statistics are
pure functions of the rows; the violation probability's bound is the Clopper-Pearson ("exact") interval
of a binomial proportion (scipy.stats.beta). matplotlib is imported by `plot_campaign` only (object API,
Agg canvas, as analysis.plot).
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

#: per-run metrics summarised per cell: name -> the statistics reported (margins: lower tail matters)
MARGINS = ("min_outer_margin_m", "min_yaw_margin_rad")
STEADY = ("steady_dbcd_mean_m", "steady_dbcd_max_m")
CONFIDENCE = 0.95


def clopper_pearson_upper(k: int, n: int, confidence: float = CONFIDENCE) -> float:
    """Upper end of the two-sided Clopper-Pearson interval of a binomial proportion with k successes in
    n trials: the (1 + c)/2 quantile of Beta(k + 1, n - k); 1 when k = n. (0 of 10 -> 0.3085.)"""
    from scipy.stats import beta

    if n <= 0:
        return 1.0
    if not 0 <= k <= n:
        raise ValueError(f"k: expected 0 <= k <= n = {n}, got {k}")
    if k == n:
        return 1.0
    return float(beta.ppf(0.5 * (1.0 + confidence), k + 1, n - k))


def clopper_pearson_lower(k: int, n: int, confidence: float = CONFIDENCE) -> float:
    """Lower end of the same interval: the (1 - c)/2 quantile of Beta(k, n - k + 1); 0 when k = 0."""
    from scipy.stats import beta

    if n <= 0 or k == 0:
        return 0.0
    return float(beta.ppf(0.5 * (1.0 - confidence), k, n - k + 1))


def _finite(values) -> np.ndarray:
    a = np.array([float(v) if v is not None else math.nan for v in values], dtype=float)
    return a[np.isfinite(a)]


def _stats(values, which: tuple[str, ...]) -> dict:
    a = _finite(values)
    if not len(a):
        return {w: None for w in which}
    fn = {"min": np.min, "max": np.max, "mean": np.mean,
          "p05": lambda x: np.percentile(x, 5), "p95": lambda x: np.percentile(x, 95)}
    return {w: float(fn[w](a)) for w in which}


def group_statistics(rows: list[dict]) -> dict:
    """runs, violations, violation_rate, its Clopper-Pearson 95 % upper bound, and the margin and
    steady-distance statistics over a group of rows."""
    n = len(rows)
    k = sum(1 for r in rows if r.get("violation"))
    out = {"runs": n, "violations": k, "violation_rate": (k / n) if n else None,
           "violation_upper_95": clopper_pearson_upper(k, n),
           "errors": sum(1 for r in rows if r.get("error"))}
    for m in MARGINS:
        out[m] = _stats([r.get(m) for r in rows], ("min", "p05", "mean"))
    for m in STEADY:
        out[m] = _stats([r.get(m) for r in rows], ("mean", "p95", "max"))
    return out


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def marginal_groups(rows: list[dict], param: str, bins: int = 8) -> list[tuple[object, list[dict]]]:
    """Rows grouped by the value of one swept parameter (all other parameters pooled). Numeric
    parameters with more distinct values than `bins` (random draws) are grouped in quantile bins, each
    labelled by its mean value."""
    vals = [r.get(param) for r in rows]
    distinct = sorted({v for v in vals if v is not None}, key=lambda v: (not _is_number(v), v if _is_number(v)
                                                                             else str(v)))
    if len(distinct) <= bins or not all(_is_number(v) for v in distinct):
        return [(v, [r for r in rows if r.get(param) == v]) for v in distinct]
    x = np.array([float(v) for v in vals])
    edges = np.unique(np.quantile(x, np.linspace(0.0, 1.0, bins + 1)))
    idx = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, len(edges) - 2)
    groups = []
    for b in range(len(edges) - 1):
        members = [r for r, i in zip(rows, idx) if i == b]
        if members:
            groups.append((float(np.mean([float(r[param]) for r in members])), members))
    return groups


def plot_campaign(rows: list[dict], params: list[str], out_dir: Path, grid: list[str] | None = None) -> list[Path]:
    """One figure per swept parameter: violation probability (rate and Clopper-Pearson 95 % interval)
    and the minimum outer and yaw margins of every run against it; with two or more grid parameters,
    also a map of the violations over the first two (campaign_grid.png). Returns the PNG paths."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for param in params:
        groups = marginal_groups(rows, param)
        if not groups:
            continue
        numeric = all(_is_number(v) for v, _ in groups)
        xs = [float(v) for v, _ in groups] if numeric else list(range(len(groups)))
        fig = Figure(figsize=(11.0, 3.6), dpi=110, layout="constrained")
        FigureCanvasAgg(fig)
        ax_p, ax_o, ax_y = fig.subplots(1, 3)
        rate, lo, hi = [], [], []
        for _, g in groups:
            n, k = len(g), sum(1 for r in g if r.get("violation"))
            rate.append(k / n)
            lo.append(k / n - clopper_pearson_lower(k, n))
            hi.append(clopper_pearson_upper(k, n) - k / n)
        ax_p.errorbar(xs, rate, yerr=[lo, hi], fmt="o-", capsize=3, color="#d62728")
        ax_p.set_ylim(-0.02, 1.02)
        ax_p.set_ylabel("P(violation), 95 % CP interval")
        for ax, metric, label in ((ax_o, "min_outer_margin_m", "min outer margin (m)"),
                                  (ax_y, "min_yaw_margin_rad", "min yaw margin (rad)")):
            for x, (_, g) in zip(xs, groups):
                y = _finite([r.get(metric) for r in g])
                if len(y):
                    ax.plot(np.full(len(y), x), y, ".", color="#1f5fbf", alpha=0.35, ms=4)
            med = [np.median(_finite([r.get(metric) for r in g])) if len(_finite([r.get(metric) for r in g]))
                   else np.nan for _, g in groups]
            ax.plot(xs, med, "k-", lw=1.2, label="median")
            ax.axhline(0.0, color="#d62728", lw=0.8, ls="--")
            ax.set_ylabel(label)
            ax.legend(loc="best", fontsize=8)
        for ax in (ax_p, ax_o, ax_y):
            ax.set_xlabel(param)
            ax.grid(alpha=0.3)
            if not numeric:
                ax.set_xticks(xs, [str(v) for v, _ in groups])
        fig.suptitle(f"{len(rows)} runs against {param}")
        safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in param)
        path = out_dir / f"campaign_{safe}.png"
        fig.savefig(path)
        paths.append(path)
    if grid and len(grid) >= 2:
        paths.append(_plot_grid(rows, grid[0], grid[1], out_dir / "campaign_grid.png", Figure, FigureCanvasAgg))
    return paths


def _plot_grid(rows, px: str, py: str, path: Path, Figure, FigureCanvasAgg) -> Path:
    """Violation rate over two grid parameters (others pooled), each cell labelled k/n and its
    Clopper-Pearson 95 % upper bound."""
    xs = [v for v, _ in marginal_groups(rows, px, bins=10 ** 9)]
    ys = [v for v, _ in marginal_groups(rows, py, bins=10 ** 9)]
    rate = np.full((len(ys), len(xs)), np.nan)
    fig = Figure(figsize=(1.3 * len(xs) + 2.5, 0.9 * len(ys) + 1.8), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    for i, y in enumerate(ys):
        for j, x in enumerate(xs):
            g = [r for r in rows if r.get(px) == x and r.get(py) == y]
            if not g:
                continue
            k = sum(1 for r in g if r.get("violation"))
            rate[i, j] = k / len(g)
            ax.text(j, i, f"{k}/{len(g)}\n<= {clopper_pearson_upper(k, len(g)):.2f}", ha="center", va="center",
                    fontsize=8, color="white" if rate[i, j] > 0.5 else "black")
    im = ax.imshow(rate, origin="lower", cmap="Reds", vmin=0.0, vmax=1.0, aspect="auto")
    ax.set_xticks(range(len(xs)), [str(v) for v in xs])
    ax.set_yticks(range(len(ys)), [str(v) for v in ys])
    ax.set_xlabel(px)
    ax.set_ylabel(py)
    fig.colorbar(im, ax=ax, label="violation rate (runs k/n, CP 95 % upper bound)")
    fig.savefig(path)
    return path
