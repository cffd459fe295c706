"""`rt-sitl soak`: a short lockstep soak (30 s simulated) of real rtd + rt-sitl serve processes, and the
window / verdict arithmetic on synthetic telemetry. No timing assertions: the figures are printed."""
from __future__ import annotations

import json
import math

from procs import PY
from sitl.soak import Windows, summarize

KEYS = {"window", "sim_s", "wall_s", "rtf", "rtd_rss_mb", "sitl_rss_mb", "tick_us_p50", "tick_us_p99",
        "tick_us_max", "ticks", "tick_deficit", "failsafes", "samples"}


def test_short_soak_reports_windows_and_a_flat_summary(procs, tmp_path):
    pr = procs([PY, "-m", "sitl.cli", "soak", "--duration", "30", "--window", "10", "--out", str(tmp_path)])
    lines = []
    for _ in range(10):
        got = pr.wait_out("{", 120.0)
        if got is None:
            break
        lines.append(json.loads("{" + got))
        if "summary" in lines[-1]:
            break
    assert lines and "summary" in lines[-1], pr.err_lines[-20:]
    wins, s = lines[:-1], lines[-1]["summary"]
    print(json.dumps(s))
    assert len(wins) == 3 and all(KEYS <= set(w) for w in wins)
    assert all(math.isfinite(w["rtd_rss_mb"]) and w["rtd_rss_mb"] > 0 for w in wins)
    assert all(w["samples"] > 0 and w["tick_us_p99"] >= w["tick_us_p50"] > 0 for w in wins)
    assert s["sitl_steps"] == 3000 and s["missing_commands"] == 0 and s["rtd_ticks"] >= 3000
    assert s["tick_deficit"] <= 0                  # lockstep: a tick per step (watchdog ticks only add)
    # the verdict says what the figures say (a stall of the shared CPU may trip a fail-safe: reported)
    assert (f"{s['rtd_failsafes']} fail-safes" in s["drift"]) == bool(s["rtd_failsafes"])
    assert (tmp_path / "soak.jsonl").read_text().count("\n") == 4
    assert pr.p.wait(30) == (1 if s["drift"] else 0)


def _feed(win, n, rate=100.0, skip_at=None, rss=lambda k: 50.0, dt_wall=0.01):
    """n telemetry samples, one per simulated 0.1 s; a tick is lost at sample `skip_at`."""
    ticks, out = 0, []
    for k in range(n):
        ticks += int(0.1 * rate) - (1 if k == skip_at else 0)
        w = win.add({"t": 0.1 * (k + 1), "ticks": ticks, "failsafes": 0, "tick_us": 100.0 + k % 7,
                     "tick_us_max": 300.0}, k * dt_wall * 10, (rss(k), 40.0))
        if w is not None:
            out.append(w)
    return out


def test_windows_and_verdict_find_a_missing_tick_and_memory_growth():
    win = Windows(10.0, 100.0)
    wins = _feed(win, 350)                               # 35 s of simulated time
    assert [w["window"] for w in wins] == [0, 1, 2] and all(w["tick_deficit"] == 0 for w in wins)
    assert summarize(wins, {"missing_commands": 0}, {"failsafes": 0})["drift"] == []
    win = Windows(10.0, 100.0)
    wins = _feed(win, 350, skip_at=150)
    assert [w["tick_deficit"] for w in wins] == [0, 1, 0]
    s = summarize(wins, {"missing_commands": 0}, {"failsafes": 0})
    assert s["tick_deficit"] == 1 and s["drift"] == []    # +-1 per window: the sampling edge
    wins = _feed(Windows(10.0, 100.0), 350, skip_at=150, dt_wall=0.01, rss=lambda k: 50.0 + 0.1 * k)
    s = summarize(wins + [dict(wins[-1], tick_deficit=9)], {"missing_commands": 2}, {"failsafes": 1})
    assert any("RSS grows" in d for d in s["drift"]) and any("ticks missing" in d for d in s["drift"])
    assert "2 commands missing" in s["drift"] and "1 fail-safes" in s["drift"]
