"""A policy's clean driving quality on held-out scenes: ``python -m experiments.evaluate``.

The crash rate (Wilson 95 % interval), mean speed, episode length, return and the action
histogram over greedy 40-step episodes, on either backend. The episodes are the first
``episodes`` of the evaluation seed stream (:mod:`jaxguard.seeds`): the same scenes as a
sweep's clean condition with the same ``seed`` and ``slots``. A policy whose checkpoint records
training or selection seeds in that range is refused unless ``allow_seed_overlap``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

# light imports only: highway-env's worker processes re-import the front door (spawn), and this
# one steps simulators alone (no JAX until a policy is loaded)
from jaxguard import envs, files, rollouts, seeds
from jaxguard.cli import ConfigError


@dataclass(frozen=True)
class EvaluateConfig:
    """Greedy evaluation of a policy checkpoint (or a baseline policy) with 40-step episodes,
    on the evaluation seed stream. highway-env runs about 30-60 env-steps/s on 2 cores (500
    episodes of a good policy: about 8 minutes); envpool about 20k."""

    policy: str = "shipped"
    """a .msgpack checkpoint, 'shipped', 'robust', sb3:PATH.zip (a Stable-Baselines3 agent),
    torch:PATH.pt (a described PyTorch agent), or a baseline: idle, slower, faster, random"""
    backend: str = "envpool"
    """simulator: envpool (fast C++ port) or highway-env (the reference)"""
    env_id: str | None = None
    """highway-env scenario to drive in (highway-v0, merge-v0, roundabout-v0, ...: any with the
    five meta-actions; docs/scenarios.md), given the observation the policy was trained for;
    envpool has only highway-fast-v0 and highway-v0. none: the policy's own (highway-fast-v0)"""
    env_config: str | None = None
    """highway-env config overrides, a JSON object or a .json file (top-level keys replace, as
    env.configure); an observation other than the policy's is refused, except that for an SB3
    zip it declares what the agent was trained on. none: no overrides"""
    episodes: int = envs.PAPER_EPISODES
    """episodes: the first ones of the evaluation seed stream (a sweep's clean condition)"""
    slots: int = seeds.WIDTH
    """the seed stream's width W: slot j is seeded first + j and keeps episodes j, j + W, ...
    of the stream; the same on both backends. Like the seed, it changes which episodes are
    evaluated (--envs: its old name)"""
    workers: int | None = None
    """highway-env worker processes (none: one per core); changes no number"""
    seed: int = 0
    """user seed s of the evaluation stream: slots seeded 10_000_000 + s * 1_000_000 + j
    (jaxguard.seeds)"""
    allow_seed_overlap: bool = False
    """evaluate even if the policy's checkpoint says it was trained or selected on these slot
    seeds (its scenes are then not held out)"""
    out: Path | None = None
    """also write the summary as JSON here (none: print only)"""

    def validate(self) -> EvaluateConfig:
        """Self, or a :class:`ConfigError` naming the first bad field and what is allowed."""
        if self.backend not in envs.BACKENDS:
            raise ConfigError("backend", f" must be one of {', '.join(envs.BACKENDS)}, got "
                              f"{self.backend!r}")
        for name in ("episodes", "slots", "workers"):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise ConfigError(name, f" must be >= 1, got {v}")
        try:
            self.evaluation()
        except ValueError as e:
            raise ConfigError("seed", f" / --slots: {e}") from None
        return self

    def evaluation(self) -> seeds.SeedRange:
        """The slot seeds driven: the evaluation stream of ``seed``, ``slots`` wide."""
        return seeds.stream_range("evaluation", self.seed, self.slots)


def load(cfg: EvaluateConfig):
    """``(act, label, policy config or None, scenario)`` for ``cfg.policy``, the scenario
    checked against the policy and the backend (ValueError / FileNotFoundError before any
    work)."""
    if cfg.policy in rollouts.BASELINES:
        act, label = rollouts.make_actor(cfg.policy, cfg.seed)
        scn, config = envs.scenario(cfg.env_id, envs.parse_overrides(cfg.env_config)), None
    else:
        from jaxguard.policy import load_agent

        policy, scn = load_agent(cfg.policy, cfg.env_id, cfg.env_config)
        act, label, config = (rollouts.greedy_policy(policy), files.portable_spec(cfg.policy),
                              policy.config)
    envs.check_scenario_backend(scn, cfg.backend)
    return act, label, config, scn


def run(cfg: EvaluateConfig, agent=None, *, progress: bool = True) -> dict:
    """The summary of :func:`jaxguard.rollouts.summarize` with the run's policy, backend,
    scenario, seeds and wall time; ``agent``: what :func:`load` gave for ``cfg`` (default:
    loaded here). A policy trained on the evaluated slots raises
    :class:`jaxguard.seeds.SeedOverlap` before any episode unless ``allow_seed_overlap``."""
    cfg.validate()
    act, label, config, scn = load(cfg) if agent is None else agent
    used = {"evaluation": cfg.evaluation()}
    if config is None:  # a fixed rule: it was trained on nothing
        seed_meta = {k: r.as_list() for k, r in used.items()}
    else:
        seed_meta = seeds.check_policy(config, used, allow=cfg.allow_seed_overlap)
    t0 = time.time()
    rec = rollouts.stream_episodes(cfg.backend, act, cfg.episodes, seed=used["evaluation"].first,
                                   slots=cfg.slots, workers=cfg.workers,
                                   progress="episodes" if progress else False, scenario=scn)
    s = rollouts.summarize(rec)
    s.update(policy=label, backend=cfg.backend, scenario=scn.as_dict(), seed=cfg.seed,
             slots=cfg.slots, seeds=seed_meta, wall_s=time.time() - t0)
    return s
