"""The repository's docs are self-contained: a clone has everything its files point at.

- no tracked file refers to material outside the repository (the workspace's shared folder, or the
  notes that lived there by name);
- every relative link in README.md and docs/*.md resolves to a file in the repository, and a
  `#fragment` to a heading of that file;
- every paper equation number the code and docs cite as `eq. (N)` has its entry in docs/paper-notes.md.
"""
from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
THIS = Path(__file__).resolve()

# Built from parts so that the strings do not occur verbatim in this file's own source either.
OUTSIDE_PATHS = ("../" + "shared", "/work/" + "shared")
OUTSIDE_NAMES = ("ERR" + "ATA", "COMPARISONS" + ".md", "ODIN-" + "reference", "DESIGN" + ".md",
                 "autopilots/" + "README")
SKIP_DIRS = {".git", ".venv", "runs", "__pycache__", ".pytest_cache", "build", "dist"}


def tracked_files() -> list[Path]:
    """Files under version control (git ls-files); a plain walk when this is not a git checkout."""
    try:
        out = subprocess.run(["git", "-C", str(ROOT), "ls-files", "-z"], capture_output=True,
                             check=True, timeout=30).stdout
        files = [ROOT / p for p in out.decode().split("\0") if p]
    except (OSError, subprocess.SubprocessError):
        files = [p for p in ROOT.rglob("*")
                 if p.is_file() and not SKIP_DIRS.intersection(p.relative_to(ROOT).parts)
                 and not any(part.endswith(".egg-info") for part in p.relative_to(ROOT).parts)]
    return [p for p in files if p.is_file() and p.resolve() != THIS]


def find_mentions(files, needles, root: Path = ROOT) -> list[str]:
    hits = []
    for path in files:
        data = path.read_bytes()
        for needle in needles:
            pos = data.find(needle.encode())
            if pos >= 0:
                line = data.count(b"\n", 0, pos) + 1
                hits.append(f"{path.relative_to(root)}:{line}: {needle}")
    return hits


def test_tracked_files_are_found():
    names = {p.relative_to(ROOT).as_posix() for p in tracked_files()}
    assert {"README.md", "docs/paper-notes.md", "docs/vehicle.md", "pyproject.toml"} <= names
    assert "tests/unit/test_docs.py" not in names


def test_no_tracked_file_points_outside_the_repository():
    hits = find_mentions(tracked_files(), OUTSIDE_PATHS)
    assert not hits, "references outside the repository (a clone does not have them):\n" + "\n".join(hits)


def test_no_tracked_file_names_the_workspace_notes():
    # the shared notes these names refer to are not in a clone; their content is in docs/
    hits = find_mentions(tracked_files(), OUTSIDE_NAMES)
    assert not hits, "names of files outside the repository (point at docs/ instead):\n" + "\n".join(hits)


def test_mention_check_finds_a_planted_reference(tmp_path):
    f = tmp_path / "x.py"
    f.write_text("# see " + OUTSIDE_PATHS[0] + "/paper\n")
    f2 = tmp_path / "y.md"
    f2.write_text("clean\n")
    assert find_mentions([f, f2], OUTSIDE_PATHS, tmp_path) == [f"x.py:1: {OUTSIDE_PATHS[0]}"]


# ---- markdown links --------------------------------------------------------------------------------

FENCE = re.compile(r"^(```|~~~)")
INLINE_CODE = re.compile(r"(`+)(?:(?!\1).)+?\1")
INLINE_LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
REF_DEF = re.compile(r"^\s{0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s|$)")
SCHEME = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*:")
HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")


def prose_lines(text: str):
    """(line number, line) outside fenced code blocks, with inline code spans blanked."""
    fenced = False
    for n, line in enumerate(text.splitlines(), 1):
        if FENCE.match(line.lstrip()):
            fenced = not fenced
            continue
        if not fenced:
            yield n, INLINE_CODE.sub(lambda m: " " * len(m.group(0)), line)


def links(text: str):
    for n, line in prose_lines(text):
        for m in INLINE_LINK.finditer(line):
            yield n, m.group(1)
        m = REF_DEF.match(line)
        if m:
            yield n, m.group(1)


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: inline markup dropped, lower case, punctuation removed,
    spaces to hyphens."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)      # [text](url) -> text
    text = text.replace("`", "").replace("*", "")
    text = text.strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors_of(path: Path) -> set[str]:
    """Anchors of a markdown file, headings read from its raw lines (code spans kept)."""
    fenced = False
    seen: dict[str, int] = {}
    out = set()
    for line in path.read_text().splitlines():
        if FENCE.match(line.lstrip()):
            fenced = not fenced
            continue
        m = None if fenced else HEADING.match(line)
        if m:
            base = slug(m.group(2))
            k = seen.get(base, 0)
            seen[base] = k + 1
            out.add(base if k == 0 else f"{base}-{k}")
    return out


def broken_links(md: Path, root: Path = ROOT) -> list[str]:
    bad = []
    for n, target in links(md.read_text()):
        where = f"{md.relative_to(root)}:{n}: {target}"
        if SCHEME.match(target):
            continue                                        # http(s), mailto: not checked offline
        path_part, _, fragment = target.partition("#")
        if path_part.startswith("/"):
            bad.append(where + " (absolute path: not in a clone)")
            continue
        dest = (md.parent / path_part).resolve() if path_part else md.resolve()
        try:
            dest.relative_to(root)
        except ValueError:
            bad.append(where + " (outside the repository)")
            continue
        if not dest.exists():
            bad.append(where + " (no such file)")
        elif fragment and dest.suffix == ".md" and fragment not in anchors_of(dest):
            bad.append(where + f" (no heading #{fragment} in {dest.relative_to(root)})")
    return bad


def markdown_docs() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def test_there_are_links_to_check():
    n = sum(1 for md in markdown_docs() for _ in links(md.read_text()))
    assert n >= 10


@pytest.mark.parametrize("md", markdown_docs(), ids=lambda p: p.relative_to(ROOT).as_posix())
def test_relative_markdown_links_resolve(md):
    bad = broken_links(md)
    assert not bad, "broken links:\n" + "\n".join(bad)


def test_link_checker_reports_missing_files_and_anchors(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "b.md").write_text("# Title\n\n## The `x` part (1)\n\n## Title\n")
    md = tmp_path / "docs" / "a.md"
    md.write_text("ok [b](b.md), [b](b.md#the-x-part-1), [b](b.md#title-1), [w](https://e.org/x)\n"
                  "![img](img/none.png) and [gone](missing.md) and [bad](b.md#nowhere)\n"
                  "`[not a link](nothing.md)`\n```\n[in code](nothing.md)\n```\n"
                  "[up](../../x.md) [abs](/etc/passwd)\n[ref]: c.md\n")
    bad = broken_links(md, tmp_path.resolve())
    assert [b.split(": ", 1)[1].split(" ")[0] for b in bad] == [
        "img/none.png", "missing.md", "b.md#nowhere", "../../x.md", "/etc/passwd", "c.md"]


def test_slug_follows_github():
    assert slug("Telemetry table (DEBUG_FLOAT_ARRAY `RT_FUNNEL` index, NAMED_VALUE_FLOAT name)") == \
        "telemetry-table-debug_float_array-rt_funnel-index-named_value_float-name"
    assert slug("Comparison A: region boundary potential + RBF network (eq. (34))") == \
        "comparison-a-region-boundary-potential--rbf-network-eq-34"
    assert slug("Against the paper's claims") == "against-the-papers-claims"


# ---- equation numbers ------------------------------------------------------------------------------

# "eq. (5)-(8), (12)", "eqs. (34) and (35)", "equation 33", "Eq. 34", "paper (1)", "paper's (4)";
# Fossen's dotted numbers ("(3.44)") are not the paper's and are not matched.
CITE = re.compile(r"\b(?:eqs?\.|equations?)\s*((?:\(?\d+(?![.\d])\)?(?:\s*(?:-|,|and)\s*)?)+)"
                  r"|\bpaper(?:'s)?,?\s+\((\d+)\)", re.IGNORECASE)
NOTE_ROW = re.compile(r"^\|\s*((?:\(\d+\)\s*(?:-|,)?\s*)+)\|")


def numbers(spec: str) -> set[int]:
    """'(5)-(8), (12)' -> {5, 6, 7, 8, 12}."""
    toks = re.findall(r"\d+|-", spec)
    out: set[int] = set()
    i = 0
    while i < len(toks):
        if toks[i] == "-":
            i += 1
            continue
        a = int(toks[i])
        if i + 2 < len(toks) and toks[i + 1] == "-" and toks[i + 2] != "-":
            out.update(range(a, int(toks[i + 2]) + 1))
            i += 3
        else:
            out.add(a)
            i += 1
    return out


def cited_equations(files) -> dict[int, str]:
    cited: dict[int, str] = {}
    for path in files:
        if path.suffix not in (".py", ".md", ".toml"):
            continue
        for n, line in enumerate(path.read_text().splitlines(), 1):
            for m in CITE.finditer(line):
                for k in numbers(m.group(1) or m.group(2)):
                    cited.setdefault(k, f"{path.relative_to(ROOT)}:{n}")
    return cited


def noted_equations(text: str) -> set[int]:
    out: set[int] = set()
    for line in text.splitlines():
        m = NOTE_ROW.match(line)
        if m:
            out |= numbers(m.group(1))
    return out


def test_equation_number_parsing():
    assert numbers("(5)-(8), (12)") == {5, 6, 7, 8, 12}
    assert numbers("(34) and (35)") == {34, 35}
    assert numbers("(34) -") == {34}
    assert [numbers(m.group(1) or m.group(2)) for m in CITE.finditer(
        "eq. (1)-(2); Fossen eq. (3.44); the paper (4); eqs. 34 and 35; seq0; eq 0")] == \
        [{1, 2}, {4}, {34, 35}]
    assert noted_equations("| (21), (22) | x |\n| (28)-(30) | y |\n| eq. | z |\n") == {21, 22, 28, 29, 30}


def test_every_cited_equation_is_in_paper_notes():
    noted = noted_equations((ROOT / "docs" / "paper-notes.md").read_text())
    assert set(range(1, 36)) <= noted, sorted(set(range(1, 36)) - noted)
    cited = cited_equations(tracked_files())
    assert len(cited) >= 20
    missing = {k: where for k, where in cited.items() if k not in noted}
    assert not missing, f"cited but not in docs/paper-notes.md: {missing}"
