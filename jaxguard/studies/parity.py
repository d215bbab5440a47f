"""Backend parity: do envpool's C++ port and highway-env give the same driving statistics?

For the same policy and the same slot seeds, the two backends' per-episode records are
compared on crash rate, mean speed, episode length and return (differences with 95 %
intervals), and on the distribution of every observation feature at reset (mean difference
with a 95 % interval and a two-sample KS test). The scenes are not the same draws (the
backends use different RNGs), so only the distributions can agree. ``python -m
experiments.parity`` is the command line; :func:`run` the study, :func:`write_report` its files
(parity.json, PARITY.md, parity.png).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from jaxguard import envs, files, metrics, rollouts
from jaxguard.reports import parity as report
from jaxguard.studies import cache as cache_lib

FEATURES = ("x", "y", "vx", "vy")
"""The four features of each observation row (ego first, then the four nearest cars)."""

POLICIES = ("slower", "idle", "random", "agent")
"""The policies the study can drive: three baselines and the agent (``ParityConfig.policy``)."""

DEFAULT_HIGHWAY_EPISODES = 1000
"""highway-env episodes of a policy a per-policy ``highway_episodes`` list does not name."""


@dataclass(frozen=True)
class ParityConfig:
    """Compare envpool's port of a scenario (HighwayFast by default) with highway-env (the
    reference) on crash rate, mean
    speed, episode length, return and the reset-observation distribution, with 95 % intervals.
    highway-env is slow: about 30-60 steps/s on 2 cores, so 1000 episodes of the 4 default
    policies take about 45 minutes there."""

    policies: tuple[str, ...] = POLICIES
    """comma-separated, from: slower, idle, random, agent"""
    policy: str = "shipped"
    """checkpoint used as 'agent'"""
    episodes: int = 1000
    """episodes per policy on envpool (at least 2: an interval needs two)"""
    highway_episodes: int | str = "1000"
    """episodes per policy on highway-env: one number, or per policy as
    'slower=500,idle=1000,...' (policies not named get 1000)"""
    highway_envs: int = 8
    """highway-env slots"""
    seed: int = 0
    """first slot seed (both backends)"""
    env_id: str = "highway-fast-v0"
    """the scenario, one envpool has ported: highway-fast-v0 (jaxguard's, 40-step episodes) or
    highway-v0 (4 lanes, 50 vehicles, 15 Hz)"""
    out: Path = Path("experiments/results/parity")
    """output folder; finished runs are cached in OUT/cache and reused"""

    def __post_init__(self):
        object.__setattr__(self, "policies", tuple(str(p) for p in self.policies))
        object.__setattr__(self, "out", Path(self.out))
        bad = [p for p in self.policies if p not in POLICIES]
        if bad or not self.policies:
            raise ValueError(f"--policies: unknown {bad or list(self.policies)!r}; expected from "
                             f"{', '.join(POLICIES)}")
        try:
            parse_counts(str(self.highway_episodes), self.policies)
        except ValueError as e:
            raise ValueError(f"--highway-episodes {str(self.highway_episodes)!r}: {e}") from None
        if self.episodes < 2:
            raise ValueError(f"--episodes must be >= 2, got {self.episodes}")
        if self.highway_envs < 1:
            raise ValueError(f"--highway-envs must be >= 1, got {self.highway_envs}")
        if self.env_id not in envs.ENVPOOL_IDS:
            raise ValueError(f"--env-id must be a scenario envpool has ported "
                             f"({', '.join(envs.ENVPOOL_IDS)}), got {self.env_id!r}")

    @property
    def scenario(self) -> envs.Scenario:
        return envs.scenario(self.env_id)

    @property
    def highway_counts(self) -> dict[str, int]:
        """highway-env episodes per policy (see :func:`parse_counts`)."""
        return parse_counts(str(self.highway_episodes), self.policies)


def parse_counts(text: str, policies) -> dict[str, int]:
    """'1000' or 'slower=500,idle=1000' -> {policy: episodes} (unnamed policies: 1000). Every
    count must be at least 2: a 95 % interval of a mean needs two episodes."""
    if "=" not in text:
        counts = {p: int(text) for p in policies}
    else:
        counts = {p: DEFAULT_HIGHWAY_EPISODES for p in policies}
        for item in text.split(","):
            name, _, n = item.partition("=")
            if name.strip() not in policies:
                raise ValueError(f"policy {name.strip()!r} is not in --policies")
            counts[name.strip()] = int(n)
    bad = {p: n for p, n in counts.items() if n < 2}
    if bad:
        raise ValueError(f"episode counts must be >= 2 (an interval needs two episodes), "
                         f"got {bad}")
    return counts


# --------------------------------------------------------------------------- comparisons


def compare_episodes(fast: dict[str, np.ndarray], ref: dict[str, np.ndarray]) -> dict[str, Any]:
    """Differences fast − ref of crash rate, mean speed, length and return, with 95 % CIs.
    ``agree`` is True for a statistic whose interval contains 0."""
    out: dict[str, Any] = {}
    k1, n1 = int(fast["crashed"].sum()), len(fast["crashed"])
    k2, n2 = int(ref["crashed"].sum()), len(ref["crashed"])
    d, lo, hi = metrics.diff_proportions_ci(k1, n1, k2, n2)
    out["crash_rate"] = {"fast": k1 / n1, "ref": k2 / n2, "diff": d, "ci95": [lo, hi],
                         "fast_ci95": list(metrics.wilson_interval(k1, n1)),
                         "ref_ci95": list(metrics.wilson_interval(k2, n2)),
                         "agree": bool(lo <= 0 <= hi)}
    for key in ("mean_speed", "length", "return"):
        x, y = np.asarray(fast[key], float), np.asarray(ref[key], float)
        if np.ptp(np.concatenate([x, y])) == 0:  # e.g. every episode 40 steps long
            d, lo, hi = 0.0, 0.0, 0.0
        else:
            d, lo, hi = metrics.diff_means_ci(x, y)
        out[key] = {"fast": float(x.mean()), "ref": float(y.mean()), "diff": d, "ci95": [lo, hi],
                    "agree": bool(lo <= 0 <= hi)}
    out["episodes"] = {"fast": n1, "ref": n2}
    return out


def unique_resets(records: list[dict[str, np.ndarray]]) -> np.ndarray:
    """Reset observations (E, 5, 4) of the distinct scenes in several record sets.

    Episode k of a slot seeded s starts from the same scene whatever the policy (the
    simulators draw only at reset), so pooling policies would count scenes twice."""
    seen, out = set(), []
    for rec in records:
        for key, obs in zip(zip(rec["seed"], rec["episode"]), rec["reset_obs"]):
            if key not in seen:
                seen.add(key)
                out.append(obs)
    return np.stack(out)


def compare_reset_obs(fast: np.ndarray, ref: np.ndarray) -> list[dict[str, Any]]:
    """Per observation feature (row r, feature f) at reset: means, their difference with a
    95 % interval, and the KS statistic and p-value. fast, ref: (E, 5, 4)."""
    rows = []
    for r in range(envs.OBS_SHAPE[0]):
        for f, name in enumerate(FEATURES):
            x, y = fast[:, r, f].astype(float), ref[:, r, f].astype(float)
            if np.ptp(np.concatenate([x, y])) == 0:
                d, lo, hi, ks, p = 0.0, 0.0, 0.0, 0.0, 1.0
            else:
                d, lo, hi = metrics.diff_means_ci(x, y)
                ks, p = metrics.ks_2samp(x, y)
            rows.append({"row": r, "feature": name, "fast_mean": float(x.mean()),
                         "ref_mean": float(y.mean()), "diff": d, "ci95": [lo, hi],
                         "ks": ks, "ks_p": p, "agree": bool(lo <= 0 <= hi)})
    return rows


# --------------------------------------------------------------------------- the study


def cache_key(name: str, agent_spec: str, backend: str, n: int, slots: int, seed: int,
              env_id: str = envs.ENV_ID) -> str:
    """The cache file of one (policy, backend) run; the agent is named by its checkpoint's hash,
    so a retrained policy never reuses another's records; a scenario other than jaxguard's
    highway-fast prefixes its id."""
    tag = name if env_id == envs.ENV_ID else f"{env_id}_{name}"
    if name == "agent":
        from jaxguard import policy as policy_lib

        tag = "agent-" + policy_lib.policy_sha256(agent_spec)[:12]
    return f"{tag}_{backend}_n{n}_slots{slots}_seed{seed}.npz"


def open_cache(cache_dir: files.PathLike) -> cache_lib.RunCache:
    """The study's run cache in ``cache_dir``: no identity file, for each run's stage name
    (:func:`cache_key`) says what it depends on, so that every configuration reuses the runs
    it shares with another; each stage is the run's records as flat arrays beside its
    ``wall_s`` (the layout of ``tests/data/parity_cache``, two runs of a parity cache)."""
    return cache_lib.RunCache(cache_dir, None, what="parity study")


def run(cfg: ParityConfig, *, progress: bool = True,
        cache_dir: files.PathLike | None = None) -> dict[str, Any]:
    """The study as a dict (what parity.json holds): per policy the episode comparison and
    both backends' summaries, and the reset-observation comparison over the distinct scenes.
    envpool runs 64 slots, highway-env ``cfg.highway_envs``, both seeded from ``cfg.seed``.
    With ``cache_dir``, each finished (policy, backend) run is kept there as .npz and reused by
    a later call, so a killed study loses only the run in progress."""
    highway = cfg.highway_counts
    cache = None if cache_dir is None else open_cache(cache_dir)
    scn = cfg.scenario
    out = {"meta": {"episodes": {"envpool": cfg.episodes, "highway-env": highway},
                    "seed": cfg.seed, "agent": cfg.policy, "scenario": scn.as_dict(),
                    "wall_s": {}},
           "policies": {}, "reset_obs": None}
    resets = {b: [] for b in envs.BACKENDS}
    for name in cfg.policies:
        rec = {}
        for backend, n, slots in (("envpool", cfg.episodes, 64),
                                  ("highway-env", highway[name], cfg.highway_envs)):
            stage = None
            if cache is not None:
                stage = cache_key(name, cfg.policy, backend, n, slots, cfg.seed,
                                  cfg.env_id).removesuffix(".npz")
            if stage is not None and cache.has(stage):
                rec[backend] = cache.load_arrays(stage)
                out["meta"]["wall_s"][f"{name}/{backend}"] = float(rec[backend].pop("wall_s"))
            else:
                act, _ = rollouts.make_actor(cfg.policy if name == "agent" else name, cfg.seed)
                t0 = time.time()
                rec[backend] = rollouts.collect(
                    backend, act, n, seed=cfg.seed, num_envs=slots, scenario=scn,
                    progress=f"{name} on {backend}" if progress else False)
                wall = round(time.time() - t0, 1)
                out["meta"]["wall_s"][f"{name}/{backend}"] = wall
                if stage is not None:
                    cache.save_arrays(stage, {"wall_s": wall, **rec[backend]})
            resets[backend].append(rec[backend])
        cmp = compare_episodes(rec["envpool"], rec["highway-env"])
        cmp["summary"] = {b: rollouts.summarize(rec[b]) for b in rec}
        out["policies"][name] = cmp
    out["reset_obs"] = compare_reset_obs(unique_resets(resets["envpool"]),
                                         unique_resets(resets["highway-env"]))
    return out


# --------------------------------------------------------------------------- the report


def write_report(res: dict[str, Any], out: files.PathLike) -> Path:
    """parity.json, PARITY.md and parity.png of the study's results in the folder ``out``
    (:func:`jaxguard.reports.parity.write_outputs`); returns PARITY.md's path."""
    return report.write_outputs(res, out)

