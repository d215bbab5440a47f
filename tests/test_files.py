"""jaxguard.files: writes are atomic (a failure leaves the old file and no debris), caches round-trip
without pickles, JSON refuses NaN."""

from __future__ import annotations

import json

import numpy as np
import pytest

from jaxguard import files


def test_atomic_write_replaces_and_leaves_no_temporary(tmp_path):
    p = tmp_path / "r.json"
    files.write_json(p, {"a": 1})
    files.write_json(p, {"a": 2})
    assert json.loads(p.read_text()) == {"a": 2}
    assert [q.name for q in tmp_path.iterdir()] == ["r.json"]


def test_a_failed_write_keeps_the_old_file(tmp_path):
    p = tmp_path / "r.json"
    files.write_json(p, {"a": 1})
    with pytest.raises(ValueError):
        files.write_json(p, {"a": float("nan")})  # refused before anything is written
    with pytest.raises(TypeError):
        files.atomic_write(p, 3)  # not str or bytes: fails inside the write
    assert json.loads(p.read_text()) == {"a": 1}
    assert [q.name for q in tmp_path.iterdir()] == ["r.json"]


def test_records_round_trip_without_pickles(tmp_path):
    recs = [{"crashed": np.array([True, False]), "z": np.arange(6, dtype=np.float32).reshape(2, 3)},
            {"crashed": np.array([False]), "z": np.ones((1, 3), np.float32)}]
    p = files.save_records(tmp_path / "c" / "g.npz", recs, extra={"wall_s": 1.5})
    back, extra = files.load_records(p)
    assert len(back) == 2 and float(extra["wall_s"]) == 1.5
    for a, b in zip(recs, back):
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
            assert a[k].dtype == b[k].dtype
    bad = tmp_path / "obj.npz"
    np.savez(bad, **{"0/x": np.array([{"a": 1}], dtype=object)})
    with pytest.raises(ValueError, match="pickle"):
        files.load_records(bad)


def test_csv_flattens_intervals_and_blanks_none():
    text = files.to_csv([{"attack": "brake", "rate": 0.5, "ci95": [0.25, 0.75], "x": None}],
                        ("attack", "rate", "ci95_lo", "ci95_hi", "x"))
    assert text == "attack,rate,ci95_lo,ci95_hi,x\nbrake,0.5,0.25,0.75,\n"


def test_sha256_and_writable(tmp_path):
    p = tmp_path / "b"
    p.write_bytes(b"abc")
    assert files.sha256(p) == "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
    # the probe leaves nothing behind: a run refused after it leaves no empty --out
    assert files.check_writable(tmp_path / "new" / "dir") == tmp_path / "new" / "dir"
    assert not (tmp_path / "new").exists()
    kept = tmp_path / "kept"
    kept.mkdir()
    (kept / "a").write_text("x")
    assert files.check_writable(kept) == kept and sorted(kept.iterdir()) == [kept / "a"]
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(OSError, match="not a writable folder"):
        files.check_writable(blocker / "sub")


def test_portable_paths_name_no_machine_folder(tmp_path, monkeypatch):
    """What results record: a path inside the repository relative to it, one inside the
    working directory relative to that, any other its file name alone; names and relative
    paths as given; a policy spec keeps its prefix; a command line's absolute values too."""
    inside = files.REPO / "experiments" / "results" / "x" / "p.msgpack"
    assert files.portable(inside) == "experiments/results/x/p.msgpack"
    monkeypatch.chdir(tmp_path)
    assert files.portable(tmp_path / "runs" / "best.msgpack") == "runs/best.msgpack"
    assert files.portable("/nowhere/else/best.msgpack") == "best.msgpack"
    assert files.portable("runs/r2/last.msgpack") == "runs/r2/last.msgpack"
    assert files.portable_spec("shipped") == "shipped"
    from jaxguard import sb3, torch_agent

    assert files.SPEC_PREFIXES == (sb3.PREFIX, torch_agent.PREFIX)
    assert files.portable_spec(f"sb3:{inside.with_suffix('.zip')}") == \
        "sb3:experiments/results/x/p.zip"
    d = files.portable_fields({"policy": str(inside), "init_from": "", "eps": 1.0})
    assert d == {"policy": "experiments/results/x/p.msgpack", "init_from": "", "eps": 1.0}
    assert files.portable_command(["--out", str(tmp_path / "o"), f"--policy={inside}",
                                   "--eps", "1,2"]) == \
        "--out o --policy=experiments/results/x/p.msgpack --eps 1,2"
