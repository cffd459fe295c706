"""rt-sitl campaign on a Dask cluster (a scheduler and two worker processes on 127.0.0.1, started here)
gives the same rows as the local executor."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("distributed")

from sitl import campaign as cp  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


def _rows(out: Path) -> list[dict]:
    return [{k: v for k, v in json.loads((out / "runs" / f"{t}.json").read_text()).items() if k != "wall_s"}
            for t in sorted(p.stem for p in (out / "runs").glob("*.json"))]


def test_dask_cluster_rows_equal_local_rows(tmp_path):
    from distributed import LocalCluster

    s = cp.spec_from_dict({"scenario": "paper", "duration_s": 2.0, "seeds": 2, "grid": {"model_error": [0.0, 0.5]},
                           "random": {"current_speed": {"dist": "uniform", "low": 0.3, "high": 0.9}}}, ROOT)
    local = cp.run_campaign(s, tmp_path / "local", jobs=1, plot=False)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address="127.0.0.1:0", protocol="tcp") as cluster:
        addr = cluster.scheduler_address
        assert addr.startswith("tcp://127.0.0.1:")
        dask = cp.run_campaign(s, tmp_path / "dask", scheduler=addr, plot=False)
        assert dask["executor"] == addr and dask["executed"] == 4
        # the CLI shortcut (a plain seed sweep) on the same cluster
        r = subprocess.run([sys.executable, "-m", "sitl.cli", "campaign", "--scenario", "paper", "--seeds", "2",
                            "--duration", "0.5", "--out", str(tmp_path / "cli"), "--scheduler", addr, "--quiet",
                            "--no-plot"], capture_output=True, text=True, timeout=300, cwd=ROOT)
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout)["executed"] == 2
    assert _rows(tmp_path / "dask") == _rows(tmp_path / "local")
    for k in ("runs", "violations", "violation_upper_95", "cells"):
        assert dask[k] == local[k]
    print(f"\nlocal x1 {local['runs_per_s']} runs/s, dask 2 workers {dask['runs_per_s']} runs/s "
          f"(4 runs of 2 s)")
