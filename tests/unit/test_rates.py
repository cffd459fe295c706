"""Issue 14, "Rates": the control-rate check inverted (the narrowest final band for a rate), the rate rule
(refuse | widen) in rtd and scenarios, and the odometry-rate check (docs/control-law.md, "Rates")."""
import dataclasses
import math
from pathlib import Path

import pytest

from tracking.blf import BlfGains
from tracking.controller import Boundaries
from tracking.rates import (BAND_STEP, H_MAX, H_SMOOTH, band_for_rate, band_margins, minimum_odometry_rates_hz,
                            minimum_rate_hz, minimum_sample_rate_hz, narrowest_rho_inf1, narrowest_rho_inf2,
                            translational_mode, yaw_mode)
from vehicle.params import ConfigError

SCEN = Path(__file__).resolve().parents[2] / "sitl" / "scenarios"
RTD = {"reference": {"type": "paper_dubins"}}


def rtd(**tables):
    from daemon.config import config_from_dict
    return config_from_dict({**RTD, **tables})


# ---- the inversion ------------------------------------------------------------------------------------

@pytest.mark.parametrize("rate", [35.0, 20.0, 10.0, 5.0, 2.0])
@pytest.mark.parametrize("h_max", [H_MAX, H_SMOOTH])
def test_the_narrowest_band_passes_and_one_step_narrower_fails(rate, h_max):
    g = BlfGains()
    r1 = narrowest_rho_inf1(0.09, g.beta_1, rate, h_max)
    r2 = narrowest_rho_inf2(g.beta_2, rate, h_max)
    assert translational_mode(r1, 0.09, g.beta_1) / rate <= h_max
    assert translational_mode(r1 - BAND_STEP, 0.09, g.beta_1) / rate > h_max
    assert yaw_mode(r2, g.beta_2) / rate <= h_max
    assert yaw_mode(r2 - BAND_STEP, g.beta_2) / rate > h_max
    # the same figures as the check itself: the minimum rate of that band is at most the rate
    assert minimum_rate_hz(Boundaries(rho_inf1=r1, rho_inf2=r2), g) * H_MAX / h_max <= rate + 1e-9


def test_modes_agree_with_the_check_and_fall_as_the_band_widens():
    from tracking.rates import fastest_modes
    g = BlfGains()
    lt, ly = fastest_modes(Boundaries(), g)
    assert translational_mode(0.5, 0.09, 0.3) == pytest.approx(lt, rel=1e-12)
    assert yaw_mode(0.1, 0.3) == pytest.approx(ly, rel=1e-12)
    import numpy as np
    for beta in (0.3, 3.0):           # falling while above max(1, beta), never back above it (bisection's premise)
        floor = max(1.0, beta)
        for modes in (np.array([translational_mode(r, 0.09, beta) for r in np.geomspace(0.3001, 100, 400)]),
                      np.array([yaw_mode(r, beta) for r in np.geomspace(1e-3, 100, 400)])):
            above = modes > floor
            assert np.all(np.diff(modes)[above[:-1]] < 0)
            first_below = int(np.argmin(above))
            assert first_below > 0 and not np.any(above[first_below:])
            assert modes[-1] == pytest.approx(floor, rel=0.01)


def test_no_band_when_beta_is_too_fast_for_the_rate():
    # |lambda_f| -> max(1, beta) for a wide band: beta = 30 s^-1 needs H f > 30, i.e. f > 22.5 Hz
    assert narrowest_rho_inf1(0.09, 30.0, 20.0) is None and narrowest_rho_inf2(30.0, 20.0) is None
    assert narrowest_rho_inf1(0.09, 30.0, 25.0) is not None
    assert narrowest_rho_inf1(0.09, 0.3, 0.7) is None           # and 1 s^-1 itself: f > 0.75 Hz
    b, g = Boundaries(), BlfGains()
    assert band_for_rate(b, g, 100.0) == (0.5, 0.1)             # a passing channel keeps its band


def test_refusal_names_the_minimum_rate_and_the_band_that_passes():
    with pytest.raises(ConfigError) as e:
        rtd(loop={"rate_hz": 20.0})
    msg = str(e.value)
    r1, r2 = band_for_rate(Boundaries(), BlfGains(), 20.0)
    w1, w2 = band_for_rate(Boundaries(), BlfGains(), 20.0, H_SMOOTH)
    assert msg.startswith("loop.rate_hz: 20 Hz is below the minimum 40.2 Hz")
    assert f"rho_inf1 >= {r1:.3f} m" in msg and f"rho_inf2 >= {r2:.3f} rad" in msg
    assert f'loop.rate_rule = "widen" runs on rho_inf1 >= {w1:.3f} m' in msg and f"{w2:.3f} rad" in msg
    # the scenario names its own keys
    from sitl.run import run_closed_loop
    from sitl.scenario import load_scenario
    sc = load_scenario("paper")
    with pytest.raises(ConfigError, match=r'control_rate_hz: 20 Hz .* rate_rule = "widen" runs on'):
        run_closed_loop(dataclasses.replace(sc, control_rate_hz=20.0).with_overrides(duration_s=0.1))
    # only the channel that fails is named: a wide yaw band passes at 20 Hz
    with pytest.raises(ConfigError) as e:
        rtd(loop={"rate_hz": 20.0}, boundaries={"rho_inf2": 0.3})
    assert "rho_inf1 >=" in str(e.value) and "rho_inf2 >=" not in str(e.value)


def test_beta_too_fast_is_named():
    with pytest.raises(ConfigError, match=r"no rho_inf1 passes: lower controller\.blf\.beta_1"):
        rtd(loop={"rate_hz": 20.0, "rate_rule": "widen"}, controller={"blf": {"beta_1": 30.0}})


# ---- the rate rule ------------------------------------------------------------------------------------

def test_widen_runs_rtd_on_the_widened_band_and_says_so(capsys, tmp_path):
    w1, w2 = band_for_rate(Boundaries(), BlfGains(), 20.0, H_SMOOTH)
    cfg = rtd(loop={"rate_hz": 20.0, "rate_rule": "widen"})
    assert (cfg.boundaries.rho_inf1, cfg.boundaries.rho_inf2) == (w1, w2) and w1 > 0.5 and w2 > 0.1
    assert "the guarantee is the widened band" in cfg.rate_note and f"{w1:.3f}" in cfg.rate_note
    ctrl = cfg.make_controller()        # the law, and what its telemetry (rtctl status) shows, use that band
    rep = ctrl.report(500.0, _pose_at(ctrl, 500.0), ctrl.reference.sample(500.0))
    assert rep.r_outer == pytest.approx(w1, abs=1e-6) and rep.yaw_bound == pytest.approx(w2, abs=1e-6)
    # a fast enough loop is not touched, and refuse (the default) refuses
    assert rtd(loop={"rate_hz": 50.0, "rate_rule": "widen"}).boundaries == Boundaries()
    assert rtd(loop={"rate_hz": 50.0, "rate_rule": "widen"}).rate_note == ""
    # rtd --check prints the note
    from daemon.main import main
    p = tmp_path / "rtd.toml"
    p.write_text('[loop]\nrate_hz = 20.0\nrate_rule = "widen"\n[reference]\ntype = "paper_dubins"\n')
    assert main(["--config", str(p), "--check"]) == 0
    assert "final band widened (h |lambda_f| <= 1)" in capsys.readouterr().err



def test_widen_keeps_the_configured_band_in_the_parameters():
    """BND_RHOINF1 / BND_RHOINF2 report the configured band, not the widened one (docs/control-law.md,
    Rates): a GCS that writes back what it read does not pin the widened band into the state file."""
    from daemon.params import BY_KEY, value_of
    cfg = rtd(loop={"rate_hz": 20.0, "rate_rule": "widen"})
    assert cfg.boundaries.rho_inf1 > 0.5 and cfg.boundaries.rho_inf2 > 0.1
    assert value_of(cfg, BY_KEY["boundaries.rho_inf1"]) == 0.5 and value_of(cfg, BY_KEY["boundaries.rho_inf2"]) == 0.1
    assert value_of(cfg, BY_KEY["boundaries.eps_1b"]) == pytest.approx(0.09)
    assert value_of(rtd(loop={"rate_hz": 50.0}), BY_KEY["boundaries.rho_inf1"]) == 0.5

def _pose_at(ctrl, t):
    import numpy as np
    eta = np.zeros(6)
    eta[:3] = ctrl.reference.sample(t).p + np.array([0.45, 0.0, 0.0])
    eta[5] = ctrl.reference.sample(t).psi
    return eta


def test_rate_rule_is_validated_naming_the_key():
    with pytest.raises(ConfigError, match=r"loop\.rate_rule: expected one of refuse, widen"):
        rtd(loop={"rate_rule": "scale"})
    from sitl.scenario import scenario_from_dict
    import tomllib
    d = tomllib.loads((SCEN / "paper.toml").read_text())
    with pytest.raises(ConfigError, match=r"rate_rule: expected one of refuse, widen"):
        scenario_from_dict({**d, "rate_rule": "scale"})


def test_widen_that_exceeds_the_initial_band_is_refused():
    with pytest.raises(ConfigError, match=r"loop\.rate_rule: .* wider than the initial band"):
        rtd(loop={"rate_hz": 5.0, "rate_rule": "widen"}, boundaries={"rho_02": 0.2})


def test_scenario_widen_runs_at_20_hz():
    import tomllib
    from sitl.run import run_closed_loop
    from sitl.scenario import scenario_from_dict
    d = tomllib.loads((SCEN / "paper.toml").read_text())
    d["control_rate_hz"] = 20.0
    sc = scenario_from_dict({**d, "rate_rule": "widen"})
    w1, w2 = band_for_rate(Boundaries(), BlfGains(), 20.0, H_SMOOTH)
    assert (sc.boundaries.rho_inf1, sc.boundaries.rho_inf2) == (w1, w2) and "widened" in sc.rate_note
    rec, s = run_closed_loop(sc.with_overrides(duration_s=1.0))     # not refused
    assert s["ticks"] == 20 and rec.col("r_outer")[-1] > w1
    refused = scenario_from_dict(d)                                  # refuse: the band as configured
    assert refused.boundaries == sc.boundaries.__class__(**{**dataclasses.asdict(sc.boundaries),
                                                            "rho_inf1": 0.5, "rho_inf2": 0.1})
    with pytest.raises(ConfigError, match="control_rate_hz: 20 Hz is below"):
        run_closed_loop(refused.with_overrides(duration_s=0.1))


def test_field_20hz_widens_table_i():
    from sitl.scenario import load_scenario
    sc = load_scenario(str(SCEN / "field-20hz.toml"))
    assert sc.control_rate_hz == 20.0 and sc.rate_rule == "widen" and sc.estimator.enabled
    assert sc.sensors.latency_s == 0.0 and sc.sensors.odometry_rate_hz == 5.0
    assert (sc.boundaries.rho_inf1, sc.boundaries.rho_inf2) == band_for_rate(Boundaries(), BlfGains(), 20.0,
                                                                              H_SMOOTH)


# ---- the odometry-rate check --------------------------------------------------------------------------

def test_odometry_rate_limits_by_hand():
    b = Boundaries()
    r_m = math.sqrt((0.25 + 0.09) / 2)
    m1, m2 = band_margins(b)
    assert m1 == pytest.approx(min(0.5 - r_m, r_m - 0.3)) and m2 == 0.1
    # e(T) = a_u T^2 / 2 = margin at T = 1 / f_min
    f = minimum_sample_rate_hz(0.1, 3.2)
    assert 3.2 * (1 / f) ** 2 / 2 == pytest.approx(0.1)
    fp, fa = minimum_odometry_rates_hz(b, 0.5, 8.0, model_error=0.4)
    assert fp == pytest.approx(math.sqrt(0.2 / (2 * m1))) and fa == pytest.approx(math.sqrt(3.2 / 0.2))
    # a wider band tolerates slower odometry
    assert minimum_odometry_rates_hz(Boundaries(rho_inf1=0.8, rho_inf2=0.2), 0.5, 8.0) < (fp, fa)


def test_odometry_rate_refused_in_rtd_with_the_estimator():
    est = {"enabled": True}
    with pytest.raises(ConfigError, match=r"odometry\.rate_hz: 0\.5 Hz is below the minimum 1\.09 Hz"):
        rtd(estimator=est, odometry={"rate_hz": 0.5, "attitude_rate_hz": 100.0})
    with pytest.raises(ConfigError, match=r"odometry\.rate_hz \(attitude with the position samples\): 3 Hz "
                                          r"is below the minimum 3\.99 Hz"):
        rtd(estimator=est, odometry={"rate_hz": 3.0})
    with pytest.raises(ConfigError, match=r"odometry\.attitude_rate_hz: 3 Hz"):
        rtd(estimator=est, odometry={"rate_hz": 5.0, "attitude_rate_hz": 3.0})
    rtd(estimator=est, odometry={"rate_hz": 5.0})                               # one 5 Hz stream
    rtd(estimator=est, odometry={"rate_hz": 1.2, "attitude_rate_hz": 100.0})    # a 1.2 Hz DVL + an AHRS
    rtd(estimator=est)                                      # not declared: not checked
    with pytest.raises(ConfigError, match=r"without \[estimator\]"):   # no estimator: the control-rate check
        rtd(odometry={"rate_hz": 0.5})
    with pytest.raises(ConfigError, match=r"odometry\.rate_hz: must be in \[0, 1000\]"):
        rtd(odometry={"rate_hz": -1.0})


def test_odometry_rate_refused_in_a_scenario():
    import tomllib
    from sitl.scenario import scenario_from_dict
    d = tomllib.loads((SCEN / "field-dvl-ahrs.toml").read_text())
    scenario_from_dict(d)                                   # 5 Hz DVL + 100 Hz AHRS
    d["sensors"]["odometry_rate_hz"] = 0.5
    with pytest.raises(ConfigError, match=r"sensors\.odometry_rate_hz: 0\.5 Hz is below the minimum"):
        scenario_from_dict(d)
    d["sensors"].update(odometry_rate_hz=3.0, attitude_rate_hz=0.0)
    with pytest.raises(ConfigError, match=r"sensors\.odometry_rate_hz \(attitude with the position"):
        scenario_from_dict(d)
    d["estimator"]["enabled"] = False
    d["sensors"]["between_samples"] = "hold"                # the law on held samples: not this check
    d["sensors"]["latency_s"] = 0.0                         # (50 ms on held samples is the latency check's)
    scenario_from_dict(d)


def test_the_odometry_limit_separates_measured_runs():
    """One odometry stream (attitude with it), 50 Hz control, estimator on, no latency, seed 0, 60 s:
    below the yaw limit (3.99 Hz: 2 Hz) the funnels are lost, above it (5 Hz) they hold
    (docs/control-law.md, "Rates": the table of the measured rates)."""
    from sitl.run import run_closed_loop
    from sitl.scenario import load_scenario
    sc0 = load_scenario(str(SCEN / "field-dvl-ahrs.toml"))
    # the figures the measured table was taken with (each sample taken almost whole, nominal inertia); with the
    # shipped moderate figures and the identified inertia a 2 Hz stream also holds seed 0: the check is a bound
    sc0 = dataclasses.replace(sc0, estimator=dataclasses.replace(
        sc0.estimator, acceleration_noise_m_s2=1.0, disturbance_rate_m_s3=1.0, effectiveness_time_s=0.0))
    out = {}
    for f in (2.0, 5.0):                     # built past the loader's check, to measure below it
        sens = dataclasses.replace(sc0.sensors, odometry_rate_hz=f, attitude_rate_hz=0.0, latency_s=0.0,
                                   outages=())
        _, s = run_closed_loop(dataclasses.replace(sc0, sensors=sens).with_overrides(seed=0, duration_s=60.0))
        out[f] = s
    from tracking.laws import check_odometry_rate
    with pytest.raises(ConfigError):
        check_odometry_rate(sc0.boundaries, sc0.controller_params, 2.0)
    check_odometry_rate(sc0.boundaries, sc0.controller_params, 5.0)
    assert out[2.0]["dbcd_outside_s"] + out[2.0]["yaw_outside_s"] > 1.0
    assert out[5.0]["dbcd_outside_s"] == 0.0 and out[5.0]["yaw_outside_s"] == 0.0
    assert out[2.0]["estimate_yaw_error_max_rad"] > band_margins(sc0.boundaries)[1]
    assert out[5.0]["estimate_yaw_error_max_rad"] < band_margins(sc0.boundaries)[1]


def test_slow_odometry_without_the_estimator_is_the_laws_feedback_rate_and_is_checked():
    # without [estimator] rtd runs the law every tick on the last sample: a 10 Hz stream is a 10 Hz feedback
    with pytest.raises(ConfigError, match=r"odometry\.rate_hz \(without \[estimator\].*10 Hz is below the "
                                          r"minimum 40\.2 Hz"):
        rtd(odometry={"rate_hz": 10.0})
    rtd(odometry={"rate_hz": 50.0})                          # above the law's minimum
    rtd(odometry={"rate_hz": 10.0}, estimator={"enabled": True})   # predicted between samples: the odometry check
