"""The import rules of the house, checked on parsed imports (ast), not by grep.

Programs: `daemon` (rtd), `sitl` (rt-sitl), `rtctl`. They never import each other, in any direction.
Libraries under them import no program, and each imports only the libraries below it:

    vehicle, allocation          the model home and allocation: pure math, no I/O, no transports
    tracking                     control library (laws, observer, funnels, references, log schema)
    wire                         wire protocols (MAVLink, rtd telemetry encoding, ODOMETRY checks, DroneCAN)
    runtime                      process plumbing (structured logs, deadline scheduler, child processes)
    analysis                     plots and analysis of recorded runs (reads .tlog telemetry through wire)
"""
import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PROGRAMS = ("daemon", "sitl", "rtctl")
#: library -> the project packages it may import (besides itself)
LIBRARIES = {
    "vehicle": set(),
    "allocation": {"vehicle"},
    "tracking": {"vehicle", "allocation"},
    "wire": {"vehicle"},
    "runtime": set(),
    "analysis": {"tracking", "vehicle", "wire"},
}
PROJECT = set(PROGRAMS) | set(LIBRARIES)
TRANSPORTS = {"pymavlink", "can", "dronecan", "socket", "serial", "subprocess", "threading"}
HEAVY = {"sitl", "matplotlib", "sympy", "rtctl", "scipy", "numba", "dask", "distributed"}
#: the one place a heavy package may be imported from, lazily and only on request: vehicle/jit.py (whose
#: decorator tracking/jit.py re-exports) loads numba when RT_JIT=1 (SITL campaigns); importing the daemon
#: with RT_JIT unset must still load none
OPTIONAL_HEAVY = {("vehicle/jit.py", "numba")}


def imports(path: Path):
    """Absolute top-level package of every import in `path` (relative imports resolve to its own package)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    own = path.relative_to(ROOT).parts[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name.split(".")[0], node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                yield own, node.lineno
            elif node.module:
                yield node.module.split(".")[0], node.lineno


def sources(pkg: str):
    return sorted((ROOT / pkg).rglob("*.py"))


def graph() -> dict[str, set[str]]:
    g = {}
    for pkg in sorted(PROJECT):
        deps = set()
        for f in sources(pkg):
            deps |= {top for top, _ in imports(f) if top in PROJECT and top != pkg}
        g[pkg] = deps
    return g


def test_every_package_is_known():
    pkgs = {p.name for p in ROOT.iterdir() if (p / "__init__.py").exists()}
    assert pkgs <= PROJECT, f"new top-level package(s) {pkgs - PROJECT}: add them to the rules"


@pytest.mark.parametrize("prog", PROGRAMS)
def test_programs_never_import_each_other(prog):
    bad = [f"{f.relative_to(ROOT)}:{ln} imports {top}" for f in sources(prog) for top, ln in imports(f)
           if top in PROGRAMS and top != prog]
    assert not bad, bad


@pytest.mark.parametrize("lib", sorted(LIBRARIES))
def test_libraries_import_only_what_is_below_them(lib):
    allowed = LIBRARIES[lib] | {lib}
    bad = [f"{f.relative_to(ROOT)}:{ln} imports {top}" for f in sources(lib) for top, ln in imports(f)
           if top in PROJECT and top not in allowed]
    assert not bad, bad


@pytest.mark.parametrize("lib", ["vehicle", "allocation", "tracking"])
def test_math_libraries_do_no_io(lib):
    bad = [f"{f.relative_to(ROOT)}:{ln} imports {top}" for f in sources(lib) for top, ln in imports(f)
           if top in TRANSPORTS]
    assert not bad, bad


def test_daemon_imports_no_plotting_or_simulator():
    bad = [f"{f.relative_to(ROOT)}:{ln} imports {top}" for pkg in ("daemon", "vehicle", "tracking", "wire", "runtime")
           for f in sources(pkg) for top, ln in imports(f) if top in HEAVY | {"analysis"}
           and (f.relative_to(ROOT).as_posix(), top) not in OPTIONAL_HEAVY]
    assert not bad, bad


def test_the_rule_catches_a_violation(tmp_path, monkeypatch):
    """The checker itself: a program importing another program is reported."""
    fake = tmp_path / "daemon"
    fake.mkdir()
    (fake / "x.py").write_text("import os\nfrom sitl.plant import Plant\nfrom . import y\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    got = list(imports(fake / "x.py"))
    assert ("sitl", 2) in got and ("daemon", 3) in got


def test_graph_is_acyclic_and_programs_are_leaves():
    g = graph()
    for prog in PROGRAMS:
        assert not any(prog in deps for deps in g.values()), f"something imports the program {prog}"
    seen, stack = set(), set()

    def visit(n):
        assert n not in stack, f"import cycle through {n}"
        if n in seen:
            return
        stack.add(n)
        for d in g[n]:
            visit(d)
        stack.discard(n)
        seen.add(n)

    for n in g:
        visit(n)


def test_importing_the_daemon_loads_no_simulator_or_plotting():
    code = ("import sys, importlib\n"
            "for m in ('daemon.main', 'daemon.loop', 'daemon.config', 'tracking.laws', 'tracking.blf',\n"
            "          'tracking.blf_float', 'tracking.jit', 'wire.fastlink'):\n"
            "    importlib.import_module(m)\n"
            f"bad = sorted(m for m in sys.modules if m.split('.')[0] in {sorted(HEAVY | {'analysis'})!r})\n"
            "print(bad); sys.exit(1 if bad else 0)\n")
    env = {k: v for k, v in os.environ.items() if k != "RT_JIT"}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60,
                       env=env)
    assert r.returncode == 0, r.stdout + r.stderr


def test_the_file_map_lists_every_file():
    """docs/architecture.md's file map names every tracked file outside tests/ and docs/img/, and only
    files that exist."""
    import re
    text = (ROOT / "docs" / "architecture.md").read_text()
    listed = set(re.findall(r"^\| `([^`]+)` \|", text.split("## File map", 1)[1], re.M))
    r = subprocess.run(["git", "ls-files"], capture_output=True, text=True, cwd=ROOT, timeout=30)
    if r.returncode != 0:
        pytest.skip("not a git checkout")
    tracked = {f for f in r.stdout.split() if not f.startswith(("tests/", "docs/img/"))}
    assert not tracked - listed, f"add to the file map in docs/architecture.md: {sorted(tracked - listed)}"
    gone = {f for f in listed - tracked if f != "tests/" and not (ROOT / f).exists()}
    assert not gone, f"the file map lists files that do not exist: {sorted(gone)}"
