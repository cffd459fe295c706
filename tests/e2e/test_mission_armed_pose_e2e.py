"""A mission in the armed-pose frame end to end, in real time: `rt-sitl serve` (the paper scenario without
its current, which would carry the disarmed vehicle off at 0.5 m/s: the plant starts at (1, 1, 1.4) m NED
with heading -0.35 rad; disturbances and 40 % model error kept) + `rtd` (wall clock, auto-arm off) +
`rtctl`. The upload in MAV_FRAME_LOCAL_FRD is refused before the first arm; after `rtctl arm` rtd records
the pose of its first law tick (event arm_pose) and the same upload is flown to p_0 + R_z(psi_0) p_item in
NED; `rtctl mission show` returns the items in the frame they were given in. The per-tick log is judged:
the reference stops exactly at the converted points, the vehicle follows inside both funnels."""
from __future__ import annotations

import json
import math
import time

import numpy as np

from runtime.events import parse_kv_line
from tracking.record import load_log
from test_rtctl import Collector, rtctl, rtd_config, start_rtd
from procs import PY, ROOT

#: relative to the pose at arm (x forward, y right, z down): 0.8 m ahead and 0.4 m right, then 0.8 m further
#: ahead 0.2 m deeper, holding there with the heading at arm + 0.4 rad
WPL = """QGC WPL 110
0\t1\t20\t16\t0\t0\t0\tnan\t0.8\t0.4\t0.0\t1
1\t0\t20\t17\t0\t0\t0\t0.4\t1.6\t0.4\t0.2\t1
"""
ITEMS = [(0.8, 0.4, 0.0), (1.6, 0.4, 0.2)]
TOL = 5e-4          # the arm pose as the event prints it (x, y, z to 1e-4 m, psi to 1e-5 rad)


def _to_ned(pose, p):
    c, s = math.cos(pose["psi"]), math.sin(pose["psi"])
    return np.array([pose["x"] + c * p[0] - s * p[1], pose["y"] + s * p[0] + c * p[1], pose["z"] + p[2]])


def test_armed_pose_mission_refused_before_arm_then_flown_from_the_arm_pose(procs, tmp_path):
    log_path = tmp_path / "rtd-log.npz"
    text = (ROOT / "sitl" / "scenarios" / "paper.toml").read_text()
    assert "[current]\nenabled = true" in text
    scenario = tmp_path / "paper-still-water.toml"
    scenario.write_text(text.replace("[current]\nenabled = true", "[current]\nenabled = false"))
    sitl = procs([PY, "-m", "sitl.cli", "serve", "--scenario", str(scenario), "--url", "udpin:127.0.0.1:0",
                  "--mode", "realtime", "--duration", "300", "--ready", "--connect-timeout", "20"])
    ready = sitl.wait_out("READY ", 20.0)
    assert ready, "rt-sitl serve did not start:\n" + "\n".join(sitl.err[-20:])
    sport = int(json.loads(ready)["local"].rsplit(":", 1)[1])
    cfg = rtd_config(f"udpout:127.0.0.1:{sport}", log_path, 
                     arming={"auto_arm": False, "check_funnel": False}, mission={"speed_m_s": 0.3, "ramp_s": 2.0},
                     # armed on its reference, the law drives the vehicle out to the minimum of V1 (the sphere
                     # sqrt((eps_1a + eps_1b) / 2) = 2.1 m at rho_01 = 3, again after the switch's restart),
                     # saturated: the divergence guard would read that as divergence. The funnels still judge.
                     safety={"divergence_growth_m": 5.0},
                     reference={"type": "waypoints", "frame": "armed_pose", "points": [[0, 0, 0], [0.01, 0, 0]],
                                "speed": 0.001, "yaw": 0.0})
    cfg["reference"].pop("z_d", None)
    rtd, gport, _ = start_rtd(procs, tmp_path, cfg)
    url = f"udpout:127.0.0.1:{gport}"
    plan = tmp_path / "ahead.waypoints"
    plan.write_text(WPL)
    col = Collector(gport, max_s=120.0)
    try:
        assert col.wait(lambda f: f["mode"] == 0, 20.0), "rtd never reported (disarmed)"
        r, _ = rtctl("mission", "upload", plan, "--connect", url)
        assert r.returncode == 1 and "UNSUPPORTED_FRAME" in r.stdout, r.stdout + r.stderr
        assert "no arm pose yet" in r.stdout and "(armed_pose)" in r.stdout, r.stdout
        r, _ = rtctl("goto", "1", "0", "0", "--frame", "armed_pose", "--timeout", "1", "--connect", url)
        assert r.returncode == 1 and "guided refused: no arm pose yet" in r.stdout, r.stdout + r.stderr

        r, _ = rtctl("arm", "--connect", url)
        assert r.returncode == 0 and "ACCEPTED" in r.stdout, r.stdout + r.stderr
        line = rtd.wait_err(r"event=arm_pose", 10.0)
        assert line, "\n".join(rtd.err[-20:])
        pose = {k: float(v) for k, v in parse_kv_line(line).items() if k in ("x", "y", "z", "psi")}
        assert abs(pose["psi"]) > 0.1 and math.hypot(pose["x"], pose["y"]) > 0.5, pose    # not the origin
        # the law holds the vehicle on the sphere sqrt((eps_1a + eps_1b) / 2), outside the inner one
        assert col.wait(lambda f: f["mode"] == 1 and f["dist"] > 0.35, 20.0), "never outside the inner sphere"
        r, _ = rtctl("mission", "upload", plan, "--connect", url)
        assert r.returncode == 0 and "ACCEPTED" in r.stdout and "(armed_pose)" in r.stdout, r.stdout + r.stderr
        r, _ = rtctl("mission", "show", "--connect", url, "--json")
        shown = json.loads(r.stdout)
        assert [(i["frame"], i["frame_name"], round(i["x"], 3), round(i["y"], 3), round(i["z"], 3))
                for i in shown["items"]] == [(20, "armed_pose") + p for p in ITEMS]
        end = time.monotonic() + 90.0
        state = None
        while time.monotonic() < end:
            r, _ = rtctl("status", "--json", "--connect", url)
            state = json.loads(r.stdout)["mission"]["state"]
            if state == "complete":
                break
            time.sleep(1.0)
        assert state == "complete", (state, [ln for ln in rtd.err if "level=warning" in ln or "level=error" in ln])
        time.sleep(4.0)                                  # the turn to the last item's yaw, then holding
    finally:
        col.close()
        assert rtd.terminate(15.0) == 0
        sitl.kill()
    switches = [parse_kv_line(ln) for ln in rtd.err if "event=reference_switch" in ln]
    assert [(s["kind"], s["accepted"]) for s in switches] == [("mission", "true")], switches
    log = load_log(log_path)
    p = np.column_stack([log["ref_x"], log["ref_y"], log["ref_z"]])
    eta = np.column_stack([log["x"], log["y"], log["z"]])
    targets = [_to_ned(pose, q) for q in ITEMS]
    # the reference comes to rest exactly at each converted point (a stop: at rest there for ticks)
    for q in targets:
        assert np.linalg.norm(p - q, axis=1).min() < TOL, (q, np.linalg.norm(p - q, axis=1).min())
    assert np.linalg.norm(p[-1] - targets[-1]) < TOL
    dpsi = math.remainder(log["ref_psi"][-1] - (pose["psi"] + 0.4), 2 * math.pi)
    assert abs(dpsi) < TOL, dpsi
    # the naive reading (the item's numbers as NED, or unrotated offsets) is metres away
    assert np.linalg.norm(targets[-1] - np.array(ITEMS[-1])) > 0.5
    assert np.linalg.norm(targets[-1] - (np.array([pose["x"], pose["y"], pose["z"]]) + ITEMS[-1])) > 0.1
    # the vehicle followed it inside both funnels, and ended near the last point
    # (armed on its reference, the vehicle starts inside the inner sphere: flagged, not a loss of control)
    assert (log["dist"] > log["r_outer"]).sum() == 0 and log["yaw_breach"].sum() == 0
    assert np.all(log["dist"][log["boundary_breach"] > 0] < log["r_inner"][log["boundary_breach"] > 0])
    assert np.linalg.norm(eta[-1] - targets[-1]) < log["r_outer"][-1]
