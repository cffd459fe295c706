"""Figures of a real (short) closed-loop run and of a comparison directory: each PNG is written, is a
valid PNG and is not blank."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from tracking.record import load_log  # noqa: E402
from analysis.plot import plot_comparison, plot_run  # noqa: E402
from sitl.run import run_closed_loop, write_run  # noqa: E402
from sitl.scenario import load_scenario  # noqa: E402

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
RUN_FIGS = ("fig3_trajectory.png", "fig4_boundaries.png", "fig5_errors_commands.png", "funnel.png")


def assert_real_png(path: Path, min_px=(300, 300)) -> None:
    import matplotlib.image as mpimg

    assert path.is_file(), path
    assert path.read_bytes()[:8] == PNG_MAGIC, f"{path}: not a PNG"
    assert path.stat().st_size > 20_000, f"{path}: suspiciously small ({path.stat().st_size} B)"
    img = mpimg.imread(path)
    h, w = img.shape[:2]
    assert h >= min_px[0] and w >= min_px[1], f"{path}: {w}x{h}"
    rgb = img[..., :3]
    assert float(np.var(rgb)) > 1e-3, f"{path}: blank (no pixel variance)"
    # a drawn figure has a white background with a minority of drawn pixels
    ink = np.mean(np.any(rgb < 0.9, axis=-1))
    assert 0.01 < ink < 0.9, f"{path}: {100 * ink:.1f} % drawn pixels"


@pytest.fixture(scope="module")
def short_run(tmp_path_factory) -> Path:
    sc = load_scenario("paper").with_overrides(duration_s=5)
    rec, summary = run_closed_loop(sc, "blf")
    out = tmp_path_factory.mktemp("run") / "run"
    write_run(out, rec, summary)
    return out


def test_plot_run_writes_the_figures(short_run):
    paths = plot_run(short_run)
    assert [p.name for p in paths] == list(RUN_FIGS)
    for p in paths:
        assert p.parent == short_run
        assert_real_png(p)


def test_plot_run_accepts_str_and_marks_breaches(short_run, tmp_path):
    """A log with breach and jump ticks (injected) plots as well; the breach path is exercised."""
    d = tmp_path / "breach"
    shutil.copytree(short_run, d)
    with np.load(d / "log.npz") as z:
        cols = [str(c) for c in z["columns"]]
        data = z["data"].copy()
    i = {c: k for k, c in enumerate(cols)}
    n = data.shape[0]
    data[n // 2: n // 2 + 20, i["dist"]] = data[n // 2: n // 2 + 20, i["r_outer"]] + 0.1
    data[n // 2: n // 2 + 20, i["boundary_breach"]] = 1
    data[n // 3, i["yaw_err"]] = data[n // 3, i["yaw_bound"]] * 1.5
    data[n // 3, i["yaw_breach"]] = 1
    data[n // 4, i["ref_jump"]] = 1
    np.savez_compressed(d / "log.npz", data=data, columns=np.array(cols))
    (d / "summary.json").unlink()          # the titles fall back without a summary
    paths = plot_run(str(d))
    for p in paths:
        assert_real_png(p)
    assert load_log(d / "log.npz")["boundary_breach"].sum() == 20


def test_plot_comparison(short_run, tmp_path):
    cmp_dir = tmp_path / "cmp"
    for ctrl, seeds in (("blf", (0, 1)), ("b", (2,))):
        for seed in seeds:
            dst = cmp_dir / ctrl / f"seed-{seed}"
            shutil.copytree(short_run, dst)
            s = json.loads((dst / "summary.json").read_text())
            s.update(controller=ctrl, seed=seed)
            (dst / "summary.json").write_text(json.dumps(s))
    (cmp_dir / "not-a-controller").mkdir()  # ignored: no seed-<k>/log.npz below it
    paths = plot_comparison(cmp_dir)
    assert [p.name for p in paths] == ["fig_boundaries_compare.png", "fig_metrics_compare.png"]
    for p in paths:
        assert p.parent == cmp_dir
        assert_real_png(p)


def test_plot_comparison_empty_dir(tmp_path):
    with pytest.raises(FileNotFoundError):
        plot_comparison(tmp_path)


def test_matplotlib_not_imported_by_other_packages():
    code = ("import sys, tracking.record, sitl.run, sitl.cli, analysis.summary; "
            "sys.exit(1 if 'matplotlib' in sys.modules else 0)")
    r = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[2],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr or "matplotlib imported at import time"
