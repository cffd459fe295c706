"""The field scenario set (sitl/scenarios/field-*.toml, issue 14): each loads, runs at reduced duration
in process, and exercises what it names (sensors, rates, faults, current, push, model mismatch)."""
from pathlib import Path

import numpy as np
import pytest

from sitl.run import run_closed_loop
from sitl.scenario import load_scenario

SCEN = Path(__file__).resolve().parents[2] / "sitl" / "scenarios"
FIELD = sorted(p.name for p in SCEN.glob("field-*.toml"))


def test_the_set_covers_the_issue():
    want = {"field-start-far.toml", "field-start-1ms.toml", "field-start-fast.toml", "field-noise-ins.toml",
            "field-noise-heavy.toml", "field-dvl-rate.toml", "field-thruster-dies.toml",
            "field-thruster-sticks.toml", "field-current-step.toml", "field-current-beyond.toml",
            "field-push.toml", "field-model-mismatch.toml", "field-20hz.toml"}
    assert want <= set(FIELD)


@pytest.mark.parametrize("name", FIELD)
def test_field_scenario_runs_reduced(name):
    sc = load_scenario(str(SCEN / name))
    # long enough for the timed events of each file (faults, steps, pushes at 60-80 s) would cost minutes:
    # shift what is timed to the first seconds instead
    import dataclasses
    kw = {}
    if sc.thruster_faults:
        kw["thruster_faults"] = tuple(dataclasses.replace(f, at_s=1.0) for f in sc.thruster_faults)
    if sc.pushes:
        kw["pushes"] = tuple(dataclasses.replace(p, at_s=1.0) for p in sc.pushes)
    if sc.current.profile:
        kw["current"] = dataclasses.replace(sc.current, profile=((0.0, 0.3), (1.0, 0.3), (1.01, 0.9)))
    if sc.sensors.outages:
        kw["sensors"] = dataclasses.replace(sc.sensors, outages=((1.0, 1.5),))
    sc = dataclasses.replace(sc, **kw).with_overrides(duration_s=4.0)
    rec, s = run_closed_loop(sc)
    assert s["nonfinite_ticks"] == 0 and rec.n > 0
    if sc.thruster_faults and sc.thruster_faults[0].kind in ("dies", "sticks"):
        j = sc.thruster_faults[0].thruster
        assert s["thrusters_dropped"] == [j]
        assert np.all(rec.col(f"f{j}")[rec.col("t") >= 1.5] == 0.0)
    if sc.pushes and not any(p.delta_nu[5] for p in sc.pushes):
        assert s["shell_restarts"] >= 1          # (a yaw push at 1 s stays in the still wide yaw funnel:
                                                 # tests/unit/test_recovery.py runs field-push-yaw at 60 s)
    if sc.sensors.odometry_rate_hz:
        assert s["odometry_samples"] == pytest.approx(4.0 * sc.sensors.odometry_rate_hz, abs=1)
        assert s["odometry_lost_in_outage"] >= (2 if sc.sensors.outages else 0)
    if name == "field-20hz.toml":       # below Table I's 40.2 Hz: runs on the band rate_rule widened to
        assert sc.control_rate_hz == 20.0 and sc.rate_note and sc.boundaries.rho_inf1 > 0.5
        assert s["ticks"] == 80 and s["dbcd_outside_s"] == 0.0 and s["yaw_outside_s"] == 0.0
    if "noise" in name:
        assert sc.sensors.position_noise_m > 0
    if name == "field-current-beyond.toml":
        assert s["current_beyond_envelope"]
    else:
        assert not s["current_beyond_envelope"]
    if name == "field-model-mismatch.toml":
        assert sc.controller_params.mass == pytest.approx(150.8) and sc.true_vehicle().mass == 116.0
