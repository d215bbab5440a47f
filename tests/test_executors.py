"""Executors (jaxguard/executors.py): the sweep gives the same records and the same results.json
in this process and on a Ray cluster of 3 workers (every condition's slots in blocks), a worker
killed mid-run changes nothing, and a missing extra or an unreachable cluster is refused before any work."""

import json
import subprocess
import sys

import numpy as np
import pytest
from helpers import SMALL_CHUNK, cli_fails

from experiments import sweep as sweep_cli
from jaxguard import executors, files

SMALL = ["--episodes", "3", "--clean-episodes", "8", "--train-samples", "6", "--eps", "0,0.5,3",
         "--attacks", "speed,brake", "--slots", "3", "--detectors", "KNN",
         "--guard-detectors", "KNN", "--calibration-episodes", "20", "--no-progress", *SMALL_CHUNK]

# meta entries that say where and how fast the run went, not what it found
WHERE = ("wall_s", "stage_wall_s", "detector_fit_s", "executor", "throughput", "versions",
         "resumed")


def _results(out):
    res = files.load_results(out / "results.json")
    return {**res, "meta": {k: v for k, v in res["meta"].items() if k not in WHERE}}


def _records(out):
    got = {}
    for path in sorted((out / "cache").glob("*.npz")):
        recs, extra = files.load_records(path)
        got[path.name] = (recs, extra)
    return got


def _same_records(a, b):
    assert a.keys() == b.keys()
    for name in a:
        (ra, ea), (rb, eb) = a[name], b[name]
        assert len(ra) == len(rb) and ea.keys() == eb.keys(), name
        for x, y in zip(ra, rb):
            assert x.keys() == y.keys(), name
            for k in x:
                np.testing.assert_array_equal(x[k], y[k], err_msg=f"{name}: {k}")


# blocks of 2 of the 3 slots: each condition's slots {0, 1} and {2} are units of their own
BLOCK = ["--block", "2"]


@pytest.fixture(scope="module")
def local_block_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("local_block") / "sw"
    assert sweep_cli.main(SMALL + BLOCK + ["--out", str(out)]) == 0
    return out


def last_first(ray, monkeypatch) -> list[int]:
    """Make ``ray.wait`` adversarial: it waits until every pending task is done, then hands
    them back one at a time, the last submitted first (the opposite of the order a merge in
    submission order would need). Returns a list that counts, per call, the tasks that were
    pending, so that a test can check the reversal had something to reverse."""
    real, pending = ray.wait, []

    def wait(refs, num_returns=1, timeout=None):
        real(list(refs), num_returns=len(refs))
        pending.append(len(refs))
        return [refs[-1]], list(refs[:-1])

    monkeypatch.setattr(ray, "wait", wait)
    return pending


@pytest.mark.slow
def test_ray_gives_the_local_records(local_block_run, tmp_path, monkeypatch, ray_cluster):
    """Bit for bit: every stage's records and results.json (where and how fast aside), on a
    cluster of 3 workers with every condition's slots in blocks (``--block 2``, each block a
    task of its own), the tasks' results arriving in the reverse of the order they were sent,
    and one task's worker killed at its start (the FAULT_ONCE hook): Ray re-runs it, and the
    records are still those of the local run with the same blocks made in one batch, none lost
    or counted twice. (One run holds all three: each Ray run costs its workers' start and
    compilation; the unblocked Ray path is the security study's test.)"""
    marker = tmp_path / "killed-once"
    monkeypatch.setenv(executors.FAULT_ONCE, str(marker))
    pending = last_first(ray_cluster, monkeypatch)
    out = tmp_path / "sw"
    assert sweep_cli.main(SMALL + BLOCK + [
        "--out", str(out), "--executor", "ray", "--workers", "3"]) == 0
    assert marker.exists()  # a worker was killed, and its task re-run
    assert max(pending) > 1  # some results did come back out of order
    _same_records(_records(local_block_run), _records(out))
    assert _results(local_block_run) == _results(out)
    meta = files.load_results(out / "results.json")["meta"]
    assert meta["executor"]["name"] == "ray" and meta["executor"]["workers"] == 3
    assert meta["config"].get("block") == 2
    # per-worker throughput: every unit's episodes counted once, whoever ran it (the stages:
    # A, A2, B per group, and C, the breaking point; two units per condition)
    stages = {n: recs for n, (recs, _) in _records(out).items() if n != "scores.npz"}
    units = {n: sum(len(r["length"]) for r in recs) for n, recs in stages.items()}
    assert len(units) == 6 and units["calibration.npz"] == 20
    assert sum(w["episodes"] for w in meta["throughput"]) == sum(units.values())
    n_conditions = sum(len(recs) for recs in stages.values())
    assert sum(w["tasks"] for w in meta["throughput"]) == 2 * n_conditions


@pytest.mark.slow
def test_a_stages_finished_blocks_are_kept_and_reused(local_block_run, tmp_path, capsys):
    """A run killed in the middle of a stage cut into blocks leaves that stage's finished
    units in OUT/cache/<stage>.units/; the resumed run reads them instead of running them
    again (one is planted here, altered, to tell a read from a rerun), runs the rest, and the
    stage is the whole run's; the unit files go once the stage is saved."""
    import shutil

    out = tmp_path / "sw"
    (out / "cache").mkdir(parents=True)
    shutil.copy(local_block_run / "config.json", out / "config.json")
    whole = files.load_records(local_block_run / "cache" / "group_speed.npz")[0]
    first = {k: v[whole[0]["slot"] < 2] for k, v in whole[0].items()}  # unit 0: slots 0, 1
    planted = {**first, "crashed": ~first["crashed"]}
    line = {"worker": "earlier", "episodes": len(first["slot"]),
            "env_steps": int(first["length"].sum()), "wall_s": 1.0}
    files.save_records(out / "cache" / "group_speed.units" / "0.npz", [planted],
                       {"made_by": json.dumps(line)})
    assert sweep_cli.main(SMALL + BLOCK + ["--out", str(out)]) == 0
    assert "resuming 1 finished unit(s)" in capsys.readouterr().err
    got = files.load_records(out / "cache" / "group_speed.npz")[0]
    rows = got[0]["slot"] < 2
    np.testing.assert_array_equal(got[0]["crashed"][rows], ~whole[0]["crashed"][rows])
    for k in got[0]:
        if k != "crashed":
            np.testing.assert_array_equal(got[0][k], whole[0][k], err_msg=k)
    np.testing.assert_array_equal(got[0]["crashed"][~rows], whole[0]["crashed"][~rows])
    for k in got[1]:  # the stage's other condition: run afresh, unit by unit
        np.testing.assert_array_equal(got[1][k], whole[1][k], err_msg=k)
    assert not (out / "cache" / "group_speed.units").exists()
    meta = files.load_results(out / "results.json")["meta"]
    assert "earlier" in {w["worker"] for w in meta["throughput"]}


def test_blocks_alone_give_the_call_records():
    """A call run with ``block`` in one batch gives, row for row, what its condition × block
    units give run one by one and merged (:func:`executors.split`, :func:`executors.merge`):
    a block's floats do not depend on what runs beside it. The premise, checked too: the
    same call as one batch (no ``block``) computes other floats (PGD's ‖δ‖ differ in the
    last bits at 64 slots, and an episode's outcome with them). Without ``block`` a call is
    its own unit."""
    import jaxguard
    from jaxguard import attacked_rollouts
    from jaxguard.attacked_rollouts import Condition

    policy = jaxguard.load_policy()
    conds = [Condition("speed", 0.5), Condition("lane_change", 3.0)]
    call = executors.Call(conds, 64, {"seed": 10_000_000, "slots": 64, "block": 32})
    whole = attacked_rollouts.run_conditions(policy, call.conditions, call.episodes, **call.kwargs)
    units = executors.split(call)
    assert [(c, u.kwargs["slot_range"]) for c, u in units] == [
        (c, r) for c in range(2) for r in ((0, 32), (32, 64))]
    merged = executors.merge(units, [
        attacked_rollouts.run_conditions(policy, u.conditions, u.episodes, **u.kwargs)
        for _, u in units])
    for a, b in zip(whole, merged):
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    one_batch = attacked_rollouts.run_conditions(policy, conds, 64, seed=10_000_000, slots=64)
    assert not any(np.array_equal(a["mean_delta"], b["mean_delta"])
                   for a, b in zip(one_batch, whole))
    plain = executors.Call(conds, 3, {"seed": 10_000_000})
    assert executors.split(plain) == [(None, plain)]


def test_split_lays_out_blocks_by_condition():
    """Blocks of 2 of 5 slots; a condition with 2 episodes runs only its 2 slots."""
    from jaxguard.attacked_rollouts import Condition

    conds = [Condition("none", 0.0), Condition("speed", 0.5)]
    units = executors.split(executors.Call(conds, [7, 2], {"slots": 5, "block": 2}))
    assert [(c, u.episodes, u.kwargs["slot_range"]) for c, u in units] == [
        (0, 7, (0, 2)), (0, 7, (2, 4)), (0, 7, (4, 5)), (1, 2, (0, 2))]
    assert all(len(u.conditions) == 1 for _, u in units)


def _fails(argv, capsys, *needles):
    return cli_fails(sweep_cli.main, argv, capsys, *needles)


def test_bad_executor_input_fails_before_work(tmp_path, capsys):
    out = tmp_path / "o"
    _fails(SMALL + ["--out", str(out), "--executor", "dask"], capsys,
           "--executor must be one of local, ray, got 'dask'")
    _fails(SMALL + ["--out", str(out), "--ray-address", "auto"], capsys,
           "--ray-address needs --executor ray")
    _fails(SMALL + ["--out", str(out), "--executor", "ray", "--ray-address", "127.0.0.1:9"],
           capsys, "--ray-address '127.0.0.1:9': cannot reach the Ray cluster")
    _fails(SMALL + ["--out", str(out), "--executor", "ray", "--workers", "0"], capsys,
           "--workers must be >= 1, got 0")
    _fails(SMALL + ["--out", str(out), "--block", "0"], capsys, "--block must be >= 1, got 0")
    assert not out.exists()  # nothing written, not even the folder


# Ray made unimportable, as on a machine without the extra
NO_RAY = "import sys; sys.modules['ray'] = None; from experiments import sweep; "


@pytest.mark.slow
def test_without_the_extra(tmp_path):
    """``--executor ray`` fails at once with the install command; the default runs, and never
    imports Ray."""
    out = tmp_path / "o"
    argv = SMALL + ["--out", str(out)]
    code = NO_RAY + f"sweep.main({argv + ['--executor', 'ray']!r})"
    r = subprocess.run([sys.executable, "-c", code],
                       capture_output=True, text=True, timeout=120, check=False)
    assert r.returncode == 2, r.stderr
    assert 'needs Ray, an optional extra: pip install -e ".[ray]"' in r.stderr
    assert not (out / "config.json").exists()
    quick = ["--episodes", "2", "--clean-episodes", "2", "--eps", "0,1", "--attacks", "speed",
             "--slots", "2", "--detectors", "none", "--guard-detectors", "none",
             "--no-progress", "--out", str(out)]
    r = subprocess.run([sys.executable, "-c", NO_RAY + f"sweep.main({quick!r}); "
                        "assert sys.modules['ray'] is None"],
                       capture_output=True, text=True, timeout=300, check=False)
    assert r.returncode == 0, r.stderr
    assert files.load_results(out / "results.json")["meta"]["executor"]["name"] == "local"


def test_throughput_sums_per_worker():
    tasks = [{"worker": "b", "episodes": 3, "env_steps": 90, "wall_s": 1.5},
             {"worker": "a", "episodes": 2, "env_steps": 40, "wall_s": 2.0},
             {"worker": "b", "episodes": 1, "env_steps": 30, "wall_s": 0.5}]
    assert executors.throughput(tasks) == [
        {"worker": "a", "tasks": 1, "episodes": 2, "env_steps": 40, "busy_s": 2.0,
         "steps_per_s": 20.0},
        {"worker": "b", "tasks": 2, "episodes": 4, "env_steps": 120, "busy_s": 2.0,
         "steps_per_s": 60.0}]


def test_one_progress_count_over_all_workers(ray_cluster):
    """With a bar asked for, every episode that ends on any worker reaches the driver's one
    counter: after the run it has counted each recorded episode once."""
    import jaxguard
    from jaxguard.attacked_rollouts import Condition

    policy = jaxguard.load_policy()
    calls = [executors.Call([Condition("none", 0.0)], 5, {"seed": 10_000_000, "slots": 2}),
             executors.Call([Condition("speed", 0.5), Condition("brake", 3.0)], 3,
                            {"seed": 10_000_000, "slots": 2})]
    with executors.Ray(workers=2) as ex:
        recs = ex.map(policy, calls, progress=True)
    assert ex.counted == sum(len(r["length"]) for unit in recs for r in unit) == 5 + 2 * 3
