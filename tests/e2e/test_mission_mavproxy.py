"""MAVProxy as the real mission client: `wp load` / `wp list` against rtd during a realtime run
(`rt-sitl serve` realtime + `rtd` wall clock). MAVProxy (the dev extra) runs with its stdin on a pipe, only
its `wp` module, addressing rtd's component (1/191). MAVProxy scales MISSION_ITEM_INT x/y by 1e7 in
every frame (the spec: 1e4 for local frames), so the upload is made with `set wp_use_mission_int 0`
(MISSION_ITEM, float metres); with its default the coordinates arrive 1000x too large and rtd refuses them."""
from __future__ import annotations

import time

import pytest

from runtime.events import parse_kv_line
from tracking.record import load_log
from test_mavproxy import MavProxy
from test_rtctl import Collector, start_pair

pytest.importorskip("MAVProxy")

WPL = """QGC WPL 110
0\t1\t1\t16\t0\t0\t0\tnan\t0.8\t-1.0\t2.0\t1
1\t0\t1\t16\t0\t0\t0\tnan\t3.0\t-1.0\t2.0\t1
2\t0\t1\t16\t2\t0.5\t0\tnan\t3.0\t1.5\t2.2\t1
"""


def test_mavproxy_wp_load_and_list_against_rtd(procs, tmp_path):
    log_path = tmp_path / "rtd-log.npz"
    sitl, rtd, gport, _ = start_pair(procs, tmp_path, log_path=log_path)
    col = Collector(gport, max_s=60.0)
    mp = None
    try:
        assert col.wait(lambda f: f["mode"] == 1 and f["law_ticks"] > 100, 20.0), "rtd never became active"
        wpl = tmp_path / "survey.waypoints"
        wpl.write_text(WPL)
        mp = MavProxy(f"udpout:127.0.0.1:{gport}", tmp_path, ("--default-modules=wp", f"--state-basedir={tmp_path}"))
        assert mp.expect(r"Detected vehicle 1:191", 20.0), "\n".join(mp.lines)
        mp.cmd("set wp_use_mission_int 0")
        mp.cmd(f"wp load {wpl}")
        assert mp.expect(r"Got MISSION_ACK: TYPE_MISSION: ACCEPTED", 15.0), "\n".join(mp.lines)
        mp.cmd("wp list")
        got = [mp.expect(r"^16 1 (\S+) (\S+) (\S+) p1=(\S+)", 10.0) for _ in range(3)]
        assert all(got), "\n".join(mp.lines)
        assert [tuple(round(float(v), 3) for v in g.groups()) for g in got] == \
            [(0.8, -1.0, 2.0, 0.0), (3.0, -1.0, 2.0, 0.0), (3.0, 1.5, 2.2, 2.0)]
        mp.cmd("set wp_use_mission_int 1")          # MAVProxy's default: x, y * 1e7
        mp.cmd(f"wp load {wpl}")
        assert mp.expect(r"Got MISSION_ACK: TYPE_MISSION: INVALID_PARAM5_X", 15.0), "\n".join(mp.lines)
        time.sleep(1.0)
        print("\n".join(mp.lines))
    finally:
        if mp is not None:
            mp.close()
        col.close()
        assert rtd.terminate(15.0) == 0
        sitl.kill()
    switches = [parse_kv_line(ln) for ln in rtd.err if "event=reference_switch" in ln]
    assert [(s["kind"], s["accepted"]) for s in switches] == [("mission", "true")]
    log = load_log(log_path)
    assert log["boundary_breach"].sum() == 0 and log["yaw_breach"].sum() == 0
