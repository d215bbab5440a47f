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
from helpers import OUTSIDE

import jaxguard

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "jaxguard"

LAYERS = {
    0: ("files", "progress", "cli", "metrics", "envs", "detectors", "policy", "seeds",
        "calibration", "sb3", "torch_agent", "noise", "dynamics", "threats"),
    1: ("pgd", "combinators", "attacks", "episodes", "shield"),
    2: ("adaptive", "guard", "rollouts", "attacked_rollouts", "consistency_guard", "executors",
        "ppo", "sappo", "history_aware", "smoothing", "wrappers", "shield_attacks", "untargeted",
        "timed", "adversary", "attackers"),
    3: ("tables", "figures", "reports"),
    4: ("studies",),
}
LAYER_OF = {m: layer for layer, mods in LAYERS.items() for m in mods}
LAYER_OF.update({old: LAYER_OF[new] for old, new in jaxguard.RENAMED.items()})  # the old paths


def module_name(path: Path) -> str:
    """``jaxguard/studies/sweep.py`` -> ``studies``: the top-level concept a file belongs to."""
    rel = path.relative_to(PKG).with_suffix("")
    return rel.parts[0]


def _absolute(path: Path, module: str | None, level: int) -> list[str]:
    """The dotted parts of the module ``from <.. level dots><module> import`` names in the
    file ``path`` (a relative import resolved against the file's package)."""
    if level == 0:
        return (module or "").split(".")
    package = ["jaxguard", *path.relative_to(PKG).parent.parts]
    base = package[:len(package) - (level - 1)]
    return [*base, *(module.split(".") if module else [])]


def imported_concepts(path: Path, source: str | None = None) -> set[str]:
    """The top-level jaxguard modules a file imports, anywhere in it: ``import``, ``from``
    (relative ones too) and ``importlib.import_module`` / ``__import__`` of a literal name."""
    found = set()
    text = path.read_text(encoding="utf-8") if source is None else source
    for node in ast.walk(ast.parse(text)):
        names = []
        if isinstance(node, ast.Import):
            names = [(a.name.split("."), ()) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            names = [(_absolute(path, node.module, node.level), [a.name for a in node.names])]
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
            func = node.func
            called = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
            if called in ("import_module", "__import__") and isinstance(node.args[0].value, str):
                names = [(node.args[0].value.split("."), ())]
        for parts, imported in names:
            if parts[0] != "jaxguard":
                continue
            if len(parts) > 1:
                found.add(parts[1])
            else:
                found.update(a for a in imported if a in LAYER_OF)
    return found


SOURCES = sorted(p for p in PKG.rglob("*.py") if p.name != "__init__.py" or p.parent != PKG)


def test_every_module_has_a_layer():
    names = {module_name(p) for p in SOURCES}
    assert names <= set(LAYER_OF), f"modules without a layer: {sorted(names - set(LAYER_OF))}"
    assert set(jaxguard.MODULES) | set(jaxguard.RENAMED) == set(LAYER_OF)


@pytest.mark.parametrize("old", sorted(jaxguard.RENAMED))
def test_an_old_module_path_is_the_renamed_module(old):
    """``jaxguard.campaign`` and the other old names import the renamed module itself (not a
    copy): its names, its state and a monkeypatch through either path are one."""
    import importlib

    new = importlib.import_module(f"jaxguard.{jaxguard.RENAMED[old]}")
    assert importlib.import_module(f"jaxguard.{old}") is new
    assert getattr(jaxguard, old) is new
    # ``from jaxguard.campaign import Condition``: a name taken from the old path is the new one's
    public = [n for n in dir(new) if not n.startswith("_") and callable(getattr(new, n))]
    via_old = __import__(f"jaxguard.{old}", fromlist=public)
    assert public and all(getattr(via_old, n) is getattr(new, n) for n in public)


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(PKG)))
def test_no_layer_imports_one_above_it(path):
    here = LAYER_OF[module_name(path)]
    above = {m: LAYER_OF[m] for m in imported_concepts(path) if LAYER_OF.get(m, -1) > here}
    assert not above, f"{path.relative_to(ROOT)} (layer {here}) imports {above}"


def test_the_checker_sees_lazy_imports(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("def g():\n    from jaxguard import studies, envs\n    import jaxguard.figures\n")
    assert imported_concepts(f) == {"studies", "envs", "figures"}


def test_the_checker_sees_relative_and_dynamic_imports():
    """A relative import resolves against the file's package; import_module and __import__ of a
    literal name count too."""
    src = ("from .. import shield\nfrom . import pipeline\nfrom ..reports import sweep\n"
           "import importlib\nimportlib.import_module('jaxguard.figures')\n"
           "__import__('jaxguard.tables')\n")
    assert imported_concepts(PKG / "studies" / "x.py", src) == {
        "shield", "studies", "reports", "figures", "tables"}
    assert imported_concepts(PKG / "x.py", "from . import envs\n") == {"envs"}


def test_public_face():
    """``import jaxguard`` exposes every concept module (lazily) and the SPEC'd names."""
    for name in jaxguard.MODULES:
        assert getattr(jaxguard, name).__name__ == f"jaxguard.{name}"
    assert callable(jaxguard.load_policy) and jaxguard.Policy.__name__ == "Policy"
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        jaxguard.nope  # noqa: B018


@pytest.mark.slow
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


# test_layers.py, test_docs.py and helpers.py name the forbidden strings to check for them
CODE = sorted(p for p in [*PKG.rglob("*.py"), *(ROOT / "experiments").rglob("*.py"),
                          *(ROOT / "tests").glob("*.py")]
              if p.name not in ("test_layers.py", "test_docs.py", "helpers.py"))


@pytest.mark.parametrize("path", CODE, ids=lambda p: str(p.relative_to(ROOT)))
def test_code_stands_on_its_own(path):
    """Code cites the paper and docs/, never files outside the repository."""
    text = path.read_text(encoding="utf-8")
    for needle in OUTSIDE:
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
