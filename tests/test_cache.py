"""The run cache (jaxguard/studies/cache.py): identity, stages, units, resume."""

from __future__ import annotations

import json

import numpy as np
import pytest

from jaxguard import executors, files
from jaxguard.studies import cache as cache_lib
from jaxguard.studies.cache import CacheMismatch, RunCache

IDENT = {"episodes": 8, "seed": 0, "eps": [0.0, 0.1]}


def _recs(k: int = 0) -> list[dict]:
    rng = np.random.default_rng(k)
    return [{"crashed": rng.random(5) < 0.5, "length": rng.integers(1, 41, 5)},
            {"obs_seq": rng.normal(size=(2, 3, 5, 4)).astype(np.float32)}]


def _tree(folder):
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in folder.rglob("*")
            if p.is_file()}


def test_opening_writes_nothing_and_the_first_stage_claims_the_folder(tmp_path):
    c = RunCache(tmp_path / "out" / "cache", IDENT)
    assert not c.resumed and not (tmp_path / "out").exists()
    c.save("fit", _recs())
    assert json.loads((tmp_path / "out" / "cache" / "identity.json").read_text()) == IDENT
    again = RunCache(tmp_path / "out" / "cache", IDENT)
    assert again.resumed and again.has("fit")


def test_another_identity_is_refused_naming_the_fields_and_nothing_is_touched(tmp_path):
    folder = tmp_path / "cache"
    RunCache(folder, IDENT, what="toy study").save("fit", _recs())
    before = _tree(folder)
    with pytest.raises(CacheMismatch) as e:
        RunCache(folder, {**IDENT, "seed": 1, "rows": 3}, what="toy study")
    assert isinstance(e.value, ValueError)  # what cli_errors turns into exit 2
    assert e.value.diff == {"seed": (0, 1), "rows": (None, 3)}
    msg = str(e.value)
    assert "toy study with another configuration" in msg and "'seed': (0, 1)" in msg
    assert "'rows': (None, 3)" in msg and "eps" not in msg and "another --out" in msg
    assert _tree(folder) == before


def test_stages_without_an_identity_file_are_refused_not_misread(tmp_path):
    folder = tmp_path / "cache"
    files.save_records(folder / "fit.npz", _recs())  # an older layout: no identity file
    before = _tree(folder)
    with pytest.raises(CacheMismatch, match="no identity file"):
        RunCache(folder, IDENT)
    assert _tree(folder) == before
    # an identity file elsewhere (the sweep's OUT/config.json) is read from there
    c = RunCache(tmp_path / "o" / "cache", IDENT, identity_file=tmp_path / "o" / "config.json")
    c.save_json("x", {"a": 1})
    assert json.loads((tmp_path / "o" / "config.json").read_text()) == IDENT
    assert RunCache(tmp_path / "o" / "cache", IDENT,
                    identity_file=tmp_path / "o" / "config.json").resumed


def test_a_stage_saved_is_read_back_equal(tmp_path):
    c = RunCache(tmp_path, IDENT)
    recs = _recs(3)
    c.save("group_none", recs, {"made_by": json.dumps({"wall_s": 1.5})})
    got, extra = RunCache(tmp_path, IDENT).load("group_none")
    assert len(got) == len(recs)
    for a, b in zip(got, recs, strict=True):
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
            assert a[k].dtype == np.asarray(b[k]).dtype, k
    assert json.loads(str(extra["made_by"])) == {"wall_s": 1.5}
    arrays = {"wall_s": 2.5, "crashed": np.array([True, False]), "x": np.arange(3.0)}
    c.save_arrays("flat", arrays)
    back = c.load_arrays("flat")
    assert list(back) == list(arrays)
    for k, v in arrays.items():
        np.testing.assert_array_equal(back[k], v, err_msg=k)
    obj = {"curves": [{"eps": 0.1, "success": 1 / 3, "lam": None}], "wins": [1, 2]}
    assert c.json("detector_KNN", lambda: obj) == obj
    assert c.json("detector_KNN", lambda: pytest.fail("made again")) == obj


def test_get_or_make_makes_once(tmp_path):
    c = RunCache(tmp_path, None)  # no identity file: the stage names carry the identity
    calls = []

    def make():
        calls.append(1)
        return _recs(1)

    a = c.records("run", make)
    b = RunCache(tmp_path, None).records("run", make)
    assert len(calls) == 1 and not (tmp_path / "identity.json").exists()
    np.testing.assert_array_equal(a[1]["obs_seq"], b[1]["obs_seq"])


def test_timed_records_keep_the_making_runs_time(tmp_path):
    """A stage made once: announced and timed then; read back by a later run with the time
    the first one took, not announced again; a stage saved without a time reads as None."""
    said, t1, t2 = [], {}, {}
    a = RunCache(tmp_path, IDENT).timed_records("run", lambda: _recs(1), t1,
                                                lambda: said.append("run"))
    b = RunCache(tmp_path, IDENT).timed_records("run", lambda: pytest.fail("made again"), t2,
                                                lambda: said.append("again"))
    assert said == ["run"] and t1["run"] is not None and t2 == t1
    np.testing.assert_array_equal(a[1]["obs_seq"], b[1]["obs_seq"])
    RunCache(tmp_path, IDENT).save("old", _recs(1))
    RunCache(tmp_path, IDENT).timed_records("old", lambda: pytest.fail("made"), t2)
    assert t2["old"] is None


def test_units_come_back_in_unit_order_and_go_with_the_stage(tmp_path):
    c = RunCache(tmp_path, IDENT)
    for u in (10, 2, 0, 1):  # lexically 10 < 2: the order must be numeric
        c.save_unit("group_speed", u, [{"slot": np.array([u])}], {"made_by": f'{{"u": {u}}}'})
    (tmp_path / "group_speed.units" / f".3.npz.tmp{123}").write_bytes(b"PK\x03half")
    units = RunCache(tmp_path, IDENT).units("group_speed")
    assert list(units) == [0, 1, 2, 10]
    assert [int(r[0]["slot"][0]) for r, _ in units.values()] == [0, 1, 2, 10]
    c.save("group_speed", [{"slot": np.arange(4)}])
    assert not (tmp_path / "group_speed.units").exists() and c.units("group_speed") == {}


def test_units_merge_in_place_order(tmp_path):
    """Units saved in any order come back keyed by their place in the call, and merged there
    (:func:`jaxguard.executors.merge`): what a resumed blocked stage hands the executor."""
    from jaxguard.attacked_rollouts import Condition

    call = executors.Call([Condition("none", 0.0), Condition("speed", 1.0)], 4,
                          {"block": 1, "slots": 3})
    units = executors.split(call)
    assert len(units) == 6  # 2 conditions x 3 blocks of one slot
    c = RunCache(tmp_path, IDENT)
    for u in (5, 0, 3, 1, 4, 2):
        c.save_unit("s", u, [{"x": np.array([10 * u, 10 * u + 1])}], {"made_by": "{}"})
    got = RunCache(tmp_path, IDENT).units("s")
    merged = executors.merge(units, [got[u][0] for u in range(len(units))])
    assert [m["x"].tolist() for m in merged] == [[0, 1, 10, 11, 20, 21], [30, 31, 40, 41, 50, 51]]


def test_a_half_written_stage_is_never_read_as_finished(tmp_path, monkeypatch):
    c = RunCache(tmp_path, IDENT)
    c.save("fit", _recs())

    def killed(src, dst):
        raise KeyboardInterrupt("killed while renaming")

    monkeypatch.setattr(files.os, "replace", killed)
    with pytest.raises(KeyboardInterrupt):
        c.save("calibration", _recs(2))
    with pytest.raises(KeyboardInterrupt):
        c.save_unit("group_none", 0, _recs(2))
    monkeypatch.undo()
    # a temporary file a kill left mid-write (atomic_write's name) is no stage either
    (tmp_path / f".evaluation.npz.tmp{999}").write_bytes(b"PK\x03\x04half")
    again = RunCache(tmp_path, IDENT)
    assert again.has("fit")
    assert not again.has("calibration") and not again.has("evaluation")
    assert again.units("group_none") == {}
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        f".evaluation.npz.tmp{999}", "fit.npz", "group_none.units", "identity.json"]


def test_run_stages_reads_finished_stages_and_units_and_saves_the_rest(tmp_path):
    """The executor is asked only for what the cache lacks; units of an unfinished stage are
    its ``cached``; each stage is saved with its line as it arrives."""

    class Fake:
        def __init__(self):
            self.calls = []

        def map(self, policy, calls, on_done=None, progress=False, on_start=None,
                on_unit=None, cached=None):
            self.calls.append((list(calls), dict(cached or {})))
            for i, call in enumerate(calls):
                recs = [{"n": np.array([call.episodes])}]
                on_done(i, recs, {"tasks": [{"worker": "w"}], "wall_s": 0.5})

    c = RunCache(tmp_path, IDENT)
    c.save("a", [{"n": np.array([1])}], {"made_by": json.dumps({"tasks": [{"worker": "old"}]})})
    c.save_unit("b", 0, [{"n": np.array([7])}], {"made_by": json.dumps({"worker": "older"})})
    ex = Fake()
    todo = [(k, executors.Call([], n, {})) for k, n in (("a", 1), ("b", 2), ("c", 3))]
    got, carried = cache_lib.run_stages(c, ex, None, todo)
    (calls, cached), = ex.calls
    assert [call.episodes for call in calls] == [2, 3]
    assert list(cached) == [(0, 0)] and int(cached[(0, 0)][0][0]["n"][0]) == 7
    assert [int(got[k][0]["n"][0]) for k in "abc"] == [1, 2, 3] and list(got) == ["a", "b", "c"]
    assert carried == [{"worker": "old"}, {"worker": "older"}]
    assert c.has("b") and c.has("c") and c.units("b") == {}
    ex2 = Fake()
    again, _ = cache_lib.run_stages(RunCache(tmp_path, IDENT), ex2, None, todo)
    assert ex2.calls == [] and [int(again[k][0]["n"][0]) for k in "abc"] == [1, 2, 3]
