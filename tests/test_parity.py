"""The backend parity study (jaxguard/studies/parity.py) and its command line."""

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import cli_fails
from matplotlib.container import BarContainer

from experiments import parity as parity_cli
from jaxguard import figures
from jaxguard.reports import parity as parity_report
from jaxguard.studies import parity
from jaxguard.studies.parity import ParityConfig

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_small_parity_study(tmp_path):
    cfg = ParityConfig(policies=("slower", "idle"), episodes=128, highway_episodes=8, seed=0,
                       highway_envs=4)
    res = parity.run(cfg, progress=False)
    slower, idle = res["policies"]["slower"], res["policies"]["idle"]
    assert slower["episodes"] == {"fast": 128, "ref": 8}
    # Always SLOWER settles at 20 m/s on both backends; IDLE crashes almost always on both.
    assert abs(slower["mean_speed"]["diff"]) < 0.2
    assert slower["crash_rate"]["agree"]
    assert idle["crash_rate"]["fast"] > 0.8 and idle["crash_rate"]["ref"] > 0.6
    assert idle["crash_rate"]["agree"]
    feats = {(r["row"], r["feature"]): r for r in res["reset_obs"]}
    assert len(feats) == 20
    # The ego starts at 25 m/s on both (vx = 25 / 80) and x ≈ 150 m / 200 on both.
    assert feats[(0, "vx")]["fast_mean"] == feats[(0, "vx")]["ref_mean"] == 0.3125
    assert abs(feats[(0, "x")]["diff"]) < 0.02
    for r in range(1, 5):  # cars ahead in single file, ~20-27 m apart, on both backends
        assert abs(feats[(r, "x")]["diff"]) < 0.03
    parity_report.write_markdown(res, tmp_path / "PARITY.md")
    fig = figures.parity(res, tmp_path / "parity.png")
    assert "| slower | crash_rate |" in (tmp_path / "PARITY.md").read_text()
    assert (tmp_path / "parity.png").is_file()
    # the figure's bars are the study's numbers: per panel, each backend's value per policy
    for ax, key in zip(fig.axes, ("crash_rate", "mean_speed", "length"), strict=True):
        bars = {b.get_label(): [p.get_height() for p in b]
                for b in ax.containers if isinstance(b, BarContainer)}
        assert bars == {b: [res["policies"][n][key][tag] for n in ("slower", "idle")]
                        for b, tag in (("envpool", "fast"), ("highway-env", "ref"))}, key
    # written as the CLI writes it, and read back unchanged (no NaN, no numpy types)
    parity.write_report(res, tmp_path / "report")
    assert json.loads((tmp_path / "report" / "parity.json").read_text()) == res
    assert np.isfinite(slower["return"]["diff"])


def test_parity_runs_are_cached_and_reused(tmp_path, monkeypatch):
    cfg = ParityConfig(policies=("idle",), episodes=64, highway_episodes=2, seed=1,
                       highway_envs=2)
    a = parity.run(cfg, progress=False, cache_dir=tmp_path)
    files = sorted(p.name for p in tmp_path.iterdir())
    assert files == ["idle_envpool_n64_slots64_seed1.npz", "idle_highway-env_n2_slots2_seed1.npz"]
    # the second run must come from the cache: any new episode collection is an error
    def no_rollouts(*args, **kwargs):
        raise AssertionError("parity.run simulated again instead of reading its cache")

    monkeypatch.setattr(parity.rollouts, "collect", no_rollouts)
    b = parity.run(cfg, progress=False, cache_dir=tmp_path)
    assert a == b


def test_the_committed_cache_is_read_as_it_lies(tmp_path):
    """Two runs of the parity study's cache as it made them (tests/data/parity_cache, from
    experiments/results/parity/cache): each run's arrays as the run cache reads them are
    np.load's, bit for bit, and a run saved anew is laid out the same way (flat arrays,
    ``wall_s`` first)."""
    committed = ROOT / "tests" / "data" / "parity_cache"
    cache = parity.open_cache(committed)
    paths = sorted(committed.glob("*.npz"))
    assert paths and not (committed / "identity.json").exists()
    for path in paths[:2]:
        got = cache.load_arrays(path.stem)
        with np.load(path, allow_pickle=False) as z:
            assert list(got) == z.files and z.files[0] == "wall_s"
            for k in z.files:
                np.testing.assert_array_equal(got[k], z[k], err_msg=f"{path.name}/{k}")
                assert got[k].dtype == z[k].dtype
        parity.open_cache(tmp_path).save_arrays(path.stem, got)
        with np.load(tmp_path / path.name, allow_pickle=False) as a, \
                np.load(path, allow_pickle=False) as b:
            assert a.files == b.files
            for k in a.files:
                np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_compare_episodes_flags_a_real_difference():
    rng = np.random.default_rng(1)
    a = {"crashed": rng.random(1000) < 0.05, "mean_speed": rng.normal(20, 1, 1000),
         "length": rng.integers(30, 41, 1000), "return": rng.normal(25, 3, 1000)}
    b = dict(a, crashed=rng.random(1000) < 0.15, mean_speed=a["mean_speed"] + 0.5)
    c = parity.compare_episodes(a, b)
    assert not c["crash_rate"]["agree"] and not c["mean_speed"]["agree"]
    assert c["length"]["agree"] and c["return"]["agree"]


def test_highway_episode_counts():
    assert parity.parse_counts("7", ("idle", "agent")) == {"idle": 7, "agent": 7}
    assert parity.parse_counts("idle=5", ("idle", "agent")) == {"idle": 5, "agent": 1000}
    assert ParityConfig(policies=("idle",), highway_episodes=3).highway_counts == {"idle": 3}
    with pytest.raises(ValueError, match="counts must be >= 2"):
        parity.parse_counts("1", ("idle",))  # one episode has no interval (NaN in the JSON)


def _fails(argv, capsys, *needles):
    return cli_fails(parity_cli.main, argv, capsys, *needles)


def test_parity_bad_input(capsys, tmp_path):
    out = ["--out", str(tmp_path / "o")]
    _fails(["--policies", "slower,fast"] + out, capsys, "unknown ['fast']")
    _fails(["--highway-episodes", "0"] + out, capsys, "counts must be >= 2")
    _fails(["--highway-episodes", "fast=3"] + out, capsys, "not in --policies")
    _fails(["--episodes", "1"] + out, capsys, "--episodes must be >= 2, got 1")
    _fails(["--highway-envs", "0"] + out, capsys, "--highway-envs must be >= 1, got 0")
    _fails(["--policy", str(tmp_path / "x.msgpack")] + out, capsys, "not found")
    assert not (tmp_path / "o").exists()  # nothing written before the error


def test_parity_help_keeps_every_flag():
    flags = {s for a in parity_cli.build_parser()._actions for s in a.option_strings}
    assert flags >= {"--policies", "--policy", "--episodes", "--highway-episodes",
                     "--highway-envs", "--seed", "--out"}
