"""`rt-sitl compare`: real (short) runs of blf, a and b on the same seeds, the documented JSON shape,
the markdown table, the CLI, and the aggregation rules."""
from __future__ import annotations

import json

import numpy as np
import pytest

from sitl import compare
from sitl.compare import METRICS, aggregate, run_comparison


@pytest.fixture(scope="module")
def short_comparison(tmp_path_factory):
    out = tmp_path_factory.mktemp("cmp")
    res = run_comparison("paper", 2, out, duration=4.0, jobs=2, progress=False, plot=False)
    return out, res


def test_json_shape(short_comparison):
    out, res = short_comparison
    on_disk = json.loads((out / "comparison.json").read_text())
    assert on_disk == res
    assert on_disk["scenario"] == "paper"
    assert on_disk["seeds"] == [0, 1]
    assert set(on_disk["controllers"]) == {"blf", "a", "b"}
    for ctrl, entry in on_disk["controllers"].items():
        f = entry["zero_violation_fraction"]
        assert 0.0 <= f <= 1.0
        for m in METRICS:
            assert isinstance(entry[f"{m}_mean"], float), (ctrl, m)
            assert entry[f"{m}_max"] >= entry[f"{m}_mean"] - 1e-12
    for ctrl in ("blf", "a", "b"):
        for seed in (0, 1):
            d = out / ctrl / f"seed-{seed}"
            assert (d / "log.npz").exists()
            s = json.loads((d / "summary.json").read_text())
            assert s["controller"] == ctrl and s["seed"] == seed and s["duration_s"] == pytest.approx(4.0)
            assert s["nonfinite_ticks"] == 0


def test_table_matches_the_runs(short_comparison):
    out, res = short_comparison
    for ctrl, rows in res["runs"].items():
        summaries = [json.loads((out / ctrl / f"seed-{s}" / "summary.json").read_text()) for s in res["seeds"]]
        for m in METRICS:
            vals = [s[m] for s in summaries]
            assert res["controllers"][ctrl][f"{m}_mean"] == pytest.approx(np.mean(vals))
            assert res["controllers"][ctrl][f"{m}_max"] == pytest.approx(np.max(vals))
        ok = [s["dbcd_outside_s"] == 0 and s["yaw_outside_s"] == 0 for s in summaries]
        assert res["controllers"][ctrl]["zero_violation_fraction"] == pytest.approx(np.mean(ok))
        # the split of dbcd_outside_s adds up
        for s in summaries:
            assert s["dbcd_above_outer_s"] + s["dbcd_below_inner_s"] == pytest.approx(s["dbcd_outside_s"])
    md = (out / "comparison.md").read_text()
    assert "| controller | zero violation |" in md
    for m in METRICS:
        assert m in md
    assert "reconstruction" in md


def test_same_seed_same_conditions(short_comparison, tmp_path):
    """A seed reproduces its run bit for bit, whatever the worker (serial here, parallel above)."""
    out, _ = short_comparison
    res = run_comparison("paper", [1], tmp_path, duration=4.0, jobs=1, controllers=("b",), plot=False)
    assert list(res["controllers"]) == ["b"]
    a = np.load(out / "b" / "seed-1" / "log.npz")["data"]
    b = np.load(tmp_path / "b" / "seed-1" / "log.npz")["data"]
    np.testing.assert_array_equal(a, b)


def test_aggregate_rules():
    rows = [{"dbcd_outside_s": 0.0, "yaw_outside_s": 0.0, "steady_dbcd_max_m": 0.4, "thrust_rms_n": 1.0,
             "thrust_tv_n_per_s": 2.0},
            {"dbcd_outside_s": 1.5, "yaw_outside_s": 0.0, "steady_dbcd_max_m": 0.6, "thrust_rms_n": 3.0,
             "thrust_tv_n_per_s": 4.0},
            {"dbcd_outside_s": 0.0, "yaw_outside_s": 0.2, "steady_dbcd_max_m": float("nan"),
             "thrust_rms_n": 2.0, "thrust_tv_n_per_s": 6.0}]
    e = aggregate({"x": rows})["x"]
    assert e["zero_violation_fraction"] == pytest.approx(1 / 3)
    assert e["dbcd_outside_s_mean"] == pytest.approx(0.5) and e["dbcd_outside_s_max"] == 1.5
    assert e["steady_dbcd_max_m_mean"] == pytest.approx(0.5)          # NaN left out
    assert e["thrust_tv_n_per_s_max"] == 6.0
    assert e["dbcd_above_outer_s_mean"] is None                       # absent metric: null, not NaN
    json.dumps(e, allow_nan=False)


def test_bad_arguments(tmp_path):
    from vehicle.params import ConfigError

    with pytest.raises(ValueError, match="seeds"):
        run_comparison("paper", [], tmp_path)
    with pytest.raises(ValueError, match="controllers"):
        run_comparison("paper", 1, tmp_path, controllers=("c",))
    with pytest.raises(ConfigError):
        run_comparison(str(tmp_path / "missing.toml"), 1, tmp_path)


def test_cli(tmp_path, capsys, monkeypatch):
    from sitl.cli import main

    calls = []
    monkeypatch.setattr(compare, "run_comparison",
                        lambda *a, **kw: calls.append((a, kw)) or _fake_result())
    rc = main(["compare", "--scenario", "paper", "--seeds", "3", "--out", str(tmp_path), "--duration", "7",
               "--jobs", "2", "--quiet"])
    assert rc == 0
    (args, kw), = calls
    assert args == ("paper", 3, tmp_path) and kw["duration"] == 7.0 and kw["jobs"] == 2
    assert kw["progress"] is False
    assert "| controller |" in capsys.readouterr().out
    assert main(["compare", "--seeds", "0", "--out", str(tmp_path)]) == 2


def _fake_result():
    rows = [{"seed": 0, "dbcd_outside_s": 0.0, "yaw_outside_s": 0.0, "steady_dbcd_max_m": 0.4,
             "thrust_rms_n": 1.0, "thrust_tv_n_per_s": 2.0, "dbcd_above_outer_s": 0.0,
             "dbcd_below_inner_s": 0.0}]
    return {"scenario": "paper", "seeds": [0], "duration_s": 7.0, "controllers": aggregate({"blf": rows}),
            "runs": {"blf": rows}}
