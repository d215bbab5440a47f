"""Fixed-shape chunking (jaxguard.attacks.Chunked) and the batching study
(jaxguard/studies/batching.py, experiments/batching.py): a chunked row is the same bits alone
and inside a larger batch, chunked PGD is still Foolbox's, the study reports every contender
or refuses to start, and bad input is refused by name."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import clean_driving_states, cli_fails
from test_attacks import foolbox_pgd

import jaxguard
from experiments import batching as batching_cli
from jaxguard import attacked_rollouts, attacks, files
from jaxguard.policy import Policy, init_params
from jaxguard.studies import batching


@pytest.fixture(scope="module")
def policy():
    return jaxguard.load_policy()


@pytest.fixture(scope="module")
def rows(policy):
    """704 distinct driving states (a sweep group's 11 budgets × 64 slots), a wrong target,
    ε 0.05 and a key each."""
    obs = clean_driving_states(policy, 64, 7, 11)
    clean = np.asarray(policy.act(jnp.asarray(obs)))
    target = ((clean + np.random.default_rng(0).integers(1, 5, len(obs))) % 5).astype(np.int32)
    return obs, target, np.full(len(obs), 0.05, np.float32), batching.row_keys(0, len(obs))


def _attack(policy, attack, rows, a, b):
    obs, target, eps, keys = rows
    return np.asarray(attacked_rollouts.attack_rows(policy, attack, obs[a:b], target[a:b], eps[a:b],
                                                    keys[a:b]))


@pytest.mark.slow
@pytest.mark.parametrize("chunk", [64, 352])
def test_a_chunked_row_is_the_same_bits_alone_and_inside_a_batch(policy, rows, chunk):
    """Rows 0–63 alone and inside 704 rows, and rows 64–199 alone (at other positions of their
    chunk): bit for bit, the paper's attacker with its random start; and the chunked result
    is the attack's, to round-off."""
    attack = attacks.chunked(attacks.pgd_attack(attacks.PGDConfig()), chunk)
    assert attacks.chunked(attacks.pgd_attack(attacks.PGDConfig()), chunk) is attack  # memoised
    full = _attack(policy, attack, rows, 0, 704)
    np.testing.assert_array_equal(_attack(policy, attack, rows, 0, 64), full[:64])
    np.testing.assert_array_equal(_attack(policy, attack, rows, 64, 200), full[64:200])
    plain = _attack(policy, attacks.pgd_attack(attacks.PGDConfig()), rows, 0, 704)
    d = np.linalg.norm((plain - full).reshape(704, -1), axis=1)
    assert np.median(d) < 1e-5
    assert np.all(np.linalg.norm((full - rows[0]).reshape(704, -1), axis=1) <= 0.05 + 1e-6)


@pytest.mark.slow
def test_chunked_pgd_is_foolboxs():
    """On a well-conditioned (untrained) actor, 20 steps from x itself in chunks of 8 of 20
    rows: Foolbox 3's L2PGD iterates to 2e-6, as the unchunked PGD's."""
    fresh = Policy(jax.jit(init_params)(jax.random.PRNGKey(3)), {"hidden": 256})
    rng = np.random.default_rng(1)
    obs = jnp.asarray(rng.uniform(-1, 1, (20, 5, 4)).astype(np.float32))
    target = jnp.asarray(rng.integers(0, 5, 20).astype(np.int32))
    attack = attacks.chunked(attacks.pgd_attack(attacks.PGDConfig(random_start=False)), 8)
    ours = attacked_rollouts.attack_rows(fresh, attack, obs, target, np.full(20, 1.0, np.float32),
                                         batching.row_keys(0, 20))
    ref, _ = foolbox_pgd(fresh, obs, target, [1.0], rel=False, random_start=False)
    np.testing.assert_allclose(np.asarray(ours), ref[0], atol=2e-6)


@pytest.mark.parametrize("chunk", [0, -3, True, 2.5, "64"])
def test_bad_chunk_sizes_are_refused(chunk):
    with pytest.raises(ValueError, match="chunk must be an integer >= 1"):
        attacks.chunked(attacks.pgd_attack(attacks.PGDConfig()), chunk)


TINY = ["--rows", "1,16", "--steps", "3", "--repeats", "1", "--axis-rows", "16",
        "--axis-counts", "1,2", "--shape-rows", "8,16", "--chunks", "8", "--chunk-rows", "64",
        "--contender-rows", "16", "--closed-episodes", "4", "--closed-eps", "0.02"]


@pytest.mark.slow
def test_the_study_reports_every_contender(tmp_path):
    """A tiny run of the whole study: every part in results.json, every contender at every
    size with its time and its success agreement with jaxguard (the same attack from x: they
    agree on most rows), the report and the figure."""
    out = tmp_path / "b"
    assert batching_cli.main(TINY + ["--out", str(out)]) == 0
    res = files.load_results(out / "results.json")
    assert [r["rows"] for r in res["throughput"]] == [1, 16]
    assert all(r["obs_steps_per_s"] > 0 and 0 < r["roofline_share"] < 1
               for r in res["throughput"])
    assert res["dispatch_knee_rows"] in (1, 16)
    assert [r["k"] for r in res["axes"]] == [1, 2]
    assert {(p["rows"], p["inside"]) for p in res["shapes"]["pairs"]} == {(8, 16)}
    ch = {r["chunk"]: r for r in res["chunking"]}
    assert set(ch) == {None, 8} and ch[8]["same_bits_alone"] == [True, True]
    assert [(r["chunk"], r["eps"]) for r in res["closed_loop"]] == [(None, 0.02), (352, 0.02)]
    chunked = res["closed_loop"][1]
    assert chunked["end_differently"] == 0 and "crashed" not in chunked["fields_differ"]
    got = {r["contender"] for r in res["contenders"]}
    assert got == {"jaxguard", *batching.CONTENDERS}
    for r in res["contenders"]:
        assert r["median_s"] > 0 and r["success_agreement"] >= 0.75, r
    assert (out / "batching.png").stat().st_size > 0
    report = (out / "REPORT.md").read_text()
    assert "## The peers, on the same rows" in report and "torchattacks" in report


def test_a_missing_contender_fails_before_work(tmp_path, capsys, monkeypatch):
    """A contender whose package is not installed: exit 2 naming it and what to install, and
    nothing written."""
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "art" else real(name, *a))
    out = tmp_path / "b"
    cli_fails(batching_cli.main, TINY + ["--out", str(out)], capsys, "--contenders",
              "art", "adversarial-robustness-toolbox")
    assert not out.exists()


@pytest.mark.parametrize("argv, message", [
    (["--rows", "0,10"], "--rows must be integers >= 1"),
    (["--chunks", "8,-1"], "--chunks must be integers >= 1"),
    (["--contenders", "art,cleverhans"], "--contenders must be distinct names"),
    (["--eps", "0"], "--eps must be finite and > 0"),
    (["--steps", "0"], "--steps must be >= 1"),
    (["--closed-eps", "0.03"], "--closed-eps must be budgets of the sweep's grid"),
])
def test_bad_input_is_refused_before_work(tmp_path, capsys, argv, message):
    out = tmp_path / "b"
    cli_fails(batching_cli.main, argv + ["--out", str(out)], capsys, message)
    assert not out.exists()
