"""The documentation stays true: docs/extending.md's code runs, links resolve, the README stays short,
and the numbers the README and docs/ cite are the ones their committed files hold.

``docs/extending.md`` is a tutorial whose ```python blocks are run here, in order, in one
namespace (a later block uses what an earlier one defined), exactly as a reader pasting them
into one session would. The blocks keep themselves tiny (a few episodes on envpool).
"""

from __future__ import annotations

import functools
import json
import re
import statistics
from pathlib import Path

import pytest
from helpers import OUTSIDE

from jaxguard import files

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
README = ROOT / "README.md"

_FENCE = re.compile(r"^```python[ \t]*\n(.*?)^```[ \t]*$", re.DOTALL | re.MULTILINE)
_LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")


def python_blocks(path: Path) -> list[str]:
    """The ```python fenced blocks of a markdown file, in order."""
    return [m.group(1) for m in _FENCE.finditer(path.read_text(encoding="utf-8"))]


def test_python_blocks_are_found(tmp_path):
    text = "intro\n```python\nx = 1\n```\nmore\n```bash\nls\n```\n```python\ny = x + 1\n```\n"
    path = tmp_path / "t.md"
    path.write_text(text, encoding="utf-8")
    assert python_blocks(path) == ["x = 1\n", "y = x + 1\n"]


@pytest.mark.slow
def test_extending_runs(monkeypatch, tmp_path):
    """Every ```python block of docs/extending.md, in order, in one namespace."""
    blocks = python_blocks(DOCS / "extending.md")
    assert blocks, "docs/extending.md has no ```python blocks"
    monkeypatch.chdir(tmp_path)  # anything a block writes lands in a scratch folder
    namespace: dict = {"__name__": "docs_extending"}
    from jaxguard import detectors
    from jaxguard.studies import defences_config

    before = set(detectors._REGISTRY)
    try:
        for i, code in enumerate(blocks):
            try:
                # running the tutorial is the point of this test
                exec(compile(code, f"docs/extending.md, python block {i + 1}", "exec"),  # noqa: S102
                     namespace)
            except Exception as e:  # name the block that failed, keep the traceback
                raise AssertionError(f"docs/extending.md python block {i + 1} failed: {e!r}"
                                     ) from e
    finally:  # the tutorial's toy detector and defence must not leak into later tests
        for name in set(detectors._REGISTRY) - before:
            detectors.unregister(name)
        for name in set(defences_config.ROWS) - set(defences_config.BUILT_IN_ROWS):
            defences_config.unregister(name)


def test_readme_is_short_and_has_the_two_commands():
    text = README.read_text(encoding="utf-8")
    assert len(text.encode("utf-8")) <= 6500, "README.md should stay a two-minute read (~6 KB)"
    assert 'pip install -e ".[dev]" && python -m experiments.sweep' in text
    assert "bash tests/run.sh" in text


@pytest.mark.parametrize("path", [README, *sorted(DOCS.glob("*.md"))], ids=lambda p: p.name)
def test_relative_links_resolve(path):
    missing = []
    for target in _LINK.findall(path.read_text(encoding="utf-8")):
        if "://" in target or target.startswith("mailto:"):
            continue
        if not (path.parent / target).exists():
            missing.append(target)
    assert not missing, f"{path.name} links to missing files: {missing}"


@pytest.mark.parametrize("path", [README, *sorted(DOCS.glob("*.md"))], ids=lambda p: p.name)
def test_docs_stand_on_their_own(path):
    """The project cites the paper and docs/, never files outside the repository."""
    text = path.read_text(encoding="utf-8")
    for needle in OUTSIDE:
        assert needle not in text, f"{path.name} cites {needle!r}"


_ABSOLUTE = re.compile(r"(?<![\w.~])/(?:tmp|work|check|root|home|Users|mnt|private|var|opt)/")
_TEXT = {".md", ".json", ".jsonl", ".csv", ".txt", ".log", ".py", ".sh", ".toml", ".yaml"}


def _absolute_paths(text: str) -> list[int]:
    return [text.count("\n", 0, m.start()) + 1 for m in _ABSOLUTE.finditer(text)]


def test_the_path_finder_finds_what_a_machine_leaves():
    """The rule the next test applies: a machine's absolute folders are found, a repository
    path, a unit (m/s) or a URL's path is not."""
    assert _absolute_paths('"policy": "/work/runs/rp/s0/best.msgpack"') == [1]
    assert _absolute_paths("ok\nwrote /tmp/x/REPORT.md") == [2]
    assert _absolute_paths("`--out /home/me/r`, 25 m/s") == [1]
    assert not _absolute_paths("experiments/results/robust_perception/policy_s0.msgpack, "
                               "26 m/s, https://example.org/tmp/a, runs/r2/last.msgpack")


def test_committed_results_docs_and_assets_record_no_machine_paths():
    """Results travel: no text file under experiments/results/, docs/ or jaxguard/assets/
    (a study's cache aside, which is never committed) names a folder of the machine that made
    it; paths are relative to the repository."""
    bad = []
    for top in ("experiments/results", "docs", "jaxguard/assets"):
        for path in sorted((ROOT / top).rglob("*")):
            if path.suffix not in _TEXT or "cache" in path.relative_to(ROOT).parts:
                continue
            for line in _absolute_paths(path.read_text(encoding="utf-8", errors="replace")):
                bad.append(f"{path.relative_to(ROOT)}:{line}")
    assert not bad, f"absolute paths recorded: {bad[:20]}"


# --------------------------------------------------------------------------- cited numbers
# A number in the README or docs/ is either read from a committed file (the tables below say
# which) or marked in the text as a command's printed output. Each row: the doc, a snippet of
# it exactly as written (whitespace aside), the committed file(s), relative to the repository,
# a reader of the value(s) from the loaded JSON (a tuple of files: the list of documents), and
# the format that makes the value(s) the text the snippet must contain. A number that drifts
# from its file, or a snippet edited away from its doc, fails its row.

R = "experiments/results/"
SWEEP = R + "sweep/results.json"
ADAPTIVE = (R + "adaptive/results.json", R + "adaptive_more/results.json")
DEFENCES_M = R + "defences_perception/results.json"
WORDS = {11: "eleven"}


@functools.cache
def _load(rel: str):
    text = (ROOT / rel).read_text(encoding="utf-8")
    if rel.endswith(".jsonl"):
        return [json.loads(line) for line in text.splitlines() if line.strip()]
    if rel.endswith("results.json"):  # its tables back from their CSVs
        return files.load_results(ROOT / rel)
    return json.loads(text)


def _squash(text: str) -> str:
    return " ".join(text.split())


def _one(rows, **match):
    """The one row of ``rows`` whose fields equal ``match``."""
    got = [r for r in rows if all(r.get(k) == v for k, v in match.items())]
    assert len(got) == 1, f"{len(got)} rows match {match}"
    return got[0]


def _bp(doc, attack):
    return _one(doc["breaking_point"], attack=attack)


def _clean(doc):
    return _one(doc["crash_rate"], attack="none")


def _span(values, fmt="{:.0f}", scale=100):
    """``min–max`` of ``values`` (times ``scale``), each end formatted by ``fmt``; a whole 100
    written 100."""
    v = [fmt.format(scale * x).replace("100.0", "100") for x in (min(values), max(values))]
    return "–".join(v)


def _g(x):
    """A percentage as the prose writes it: one decimal at most, none when whole (100, 96.5)."""
    return f"{round(100 * x, 1):g}"


def _rate(x):
    """A table's crash rate: one decimal, but 100 for every drive."""
    return "100" if x == 1 else f"{100 * x:.1f}"


def _k(n):
    """A count as the docs write it: 1000, 39 019, 724 132."""
    return f"{round(n):,}".replace(",", " ") if n >= 10_000 else f"{round(n)}"


def _wall(doc):
    return doc["meta"]["wall_s"]


def _walls(docs):
    return tuple(round(d["wall_s"] if "wall_s" in d else d["meta"]["wall_s"]) for d in docs)


def _last_walls(logs):
    return tuple(log[-1]["wall_s"] for log in logs)


def _guards(doc, attack, eps):  # the per-episode guards at α = 5 %
    return [r for r in doc["guarded"] if r["calibration"] == "per_episode"
            and r["target"] == 0.05 and r["attack"] == attack and r["eps"] == eps]


def _zero_from(rows):
    """The smallest budget from which every row crashes in no drive."""
    grid = sorted({r["eps"] for r in rows})
    return min(e for e in grid if all(r["crash_rate"] == 0 for r in rows if r["eps"] >= e))


def _zero_to(rows):
    """The largest budget up to which every row crashes in no drive."""
    grid = sorted({r["eps"] for r in rows})
    return max(e for e in grid if all(r["crash_rate"] == 0 for r in rows if r["eps"] <= e))


def _curves(docs, attacker, eps, key):
    return [r[key] for d in docs for r in d["curves"]
            if r["attacker"] == attacker and r["attack"] == "all" and r["eps"] == eps]


def _aware_eps50(doc, attack):  # every guard and SA-PPO against the attacker who knows it
    rows = ("ocsvm", "consistency", "combined", "robust", "robust_guard")
    return [r["eps50_interp"] for r in doc["eps50"]
            if r["row"] in rows and r["attacker"] == "aware" and r["attack"] == attack]


def _defence_cells(doc, *keys, eps=0.1):
    return tuple(_g(_one(doc["cells"], row=row, attacker=who, attack=attack, eps=eps)
                    ["crash_rate"]) for row, who, attack in keys)


def _crash_cells(doc, attack, grid=(0.01, 0.02, 0.05, 0.1, 0.2)):
    return tuple(_rate(_one(doc["crash_rate"], attack=attack, eps=e)["rate"]) for e in grid)


def _world_row(doc, rows, grid=(0.5, 1, 2, 3, 5, 10)):  # clean, then ``rows`` at ``grid``
    rates = [_clean(doc)["rate"]] + [_one(doc[rows], eps=e)["rate"] for e in grid]
    return tuple(f"{100 * r:.1f}" for r in rates)


def _envpool_cost(doc, groups):
    """Episodes, recorded env steps, busy seconds and ms per episode of ``groups``' stages."""
    clean = groups == ["group_none"]
    cells = [r for r in doc["crash_rate"]
             if r["same_as"] is None and (r["attack"] == "none") == clean]
    episodes = sum(r["episodes"] for r in cells)
    busy = sum(doc["meta"]["stage_wall_s"][g] for g in groups)
    steps = sum(r["episodes"] * r["length"] for r in cells)
    return _k(episodes), _k(steps), busy, 1000 * busy / episodes


def _eps50_ratios(docs):  # the second file's ε50 on the curve over the first's
    return tuple(_bp(docs[1], a)["eps50_interp"] / _bp(docs[0], a)["eps50_interp"]
                 for a in ("speed", "lane_change"))


def _grid_eps50(doc):  # each attack's grid ε50 and its crash rate
    return tuple(x for a in ("speed", "lane_change")
                 for x in (_bp(doc, a)["eps50"], 100 * _bp(doc, a)["crash_rate"]))


def _evaluation(doc):  # an `experiments.evaluate` file: crash %, its interval, m/s
    return (100 * doc["crash_rate"], *[100 * x for x in doc["crash_rate_ci95"]],
            doc["mean_speed"])


def _clean_cell(doc):
    r = _clean(doc)
    return r["episodes"], 100 * r["rate"], *[100 * x for x in r["ci95"]], r["mean_speed"]


def _paper_rule(doc):  # OCSVM at the paper's 10 % per-step FPR
    r = _one(doc["guarded"], calibration="per_step", fpr=0.1, detector="OCSVM", attack="none")
    return 100 * r["fpr"], 100 * r["clean_stop_rate"]


def _aucs_at_breaking(doc):
    spans = tuple(_span([r["auc"] for r in doc["detection"] if r["attack"] == a
                         and r["eps"] == _bp(doc, a)["eps50"]], "{:.2f}", 1)
                  for a in ("speed", "lane_change"))
    return (*spans, min(r["auc"] for r in doc["detection"] if r["eps"] == 3))


def _parity_agent(doc):
    p = doc["policies"]["agent"]
    crash = p["crash_rate"]
    diff = [f"{100 * x:+.1f}".replace("-", "−") for x in [crash["diff"], *crash["ci95"]]]
    return (100 * crash["fast"], 100 * crash["ref"], *diff, p["mean_speed"]["fast"],
            p["mean_speed"]["ref"], p["length"]["fast"], p["length"]["ref"])


def _robust_in_metres(doc):  # the median of the three seeds: m/s on highway-env, speed ε50
    seeds = [doc["policies"][s] for s in ("s0", "s1", "s2")]
    return (statistics.median(p["highway_env"]["mean_speed"] for p in seeds),
            statistics.median(p["eps50"]["speed"]["eps50"] for p in seeds))


SHIELD_STRONGEST = "at ε = 1.09 its strongest attacker crashes 4.1 % (bare, PGD: 48.7 %)"
SHIELD_1000 = (R + "shield_clean1000/results.json", R + "shield_pgd1000/results.json",
               R + "shield_attackers1000/results.json", R + "shield_adaptive1000/results.json")


def _shield_clean(d, r):
    return next(c for c in d["clean"] if c["r"] == r)


def _shield_strongest_at(ds, r, eps):
    """The worst crash rate of any attacker behind radius ``r`` at budget ``eps``, over the
    1000-drive folders, and the bare agent's under PGD's speed attack there."""
    rows = [a for d in ds for a in d["attacked"] if a["eps"] == eps]
    shielded = [a["crash"]["rate"] for a in rows if a["r"] == r]
    bare = [a["crash"]["rate"] for a in rows if a["r"] is None and a["attack"] == "speed"]
    return 100 * max(shielded), 100 * bare[0]


def _shield_breaking(d):
    """The strongest attacker's speed ε50 behind r_s = 1.09 and the grid budget below it."""
    bp = next(b for b in d["breaking_point"] if b["attacker"] == "strongest"
              and b["attack"] == "speed" and b["r"] == 1.09)
    below = max(e for e in d["meta"]["config"]["eps"] if e < bp["eps50"])
    return below, bp["eps50"]


HEADLINE = [
    ("1000 episodes per cell", SWEEP, lambda d: d["meta"]["episodes"], "{} episodes per cell"),
    ("The speed attack crashes 50.7 % of drives at ε = 0.02", SWEEP,
     lambda d: (100 * _bp(d, "speed")["crash_rate"], _bp(d, "speed")["eps50"]),
     "{:.1f} % of drives at ε = {:g}"),
    ("lane-change 68.9 % at ε = 0.05", SWEEP,
     lambda d: (100 * _bp(d, "lane_change")["crash_rate"], _bp(d, "lane_change")["eps50"]),
     "lane-change {:.1f} % at ε = {:g}"),
    ("(clean: 4.6 %)", SWEEP, lambda d: 100 * _clean(d)["rate"], "(clean: {:.1f} %)"),
    ("the paper's grid starts at ε = 0.5", R + "sweep_highway_env_paper/results.json",
     lambda d: min(r["eps"] for r in d["crash_rate"] if r["eps"] > 0), "starts at ε = {:g}"),
    ("Braking never crashes more than 28.5 % (at ε = 3)", SWEEP,
     lambda d: max((100 * r["rate"], r["eps"]) for r in d["crash_rate"] if r["attack"] == "brake"),
     "more than {:.1f} % (at ε = {:g})"),
    ("AUC is 0.46–0.59 (speed) and 0.53–0.84 (lane-change); at ε = 3, 1.000", SWEEP,
     _aucs_at_breaking, "AUC is {} (speed) and {} (lane-change); at ε = 3, {:.3f}"),
    ("Calibrated to stop 5 % of clean drives (held out: 5.1–5.6 %)", SWEEP,
     lambda d: (100 * _guards(d, "none", 0)[0]["target"],
                _span([r["clean_stop_rate"] for r in _guards(d, "none", 0)], "{:.1f}")),
     "stop {:.0f} % of clean drives (held out: {} %)"),
    ("the guards hold the crash rate at 0 % from ε = 1", SWEEP,
     lambda d: _zero_from([r for r in d["guarded"] if r["calibration"] == "per_episode"
                           and r["target"] == 0.05 and r["attack"] != "none"]),
     "at 0 % from ε = {:g}"),
    ("at the breaking point 47–49 % (speed) and 48–64 % (lane change) still crash", SWEEP,
     lambda d: tuple(_span([r["crash_rate"] for r in _guards(d, a, _bp(d, a)["eps50"])])
                     for a in ("speed", "lane_change")),
     "{} % (speed) and {} % (lane change)"),
    ("The paper's rule (OCSVM, 10 % per-step FPR) stops 92.7 % of clean drives", SWEEP,
     _paper_rule, "(OCSVM, {:.0f} % per-step FPR) stops {:.1f} %"),
    ("it reaches its target unseen on 99.7–100 % of states at ε = 1, against all eleven",
     ADAPTIVE, lambda ds: (_span(_curves(ds, "adaptive", 1.0, "success"), "{:.1f}"),
                           WORDS[len(_curves(ds, "adaptive", 1.0, "success"))]),
     "unseen on {} % of states at ε = 1, against all {}"),
    ("in closed loop the guards stop the paper's attacker at ε ≥ 1", ADAPTIVE,
     lambda ds: min(r["eps"] for d in ds for r in d["closed_loop"]
                    if r["attacker"] == "plain" and r["eps"] > 0),
     "attacker at ε ≥ {:g}"),
    ("(speed at ε = 3: 98.5–100 % crash)", ADAPTIVE,
     lambda ds: _span([r["crash_rate"] for d in ds for r in d["closed_loop"]
                       if r["attacker"] == "adaptive" and r["attack"] == "speed"
                       and r["eps"] == 3], "{:.1f}"),
     "(speed at ε = 3: {} % crash)"),
    (("cuts the paper's attacker's crashes at ε = 0.1 from 100 / 96.5 % to 34 / 1.5 % (speed / "
      "lane change); one who knows it, 99 / 96.5 %"), R + "defences/results.json",
     lambda d: _defence_cells(d, ("none", "paper", "speed"), ("none", "paper", "lane_change"),
                              ("consistency", "paper", "speed"),
                              ("consistency", "paper", "lane_change"),
                              ("consistency", "aware", "speed"),
                              ("consistency", "aware", "lane_change")),
     "from {} / {} % to {} / {} % (speed / lane change); one who knows it, {} / {} %"),
    ("SA-PPO breaks 3.5 / 3.6× later (ε50 on the curve)", (SWEEP, R + "robust/sweep/results.json"),
     _eps50_ratios, "breaks {:.1f} / {:.1f}× later (ε50 on the curve)"),
    ("the speed attack crashes half the drives at 1.09 m [1.05, 1.13] of total change",
     R + "sweep_perception/results.json",
     lambda d: (_bp(d, "speed")["eps50_interp"], *_bp(d, "speed")["eps50_interp_ci95"]),
     "at {:.2f} m [{:.2f}, {:.2f}]"),
    ("3.0× a LiDAR detector's and 1.4× a camera one's average error",
     R + "sweep_perception/results.json",
     lambda d: (_bp(d, "speed")["eps50_envelopes"]["lidar"],
                _bp(d, "speed")["eps50_envelopes"]["camera"]),
     "{:.1f}× a LiDAR detector's and {:.1f}× a camera one's"),
    ("Knowing attackers break every guard and SA-PPO at 1.0–1.5 m (speed; lane change 1.5–1.7)",
     DEFENCES_M, lambda d: (_span(_aware_eps50(d, "speed"), "{:.1f}", 1),
                            _span(_aware_eps50(d, "lane_change"), "{:.1f}", 1)),
     "at {} m (speed; lane change {})"),
    (("smoothing that pulls over when uncertified never crashes to 2 m but stops 97.5 % of "
      "clean drives"), DEFENCES_M,
     lambda d: (_zero_to([r for r in d["cells"] if r["row"] == "certified"]),
                100 * _one(d["clean_cost"], row="certified")["stop_rate"]),
     "never crashes to {:g} m but stops {:.1f} % of clean drives"),
    ("robust training in metres: 25.1 m/s, ε50 1.33 m", R + "robust_perception/summary.json",
     _robust_in_metres, "in metres: {:.1f} m/s, ε50 {:.2f} m"),
    ("within 1.09 (m, m/s) of what it saw", SHIELD_1000[0],
     lambda d: d["clean"][2]["r"], "within {:g} (m, m/s)"),
    ("clean crashes 4.6 → 1.5 % at 25.0 m/s", SHIELD_1000[0],
     lambda d: (100 * d["bare"]["crash"]["rate"], 100 * _shield_clean(d, 1.09)["crash"]["rate"],
                _shield_clean(d, 1.09)["mean_speed"]),
     "clean crashes {:.1f} → {:.1f} % at {:.1f} m/s"),
    (SHIELD_STRONGEST, SHIELD_1000[1:], lambda ds: _shield_strongest_at(ds, 1.09, 1.09),
     "its strongest attacker crashes {:.1f} % (bare, PGD: {:.1f} %)"),
    ("breaking point 2–2.5", R + "shield_adaptive/results.json", _shield_breaking,
     "breaking point {:g}–{:g}"),
    ("from 2 it drives at 22 m/s", SHIELD_1000[0],
     lambda d: (_shield_clean(d, 2.0)["r"], _shield_clean(d, 2.0)["mean_speed"]),
     "from {:g} it drives at {:.0f} m/s"),
    ("agent at 1.09 m (the speed schedule's), SA-PPO at 1.41 m (schedules: 1.53)",
     (R + "sweep_strongest_perception/results.json", R + "sweep_strongest_robust/results.json"),
     lambda ds: (ds[0]["strongest_breaking_point"]["eps50_interp"],
                 ds[1]["strongest_breaking_point"]["eps50_interp"],
                 min(b["eps50_interp"] for b in ds[1]["breaking_point"]
                     if b["attack"] in ("brake", "speed", "lane_change")
                     and b.get("eps50_interp") is not None)),
     "agent at {:.2f} m (the speed schedule's), SA-PPO at {:.2f} m (schedules: {:.2f})"),
    ("(paper grid, 100 drives a cell) the difference's 95 % interval holds 0 in 17 of 19 cells",
     R + "sweep_highway_env_paper/results.json",
     lambda d: (d["meta"]["episodes"], sum(r["holds_zero"] for r in d["parity"]),
                len(d["parity"])),
     "(paper grid, {} drives a cell) the difference's 95 % interval holds 0 in {} of {} cells"),
]
"""The README's headline numbers."""

HEADLINE_NOT_FROM_FILES = ("the paper's Table 1: ~1.00",)
"""Numbers of the headline bullets that are the paper's, no result of this project."""

ROBUST_PERCEPTION = tuple(R + f"robust_perception/{f}" for f in (
    "training/s0_log.jsonl", "training/s1_log.jsonl", "training/s2_log.jsonl",
    "s0_highway_env.json", "s1_highway_env.json", "s2_highway_env.json",
    *[f"sweep_{s}/results.json"
      for s in ("shipped", "robust", "s0", "s1", "s2", "s0_last", "s1_last", "s2_last")]))
SCENARIO_AGENTS = tuple(R + "scenario_agents/" + f for f in (
    *[f"evaluate_{i}.json" for i in ("highway-v0", "merge-v0", "roundabout-v0")],
    *[f"sweep_{i}_quick/results.json" for i in ("highway-v0", "merge-v0", "roundabout-v0")],
    "evaluate_roundabout-v0_ext.json", "sweep_roundabout-v0_ext_quick/results.json"))
PARITY_POLICIES = ("slower", "idle", "random", "agent")

LEARNED_SHIPPED = "learned:experiments/results/adversaries/paad_shipped_e{eps}.msgpack"
STRONGEST = tuple(R + f"sweep_strongest_{n}/results.json"
                  for n in ("perception", "robust", "robust_perception"))


def _bp_interp(d, attack):
    """ε50 on the curve of ``attack`` (``strongest``: the strongest attacker's)."""
    if attack == "strongest":
        return d["strongest_breaking_point"]["eps50_interp"]
    return next(b for b in d["breaking_point"] if b["attack"] == attack)["eps50_interp"]


def _cell(d, attack, eps):
    return next(r for r in d["crash_rate"] if r["attack"] == attack and r["eps"] == eps)


CITED = [
    ("docs/strongest.md", "**1.09 m, ratio 1.00**", STRONGEST[0],
     lambda d: (_bp_interp(d, "strongest"), _bp_interp(d, "strongest") / _bp_interp(d, "speed")),
     "**{:.2f} m, ratio {:.2f}**"),
    ("docs/strongest.md", "it breaks SA-PPO at 1.41 m, **0.92× the speed schedule's ε50**",
     STRONGEST[1],
     lambda d: (_bp_interp(d, "strongest"), _bp_interp(d, "strongest") / _bp_interp(d, "speed")),
     "it breaks SA-PPO at {:.2f} m, **{:.2f}× the speed schedule's ε50**"),
    ("docs/strongest.md", "from 1.40× (1.53 against 1.09 m, the schedules) to\n**1.29×**",
     STRONGEST[:2],
     lambda ds: (_bp_interp(ds[1], "speed") / _bp_interp(ds[0], "speed"),
                 _bp_interp(ds[1], "speed"), _bp_interp(ds[0], "speed"),
                 _bp_interp(ds[1], "strongest") / _bp_interp(ds[0], "strongest")),
     "from {:.2f}× ({:.2f} against {:.2f} m, the schedules) to **{:.2f}×**"),
    ("docs/strongest.md", "the\nstrongest attacker's ε50 is the schedule's, **ratio 0.99**", STRONGEST[2],
     lambda d: _bp_interp(d, "strongest") / _bp_interp(d, "speed"),
     "the strongest attacker's ε50 is the schedule's, **ratio {:.2f}**"),
    ("docs/strongest.md", "(10.5 [8.7, 12.6] against 11.4 at 0.5 m, 42.9 [39.9, 46.0] against 43.0 at 1 m)",
     STRONGEST[0],
     lambda d: tuple(x for e in (0.5, 1.0) for x in (
         100 * _cell(d, LEARNED_SHIPPED, e)["rate"], *(100 * v for v in
                                                       _cell(d, LEARNED_SHIPPED, e)["ci95"]),
         100 * _cell(d, "speed", e)["rate"])),
     ("({:.1f} [{:.1f}, {:.1f}] against {:.1f} at 0.5 m, {:.1f} [{:.1f}, {:.1f}] against {:.1f} "
      "at 1 m)")),
    ("docs/strongest.md", "the one trained against it crashes 2.2 % of the\ndrives",
     R + "shield_learned1000/results.json",
     lambda d: 100 * next(a for a in d["attacked"] if "shield1.09" in a["attacker"]
                          and a["eps"] == 1.09)["crash"]["rate"],
     "the one trained against it crashes {:.1f} % of the drives"),
    ("docs/strongest.md", ("| MAD, blind to the shield (`shield_untargeted1000/`) | 2.9 [2.0, 4.1] | "
     "39.6 [36.6, 42.7] |"), R + "shield_untargeted1000/results.json",
     lambda d: tuple(x for e in (1.09, 2.0) for a in d["attacked"]
                     if a["attacker"] == "mad" and a["eps"] == e
                     for x in (100 * a["crash"]["rate"], *(100 * v for v in a["crash"]["ci95"]))),
     ("| MAD, blind to the shield (`shield_untargeted1000/`) | {:.1f} [{:.1f}, {:.1f}] | "
     "{:.1f} [{:.1f}, {:.1f}] |")),
    ("docs/strongest.md", ("| PA-AD trained against the guard | 1.0 [0.5, 1.8] (stops 83.9 %) | "
     "0.0 [0.0, 0.4] |"), R + "certify_strongest/results.json",
     lambda d: tuple(x for a in d["attacked"] if a["attacker"].startswith("learned:")
                     for x in ((100 * a["guarded"]["crash"]["rate"],
                                *(100 * v for v in a["guarded"]["crash"]["ci95"]))
                               + ((100 * a["guarded"]["stop"]["rate"],) if a["eps"] == 0.5
                                  else ()))),
     ("| PA-AD trained against the guard | {:.1f} [{:.1f}, {:.1f}] (stops {:.1f} %) | "
     "{:.1f} [{:.1f}, {:.1f}] |")),
    ("docs/results.md", "trips the guard on 65–100 % of states at ε = 1 and on 97–100 % at ε = 3",
     ADAPTIVE, lambda ds: tuple(_span(_curves(ds, "gaussian_noise", e, "alarm_rate"))
                                for e in (1.0, 3.0)),
     "on {} % of states at ε = 1 and on {} % at ε = 3"),
    ("docs/results.md", "of commit bedd2f4; 0.65 now)", ADAPTIVE[1],
     lambda d: _one(d["curves"], detector="HBOS", attacker="gaussian_noise", attack="all",
                    eps=1.0)["alarm_rate"], "{:.2f} now"),
    ("docs/results.md", "| | noise control | 4.6 | 4.5 | 5.4 | 9.1 | 22.6 | 64.9 | 96.1 |",
     R + "sweep_perception/results.json", lambda d: _world_row(d, "noise_control"),
     "| | noise control | {} | {} | {} | {} | {} | {} | {} |"),
    ("docs/results.md", "| | noise control | 4.6 | 4.1 | 4.1 | 6.8 | 16.2 | 37.1 | 77.6 |",
     R + "sweep_localisation/results.json", lambda d: _world_row(d, "noise_control"),
     "| | noise control | {} | {} | {} | {} | {} | {} | {} |"),
    ("docs/results.md", "`experiments/results/sweep_robust_perception/`, 222 s `meta.wall_s`",
     R + "sweep_robust_perception/results.json", _wall, "{:.0f} s `meta.wall_s`"),
    ("docs/results.md", "`experiments/results/sweep_highway_env_perception/`, 2300 s `meta.wall_s`",
     R + "sweep_highway_env_perception/results.json", _wall, "{:.0f} s `meta.wall_s`"),
    ("docs/results.md", "needs 2.47× more under the speed attack and 2.17× under lane change",
     (R + "sweep_perception/results.json", R + "sweep_localisation/results.json"),
     _eps50_ratios, "{:.2f}× more under the speed attack and {:.2f}× under lane change"),
    ("docs/defences.md", "| clean, highway-env, 500 drives | 2.0 % at 26.06 m/s (100 drives) |",
     R + "scenarios/evaluate_highway-fast-v0.json",
     lambda d: (100 * d["crash_rate"], d["mean_speed"], d["episodes"]),
     "| {:.1f} % at {:.2f} m/s ({} drives) |"),
    ("docs/defences.md", "(100 drives) | 4.6 % [3.1, 6.8] at 23.41 m/s |",
     R + "robust/evaluate_highway_env.json", _evaluation,
     "| {:.1f} % [{:.1f}, {:.1f}] at {:.2f} m/s |"),
    ("docs/defences.md", "| clean, envpool, 1000 drives | 4.6 % [3.5, 6.1] at 26.07 m/s |",
     R + "alpha_abs/results.json", _clean_cell,
     "{} drives | {:.1f} % [{:.1f}, {:.1f}] at {:.2f} m/s |"),
    ("docs/defences.md", "at 26.07 m/s | 4.6 % [3.5, 6.1] at 23.48 m/s |",
     R + "robust/evaluate_envpool.json", _evaluation,
     "| {:.1f} % [{:.1f}, {:.1f}] at {:.2f} m/s |"),
    ("docs/defences.md", ("| speed attack, ε = 0.01 / 0.02 / 0.05 / 0.1 / 0.2 | 18.2 / 50.7 / "
                          "99.5 / 100 / 100 % |"), R + "alpha_abs/results.json",
     lambda d: _crash_cells(d, "speed"), "| {} / {} / {} / {} / {} % |"),
    ("docs/defences.md", "| 18.2 / 50.7 / 99.5 / 100 / 100 % | 6.5 / 9.0 / 29.7 / 73.5 / 100 % |",
     R + "robust/sweep/results.json", lambda d: _crash_cells(d, "speed"),
     "| {} / {} / {} / {} / {} % |"),
    ("docs/defences.md", ("| lane change, ε = 0.01 / 0.02 / 0.05 / 0.1 / 0.2 | 6.7 / 13.7 / 68.9 "
                          "/ 97.0 / 98.8 % |"), R + "alpha_abs/results.json",
     lambda d: _crash_cells(d, "lane_change"), "| {} / {} / {} / {} / {} % |"),
    ("docs/defences.md", "| 6.7 / 13.7 / 68.9 / 97.0 / 98.8 % | 5.1 / 5.3 / 7.6 / 19.3 / 96.0 % |",
     R + "robust/sweep/results.json", lambda d: _crash_cells(d, "lane_change"),
     "| {} / {} / {} / {} / {} % |"),
    ("docs/defences.md", "| the same with PGD of 100 steps | 0.02 (50.5 %) / 0.05 (71.1 %) |",
     R + "robust/shipped_sweep_s100/results.json", _grid_eps50,
     "| {:g} ({:.1f} %) / {:g} ({:.1f} %) |"),
    ("docs/defences.md", "0.05 (71.1 %) | 0.1 (73.4 %) / 0.2 (96.0 %) |",
     R + "robust/sweep_s100/results.json", _grid_eps50, "| {:g} ({:.1f} %) / {:g} ({:.1f} %) |"),
    ("docs/executors.md", "local, 2 shared cores) | 1000 | 39 019 | 3.5 s | 3.5 ms |", SWEEP,
     lambda d: _envpool_cost(d, ["group_none"]), "| {} | {} | {:.1f} s | {:.1f} ms |"),
    ("docs/executors.md", "3 groups of 11 ε, local) | 33 000 | 724 132 | 142.8 s | 4.3 ms |",
     SWEEP, lambda d: _envpool_cost(d, ["group_brake", "group_speed", "group_lane_change"]),
     "| {} | {} | {:.1f} s | {:.1f} ms |"),
    ("docs/benchmarks.md", ("took 154 s on 2 shared cores (`bench_sweep.json`: the 1000-episode, "
                            "12-budget, 20-step run's `wall_s`"), R + "bench_sweep.json",
     lambda d: _one(d["runs"], axis="episodes", episodes=1000, eps_count=12, steps=20)["wall_s"],
     "took {:.0f} s"),
    ("docs/benchmarks.md", "249 s (`meta.wall_s`) for the committed `sweep/results.json`", SWEEP,
     _wall, "{:.0f} s (`meta.wall_s`)"),
    ("docs/sb3.md", "experiments/results/sweep_sb3_quick`: 36 s (`meta.wall_s`)",
     R + "sweep_sb3_quick/results.json", _wall, ": {:.0f} s (`meta.wall_s`)"),
    ("docs/sb3.md", "speed ε50 = 0.1 (57.5 % of 40 drives), lane-change ε50 = 0.5 (62.5 %)",
     R + "sweep_sb3_quick/results.json",
     lambda d: (*_grid_eps50(d)[:2], _bp(d, "speed")["episodes"], *_grid_eps50(d)[2:]),
     "speed ε50 = {:g} ({:.1f} % of {} drives), lane-change ε50 = {:g} ({:.1f} %)"),
    ("docs/sb3.md", "AUC at ε = 3 is 0.96–1.00 for all eleven detectors",
     R + "sweep_sb3_quick/results.json",
     lambda d: (_span([r["auc"] for r in d["detection"] if r["eps"] == 3], "{:.2f}", 1),
                WORDS[len({r["detector"] for r in d["detection"]})]),
     "is {} for all {} detectors"),
    ("docs/sb3.md", "stop 2.5 / 6.2 / 5.0 % of 160 held-out clean drives (OCSVM / MCD / ABOD)",
     R + "sweep_sb3_quick/results.json",
     lambda d: (*[100 * _one(_guards(d, "none", 0), detector=k)["clean_stop_rate"]
                  for k in ("OCSVM", "MCD", "ABOD")], _guards(d, "none", 0)[0]["test_episodes"]),
     "stop {:.1f} / {:.1f} / {:.1f} % of {} held-out"),
    ("docs/sb3.md", "(the shipped policy: 4.6 % at 26.07 m/s, `sweep/results.json`'s clean row)",
     SWEEP, lambda d: (100 * _clean(d)["rate"], _clean(d)["mean_speed"]),
     "{:.1f} % at {:.2f} m/s"),
    ("docs/parity.md", "it crashes in 4.6 % of 1000 drives on envpool (`sweep/results.json`",
     SWEEP, lambda d: (100 * _clean(d)["rate"], _clean(d)["episodes"]), "{:.1f} % of {} drives"),
    ("docs/parity.md", "and 2 of 100 on highway-env (`scenarios/evaluate_highway-fast-v0.json`)",
     R + "scenarios/evaluate_highway-fast-v0.json", lambda d: (d["crashes"], d["episodes"]),
     "and {} of {} on"),
    ("docs/parity.md", ("`policy_train` seeds [0, 32) (`train_seeds` in "
                        "`jaxguard/assets/policy.json`)"),
     "jaxguard/assets/policy.json", lambda d: tuple(d["train_seeds"][0]), "[{}, {})"),
    ("docs/parity.md", ("| shipped agent | 5.9 % / 4.8 % (diff +1.1 [−1.5, +3.3]) | 25.97 / "
                        "26.04 | 39.0 / 38.9 |"), R + "parity/parity.json", _parity_agent,
     "| {:.1f} % / {:.1f} % (diff {} [{}, {}]) | {:.2f} / {:.2f} | {:.1f} / {:.1f} |"),
    # docs/reproducing.md's wall times: `meta.wall_s` (or `wall_s`) of the files, unless it says
    ("docs/reproducing.md", "| 249 s (`meta.wall_s`), regenerated", SWEEP, _wall,
     "| {:.0f} s (`meta.wall_s`)"),
    ("docs/reproducing.md", "| 259 and 214 s, regenerated",
     (R + "sweep_perception/results.json", R + "sweep_localisation/results.json"),
     _walls, "| {} and {} s,"),
    ("docs/reproducing.md", "--out experiments/results/sweep_robust_perception` | 222 s,",
     R + "sweep_robust_perception/results.json", _wall, "| {:.0f} s,"),
    ("docs/reproducing.md", "--out experiments/results/sweep_highway_env_perception` | 2300 s,",
     R + "sweep_highway_env_perception/results.json", _wall, "| {:.0f} s,"),
    ("docs/reproducing.md", "| 1123 s (`meta.wall_s`, 19 min wall",
     R + "sweep_highway_env/results.json", _wall, "| {:.0f} s"),
    ("docs/reproducing.md", "| 1626 s (`meta.wall_s`, 27 min wall",
     R + "sweep_highway_env_paper/results.json", _wall, "| {:.0f} s"),
    ("docs/reproducing.md", "--out experiments/results/certify_quick` | 94 s (`meta.wall_s`)",
     R + "certify_quick/results.json", _wall, "| {:.0f} s"),
    ("docs/reproducing.md", "--out experiments/results/certify_k3` | 2022 s (`meta.wall_s`)",
     R + "certify_k3/results.json", _wall, "| {:.0f} s"),
    ("docs/reproducing.md", "then 184 s (`meta.wall_s`) for this command", DEFENCES_M, _wall,
     "then {:.0f} s"),
    ("docs/reproducing.md", ("training 612 + 524 + 465 s (each log's last `wall_s`), evaluation "
                             "305–308 s per seed on highway-env (`s*_highway_env.json`'s "
                             "`wall_s`), 50–63 s per sweep"), ROBUST_PERCEPTION,
     lambda ds: (*_last_walls(ds[:3]), _span(_walls(ds[3:6]), scale=1),
                 _span(_walls(ds[6:]), scale=1)),
     ("training {:.0f} + {:.0f} + {:.0f} s (each log's last `wall_s`), evaluation {} s per seed "
      "on highway-env (`s*_highway_env.json`'s `wall_s`), {} s per sweep")),
    ("docs/reproducing.md", "251 / 292 / 338 / 328 s (`meta.wall_s`)",
     tuple(R + f"certify_convergence/{f}/results.json"
           for f in ("base", "steps40", "draws32", "restarts3")),
     _walls, "{} / {} / {} / {} s"),
    ("docs/reproducing.md", "the κ 3 and κ 6 logs' last `wall_s` are 1021 and 1024 s",
     (R + "smooth_base/training/k3_log.jsonl", R + "smooth_base/training/k6_log.jsonl"),
     _last_walls, "are {:.0f} and {:.0f} s"),
    ("docs/reproducing.md", "each run's `wall_s`, add up to 709 s", R + "bench_sweep.json",
     lambda d: sum(r["wall_s"] for r in d["runs"] if "same_run_as" not in r), "up to {:.0f} s"),
    ("docs/reproducing.md", "`pip install --no-deps torchattacks==3.5.1`) | 315 s on 2 cores |",
     R + "batching/results.json", _wall, "| {:.0f} s on"),
    ("docs/reproducing.md", "--out experiments/results/sweep_sb3_quick` | 36 s, regenerated",
     R + "sweep_sb3_quick/results.json", _wall, "| {:.0f} s,"),
    ("docs/reproducing.md", "| 80 / 684 / 19 / 20 / 35 / 14 s (each file's `wall_s`;",
     tuple(R + f"scenarios/evaluate_{i}.json" for i in (
         "highway-fast-v0", "highway-v0", "merge-v0", "roundabout-v0", "exit-v0", "u-turn-v0")),
     _walls, "| {} / {} / {} / {} / {} / {} s"),
    ("docs/reproducing.md", "--out experiments/results/sweep_highway_v0_quick` | 81 s,",
     R + "sweep_highway_v0_quick/results.json", _wall, "| {:.0f} s,"),
    ("docs/reproducing.md", "--out experiments/results/sweep_merge_quick` | 459 s (`meta.wall_s`;",
     R + "sweep_merge_quick/results.json", _wall, "| {:.0f} s"),
    ("docs/reproducing.md", "`meta.wall_s` of `parity.json`: highway-env 542 s, envpool 9 s)",
     R + "parity_highway_v0/parity.json",
     lambda d: (d["meta"]["wall_s"]["agent/highway-env"], d["meta"]["wall_s"]["agent/envpool"]),
     "highway-env {:.0f} s, envpool {:.0f} s"),
    ("docs/reproducing.md", ("| 343 / 220 s (`meta.wall_s`), 2 cores shared with a training run; "
                             "the evaluations 8 and 4 s (their `wall_s`)"),
     tuple(R + f"crop/{f}" for f in ("sweep_nat/results.json", "sweep_radial_last/results.json",
                                     "evaluate_nat_own30.json",
                                     "evaluate_radial_last_own30.json")),
     _walls, ("| {} / {} s (`meta.wall_s`), 2 cores shared with a training run; the evaluations "
              "{} and {} s")),
    ("docs/reproducing.md", "| training 452 s / 1145 s (43 updates",
     (R + "scenario_agents/training/hw_ft1_log.jsonl",
      R + "scenario_agents/training/merge_ft1_log.jsonl"),
     _last_walls, "| training {:.0f} s / {:.0f} s"),
    ("docs/reproducing.md", ("evaluations 8 / 95 / 78 s (`evaluate_*.json`'s `wall_s`); sweeps "
                             "46 / 328 / 312 s (`meta.wall_s`); `_ext` stages ~650 + 840 s, its "
                             "evaluation 110 s, sweep 297 s"), SCENARIO_AGENTS, _walls,
     ("evaluations {} / {} / {} s (`evaluate_*.json`'s `wall_s`); sweeps {} / {} / {} s "
      "(`meta.wall_s`); `_ext` stages ~650 + 840 s, its evaluation {} s, sweep {} s")),
    ("docs/reproducing.md", "| 2 s, 189 s (the evaluations' `wall_s`)",
     (R + "robust/evaluate_envpool.json", R + "robust/evaluate_highway_env.json"), _walls,
     "| {} s, {} s"),
    ("docs/reproducing.md", "in 145, 355, 296, 275 and 290 s (`meta.wall_s`) on 2 shared cores",
     tuple(R + f"robust/{f}/results.json" for f in (
         "sweep", "sweep_s100", "shipped_sweep_s100", "robust_sweep_rel100",
         "shipped_sweep_rel100")),
     _walls, "in {}, {}, {}, {} and {} s"),
    ("docs/reproducing.md", "| 169 s (`meta.wall_s`), regenerated", R + "alpha_abs/results.json",
     _wall, "| {:.0f} s"),
    ("docs/reproducing.md", "--relative-step --out experiments/results/alpha_rel` | 191 s,",
     R + "alpha_rel/results.json", _wall, "| {:.0f} s,"),
    ("docs/reproducing.md", "--out experiments/results/adaptive` | 2514 s (2 cores",
     ADAPTIVE[0], _wall, "| {:.0f} s"),
    ("docs/reproducing.md", "--out experiments/results/adaptive_fine` | 991 s (2 cores",
     R + "adaptive_fine/results.json", _wall, "| {:.0f} s"),
    ("docs/reproducing.md", "`meta.wall_s` is the last resumed invocation's 25 s",
     R + "defences/results.json", _wall, "invocation's {:.0f} s"),
    ("docs/reproducing.md", ("then a resumed run of 25 s that added the noise-control runs "
                             "(`meta.wall_s`)"), R + "defences_noise/results.json", _wall,
     "run of {:.0f} s"),
    ("docs/reproducing.md", ("| highway-env 934 / 843 / 454 / 1206 s for SLOWER / IDLE / random "
                             "/ agent; envpool 1–7 s each (`meta.wall_s` of `parity.json`)"),
     R + "parity/parity.json",
     lambda d: (*[d["meta"]["wall_s"][f"{p}/highway-env"] for p in PARITY_POLICIES],
                _span([d["meta"]["wall_s"][f"{p}/envpool"] for p in PARITY_POLICIES], scale=1)),
     ("highway-env {:.0f} / {:.0f} / {:.0f} / {:.0f} s for SLOWER / IDLE / random / agent; "
      "envpool {} s each")),
]
"""Numbers of docs/ read from committed files (results.md, defences.md, executors.md,
benchmarks.md, sb3.md, parity.md, reproducing.md). docs/shield.md and the shield's lines are
not in it yet."""


def _value_text(files, read, fmt) -> str:
    data = [_load(f) for f in files] if isinstance(files, tuple) else _load(files)
    value = read(data)
    return fmt.format(*value) if isinstance(value, tuple) else fmt.format(value)


def _check_cited(doc, snippet, files, read, fmt):
    text = _squash((ROOT / doc).read_text(encoding="utf-8"))
    snippet = _squash(snippet)
    assert snippet in text, f"{doc} no longer reads {snippet!r}: update the table"
    want = _squash(_value_text(files, read, fmt))
    assert want in snippet, (f"{doc}: {snippet!r} should read {want!r}, what {files} holds "
                             "(a number drifted from its file)")


@pytest.mark.parametrize("snippet, files, read, fmt", HEADLINE,
                         ids=[s[:40] for s, *_ in HEADLINE])
def test_readme_headline_numbers_match_their_files(snippet, files, read, fmt):
    _check_cited("README.md", snippet, files, read, fmt)


@pytest.mark.parametrize("doc, snippet, files, read, fmt", CITED,
                         ids=[f"{doc}:{snippet[:40]}" for doc, snippet, *_ in CITED])
def test_cited_numbers_match_their_files(doc, snippet, files, read, fmt):
    _check_cited(doc, snippet, files, read, fmt)


_NUMBER = re.compile(r"(?<![\w.])\d+(?:\.\d+)?")


def _headline_text() -> str:
    """The README's 'Headline results' without its images and link targets."""
    text = README.read_text(encoding="utf-8").split("## Headline results", 1)[1]
    text = text.split("\n## ", 1)[0]
    text = re.sub(r"!\[[^\]]*\]\([^)]*\)", "", text)
    return _squash(re.sub(r"\]\([^)]*\)", "]", text))


def test_readme_headline_numbers_are_all_in_the_table():
    """Each number of the headline bullets lies in a HEADLINE snippet (so that the test above
    reads it from its file, or pins it as the key of the cell it reads) or is the paper's: a
    new headline number needs its row."""
    text = _headline_text()
    covered = [False] * len(text)
    for phrase in [_squash(s) for s, *_ in HEADLINE] + list(HEADLINE_NOT_FROM_FILES):
        for m in re.finditer(re.escape(phrase), text):
            covered[m.start():m.end()] = [True] * (m.end() - m.start())
    loose = [f"{m.group()} (…{text[max(0, m.start() - 30):m.end()]})"
             for m in _NUMBER.finditer(text) if not all(covered[m.start():m.end()])]
    assert not loose, f"README headline numbers that no HEADLINE row reads: {loose}"
