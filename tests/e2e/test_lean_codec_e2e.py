"""End-to-end: rtd with the lean codec (wire/fastlink.py, ``loop.codec = "lean"``, the default) and with
pymavlink for everything (``loop.codec = "pymavlink"``) on the same lockstep demo inputs: the SITL receives
the same commands, bit for bit, at every step, and rtd logs the same ticks; only the lean run took the fast
path (its counters)."""
from __future__ import annotations

import json

import numpy as np

from sitl.demo import run_demo
from sitl.serve import load_truth

DURATION_S = 1.5


def _run(tmp_path, codec):
    out = tmp_path / codec
    s = run_demo(out, "paper", seed=3, duration=DURATION_S, plot=False, jit="off", rtd_loop={"codec": codec})
    with np.load(out / "log.npz") as z:
        log = z["data"]
    stats = json.loads((out / "rtd-stats.json").read_text())
    return s, load_truth(out / "truth.npz"), log, stats


def test_lean_and_pymavlink_codecs_give_rtd_the_same_inputs_and_the_sitl_the_same_commands(tmp_path):
    s_lean, tr_lean, log_lean, st_lean = _run(tmp_path, "lean")
    s_py, tr_py, log_py, st_py = _run(tmp_path, "pymavlink")
    assert s_lean["sitl_plant_compiled"] is False and s_lean["ticks"] == int(DURATION_S * 100)
    assert s_lean["missing_commands"] == s_py["missing_commands"] == 0
    assert np.array_equal(tr_lean["command"], tr_py["command"]) and np.any(tr_lean["command"] != 0)
    assert np.array_equal(tr_lean["eta"], tr_py["eta"])
    assert log_lean.shape == log_py.shape and np.array_equal(log_lean, log_py, equal_nan=True)
    lean_out, py_out = st_lean["outputs"]["mavlink"], st_py["outputs"]["mavlink"]
    assert lean_out["lean"] == lean_out["sent"] > 0 and py_out["lean"] == 0 and py_out["sent"] == lean_out["sent"]
