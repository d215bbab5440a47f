"""Command lines from config dataclasses: one place for every default and every flag's help.

A study's config is a frozen dataclass whose fields carry a docstring each (CleanRL's ``Args``
style). :func:`add_dataclass_args` turns every field into a ``--flag`` (underscores become
dashes) with the field's default, type and docstring; tuples are comma-separated lists, bools
get ``--flag/--no-flag``, ``X | None`` fields accept ``none``. :func:`dataclass_from_args`
builds the config back from the parsed namespace, so a front door never copies a default.
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import dataclasses
import inspect
import itertools
import math
import textwrap
import types
import typing
from collections.abc import Iterator
from pathlib import Path


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Appends each flag's default unless its help already states it (the list flags do, in
    their comma form); keeps the description's paragraphs."""

    def _get_help_string(self, action):
        if "(default:" in (action.help or ""):
            return action.help
        return super()._get_help_string(action)


def field_docs(cls) -> dict[str, str]:
    """The docstring written under each field of a dataclass (CleanRL ``Args`` style)."""
    docs = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        body = tree.body[0].body
        fields = {f.name for f in dataclasses.fields(klass)}  # not a ClassVar such as QUICK
        for node, nxt in itertools.pairwise(body):
            if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                    and node.target.id in fields
                    and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                    and isinstance(nxt.value.value, str)):
                docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def _scalar(typ):
    """(parse function, metavar suffix) for a scalar annotation."""
    if typ is bool:
        return _parse_bool, "BOOL"
    if typ is int:
        return int, "INT"
    if typ is float:
        return _parse_float, "FLOAT"
    if typ is Path:
        return Path, "PATH"
    return str, "STR"


def _parse_bool(text: str) -> bool:
    t = text.strip().lower()
    if t in ("1", "true", "yes", "on"):
        return True
    if t in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"expected true or false, got {text!r}")


def _parse_float(text: str) -> float:
    v = float(text)
    if math.isnan(v):
        raise ValueError(f"expected a number, got {text!r}")
    return v


def _list_parser(item, name: str):
    def parse(text: str):
        items = [s.strip() for s in str(text).split(",") if s.strip()]
        try:
            return tuple(item(s) for s in items)
        except ValueError as e:
            raise argparse.ArgumentTypeError(f"--{name} {text!r}: {e}") from None
    parse.__name__ = f"comma-separated list for --{name}"
    return parse


def _optional_parser(inner, name: str):
    def parse(text: str):
        if str(text).strip().lower() == "none":
            return None
        try:
            return inner(text)
        except ValueError as e:
            raise argparse.ArgumentTypeError(f"--{name} {text!r}: {e}") from None
    parse.__name__ = f"value for --{name}"
    return parse


def _describe(typ) -> tuple[object, str, str]:
    """(item parser, metavar, kind) for a field annotation; kind is ``"bool"``, ``"list"``,
    ``"optional"`` (``X | None``), ``"optional-list"`` or ``"scalar"``."""
    args = typing.get_args(typ)
    if typing.get_origin(typ) in (typing.Union, types.UnionType) and type(None) in args:
        inner = next(a for a in args if a is not type(None))
        parse, meta, kind = _describe(inner)
        return parse, meta, "optional-list" if kind == "list" else "optional"
    if typing.get_origin(typ) is tuple:
        parse, meta = _scalar(args[0] if args else str)
        return parse, f"{meta},...", "list"
    parse, meta = _scalar(typ)
    return parse, meta, "bool" if typ is bool else "scalar"


def _show(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def add_dataclass_args(parser: argparse.ArgumentParser, cls, *, skip=(), **choices) -> None:
    """One ``--flag`` per dataclass field, with its default, type and docstring as help.

    ``skip``: fields not offered on the command line; ``choices``: allowed values per field."""
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip or not f.init:
            continue
        flag = "--" + f.name.replace("_", "-")
        if f.name not in docs:  # one place for every flag's help: the config itself
            raise ValueError(f"{cls.__name__}.{f.name} has no docstring: write one under the "
                             "field, it is the flag's help")
        help_ = docs[f.name]  # the formatter appends the default
        parse, meta, kind = _describe(hints[f.name])
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if kind == "bool" or (kind == "optional" and parse is _parse_bool):
            # ``bool | None``: --flag / --no-flag as for a bool, neither given: None (the
            # config resolves it)
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=default,
                                help=help_)
            continue
        if kind in ("list", "optional-list"):
            parse = _list_parser(parse, flag[2:])
            if default is not None:  # the default in its comma form, as one would type it
                help_ = f"{help_} (default: {','.join(_show(v) for v in default)})"
        if kind.startswith("optional"):
            parse = _optional_parser(parse, flag[2:])
        parser.add_argument(flag, type=parse, default=default, help=help_,
                            choices=choices.get(f.name),
                            metavar=None if f.name in choices else meta)


def parser_for(cls, prog: str, description: str | None = None, **choices
               ) -> argparse.ArgumentParser:
    """A front door's parser: one flag per field of the config ``cls``, described by
    ``description`` (default: the config's own docstring)."""
    p = argparse.ArgumentParser(prog=prog, formatter_class=HelpFormatter,
                                description=description or inspect.cleandoc(cls.__doc__ or ""))
    add_dataclass_args(p, cls, **choices)
    return p


def dataclass_from_args(cls, args: argparse.Namespace, **overrides):
    """Build ``cls`` from the parsed flags (fields not on the command line keep their default
    unless given in ``overrides``)."""
    kw = {f.name: getattr(args, f.name) for f in dataclasses.fields(cls)
          if f.init and hasattr(args, f.name)}
    kw.update(overrides)
    return cls(**kw)


def add_quick_flag(parser: argparse.ArgumentParser, quick: dict, what: str) -> None:
    """``--quick``: a small run whose flag values are ``quick`` (``{field: value}``); ``what``
    opens its help (e.g. "a small run in under a minute")."""
    parser.add_argument("--quick", action="store_true", help=f"{what}: " + ", ".join(
        f"--{k.replace('_', '-')} " + (",".join(_show(e) for e in v) if isinstance(v, tuple)
                                       else str(v))
        for k, v in quick.items()) + " (flags given explicitly win)")


class ConfigError(ValueError):
    """A bad config value. ``field`` names it and the message is ``field + rest`` (``rest``
    says the bad value and what is allowed), so that a command line can name the flag instead
    (:attr:`flag_message`: ``--{field} + rest``)."""

    def __init__(self, field: str, rest: str):
        self.field, self.rest = field, rest
        super().__init__(field + rest)

    @property
    def flag_message(self) -> str:
        """The message with the field spelled as its flag (``guard_fprs`` -> ``--guard-fprs``)."""
        return f"--{self.field.replace('_', '-')}{self.rest}"


@contextlib.contextmanager
def cli_errors(parser: argparse.ArgumentParser) -> Iterator[None]:
    """Inside the block a :class:`ConfigError` becomes argparse's error (exit 2) naming the
    flag; any other ValueError (a config's parsing) becomes one with its own message."""
    try:
        yield
    except ConfigError as e:
        parser.error(e.flag_message)
    except ValueError as e:
        parser.error(str(e))


# --------------------------------------------------------------------------- the front doors'
# one skeleton: parse, check, load, refuse before work (each step exits 2 naming what is wrong)


def config_from_argv(parser: argparse.ArgumentParser, cls, argv=None, quick=None,
                     **overrides):
    """``(cfg, args)``: ``argv`` parsed, ``--quick``'s values applied where given (flags given
    win, :func:`apply_quick`; ``quick`` a dict, or a function of the parsed flags giving one,
    e.g. a grid per threat model), and the config ``cls`` built from them; a bad field exits 2
    naming its flag (:func:`cli_errors`)."""
    args = parser.parse_args(argv)
    if quick is not None:
        apply_quick(parser, args, quick(args) if callable(quick) else quick, argv)
    with cli_errors(parser):
        return dataclass_from_args(cls, args, **overrides), args


def writable_or_exit(parser: argparse.ArgumentParser, out, flag: str = "--out") -> None:
    """Exit 2 naming ``flag`` unless ``out`` can be written (nothing is left behind)."""
    from jaxguard import files

    try:
        files.check_writable(out)
    except OSError as e:
        parser.error(f"{flag} {e}")


def policy_or_exit(parser: argparse.ArgumentParser, spec: str, flag: str = "--policy"):
    """``(policy, sha256)`` of the policy ``spec`` names (shipped, robust, a checkpoint,
    sb3:PATH.zip, torch:PATH.pt); exit 2 naming ``flag`` if it cannot be read."""
    from jaxguard.policy import load_policy, policy_sha256

    try:
        return load_policy(spec), policy_sha256(spec)
    except (FileNotFoundError, ValueError) as e:
        parser.error(f"{flag}: {e}")


@contextlib.contextmanager
def refused(parser: argparse.ArgumentParser, *errors: type[BaseException]) -> Iterator[None]:
    """Inside the block any of ``errors`` (raised before any work: another configuration's
    output folder, a policy trained on the evaluation seeds) exits 2 with its message."""
    try:
        yield
    except errors as e:
        parser.error(str(e))


def given_flags(parser: argparse.ArgumentParser, argv=None) -> set[str]:
    """The destinations that the command line ``argv`` (default ``sys.argv[1:]``) sets
    explicitly, whatever their values: ``--episodes 1000`` counts even when 1000 is the
    default. (argparse writes every default into the namespace first, so the parsed namespace
    alone cannot tell; the line is parsed once more with no defaults.)"""
    import sys

    argv = sys.argv[1:] if argv is None else list(argv)
    saved = [(a, a.default) for a in parser._actions]
    saved_defaults = dict(parser._defaults)
    try:
        for a, _ in saved:
            a.default = argparse.SUPPRESS
        parser._defaults.clear()
        given, _ = parser.parse_known_args(argv)
    finally:
        for a, d in saved:
            a.default = d
        parser._defaults.update(saved_defaults)
    return set(vars(given))


def apply_quick(parser: argparse.ArgumentParser, args: argparse.Namespace, quick: dict,
                argv=None) -> None:
    """With ``--quick``, each flag of ``quick`` that the command line ``argv`` (default
    ``sys.argv[1:]``) does not give takes the quick value: a flag given explicitly wins, even
    at its default value (``--quick --episodes 1000`` runs 1000 episodes)."""
    if args.quick:
        given = given_flags(parser, argv)
        for k, v in quick.items():
            if k not in given:
                setattr(args, k, v)


CACHE_ENV = "JAXGUARD_XLA_CACHE"
"""Where the front doors keep JAX's persistent compilation cache (default
``~/.cache/jaxguard/xla``; ``off`` turns it off). JAX's own ``JAX_COMPILATION_CACHE_DIR``, when
set, wins."""


def compilation_cache() -> str | None:
    """Turn on JAX's persistent compilation cache for this process and the processes it starts
    (Ray workers, simulator workers), unless ``JAX_COMPILATION_CACHE_DIR`` already names one or
    :data:`CACHE_ENV` is ``off``; returns the folder in use (None: off).

    A compiled program is stored under a hash of the program, the jaxlib version and the
    compiler flags, so a second run of the same command loads what the first compiled instead
    of compiling it again (``docs/reproducing.md``, 'Compilation cache'); it never changes a
    number, only the time to the first step. Called first thing by every front door."""
    import os

    where = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    if not where:
        where = os.environ.get(CACHE_ENV) or str(Path.home() / ".cache" / "jaxguard" / "xla")
        if where.strip().lower() in ("off", "none", "0", "false"):
            return None
        # an environment variable, read by JAX at import here and in every child process
        os.environ["JAX_COMPILATION_CACHE_DIR"] = where
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")
    import jax

    # JAX read the variables when it was imported: if that happened before, say so again
    jax.config.update("jax_compilation_cache_dir", where)
    jax.config.update("jax_persistent_cache_min_compile_time_secs",
                      float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))
    return where
