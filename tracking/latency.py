"""The odometry latency the BLF law tolerates (issue 14; docs/control-law.md, "Latency").

Near its steady state (the final band, where the loop is stiffest) each channel of the law is, on the
nominal model, an acceleration-level PD loop on its error e (the radial distance or the yaw error;
docs/control-law.md, "Rates", eliminating y = e_dot - lambda_1 e):

    e_ddot = -k_d e_dot - k_p e,
    translation: k_d = beta_1 - lambda_1,  k_p = 4 W_s(m) m - beta_1 lambda_1,   (14), (24) at s = m
    yaw:         k_d = c + beta_2,         k_p = beta_2 c + 2/e,  c = 1 + 1/(2e),   (15), (25), e = rho_inf2^2

and the thrusters answer with a first-order lag T. With latency L the law acts on an estimate: the
sample from t - L carried to t on the nominal model with the wrench commanded since (tracking/estimator.py,
tracking/predict.py). On a plant whose effectiveness differs from the model's by theta
(M_t^-1 = (1 + theta) M_n^-1 on the axis) the estimate errs by theta times the response to the last L's
commands, and the loop becomes (a the lagged acceleration command)

    s^2 (1 + s T) + k_d s + k_p + theta e^{-s L} (k_p + (k_d + k_p L) s) = 0        (L1)

the nominal loop plus the plant's deviation seen L late; at L = 0 it is stable for every theta > -1.
Without a prediction (the law on the late sample) the loop is the plain delayed one,

    s^2 (1 + s T) + (k_d s + k_p) e^{-s L} = 0                                        (L2)

stable for L < phi_m / omega_c (phase margin over crossover). (L1) is stable for theta in
(theta_-(L), theta_+(L)), the nearest real crossings of -1/G(j omega), G = e^{-sL} (k_p + (k_d + k_p L) s) /
(s^2 (1 + s T) + k_d s + k_p) (Nyquist: the nominal loop is stable when k_d > T k_p). The law's command is
held over the control period h: L in (L1), (L2) is the latency plus the hold's mean delay h/2 (with it
(L1) predicts which seeds of field-dvl-ahrs lose the shell at 20, 50 and 100 ms, seed by seed).
Pure math: no I/O.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: the frequency grid of the crossing search, rad/s (the loops cross over at a few Hz)
_W = np.logspace(math.log10(0.05), math.log10(3000.0), 2500)
#: the latency grid step of the limit search, s
STEP_S = 0.001
#: the longest latency (L1) is validated to (field-dvl-ahrs, seeds 0-9: 0 s outside up to 100 ms with the
#: effectiveness estimate; at 200 ms 7 seeds of 10 lose the shell with the effectiveness identified to a few
#: per cent, and even with the plant's exact model on 2 of 2: something (L1) does not hold limits there)
VALIDATED_S = 0.1


def theta_bounds(f: float) -> tuple[float, float]:
    """The effectiveness error theta = M_t^-1 M_n - 1 of an inertia within [1 - f, 1 + f] of the
    nominal: [1/(1+f) - 1, 1/(1-f) - 1]."""
    return 1.0 / (1.0 + f) - 1.0, 1.0 / (1.0 - f) - 1.0


def channel_gains(boundaries, gains) -> dict:
    """{"translation": (k_d, k_p), "yaw": (k_d, k_p)}: the linearised law at the final band, s^-1, s^-2."""
    a, b = boundaries.rho_inf1 ** 2, boundaries.eps_1b
    m = 0.5 * (a + b)
    lam1 = -(a + b) * (a + b + 4.0) / (a - b) ** 2          # 2 m c_s(m), (14)
    Ws = 8.0 / (a - b) ** 2                                  # dW/ds at m, (6)
    e = boundaries.rho_inf2 ** 2
    c = 1.0 + 1.0 / (2.0 * e)                                # (15) at z_2 = 0
    return {"translation": (gains.beta_1 - lam1, 4.0 * Ws * m - gains.beta_1 * lam1),
            "yaw": (c + gains.beta_2, gains.beta_2 * c + 2.0 / e)}


def nominal_stable(k_d: float, k_p: float, T: float) -> bool:
    """Routh for T s^3 + s^2 + k_d s + k_p (all coefficients positive): k_d > T k_p."""
    return k_d > 0 and k_p > 0 and k_d > T * k_p


def mismatch_margin(k_d: float, k_p: float, T: float, L: float) -> tuple[float, float]:
    """(theta_-, theta_+): (L1) is stable for theta_- < theta < theta_+ (the nominal loop stable)."""
    s = 1j * _W
    G = np.exp(-s * L) * (k_p + (k_d + k_p * L) * s) / (T * s ** 3 + s ** 2 + k_d * s + k_p)
    im = G.imag
    idx = np.flatnonzero(np.sign(im[:-1]) != np.sign(im[1:]))
    lo, hi = -math.inf, math.inf
    for i in idx:                                  # Re G at the crossing, linearly interpolated
        w = im[i] / (im[i] - im[i + 1])
        re = float(G.real[i] + w * (G.real[i + 1] - G.real[i]))
        if re < 0:
            hi = min(hi, -1.0 / re)
        elif re > 0:
            lo = max(lo, -1.0 / re)
    return lo, hi


def delay_limit(k_d: float, k_p: float, T: float) -> float:
    """The largest L for which (L2) is stable: phase margin / crossover of (k_d s + k_p)/(s^2 (1 + sT))."""
    mag = np.abs((k_d * 1j * _W + k_p) / ((1j * _W) ** 2 * (1 + 1j * _W * T)))
    i = int(np.flatnonzero(mag >= 1.0)[-1])
    wc = float(_W[i])
    pm = math.pi + math.atan2(k_d * wc, k_p) - math.pi - math.atan(wc * T)
    return max(pm, 0.0) / wc


@dataclass(frozen=True)
class LatencyLimit:
    limit_s: float            # the largest tolerated latency (the search's l_max when none limits it)
    channel: str              # the channel that sets it ("" when l_max does)
    theta: tuple              # the effectiveness range checked (None: no prediction, (L2))
    bounded: bool             # False: no channel limits it below l_max


def latency_limit(boundaries, gains, time_constant_s: float, uncertainty: float | None,
                  period_s: float = 0.0, l_max: float = 0.5) -> LatencyLimit:
    """The largest odometry latency these boundaries and gains tolerate at control period period_s.
    uncertainty: the effectiveness error f the prediction over the latency window may have (the declared
    inertia uncertainty, or the effectiveness estimate's residual): (L1) at L + period_s/2 must hold for
    every theta in theta_bounds(f) at every latency up to the limit; None: the law runs on the late
    sample without a prediction, (L2). Searched on a STEP_S grid up to l_max (the estimator's
    history_s: older samples are not corrected where they belong)."""
    T = float(time_constant_s)
    hold = 0.5 * float(period_s)
    ch = channel_gains(boundaries, gains)
    if any(not nominal_stable(kd, kp, T) for kd, kp in ch.values()):
        bad = next(k for k, (kd, kp) in ch.items() if not nominal_stable(kd, kp, T))
        return LatencyLimit(0.0, bad, None if uncertainty is None else theta_bounds(uncertainty), True)
    if uncertainty is None:
        lims = {k: max(delay_limit(kd, kp, T) - hold, 0.0) for k, (kd, kp) in ch.items()}
        k = min(lims, key=lims.get)
        if lims[k] >= l_max:
            return LatencyLimit(float(l_max), "", None, False)
        return LatencyLimit(float(lims[k]), k, None, True)
    lo, hi = theta_bounds(uncertainty)
    n = int(round(l_max / STEP_S))
    for j in range(0, n + 1):
        L = j * STEP_S
        for k, (kd, kp) in ch.items():
            tm, tp = mismatch_margin(kd, kp, T, L + hold)
            if not (tm < lo and hi < tp):
                return LatencyLimit(max(j - 1, 0) * STEP_S, k, (lo, hi), True)
    return LatencyLimit(float(l_max), "", (lo, hi), False)


def prediction_uncertainty(estimator, predicted: bool):
    """The effectiveness error the latency window's prediction may have: None without a prediction (the law
    on the late sample); the estimate's residual (estimator.effectiveness_residual) when the estimator
    identifies the effectiveness online; else the declared inertia uncertainty (estimator.model_uncertainty)."""
    if not predicted:
        return None
    if estimator.enabled and estimator.effectiveness_time_s > 0:
        return estimator.effectiveness_residual
    return estimator.model_uncertainty


def check_latency(latency_s: float, boundaries, gains, time_constant_s: float, estimator, predicted: bool,
                  key: str, period_s: float = 0.0) -> LatencyLimit | None:
    """Refuse (ConfigError naming key) a declared odometry latency above latency_limit(...) with the
    uncertainty prediction_uncertainty(estimator, predicted); None for latency 0 (unknown: no check).
    With the estimator on, its history_s (a later sample is not corrected where it belongs) caps it too."""
    uncertainty = prediction_uncertainty(estimator, predicted)
    identified = estimator.enabled and estimator.effectiveness_time_s > 0
    history_s = estimator.history_s if estimator.enabled else None
    from vehicle.params import ConfigError
    L = float(latency_s)
    if L <= 0:
        return None
    if history_s is not None and L > history_s + 1e-12:
        raise ConfigError(f"{key}: {1e3 * L:g} ms is beyond estimator.history_s ({history_s:g} s): a sample "
                          f"that late is not corrected where it belongs; raise history_s or reduce the latency")
    if uncertainty is not None and L > VALIDATED_S + 1e-12:
        raise ConfigError(f"{key}: {1e3 * L:g} ms is beyond the {1e3 * VALIDATED_S:g} ms up to which the latency "
                          f"model is validated (docs/control-law.md 'Latency': at 200 ms the shell is lost even "
                          f"with an exact model); reduce the latency")
    lim = latency_limit(boundaries, gains, time_constant_s, uncertainty, period_s, l_max=L)
    if lim.bounded and lim.limit_s < L - 1e-12:
        if uncertainty is None:
            why = "with the law on the late sample (no prediction: [estimator] off)"
            fix = "[estimator] enabled = true (the prediction over the latency window)"
        else:
            why = (f"with an effectiveness error of up to {100 * uncertainty:g} % in the prediction over the "
                   f"latency window (theta in [{lim.theta[0]:.3f}, {lim.theta[1]:.3f}])")
            fix = "" if identified else "estimator.effectiveness_time_s > 0 (the online effectiveness estimate)"
        raise ConfigError(
            f"{key}: {1e3 * L:g} ms is above the {1e3 * lim.limit_s:.0f} ms the {lim.channel} channel tolerates "
            f"{why} at the final band (docs/control-law.md 'Latency': rho_inf1, eps_1b, rho_inf2, beta and the "
            f"thrusters' lag set it); remedy: a wider final band (rho_inf1, rho_inf2), less latency"
            + (f", or {fix}" if fix else ""))
    return lim
