import pytest
from helpers import cli_fails

from experiments import adaptive, evaluate, parity, train

_fails = cli_fails


def test_evaluate_bad_input(capsys, tmp_path):
    _fails(evaluate.main, ["--backend", "carla"], capsys, "invalid choice: 'carla'")
    _fails(evaluate.main, ["--episodes", "0"], capsys, "--episodes must be >= 1, got 0")
    _fails(evaluate.main, ["--policy", str(tmp_path / "x.msgpack")], capsys, "not found")
    _fails(evaluate.main, ["--policy", "fastest"], capsys, "fastest")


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
