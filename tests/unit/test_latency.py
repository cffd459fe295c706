"""Odometry latency (issue 14; docs/control-law.md "Latency"): the delayed-loop model (L1), (L2) of
tracking/latency.py against a time-domain simulation of the loop it stands for, the limit for Table I,
the refusal at configuration load (scenario and rtd), and the online wrench-effectiveness estimate of
tracking/estimator.py on field-dvl-ahrs (the shell lost without it, held with it)."""
import dataclasses
import tomllib
from pathlib import Path

import numpy as np
import pytest

from sitl.run import run_closed_loop
from sitl.scenario import load_scenario, scenario_from_dict
from tracking.estimator import EstimatorSpec
from tracking.latency import (channel_gains, check_latency, delay_limit, latency_limit, mismatch_margin,
                              theta_bounds)
from tracking.laws import gains_for
from tracking.rates import translational_matrix, yaw_matrix
from vehicle.dynamics import Model
from vehicle.params import ConfigError

ROOT = Path(__file__).resolve().parents[2]
SCEN = ROOT / "sitl" / "scenarios"
GAINS = gains_for("blf", None, "controller.blf")
T = 0.1                                               # ODIN's thruster time constant


def _boundaries(**kw):
    return dataclasses.replace(load_scenario(str(SCEN / "field-dvl-ahrs.toml")).boundaries, **kw)


def _simulate(k_d, k_p, L, theta, predicted=True, t_end=6.0, dt=2e-4):
    """The loop (L1)/(L2) stand for, in the time domain: a plant p_ddot = (1 + theta) a, a the command
    through the lag T; the law a_c = -k_d v_hat - k_p p_hat on the sample from t - L carried to t on the
    nominal model (p_n, v_n: the response to a with theta = 0), or on the sample itself. Returns the
    ratio of the error's peak over the last second to the second before (> 1: growing)."""
    n, d = int(round(t_end / dt)), int(round(L / dt))
    p, v, a = np.zeros(n + 1), np.zeros(n + 1), np.zeros(n + 1)
    pn, vn = np.zeros(n + 1), np.zeros(n + 1)
    p[0] = 0.01
    for k in range(n):
        j = max(k - d, 0)
        if predicted:
            ph = p[j] + L * (v[j] - vn[j]) + pn[k] - pn[j]
            vh = v[j] + vn[k] - vn[j]
        else:
            ph, vh = p[j], v[j]
        ac = -k_d * vh - k_p * ph
        a[k + 1] = a[k] + dt * (ac - a[k]) / T
        v[k + 1] = v[k] + dt * (1.0 + theta) * a[k]
        p[k + 1] = p[k] + dt * v[k]
        vn[k + 1] = vn[k] + dt * a[k]
        pn[k + 1] = pn[k] + dt * vn[k]
    m = int(round(1.0 / dt))
    return np.abs(p[-m:]).max() / np.abs(p[-2 * m:-m]).max()


def test_channel_gains_are_the_rates_linearisation():
    """k_d, k_p are -trace and det of the 2x2 matrices of tracking/rates.py (the same loop as a PD)."""
    b = _boundaries()
    g = channel_gains(b, GAINS)
    for name, M in (("translation", translational_matrix(b, GAINS.beta_1)), ("yaw", yaw_matrix(b, GAINS.beta_2))):
        k_d, k_p = g[name]
        assert k_d == pytest.approx(-np.trace(M)) and k_p == pytest.approx(np.linalg.det(M))


@pytest.mark.parametrize("L", [0.02, 0.05])
def test_mismatch_margin_is_the_stability_boundary_of_the_delayed_loop(L):
    """(L1): just inside theta_+ the simulated loop decays, just outside it grows; theta_- likewise."""
    k_d, k_p = channel_gains(_boundaries(), GAINS)["yaw"]
    lo, hi = mismatch_margin(k_d, k_p, T, L)
    assert 0 < hi < 1 and -50 < lo < -1
    assert _simulate(k_d, k_p, L, 0.9 * hi) < 1.0 < _simulate(k_d, k_p, L, 1.1 * hi)
    assert _simulate(k_d, k_p, L, 0.0) < 0.1               # the nominal loop itself is well damped


def test_mismatch_margin_without_latency_is_unbounded_above():
    k_d, k_p = channel_gains(_boundaries(), GAINS)["translation"]
    lo, hi = mismatch_margin(k_d, k_p, T, 0.0)
    assert hi == np.inf and lo <= -1.0


def test_delay_limit_is_the_stability_boundary_without_prediction():
    k_d, k_p = channel_gains(_boundaries(), GAINS)["translation"]
    L = delay_limit(k_d, k_p, T)
    assert 0.005 < L < 0.02
    assert _simulate(k_d, k_p, 0.9 * L, 0.0, predicted=False) < 1.0 < _simulate(k_d, k_p, 1.1 * L, 0.0, predicted=False)


def test_latency_limit_for_table_i():
    """Table I, T = 0.1 s, 50 Hz control (the hold adds h/2 = 10 ms): 5 ms with a 40 % inertia uncertainty
    (field-dvl-ahrs without the effectiveness estimate: 20 ms loses the shell on 4 seeds of 10), 33 ms
    with 20 %, none without a prediction (measured: one tick late loses the shell on 3 seeds of 3), 310 ms
    with the identified effectiveness's 10 % residual; a wider final band tolerates more."""
    b = _boundaries()
    lim = {f: latency_limit(b, GAINS, T, f, 0.02).limit_s for f in (0.4, 0.2, 0.1)}
    assert lim[0.4] == pytest.approx(0.005, abs=1e-3) and lim[0.2] == pytest.approx(0.033, abs=1e-3)
    assert lim[0.1] == pytest.approx(0.31, abs=0.01)
    assert latency_limit(b, GAINS, T, None, 0.02).limit_s < 0.001
    assert latency_limit(b, GAINS, T, 0.4, 0.01).limit_s == pytest.approx(0.010, abs=1e-3)   # 100 Hz
    assert latency_limit(_boundaries(rho_inf1=0.8, rho_inf2=0.2), GAINS, T, 0.4, 0.02).limit_s > 5 * lim[0.4]
    assert latency_limit(b, GAINS, T, 0.0, 0.02).bounded is False
    assert theta_bounds(0.4) == pytest.approx((-0.4 / 1.4, 0.4 / 0.6))


def test_the_limit_predicts_which_seeds_lose_the_shell():
    """(L1) at L + h/2 with each seed's own yaw and translational effectiveness error (the plant's
    perturbation): unstable exactly on the seeds field-dvl-ahrs (nominal inertia, seeds 0-9, 200 s)
    loses the shell on: 0, 2, 5, 7 at 20 ms; 0, 1, 2, 5, 7, 9 at 50 and 100 ms."""
    sc = load_scenario(str(SCEN / "field-dvl-ahrs.toml"))
    ch = channel_gains(sc.boundaries, GAINS)
    Mn = Model(sc.vehicle)
    lost = {0.02: {0, 2, 5, 7}, 0.05: {0, 1, 2, 5, 7, 9}, 0.1: {0, 1, 2, 5, 7, 9}}
    theta = {}
    for seed in range(10):
        Mt = Model(sc.with_overrides(seed=seed).true_vehicle())
        theta[seed] = (np.diag(Mt.M1_inv @ Mn.M1) - 1.0, np.diag(Mt.M2_inv @ Mn.M2)[2] - 1.0)
    for L, seeds in lost.items():
        mt = mismatch_margin(*ch["translation"], T, L + sc.dt / 2)
        my = mismatch_margin(*ch["yaw"], T, L + sc.dt / 2)
        unstable = {s for s, (tt, ty) in theta.items()
                    if tt.max() >= mt[1] or tt.min() <= mt[0] or not my[0] < ty < my[1]}
        assert unstable == seeds, L


def _scenario_dict(**sensors):
    d = tomllib.loads((SCEN / "field-dvl-ahrs.toml").read_text())
    d["sensors"] = d["sensors"] | sensors
    return d


def test_scenario_refuses_a_latency_above_the_limit():
    d = _scenario_dict()
    d["estimator"] = d["estimator"] | {"effectiveness_time_s": 0.0}
    with pytest.raises(ConfigError, match=r"sensors\.latency_s: 50 ms is above the 5 ms .* 40 %.*"
                                          r"wider final band.*less latency.*effectiveness_time_s"):
        scenario_from_dict(d)
    d["estimator"]["model_uncertainty"] = 0.2                 # a 20 % uncertainty tolerates 33 ms
    with pytest.raises(ConfigError, match=r"33 ms"):
        scenario_from_dict(d)
    d["sensors"]["latency_s"] = 0.03
    scenario_from_dict(d)
    d["sensors"] |= {"latency_s": 0.05, "latency_check": "off"}  # measurements beyond the limit
    scenario_from_dict(d)
    assert scenario_from_dict(_scenario_dict()).estimator.effectiveness_time_s == 20.0   # as shipped: accepted
    with pytest.raises(ConfigError, match=r"sensors\.latency_check"):
        scenario_from_dict(_scenario_dict(latency_check="warn"))


def test_scenario_without_a_prediction_has_the_plain_delay_limit():
    d = _scenario_dict(between_samples="hold")
    d["estimator"] = {"enabled": False}
    with pytest.raises(ConfigError, match=r"sensors\.latency_s: 50 ms is above the 0 ms .*no prediction"):
        scenario_from_dict(d)


def test_rtd_refuses_a_declared_latency_above_the_limit():
    from daemon.config import config_from_dict
    base = ROOT / "daemon" / "config" / "sitl.toml"
    d = tomllib.loads(base.read_text())
    d["odometry"] = dict(d.get("odometry", {})) | {"latency_s": 0.05}
    d["estimator"] = {"enabled": True}
    with pytest.raises(ConfigError, match=r"odometry\.latency_s: 50 ms is above the 10 ms .* 40 %"):   # 100 Hz
        config_from_dict(d, base_dir=base.parent)
    d["estimator"] = {"enabled": True, "effectiveness_time_s": 20.0}
    config_from_dict(d, base_dir=base.parent)
    d["estimator"] = {"enabled": False}
    with pytest.raises(ConfigError, match=r"odometry\.latency_s: 50 ms is above the 5 ms .*no prediction"):
        config_from_dict(d, base_dir=base.parent)
    d["odometry"]["latency_s"] = 0.0                          # unknown: no check
    config_from_dict(d, base_dir=base.parent)
    d["odometry"]["latency_s"] = -1.0
    with pytest.raises(ConfigError, match=r"odometry\.latency_s"):
        config_from_dict(d, base_dir=base.parent)


def test_check_latency_caps_at_the_estimators_history_and_the_validated_range():
    spec = EstimatorSpec(enabled=True, effectiveness_time_s=20.0, history_s=0.05)
    with pytest.raises(ConfigError, match=r"k: 80 ms is beyond estimator\.history_s"):
        check_latency(0.08, _boundaries(), GAINS, T, spec, True, "k", 0.02)
    spec = EstimatorSpec(enabled=True, effectiveness_time_s=20.0)
    assert latency_limit(_boundaries(), GAINS, T, 0.1, 0.02).limit_s > 0.2      # (L1) alone would allow it
    with pytest.raises(ConfigError, match=r"k: 200 ms is beyond the 100 ms up to which the latency model is validated"):
        check_latency(0.2, _boundaries(), GAINS, T, spec, True, "k", 0.02)
    assert check_latency(0.1, _boundaries(), GAINS, T, spec, True, "k", 0.02).limit_s == pytest.approx(0.1)
    assert check_latency(0.0, _boundaries(), GAINS, T, spec, True, "k", 0.02) is None


def test_effectiveness_estimate_holds_the_shell_at_50_ms_latency():
    """field-dvl-ahrs seed 0, 40 s: on the nominal inertia the prediction over the 50 ms window misses the
    yaw inertia's 39 % (the yaw loop oscillates at ~3 Hz, the thrust RMS doubles, the shell is lost);
    with the online estimate the shell holds; the estimate is within 5 % (yaw), 8 % (x, y, z) of the plant."""
    sc = load_scenario(str(SCEN / "field-dvl-ahrs.toml")).with_overrides(seed=0, duration_s=40.0)
    assert sc.estimator.effectiveness_time_s > 0
    off = dataclasses.replace(sc, estimator=dataclasses.replace(sc.estimator, effectiveness_time_s=0.0))
    _, s_off = run_closed_loop(off)
    import tracking.estimator as te
    seen = {}
    step = te.EstimatingController.step_sample

    def spy(self, *a, **k):
        seen["est"] = self.estimator
        return step(self, *a, **k)
    te.EstimatingController.step_sample = spy
    try:
        _, s_on = run_closed_loop(sc)
    finally:
        te.EstimatingController.step_sample = step
    assert s_off["dbcd_outside_s"] > 0.5 and s_on["dbcd_outside_s"] == 0.0
    assert s_on["thrust_rms_n"] < 0.7 * s_off["thrust_rms_n"]
    Mn, Mt = Model(sc.vehicle), Model(sc.true_vehicle())
    g_true = np.concatenate((np.diag(Mt.M1_inv @ Mn.M1), np.diag(Mt.M2_inv @ Mn.M2)))
    g = seen["est"].effectiveness()
    assert g[5] == pytest.approx(g_true[5], rel=0.05) and g_true[5] > 1.3           # yaw: 39 % lighter
    np.testing.assert_allclose(g[:3], g_true[:3], rtol=0.08)
    assert g[3] == g[4] == 1.0                                                       # roll, pitch: not identified


def test_effectiveness_off_is_the_nominal_prediction():
    """effectiveness_time_s = 0: the gains stay 1 whatever the samples say (the prediction as before)."""
    sc = load_scenario(str(SCEN / "field-dvl-ahrs.toml")).with_overrides(seed=0, duration_s=3.0)
    from tracking.estimator import EstimatingController
    from tracking.laws import make_controller
    spec = dataclasses.replace(sc.estimator, effectiveness_time_s=0.0)
    ctrl = EstimatingController(make_controller("blf", sc.controller_params, sc.reference(), sc.boundaries,
                                                period=sc.dt), spec)
    est = ctrl.estimator
    eta, nu = np.array(sc.eta0), np.array(sc.nu0)
    for k in range(50):
        t = k * sc.dt
        ctrl.step_sample(t, True, t, eta, nu + 0.01 * k)
    assert np.all(est.effectiveness() == 1.0)
