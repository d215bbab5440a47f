"""REPORT.md of the batching study (:mod:`jaxguard.studies.batching`): every part's table from
one results dict (what its results.json holds)."""

from __future__ import annotations

from pathlib import Path

from jaxguard import figures, files, tables


def write_outputs(res: dict, out: files.PathLike) -> Path:
    """results.json, batching.png and REPORT.md in ``out``, each written atomically."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files.write_json(out / "results.json", res, indent=1)
    figures.batching(res, out / "batching.png")
    files.atomic_write(out / "REPORT.md", markdown(res).encode())
    return out / "REPORT.md"


def _g(v: float) -> str:
    return f"{v:.3g}"


def markdown(res: dict) -> str:
    m, cfg = res["meta"], res["meta"]["config"]
    roof = m["roofline"]
    lines = ["# Attack batching", "",
             (f"Targeted ℓ2 PGD (Foolbox 3 semantics), {cfg['steps']} steps, α = "
              f"{cfg['step_size']:g}, ε = {cfg['eps']:g}, on the shipped policy and real driving "
              f"observations; {m['machine']['cpus']} CPU(s), measured fp32 matmul roofline "
              f"{roof['roofline_gflops']:.1f} GFLOP/s. Medians of {cfg['repeats']} calls after "
              f"a warm-up. Wall time {m['wall_s']:.0f} s."), "",
             "![throughput, the peers, chunking](batching.png)", "",
             "## Throughput against rows per call", ""]
    body = [[str(r["rows"]), _g(r["median_s"] * 1e3), _g(r["obs_steps_per_s"]),
             f"{r['gflops']:.2f}", f"{100 * r['roofline_share']:.1f}",
             (f"{r['gemm_chain_gflops']:.1f} ({100 * r['gemm_chain_share']:.0f} %)"
              if "gemm_chain_gflops" in r else tables.MISSING),
             _g(r["first_call_s"]),
             tables.MISSING if r["temp_bytes"] is None else
             f"{(r['temp_bytes'] + r['argument_bytes'] + r['output_bytes']) / 2**20:.2f}"]
            for r in res["throughput"]]
    lines += tables.markdown(["rows", "ms per call", "obs·steps/s", "GFLOP/s", "% of roofline",
                              "bare GEMMs of these shapes, GFLOP/s (PGD's share)",
                              "first call (s)", "program memory (MiB)"], body)
    lines += ["", (f"Dispatch stops mattering (throughput at 90 % of the best) from "
                   f"{res['dispatch_knee_rows']} rows per call."), "",
              "## Budgets and restarts: the batch axis against a loop", ""]
    body = [[str(r["k"]), str(r["rows"]), _g(r["eps_batch_s"]), _g(r["eps_loop_s"]),
             f"{r['eps_loop_s'] / r['eps_batch_s']:.2f}", _g(r["restarts_batch_s"]),
             _g(r["restarts_loop_s"]), _g(r["restarts_best_of_s"])] for r in res["axes"]]
    lines += tables.markdown(["K", "rows N", "K budgets, one call (s)", "a loop of K calls (s)",
                              "loop / batch", "K restarts, one call (s)", "loop (s)",
                              "BestOf, one program (s)"], body)
    lines += ["", "## The bits a row gets in batches of other sizes", "",
              ("The first M rows of a batch of M, against the same rows inside a batch of M2 "
               "(per-row keys and random starts, as the rollouts run them):"), ""]
    body = [[str(p["rows"]), str(p["inside"]), "yes" if p["same_bits"] else "no",
             f"{100 * p['success_flips']:.1f}", _g(p["max_delta_diff"])]
            for p in res["shapes"]["pairs"]]
    lines += tables.markdown(["M", "inside M2", "same bits", "success flags flipped %",
                              "largest ‖δ‖ difference"], body)
    lines += ["", "## Fixed-shape chunking", ""]
    body = [[("one batch" if r["chunk"] is None else str(r["chunk"])), str(r["rows"]),
             _g(r["median_s"] * 1e3), f"{r['cost']:.2f}",
             ", ".join(f"rows {a}–{b - 1}: {'yes' if s else 'no'}"
                       for (a, b), s in zip(r["parts"], r["same_bits_alone"]))]
            for r in res["chunking"]]
    lines += tables.markdown(["chunk C", "rows", "ms per call", "time / one batch",
                              "alone the same bits as inside"], body)
    if res.get("closed_loop"):
        lines += ["", "## In closed loop", "",
                  ("The speed attack's cells driven alone (64 rows a step) and inside the "
                   "sweep's group of its 11 budgets (704 rows), on the same episodes:"), ""]
        body = [[("one batch" if r["chunk"] is None else f"chunks of {r['chunk']}"),
                 f"{r['eps']:g}", str(r["episodes"]), str(r["end_differently"]),
                 ", ".join(r["fields_differ"]) or "none",
                 f"{100 * r['crash_rate_alone']:.1f} / {100 * r['crash_rate_in_group']:.1f}"]
                for r in res["closed_loop"]]
        lines += tables.markdown(["PGD", "ε", "episodes", "end differently",
                                  "record fields not the same bits",
                                  "crash rate % alone / in the group"], body)
    lines += ["", "## The peers, on the same rows", ""]
    body = [[str(r["rows"]), r["contender"], _g(r["median_s"]), _g(r["obs_steps_per_s"]),
             f"{r['vs_jaxguard']:.2f}", f"{100 * r['success_rate']:.1f}",
             f"{100 * r['success_agreement']:.1f}", _g(r["max_result_diff"])]
            for r in res["contenders"]]
    lines += tables.markdown(["rows", "contender", "median (s)", "obs·steps/s",
                              "time / jaxguard's", "success %", "agrees with jaxguard %",
                              "largest ‖x′ − x′_jaxguard‖"], body)
    v = m["versions"]
    lines += ["", "Versions: " + ", ".join(f"{k} {val}" for k, val in v.items() if val), ""]
    return "\n".join(lines)
