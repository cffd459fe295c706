"""End-to-end (issue 14): `rt-sitl demo` with the scenario's [sensors] and [estimator] over real sockets
(rt-sitl serve + rtd as processes, UDP on 127.0.0.1), a few simulated seconds each:

* field-noise-ins in lockstep: rtd runs the law on its estimator (the scenario's [estimator] table in
  rtd.toml), and the run is the in-process run of the same seed within the demo's tolerances;
* a 10 Hz one-stream odometry on the wall clock (--realtime) with rtd's estimator: rtd stays active and
  the shell holds, the SITL sent the odometry at its rate;
* split AHRS/DVL streams in lockstep (rtd's odometry.streams = "split"): skipped until rtd has the key."""
from __future__ import annotations

import math
import re
import time
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from sitl.demo import run_demo
from sitl.run import run_closed_loop
from sitl.scenario import load_scenario
from sitl.serve import load_truth
from tracking.record import load_log

SCENARIOS = Path(resources.files("sitl").joinpath("scenarios"))


def _law_error_vs_truth(out: Path) -> float:
    """Standard deviation of the law's position error (rtd's log: e = p_hat - r) against the true one
    (truth - r) on x, after the first second: the raw odometry's noise when the law runs on it."""
    d = load_log(out / "daemon-log.npz")
    tr = load_truth(out / "truth.npz")
    k = np.round(np.asarray(d["t"]) * 100).astype(int)
    e = np.asarray(d["e_x"]) - (tr["eta"][k, 0] - np.asarray(d["ref_x"]))
    return float(np.std(e[100:]))


def test_demo_field_noise_ins_runs_rtds_estimator_and_matches_the_in_process_run(tmp_path):
    name = str(SCENARIOS / "field-noise-ins.toml")
    s = run_demo(tmp_path, name, duration=3.0, plot=False)
    cfg = tomllib.loads((tmp_path / "rtd.toml").read_text())
    sc = load_scenario(name).with_overrides(duration_s=3.0)
    assert cfg["estimator"]["enabled"] and cfg["estimator"]["position_noise_m"] == sc.estimator.position_noise_m
    assert s["daemon_failsafes"] == 0 and s["missing_commands"] == 0 and s["dbcd_outside_s"] == 0.0
    # the law ran on rtd's estimate, not on the 1 cm noisy odometry
    assert _law_error_vs_truth(tmp_path) < 0.3 * sc.sensors.position_noise_m
    _, ref = run_closed_loop(sc)
    assert s["dbcd_outside_s"] == ref["dbcd_outside_s"] and s["yaw_outside_s"] == ref["yaw_outside_s"]
    assert abs(s["steady_dbcd_max_m"] - ref["steady_dbcd_max_m"]) < 5e-3
    assert abs(s["steady_yaw_max_rad"] - ref["steady_yaw_max_rad"]) < 1e-3
    assert abs(s["thrust_rms_n"] / ref["thrust_rms_n"] - 1.0) < 0.01


def test_demo_realtime_10hz_odometry_with_rtds_estimator_stays_active_and_holds_the_shell(tmp_path):
    path = tmp_path / "dvl10.toml"
    text = (SCENARIOS / "paper.toml").read_text().replace('name = "paper"', 'name = "paper-dvl10"', 1)
    path.write_text(text + "\n[sensors]\nodometry_rate_hz = 10.0\n\n[estimator]\nenabled = true\n")
    out = tmp_path / "demo"
    s = run_demo(out, str(path), duration=4.0, realtime=True, plot=False)
    cfg = tomllib.loads((out / "rtd.toml").read_text())
    assert cfg["estimator"]["enabled"] and cfg["safety"]["freshness_timeout_s"] == pytest.approx(0.3)
    assert s["daemon_failsafes"] == 0, s["daemon_failsafe_reasons"]
    assert s["dbcd_outside_s"] == 0.0 and s["yaw_outside_s"] == 0.0
    assert s["daemon_law_ticks"] >= 0.9 * 400                 # rtd ticked on its clock at 100 Hz, live
    meta = load_truth(out / "truth.npz")["meta"]
    sent = meta["stats"]["sensors"]["odometry_sent"]
    assert 35 <= sent <= 41                                  # 10 Hz over 4 s (catch-up steps send none)


def _rtd_has_split_streams() -> bool:
    from daemon.config import RTD_SETTINGS
    return "odometry.streams" in RTD_SETTINGS.by_key


@pytest.mark.skipif(not _rtd_has_split_streams(),
                    reason="rtd has no odometry.streams = \"split\" yet (the rtd side of the split-stream "
                           "contract, issue 14): this runs once it is merged")
def test_demo_split_ahrs_and_dvl_streams_in_lockstep(tmp_path):
    name = str(SCENARIOS / "field-dvl-ahrs.toml")
    s = run_demo(tmp_path, name, duration=3.0, plot=False)
    cfg = tomllib.loads((tmp_path / "rtd.toml").read_text())
    assert cfg["odometry"]["streams"] == "split" and cfg["estimator"]["enabled"]
    assert s["daemon_failsafes"] == 0, s["daemon_failsafe_reasons"]
    assert s["missing_commands"] == 0 and s["dbcd_outside_s"] == 0.0 and s["yaw_outside_s"] == 0.0
    sensors = load_truth(tmp_path / "truth.npz")["meta"]["stats"]["sensors"]
    sc = load_scenario(name)
    steps = int(round(3.0 * sc.control_rate_hz))
    late = math.ceil(sc.sensors.latency_s * sc.control_rate_hz - 1e-9)   # sent at the first step >= t + latency
    assert sensors["split"] and sensors["attitude_sent"] == steps - late
    assert sensors["odometry_sent"] == int(3.0 * sc.sensors.odometry_rate_hz)
    _, ref = run_closed_loop(sc.with_overrides(duration_s=3.0))
    print(f"split lockstep over UDP vs in process: outside {s['dbcd_outside_s']} / {ref['dbcd_outside_s']} s, "
          f"steady max {s['steady_dbcd_max_m']:.4f} / {ref['steady_dbcd_max_m']:.4f} m")


@pytest.mark.skipif(not _rtd_has_split_streams(), reason="rtd has no odometry.streams = \"split\" yet")
def test_demo_stops_at_once_with_rtds_reason_when_rtd_refuses_the_config(tmp_path):
    # field-dvl-ahrs with process-noise figures of 1 m/s^2, 1 m/s^3: 3 sigma of position passes the shell's
    # margin 0.13 s after a DVL fix, less than two 5 Hz samples; rtd refuses the config and the demo says why
    # at once (not after its budget)
    text = (SCENARIOS / "field-dvl-ahrs.toml").read_text()
    text = re.sub(r"(?m)^acceleration_noise_m_s2 = .*$", "acceleration_noise_m_s2 = 1.0", text)
    text = re.sub(r"(?m)^disturbance_rate_m_s3 = .*$", "disturbance_rate_m_s3 = 1.0", text)
    name = tmp_path / "field-dvl-ahrs-1.toml"
    name.write_text(text)
    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match=r"rtd exited.*estimator: its figures.*odometry\.rate_hz"):
        run_demo(tmp_path / "run", str(name), duration=3.0, plot=False)
    assert time.monotonic() - t0 < 30.0
