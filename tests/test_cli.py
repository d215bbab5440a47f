import dataclasses

import pytest
from helpers import cli_fails

from experiments import adaptive, defences, evaluate, parity, sweep, train
from jaxguard import cli
from jaxguard.studies.defences import DefencesConfig
from jaxguard.studies.security import SecurityConfig
from jaxguard.studies.sweep import SweepConfig

_fails = cli_fails


def test_evaluate_bad_input(capsys, tmp_path):
    _fails(evaluate.main, ["--backend", "carla"], capsys, "invalid choice: 'carla'")
    _fails(evaluate.main, ["--episodes", "0"], capsys, "--episodes must be >= 1, got 0")
    _fails(evaluate.main, ["--policy", str(tmp_path / "x.msgpack")], capsys, "not found")
    _fails(evaluate.main, ["--policy", "fastest"], capsys, "fastest")
    _fails(evaluate.main, ["--slots", "0"], capsys, "--slots must be >= 1, got 0")
    _fails(evaluate.main, ["--seed", "-1"], capsys, "--seed / --slots")
    _fails(evaluate.main, ["--workers", "0"], capsys, "--workers must be >= 1, got 0")


def test_evaluate_keeps_its_old_flag_and_the_configs_defaults():
    from jaxguard.studies.evaluate import EvaluateConfig

    p = evaluate.build_parser()
    assert p.parse_args(["--envs", "5"]).slots == 5  # --envs: the old name of --slots
    args = p.parse_args([])
    assert cli.dataclass_from_args(EvaluateConfig, args) == EvaluateConfig()
    # the same scenes as a sweep's clean condition, by default
    assert EvaluateConfig().episodes == SweepConfig().clean_episodes


@pytest.mark.parametrize("mod, cfg, field", [(sweep, SweepConfig, "episodes"),
                                             (defences, DefencesConfig, "episodes"),
                                             (adaptive, SecurityConfig, "rows")])
def test_quick_gives_way_to_every_flag_given(mod, cfg, field):
    """``--quick`` fills in the config's QUICK preset, except for the flags the command line
    gives, even when a given value is the default (``--quick --episodes 1000`` runs 1000)."""
    parser = mod.build_parser()
    flag = "--" + field.replace("_", "-")
    default = parser.get_default(field)
    argv = ["--quick", flag, str(default)]
    args = parser.parse_args(argv)
    cli.apply_quick(parser, args, cfg.QUICK, argv)
    assert getattr(args, field) == default != cfg.QUICK[field]
    for k, v in cfg.QUICK.items():
        if k != field:
            assert getattr(args, k) == v, k
    plain = parser.parse_args([flag, "7"])
    cli.apply_quick(parser, plain, cfg.QUICK, [flag, "7"])  # no --quick: untouched
    assert getattr(plain, field) == 7 and plain.eps == parser.get_default("eps")
    assert parser.get_default(field) == default  # the parser's defaults are restored
    assert set(cfg.QUICK) <= {f.name for f in dataclasses.fields(cfg)}  # every key a field


def test_train_bad_input(capsys, tmp_path):
    _fails(train.main, ["--gamma", "2", "--run-dir", str(tmp_path)], capsys,
           "gamma must lie in [0, 1], got 2.0")
    _fails(train.main, ["--minibatches", "3", "--run-dir", str(tmp_path)], capsys, "divisible")
    _fails(train.main, ["--backend", "x"], capsys, "invalid choice")
    assert not any(tmp_path.iterdir())  # nothing written before the error


# the adaptive and parity front doors' bad-input and toy-run tests: tests/test_security.py,
# tests/test_parity.py


@pytest.mark.parametrize("mod", [adaptive, evaluate, parity, train])
def test_help_documents_every_flag(mod):
    parser = mod.build_parser()
    for action in parser._actions:
        if action.option_strings and action.dest != "help":
            assert action.help and len(action.help) > 5, action.dest


def test_a_field_without_a_docstring_is_refused():
    """Every flag's help comes from its field's docstring, so a field without one is an error
    where the parser is built, not a flag whose help is its own name."""
    import argparse
    import dataclasses

    from jaxguard import cli

    @dataclasses.dataclass(frozen=True)
    class Cfg:
        documented: int = 1
        """a documented field"""
        bare: float = 2.0

    with pytest.raises(ValueError, match=r"Cfg.bare has no docstring"):
        cli.add_dataclass_args(argparse.ArgumentParser(), Cfg)
