"""`maybe_njit`: compile a function with numba when asked to, run it as plain Python otherwise.

The plant's float functions (vehicle.dynamics `*_f`, sitl.plant's kernel) are written in the subset
numba compiles: floats, tuples, 1-D float arrays indexed element by element. Decorated with
`maybe_njit`, the SAME functions run as plain Python (default) or compiled, when the environment
variable RT_JIT=1 is set AND numba is importable (the optional extra `fast`). The choice is made once,
when this module is first imported; without RT_JIT=1 numba is never imported (the daemon never needs
it). Compiled code is cached on disk (`cache=True`), so only the first process pays the compile.
"""
from __future__ import annotations

import os

#: the environment variable that turns compilation on ("1", "true", "yes")
ENV_VAR = "RT_JIT"


def _wanted() -> bool:
    return os.environ.get(ENV_VAR, "").strip().lower() in ("1", "true", "yes", "on")


def _load_njit():
    if not _wanted():
        return None
    try:
        from numba import njit
    except ImportError:       # asked for but not installed: plain Python, same results, slower
        return None
    return njit


_NJIT = _load_njit()

#: True when the decorated functions are compiled by numba in this process
JIT_ENABLED = _NJIT is not None


def maybe_njit(fn=None, **options):
    """`@maybe_njit` or `@maybe_njit(fastmath=False, ...)`: numba.njit(cache=True, **options) when
    JIT_ENABLED, else the function unchanged."""
    def wrap(f):
        if _NJIT is None:
            return f
        return _NJIT(cache=True, **options)(f)

    if fn is not None and callable(fn):
        return wrap(fn)
    return wrap
