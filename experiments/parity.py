"""Backend parity study, envpool vs highway-env: ``python -m experiments.parity --help``.

Runs the same policies on the same slot seeds on both backends and writes parity.json,
PARITY.md and parity.png to --out.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from experiments.evaluate import make_actor
from jaxguard import envs, parity, rollouts

POLICIES = ("slower", "idle", "random", "agent")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.parity",
        description="Compare envpool's HighwayFast port with highway-env (the reference) on "
        "crash rate, mean speed, episode length, return and the reset-observation "
        "distribution, with 95 %% intervals. highway-env is slow: about 30-60 steps/s on 2 "
        "cores, so 1000 episodes of the 4 default policies take about 45 minutes there.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--policies", default=",".join(POLICIES),
                   help="comma-separated, from: " + ", ".join(POLICIES))
    p.add_argument("--policy", default="shipped", help="checkpoint used as 'agent'")
    p.add_argument("--episodes", type=int, default=1000, help="episodes per policy on envpool")
    p.add_argument("--highway-episodes", default="1000",
                   help="episodes per policy on highway-env: one number, or per policy as "
                   "'slower=500,idle=1000,...' (policies not named get 1000)")
    p.add_argument("--highway-envs", type=int, default=8, help="highway-env slots")
    p.add_argument("--seed", type=int, default=0, help="first slot seed (both backends)")
    p.add_argument("--out", type=Path, default=Path("experiments/results/parity"),
                   help="output folder; finished runs are cached in OUT/cache and reused")
    return p


def _cache_key(name, agent_spec, backend, n, slots, seed) -> str:
    tag = name
    if name == "agent":
        import hashlib

        from jaxguard import policy as policy_lib

        path = policy_lib.SHIPPED_POLICY if agent_spec == "shipped" else Path(agent_spec)
        tag = "agent-" + hashlib.sha256(Path(path).with_suffix(".msgpack").read_bytes()).hexdigest()[:12]
    return f"{tag}_{backend}_n{n}_slots{slots}_seed{seed}.npz"


def run(policies, agent_spec, episodes, highway_episodes, seed, highway_envs=8, progress=True,
        cache_dir: Path | None = None):
    """The study as a dict (what parity.json holds). With ``cache_dir``, each finished
    (policy, backend) run is kept there as .npz and reused by a later call, so a killed
    study loses only the run in progress."""
    if isinstance(highway_episodes, int):
        highway_episodes = {name: highway_episodes for name in policies}
    out = {"meta": {"episodes": {"envpool": episodes, "highway-env": highway_episodes},
                    "seed": seed, "agent": agent_spec, "wall_s": {}},
           "policies": {}, "reset_obs": None}
    resets = {b: [] for b in envs.BACKENDS}
    for name in policies:
        rec = {}
        for backend, n, slots in (("envpool", episodes, 64),
                                  ("highway-env", highway_episodes[name], highway_envs)):
            cached = None
            if cache_dir is not None:
                cached = cache_dir / _cache_key(name, agent_spec, backend, n, slots, seed)
            if cached is not None and cached.exists():
                with np.load(cached, allow_pickle=False) as z:
                    rec[backend] = {k: z[k] for k in z.files if k != "wall_s"}
                    out["meta"]["wall_s"][f"{name}/{backend}"] = float(z["wall_s"])
            else:
                act, _ = make_actor(agent_spec if name == "agent" else name, seed)
                t0 = time.time()
                rec[backend] = rollouts.collect(
                    backend, act, n, seed=seed, num_envs=slots,
                    progress=f"{name} on {backend}" if progress else False)
                wall = round(time.time() - t0, 1)
                out["meta"]["wall_s"][f"{name}/{backend}"] = wall
                if cached is not None:
                    cache_dir.mkdir(parents=True, exist_ok=True)
                    tmp = cached.with_name(cached.stem + ".tmp.npz")
                    np.savez(tmp, wall_s=wall, **rec[backend])
                    tmp.replace(cached)
            resets[backend].append(rec[backend])
        cmp = parity.compare_episodes(rec["envpool"], rec["highway-env"])
        cmp["summary"] = {b: rollouts.summarize(rec[b]) for b in rec}
        out["policies"][name] = cmp
    out["reset_obs"] = parity.compare_reset_obs(parity.unique_resets(resets["envpool"]),
                                                parity.unique_resets(resets["highway-env"]))
    return out


def write_markdown(res, path: Path) -> None:
    m = res["meta"]
    lines = ["# Backend parity: envpool HighwayFast-v0 vs highway-env highway-fast-v0", "",
             (f"Same slot seeds from {m['seed']}; envpool {m['episodes']['envpool']} episodes "
              f"per policy, highway-env {m['episodes']['highway-env']}; agent = "
              f"`{m['agent']}`. Differences are envpool − highway-env with 95 % intervals "
              "(crash rate: Newcombe; means: Welch). ✓ = the interval contains 0."), "",
             "| policy | statistic | envpool | highway-env | difference [95 % CI] | |",
             "|---|---|---|---|---|---|"]
    for name, c in res["policies"].items():
        for key, scale, fmt in (("crash_rate", 100, "{:.1f} %"), ("mean_speed", 1, "{:.2f}"),
                                ("length", 1, "{:.2f}"), ("return", 1, "{:.2f}")):
            s = c[key]
            lo, hi = s["ci95"]
            lines.append(f"| {name} | {key} | {fmt.format(scale * s['fast'])} | "
                         f"{fmt.format(scale * s['ref'])} | {scale * s['diff']:+.2f} "
                         f"[{scale * lo:+.2f}, {scale * hi:+.2f}] | {'✓' if s['agree'] else '✗'} |")
    lines += ["", "Wall time (s): " + ", ".join(f"{k} {v}" for k, v in m["wall_s"].items()), "",
              "## Observation features at reset (each seeded scene once)", "",
              "| row | feature | envpool mean | highway-env mean | difference [95 % CI] | KS | KS p |",
              "|---|---|---|---|---|---|---|"]
    for r in res["reset_obs"]:
        lo, hi = r["ci95"]
        lines.append(f"| {r['row']} | {r['feature']} | {r['fast_mean']:.4f} | {r['ref_mean']:.4f} | "
                     f"{r['diff']:+.4f} [{lo:+.4f}, {hi:+.4f}] | {r['ks']:.3f} | {r['ks_p']:.3g} |")
    n_bad = sum(not r["agree"] for r in res["reset_obs"])
    lines += ["", (f"{n_bad} of {len(res['reset_obs'])} reset features have a mean-difference "
                   "interval excluding 0 (about 1 is expected by chance at 95 %).")]
    path.write_text("\n".join(lines) + "\n")


def plot(res, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(res["policies"])
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.5))
    for ax, key, label in zip(axes, ("crash_rate", "mean_speed", "length"),
                              ("crash rate", "mean speed (m/s)", "episode length (steps)")):
        for j, (b, tag) in enumerate((("envpool", "fast"), ("highway-env", "ref"))):
            vals = [res["policies"][n][key][tag] for n in names]
            if key == "crash_rate":
                ci = [res["policies"][n][key][f"{tag}_ci95"] for n in names]
            else:
                ci = [[res["policies"][n]["summary"][b][f"{key}_ci95"][0],
                       res["policies"][n]["summary"][b][f"{key}_ci95"][1]] for n in names]
            err = np.abs(np.array(ci).T - np.array(vals))
            ax.bar(np.arange(len(names)) + (j - 0.5) * 0.38, vals, 0.38, yerr=err, label=b,
                   capsize=3)
        ax.set_xticks(range(len(names)), names)
        ax.set_title(label)
    axes[0].legend()
    fig.suptitle("envpool vs highway-env (95 % intervals)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def parse_counts(text: str, policies) -> dict[str, int]:
    """'1000' or 'slower=500,idle=1000' -> {policy: episodes} (unnamed policies: 1000)."""
    if "=" not in text:
        counts = {p: int(text) for p in policies}
    else:
        counts = {p: 1000 for p in policies}
        for item in text.split(","):
            name, _, n = item.partition("=")
            if name.strip() not in policies:
                raise ValueError(f"policy {name.strip()!r} is not in --policies")
            counts[name.strip()] = int(n)
    bad = {p: n for p, n in counts.items() if n < 1}
    if bad:
        raise ValueError(f"episode counts must be >= 1, got {bad}")
    return counts


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    policies = [p.strip() for p in args.policies.split(",") if p.strip()]
    bad = [p for p in policies if p not in POLICIES]
    if bad or not policies:
        parser.error(f"--policies: unknown {bad or policies!r}; expected from {', '.join(POLICIES)}")
    try:
        highway_episodes = parse_counts(args.highway_episodes, policies)
    except ValueError as e:
        parser.error(f"--highway-episodes {args.highway_episodes!r}: {e}")
    for name in ("episodes", "highway_envs"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if "agent" in policies:
        try:
            make_actor(args.policy)
        except (FileNotFoundError, ValueError) as e:
            parser.error(str(e))
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        parser.error(f"--out {str(args.out)!r} cannot be created: {e}")
    res = run(policies, args.policy, args.episodes, highway_episodes, args.seed,
              args.highway_envs, cache_dir=args.out / "cache")
    tmp = args.out / "parity.json.tmp"
    tmp.write_text(json.dumps(res, indent=2) + "\n")
    tmp.replace(args.out / "parity.json")
    write_markdown(res, args.out / "PARITY.md")
    plot(res, args.out / "parity.png")
    print((args.out / "PARITY.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
