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


ROWS = [  # every codec, None in each, a string a CSV must quote, floats with every bit set
    {"detector": "KNN", "note": 'a "quoted", comma', "rho": 0.1 + 0.2, "episodes": 1000,
     "ci95": [1 / 3, 2 / 3], "flag": True, "params": {"k": 5}, "eps": 0, "same_as": None},
    {"detector": "OCSVM", "note": None, "rho": None, "episodes": None, "ci95": None,
     "flag": False, "params": {}, "eps": 0.5, "same_as": "none"},
    {"detector": "PCA", "note": "x", "rho": -1.0598680960649531e-10, "episodes": 3,
     "ci95": [0.0, 1e-300], "flag": None, "params": None, "eps": 2.0, "same_as": "speed"},
]


def test_a_table_travels_in_its_csv_value_for_value(tmp_path):
    """write_results keeps a table once, in its CSV, with a stub in results.json that names
    the file, its rows and each column's codec; load_results gives back the same values, the
    same types and the same bits."""
    res = {"meta": {"a": 1}, "rows": ROWS, "small": [1, 2], "none": []}
    files.write_results(tmp_path, res, {"rows": "rows.csv", "none": "none.csv"})
    stub = json.loads((tmp_path / "results.json").read_text())
    assert stub["rows"] == {"$table": "rows.csv", "rows": 3, "columns": [
        ["detector", "str"], ["note", "str"], ["rho", "float"], ["episodes", "int"],
        ["ci95", "pair"], ["flag", "bool"], ["params", "json"], ["eps", "json"],
        ["same_as", "str"]]}
    assert stub["none"] == [] and not (tmp_path / "none.csv").exists()  # no table: as it is
    back = files.load_results(tmp_path / "results.json")
    assert back == res
    for a, b in zip(ROWS, back["rows"]):
        assert [type(v) for v in a.values()] == [type(v) for v in b.values()]
    header = (tmp_path / "rows.csv").read_text().splitlines()[0]
    assert header == "detector,note,rho,episodes,ci95_lo,ci95_hi,flag,params,eps,same_as"
    # a results.json without stubs reads as it is
    files.write_json(tmp_path / "plain.json", res)
    assert files.load_results(tmp_path / "plain.json") == res


def test_an_edited_table_is_refused_by_name(tmp_path):
    files.write_results(tmp_path, {"rows": ROWS}, {"rows": "rows.csv"})
    csv_path = tmp_path / "rows.csv"
    lines = csv_path.read_text().splitlines()
    csv_path.write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(ValueError, match="rows.csv: 2 rows, results.json records 3"):
        files.load_results(tmp_path / "results.json")
    csv_path.write_text("\n".join(["detector"] + lines[1:]) + "\n")
    with pytest.raises(ValueError, match="rows.csv: its header is not the one"):
        files.load_results(tmp_path / "results.json")


def test_rows_that_are_no_table_stay_in_the_json():
    assert files.table_schema([{"a": 1}, {"b": 1}]) is None  # two key sets
    assert files.table_schema([{"a": 1, "b": 2}, {"b": 2, "a": 1}]) is None  # two orders
    assert files.table_schema([{"x": [0.1, 0.2], "x_lo": 1.0}]) is None  # a header twice
    assert files.table_schema([1, 2]) is None and files.table_schema([]) is None
    # an empty string is not None: such a column keeps each cell's JSON
    assert files.table_schema([{"s": ""}, {"s": None}]) == [["s", "json"]]


def test_a_lossy_float_codec_would_be_caught(monkeypatch, tmp_path):
    """The round trip is what the float codec's repr buys: six significant digits (as a
    plain CSV writer might use) would change the values, and the comparison above sees it."""
    monkeypatch.setattr(files, "_cells", lambda v, codec, real=files._cells: (
        [f"{v:.6g}"] if codec == "float" and v is not None else real(v, codec)))
    files.write_results(tmp_path, {"rows": ROWS}, {"rows": "rows.csv"})
    assert files.load_results(tmp_path / "results.json")["rows"] != ROWS


def test_old_sweep_folders_are_compacted_and_verified(tmp_path, monkeypatch, capsys):
    """``python -m experiments.compact_results``: a sweep results.json that still holds its
    operating curves inline gets them once, in the CSV, and reads back the same; ``--check``
    lists what is left; a rewrite that would not read back the same is undone."""
    from experiments import compact_results

    old = {"meta": {"x": 1}, "breaking_point": [], "guarded": ROWS, "operating_curves": ROWS}
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        files.write_json(tmp_path / name / "results.json", old)
    files.write_json(tmp_path / "a" / "other.json", old)  # not a results.json: left alone
    assert compact_results.main([str(tmp_path), "--check"]) == 1
    assert capsys.readouterr().out.count("would compact") == 2
    original = (tmp_path / "b" / "results.json").read_bytes()
    real = files.load_results
    monkeypatch.setattr(files, "load_results", lambda p: {**real(p), "meta": {}}
                        if "b" in str(p) else real(p))
    assert compact_results.main([str(tmp_path)]) == 1  # b would not read back the same
    assert "NOT compacted" in capsys.readouterr().err
    assert (tmp_path / "b" / "results.json").read_bytes() == original
    assert not (tmp_path / "b" / "operating_curves.csv").exists()
    monkeypatch.setattr(files, "load_results", real)
    stub = json.loads((tmp_path / "a" / "results.json").read_text())
    assert stub["operating_curves"]["$table"] == "operating_curves.csv"
    assert stub["guarded"] == ROWS  # kept whole, where outside checks read it
    assert files.load_results(tmp_path / "a" / "results.json") == old
    assert compact_results.main([str(tmp_path)]) == 0
    assert compact_results.main([str(tmp_path), "--check"]) == 0
    with pytest.raises(SystemExit) as e:
        compact_results.main([str(tmp_path / "nope")])
    assert e.value.code == 2
