"""The named seed streams (jaxguard/seeds.py) and the overlap check of every evaluation command."""

import json
import shutil

import numpy as np
import pytest
from helpers import SMALL_CHUNK

from experiments import adaptive as adaptive_cli
from experiments import evaluate as evaluate_cli
from experiments import sweep as sweep_cli
from jaxguard import seeds
from jaxguard.policy import SHIPPED_POLICY
from jaxguard.seeds import SeedOverlap, SeedRange

OWN = tuple(seeds.STREAMS)


def test_streams_of_one_seed_are_disjoint_for_many_seeds():
    top = min(seeds.max_seed(s) for s in OWN)
    rng = np.random.default_rng(0)
    for s in [0, 1, 2, 9, 10, 11, top, *rng.integers(0, top, 50).tolist()]:
        spans = {k: seeds.stream_range(k, s, seeds.SPAN) for k in OWN}
        seeds.check_disjoint(spans)  # raises on an overlap
        for k, r in spans.items():
            assert r.first == seeds.STREAMS[k] + s * seeds.SPAN and len(r) == seeds.SPAN
            assert 0 <= r.first < r.last <= 2**31
        assert seeds.stream_range("evaluation", s) == SeedRange(spans["evaluation"].first,
                                                                spans["evaluation"].first + 64)


@pytest.mark.parametrize("stream, seed, n, match", [
    ("evaluation", -1, 64, r"seed must be an integer in \[0, 2136\].*got -1"),
    ("calibration", 2117, 64, r"in \[0, 2116\].*must stay below 2\*\*31\), got 2117"),
    ("evaluation", 1.5, 64, "got 1.5"),
    ("evaluation", 0, 0, "a stream gives 1 to 1000000 slots, got 0"),
    ("evaluation", 0, seeds.SPAN + 1, "got 1000001"),
    ("training", 0, 64, "unknown seed stream 'training'"),
])
def test_stream_range_refuses_what_leaves_its_span(stream, seed, n, match):
    with pytest.raises(ValueError, match=match):
        seeds.stream_range(stream, seed, n)


def test_ranges_merge_and_overlaps_are_named():
    assert seeds.merge([[5, 9], [0, 3], [3, 4], [8, 12], [20, 20]]) == [SeedRange(0, 4),
                                                                       SeedRange(5, 12)]
    assert seeds.from_seeds([7, 3, 4, 5, 9]) == [SeedRange(3, 6), SeedRange(7, 8),
                                                 SeedRange(9, 10)]
    assert seeds.to_json([SeedRange(4, 8), SeedRange(0, 4)]) == [[0, 8]]
    assert not SeedRange(0, 4).overlaps(SeedRange(4, 8)) and SeedRange(0, 5).overlaps(
        SeedRange(4, 8))
    with pytest.raises(SeedOverlap, match=r"b \[10, 20\) and c \[19, 30\) overlap"):
        seeds.check_disjoint({"a": SeedRange(0, 5), "b": [SeedRange(8, 9), SeedRange(10, 20)],
                              "c": SeedRange(19, 30)})
    with pytest.raises(ValueError, match="0 <= first <= last <= 2\\*\\*31"):
        SeedRange(5, 4)


def _config(train, select=None):
    c = {"train_seeds": train}
    if select is not None:
        c["select_seeds"] = select
    return c


def test_check_policy_refuses_warns_and_reports():
    ev = seeds.stream_range("evaluation", 0)
    used = {"detector_fit": seeds.stream_range("detector_fit", 0), "evaluation": ev}
    log = []
    meta = seeds.check_policy(_config([[0, 32]], [[2**30, 2**30 + 64]]), used, log=log.append)
    assert meta == {"policy_train": [[0, 32]], "policy_select": [[2**30, 2**30 + 64]],
                    "detector_fit": [20_000_000, 20_000_064],
                    "evaluation": [10_000_000, 10_000_064]}
    assert log == []
    trained_on_it = _config([[0, 32], [10_000_060, 10_000_100]])
    with pytest.raises(SeedOverlap) as e:
        seeds.check_policy(trained_on_it, used, log=log.append)
    msg = str(e.value)
    assert "evaluation seeds [10000000, 10000064)" in msg and "[10000060, 10000100)" in msg
    assert "policy_train" in msg and "--allow-seed-overlap" in msg
    # model selection counts as training
    with pytest.raises(SeedOverlap, match="policy_select seeds .* selected on"):
        seeds.check_policy(_config([[0, 32]], [[20_000_000, 20_000_001]]), used)
    meta = seeds.check_policy(trained_on_it, used, allow=True, log=log.append)
    assert len(log) == 1 and log[0].startswith("warning:") and "--allow-seed-overlap given" in log[0]
    assert meta["policy_train"] == [[0, 32], [10_000_060, 10_000_100]]
    # no record: a clear warning, and the run goes on
    log.clear()
    meta = seeds.check_policy({"ppo": {"seed": 0}}, used, log=log.append)
    assert len(log) == 1 and "training seeds are unknown" in log[0] and "train_seeds" in log[0]
    assert set(meta) == {"detector_fit", "evaluation"}
    # a record that says it is incomplete warns too, and still refuses what it knows
    log.clear()
    partial = {**_config([[0, 32]]), "seeds_incomplete": "init_from 'x': no record"}
    seeds.check_policy(partial, used, log=log.append)
    assert "init_from 'x': no record" in log[0]
    with pytest.raises(SeedOverlap):
        seeds.check_policy({**partial, "train_seeds": [[10_000_000, 10_000_001]]}, used)
    # the run's own streams must be disjoint whatever the flag
    with pytest.raises(SeedOverlap, match="a .* and b .* overlap"):
        seeds.check_policy({}, {"a": ev, "b": ev}, allow=True, log=None)
    with pytest.raises(ValueError, match="'train_seeds' must be a list of"):
        seeds.policy_ranges({"train_seeds": [[3]]})


@pytest.mark.parametrize("path", [SHIPPED_POLICY.with_suffix(".json"),
                                  SHIPPED_POLICY.parents[2] / "tests" / "data" /
                                  "policy_g095.json"], ids=lambda p: p.stem)
def test_the_committed_policies_record_held_out_ranges(path):
    """Both committed policies trained with seed 0 on 32 envs, never resumed (slots 0..31), and
    picked among greedy evaluations on 64 slots from 2**30; the default streams are held out."""
    config = json.loads(path.read_text())
    trained, unknown = seeds.policy_ranges(config)
    assert unknown is None
    assert trained == {"policy_train": [SeedRange(0, 32)],
                       "policy_select": [SeedRange(2**30, 2**30 + 64)]}
    ppo = config["ppo"]
    assert (ppo["seed"], ppo["num_envs"], ppo["eval_episodes"]) == (0, 32, 512)
    used = {k: seeds.stream_range(k, 0) for k in OWN}
    meta = seeds.check_policy(config, used, log=None)  # raises on an overlap
    assert meta["evaluation"] == [10_000_000, 10_000_064]


# --------------------------------------------------------------------------- the front doors


@pytest.fixture()
def trained_on_evaluation(tmp_path):
    """The shipped weights with a checkpoint JSON that says they trained on the default
    evaluation stream's first slots."""
    path = tmp_path / "pol" / "p.msgpack"
    path.parent.mkdir()
    shutil.copyfile(SHIPPED_POLICY, path)
    config = json.loads(SHIPPED_POLICY.with_suffix(".json").read_text())
    config["train_seeds"] = [[0, 32], [10_000_000, 10_000_032]]
    path.with_suffix(".json").write_text(json.dumps(config))
    return path


FRONT_DOORS = {
    "evaluate": (evaluate_cli.main, ["--episodes", "4", "--slots", "2"], "json"),
    "sweep": (sweep_cli.main, ["--episodes", "2", "--clean-episodes", "4", "--eps", "0,1",
                               "--attacks", "brake", "--detectors", "none", "--guard-detectors",
                               "none", "--slots", "2", "--no-progress", *SMALL_CHUNK], "dir"),
    "adaptive": (adaptive_cli.main, ["--detectors", "KNN", "--eps", "0", "--attacks", "brake",
                                     "--rows", "2", "--clean-episodes", "16",
                                     "--train-samples", "8", "--steps", "1", "--restarts", "1",
                                     "--lams", "1", "--closed-loop-episodes", "0",
                                     "--convergence-eps", ""], "dir"),
}


@pytest.mark.slow
@pytest.mark.parametrize("door", FRONT_DOORS)
def test_overlap_is_refused_before_any_work(door, trained_on_evaluation, tmp_path, capsys):
    main, argv, kind = FRONT_DOORS[door]
    out = tmp_path / "out"  # not there yet: the refused run must not leave it behind
    dest = out / "summary.json" if kind == "json" else out
    argv = argv + ["--policy", str(trained_on_evaluation), "--out", str(dest)]
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "the evaluation seeds [10000000, " in err, err
    assert "overlap the policy's policy_train seeds [10000000, 10000032)" in err, err
    assert "--allow-seed-overlap" in err
    assert not out.exists()  # nothing written, not even the folder
    assert main(argv + ["--allow-seed-overlap"]) == 0
    assert "--allow-seed-overlap given" in capsys.readouterr().err
    results = dest if kind == "json" else dest / "results.json"
    got = json.loads(results.read_text())
    meta = got.get("meta", got)["seeds"]
    assert meta["policy_train"] == [[0, 32], [10_000_000, 10_000_032]]
    assert meta["evaluation"][0] == 10_000_000
    if door == "sweep":
        assert "**not held out** (overlap allowed)" in (dest / "REPORT.md").read_text()


@pytest.mark.parametrize("door", FRONT_DOORS)
def test_a_checkpoint_with_malformed_seeds_is_refused_by_name(door, trained_on_evaluation,
                                                              tmp_path, capsys):
    """A checkpoint JSON whose training range runs past 2**31 (no slot seed can be there) is a
    named error with exit 2 before any work, not a traceback."""
    main, argv, kind = FRONT_DOORS[door]
    config = json.loads(trained_on_evaluation.with_suffix(".json").read_text())
    config["train_seeds"] = [[0, 2**31 + 5]]
    trained_on_evaluation.with_suffix(".json").write_text(json.dumps(config))
    out = tmp_path / "out"
    dest = out / "summary.json" if kind == "json" else out
    with pytest.raises(SystemExit) as e:
        main(argv + ["--policy", str(trained_on_evaluation), "--out", str(dest)])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "'train_seeds' must be a list of [first, last) seed ranges" in err, err
    assert str(2**31 + 5) in err and not out.exists()
