"""Figures of a run directory (the paper's Figs. 3-5, and a README funnel figure) and of a comparison
directory (the paper's Figs. 4, 6, 8 side by side, plus a metrics bar chart).

A run directory holds `log.npz` (schema: `tracking.record.columns`) and `summary.json`.
A comparison directory is laid out as `DIR/<controller>/seed-<k>/{log.npz,summary.json}`.

matplotlib is imported here only, and only the object-oriented API is used (`Figure` rendered by the Agg
canvas): no pyplot, no global backend switch, nothing left open after a call.

All positions in a log are in the NED frame (x north, y east, z down, so depth is positive). The paper's
figures use a z-up frame; the two are related by a rotation of pi about x (y -> -y, z -> -z, psi -> -psi).
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from matplotlib.ticker import FixedLocator, FormatStrFormatter, NullFormatter
from matplotlib.transforms import blended_transform_factory

from tracking.record import load_log

DPI = 110

CONTROLLER_NAMES = {"blf": "BLF (this paper)", "a": "Comparison A", "b": "Comparison B"}
PAPER_FIG = {"blf": "Fig. 4", "a": "Fig. 6", "b": "Fig. 8"}
_ORDER = ("blf", "a", "b")

# colours
C_VEH = "#1f5fbf"
C_REF = "#222222"
C_SHELL = "#3a9d5d"
C_BREACH = "#d62728"
C_JUMP = "#8c6bb1"
C_SWITCH = "#e08a00"
C_THR = ("#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22")

# mathtext labels
L_DIST = r"$\|z_{a1}\|$"
L_INNER = r"$\sqrt{\varepsilon_{1b}}$"
L_OUTER = r"$\sqrt{\varepsilon_{1a}(t)}$"
L_MID = r"$\sqrt{(\varepsilon_{1a}+\varepsilon_{1b})/2}$"
L_YAW = r"$|\tilde\psi|$"
L_YB = r"$\rho_2(t)$"

FRAME_NOTE = ("NED frame: x north, y east, z down (depth positive). The paper's figures use z up: "
              "y_paper = -y, z_paper = -z, psi_paper = -psi.")


# ----------------------------------------------------------------------------------------------- loading

def _load_run(run_dir: Path) -> tuple[dict[str, np.ndarray], dict]:
    log = load_log(run_dir / "log.npz")
    sp = run_dir / "summary.json"
    summary = json.loads(sp.read_text()) if sp.exists() else {}
    return log, summary


def _controller_label(key) -> str:
    return CONTROLLER_NAMES.get(str(key), str(key))


def _title(summary: dict, what: str) -> str:
    ctrl = _controller_label(summary.get("controller", "?"))
    return f"{what}: {ctrl}, scenario '{summary.get('scenario', '?')}', seed {summary.get('seed', '?')}"


def _new_figure(w: float, h: float, **kw) -> Figure:
    fig = Figure(figsize=(w, h), dpi=DPI, **kw)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: Path) -> Path:
    fig.savefig(path, dpi=DPI, facecolor="white")
    return path


def _dt(t: np.ndarray) -> float:
    return float(np.median(np.diff(t))) if len(t) > 1 else 0.01


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Contiguous runs of True as (first index, last index + 1)."""
    m = np.concatenate(([False], np.asarray(mask, bool), [False]))
    d = np.diff(m.astype(np.int8))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def _flag(log: dict, name: str) -> np.ndarray:
    v = log.get(name)
    return np.zeros(len(log["t"]), bool) if v is None else np.asarray(v) > 0.5


def _jump_times(log: dict) -> np.ndarray:
    """Times of reference velocity jumps (the first tick of each flagged run)."""
    t = log["t"]
    return np.array([t[i] for i, _ in _runs(_flag(log, "ref_jump"))])


def switch_times(log: dict) -> np.ndarray:
    """Times of reference switches (docs/control-law.md#switching-references-at-run-time): the ticks at which a
    funnel restarts, seen in the log as the only increase of the outer radius or of the yaw bound (both
    never grow otherwise)."""
    t = np.asarray(log["t"])
    grow = np.zeros(len(t), bool)
    for k in ("r_outer", "yaw_bound"):
        v = np.asarray(log[k])
        grow[1:] |= np.diff(v) > 1e-9
    return np.array([t[i] for i, _ in _runs(grow)])


def _dist_outside(log: dict) -> np.ndarray:
    """Ticks outside the shell: the controller's breach flag, or outside by the logged geometry."""
    d, ri, ro = log["dist"], log["r_inner"], log["r_outer"]
    return _flag(log, "boundary_breach") | (d <= ri) | (d >= ro)


def _yaw_outside(log: dict) -> np.ndarray:
    return _flag(log, "yaw_breach") | (np.abs(log["yaw_err"]) >= log["yaw_bound"])


# ----------------------------------------------------------------------------------- shared decorations

def _mark_jumps(ax, log: dict) -> bool:
    tj = _jump_times(log)
    for tk in tj:
        ax.axvline(tk, color=C_JUMP, lw=0.8, ls=":", alpha=0.9, zorder=1)
    for tk in switch_times(log):
        ax.axvline(tk, color=C_SWITCH, lw=1.0, ls="-", alpha=0.8, zorder=1)
    return len(tj) > 0


def _switch_handles(log: dict) -> list:
    n = len(switch_times(log))
    return [Line2D([], [], color=C_SWITCH, lw=1.0, label=f"reference switch, funnels restarted ({n})")] if n else []


def _mark_breaches(ax, t: np.ndarray, y: np.ndarray, outside: np.ndarray, rug: bool = True) -> tuple[int, float]:
    """Shade each breach episode (at least 0.4 % of the time axis wide, so a single tick shows), draw the
    curve red where outside and put a rug along the top edge. Returns (episodes, seconds outside)."""
    runs = _runs(outside)
    if not runs:
        return 0, 0.0
    dt = _dt(t)
    span = max(float(t[-1] - t[0]), dt)
    wmin = 0.004 * span
    trans = blended_transform_factory(ax.transData, ax.transAxes)
    for i0, i1 in runs:
        a, b = t[i0], t[i1 - 1] + dt
        if b - a < wmin:
            c = 0.5 * (a + b)
            a, b = c - wmin / 2, c + wmin / 2
        ax.axvspan(a, b, color=C_BREACH, alpha=0.18, lw=0, zorder=0)
        if rug:
            ax.plot([a, b], [0.985, 0.985], color=C_BREACH, lw=3, transform=trans, clip_on=False,
                    solid_capstyle="butt", zorder=5)
    yr = np.where(outside, y, np.nan)
    ax.plot(t, yr, color=C_BREACH, lw=1.6, zorder=4)
    single = ~np.isfinite(np.roll(yr, 1)) & ~np.isfinite(np.roll(yr, -1)) & np.isfinite(yr)
    if np.any(single):
        ax.plot(t[single], y[single], "o", color=C_BREACH, ms=3, zorder=4)
    return len(runs), float(np.count_nonzero(outside) * dt)


def _steady_window(t: np.ndarray) -> np.ndarray | None:
    """The part of the run shown in zoomed insets (after the funnels have mostly shrunk), or None if the
    run is too short for an inset to say anything."""
    if len(t) < 2 or t[-1] - t[0] < 40.0:
        return None
    return t >= t[0] + 0.25 * (t[-1] - t[0])


def _inset(ax, bounds=(0.49, 0.36, 0.495, 0.56)):
    ins = ax.inset_axes(bounds)
    ins.tick_params(labelsize=7)
    ins.set_facecolor("white")
    for s in ins.spines.values():
        s.set_edgecolor("0.4")
    return ins


def _legend_kw(with_inset: bool) -> dict:
    # The initial transient lives in the first ~12 % of the time axis, the inset on the right: the
    # legend goes in between.
    anchor = (0.13, 1.0) if with_inset else (0.99, 1.0)
    return dict(loc="upper left" if with_inset else "upper right", bbox_to_anchor=anchor, fontsize=7.5,
                framealpha=0.9)


def _draw_shell(ax, log: dict, inset: bool = True, legend: bool = True, mid: bool = True) -> dict:
    """Distance to the reference against the shell sqrt(eps_1b) < ||z_a1|| < sqrt(eps_1a(t))."""
    t, d, ri, ro = log["t"], log["dist"], log["r_inner"], log["r_outer"]
    outside = _dist_outside(log)

    def body(a, zoom=False):
        a.fill_between(t, ri, ro, color=C_SHELL, alpha=0.18, lw=0, zorder=0)
        a.plot(t, ro, color=C_SHELL, lw=1.4, ls="--", zorder=2)
        a.plot(t, ri, color=C_SHELL, lw=1.4, ls="-.", zorder=2)
        if mid:
            a.plot(t, np.sqrt(0.5 * (ro ** 2 + ri ** 2)), color=C_SHELL, lw=0.7, ls=":", zorder=2)
        a.plot(t, d, color=C_VEH, lw=1.1 if not zoom else 0.9, zorder=3)
        _mark_jumps(a, log)

    body(ax)
    n_ep, t_out = _mark_breaches(ax, t, d, outside)
    ax.set_xlim(t[0], t[-1])
    top = max(np.nanmax(ro), np.nanmax(d)) * 1.08
    ax.set_ylim(0, top)
    ax.set_ylabel("distance [m]")
    ax.grid(alpha=0.3)
    win = _steady_window(t) if inset else None
    if win is not None and np.any(win):
        ins = _inset(ax)
        body(ins, zoom=True)
        _mark_breaches(ins, t, d, outside, rug=False)
        lo = min(np.nanmin(ri[win]), np.nanmin(d[win]))
        hi = max(np.nanmax(ro[win]), np.nanmax(d[win]))
        pad = 0.12 * (hi - lo + 1e-9)
        ins.set_xlim(t[win][0], t[-1])
        ins.set_ylim(max(lo - pad, 0), hi + pad)
        ins.set_title(f"zoom, t > {t[win][0]:.0f} s", fontsize=7, pad=2)
        ins.grid(alpha=0.3)
    if legend:
        handles = [Line2D([], [], color=C_VEH, lw=1.2, label=f"{L_DIST} (distance to reference)"),
                   Line2D([], [], color=C_SHELL, ls="--", label=f"outer radius {L_OUTER}"),
                   Line2D([], [], color=C_SHELL, ls="-.", label=f"inner radius {L_INNER}"),
                   Patch(color=C_SHELL, alpha=0.25, label="permitted shell")]
        if mid:
            handles.append(Line2D([], [], color=C_SHELL, ls=":", lw=0.8,
                                  label=f"{L_MID} (minimum of $V_1$)"))
        if len(_jump_times(log)):
            handles.append(Line2D([], [], color=C_JUMP, ls=":", label="reference velocity jump"))
        handles += _switch_handles(log)
        handles.append(Patch(color=C_BREACH, alpha=0.5, label=f"outside shell: {t_out:.2f} s, {n_ep} episode(s)"))
        ax.legend(handles=handles, **_legend_kw(win is not None))
    return {"episodes": n_ep, "outside_s": t_out}


def _draw_yaw(ax, log: dict, inset: bool = True, legend: bool = True) -> dict:
    """|yaw error| against its funnel rho_2(t)."""
    t, yb = log["t"], log["yaw_bound"]
    ye = np.abs(_wrap(log["yaw_err"]))
    outside = _yaw_outside(log)

    def body(a):
        a.fill_between(t, 0, yb, color=C_SHELL, alpha=0.18, lw=0, zorder=0)
        a.plot(t, yb, color=C_SHELL, lw=1.4, ls="--", zorder=2)
        a.plot(t, ye, color=C_VEH, lw=1.0, zorder=3)
        _mark_jumps(a, log)

    body(ax)
    n_ep, t_out = _mark_breaches(ax, t, ye, outside)
    ax.set_xlim(t[0], t[-1])
    ax.set_ylim(0, max(np.nanmax(yb), np.nanmax(ye)) * 1.08)
    ax.set_ylabel("|yaw error| [rad]")
    ax.grid(alpha=0.3)
    win = _steady_window(t) if inset else None
    if win is not None and np.any(win):
        ins = _inset(ax)
        body(ins)
        _mark_breaches(ins, t, ye, outside, rug=False)
        hi = max(np.nanmax(yb[win]), np.nanmax(ye[win]))
        ins.set_xlim(t[win][0], t[-1])
        ins.set_ylim(0, hi * 1.15)
        ins.set_title(f"zoom, t > {t[win][0]:.0f} s", fontsize=7, pad=2)
        ins.grid(alpha=0.3)
    if legend:
        handles = [Line2D([], [], color=C_VEH, lw=1.2, label=f"{L_YAW} (|yaw error|)"),
                   Line2D([], [], color=C_SHELL, ls="--", label=f"yaw bound {L_YB}"),
                   Patch(color=C_SHELL, alpha=0.25, label="permitted funnel")]
        if len(_jump_times(log)):
            handles.append(Line2D([], [], color=C_JUMP, ls=":", label="reference velocity jump"))
        handles += _switch_handles(log)
        handles.append(Patch(color=C_BREACH, alpha=0.5, label=f"outside funnel: {t_out:.2f} s, {n_ep} episode(s)"))
        ax.legend(handles=handles, **_legend_kw(win is not None))
    return {"episodes": n_ep, "outside_s": t_out}


# ------------------------------------------------------------------------------------------- run figures

def _fig3(log: dict, summary: dict, path: Path) -> Path:
    x, y, z = log["x"], log["y"], log["z"]
    rx, ry, rz = log["ref_x"], log["ref_y"], log["ref_z"]
    fig = _new_figure(12, 6)
    fig.suptitle(_title(summary, "Fig. 3 trajectory"), fontsize=11)
    # (a) 3-D. Plotted as (east, north, depth) with the depth axis inverted: a right-handed picture of
    # the NED frame, seen from above-south-west, with depth growing downwards.
    ax = fig.add_axes((0.0, 0.08, 0.5, 0.82), projection="3d")
    ax.plot(ry, rx, rz, color=C_REF, ls="--", lw=1.2, label="reference")
    ax.plot(y, x, z, color=C_VEH, lw=1.2, label="vehicle")
    ax.scatter([y[0]], [x[0]], [z[0]], color=C_VEH, marker="o", s=25, label="vehicle start")
    ax.scatter([ry[0]], [rx[0]], [rz[0]], color=C_REF, marker="s", s=25, label="reference start")
    ax.scatter([y[-1]], [x[-1]], [z[-1]], color=C_VEH, marker="x", s=30, label="vehicle end")
    ax.set_xlabel("y east [m]", labelpad=6)
    ax.set_ylabel("x north [m]", labelpad=6)
    ax.set_zlabel("z down: depth [m]", labelpad=10)
    zall = np.concatenate((z, rz))
    zlo, zhi = float(np.min(zall)), float(np.max(zall))
    if zhi - zlo < 0.5:
        c = 0.5 * (zlo + zhi)
        zlo, zhi = c - 0.25, c + 0.25
    ax.set_zlim(zhi, zlo)          # inverted: depth axis points down
    ex = np.ptp(np.concatenate((y, ry))) or 1.0
    nx = np.ptp(np.concatenate((x, rx))) or 1.0
    ax.set_box_aspect((ex, nx, max(zhi - zlo, 0.35 * max(ex, nx))))
    ax.view_init(elev=25, azim=-60)
    ax.set_title("(a) 3-D trajectory (depth axis down, exaggerated)", fontsize=10)
    ax.legend(loc="upper left", fontsize=7.5, bbox_to_anchor=(0.0, 0.95))
    # (b) XY, as a map: north up, east right.
    bx = fig.add_axes((0.62, 0.12, 0.36, 0.76))
    bx.plot(ry, rx, color=C_REF, ls="--", lw=1.2, label="reference")
    bx.plot(y, x, color=C_VEH, lw=1.2, label="vehicle")
    bx.plot(y[0], x[0], "o", color=C_VEH, ms=5, label="vehicle start")
    bx.plot(ry[0], rx[0], "s", color=C_REF, ms=5, label="reference start")
    bx.plot(y[-1], x[-1], "x", color=C_VEH, ms=7, label="vehicle end")
    # reference heading arrows, about ten along the run, skipping repeats where the reference stands still
    span = max(np.ptp(np.concatenate((y, ry))), np.ptp(np.concatenate((x, rx))), 0.5)
    L = 0.045 * span
    psi = log["ref_psi"]
    step = max(len(rx) // 10, 1)
    last = None
    for i in range(step // 2, len(rx), step):
        if last is not None and np.hypot(rx[i] - rx[last], ry[i] - ry[last]) < L and \
                abs(_wrap(psi[i] - psi[last])) < 0.3:
            continue
        last = i
        bx.annotate("", xy=(ry[i] + L * np.sin(psi[i]), rx[i] + L * np.cos(psi[i])), xytext=(ry[i], rx[i]),
                    arrowprops=dict(arrowstyle="->", color="0.45", lw=0.9))
    bx.set_xlabel("y east [m]")
    bx.set_ylabel("x north [m]")
    bx.set_aspect("equal", adjustable="datalim")
    bx.grid(alpha=0.3)
    bx.set_title("(b) XY plane, seen from above (north up, east right)", fontsize=10)
    bx.legend(loc="best", fontsize=7.5)
    bx.text(0.99, 0.01, "grey arrows: reference heading", transform=bx.transAxes, ha="right", va="bottom",
            fontsize=7, color="0.35")
    fig.text(0.5, 0.012, FRAME_NOTE, ha="center", fontsize=8, color="0.25")
    return _save(fig, path)


def _fig4(log: dict, summary: dict, path: Path) -> Path:
    fig = _new_figure(10, 6.5)
    fig.suptitle(_title(summary, "Fig. 4 region tracking"), fontsize=11)
    a1 = fig.add_subplot(2, 1, 1)
    a2 = fig.add_subplot(2, 1, 2, sharex=a1)
    _draw_shell(a1, log)
    _draw_yaw(a2, log)
    a1.set_title("position: distance to the reference against the shell", fontsize=9.5)
    a2.set_title("yaw: |yaw error| against its funnel", fontsize=9.5)
    a2.set_xlabel("t [s]")
    fig.subplots_adjust(left=0.08, right=0.98, top=0.9, bottom=0.08, hspace=0.3)
    return _save(fig, path)


def _thrust_limits(log: dict, names: list[str]) -> tuple[float, float] | None:
    """(max forward, max reverse) thrust [N], recovered from thrust against normalised command
    (f = F_max * u|u| forward, F_rev * u|u| reverse), or None if the log does not fit that map."""
    F = np.concatenate([log[f"f{k}"] for k in names])
    U = np.concatenate([log[f"u{k}"] for k in names])
    out = []
    for sel in (U > 0.2, U < -0.2):
        if np.count_nonzero(sel) < 10:
            return None
        r = F[sel] / (U[sel] * np.abs(U[sel]))
        med = float(np.median(r))
        if not np.isfinite(med) or med <= 0 or np.median(np.abs(r - med)) > 0.02 * med:
            return None
        out.append(med)
    return out[0], out[1]


def _fig5(log: dict, summary: dict, path: Path) -> Path:
    t = log["t"]
    n_thr = sum(1 for k in log if re.fullmatch(r"f\d+", k))
    horiz = [str(i + 1) for i in range(min(4, n_thr))]
    vert = [str(i + 1) for i in range(4, n_thr)]
    fig = _new_figure(13, 8)
    fig.suptitle(_title(summary, "Fig. 5 tracking errors and thruster commands"), fontsize=11)
    left, right = fig.subfigures(1, 2, wspace=0.02, width_ratios=(1, 1))
    # (a) errors
    errs = [("e_x", "x error [m]"), ("e_y", "y error [m]"), ("e_z", "z error [m]"), ("yaw_err", "yaw error [rad]")]
    axs = left.subplots(len(errs), 1, sharex=True)
    for a, (k, lab) in zip(axs, errs):
        v = _wrap(log[k]) if k == "yaw_err" else log[k]
        a.plot(t, v, color=C_VEH, lw=0.9)
        a.axhline(0, color="0.5", lw=0.6)
        _mark_jumps(a, log)
        a.set_ylabel(lab, fontsize=8.5)
        a.grid(alpha=0.3)
        a.tick_params(labelsize=8)
    axs[-1].set_xlabel("t [s]")
    axs[-1].set_xlim(t[0], t[-1])
    axs[0].set_title("(a) tracking error per DOF (vehicle - reference, NED)", fontsize=9.5)
    left.subplots_adjust(left=0.14, right=0.97, top=0.9, bottom=0.1, hspace=0.15)
    # (b) thrusters: T1-T4 horizontal, T5 (one vertical)
    shown = horiz + vert[:1]
    bxs = right.subplots(len(shown), 1, sharex=True, squeeze=False)[:, 0]
    lims = _thrust_limits(log, horiz + vert) if n_thr else None
    spread = None
    if len(vert) > 1:
        V = np.column_stack([log[f"f{k}"] for k in vert])
        spread = float(np.max(np.abs(V - V[:, :1])))
    for i, (a, k) in enumerate(zip(bxs, shown)):
        a.plot(t, log[f"f{k}"], color=C_THR[i % len(C_THR)], lw=0.5)
        if spread is not None and spread > 1e-6 and k == vert[0]:
            for j, kk in enumerate(vert[1:]):
                a.plot(t, log[f"f{kk}"], color=C_THR[(i + 1 + j) % len(C_THR)], lw=0.4, alpha=0.7)
        if lims:
            for lv in (lims[0], -lims[1]):
                a.axhline(lv, color=C_BREACH, lw=0.7, ls="--", alpha=0.7)
        kind = "horizontal" if k in horiz else "vertical"
        a.set_ylabel(f"T{k} [N]\n{kind}", fontsize=8.5)
        a.grid(alpha=0.3)
        a.tick_params(labelsize=8)
        _mark_jumps(a, log)
    bxs[-1].set_xlabel("t [s]")
    bxs[-1].set_xlim(t[0], t[-1])
    bxs[0].set_title("(b) thruster commands (thrust)", fontsize=9.5)
    notes = []
    if spread is not None:
        names = f"T{vert[0]}-T{vert[-1]}"
        if spread <= 1e-6:
            notes.append(f"{names} are identical in this run: with zero roll/pitch moment demand all "
                         f"vertical thrusters\nget the same command, so only T{vert[0]} is shown (as in the paper).")
        else:
            notes.append(f"{names} differ in this run (max spread {spread:.2f} N), all drawn in the "
                         f"T{vert[0]} panel;\nthey are equal when the roll/pitch moment demand is zero.")
    if lims:
        notes.append(f"Red dashed: thrust limits +{lims[0]:.0f} / -{lims[1]:.0f} N.")
    sat = float(np.mean(_flag(log, "saturated"))) if len(t) else 0.0
    notes.append(f"Saturated {100 * sat:.1f} % of ticks. Purple dotted: reference velocity jumps.")
    right.text(0.02, 0.01, "\n".join(notes), ha="left", va="bottom", fontsize=7.5, color="0.25")
    right.subplots_adjust(left=0.14, right=0.97, top=0.9, bottom=0.16, hspace=0.15)
    return _save(fig, path)


def _funnel(log: dict, summary: dict, path: Path) -> Path:
    """The README figure: both funnels, linear axes, labelled in place, no insets."""
    t = log["t"]
    d, ri, ro = log["dist"], log["r_inner"], log["r_outer"]
    yb = log["yaw_bound"]
    fig = _new_figure(10, 6.5)
    fig.suptitle(_title(summary, "Sphere region tracking"), fontsize=11.5)
    a1 = fig.add_subplot(2, 1, 1)
    a2 = fig.add_subplot(2, 1, 2, sharex=a1)
    r1 = _draw_shell(a1, log, inset=False, legend=False, mid=False)
    r2 = _draw_yaw(a2, log, inset=False, legend=False)
    a1.set_yscale("log")
    lo = 0.68 * min(np.nanmin(ri), np.nanmin(d))
    hi = 1.35 * max(np.nanmax(ro), np.nanmax(d))
    a1.set_ylim(lo, hi)
    ticks = [v for v in (0.1, 0.2, 0.3, 0.5, 1.0, 2.0, 3.0, 5.0, 10.0, 20.0) if lo <= v <= hi]
    a1.yaxis.set_major_locator(FixedLocator(ticks))
    a1.yaxis.set_major_formatter(FormatStrFormatter("%g"))
    a1.yaxis.set_minor_formatter(NullFormatter())
    a1.set_ylabel("distance to reference [m]\n(log scale)")
    a2.set_ylabel("|yaw error| [rad]")
    a2.set_xlabel("t [s]")
    k = int(0.55 * (len(t) - 1))
    a1.annotate(f"outer radius {L_OUTER}: shrinks from {ro[0]:.2g} m to {ro[-1]:.2g} m", (t[k], ro[k]),
                xytext=(0, 4), textcoords="offset points", color=C_SHELL, fontsize=9, ha="center")
    a1.annotate(f"inner radius {L_INNER} = {ri[-1]:.2g} m", (t[k], ri[k]), xytext=(0, -6),
                textcoords="offset points", color=C_SHELL, fontsize=9, ha="center", va="top")
    a1.annotate(f"vehicle distance {L_DIST}", (t[int(0.06 * (len(t) - 1))], d[int(0.06 * (len(t) - 1))]),
                xytext=(40, 25), textcoords="offset points", color=C_VEH, fontsize=9,
                arrowprops=dict(arrowstyle="->", color=C_VEH, lw=0.8))
    a2.annotate(f"yaw bound {L_YB}: shrinks from {yb[0]:.2g} to {yb[-1]:.2g} rad", (t[k], yb[k]),
                xytext=(0, 8), textcoords="offset points", color=C_SHELL, fontsize=9, ha="center")
    a2.set_ylim(0, max(np.nanmax(yb), np.nanmax(np.abs(_wrap(log["yaw_err"])))) * 1.12)
    a1.set_title(f"position: the distance must stay inside the green shell  (outside: {r1['outside_s']:.2f} s)",
                 fontsize=9.5)
    a2.set_title(f"yaw: {L_YAW} must stay inside the green funnel  (outside: {r2['outside_s']:.2f} s)",
                 fontsize=9.5)
    handles = [Line2D([], [], color=C_VEH, lw=1.2, label="vehicle"),
               Patch(color=C_SHELL, alpha=0.25, label="permitted region"),
               Line2D([], [], color=C_JUMP, ls=":", label="reference velocity jump"),
               *_switch_handles(log),
               Patch(color=C_BREACH, alpha=0.5, label="outside (breach)")]
    a1.legend(handles=handles, loc="upper right", fontsize=8, framealpha=0.9, ncols=2)
    fig.text(0.5, 0.012, "Shell: sqrt(eps_1b) < ||z_a1|| < sqrt(eps_1a(t)), the domain of the barrier "
             "Lyapunov function V1; both bounds are prescribed by the task, not fitted to the run.",
             ha="center", fontsize=8, color="0.3")
    fig.subplots_adjust(left=0.08, right=0.98, top=0.9, bottom=0.1, hspace=0.32)
    return _save(fig, path)


def plot_run(run_dir) -> list[Path]:
    """Write fig3_trajectory.png, fig4_boundaries.png, fig5_errors_commands.png and funnel.png into the
    run directory; return their paths."""
    run_dir = Path(run_dir)
    log, summary = _load_run(run_dir)
    if len(log.get("t", ())) < 2:
        raise ValueError(f"{run_dir / 'log.npz'}: fewer than two ticks, nothing to plot")
    return [_fig3(log, summary, run_dir / "fig3_trajectory.png"),
            _fig4(log, summary, run_dir / "fig4_boundaries.png"),
            _fig5(log, summary, run_dir / "fig5_errors_commands.png"),
            _funnel(log, summary, run_dir / "funnel.png")]


def plot_tlog(tlog_path, out_dir) -> list[Path]:
    """The funnel figures (fig4_boundaries.png, funnel.png) of rtd's telemetry in a .tlog
    (`analysis.tlog.read_funnel`), written into `out_dir`; return their paths."""
    from analysis.tlog import read_funnel
    tlog_path, out_dir = Path(tlog_path), Path(out_dir)
    log = read_funnel(tlog_path)
    if len(log["t"]) < 2:
        raise ValueError(f"{tlog_path}: fewer than two telemetry periods of rtd with the law running "
                         f"(DEBUG_FLOAT_ARRAY RT_FUNNEL, mode 1), nothing to plot")
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = {"controller": "rtd telemetry", "scenario": tlog_path.name, "seed": "-"}
    return [_fig4(log, summary, out_dir / "fig4_boundaries.png"), _funnel(log, summary, out_dir / "funnel.png")]


# ------------------------------------------------------------------------------------ comparison figures

def _seed_dirs(ctrl_dir: Path) -> list[tuple[int, Path]]:
    out = []
    for p in ctrl_dir.iterdir():
        m = re.fullmatch(r"seed-(\d+)", p.name)
        if m and p.is_dir() and (p / "log.npz").exists():
            out.append((int(m.group(1)), p))
    return sorted(out)


def _controllers(compare_dir: Path) -> dict[str, list[tuple[int, Path]]]:
    found = {p.name: _seed_dirs(p) for p in compare_dir.iterdir() if p.is_dir()}
    found = {k: v for k, v in found.items() if v}
    order = [k for k in _ORDER if k in found] + sorted(k for k in found if k not in _ORDER)
    return {k: found[k] for k in order}


def _summary_of(seed_dir: Path) -> dict:
    sp = seed_dir / "summary.json"
    if sp.exists():
        return json.loads(sp.read_text())
    from .summary import summarize
    log = load_log(seed_dir / "log.npz")
    return summarize(log, _dt(log["t"]))


def _boundaries_compare(ctrls: dict, path: Path) -> Path:
    n = len(ctrls)
    fig = _new_figure(max(4.6 * n, 6.5), 7)
    axes = fig.subplots(2, n, squeeze=False, sharex="col", sharey="row")
    scen, seeds, tops = set(), [], [[], []]
    for j, (key, seeds_dirs) in enumerate(ctrls.items()):
        seed, sd = seeds_dirs[0]
        log, summary = _load_run(sd)
        tops[0].append(max(np.nanmax(log["r_outer"]), np.nanmax(log["dist"])))
        tops[1].append(max(np.nanmax(log["yaw_bound"]), np.nanmax(np.abs(_wrap(log["yaw_err"])))))
        scen.add(str(summary.get("scenario", "?")))
        seeds.append(seed)
        r1 = _draw_shell(axes[0, j], log, legend=False)
        r2 = _draw_yaw(axes[1, j], log, legend=False)
        fig_no = PAPER_FIG.get(key)
        axes[0, j].set_title(f"{_controller_label(key)}" + (f", cf. {fig_no}" if fig_no else "")
                             + f", seed {seed}", fontsize=10)
        for a, r, what in ((axes[0, j], r1, "shell"), (axes[1, j], r2, "funnel")):
            a.text(0.02, 0.03, f"outside {what}: {r['outside_s']:.2f} s ({r['episodes']} ep.)",
                   transform=a.transAxes, fontsize=8, va="bottom",
                   color=C_BREACH if r["outside_s"] > 0 else "0.2",
                   bbox=dict(facecolor="white", edgecolor="none", alpha=0.85, pad=1.5))
        axes[1, j].set_xlabel("t [s]")
        if j:
            axes[0, j].set_ylabel("")
            axes[1, j].set_ylabel("")
    # rows share y: the limits must fit every column
    axes[0, 0].set_ylim(0, 1.08 * max(tops[0]))
    axes[1, 0].set_ylim(0, 1.08 * max(tops[1]))
    handles = [Line2D([], [], color=C_VEH, lw=1.2, label=f"{L_DIST} / {L_YAW}"),
               Line2D([], [], color=C_SHELL, ls="--", label=f"outer bound {L_OUTER} / {L_YB}"),
               Line2D([], [], color=C_SHELL, ls="-.", label=f"inner bound {L_INNER}"),
               Line2D([], [], color=C_SHELL, ls=":", lw=0.8, label=f"{L_MID}"),
               Patch(color=C_SHELL, alpha=0.25, label="permitted region"),
               Line2D([], [], color=C_JUMP, ls=":", label="reference velocity jump"),
               Patch(color=C_BREACH, alpha=0.5, label="outside (breach)")]
    fig.legend(handles=handles, loc="lower center", ncols=4, fontsize=8, frameon=False)
    seed_txt = ", ".join(sorted({str(s) for s in seeds}))
    fig.suptitle(f"Region tracking compared (paper Figs. 4, 6, 8): scenario '{', '.join(sorted(scen))}', "
                 f"seed {seed_txt}. Top: distance vs shell; bottom: |yaw error| vs funnel", fontsize=10.5)
    fig.subplots_adjust(left=0.07, right=0.98, top=0.9, bottom=0.15, hspace=0.18, wspace=0.08)
    return _save(fig, path)


_METRICS = (("dbcd_outside_s", "time outside the shell [s]"),
            ("yaw_outside_s", "time outside the yaw funnel [s]"),
            ("thrust_tv_n_per_s", "thrust total variation [N/s]\n(mean over ticks of sum |df|/dt)"))


def _fmt(v: float) -> str:
    if not np.isfinite(v):
        return "n/a"
    if v == 0:
        return "0"
    return f"{v:.0f}" if abs(v) >= 100 else f"{v:.1f}" if abs(v) >= 1 else f"{v:.2g}"


def _metrics_compare(ctrls: dict, path: Path) -> Path:
    keys = list(ctrls)
    vals = {k: {m: np.array([float(_summary_of(sd).get(m, np.nan)) for _, sd in ctrls[k]]) for m, _ in _METRICS}
            for k in keys}
    scen = set()
    for k in keys:
        scen.add(str(_summary_of(ctrls[k][0][1]).get("scenario", "?")))
    fig = _new_figure(max(10, 3.2 * len(keys) + 4), 5)
    axes = fig.subplots(1, len(_METRICS), squeeze=False)[0]
    xs = np.arange(len(keys))
    colors = [C_THR[i % len(C_THR)] for i in range(len(keys))]
    for a, (m, lab) in zip(axes, _METRICS):
        means = np.array([np.nanmean(vals[k][m]) if np.any(np.isfinite(vals[k][m])) else np.nan for k in keys])
        a.bar(xs, np.nan_to_num(means), color=colors, alpha=0.75, width=0.6, zorder=2)
        for i, k in enumerate(keys):
            v = vals[k][m]
            if v.size > 1:
                jitter = np.linspace(-0.15, 0.15, v.size)
                a.plot(xs[i] + jitter, v, "o", color="0.15", ms=3, zorder=3)
            txt = _fmt(means[i])
            a.annotate(txt, (xs[i], np.nan_to_num(means[i])), xytext=(0, 3), textcoords="offset points",
                       ha="center", fontsize=8.5)
        a.set_xticks(xs, [_controller_label(k) for k in keys], fontsize=8.5, rotation=0)
        a.set_title(lab, fontsize=9.5)
        a.grid(axis="y", alpha=0.3, zorder=0)
        top = np.nanmax(np.concatenate([vals[k][m] for k in keys] + [np.array([0.0])]))
        a.set_ylim(0, top * 1.18 if top > 0 else 1.0)
    n_seeds = ", ".join(f"{_controller_label(k)}: {len(ctrls[k])}" for k in keys)
    fig.suptitle(f"Per-controller metrics, mean over seeds (dots: single seeds), scenario "
                 f"'{', '.join(sorted(scen))}'", fontsize=10.5)
    fig.text(0.5, 0.015, f"seeds per controller: {n_seeds}", ha="center", fontsize=8, color="0.3")
    fig.subplots_adjust(left=0.06, right=0.98, top=0.83, bottom=0.12, wspace=0.3)
    return _save(fig, path)


def plot_comparison(compare_dir) -> list[Path]:
    """For DIR/<controller>/seed-<k>/{log.npz,summary.json}: write DIR/fig_boundaries_compare.png (the
    paper's Figs. 4, 6, 8 side by side, lowest seed of each controller) and DIR/fig_metrics_compare.png
    (mean dbcd_outside_s, yaw_outside_s, thrust_tv_n_per_s per controller)."""
    compare_dir = Path(compare_dir)
    ctrls = _controllers(compare_dir)
    if not ctrls:
        raise FileNotFoundError(f"{compare_dir}: no <controller>/seed-<k>/log.npz found")
    return [_boundaries_compare(ctrls, compare_dir / "fig_boundaries_compare.png"),
            _metrics_compare(ctrls, compare_dir / "fig_metrics_compare.png")]
