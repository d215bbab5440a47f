"""Shared test helpers: real driving states, the closed-loop guard check, a command line
that must fail with exit 2, and what a figure plotted."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxguard import envs, guard, rollouts

SMALL_CHUNK = ["--chunk", "8"]
OUTSIDE = ("SPEC §", "SPEC.md", "../shared", "reference/")
"""What neither code nor docs may cite: files outside the repository (test_layers.py and
test_docs.py name them in order to check for them)."""
"""For the tests' small sweeps: their calls are a few rows a step, which the default chunk of 352
rows would pad to 352 rows each (the default's bits are the subject of
tests/test_sweep.py::test_a_cell_is_the_same_bits_alone_and_inside_the_default_grid; what these
tests check, resumes, executors, reports, does not hang on the chunk's size)."""


def clean_driving_states(policy, slots: int, seed: int, steps: int) -> np.ndarray:
    """The observations of ``slots`` envpool scenes over their first ``steps`` greedy steps,
    concatenated: ``(steps * slots, 5, 4)`` clean driving states."""
    with envs.make_vec_env("envpool", slots, seed) as env:
        obs = env.reset()
        seen = []
        for _ in range(steps):
            obs, *_ = env.step(np.asarray(policy.act(jnp.asarray(obs))))
            seen.append(obs)
    return np.concatenate(seen)


def closed_loop_matches_shortcut(policy, score_fn, rho: float, seeds, per_slot: int,
                                 unguarded: dict, first_alarm: np.ndarray):
    """Drive ``GuardedPolicy(policy, score_fn, rho)`` in a real closed loop (the failsafe ends
    the episode) on slots ``seeds``, ``per_slot`` episodes each, and assert that episode by
    episode it stops and crashes exactly as the shortcut derives from the unguarded records
    ``unguarded`` and their ``first_alarm``; a stop comes at the first alarm, any other episode
    is the unguarded one. Returns ``(closed, shortcut)`` for further checks."""
    shortcut = guard.guarded_outcomes(unguarded["crashed"], first_alarm)
    g = guard.GuardedPolicy(policy, score_fn, rho)
    with envs.VecEnv("envpool", len(seeds), seeds) as env:
        closed = rollouts.run_episodes(env, rollouts.greedy_policy(g), per_slot, failsafe=True)
    for key in ("seed", "episode"):
        np.testing.assert_array_equal(closed[key], unguarded[key], err_msg=key)
    np.testing.assert_array_equal(closed["stopped"], shortcut["stopped"])
    np.testing.assert_array_equal(closed["crashed"], shortcut["crashed"])
    np.testing.assert_array_equal(closed["length"],
                                  np.where(shortcut["stopped"], first_alarm, unguarded["length"]))
    return closed, shortcut


def cli_fails(main, argv, capsys, *needles) -> str:
    """``main(argv)`` exits 2 (argparse's error) and its stderr holds every one of ``needles``;
    returns that stderr."""
    import pytest

    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    for n in needles:
        assert n in err, err
    return err


def plotted(ax) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``{label: (x, y)}``: the data of every labelled line of a matplotlib ``Axes`` (the
    unlabelled ones, such as reference diagonals, left out); a label drawn twice fails."""
    lines = [ln for ln in ax.get_lines() if not ln.get_label().startswith("_")]
    labels = [ln.get_label() for ln in lines]
    assert len(set(labels)) == len(labels), f"a label drawn twice: {labels}"
    return {ln.get_label(): (np.asarray(ln.get_xdata(), float), np.asarray(ln.get_ydata(), float))
            for ln in lines}


def band(collection) -> set[tuple[float, float]]:
    """The (x, y) vertices of a ``fill_between`` band, rounded to 1e-9: its lower and upper
    edge points."""
    return {(round(float(x), 9), round(float(y), 9))
            for path in collection.get_paths() for x, y in path.vertices}


def record_figures(monkeypatch) -> dict:
    """Have ``jaxguard.figures.save`` also record each figure it writes: the returned dict
    fills with ``{file name: Figure}`` as the code under test draws (the files are still
    written)."""
    from pathlib import Path

    from jaxguard import figures

    got: dict = {}
    save = figures.save

    def recording(fig, path, **kwargs):
        got[Path(path).name] = fig
        return save(fig, path, **kwargs)

    monkeypatch.setattr(figures, "save", recording)
    return got
