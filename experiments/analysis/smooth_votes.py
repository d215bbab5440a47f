"""Where the uncertified steps come from (exploration on the selection stream, not held out).

For each policy: the states of 64 greedy drives x 39 steps on the selection seeds (the training's
greedy-evaluation scenes), every action's vote count over n = 1024 draws of the smoothing noise
(sigma = 0.5 m and m/s, perception), and from them the share of states certified at r when the
certificate is of one action ("actions") or of a class of actions (a partition: "lateral" is the
car's lane decision, {LANE_LEFT}, {LANE_RIGHT}, {IDLE, FASTER, SLOWER}), with the top class's
count bounded by Clopper-Pearson at 1 - 1e-3 (the same n draws pick and count: an exploration,
not CERTIFY); and which two actions compete at the states not certified at 0.5.

    python -m experiments.analysis.smooth_votes shipped \
        experiments/results/smooth_base/policy_k3.msgpack experiments/results/smooth_base/policy_k6.msgpack
"""

import collections
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import jaxguard
from jaxguard import envs, smoothing, threats

PARTS = {"actions": [[0], [1], [2], [3], [4]], "lateral": [[0], [2], [1, 3, 4]],
         "lateral+faster": [[0], [2], [3], [1, 4]], "lateral+slower": [[0], [2], [4], [1, 3]]}
SIGMA, N, BETA = 0.5, 1024, 1e-3
OUT = Path(__file__).resolve().parents[1] / "results" / "smooth_base" / "votes_analysis.json"
"""Where it writes (the committed file docs/defences.md cites)."""


def states(pol, slots=64, steps=39):
    with envs.make_vec_env("envpool", slots, 2**30) as env:
        obs, seen = env.reset(), []
        for _ in range(steps):
            seen.append(obs)
            obs, *_ = env.step(np.asarray(pol.act(jnp.asarray(obs))))
    return np.concatenate(seen)


def radius(counts):
    return smoothing.certified_radius(smoothing.clopper_pearson_lower(counts, N, BETA), SIGMA)


def main(paths=None):
    paths = sys.argv[1:] if paths is None else list(paths)
    geo, names, rows = threats.get("perception").geometry(), envs.ACTIONS, []
    for path in paths:
        pol = jaxguard.load_policy(path)
        x = jnp.asarray(states(pol))
        c = np.asarray(smoothing.vote_counts(pol, x, jax.random.PRNGKey(1), SIGMA, N, geo),
                       np.int64)
        greedy = np.asarray(pol.act(x))
        row = {"policy": path, "states": len(c)}
        for name, part in PARTS.items():
            r = radius(np.stack([c[:, g].sum(1) for g in part], 1).max(1))
            row[name] = {f"cert@{b}": round(float((r >= b).mean()), 4) for b in (0.1, 0.5, 1.0)}
        order = np.argsort(-c, 1)
        bad = np.where(radius(c.max(1)) < 0.5)[0]
        pairs = collections.Counter("/".join(sorted((names[order[i, 0]], names[order[i, 1]])))
                                    for i in bad)
        row["pairs_uncertified@0.5"] = dict(pairs.most_common(8))
        row["greedy_share"] = {names[a]: round(float((greedy == a).mean()), 3) for a in range(5)}
        rows.append(row)
    OUT.write_text(json.dumps(rows, indent=1) + "\n")
    print(OUT)


if __name__ == "__main__":
    main()
