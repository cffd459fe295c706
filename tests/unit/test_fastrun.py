"""sitl/fastrun.py: the campaign's closed loop without the per-tick log gives run_closed_loop's summary
(plain Python here; compiled by numba in a fresh RT_JIT=1 process, marked slow), and campaigns take it
when the scenario/controller allow, saying which path ran."""
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

import tracking.jit
import vehicle.jit
from sitl import campaign as cp
from sitl.fastrun import PATH_FAST, PATH_LOOP, fast_path_reason, run_fast
from sitl.run import run_closed_loop
from sitl.scenario import load_scenario, scenario_from_dict
from vehicle.params import ConfigError

ROOT = Path(__file__).resolve().parents[2]
#: what run_closed_loop's summary has that is not a metric of the run
NOT_METRICS = {"wall_s", "path", "compiled"}


def assert_same_summary(loop: dict, fast: dict, tol=1e-9):
    assert set(loop) | {"path", "compiled"} == set(fast)
    for k, v in loop.items():
        if k in NOT_METRICS:
            continue
        w = fast[k]
        if isinstance(v, float) and math.isnan(v):
            assert math.isnan(w), k
        elif isinstance(v, float):
            assert abs(v - w) <= tol, (k, v, w)
        else:
            assert v == w, (k, v, w)


def _scenario(**changes):
    """The paper scenario's table with dotted-key changes (sitl.campaign.apply_parameter)."""
    import tomllib
    from importlib import resources
    d = tomllib.loads(resources.files("sitl").joinpath("scenarios/paper.toml").read_text())
    for k, v in changes.items():
        cp.apply_parameter(d, k, v, k)
    return scenario_from_dict(d, "paper (test)")


def test_tracking_and_vehicle_share_one_decorator():
    assert tracking.jit.maybe_njit is vehicle.jit.maybe_njit
    assert tracking.jit.JIT_ACTIVE == vehicle.jit.JIT_ENABLED
    assert tracking.jit.ENV_VAR == vehicle.jit.ENV_VAR == "RT_JIT"


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fast_summary_equals_the_logged_loop(seed):
    """21 s of the paper run: through the first reference jump (t = 20 s), saturating ticks."""
    sc = load_scenario("paper").with_overrides(seed=seed, duration_s=21.0)
    _, loop = run_closed_loop(sc, "blf")
    fast = run_fast(sc, "blf")
    assert_same_summary(loop, fast)
    assert fast["path"] == PATH_FAST and fast["compiled"] == vehicle.jit.JIT_ENABLED
    assert fast["reference_jumps"] == 1 and fast["saturated_fraction"] > 0


@pytest.mark.parametrize("changes", [
    {"initial_yaw": 0.6, "duration_s": 3.0},                 # outside the yaw funnel, barrier guard
    {"initial_offset_x": 3.2, "duration_s": 3.0},            # outside the shell from the start
    {"control_rate": 50.0, "duration_s": 4.0, "seed": 7},    # 4 plant steps per period
    {"current_frame": "ned", "model_error": 0.6, "duration_s": 4.0, "seed": 3},
])
def test_fast_summary_equals_the_logged_loop_off_nominal(changes):
    sc = _scenario(**changes)
    _, loop = run_closed_loop(sc, "blf")
    fast = run_fast(sc, "blf")
    assert_same_summary(loop, fast)
    if "initial_yaw" in changes:
        assert fast["yaw_outside_s"] > 0 and fast["guard_ticks"] > 0 and fast["min_yaw_margin_rad"] < 0
    if "initial_offset_x" in changes:
        assert fast["dbcd_outside_s"] > 0 and fast["dbcd_max_excess_m"] > 0


def test_reference_table_is_cached_and_sampled_by_the_reference():
    from sitl.fastrun import reference_table
    sc = load_scenario("paper").with_overrides(duration_s=1.0)
    refs, jumps = reference_table(sc, 50)
    again, _ = reference_table(sc, 50)
    assert again is refs and refs.shape == (50, 12) and jumps == 0
    s = sc.reference().sample(37 * sc.dt)
    assert refs[37].tolist() == [*s.p, *s.v, *s.a, s.psi, s.psi_dot, s.psi_ddot]
    _, jumps = reference_table(sc.with_overrides(duration_s=45.0), 4500)
    assert jumps == 2                                         # t = 20 s and 40 s


def test_fast_path_reason_names_what_it_cannot_run():
    sc = load_scenario("paper").with_overrides(duration_s=1.0)
    assert fast_path_reason(sc, "blf") is None
    assert "controller" in fast_path_reason(sc, "a")
    with pytest.raises(ValueError, match="no fast path"):
        run_fast(sc, "b")
    assert "ticks" in fast_path_reason(sc.with_overrides(duration_s=0.01), "blf")


def test_campaign_rows_say_which_path_ran_and_agree(tmp_path):
    s = cp.spec_from_dict({"scenario": "paper", "duration_s": 1.5, "seeds": 2}, ROOT)
    fast = cp.run_campaign(s, tmp_path / "fast", jobs=1, plot=False, jit="off")
    loop = cp.run_campaign(s, tmp_path / "loop", jobs=1, plot=False, jit="off", fast=False)
    assert fast["runs"] == loop["runs"] == 2
    for t in cp.expand(s):
        a = json.loads((tmp_path / "fast" / "runs" / f"{t['run_id']}.json").read_text())
        b = json.loads((tmp_path / "loop" / "runs" / f"{t['run_id']}.json").read_text())
        assert a["path"] == PATH_FAST and b["path"] == PATH_LOOP and a["error"] == b["error"] == ""
        for m in cp.ROW_METRICS:
            assert a[m] == pytest.approx(b[m], abs=1e-9), m
    other = cp.spec_from_dict({"scenario": "paper", "duration_s": 0.3, "seeds": 1, "controller": "a"}, ROOT)
    cp.run_campaign(other, tmp_path / "a", jobs=1, plot=False, jit="off")
    row = json.loads(next((tmp_path / "a" / "runs").glob("*.json")).read_text())
    assert row["path"] == PATH_LOOP and row["error"] == ""


def test_jit_auto_compiles_only_campaigns_worth_it(monkeypatch):
    small = [{"scenario": {"duration_s": 10.0}}] * 3
    big = [{"scenario": {"duration_s": 200.0}}] * 3
    monkeypatch.setattr(vehicle.jit, "JIT_ENABLED", False)
    assert not cp.compile_workers("auto", small) and not cp.compile_workers("off", big)
    assert not cp.compile_workers("on", [])
    with pytest.raises(ConfigError, match="--jit"):
        cp.compile_workers("fast", big)
    try:
        import numba  # noqa: F401
    except ImportError:
        assert not cp.compile_workers("on", big)
    else:
        assert cp.compile_workers("auto", big) and cp.compile_workers("on", small)
    monkeypatch.setattr(vehicle.jit, "JIT_ENABLED", True)         # this process compiles: workers inherit
    assert not cp.compile_workers("on", big)


_COMPILED = """
import json, sys
import vehicle.jit
from sitl.scenario import load_scenario
from sitl.run import run_closed_loop
from sitl.fastrun import run_fast
out = []
for seed in (0, 1, 2):
    sc = load_scenario("paper").with_overrides(seed=seed, duration_s=21.0)
    _, loop = run_closed_loop(sc, "blf")
    out.append([loop, run_fast(sc, "blf")])
print(json.dumps({"jit": vehicle.jit.JIT_ENABLED, "runs": out}))
"""


@pytest.mark.slow
def test_compiled_fast_summary_equals_the_compiled_logged_loop():
    """RT_JIT=1: the whole loop compiled by numba gives the (compiled-plant, compiled-law) logged loop's
    summary, seeds 0-2 over 21 s (first numba compile of an empty cache: minutes on a loaded machine)."""
    pytest.importorskip("numba")
    env = dict(os.environ, RT_JIT="1")
    r = subprocess.run([sys.executable, "-c", _COMPILED], capture_output=True, text=True, cwd=ROOT, env=env,
                       timeout=900)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout.splitlines()[-1])
    assert res["jit"]
    for loop, fast in res["runs"]:
        assert fast["compiled"] is True
        assert_same_summary(loop, fast)


@pytest.mark.slow
def test_campaign_jit_on_runs_compiled_workers_with_the_same_rows(tmp_path):
    pytest.importorskip("numba")
    s = cp.spec_from_dict({"scenario": "paper", "duration_s": 3.0, "seeds": 2}, ROOT)
    plain = cp.run_campaign(s, tmp_path / "plain", jobs=1, plot=False, jit="off")
    comp = cp.run_campaign(s, tmp_path / "jit", jobs=1, plot=False, jit="on")
    assert plain["runs"] == comp["runs"] == 2
    for t in cp.expand(s):
        a = json.loads((tmp_path / "plain" / "runs" / f"{t['run_id']}.json").read_text())
        b = json.loads((tmp_path / "jit" / "runs" / f"{t['run_id']}.json").read_text())
        assert a["compiled"] is (vehicle.jit.JIT_ENABLED) and b["compiled"] is True
        for m in cp.ROW_METRICS:
            assert a[m] == pytest.approx(b[m], abs=1e-9), m
