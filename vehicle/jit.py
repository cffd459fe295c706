"""`maybe_njit`: compile a function with numba when asked to, run it as plain Python otherwise.

The plant's float functions (vehicle.dynamics `*_f`, sitl.plant's kernel) are written in the subset
numba compiles: floats, tuples, 1-D float arrays indexed element by element. Decorated with
`maybe_njit`, the SAME functions run as plain Python (default) or compiled, when the environment
variable RT_JIT=1 is set AND numba is importable (the optional extra `fast`). The choice is made once,
when this module is first imported; without RT_JIT=1 numba is never imported (the daemon never needs
it). Compiled code is cached on disk (`cache=True`), so only the first process pays the compile.

numba's cache notices a change in the file of a compiled function, not in the functions it calls from
other files (the plant's kernel inlines vehicle.dynamics' `nu_dot_f`). So unless NUMBA_CACHE_DIR is
set, the cache lives in a directory named by a digest of the project's source files (names, sizes,
modification times): any edit of them starts a fresh cache instead of loading stale machine code.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

#: the environment variable that turns compilation on ("1", "true", "yes")
ENV_VAR = "RT_JIT"


def _wanted() -> bool:
    return os.environ.get(ENV_VAR, "").strip().lower() in ("1", "true", "yes", "on")


#: the packages whose sources compiled functions come from (and may call across)
SOURCE_PACKAGES = ("vehicle", "allocation", "tracking", "sitl")


def source_digest(root: Path, packages=SOURCE_PACKAGES) -> str:
    """Digest of the names, sizes and modification times of the *.py files of `packages` under root."""
    h = hashlib.sha256()
    for pkg in packages:
        for f in sorted((root / pkg).rglob("*.py")):
            st = f.stat()
            h.update(f"{f.relative_to(root)}:{st.st_size}:{st.st_mtime_ns};".encode())
    return h.hexdigest()[:16]


def cache_dir(root: Path | None = None) -> Path:
    """Where compiled functions are cached: XDG cache / region-tracking-numba / <source digest>."""
    root = Path(__file__).resolve().parents[1] if root is None else Path(root)
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "region-tracking-numba" / source_digest(root)


def _writable_cache_dir() -> Path:
    d = cache_dir()
    try:
        d.mkdir(parents=True, exist_ok=True)
        return d
    except OSError:         # no writable home (a service account): the system's temporary directory
        import tempfile
        d = Path(tempfile.gettempdir()) / "region-tracking-numba" / d.name
        d.mkdir(parents=True, exist_ok=True)
        return d


def _load_njit():
    if not _wanted():
        return None
    if not os.environ.get("NUMBA_CACHE_DIR"):
        os.environ["NUMBA_CACHE_DIR"] = str(_writable_cache_dir())     # read by numba when it is imported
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
