"""The documentation stays true: docs/extending.md's code runs, links resolve, the README stays short.

``docs/extending.md`` is a tutorial whose ```python blocks are run here, in order, in one
namespace (a later block uses what an earlier one defined), exactly as a reader pasting them
into one session would. The blocks keep themselves tiny (a few episodes on envpool).
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from helpers import OUTSIDE

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
README = ROOT / "README.md"

_FENCE = re.compile(r"^```python[ \t]*\n(.*?)^```[ \t]*$", re.DOTALL | re.MULTILINE)
_LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")


def python_blocks(path: Path) -> list[str]:
    """The ```python fenced blocks of a markdown file, in order."""
    return [m.group(1) for m in _FENCE.finditer(path.read_text(encoding="utf-8"))]


def test_python_blocks_are_found(tmp_path):
    text = "intro\n```python\nx = 1\n```\nmore\n```bash\nls\n```\n```python\ny = x + 1\n```\n"
    path = tmp_path / "t.md"
    path.write_text(text, encoding="utf-8")
    assert python_blocks(path) == ["x = 1\n", "y = x + 1\n"]


@pytest.mark.slow
def test_extending_runs(monkeypatch, tmp_path):
    """Every ```python block of docs/extending.md, in order, in one namespace."""
    blocks = python_blocks(DOCS / "extending.md")
    assert blocks, "docs/extending.md has no ```python blocks"
    monkeypatch.chdir(tmp_path)  # anything a block writes lands in a scratch folder
    namespace: dict = {"__name__": "docs_extending"}
    from jaxguard import detectors

    before = set(detectors._REGISTRY)
    try:
        for i, code in enumerate(blocks):
            try:
                # running the tutorial is the point of this test
                exec(compile(code, f"docs/extending.md, python block {i + 1}", "exec"),  # noqa: S102
                     namespace)
            except Exception as e:  # name the block that failed, keep the traceback
                raise AssertionError(f"docs/extending.md python block {i + 1} failed: {e!r}"
                                     ) from e
    finally:  # the tutorial's toy detector must not leak into later tests
        for name in set(detectors._REGISTRY) - before:
            detectors.unregister(name)


def test_readme_is_short_and_has_the_two_commands():
    text = README.read_text(encoding="utf-8")
    assert len(text.encode("utf-8")) <= 6500, "README.md should stay a two-minute read (~6 KB)"
    assert 'pip install -e ".[dev]" && python -m experiments.sweep' in text
    assert "bash tests/run.sh" in text


@pytest.mark.parametrize("path", [README, *sorted(DOCS.glob("*.md"))], ids=lambda p: p.name)
def test_relative_links_resolve(path):
    missing = []
    for target in _LINK.findall(path.read_text(encoding="utf-8")):
        if "://" in target or target.startswith("mailto:"):
            continue
        if not (path.parent / target).exists():
            missing.append(target)
    assert not missing, f"{path.name} links to missing files: {missing}"


@pytest.mark.parametrize("path", [README, *sorted(DOCS.glob("*.md"))], ids=lambda p: p.name)
def test_docs_stand_on_their_own(path):
    """The project cites the paper and docs/, never files outside the repository."""
    text = path.read_text(encoding="utf-8")
    for needle in OUTSIDE:
        assert needle not in text, f"{path.name} cites {needle!r}"


_ABSOLUTE = re.compile(r"(?<![\w.~])/(?:tmp|work|check|root|home|Users|mnt|private|var|opt)/")
_TEXT = {".md", ".json", ".jsonl", ".csv", ".txt", ".log", ".py", ".sh", ".toml", ".yaml"}


def _absolute_paths(text: str) -> list[int]:
    return [text.count("\n", 0, m.start()) + 1 for m in _ABSOLUTE.finditer(text)]


def test_the_path_finder_finds_what_a_machine_leaves():
    """The rule the next test applies: a machine's absolute folders are found, a repository
    path, a unit (m/s) or a URL's path is not."""
    assert _absolute_paths('"policy": "/work/runs/rp/s0/best.msgpack"') == [1]
    assert _absolute_paths("ok\nwrote /tmp/x/REPORT.md") == [2]
    assert _absolute_paths("`--out /home/me/r`, 25 m/s") == [1]
    assert not _absolute_paths("experiments/results/robust_perception/policy_s0.msgpack, "
                               "26 m/s, https://example.org/tmp/a, runs/r2/last.msgpack")


def test_committed_results_docs_and_assets_record_no_machine_paths():
    """Results travel: no text file under experiments/results/, docs/ or jaxguard/assets/
    (a study's cache aside, which is never committed) names a folder of the machine that made
    it; paths are relative to the repository."""
    bad = []
    for top in ("experiments/results", "docs", "jaxguard/assets"):
        for path in sorted((ROOT / top).rglob("*")):
            if path.suffix not in _TEXT or "cache" in path.relative_to(ROOT).parts:
                continue
            for line in _absolute_paths(path.read_text(encoding="utf-8", errors="replace")):
                bad.append(f"{path.relative_to(ROOT)}:{line}")
    assert not bad, f"absolute paths recorded: {bad[:20]}"
