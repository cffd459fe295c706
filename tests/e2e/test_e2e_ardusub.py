"""End-to-end: a real rtd process against a fake ArduSub (tests/fake_autopilot.py) on 127.0.0.1.

rtd reads odometry as ATTITUDE_QUATERNION + LOCAL_POSITION_NED and drives the thrusters with
RC_CHANNELS_OVERRIDE: the arm is refused while the passthrough is not set up, accepted after
`rtd --setup-autopilot`; overrides carry the configured sysid and channels; neutral in fail-safe;
released on disarm and on exit; `rtd --restore-autopilot` puts the parameters back. Bounded in time."""
from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import pytest

from fake_autopilot import UINT16_MAX, FakeArduSub
from procs import PY, ROOT, env
from sitl.demo import toml_dumps
from tests.e2e.test_e2e_mavlink import Gcs, start_daemon, txt
from wire.mavlink import M, command_long_arm

CHANNELS = list(range(9, 17))


def ardusub_cfg(port: int, **sections) -> dict:
    d = {
        "vehicle": "bluerov2_heavy",
        "output": "rc_override",
        "links": {"vehicle": f"udpout:127.0.0.1:{port}", "gcs": "udpin:127.0.0.1:0"},
        "loop": {"rate_hz": 50.0, "clock": "wall"},
        "odometry": {"source": "ardupilot"},
        "rc_override": {"channels": CHANNELS, "system_id": 255},
        "safety": {"freshness_timeout_s": 0.2, "recovery_s": 0.2},
        "arming": {"auto_arm": False, "arm_healthy_s": 0.2},
        "telemetry": {"rate_hz": 10.0, "heartbeat_hz": 5.0},
        "log": {"format": "kv"},
        "controller": {"type": "blf"},
        "reference": {"type": "waypoints", "frame": "armed_pose", "points": [[0.5, 0, 0], [1.0, 0, 0]],
                      "speed": 0.05, "yaw": 0.0},
    }
    for k, v in sections.items():
        d.setdefault(k, {}).update(v)
    return d


def arm(gcs: Gcs, on: bool, timeout=3.0):
    """Send ARM_DISARM; (result, STATUSTEXTs received meanwhile)."""
    n0 = len(gcs.msgs)
    gcs.link.send(command_long_arm(on))
    ack = gcs.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == M.MAV_CMD_COMPONENT_ARM_DISARM, timeout)
    gcs.wait(lambda m: False, 0.3)             # the STATUSTEXT that follows
    texts = "".join(txt(m) for _, m in gcs.msgs[n0:] if m.get_type() == "STATUSTEXT")   # chunks joined
    return (None if ack is None else ack.result), texts


def tool(cfg_path: Path, flag: str) -> subprocess.CompletedProcess:
    return subprocess.run([PY, "-m", "daemon.main", "--config", str(cfg_path), flag, "--timeout", "10"],
                          capture_output=True, text=True, env=env(), cwd=str(ROOT), timeout=60)


def test_rc_override_arm_refused_then_set_up_overrides_neutral_release(procs, tmp_path, capsys):
    fake = FakeArduSub(armed=True, origin=False).start(max_s=90.0)
    try:
        cfg = ardusub_cfg(fake.port)
        rtd, gport = start_daemon(procs, tmp_path, cfg)
        gcs = Gcs(gport)
        # 0. no EKF origin yet (attitude only): said once, and the arm is refused saying why
        assert gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and "no EKF origin yet" in txt(m), 10.0), \
            "no EKF-origin STATUSTEXT:\n" + "\n".join(rtd.err_lines[-10:])
        res, texts = arm(gcs, True)
        assert res == M.MAV_RESULT_TEMPORARILY_REJECTED and "the autopilot has no EKF origin yet" in texts, texts
        fake.origin = True
        # streams requested at the loop rate, odometry healthy
        assert gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and "odometry from" in txt(m), 10.0), \
            "no odometry from the fake's streams:\n" + "\n".join(rtd.err_lines[-10:])
        assert (31, M.MAV_RESULT_ACCEPTED) in fake.acks and (32, M.MAV_RESULT_ACCEPTED) in fake.acks
        assert abs(fake.intervals[31] - 0.02) < 1e-9                 # 50 Hz = loop.rate_hz
        # 1. passthrough not set up: refused, saying which parameter
        texts = ""
        for _ in range(20):
            res, texts = arm(gcs, True)
            if "passthrough not set up" in texts:
                break
            time.sleep(0.2)
        assert res == M.MAV_RESULT_TEMPORARILY_REJECTED
        assert "SERVO1_FUNCTION = 33 (motor 1), thruster 1 needs 59 (RCIN9)" in texts, texts
        assert not any(o[2][8] not in (0, UINT16_MAX - 1) for o in fake.overrides), "live PWM while refused"
        # 2. rtd --setup-autopilot (a second process, while rtd runs), then the arm is accepted
        cfg_path = tmp_path / "rtd.toml"
        r = tool(cfg_path, "--setup-autopilot")
        assert r.returncode == 0, r.stderr
        assert "SERVO1_FUNCTION: 33 -> 59" in r.stderr
        backup = json.loads((tmp_path / "rtd-autopilot-params.json").read_text())
        assert backup["params"]["SERVO8_FUNCTION"] == 40.0
        assert [int(fake.params[f"SERVO{i}_FUNCTION"]) for i in range(1, 9)] == list(range(59, 67))
        for _ in range(10):
            res, texts = arm(gcs, True)
            if res == M.MAV_RESULT_ACCEPTED:
                break
            time.sleep(0.3)
        assert res == M.MAV_RESULT_ACCEPTED, texts
        # 3. overrides every tick from sysid 255 on channels 9..16 only, thrusters driven through passthrough
        n0 = len(fake.overrides)
        time.sleep(1.0)
        new = fake.overrides[n0:]
        assert len(new) >= 30, f"{len(new)} overrides in 1 s at 50 Hz"
        assert all(src == 255 for _, src, _ in new) and fake.rejected_sysid == 0
        last = new[-1][2]
        assert last[:8] == [UINT16_MAX] * 8 and last[16:] == [0, 0]
        assert all(1100 <= v <= 1900 for v in last[8:16])
        assert any(v != 1500 for _, _, vals in new for v in vals[8:16]), "the law never moved a thruster"
        assert all(fake.servo(i) == fake.rc[7 + i] for i in range(1, 9))
        gaps = [b[0] - a[0] for a, b in zip(new, new[1:])]
        pwm = [v for _, _, vals in new for v in vals[8:16]]
        with capsys.disabled():
            print(f"\n[rc_override] {len(new)} overrides in 1.0 s (loop 50 Hz), max gap {max(gaps) * 1e3:.1f} ms, "
                  f"PWM {min(pwm)}..{max(pwm)} us, rejected (wrong sysid) {fake.rejected_sysid}")
        # 4. odometry stops: fail-safe, neutral on every thruster channel
        fake.origin = False                       # LOCAL_POSITION_NED stops: no more pairs
        assert gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and "FAILSAFE" in txt(m), 3.0)
        time.sleep(0.2)
        assert fake.overrides[-1][2][8:16] == [1500] * 8
        fake.origin = True
        # 5. disarm: released (UINT16_MAX - 1 on our channels: outputs no longer driven by the override)
        res, _ = arm(gcs, False)
        assert res == M.MAV_RESULT_ACCEPTED
        time.sleep(0.2)
        assert fake.overrides[-1][2][8:16] == [UINT16_MAX - 1] * 8
        assert all(fake.servo(i) == 0 for i in range(1, 9))
        # 6. exit: released again, clean stop
        n1 = len(fake.overrides)
        rtd.p.send_signal(signal.SIGTERM)
        assert rtd.p.wait(10) == 0
        assert fake.overrides[-1][2][8:16] == [UINT16_MAX - 1] * 8 and len(fake.overrides) > n1
        # 7. rtd --restore-autopilot puts the motor functions back
        r = tool(cfg_path, "--restore-autopilot")
        assert r.returncode == 0, r.stderr
        assert [int(fake.params[f"SERVO{i}_FUNCTION"]) for i in range(1, 9)] == list(range(33, 41))
        assert (tmp_path / "rtd-autopilot-params.json.restored").exists()
        gcs.close()
    finally:
        fake.stop()


def test_check_reports_source_output_and_what_is_verified(tmp_path):
    p = tmp_path / "rtd.toml"
    p.write_text(toml_dumps(ardusub_cfg(14550)))
    r = subprocess.run([PY, "-m", "daemon.main", "--config", str(p), "--check"], capture_output=True, text=True,
                       env=env(), cwd=str(ROOT), timeout=60)
    assert r.returncode == 0, r.stderr
    assert "odometry: ardupilot" in r.stderr and "output: rc_override" in r.stderr
    assert "SERVO1_FUNCTION = 59" in r.stderr and "MAV_GCS_SYSID (or SYSID_MYGCS) = 255" in r.stderr
    assert "breach policy: neutral" in r.stderr
