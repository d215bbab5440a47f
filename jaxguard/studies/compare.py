"""Two runs of one study, cell by cell, against the first run's intervals: after a change that
should move numbers only in round-off (a kernel, a chunk size, another machine), is every rate
of the new run inside the old run's 95 % interval? (``python -m experiments.compare_runs``; an exact comparison is a file-by-file diff of the
two folders.)

Read from the sweep's results.json: the crash rate of every cell (and of the noise control), the
guarded crash and stop rates of every guard rule and cell, the breaking point's ε50 on the curve
and crash rates, its own guarded rows; the detection AUCs (which carry no interval) by their
largest change.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

# (section, the fields that name a row, [(rate, its interval)])
SECTIONS: tuple[tuple[str, tuple[str, ...], tuple[tuple[str, str], ...]], ...] = (
    ("crash_rate", ("attack", "eps"), (("rate", "ci95"),)),
    ("noise_control", ("attack", "eps"), (("rate", "ci95"),)),
    ("guarded", ("detector", "calibration", "target", "attack", "eps"),
     (("crash_rate", "crash_rate_ci95"), ("stop_rate", "stop_rate_ci95"))),
    ("breaking_point", ("attack",),
     (("eps50_interp", "eps50_interp_ci95"), ("crash_rate", "ci95"), ("crash_rate_x2", "ci95_x2"))),
)
GUARDED = (("crash_rate", "crash_rate_ci95"), ("stop_rate", "stop_rate_ci95"))


def _rows(res: Mapping) -> list[tuple[tuple, dict, tuple[tuple[str, str], ...]]]:
    """Every (name, row, rate fields) of a results dict, the breaking point's guarded rows
    included (named by their attack, rule and ε)."""
    out = []
    for section, keys, rates in SECTIONS:
        for r in res.get(section) or []:
            out.append(((section, *(r.get(k) for k in keys)), r, rates))
    for bp in res.get("breaking_point") or []:
        for r in bp.get("guarded") or []:
            name = ("breaking_point.guarded", bp["attack"],
                    *(r.get(k) for k in ("detector", "calibration", "target", "eps")))
            out.append((name, r, GUARDED))
    return out


def _aucs(res: Mapping) -> dict[tuple, float]:
    out = {("detection", r["detector"], r["attack"], r["eps"]): r["auc"]
           for r in res.get("detection") or [] if r.get("auc") is not None}
    for bp in res.get("breaking_point") or []:
        for r in bp.get("detection") or []:
            if r.get("auc") is not None:
                out[("breaking_point.detection", bp["attack"], r["detector"], r.get("eps"))] = \
                    r["auc"]
    return out


def within_intervals(old: Mapping, new: Mapping, slack: float = 1e-12) -> dict:
    """``{"rates", "inside", "moved", "outside": [...], "missing", "auc_max_change"}``: how many
    of the new run's rates that the old run holds with an interval lie inside it, how many
    differ at all, the ones outside (name, rate, old rate, old interval), the old rows the new
    run lacks, and the largest change of an AUC."""
    old_rows = {name: (r, rates) for name, r, rates in _rows(old)}
    seen, n, inside, moved, outside = set(), 0, 0, 0, []
    for name, r, rates in _rows(new):
        if name not in old_rows:
            continue
        seen.add(name)
        o = old_rows[name][0]
        for rate, ci in rates:
            if o.get(ci) is None or o.get(rate) is None or r.get(rate) is None:
                continue
            n += 1
            moved += r[rate] != o[rate]
            lo, hi = o[ci]
            if lo - slack <= r[rate] <= hi + slack:
                inside += 1
            else:
                outside.append({"row": list(name), "rate": rate, "new": r[rate], "old": o[rate],
                                "old_ci95": list(o[ci])})
    a_old, a_new = _aucs(old), _aucs(new)
    both = [k for k in a_new if k in a_old]
    return {"rates": n, "inside": inside, "moved": int(moved), "outside": outside,
            "missing": [list(k) for k in old_rows if k not in seen],
            "aucs": len(both),
            "auc_max_change": max((abs(a_new[k] - a_old[k]) for k in both), default=0.0)}


def summary_line(name: str, s: Mapping) -> str:
    return (f"{name}: {s['inside']}/{s['rates']} rates inside the old 95 % interval, "
            f"{s['moved']} moved; {s['aucs']} AUCs, largest change {s['auc_max_change']:.2g}"
            + (f"; {len(s['missing'])} old row(s) missing" if s["missing"] else ""))


def compare_folders(pairs: Sequence[tuple[str, Mapping, Mapping]]) -> list[dict]:
    """:func:`within_intervals` of each ``(name, old, new)``."""
    return [{"name": name, **within_intervals(old, new)} for name, old, new in pairs]
