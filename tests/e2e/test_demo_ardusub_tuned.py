"""`rt-sitl demo --autopilot ardusub --scenario bluerov2`: rtd and the emulated ArduSub as two processes in real
time, odometry ATTITUDE_QUATERNION + LOCAL_POSITION_NED, thrusters by RC_CHANNELS_OVERRIDE, an armed-pose
reference, and a third peer sending full-ahead overrides from a wrong system id throughout.

* rtd with the BlueROV2 model: both funnels hold (judged on the SITL's true state), every override the SITL
  accepted came from rtd, every one from the wrong sysid was refused;
* rtd with ODIN's model (116 kg, 10x the BlueROV2's mass): the breach policy stops it within the grace
  time of leaving the funnel, thrusters neutral from then on.

Bounded: each demo has its own wall budget (run_demo's), the scenario is a few seconds."""
from __future__ import annotations

import numpy as np
import pytest

from sitl.demo import ARDUSUB_ORIGIN_DELAY_S, run_demo
from sitl.serve import load_truth

INTRUDER = 77
NEUTRAL = 1500


def _check_overrides(s: dict):
    assert s["autopilot"] == "ardusub"
    sent = s["intruder_overrides_sent"]
    assert sent > 0
    # none from the wrong sysid accepted: all refused ones are the intruder's, and (UDP on loopback) nearly
    # all the intruder sent reached the SITL while it ran
    assert s["refused_sysids"] == {str(INTRUDER): s["overrides_refused_wrong_sysid"]}
    assert s["overrides_refused_wrong_sysid"] >= 0.8 * sent
    # what the SITL accepted is what rtd sent (as GCS sysid 255), nothing more
    assert 0 < s["overrides_accepted"] <= s["daemon_overrides_sent"]
    assert s["overrides_rx"] == s["overrides_accepted"] + s["overrides_refused_wrong_sysid"]


def _demo_bluerov2(tmp_path, duration):
    s = run_demo(tmp_path / "demo", scenario="bluerov2", duration=duration, plot=False, autopilot="ardusub",
                 intruder_sysid=INTRUDER)
    print(f"\n[ardusub demo {duration:g} s] outside {s['dbcd_outside_s']} s, yaw {s['yaw_outside_s']} s, "
          f"steady {s['steady_dbcd_mean_m']:.3f} m (max {s['steady_dbcd_max_m']:.3f}), thrust rms "
          f"{s['thrust_rms_n']:.2f} N, saturated {s['saturated_fraction']:.3f}, overrides accepted "
          f"{s['overrides_accepted']} / rtd sent {s['daemon_overrides_sent']}, refused (sysid {INTRUDER}) "
          f"{s['overrides_refused_wrong_sysid']} / sent {s['intruder_overrides_sent']}, rtf {s['sitl_rtf']}")
    _check_overrides(s)
    assert s["dbcd_outside_s"] == 0.0 and s["yaw_outside_s"] == 0.0
    assert s["daemon_failsafes"] == 0 and s["override_lapses"] == 0
    assert s["saturated_fraction"] < 0.02
    assert s["sitl_rtf"] >= 0.95          # simulated time kept up with rtd's wall clock (realtime catch-up)
    # judged from rtd's first live override (after the emulated EKF origin) to the end
    assert s["ticks"] >= 0.9 * (duration - ARDUSUB_ORIGIN_DELAY_S) * 100
    return s


def test_ardusub_demo_bluerov2_holds_both_funnels_short(tmp_path):
    _demo_bluerov2(tmp_path, 10.0)


@pytest.mark.slow
def test_ardusub_demo_bluerov2_holds_both_funnels_30s(tmp_path):
    _demo_bluerov2(tmp_path, 30.0)


def test_ardusub_demo_odin_model_stopped_by_breach_policy(tmp_path):
    out = tmp_path / "odin"
    s = run_demo(out, scenario="bluerov2", duration=7.0, plot=False, autopilot="ardusub", rtd_vehicle="odin",
                 intruder_sysid=INTRUDER)     # the mission is duration - ARDUSUB_ORIGIN_DELAY_S = 4 s
    _check_overrides(s)
    truth = load_truth(out / "truth.npz")
    t, pwm = truth["t"], truth["command"]
    live = np.flatnonzero(np.any((pwm != NEUTRAL) & (pwm != 0), axis=1))
    assert live.size > 0
    t0, k_stop = float(t[live[0]]), int(live[-1])
    t_stop = float(t[k_stop]) - t0
    d = np.load(out / "log.npz")
    cols = list(d["columns"])
    log = {c: d["data"][:, i] for i, c in enumerate(cols)}
    outside = (log["dist"] >= log["r_outer"]) | (np.abs(log["yaw_err"]) >= log["yaw_bound"])
    assert outside.any()
    t_out = float(log["t"][np.flatnonzero(outside)[0]])
    text = (out / "rtd.log").read_text()
    breach = [ln for ln in text.splitlines() if "event=breach" in ln and "GUARANTEE LOST" in ln]
    print(f"\n[odin model on the bluerov2 plant] outside at {t_out:.2f} s, last live override at {t_stop:.2f} s "
          f"({t_stop - t_out:.2f} s later), PWM then {pwm[k_stop].astype(int).tolist()}, after: "
          f"{np.unique(pwm[k_stop + 1:]).astype(int).tolist()}; {breach[0] if breach else 'no breach'}")
    assert breach and "policy neutral" in breach[0]
    grace = 0.5                                          # rtd's default safety.breach_grace_s
    # on rtd's own clock (its per-tick log, a row per law tick): the guarantee is lost after `grace` outside
    # WITHOUT interruption (daemon.safety.GuaranteeMonitor; a brief return inside restarts the grace), so the
    # last law tick, the breach tick that sends neutral, ends a run of ticks outside that lasted the grace
    r = np.load(out / "daemon-log.npz")
    rl = {c: r["data"][:, i] for i, c in enumerate(list(r["columns"]))}
    r_out = ~(rl["dist"] <= rl["r_outer"]) | ~(np.abs(rl["yaw_err"]) <= rl["yaw_bound"])   # the monitor's test
    assert r_out[-1], "the last law tick is not outside: not stopped by the breach policy"
    inside = np.flatnonzero(~r_out)
    k_run = int(inside[-1]) + 1 if inside.size else 0            # the first tick of the last run outside
    t_run, t_law_end = float(rl["t"][k_run]), float(rl["t"][-1])
    assert grace - 0.05 <= t_law_end - t_run <= grace + 0.1, (t_run, t_law_end)
    # on the plant's clock: the overrides stopped after the vehicle first left (the first exit can come
    # before the run that fired, 1.5-2 s earlier in loaded runs: measured on rtd's clock above)
    assert t_stop >= t_out, (t_out, t_stop)
    assert np.any((pwm[k_stop] <= 1100) | (pwm[k_stop] >= 1900))   # it was pushing at the limits
    after = pwm[k_stop + 1:]
    assert after.shape[0] > 100 and np.all(after == NEUTRAL)       # neutral from then on, no re-try
