"""Optional numba compilation of the plain-float control math (SITL campaigns only): vehicle.jit's.

One decorator, one environment switch and one cache policy serve the plant and the law: this module
re-exports `vehicle.jit.maybe_njit` (numba.njit(cache=True) when the environment variable RT_JIT is "1"
when vehicle.jit is first imported AND numba is importable; the function itself otherwise) and its
cache folder named by a digest of the sources (vehicle.jit.cache_dir). The functions it decorates are
written in the subset numba compiles (floats, tuples, preallocated float buffers; no dicts or objects),
so the same source runs as plain Python in the daemon and compiled in a campaign. The daemon never sets
RT_JIT and never imports numba (tests/unit/test_architecture.py); numba is the optional extra `fast`.
"""
from __future__ import annotations

from vehicle.jit import ENV_VAR, JIT_ENABLED, cache_dir, maybe_njit

#: True when the decorated functions are numba-compiled (buffers must then be numpy float arrays)
JIT_ACTIVE = JIT_ENABLED

__all__ = ["ENV_VAR", "JIT_ACTIVE", "JIT_ENABLED", "cache_dir", "maybe_njit"]
