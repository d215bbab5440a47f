"""The one-off analyses (experiments/analysis/) still import and run: each module imports
without running, the probes' --help exits 0, and the robust-perception summary, run on a copy
of the committed folder's inputs, writes the committed summary.json again."""

from __future__ import annotations

import importlib
import json
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NAMES = sorted(p.stem for p in (ROOT / "experiments" / "analysis").glob("*.py")
               if p.stem != "__init__")


def test_the_analyses_are_found():
    assert NAMES == ["consistency_probe", "history_probe", "robust_perception_summary",
                     "smooth_votes"]


@pytest.mark.parametrize("name", NAMES)
def test_each_analysis_imports_without_running(name):
    mod = importlib.import_module(f"experiments.analysis.{name}")
    assert callable(mod.main) and mod.__doc__


@pytest.mark.parametrize("name", ["consistency_probe", "history_probe"])
def test_the_probes_explain_themselves(name, capsys):
    mod = importlib.import_module(f"experiments.analysis.{name}")
    with pytest.raises(SystemExit) as e:
        mod.main(["--help"])
    assert e.value.code == 0 and "--episodes" in capsys.readouterr().out


def test_the_robust_perception_summary_remakes_its_committed_file(tmp_path, capsys):
    from experiments.analysis import robust_perception_summary as summary

    src = ROOT / "experiments" / "results" / "robust_perception"
    for f in src.glob("*_envpool.json"):
        shutil.copy(f, tmp_path)
    for f in src.glob("*_highway_env.json"):
        shutil.copy(f, tmp_path)
    for d in src.glob("sweep_*"):
        if (d / "breaking_point.csv").exists():
            (tmp_path / d.name).mkdir()
            shutil.copy(d / "breaking_point.csv", tmp_path / d.name)
    got = summary.main([str(tmp_path)])
    assert json.loads((tmp_path / "summary.json").read_text()) == json.loads(
        (src / "summary.json").read_text())
    assert got["median_of_seeds"] == json.loads((src / "summary.json").read_text())[
        "median_of_seeds"]
    assert "| shipped |" in capsys.readouterr().out
