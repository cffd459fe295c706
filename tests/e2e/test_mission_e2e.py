"""Run-time references end to end, in real time: `rt-sitl serve` (realtime) + `rtd` (wall clock), the
operator's `rtctl` as the mission-protocol client: a mission uploaded from a WPL 110 file during the run,
then a guided target, then hold. rtd's per-tick log must show both funnels held throughout (no boundary
or yaw breach on any law tick) and one funnel restart per switch."""
from __future__ import annotations

import json
import time

import numpy as np

from runtime.events import parse_kv_line
from tracking.record import load_log
from test_rtctl import Collector, rtctl, start_pair

WPL = """QGC WPL 110
0\t1\t1\t16\t0\t0\t0\tnan\t0.8\t-1.0\t2.0\t1
1\t0\t1\t16\t0\t0\t0\tnan\t3.0\t-1.0\t2.0\t1
2\t0\t1\t16\t2\t0\t0\tnan\t3.0\t1.5\t2.2\t1
"""


def test_mission_guided_hold_during_a_realtime_run(procs, tmp_path):
    log_path = tmp_path / "rtd-log.npz"
    sitl, rtd, gport, cfg_path = start_pair(procs, tmp_path, log_path=log_path)
    url = f"udpout:127.0.0.1:{gport}"
    col = Collector(gport, max_s=90.0)
    try:
        assert col.wait(lambda f: f["mode"] == 1 and f["law_ticks"] > 100, 20.0), "rtd never became active"
        plan = tmp_path / "survey.waypoints"
        plan.write_text(WPL)
        r, _ = rtctl("mission", "upload", plan, "--connect", url)
        assert r.returncode == 0 and "ACCEPTED" in r.stdout, r.stdout + r.stderr
        r, _ = rtctl("mission", "show", "--connect", url, "--json")
        assert r.returncode == 0, r.stderr
        shown = json.loads(r.stdout)
        assert [(round(i["x"], 3), round(i["y"], 3), round(i["z"], 3)) for i in shown["items"]] == \
            [(0.8, -1.0, 2.0), (3.0, -1.0, 2.0), (3.0, 1.5, 2.2)]
        assert shown["state"] == "active" and shown["current"] in (0, 1, 2)
        time.sleep(2.0)
        r, _ = rtctl("status", "--json", "--connect", url)
        st = json.loads(r.stdout)
        assert st["mission"]["total"] == 3 and st["mission"]["state"] == "active", st["mission"]
        assert st["mission"]["distance_m"] is not None and st["mission"]["progress_pct"] is not None
        r, _ = rtctl("goto", "1.0", "-0.5", "2.1", "0.3", "--connect", url)
        assert r.returncode == 0 and "accepted" in r.stdout, r.stdout + r.stderr
        time.sleep(2.0)
        r, _ = rtctl("hold", "--connect", url)
        assert r.returncode == 0 and "ACCEPTED" in r.stdout, r.stdout + r.stderr
        time.sleep(2.0)
        r, _ = rtctl("status", "--connect", url)
        assert "mission    item" in r.stdout and "(paused)" in r.stdout, r.stdout
    finally:
        col.close()
        assert rtd.terminate(15.0) == 0
        sitl.kill()
    switches = [parse_kv_line(ln) for ln in rtd.err if "event=reference_switch" in ln]
    assert [(s["kind"], s["accepted"]) for s in switches] == [("mission", "true"), ("guided", "true"),
                                                               ("hold", "true")], switches
    log = load_log(log_path)
    assert len(log["t"]) > 500
    assert log["boundary_breach"].sum() == 0 and log["yaw_breach"].sum() == 0
    # one restart of each funnel per switch: the only times the radii grow
    assert int((np.diff(log["r_outer"]) > 1e-9).sum()) == 3
    assert int((np.diff(log["yaw_bound"]) > 1e-9).sum()) == 3
    # no step in the reference at a switch: between logged ticks (a loaded machine skips periods) the
    # reference position moves by what its logged velocity integrates to (trapezoid); a step would not
    p = np.column_stack([log["ref_x"], log["ref_y"], log["ref_z"]])
    v = np.column_stack([log["ref_vx"], log["ref_vy"], log["ref_vz"]])
    dt = np.diff(log["t"])[:, None]
    miss = np.linalg.norm(np.diff(p, axis=0) - 0.5 * (v[1:] + v[:-1]) * dt, axis=1)
    assert miss.max() < 0.02, miss.max()
    assert all(float(s["jump_p"]) < 1e-9 and float(s["jump_v"]) < 1e-9 for s in switches)


def test_demo_script_lockstep_uploads_goto_hold(tmp_path):
    """`rt-sitl demo --script`: the operator script's client fires at reference times in lockstep; the merged
    log is judged against rtd's switched reference and restarted funnels."""
    import subprocess
    from procs import PY, ROOT, env
    (tmp_path / "a.waypoints").write_text(
        "QGC WPL 110\n0\t1\t1\t16\t0\t0\t0\tnan\t1.0\t0.5\t4.0\t1\n1\t0\t1\t16\t0\t0\t0\tnan\t4.0\t0.5\t4.0\t1\n")
    (tmp_path / "s.toml").write_text('[[events]]\nt = 4.0\nkind = "upload"\nfile = "a.waypoints"\n'
                                     '[[events]]\nt = 12.0\nkind = "goto"\nx = 2.0\ny = 1.0\nz = 3.8\n'
                                     '[[events]]\nt = 20.0\nkind = "hold"\n')
    out = tmp_path / "run"
    r = subprocess.run([PY, "-m", "sitl.cli", "demo", "--out", str(out), "--scenario", "sitl/scenarios/pipeline.toml",
                        "--duration", "28", "--script", str(tmp_path / "s.toml"), "--no-plot"],
                       capture_output=True, text=True, timeout=180, env=env(), cwd=str(ROOT))
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["script_ok"] and s["switches"] == 3 and s["switches_refused"] == [], s["script_events"]
    assert [t > p for t, p in zip(s["switch_times_s"], (4.0, 12.0, 20.0))] == [True] * 3
    assert s["dbcd_outside_s"] == 0.0 and s["yaw_outside_s"] == 0.0
    assert s["max_ref_velocity_change_at_switch_m_s"] < 0.01       # no velocity step at a switch
    log = load_log(out / "log.npz")
    assert int((np.diff(log["r_outer"]) > 1e-9).sum()) == 3
