"""House rules that keep the daemon shippable alone: no simulator code, no heavy imports."""
import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MATH = ("vehicle", "allocation")


def _imports(path: Path):
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module


def test_daemon_never_imports_simulator_or_plotting_code():
    bad = []
    for f in sorted((ROOT / "daemon").rglob("*.py")):
        for mod in _imports(f):
            top = mod.split(".")[0]
            if top in ("sitl", "matplotlib", "rtctl"):
                bad.append(f"{f.relative_to(ROOT)} imports {mod}")
    assert not bad, bad


def test_math_packages_do_no_io_and_import_no_transport():
    bad = []
    for pkg in MATH:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            for mod in _imports(f):
                top = mod.split(".")[0]
                if top in ("daemon", "sitl", "rtctl", "pymavlink", "can", "dronecan", "socket", "serial"):
                    bad.append(f"{f.relative_to(ROOT)} imports {mod}")
    assert not bad, bad


def test_importing_the_daemon_loads_no_simulator_or_plotting():
    code = ("import sys, importlib\n"
            "for m in ('daemon.main', 'daemon.blf', 'daemon.laws'):\n"
            "    try:\n        importlib.import_module(m)\n"
            "    except ModuleNotFoundError as e:\n        if e.name != m: raise\n"
            "bad = [m for m in sys.modules if m.split('.')[0] in ('sitl', 'matplotlib', 'sympy', 'rtctl')]\n"
            "print(bad); sys.exit(1 if bad else 0)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
