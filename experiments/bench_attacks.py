"""Attack benchmark (not a test): ``python -m experiments.bench_attacks --help``.

In one run, alternating so that machine load hits every contender alike:
* PGD throughput (attacked observations × PGD steps per second) of ``jaxguard.attacks.pgd_l2``
  against Foolbox 3 ``L2PGD`` on its JAX backend (``foolbox.JAXModel`` over the jitted policy,
  and over the plain policy function, which eagerpy runs op by op) and on PyTorch (the same
  weights in an equivalent ``torch.nn`` module, how the paper's stack ran; with and without
  frozen weights), on the same policy and batch (K ε × N real driving observations × 20 steps);
* the machine's fp32 matmul roofline (best of JAX and torch on a large square product), and
  the fraction of it that ``pgd_l2`` reaches (FLOPs of the MLP's forward + input-gradient pass);
* the paper-scale crash-rate sweep (3 attacks × 7 ε × 1000 episodes) wall time on envpool, and
  episodes/s of a small sweep on highway-env.
Medians of ``--repeats`` are reported; results go to JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

# the policy as a torch module, the FLOP count and the roofline: the batching study's own
from jaxguard.studies.batching import matmul_roofline, pgd_flops, torch_actor


def build_parser():
    p = argparse.ArgumentParser(prog="python -m experiments.bench_attacks", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--obs", type=int, default=1000, help="observations per PGD call")
    p.add_argument("--repeats", type=int, default=5, help="timed repeats per contender")
    p.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="torch threads")
    p.add_argument("--sweep-episodes", type=int, default=1000,
                   help="episodes per condition of the envpool sweep (0: skip)")
    p.add_argument("--highway-episodes", type=int, default=4,
                   help="episodes per condition of the highway-env sweep (0: skip)")
    p.add_argument("--full-protocol", action="store_true",
                   help="also time the whole default protocol (sweep + 11 detectors + guard)")
    p.add_argument("--no-torch", action="store_true", help="skip Foolbox-PyTorch")
    p.add_argument("--out", type=Path, default=Path("experiments/results/bench_attacks.json"))
    return p


EPS = [0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0]


def driving_batch(policy, n: int, seed: int = 0):
    """n observations from real driving (the shipped agent, 1-20 steps into episodes) and
    random target actions different from the clean ones."""
    from jaxguard import envs

    with envs.make_vec_env("envpool", n, seed) as env:
        obs = env.reset()
        rng = np.random.default_rng(seed)
        stop = rng.integers(1, 21, n)
        keep = obs.copy()
        for t in range(1, 21):
            obs, *_ = env.step(np.asarray(policy.act(obs)))
            keep[stop == t] = obs[stop == t]
    clean = np.asarray(policy.act(keep))
    target = ((clean + rng.integers(1, 5, n)) % 5).astype(np.int32)
    return keep, target


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    import foolbox as fb
    import jax
    import jax.numpy as jnp

    import jaxguard
    from jaxguard import attacked_rollouts, attacks

    policy = jaxguard.load_policy()
    obs, target = driving_batch(policy, args.obs)
    eps = np.array(EPS, np.float32)
    steps = 20
    rows = len(EPS) * args.obs
    # pgd_l2 skips ε = 0 (the result is exactly x), so the FLOPs it executes count the ε > 0 rows
    flops = pgd_flops(policy.hidden_size, sum(e > 0 for e in EPS) * args.obs, steps)

    def ours():
        return attacks.pgd_l2(policy.logits, obs, target, eps, key=jax.random.PRNGKey(0)
                              ).block_until_ready()

    fb_attack = fb.attacks.L2PGD(steps=steps, abs_stepsize=0.1, random_start=True)
    jmodel = fb.JAXModel(jax.jit(policy.logits), bounds=(-1.0, 1.0))
    jx, jt = jnp.asarray(obs), jnp.asarray(target)

    def fb_jax():
        _, clipped, _ = fb_attack(jmodel, jx, fb.criteria.TargetedMisclassification(jt),
                                  epsilons=EPS)
        clipped[-1].block_until_ready()

    # Foolbox-JAX twice: the model as a user writes it (``policy.logits``, run op by op by
    # eagerpy) and the strongest setting, the model function itself jitted.
    emodel = fb.JAXModel(policy.logits, bounds=(-1.0, 1.0))

    def fb_jax_eager():
        _, clipped, _ = fb_attack(emodel, jx, fb.criteria.TargetedMisclassification(jt),
                                  epsilons=EPS)
        clipped[-1].block_until_ready()

    contenders = {"jaxguard": ours, "foolbox_jax": fb_jax, "foolbox_jax_eager": fb_jax_eager}
    if not args.no_torch:
        try:
            import torch
        except ImportError:
            raise SystemExit("torch is not installed: pip install -e '.[bench]' (torch==2.13.0, "
                             "CPU), or pass --no-torch to skip the Foolbox-PyTorch contender"
                             ) from None

        torch.set_num_threads(args.threads)
        tx, tt = torch.from_numpy(obs), torch.from_numpy(target).long()
        for freeze in (False, True):
            tmodel = fb.PyTorchModel(torch_actor(policy, freeze), bounds=(-1.0, 1.0))

            def fb_torch(m=tmodel):
                fb_attack(m, tx, fb.criteria.TargetedMisclassification(tt), epsilons=EPS)

            contenders["foolbox_torch" + ("_frozen" if freeze else "")] = fb_torch
    for f in contenders.values():  # compile / warm up
        f()
    times = {k: [] for k in contenders}
    for _ in range(args.repeats):
        for name, f in contenders.items():
            t0 = time.perf_counter()
            f()
            times[name].append(time.perf_counter() - t0)
    roof = matmul_roofline(args.repeats)  # torch's threads: set above, when it runs
    med = {k: float(np.median(v)) for k, v in times.items()}
    pgd = {
        "batch": {"eps": EPS, "obs": args.obs, "steps": steps, "rows": rows,
                  "step_size": 0.1, "random_start": True},
        "median_s": med,
        "all_s": times,
        "obs_steps_per_s": {k: rows * steps / v for k, v in med.items()},
        "speedup_vs": {k: med[k] / med["jaxguard"] for k in med if k != "jaxguard"},
        "flops_per_call": flops,
        "flops_note": "forward + input-gradient FLOPs of the eps > 0 runs that pgd_l2 executes",
        "jaxguard_gflops": flops / med["jaxguard"] / 1e9,
        "roofline": roof,
        "fraction_of_roofline": flops / med["jaxguard"] / 1e9 / roof["roofline_gflops"],
    }
    print(json.dumps({k: pgd[k] for k in ("median_s", "speedup_vs", "jaxguard_gflops",
                                         "fraction_of_roofline")}, indent=1), file=sys.stderr)
    out = {"machine": {"cpus": os.cpu_count(), "platform": platform.platform()}, "pgd": pgd}
    if args.sweep_episodes:
        import tempfile

        from jaxguard import detectors, files
        from jaxguard.policy import SHIPPED_POLICY
        from jaxguard.studies import sweep

        sha = files.sha256(SHIPPED_POLICY)
        runs = {"sweep_envpool": {"detectors": (), "guard_detectors": ()}}
        if args.full_protocol:
            runs["protocol_envpool"] = {"detectors": tuple(detectors.NAMES),
                                            "guard_detectors": ("OCSVM",)}
        for label, kw in runs.items():
            cfg = sweep.SweepConfig(policy_sha256=sha, episodes=args.sweep_episodes, **kw)
            with tempfile.TemporaryDirectory() as tmp:
                t0 = time.perf_counter()
                res = sweep.run(cfg, policy, Path(tmp), progress=False)
                wall = time.perf_counter() - t0
            n_ep = sum(r["episodes"] for r in res["crash_rate"] if r["same_as"] is None)
            out[label] = {"episodes_per_condition": args.sweep_episodes, "wall_s": wall,
                          "episodes_per_s": n_ep / wall,
                          "stage_wall_s": res["meta"]["stage_wall_s"]}
            print(label, out[label], file=sys.stderr)
    if args.highway_episodes:
        conds = attacked_rollouts.sweep_conditions(["brake", "speed", "lane_change"], [3.0])
        t0 = time.perf_counter()
        recs = attacked_rollouts.run_conditions(policy, conds, args.highway_episodes,
                                                backend="highway-env", slots=2)
        wall = time.perf_counter() - t0
        n_ep = sum(len(r["crashed"]) for r in recs)
        out["sweep_highway_env"] = {"conditions": len(conds), "episodes_per_condition":
                                    args.highway_episodes, "wall_s": wall,
                                    "episodes_per_s": n_ep / wall,
                                    "env_steps": int(sum(r["length"].sum() for r in recs))}
        print(out["sweep_highway_env"], file=sys.stderr)
    from jaxguard import files

    args.out.parent.mkdir(parents=True, exist_ok=True)
    files.write_json(args.out, out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
