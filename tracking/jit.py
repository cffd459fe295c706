"""Optional numba compilation of the plain-float control math (SITL campaigns only).

`maybe_njit(f)` returns `f` unchanged unless the environment variable RT_JIT is "1" when this module is
first imported AND numba is importable; then it returns `numba.njit(f)`. The functions it decorates are
written in the subset numba compiles (floats, tuples, preallocated float buffers; no dicts or objects),
so the same source runs as plain Python in the daemon and compiled in a campaign. The daemon never sets
RT_JIT and never imports numba (tests/unit/test_architecture.py); numba is the optional extra `fast`.
"""
from __future__ import annotations

import os

ENV_VAR = "RT_JIT"


def _numba_njit():
    """numba.njit when RT_JIT=1 and numba is installed, else None (numba is imported only then)."""
    if os.environ.get(ENV_VAR, "") != "1":
        return None
    try:
        import numba
    except ImportError:
        return None
    return numba.njit


_NJIT = _numba_njit()
#: True when the decorated functions are numba-compiled (buffers must then be numpy float arrays)
JIT_ACTIVE = _NJIT is not None


def maybe_njit(f):
    """numba.njit(f) when JIT_ACTIVE, else f itself."""
    return f if _NJIT is None else _NJIT(f)
