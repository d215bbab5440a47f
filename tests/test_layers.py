"""The package's public face and its layers: data flows one way, and no layer imports one above it.

The layers (docs/architecture.md), bottom to top. A module may import modules of its own layer
or below, never above: a detector never reaches for the guard, a rollout never for a study. Every
``import jaxguard.X`` / ``from jaxguard import X`` counts, the lazy ones inside functions too.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

import jaxguard

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "jaxguard"

LAYERS = {
    0: ("files", "progress", "cli", "metrics", "envs", "detectors", "policy", "seeds",
        "calibration", "sb3", "torch_agent", "noise", "dynamics", "threats"),
    1: ("attacks", "episodes", "shield"),
    2: ("adaptive", "guard", "rollouts", "campaign", "consistency", "executors", "ppo",
        "sappo", "history", "smoothing", "wrappers", "shield_attacks"),
    3: ("tables", "figures", "reports"),
    4: ("studies",),
}
LAYER_OF = {m: layer for layer, mods in LAYERS.items() for m in mods}


def module_name(path: Path) -> str:
    """``jaxguard/studies/sweep.py`` -> ``studies``: the top-level concept a file belongs to."""
    rel = path.relative_to(PKG).with_suffix("")
    return rel.parts[0]


def imported_concepts(path: Path) -> set[str]:
    """The top-level jaxguard modules a file imports, anywhere in it."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            for a in node.names:
                parts = a.name.split(".")
                if parts[0] == "jaxguard" and len(parts) > 1:
                    found.add(parts[1])
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            parts = node.module.split(".")
            if parts[0] != "jaxguard":
                continue
            if len(parts) > 1:
                found.add(parts[1])
            else:
                found.update(a.name for a in node.names if a.name in LAYER_OF)
    return found


SOURCES = sorted(p for p in PKG.rglob("*.py") if p.name != "__init__.py" or p.parent != PKG)


def test_every_module_has_a_layer():
    names = {module_name(p) for p in SOURCES}
    assert names <= set(LAYER_OF), f"modules without a layer: {sorted(names - set(LAYER_OF))}"
    assert set(jaxguard.MODULES) == set(LAYER_OF)


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(PKG)))
def test_no_layer_imports_one_above_it(path):
    here = LAYER_OF[module_name(path)]
    above = {m: LAYER_OF[m] for m in imported_concepts(path) if LAYER_OF.get(m, -1) > here}
    assert not above, f"{path.relative_to(ROOT)} (layer {here}) imports {above}"


def test_the_checker_sees_lazy_imports(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("def g():\n    from jaxguard import studies, envs\n    import jaxguard.figures\n")
    assert imported_concepts(f) == {"studies", "envs", "figures"}


def test_public_face():
    """``import jaxguard`` exposes every concept module (lazily) and the SPEC'd names."""
    for name in jaxguard.MODULES:
        assert getattr(jaxguard, name).__name__ == f"jaxguard.{name}"
    assert callable(jaxguard.load_policy) and jaxguard.Policy.__name__ == "Policy"
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        jaxguard.nope  # noqa: B018


def test_default_path_imports_no_optional_extra():
    """The package and the front doors never import torch, Ray or SB3 on the default path, and
    ``import jaxguard`` alone does not even import JAX (simulator workers stay light)."""
    code = (
        "import sys, jaxguard\n"
        "assert 'jax' not in sys.modules, 'import jaxguard imported jax'\n"
        "import importlib\n"
        f"for m in {list(jaxguard.MODULES)!r}: getattr(jaxguard, m)\n"
        "import pkgutil, jaxguard.studies as s\n"
        "for i in pkgutil.iter_modules(s.__path__): importlib.import_module('jaxguard.studies.' + i.name)\n"
        "for m in ('sweep', 'adaptive', 'parity', 'evaluate', 'train'):\n"
        "    importlib.import_module('experiments.' + m)\n"
        "bad = [m for m in ('torch', 'ray', 'stable_baselines3', 'foolbox', 'pyod') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)


# test_layers.py and test_docs.py name the forbidden strings in order to check for them
CODE = sorted(p for p in [*PKG.rglob("*.py"), *(ROOT / "experiments").glob("*.py"),
                          *(ROOT / "tests").glob("*.py")]
              if p.name not in ("test_layers.py", "test_docs.py"))


@pytest.mark.parametrize("path", CODE, ids=lambda p: str(p.relative_to(ROOT)))
def test_code_stands_on_its_own(path):
    """Code cites the paper and docs/, never files outside the repository."""
    text = path.read_text(encoding="utf-8")
    for needle in ("SPEC §", "SPEC.md", "../shared", "reference/"):
        assert needle not in text, f"{path.relative_to(ROOT)} cites {needle!r}"


def test_simulator_side_imports_no_jax():
    """highway-env worker processes re-import the ``-m`` main module (spawn): the commands that
    only step envs, and the rollouts and envs modules, must not pull in JAX, flax or sklearn
    (the parity study needs scipy's KS test, nothing more)."""
    code = (
        "import sys\n"
        "import jaxguard.envs, jaxguard.rollouts, jaxguard.episodes, experiments.evaluate\n"
        "assert 'scipy' not in sys.modules\n"
        "import experiments.parity\n"
        "bad = [m for m in ('jax', 'flax', 'sklearn') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)
