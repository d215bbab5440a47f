"""Markdown tables of the studies' results: rates in percent with their 95 % intervals.

Each function takes rows of a results file (``docs/protocol.md`` lists their keys) and returns
the table's lines, so a report can put them where it wants. A missing cell is shown as ``–``.
"""

from __future__ import annotations

from collections.abc import Sequence

MISSING = "–"


def pct(p: float) -> str:
    """A proportion as a percentage with one decimal: ``0.1234`` → ``12.3``."""
    return f"{100 * p:.1f}"


def ci(lo_hi: Sequence[float]) -> str:
    """A 95 % interval of a proportion in percent: ``[lo, hi]``."""
    lo, hi = lo_hi
    return f"[{100 * lo:.1f}, {100 * hi:.1f}]"


def pct_ci(p: float, lo_hi: Sequence[float]) -> str:
    """A proportion in percent followed by its interval: ``12.3 [8.1, 17.0]``."""
    return f"{pct(p)} {ci(lo_hi)}"


def markdown(header: Sequence[str], body: Sequence[Sequence[str]]) -> list[str]:
    """A markdown table: the header row, the rule, one line per body row."""
    return (["| " + " | ".join(header) + " |", "|---|" + "---|" * (len(header) - 1)]
            + ["| " + " | ".join(row) + " |" for row in body])


def eps_header(eps: Sequence[float]) -> list[str]:
    return [f"ε = {e:g}" for e in eps]


def crash_table(rows: Sequence[dict], attacks: Sequence[str], eps: Sequence[float]) -> list[str]:
    """Crash rate % [Wilson 95 %] per attack (rows) and ε (columns). ``rows``: results.json
    ``crash_rate``."""
    cells = {(r["attack"], r["eps"]): r for r in rows}

    def cell(a, e):
        r = cells.get((a, float(e)))
        return MISSING if r is None else pct_ci(r["rate"], r["ci95"])

    return markdown(["attack", *eps_header(eps)],
                    [[a, *(cell(a, e) for e in eps)] for a in attacks])


def auc_table(rows: Sequence[dict], eps: float, attacks: Sequence[str]) -> list[str]:
    """The paper's Table 1: AUC per detector (rows) and attack (columns) at one ε. ``rows``:
    results.json ``detection``."""
    cells = {(r["detector"], r["attack"]): r for r in rows if r["eps"] == eps}
    dets = dict.fromkeys(r["detector"] for r in rows)
    return markdown(["detector", *attacks], [
        [d, *(f"{cells[(d, a)]['auc']:.3f}" if (d, a) in cells else MISSING for a in attacks)]
        for d in dets])


def detection_table(rows: Sequence[dict], eps: float, attacks: Sequence[str],
                    fprs: Sequence[float]) -> list[str]:
    """Table 1 with the TPR at each FPR: per detector, the AUC of every attack, then the TPR of
    every attack at every FPR, at one ε. ``rows``: results.json ``detection``."""
    cell = {(r["detector"], r["attack"]): r for r in rows if r["eps"] == eps}
    dets = dict.fromkeys(r["detector"] for r in rows)
    header = ["detector", *(f"{a} AUC" for a in attacks),
              *(f"{a} TPR@{f:g}" for a in attacks for f in fprs)]
    body = []
    for d in dets:
        row = [f"{cell[(d, a)]['auc']:.3f}" if (d, a) in cell else MISSING for a in attacks]
        row += [f"{cell[(d, a)]['tpr_at_fpr'][f'{f:g}']:.2f}" if (d, a) in cell else MISSING
                for a in attacks for f in fprs]
        body.append([d, *row])
    return markdown(header, body)


def guarded_table(rows: Sequence[dict], attacks: Sequence[str],
                  eps: Sequence[float]) -> list[str]:
    """Crash rate % without → with the guard per attack (rows) and ε (columns), for the rows of
    one detector at one FPR. ``rows``: results.json ``guarded``."""
    cells = {(r["attack"], r["eps"]): r for r in rows}
    return markdown(["attack", *eps_header(eps)], [
        [a, *(f"{pct(cells[(a, float(e))]['crash_rate_unguarded'])} → "
              f"{pct(cells[(a, float(e))]['crash_rate'])}" for e in eps)] for a in attacks])
