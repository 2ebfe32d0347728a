"""The fenced ```python blocks of README.md and docs/*.md run as written.

A file's blocks run in order in one fresh Python process, as a reader would paste them, in
a scratch folder that holds the repository's ``experiments/`` (the examples read presets
from there) and, for the blocks that read a finished run, ``out/quick/`` filled by the
session's tiny training run (a 2 x 40-disk run writes the same ``results.npz`` as the main
job). A block is left out only with ``<!-- not-run: reason -->`` on the line before its
fence, and the reason must be given. Where a block prints a result, the output is checked
for a meaningful one (a converged relaxation, a nonzero pressure and gradient).
"""

import dataclasses
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^```(\S*)\s*$")
OPT_OUT = re.compile(r"^<!--\s*not-run:(.*?)-->\s*$")
NUMBER = r"([-+]?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?)"


@dataclasses.dataclass(frozen=True)
class Block:
    path: Path
    line: int          # 1-based line of the opening fence
    code: str
    opt_out: str | None  # the stated reason, or None when the block runs


def python_blocks(path: Path) -> list[Block]:
    """Every fenced ``python`` block of a Markdown file, with its opt-out reason if any."""
    lines = path.read_text().splitlines()
    blocks, i = [], 0
    while i < len(lines):
        match = FENCE.match(lines[i])
        if not match:
            i += 1
            continue
        end = next((j for j in range(i + 1, len(lines)) if lines[j].strip() == "```"), None)
        assert end is not None, f"{path.name}:{i + 1}: a code fence is never closed"
        if match.group(1) == "python":
            before = next((lines[j] for j in range(i - 1, -1, -1) if lines[j].strip()), "")
            opt = OPT_OUT.match(before.strip())
            blocks.append(Block(path, i + 1, "\n".join(lines[i + 1:end]) + "\n",
                                opt.group(1).strip() if opt else None))
        i = end + 1
    return blocks


def opt_out_markers(path: Path) -> list[tuple[int, str]]:
    return [(k + 1, line) for k, line in enumerate(path.read_text().splitlines())
            if "not-run" in line]


# What a file's output must show, as (pattern, check on the captured group, what it means).
EXPECTED = {
    "README.md": [
        (r"relaxation: (\w+)", lambda s: s == "converged", "the packing relaxes to rest"),
        (rf"relaxation: \w+, P = {NUMBER}", lambda s: float(s) > 0,
         "the relaxed packing is jammed (P > 0)"),
        (rf"dP/dk_n' = {NUMBER}", lambda s: float(s) > 0,
         "the pressure grows with the stiffness"),
        (rf"dP/dk_t' = {NUMBER}", lambda s: abs(float(s)) > 0,
         "a nonzero gradient along the tangential stiffness"),
        (r"members over (\d+) device", lambda s: int(s) >= 1, "the ensemble is placed"),
        (r"training: (\d+) cycles", lambda s: int(s) == 2, "the Python run trains 2 cycles"),
    ],
    "lammps.md": [
        (rf"F_x on disk 0 at run 0: {NUMBER}", lambda s: float(s) < 0,
         "LAMMPS pushes the overlapping disk 0 to -x"),
    ],
    "results_format.md": [
        (r"cycle_area shape \((\d+), \d+\)", lambda s: int(s) >= 1, "the file is read"),
    ],
}


def runnable_docs() -> list[Path]:
    return [p for p in DOCS if any(b.opt_out is None for b in python_blocks(p))]


def test_every_opt_out_names_its_reason_and_precedes_a_python_block():
    for path in DOCS:
        fenced = {b.line for b in python_blocks(path)}
        starts = {b.line: b for b in python_blocks(path)}
        for line, text in opt_out_markers(path):
            match = OPT_OUT.match(text.strip())
            assert match and match.group(1).strip(), (
                f"{path.name}:{line}: write the opt-out as '<!-- not-run: reason -->'")
            following = min((f for f in fenced if f > line), default=None)
            assert following is not None and starts[following].opt_out is not None, (
                f"{path.name}:{line}: a not-run marker must be the line before a ```python fence")


def test_every_checked_file_still_has_runnable_examples():
    assert set(EXPECTED) <= {p.name for p in runnable_docs()}


def test_extractor_finds_the_readme_examples_and_an_opt_out(tmp_path):
    doc = tmp_path / "x.md"
    doc.write_text("text\n```python\na = 1\n```\n\n<!-- not-run: needs a GPU -->\n"
                   "```python\nb = 2\n```\n```bash\nls\n```\n")
    blocks = python_blocks(doc)
    assert [(b.line, b.code, b.opt_out) for b in blocks] == [
        (2, "a = 1\n", None), (7, "b = 2\n", "needs a GPU")]
    assert len(python_blocks(ROOT / "README.md")) >= 4


def run_blocks(path: Path, folder: Path, timeout: float = 900) -> str:
    """Run a file's runnable blocks in order in a fresh interpreter; return its stdout."""
    blocks = [b for b in python_blocks(path) if b.opt_out is None]
    script = "".join(f"# --- {path.name}:{b.line}\n{b.code}" for b in blocks)
    (folder / "doc_blocks.py").write_text(script)
    env = dict(os.environ, MPLBACKEND="Agg", PYTHONUNBUFFERED="1")
    done = subprocess.run([sys.executable, "doc_blocks.py"], cwd=folder, env=env,
                          capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, (
        f"{path.name}: its python blocks failed (exit {done.returncode}):\n"
        f"{done.stdout[-3000:]}\n{done.stderr[-6000:]}")
    return done.stdout


@pytest.mark.integration
@pytest.mark.parametrize("path", runnable_docs(), ids=lambda p: p.name)
def test_docs_code_blocks_run_and_show_a_meaningful_result(path, tmp_path, trained_run):
    if path.name == "lammps.md":
        pytest.importorskip("lammps")
    (tmp_path / "experiments").symlink_to(ROOT / "experiments")
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "quick").symlink_to(trained_run.folder)
    out = run_blocks(path, tmp_path)
    for pattern, check, meaning in EXPECTED.get(path.name, []):
        match = re.search(pattern, out)
        assert match, f"{path.name}: the output should show {meaning} ({pattern!r}):\n{out}"
        assert check(match.group(1)), f"{path.name}: {meaning} fails: {match.group(0)}"
