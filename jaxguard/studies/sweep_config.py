"""The sweep's configuration (:mod:`jaxguard.studies.sweep`): every field a flag of
``python -m experiments.sweep`` with its docstring as help, the defaults the paper's protocol
(those that depend on the threat model resolved on construction), and :func:`validate`."""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import ClassVar

from jaxguard import attackers, attacks, calibration, detectors, envs, files, seeds, threats
from jaxguard.attacked_rollouts import Condition
from jaxguard.studies import operating, pipeline
from jaxguard.studies.pipeline import ConfigError

PAPER_ATTACKS = ("brake", "speed", "lane_change")


@dataclass(frozen=True)
class SweepConfig:
    """Everything the sweep's numbers depend on (its cache identity, recorded in results.json
    ``meta.config``), plus ``workers`` and ``allow_seed_overlap``, which change no number."""

    QUICK: ClassVar[dict] = {"episodes": 40, "clean_episodes": 160, "train_samples": 60,
                             "calibration_episodes": 300, "eps": pipeline.QUICK_EPS}
    """``--quick``: a small run that still shows a breaking point and both curve budgets (300
    calibration drives hold the 10 000 steps a per-step 0.1 % needs); flags given win. Its
    grid is the threat model's quick one (:meth:`quick`)."""

    @classmethod
    def quick(cls, threat: str = "paper") -> dict:
        """:data:`QUICK` under the threat model ``threat``: its grid in that model's units."""
        return {**cls.QUICK, "eps": pipeline.grid(threat, quick=True)}

    policy: str = "shipped"
    """policy checkpoint (.msgpack with its .json), 'shipped', 'robust' (SA-PPO),
    sb3:PATH.zip (a Stable-Baselines3 PPO/A2C/DQN MlpPolicy, pip install -e ".[sb3]"), or
    torch:PATH.pt (a PyTorch MLP state dict described by PATH.json, docs/loops.md)"""
    policy_sha256: str = ""
    """SHA-256 of the policy's .msgpack (or SB3 zip): names the exact weights in the cache
    identity"""
    backend: str = "envpool"
    """simulator: envpool (fast C++ port) or highway-env (the reference)"""
    env_id: str | None = None
    """highway-env scenario to drive in (highway-v0, merge-v0, roundabout-v0, ...: any with
    the five meta-actions; docs/scenarios.md), given the observation the policy was trained
    for; envpool has only highway-fast-v0 and highway-v0. none: the policy's own
    (highway-fast-v0)"""
    env_config: str | None = None
    """highway-env config overrides of the scenario, a JSON object or a .json file (top-level
    keys replace, as env.configure; e.g. {"vehicles_density": 2}); an observation other than
    the policy's is refused, except that for an SB3 zip it declares what the agent was trained
    on. none: no overrides"""
    episodes: int = envs.PAPER_EPISODES
    """episodes per attack × ε condition (the paper: 1000)"""
    clean_episodes: int = envs.PAPER_EPISODES
    """evaluated clean episodes (evaluation stream): the clean crash rate, the detection
    experiment's clean test samples (one random step of each; the paper: 1000) and the guards'
    held-out clean cost"""
    threat: str = "paper"
    """threat model (jaxguard.threats, docs/attacks.md 'Threat models'): which rows and features
    PGD may touch and the units of --eps. paper: l2 over all 20 normalised entries (the
    paper's); perception: the other vehicles' x, y, vx, vy, l2 in metres and m/s (a spoofed
    object list); localisation: the ego's own, in metres and m/s (GPS / odometry spoofing)"""
    eps: tuple[float, ...] | None = None
    """budgets (>= 0) in the threat model's units; at ε = 0 every attack is the clean run.
    none: the threat model's grid (paper: the paper's 0, 0.5, ..., 3 and the small budgets
    below it, 0.01 ... 0.2; world units: 0, 0.1, 0.2, 0.5, 1, 2, 3, 5, 10)"""
    attacks: tuple[str, ...] = PAPER_ATTACKS
    """attacks from: brake, speed, lane_change (the schedules), mad, critic, physical (the
    untargeted attacks; jaxguard.untargeted); the clean agent always runs"""
    steps: int = 20
    """PGD steps (the paper: 20)"""
    step_size: float = 0.1
    """PGD step α, in the threat model's units; absolute unless relative_step (then α·ε)"""
    noise_control: bool | None = None
    """also drive every budget > 0 under Gaussian noise of exactly that size in the threat
    model's norm and units, on the same scenes (the control: does any change of that size
    crash the car, or only a targeted one?). none: on under a threat model in world units, off
    under paper"""
    relative_step: bool | None = None
    """read α as a fraction of ε (Foolbox rel_stepsize) instead of an absolute step
    (abs_stepsize, the default reading of the paper). none: absolute under the paper's threat
    model, relative under one in world units (20 steps of 0.1·ε travel 2ε at every budget,
    where an absolute 0.1 m could not cross a 10 m ball)"""
    random_start: bool = True
    """start PGD at a uniform point of the ε-ball (Foolbox's default), not at the clean
    observation"""
    shield: float | None = None
    """the agent drives behind the action shield of this radius, in the threat model's units
    (jaxguard.shield, docs/shield.md: an action passes only if it is safe for every scene
    within the radius of what was received, else the nearest safe one): every stage's actions
    go through it, and each crash row gains the shares of steps it overrode and where no
    action was safe. The attacker is the sweep's PGD, which does not know the shield
    (python -m experiments.shield has those who do). none: no shield"""
    seed: int = 0
    """user seed s of the seed streams (jaxguard.seeds: the detectors' clean episodes from
    detector_fit, the guards' calibration episodes from calibration, the evaluated ones from
    evaluation, each at base + s * 1e6; the same slots in every condition: common random
    numbers), of PGD's random starts and of the randomised detectors"""
    slots: int = seeds.WIDTH
    """the seed streams' width W: a condition's N episodes run on W slots, slot j keeping
    episodes j, j + W, ... of the stream; the same on both backends and for any grid. Like the
    seed, it changes which episodes are evaluated"""
    detectors: tuple[str, ...] = tuple(detectors.NAMES)
    """detectors of the detection experiment (Table 1, Figure 2, AUC against ε), from
    jaxguard.detectors.NAMES (the paper's eleven; none: no detection experiment)"""
    train_samples: int = 500
    """clean episodes of the detector_fit stream whose one random step each the scaler and the
    detectors are fitted on (the paper: 500 samples)"""
    detect_eps: float = 3.0
    """the ε of Table 1 and Figure 2 (one of the budgets > 0 in eps)"""
    fprs: tuple[float, ...] = (0.01, 0.05, 0.1)
    """false-positive rates at which the detection experiment reports the TPR"""
    guard_detectors: tuple[str, ...] = ("OCSVM", "MCD", "ABOD")
    """detectors guarding the agent (Figure 3; none: no guarded agent): the paper's OCSVM and
    the two others with the best AUC at the breaking point in the default sweep of the shipped
    policy (MCD 0.60 / 0.84, ABOD 0.56 / 0.73 on speed / lane_change at their ε50; OCSVM 0.52 /
    0.57), fixed rather than picked per run, so that a run's scoring plan does not hang on its
    own detection results"""
    guard_fprs: tuple[float, ...] = (0.001, 0.01, 0.1)
    """per-step false-positive rates of the per_step calibration (the paper's rule, at 0.1): ρ
    from every step of the calibration episodes; a rate needs 10/rate steps, else it is left
    out"""
    calibration_episodes: int = 400
    """clean episodes of the calibration stream that set the guards' ρ (held out from the
    detectors' training episodes and from the evaluated ones); 400 drives of about 39 steps
    give the 10 000 steps a per-step rate of 0.001 needs"""
    calibrations: tuple[str, ...] = ("per_step", "per_episode", "cusum")
    """guard calibration modes, from: per_step (ρ at a per-step rate, guard_fprs),
    per_episode (split-conformal ρ on the calibration drives' maximum scores: a clean drive is
    stopped with probability <= alpha), cusum, window_mean (a sequential statistic of the
    scores standardised by their clean ranks, calibrated per episode in the same way),
    cusum_moments, window_mean_moments (the same, standardised by the clean mean and sd)"""
    guard_alphas: tuple[float, ...] = (0.01, 0.05, 0.1)
    """chances alpha of stopping a clean drive at which the per-episode and sequential guards
    are calibrated (alpha needs (1 - alpha)/alpha calibration episodes, else it is left out)"""
    curve_eps: tuple[float, ...] = (0.5, 3.0)
    """budgets of the operating curves (every detector, per-episode alpha swept from 0.005 to
    0.5); those not in eps are skipped"""
    render_eps: float | None = field(default=None, compare=False)
    """also render one scene per attack at this budget (python -m experiments.render: clean,
    attacked, guarded by the first guard detector at per-episode alpha 0.05) and embed the
    GIFs in REPORT.md; none: no rendering. Changes no number"""
    block: int | None = None
    """env slots per unit of work: each condition's slots run in blocks of this many, one
    jitted call per block, and an executor may run every condition × block apart (units
    small enough to spread a stage over many Ray workers); the attacked rows' last bits
    depend on it, the sharding then does not. none: each stage one batch and one unit"""
    chunk: int | None = 352
    """rows per fixed chunk of every jitted step (jaxguard.attacked_rollouts.make_step_fn): a cell's
    records are then the same bits alone, in any grid, block or executor. 352 is half the
    default grid's 704-row groups (11 budgets x 64 slots), where it costs 1.02x the attacker's
    time in one batch and 1.007x the whole sweep (docs/batching.md); a call of other rows pays
    for its padding (the world-unit grids' 512-row groups compute 704). none: one batch per
    call, whose last bits depend on what shares it"""
    workers: int | None = field(default=None, compare=False)
    """parallel workers: highway-env worker processes with --executor local (none: one per
    core), Ray workers with --executor ray (none: one per core of the local cluster); changes
    no number"""
    executor: str = field(default="local", compare=False)
    """where the rollouts run: local (this process) or ray (each stage a Ray task, the
    independent ones side by side; pip install -e ".[ray]"); changes no number"""
    ray_address: str | None = field(default=None, compare=False)
    """address of an existing Ray cluster (e.g. auto, ray://host:10001); none: start a local
    one with --workers CPUs"""
    allow_seed_overlap: bool = field(default=False, compare=False)
    """run even if the policy's checkpoint records training or selection seeds in the sweep's
    seed streams (its scenes are then not held out); changes no number"""

    def __post_init__(self):
        # the defaults that depend on the threat model, resolved once (an unknown name is left
        # to validate, which names it): the paper's are today's, so its identity is unchanged
        try:
            world = threats.get(self.threat).world
        except ValueError:
            world = False
        if self.eps is None:
            object.__setattr__(self, "eps", pipeline.WORLD_EPS if world
                               else pipeline.DEFAULT_EPS)
        if self.relative_step is None:
            object.__setattr__(self, "relative_step", bool(world))
        if self.noise_control is None:
            object.__setattr__(self, "noise_control", bool(world))

    @property
    def threat_model(self) -> threats.ThreatModel:
        return threats.get(self.threat)

    @property
    def pgd(self) -> attacks.PGDConfig:
        return attacks.PGDConfig(steps=self.steps, step_size=self.step_size,
                                 relative_step=self.relative_step, random_start=self.random_start)

    @property
    def needs_clean_stage(self) -> bool:
        return bool(self.detectors or self.guard_detectors)

    @property
    def curve_budgets(self) -> tuple[float, ...]:
        """The budgets > 0 of ``curve_eps`` that are in the grid."""
        return tuple(float(e) for e in self.curve_eps
                     if e > 0 and operating.in_grid(e, self.eps))

    @property
    def curve_detectors(self) -> tuple[str, ...]:
        """The detectors of the operating curves: every detector and every guard (none without
        a budget for the curves)."""
        if not self.curve_budgets:
            return ()
        return tuple(dict.fromkeys((*self.detectors, *self.guard_detectors)))

    @property
    def needs_trajectories(self) -> bool:
        """Guards or operating curves: the calibration stage runs, and every episode's received
        observations are kept and scored offline."""
        return bool(self.guard_detectors or self.curve_detectors)

    def conditions(self, attack: str) -> list[Condition]:
        return [Condition(attack, float(e)) for e in self.eps if float(e) > 0]

    def identity(self) -> dict:
        """What the results depend on (workers, the overlap permission and progress bars do
        not), as JSON values."""
        d = files.portable_fields(dataclasses.asdict(self))
        # env_id and env_config: the resolved scenario joins the identity instead (sweep.run),
        # for a file's contents may change under its name
        for k in ("workers", "allow_seed_overlap", "executor", "ray_address", "render_eps",
                  "env_id", "env_config"):
            d.pop(k)
        if d["block"] is None:  # as before blocks existed: older folders still resume
            d.pop("block")
        if d["chunk"] is None:  # as before chunking existed: the same
            d.pop("chunk")
        if d["threat"] == "paper":  # as before threat models existed: the same
            d.pop("threat")
        if not d["noise_control"]:
            d.pop("noise_control")
        if d["shield"] is None:  # as before the shield existed: older folders still resume
            d.pop("shield")
        return json.loads(json.dumps(d))

    def seed_streams(self) -> dict[str, seeds.SeedRange]:
        """The slot seeds of the sweep's streams: ``detector_fit`` (stage A), ``calibration``
        (stage A2: the guards' ρ) and ``evaluation`` (stages B and C)."""
        return pipeline.seed_streams(self.seed, self.slots)


def validate(cfg: SweepConfig) -> SweepConfig:
    """``cfg`` if every value is allowed, else a :class:`~jaxguard.studies.pipeline.ConfigError`
    naming the first bad field, its value and what is allowed (raised before any simulator or
    compile time)."""
    if cfg.threat not in threats.THREATS:
        raise ConfigError("threat", f" {cfg.threat!r}: expected one of "
                          f"{', '.join(threats.THREATS)}")
    for name in ("eps", "attacks", "fprs", "guard_fprs", "calibrations", "guard_alphas"):
        if not getattr(cfg, name):
            raise ConfigError(name, " is empty")
    if cfg.backend not in envs.BACKENDS:
        raise ConfigError("backend", f": {cfg.backend!r} is not one of {list(envs.BACKENDS)}")
    for a in cfg.attacks:
        try:
            attacks.check_attack(a, attacks.NAMED)
            if attacks.kind(a) == "learned":
                attackers.check(a)
        except (ValueError, FileNotFoundError) as e:
            raise ConfigError("attacks", f" {','.join(cfg.attacks)!r}: {e}") from None
    if len(set(cfg.attacks)) != len(cfg.attacks):
        raise ConfigError("attacks", f": duplicate attacks in {list(cfg.attacks)}")
    if "none" in cfg.attacks:
        raise ConfigError("attacks", ": 'none' is always run (it is the eps = 0 point); list "
                          "only " + ", ".join(attacks.NAMED[1:]))
    bad = [e for e in cfg.eps if not math.isfinite(e) or e < 0]
    if bad:
        raise ConfigError("eps", f": budgets must be finite and >= 0, got {bad}")
    if len(set(cfg.eps)) != len(cfg.eps):
        raise ConfigError("eps", f": duplicate budgets in {list(cfg.eps)}")
    for name in ("detectors", "guard_detectors"):
        try:
            detectors.check_names(getattr(cfg, name))
        except ValueError as e:
            raise ConfigError(name, f": {e}") from None
    for name in ("fprs", "guard_fprs", "guard_alphas"):
        bad = [f for f in getattr(cfg, name) if not 0 < f < 1]
        if bad:
            raise ConfigError(name, f": rates must lie in (0, 1), got {bad}")
    pipeline.check_executor(cfg.executor, cfg.ray_address, cfg.workers, cfg.block, cfg.chunk)
    bad = [c for c in cfg.calibrations if c not in calibration.CALIBRATIONS]
    if bad or len(set(cfg.calibrations)) != len(cfg.calibrations):
        raise ConfigError("calibrations", f": {','.join(cfg.calibrations)!r} must be distinct "
                          f"modes from {', '.join(calibration.CALIBRATIONS)}")
    bad = [e for e in cfg.curve_eps if not math.isfinite(e) or e < 0]
    if bad:
        raise ConfigError("curve_eps", f": budgets must be finite and >= 0, got {bad}")
    for name, lo in (("episodes", 1), ("steps", 1), ("slots", 1), ("seed", 0),
                     ("clean_episodes", 2), ("calibration_episodes", 2)):
        v = getattr(cfg, name)
        if v is not None and v < lo:
            raise ConfigError(name, f" must be >= {lo}, got {v}")
    top = min(seeds.max_seed(k) for k in seeds.STREAMS)
    if cfg.seed > top:
        raise ConfigError("seed", f" must be <= {top} (each seed stream spans base + seed * "
                          f"{seeds.SPAN} slot seeds, below 2**31), got {cfg.seed}")
    if cfg.slots > seeds.SPAN:
        raise ConfigError("slots", f" must be <= {seeds.SPAN} (a seed stream's span), got "
                          f"{cfg.slots}")
    if cfg.needs_clean_stage and cfg.train_samples < 2:
        raise ConfigError("train_samples", f" must be >= 2 (the detectors' training episodes), "
                          f"got {cfg.train_samples}")
    if cfg.render_eps is not None:
        if not math.isfinite(cfg.render_eps) or cfg.render_eps <= 0:
            raise ConfigError("render_eps", f" must be finite and > 0, got {cfg.render_eps}")
        if not cfg.guard_detectors:
            raise ConfigError("render_eps", " needs a guard detector (--guard-detectors) for "
                              "the guarded strip")
        if cfg.calibration_episodes < calibration.episodes_needed(0.05):
            raise ConfigError("render_eps", " needs --calibration-episodes >= "
                              f"{calibration.episodes_needed(0.05)} (the guard's alpha 0.05)")
    if cfg.detectors and (cfg.detect_eps not in cfg.eps or cfg.detect_eps == 0):
        raise ConfigError("detect_eps", f" {cfg.detect_eps:g} must be one of the budgets > 0 in "
                          f"eps ({','.join(f'{e:g}' for e in cfg.eps)})")
    if cfg.shield is not None and (isinstance(cfg.shield, bool) or not math.isfinite(
            cfg.shield) or cfg.shield < 0):
        raise ConfigError("shield", f" must be a finite radius >= 0 in the threat model's "
                          f"units (or none), got {cfg.shield!r}")
    if not (math.isfinite(cfg.step_size) and cfg.step_size > 0):
        raise ConfigError("step_size", f" must be > 0, got {cfg.step_size}")
    return cfg
