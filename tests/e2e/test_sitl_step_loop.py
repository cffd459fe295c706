"""End-to-end: the one SITL step loop (`sitl.serve.SitlServer`) in all four combinations of pacing
(lockstep | realtime) x command source (MAVLink HIL_ACTUATOR_CONTROLS | DroneCAN RawCommand over the slcan
emulation), each with real `rt-sitl serve` and `rtd` processes over UDP on 127.0.0.1, a few simulated
seconds each; the scenario's [sensors] odometry dropout; the demo's holding of truth rows that have no
daemon log row; time_usec on the integer-microsecond grid at a rate that does not divide 1e6."""
from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from sitl.demo import run_demo, toml_dumps
from sitl.pacing import StepStatus
from sitl.serve import load_truth
from tracking.record import columns
from procs import PY

DROPOUT = 0.2
DURATION_S = 2.0
STEPS = int(DURATION_S * 100)


def dropout_scenario(tmp_path: Path, p: float = DROPOUT) -> Path:
    """The paper scenario with odometry drop-outs (its [sensors] table) and nothing else changed."""
    text = resources.files("sitl").joinpath("scenarios/paper.toml").read_text()
    text = text.replace('name = "paper"', 'name = "paper-dropout"', 1)
    path = tmp_path / "dropout.toml"
    path.write_text(text + f"\n[sensors]\ndropout_probability = {p!r}\n")
    return path


def rtd_cfg(sitl_port: int, clock: str, commands: str, can_url: str, rate_hz: float = 100.0) -> dict:
    cfg = {
        "vehicle": "odin",
        "output": commands,
        "links": {"vehicle": f"udpout:127.0.0.1:{sitl_port}", "gcs": ""},
        "loop": {"rate_hz": rate_hz, "clock": clock},
        "safety": {"freshness_timeout_s": 0.5, "recovery_s": 0.05},
        "arming": {"auto_arm": True, "arm_healthy_s": 0.0},
        "log": {"format": "kv"},
        "controller": {"type": "blf"},
        "reference": {"type": "paper_dubins", "frame": "paper", "z_d": -2.0},
    }
    if commands == "can":
        cfg["can"] = {"interface": "slcan", "channel": can_url, "bitrate": 1000000, "sleep_after_open": 0.0,
                      "node_id": 10}
    return cfg


def serve_with_rtd(procs, tmp_path: Path, mode: str, commands: str, scenario: str, duration_s: float,
                   rate_hz: float = 100.0, extra=()):
    """rt-sitl serve + rtd; returns (DONE statistics, truth record)."""
    truth = tmp_path / "truth.npz"
    sitl = procs([PY, "-m", "sitl.cli", "serve", "--url", "udpin:127.0.0.1:0", "--scenario", scenario,
                  "--duration", str(duration_s), "--mode", mode, "--commands", commands, "--rate", str(rate_hz),
                  "--record", str(truth), "--ready", "--connect-timeout", "20", *extra])
    ready = sitl.wait_out("READY ", 20.0)
    assert ready, "rt-sitl serve did not start:\n" + "\n".join(sitl.err[-20:])
    info = json.loads(ready)
    port = int(info["local"].rsplit(":", 1)[1])
    clock = "lockstep" if mode == "lockstep" else "wall"
    (tmp_path / "rtd.toml").write_text(toml_dumps(rtd_cfg(port, clock, commands, info.get("can_url", ""),
                                                          rate_hz)))
    rtd = procs([PY, "-m", "daemon.main", "--config", str(tmp_path / "rtd.toml")])
    done = sitl.wait_out("DONE ", 60.0 + 3 * duration_s)
    assert done, "rt-sitl serve did not finish:\n" + "\n".join(sitl.err[-20:] + rtd.err[-20:])
    assert sitl.p.wait(10) == 0
    assert rtd.terminate(10.0) == 0, "\n".join(rtd.err[-20:])
    return json.loads(done), load_truth(truth)


@pytest.mark.parametrize("commands", ["mavlink", "can"])
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_one_step_loop_every_pacing_and_command_source(procs, tmp_path, mode, commands):
    st, tr = serve_with_rtd(procs, tmp_path, mode, commands, str(dropout_scenario(tmp_path)), DURATION_S)
    status = tr["status"]
    n = {s: int(np.count_nonzero(status == s)) for s in StepStatus}
    assert st["mode"] == mode and st["commands"] == commands and st["steps"] == STEPS == len(status)
    assert tr["meta"]["status_codes"] == {s.name.lower(): int(s) for s in StepStatus}
    assert set(np.unique(status)) <= {int(s) for s in StepStatus}

    # the scenario's [sensors] odometry dropout: ODOMETRY not sent, counted, marked in the record
    assert st["dropped_odometry"] == n[StepStatus.DROPPED]
    assert 0.1 * STEPS < st["dropped_odometry"] < 0.3 * STEPS            # p = 0.2, seed 0
    assert np.all(np.isnan(tr["latency_us"][status == StepStatus.DROPPED]))

    # every answered step: status ok, latency measured; every applied command came from the daemon
    answered = status == StepStatus.OK
    assert st["commands_rx"] >= n[StepStatus.OK]
    assert np.all(np.isfinite(tr["latency_us"][answered]))
    assert np.any(tr["armed"] == 1)
    if mode == "lockstep":
        assert n[StepStatus.OK] > 0 and np.any(tr["command"][answered] != 0.0)
    else:
        # two free-running 100 Hz clocks: when rtd's tick falls just before each ODOMETRY, every answer is a
        # step late and the step holds it (seen on a CI run: 0 ok, 160 held, 199 commands received); what
        # holds at any phase is that rtd answered and its commands were applied
        assert st["commands_rx"] > 0
        assert np.any(tr["command"][answered | (status == StepStatus.HELD)] != 0.0)
    if commands == "can":
        assert st["can"]["commands_rx"] >= st["commands_rx"] and st["mavlink_commands_ignored"] == 0
    else:
        assert st["can"] == {}

    if mode == "lockstep":
        # the daemon answers every ODOMETRY it gets, and nothing else: no step without its answer
        assert n[StepStatus.HELD] == 0
        assert st["missing_commands"] == n[StepStatus.MISSING] == 0 and st["late_commands"] == 0
        assert st["commands_rx"] == n[StepStatus.OK] == STEPS - st["dropped_odometry"]
    else:
        # realtime: every step without its answer in the period counts missing, dropped or held
        assert n[StepStatus.MISSING] == 0
        assert st["missing_commands"] == n[StepStatus.HELD] + n[StepStatus.DROPPED] > 0


def test_time_usec_on_the_integer_microsecond_grid_at_300_hz(procs, tmp_path):
    """300 Hz: the period 3333.33 us is no whole number; time_usec = round(k * 1e6 / 300), not k * 3333."""
    rate, duration = 300.0, 1.0
    st, tr = serve_with_rtd(procs, tmp_path, "lockstep", "mavlink", "paper", duration, rate,
                            extra=("--no-sensor-errors",))
    k = np.arange(int(rate * duration))
    assert st["steps"] == len(k) == len(tr["t"])
    t_us = np.round(tr["t"] * 1e6).astype(np.int64)
    assert np.array_equal(t_us, np.round(k * 1e6 / rate).astype(np.int64))
    assert t_us[-1] == 996667                                 # k * 3333 would be 996567
    # the daemon's answers carry the same time_usec: every ODOMETRY answered, none late
    assert st["commands_rx"] == len(k) and st["late_commands"] == 0 and st["missing_commands"] == 0


def test_demo_holds_the_previous_daemon_row_where_the_odometry_was_dropped(tmp_path):
    """merge_truth: a truth step without a daemon log row (rtd never saw that ODOMETRY) holds the previous
    daemon row (observer, wrench, thrust, commands, flags), while its state and funnel columns are the
    true state of that step."""
    out = tmp_path / "demo"
    s = run_demo(out, scenario=str(dropout_scenario(tmp_path)), duration=DURATION_S, plot=False)
    tr = load_truth(out / "truth.npz")
    dropped = np.flatnonzero(tr["status"] == StepStatus.DROPPED)
    assert s["dropped_odometry"] == len(dropped) > 0 and s["ticks"] == STEPS
    assert s["daemon_rows_matched"] == STEPS - len(dropped)
    with np.load(out / "log.npz") as z:
        data, cols = z["data"], [str(c) for c in z["columns"]]
    assert cols == columns(8)
    ix = {c: i for i, c in enumerate(cols)}
    daemon_cols = [ix[c] for c in cols if c[:2] in ("d1", "d2", "ta", "ac") or c[0] in "fu" and c[1:].isdigit()]
    assert len(daemon_cols) == 6 + 12 + 16
    held = dropped[dropped > 0]
    assert held.size > 0
    assert np.array_equal(data[held][:, daemon_cols], data[held - 1][:, daemon_cols])
    late = held[held > 20]                                    # once the thrusters run: nonzero, so held
    assert late.size > 0 and np.all(np.any(data[late][:, [ix["f1"], ix["u1"]]] != 0.0, axis=1))
    # the state columns are the truth of that very step, not held
    assert np.array_equal(data[held][:, ix["x"]:ix["x"] + 6], tr["eta"][held])
