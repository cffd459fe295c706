import json
import subprocess
import sys

import numpy as np
import pytest

from sitl.environment import Current, CurrentSpec
from sitl.run import run_closed_loop
from sitl.scenario import load_scenario, scenario_from_dict
from vehicle.params import ConfigError


def test_seed_reproduces_a_run_bit_for_bit():
    sc = load_scenario("paper").with_overrides(seed=3, duration_s=3.0)
    a, _ = run_closed_loop(sc)
    b, _ = run_closed_loop(sc)
    assert np.array_equal(a.data, b.data)
    c, _ = run_closed_loop(sc.with_overrides(seed=4))
    assert not np.array_equal(a.data, c.data)


def test_model_error_is_within_bounds_and_seeded():
    sc = load_scenario("paper")
    t1, t2 = sc.true_vehicle(), sc.true_vehicle()
    assert t1.mass == t2.mass
    r = t1.damping_quadratic / sc.vehicle.damping_quadratic
    assert np.all((r >= 0.6) & (r <= 1.4)) and np.any(np.abs(r - 1) > 0.05)


def test_gauss_markov_current_statistics():
    spec = CurrentSpec(time_constant_s=2.0, alpha_std=0.0, beta_std=0.0)
    speeds = []
    for seed in range(20):
        c = Current(spec, np.random.default_rng(seed))
        for _ in range(2000):
            c.step(0.05)
            speeds.append(np.linalg.norm(c.vector))
    speeds = np.array(speeds)
    assert speeds.mean() == pytest.approx(0.504, abs=0.01)
    assert speeds.std() == pytest.approx(0.084, abs=0.01)


def test_unforced_neutral_vehicle_is_passive():
    """No thrust, no current, no disturbance: the vehicle only slows down and rights itself."""
    import dataclasses
    sc = load_scenario("paper")
    sc = dataclasses.replace(sc, current=dataclasses.replace(sc.current, enabled=False),
                             disturbance=dataclasses.replace(sc.disturbance, enabled=False))
    pl = sc.make_plant()
    e0 = 0.5 * pl.nu @ pl.model.M @ pl.nu
    for _ in range(1000):
        pl.advance(np.zeros(8), 0.01)
    assert 0.5 * pl.nu @ pl.model.M @ pl.nu < e0
    assert abs(pl.eta[3]) < 0.05 and abs(pl.eta[4]) < 0.05


@pytest.mark.parametrize("seed", [0, 5, 9])
def test_paper_scenario_holds_both_funnels(seed):
    """The claim of Theorem 1 on our plant, reduced to the first 45 s (the transient, where the shell
    shrinks fastest, and the first semicircle turn); the closing note reports 200 s for seeds 0-10."""
    sc = load_scenario("paper").with_overrides(seed=seed, duration_s=45.0)
    rec, s = run_closed_loop(sc)
    assert s["dbcd_outside_s"] == 0.0 and s["yaw_outside_s"] == 0.0
    assert s["nonfinite_ticks"] == 0 and s["guard_ticks"] == 0
    assert np.all(np.isfinite(rec.data))


def test_scenario_errors_name_the_key(tmp_path):
    import tomllib
    from importlib import resources
    base = tomllib.loads(resources.files("sitl").joinpath("scenarios/paper.toml").read_text())

    def bad(mut, key):
        d = json.loads(json.dumps(base))
        mut(d)
        with pytest.raises(ConfigError, match=key):
            scenario_from_dict(d)

    bad(lambda d: d["boundaries"].update(rho_inf1=0.1), "rho_inf1")
    bad(lambda d: d["current"].update(frame="earth"), "current.frame")
    bad(lambda d: d["controller"]["blf"].update(beta_1=0.1), "controller.blf.beta_1")
    bad(lambda d: d["controller"]["blf"].update(k9=1.0), "controller.blf.k9")
    bad(lambda d: d.update(durration_s=3), "durration_s")
    bad(lambda d: d["initial"].update(eta=[1, 2]), "initial.eta")
    bad(lambda d: d["disturbance"].update(omega=[1, 2, 3]), "disturbance.omega")


def test_cli_bad_scenario_exits_2_without_traceback(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("duration_s = 'long'\n[initial]\neta = [0,0,0,0,0,0]\n[reference]\ntype='paper_dubins'\n")
    r = subprocess.run([sys.executable, "-m", "sitl.cli", "run", "--scenario", str(p), "--out",
                        str(tmp_path / "o")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "duration_s" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run([sys.executable, "-m", "sitl.cli", "run", "--scenario", str(tmp_path / "none.toml"),
                        "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr


def test_cli_run_writes_summary_with_required_keys(tmp_path):
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "sitl.cli", "run", "--scenario", "paper", "--controller",
                        "blf", "--seed", "2", "--duration", "2", "--out", str(out), "--quiet"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    s = json.loads((out / "summary.json").read_text())
    for k in ("controller", "scenario", "seed", "duration_s", "dbcd_outside_s", "dbcd_max_excess_m",
              "yaw_outside_s", "yaw_max_excess_rad", "steady_dbcd_max_m", "thrust_rms_n",
              "thrust_tv_n_per_s", "wall_s"):
        assert k in s
    assert s["seed"] == 2 and s["duration_s"] == pytest.approx(2.0)
    from tracking.record import load_log
    log = load_log(out / "log.npz")
    assert len(log["t"]) == 200 and "dist" in log and "u8" in log


def test_user_waypoint_scenario_holds_its_funnels():
    """The shipped example of a user reference (waypoints, arcs, NED current) through the first turn."""
    from pathlib import Path
    path = Path(__file__).resolve().parents[2] / "sitl" / "scenarios" / "pipeline.toml"
    sc = load_scenario(str(path)).with_overrides(duration_s=60.0)
    _, s = run_closed_loop(sc)
    assert s["dbcd_outside_s"] == 0.0 and s["yaw_outside_s"] == 0.0 and s["nonfinite_ticks"] == 0
