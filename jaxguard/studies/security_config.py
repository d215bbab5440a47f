"""The security study's configuration (:mod:`jaxguard.studies.security`): every field a flag
of ``python -m experiments.adaptive``, its defaults the study's protocol, its checks
(:func:`validate`) run on construction, before any work."""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

from jaxguard import attackers, attacks, calibration, detectors, envs, files, threats
from jaxguard.studies import pipeline
from jaxguard.studies.pipeline import ConfigError

OLD_GRID_FLAGS = ("--eps 0,0.5,1,1.5,2,3,4,6 --no-relative-step --step-size 0.1 "
                  "--closed-loop-eps 1,2,3 --convergence-eps 1,3")
"""The flags that give back the study's earlier defaults (the coarse grid and the absolute step
α = 0.1 of the adaptive attackers): what experiments/results/adaptive/ was run with
(docs/reproducing.md)."""


@dataclass(frozen=True)
class SecurityConfig:
    """Does the detector survive an attacker who knows it? Clean driving states (one random
    step of each clean episode of the evaluation seed stream) are attacked towards each
    attack's target action; success = the agent takes the target AND the guard (score > rho at
    per-step --fpr, set on the calibration stream's clean drives) stays silent. Attackers:
    'plain' (the paper's PGD: 20 steps, absolute alpha 0.1, detector-blind), 'plain100' (100
    steps),
    'adaptive_ce' (min CE + lambda * (s - rho) / sigma, last iterate), 'adaptive' (the hinge
    form of the same loss, each row stops at its first success: the attacker to quote), both
    keeping per row the first lambda of --lams and the first of --restarts that wins (restart 0
    from x, the others from random points of the ball), 'features' (match the nearest
    clean hidden state whose action is the target, + CE). Convergence: 'adaptive' at the most
    successful single lambda with 1x, 2x and 4x the steps and restarts at --convergence-eps.
    Noise rows: the guard's alarm rate on Gaussian noise of norm eps. Closed loop: the guarded
    agent driving under the plain and the adaptive attacker (the open loop's, at one lambda, its
    steps and restarts included), one run per guard, the guard
    calibrated per episode (--closed-loop-alpha: the chance that it stops a clean drive).
    Breaking point: per detector and attacker eps50, the smallest budget of --eps where the
    success exceeds one half, beside the bare policy's (the plain attacker's target rate).
    The eight default detectors took 42 minutes on 2 shared cores on the earlier coarse grid;
    --detectors KNN,OCSVM on the fine grid 27 minutes, a third of it the closed loop's
    adaptive runs."""

    QUICK: ClassVar[dict] = {
        "detectors": ("KNN", "OCSVM"), "eps": (0.0, 0.02, 0.1, 1.0), "rows": 32,
        "clean_episodes": 100, "train_samples": 100, "calibration_episodes": 100, "steps": 40,
        "closed_loop_episodes": 16, "closed_loop_eps": (0.05,), "convergence_eps": (0.1,)}
    """``--quick``: every attacker, stage and the closed loop on two detectors, four budgets
    and fewer states and drives (flags given win); its budgets are the threat model's
    (:meth:`quick`)."""

    WORLD: ClassVar[dict] = {"eps": pipeline.WORLD_EPS, "closed_loop_eps": (0.5, 1.0, 2.0),
                             "convergence_eps": (1.0, 5.0)}
    """The budgets under a threat model in metres and m/s (``--threat``): the world grid, the
    closed loop around the sweep's breaking points under ``perception`` (1.1 m for speed,
    1.7 m for lane_change) and a convergence check at 1 and 5."""
    WORLD_QUICK: ClassVar[dict] = {"eps": (0.0, 0.5, 2.0, 10.0), "closed_loop_eps": (1.0,),
                                   "convergence_eps": (2.0,)}

    @classmethod
    def quick(cls, threat: str = "paper") -> dict:
        """:data:`QUICK` with the budgets of the threat model ``threat``."""
        world = threat in threats.THREATS and threats.get(threat).world
        return {**cls.QUICK, **(cls.WORLD_QUICK if world else {})}

    policy: str = "shipped"
    """policy checkpoint, 'shipped', sb3:PATH.zip (a Stable-Baselines3 agent) or torch:PATH.pt
    (a described PyTorch agent)"""
    detectors: tuple[str, ...] = ("ABOD", "CBLOF", "KNN", "AvgKNN", "LOF", "MCD", "OCSVM", "PCA")
    """detectors to attack: any with a differentiable jax score (jaxguard.detectors.DIFFERENTIABLE)
    or a surrogate (SURROGATE). FeatureBagging's gradient steps cost ten LOFs (about 15 minutes
    with --rows 50 --eps 0.5,1,2,3), IForest's surrogate about as much, so they are left out
    unless named. HBOS and IForest are step functions of the input with no gradient: the attacks
    follow a smooth surrogate of their score (soft bins; soft tree splits) and success is judged
    by the real score"""
    surrogate_temperature: float = 0.1
    """temperature of the HBOS/IForest surrogates (HBOS: x bin width; IForest: in standardised
    feature units); smaller = closer to the real score, less informative gradient"""
    threat: str = "paper"
    """threat model (jaxguard.threats): which rows and features every attacker may touch and
    the units of the budgets. paper: l2 over all 20 normalised entries; perception: the other
    vehicles' x, y, vx, vy in metres and m/s; localisation: the ego's own"""
    eps: tuple[float, ...] | None = None
    """budgets in the threat model's units. none: under paper the fine grid of the operating
    points 0,0.01,0.02,0.05,0.1,0.2,0.5,1,3 (the agent breaks near 0.02), in world units
    0,0.1,0.2,0.5,1,2,3,5,10; each detector's eps50 (the smallest budget where an attacker
    succeeds on over half the rows) is read off it. The earlier coarse grid: --eps
    0,0.5,1,1.5,2,3,4,6 --no-relative-step --step-size 0.1"""
    attacks: tuple[str, ...] = ("brake", "speed", "lane_change")
    """target schedules"""
    rows: int = 100
    """attacked states per attack"""
    clean_episodes: int = 300
    """clean episodes of the evaluation seed stream, one uniformly random step of each: the
    candidate attack states (--rows per attack are drawn among them)"""
    train_samples: int = 500
    """clean episodes of the detector_fit seed stream, one random step of each: the detectors'
    training states"""
    calibration_episodes: int = 400
    """clean episodes of the calibration seed stream, every step scored: they set rho at --fpr
    (and sigma) for the open-loop curves, and the closed-loop guard's rho at
    --closed-loop-alpha"""
    fpr: float = 0.01
    """per-step FPR that sets rho of the open-loop curves (needs 10/fpr calibration steps)"""
    lams: tuple[float, ...] = (0.03, 0.3, 3.0)
    """lambda values of the adaptive attack"""
    steps: int = 100
    """steps of the adaptive attacks"""
    restarts: int = 2
    """runs per lambda of the adaptive attackers and feature matching, each row keeping the
    first that wins: restart 0 from x, the others from random points of the ball"""
    step_size: float = 0.05
    """step alpha of the adaptive attacks: alpha * eps with --relative-step, else absolute
    (steps * step = travel)"""
    relative_step: bool = True
    """the adaptive attacks' step is step_size * eps (100 steps of 0.05 eps travel 5 eps at
    every budget). An absolute step (--no-relative-step, the earlier --step-size 0.1) is 10x the
    ball at eps 0.01, and a hinge / first-success attack then oscillates across the boundary.
    The detector-blind 'plain' attackers keep the paper's absolute 0.1"""
    closed_loop_episodes: int = 200
    """episodes per attack x eps of the closed-loop run of the guarded agent under the plain and
    the adaptive attacker (0: skip)"""
    closed_loop_eps: tuple[float, ...] | None = None
    """budgets of the closed-loop run: around the agent's breaking point, where a guard can
    still matter. none: under paper 0.02,0.05,0.1 (speed attack: half the drives crash at
    0.02), in world units 0.5,1,2"""
    closed_loop_alpha: float = 0.05
    """the closed-loop guard's chance of stopping a clean drive: rho is split-conformal on the
    calibration drives' maximum scores (needs (1 - alpha)/alpha calibration episodes)"""
    closed_loop_detectors: tuple[str, ...] = ("all",)
    """guards of the closed-loop run, each one run of --closed-loop-episodes per attack x eps
    (comma list of --detectors, or 'all')"""
    closed_loop_lam: float | str = "auto"
    """lambda of the adaptive attacker in the closed-loop run: a number, or 'auto' = per guard,
    the lambda that won the most rows in the open-loop run"""
    convergence_eps: tuple[float, ...] | None = None
    """budgets of the convergence check (empty: skip): one small budget near the breaking
    points, where a weak attack would show, and one large. none: under paper 0.05,1, in world
    units 1,5"""
    seed: int = 0
    """user seed s of the seed streams (jaxguard.seeds: detector_fit and evaluation, each at
    base + s * 1e6), of the split and of the restarts"""
    allow_seed_overlap: bool = False
    """run even if the policy's checkpoint records training or selection seeds in the study's
    seed streams (its scenes are then not held out)"""
    executor: str = "local"
    """where the rollouts run: local (this process) or ray (each rollout a Ray task: the three
    clean stages side by side, then every closed-loop run; pip install -e ".[ray]"); changes no
    number"""
    workers: int | None = None
    """Ray workers with --executor ray (none: one per core of the local cluster)"""
    block: int | None = None
    """env slots per unit of work: each condition's slots in blocks of this many, one jitted
    call per block, each condition × block a unit an executor may run apart; the attacked
    rows' last bits depend on it, the sharding then does not. none: each rollout one batch"""
    chunk: int | None = None
    """rows per fixed chunk of every jitted step (as the sweep's --chunk): a run's records are
    then the same bits whatever shares its calls; none (the default, with which the committed
    study was made): one batch per call"""
    ray_address: str | None = None
    """address of an existing Ray cluster (e.g. auto, ray://host:10001); none: start a local
    one with --workers CPUs"""
    out: Path = Path("results/adaptive")
    """output folder; finished stages are cached in OUT/cache (a killed study started again
    with the same --out resumes from them; another configuration's folder is refused)"""

    def __post_init__(self):
        # the budgets that depend on the threat model, resolved once (an unknown name is left
        # to validate): the paper's are today's defaults, so its identity is unchanged
        world = self.threat in threats.THREATS and threats.get(self.threat).world
        paper = {"eps": pipeline.FINE_EPS, "closed_loop_eps": (0.02, 0.05, 0.1),
                 "convergence_eps": (0.05, 1.0)}
        for name, value in (self.WORLD if world else paper).items():
            if getattr(self, name) is None:
                object.__setattr__(self, name, value)
        # the command line hands tuples of the right type; Python callers may hand lists or ints
        for name in ("detectors", "attacks", "closed_loop_detectors"):
            object.__setattr__(self, name, tuple(str(v) for v in getattr(self, name)))
        for name in ("eps", "lams", "closed_loop_eps", "convergence_eps"):
            object.__setattr__(self, name, tuple(float(v) for v in getattr(self, name)))
        if isinstance(self.closed_loop_lam, str) and self.closed_loop_lam != "auto":
            try:
                object.__setattr__(self, "closed_loop_lam", float(self.closed_loop_lam))
            except ValueError:
                raise ConfigError("closed_loop_lam", f" must be a number or 'auto', got "
                                  f"{self.closed_loop_lam!r}") from None
        object.__setattr__(self, "out", Path(self.out))
        validate(self)

    def identity(self) -> dict:
        """What the study's numbers depend on, as JSON values (its run cache's identity): every
        field but where the rollouts run, the overlap permission and the folder."""
        d = files.portable_fields(dataclasses.asdict(self))
        for k in ("executor", "workers", "ray_address", "allow_seed_overlap", "out"):
            d.pop(k)
        if d["threat"] == "paper":  # as before threat models: earlier folders still resume
            d.pop("threat")
        if d["chunk"] is None:  # as before chunking: the same
            d.pop("chunk")
        return json.loads(json.dumps(d))

    @property
    def engine(self) -> dict:
        """How every rollout of the study is cut into jitted calls
        (:func:`jaxguard.attacked_rollouts.run_conditions`' ``block`` and ``chunk``)."""
        return {"block": self.block, "chunk": self.chunk}

    @property
    def scheduled(self) -> tuple[str, ...]:
        """The attacks that follow a schedule: the open loop's (its success is the target
        reached unseen); the others run in the closed loop only."""
        return tuple(a for a in self.attacks if attacks.is_targeted(a))

    @property
    def closed_loop_guards(self) -> tuple[str, ...]:
        """The guards of the closed-loop run ('all' = every detector attacked)."""
        return self.detectors if self.closed_loop_detectors == ("all",) else \
            self.closed_loop_detectors


def _surrogate(name: str) -> bool:
    """Whether the attacks follow a smooth surrogate of the detector's score (HBOS, IForest:
    piecewise constant, no gradient); read off the class, so a registered detector counts too."""
    return detectors.make(name).surrogate


def _attackable(name: str) -> bool:
    """A known detector whose score has a gradient or a surrogate (the attacks need one)."""
    try:
        det = detectors.make(name)
    except ValueError:
        return False
    return det.differentiable or det.surrogate


def validate(cfg: SecurityConfig) -> SecurityConfig:
    """``cfg`` if every value is allowed, else a :class:`~jaxguard.studies.pipeline.ConfigError`
    naming the first bad field, its value and what is allowed (raised before any work: the
    config calls it on construction)."""
    def nonempty(name: str) -> tuple:
        if not getattr(cfg, name):
            raise ConfigError(name, " is empty")
        return getattr(cfg, name)

    if cfg.threat not in threats.THREATS:
        raise ConfigError("threat", f" {cfg.threat!r}: expected one of "
                          f"{', '.join(threats.THREATS)}")

    try:  # a typo is a typo, not "not attackable"
        detectors.check_names(nonempty("detectors"))
    except ValueError as e:
        raise ConfigError("detectors", f": {e}") from None
    bad = [d for d in cfg.detectors if not _attackable(d)]
    if bad:
        allowed = detectors.DIFFERENTIABLE + detectors.SURROGATE
        raise ConfigError("detectors", f": {bad} have neither a differentiable nor a surrogate "
                          f"score; choose from {', '.join(allowed)}")
    if not cfg.surrogate_temperature > 0:
        raise ConfigError("surrogate_temperature",
                          f" must be > 0, got {cfg.surrogate_temperature}")
    if any(not math.isfinite(e) or e < 0 for e in nonempty("eps")):
        raise ConfigError("eps", f": budgets must be finite and >= 0, got {list(cfg.eps)}")
    for a in nonempty("attacks"):
        if a == "none":
            raise ConfigError("attacks", ": 'none' has no target")
        try:
            attackers.check(a)
        except (ValueError, FileNotFoundError) as e:
            raise ConfigError("attacks", f": {e}") from None
    if not any(attacks.is_targeted(a) for a in cfg.attacks):
        raise ConfigError("attacks", ": name at least one schedule (brake, speed, lane_change): "
                          "the open-loop attack states need a target")
    if not (math.isfinite(cfg.step_size) and cfg.step_size > 0):
        raise ConfigError("step_size", f" must be finite and > 0, got {cfg.step_size}")
    if any(not math.isfinite(lam) or lam < 0 for lam in nonempty("lams")):
        # a negative λ rewards a high score: that attacker seeks the alarm
        raise ConfigError("lams", f": weights must be finite and >= 0, got {list(cfg.lams)}")
    if not 0 < cfg.fpr < 1:
        raise ConfigError("fpr", f" must lie in (0, 1), got {cfg.fpr}")
    for name in ("rows", "clean_episodes", "steps", "restarts"):
        if getattr(cfg, name) < 1:
            raise ConfigError(name, f" must be >= 1, got {getattr(cfg, name)}")
    if cfg.train_samples < 2:
        raise ConfigError("train_samples", f" must be >= 2, got {cfg.train_samples}")
    # a drive lasts at most 40 steps: fewer drives than this cannot reach 10/fpr steps
    need = math.ceil(calibration.steps_needed(cfg.fpr) / envs.MAX_STEPS)
    if cfg.calibration_episodes < need:
        raise ConfigError("calibration_episodes",
                          f" {cfg.calibration_episodes}: per-step rho at --fpr {cfg.fpr:g} "
                          f"needs {calibration.MIN_SAMPLES_PER_RATE}/fpr clean steps, at least "
                          f"{need} drives of at most {envs.MAX_STEPS} steps")
    if not 0 < cfg.closed_loop_alpha < 1:
        raise ConfigError("closed_loop_alpha", f" must lie in (0, 1), got "
                          f"{cfg.closed_loop_alpha}")
    need = calibration.episodes_needed(cfg.closed_loop_alpha)
    if cfg.closed_loop_episodes and cfg.calibration_episodes < need:
        raise ConfigError("calibration_episodes",
                          f" {cfg.calibration_episodes}: the per-episode rho at "
                          f"--closed-loop-alpha {cfg.closed_loop_alpha:g} needs at least "
                          f"(1 - alpha)/alpha = {need} calibration drives")
    if any(not math.isfinite(e) or e <= 0 for e in nonempty("closed_loop_eps")):
        raise ConfigError("closed_loop_eps", f": budgets must be finite and > 0, got "
                          f"{list(cfg.closed_loop_eps)}")
    if cfg.closed_loop_episodes < 0:
        raise ConfigError("closed_loop_episodes",
                          f" must be >= 0, got {cfg.closed_loop_episodes}")
    nonempty("closed_loop_detectors")
    if cfg.closed_loop_episodes and any(d not in cfg.detectors for d in cfg.closed_loop_guards):
        raise ConfigError("closed_loop_detectors",
                          f" {','.join(cfg.closed_loop_detectors)!r}: each must be one of "
                          f"--detectors ({', '.join(cfg.detectors)})")
    if cfg.closed_loop_lam != "auto" and (not math.isfinite(cfg.closed_loop_lam)
                                          or cfg.closed_loop_lam < 0):
        raise ConfigError("closed_loop_lam",
                          f" must be finite and >= 0, got {cfg.closed_loop_lam}")
    if any(not math.isfinite(e) or e <= 0 for e in cfg.convergence_eps):
        raise ConfigError("convergence_eps", f": budgets must be finite and > 0, got "
                          f"{list(cfg.convergence_eps)}")
    pipeline.check_executor(cfg.executor, cfg.ray_address, cfg.workers, cfg.block, cfg.chunk)
    try:
        pipeline.seed_streams(cfg.seed)
    except ValueError as e:
        raise ConfigError("seed", f": {e}") from None
    return cfg
