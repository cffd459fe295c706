"""End-to-end fixtures: the compiled plant's numba cache is warmed once per session.

`rt-sitl serve` compiles its plant when numba is importable (``--jit auto``, the default) before it says
READY; with a cold cache (any edit of the sources starts a new one, vehicle.jit) that compile takes
~8-25 s on a loaded 2-core machine, longer than the tests' READY waits. One child process pays it here,
before the first end-to-end test; every `rt-sitl serve` after it loads the cache (~1.5 s)."""
from __future__ import annotations

import importlib.util
import subprocess
import sys

import pytest

from procs import ROOT, env

WARM = ("import numpy as np\n"
        "from sitl.scenario import load_scenario\n"
        "sc = load_scenario('paper'); p = sc.make_plant()\n"
        "assert p.compiled\n"
        "p.advance(np.zeros(p.n_thr), sc.dt)\n")


@pytest.fixture(scope="session", autouse=True)
def warm_numba_cache():
    if importlib.util.find_spec("numba") is None:
        return
    e = env()
    e["RT_JIT"] = "1"
    r = subprocess.run([sys.executable, "-c", WARM], env=e, cwd=ROOT, capture_output=True, text=True,
                       stdin=subprocess.DEVNULL, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
