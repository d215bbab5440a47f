"""The defences comparison's rows and configuration (:mod:`jaxguard.studies.defences`): the
defences it can compare (:data:`ROWS`), and :class:`DefencesConfig`, every field a flag of
``python -m experiments.defences``, its checks (:func:`validate`) run on construction."""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, ClassVar, NamedTuple

from jaxguard import (
    attacked_rollouts,
    attackers,
    attacks,
    calibration,
    detectors,
    files,
    seeds,
    shield_attacks,
    smoothing,
    threats,
)
from jaxguard import noise as noise_lib
from jaxguard import shield as shield_lib
from jaxguard.studies import pipeline
from jaxguard.studies.pipeline import ConfigError

GUARDS = ("ocsvm", "consistency", "combined")
"""The guards a row may carry: the hidden-state detector (``"ocsvm"``: the paper's OCSVM by
default, whichever ``detector`` names otherwise), the temporal-consistency guard and their
combination."""


class WatchingGuard(NamedTuple):
    """A guard that watches the drive and pulls over at its first alarm, beside
    :data:`GUARDS`: its per-step score of recorded drives, ``score(guards, parts) -> (E, T)``
    (NaN after each end), from what the study fitted for the row's policy (``guards``: the
    :class:`jaxguard.studies.defences.Guards`, its detector, consistency guard and
    standardisations; ``parts``: the scores of those drives by what was fitted,
    ``{"ocsvm", "consistency": (E, T)}`` and, for every watching guard with a model of its
    own, its model's), calibrated per episode at ``alpha`` as every guard of the study is; and
    the attacker who knows it, ``aware(cfg, guards, pgd, geometry) -> (AttackFn, history?,
    description)`` (None: the combined guard's attacker, who keeps both parts quiet).

    A guard with a model of its own (an autoencoder of the observations, say) gives ``fit(cfg,
    drives, key) -> model``: the study calls it once per policy on the clean drives that fitted
    its detector and consistency guard (``drives``: their records, ``obs_seq`` (E, T, 5, 4),
    ``action_seq`` (E, T), ``length`` (E,), ``z_sample``, the hidden states), with a key of its
    own (the study's seed and the guard's name), and keeps the ``model`` in
    ``guards.models[name]``; ``model(drives) -> (E, T)`` scores recorded drives, ``parts[name]``
    is that score, and ``score`` (None: ``parts[name]`` itself) may combine it with the
    others."""

    score: Callable[[Any, dict], Any] | None = None
    aware: Callable[[Any, Any, attacks.PGDConfig, Any], tuple[Any, bool, dict]] | None = None
    fit: Callable[[Any, dict, Any], Callable[[dict], Any]] | None = None


WATCHERS: dict[str, WatchingGuard] = {}
"""The registered watching guards (:func:`register`); the built-in ones are :data:`GUARDS`."""


class Row(NamedTuple):
    """One defence: the policy it drives (``shipped``, ``robust``, ``robust_perception`` or
    ``smoothing_base``: the configuration's ``robust_perception_policy`` and
    ``smoothing_base``), its guard (one of :data:`GUARDS`, ``"certificate"``,
    or None), its label in reports, and its decision (None: the policy's greedy action; else
    the name of its :data:`DECISIONS` entry)."""

    policy: str
    guard: str | None
    label: str
    decision: str | None = None


class DecisionDefence(NamedTuple):
    """A defence that decides the agent's action on every step: the rollout engine's
    ``decision`` (:func:`jaxguard.attacked_rollouts.run_conditions`: hashable, ``decision(model,
    x, keys) -> (action (R,), extras {name: (R,)})``, its ``extras`` names and ``as_dict()``),
    built from the study's configuration, and the attacker who knows it.

    ``make(cfg, geometry) -> decision`` (the threat model's geometry on the study's road, None
    for the paper's); ``aware(cfg, decision, pgd, geometry) -> (AttackFn, description)``
    with the aware attackers' :class:`~jaxguard.attacks.PGDConfig` and the threat model's
    geometry (None: plain PGD towards the schedule's target with those settings, described as
    ``aware_pgd``). The description names the cached runs."""

    make: Callable[[Any, Any], Any]
    aware: Callable[[Any, Any, attacks.PGDConfig, Any], tuple[Any, dict]] | None = None


def _smoothed(cfg, geometry):
    return smoothing.Smoothed(cfg.smoothing_sigma, cfg.smoothing_n0, cfg.smoothing_n, geometry)


def _conservative(cfg, geometry):
    return smoothing.Conservative(cfg.smoothing_sigma, cfg.certified_r, cfg.smoothing_n,
                                  cfg.smoothing_beta, geometry)


def _eot(cfg, dec, pgd, geometry):
    """PGD through an expectation over ``eot_draws`` draws of the smoothing noise."""
    return (smoothing.eot_attack(pgd, cfg.smoothing_sigma, cfg.eot_draws, geometry, "target"),
            {"attacker": "eot", "draws": cfg.eot_draws, **asdict(pgd)})


def _shield_aware(cfg, dec, pgd, geometry):
    """The target's worst-case margin raised on a smooth surrogate, weight 1."""
    return (shield_attacks.aware_attack(dec, pgd, 1.0, geometry),
            {"attacker": "shield_aware", "lam": 1.0, "smooth": shield_attacks.SMOOTH,
             **asdict(pgd)})


DECISIONS: dict[str, DecisionDefence] = {
    "smoothed": DecisionDefence(_smoothed, _eot),
    "conservative": DecisionDefence(_conservative, _eot),
    "shield": DecisionDefence(lambda cfg, geometry: shield_lib.make(cfg.threat_model,
                                                                    cfg.certified_r),
                              _shield_aware),
}
"""The defences that decide the action, by the name a :class:`Row`'s ``decision`` gives
(:mod:`jaxguard.smoothing`): ``smoothed``, the smoothed policy with the abstaining guard
(``"certificate"``: pull over at the first step certified below ``certified_r``);
``conservative``, the certificate of what matters that never pulls over
(:class:`jaxguard.smoothing.Conservative` at ``certified_r``); ``shield``, the action shield of
radius ``certified_r`` on the shipped policy (:mod:`jaxguard.shield`: each action checked
against every scene within r of what was received). :func:`register` adds one."""


ROWS = {
    "none": Row("shipped", None, "no defence"),
    "ocsvm": Row("shipped", "ocsvm", "OCSVM guard (paper)"),
    "consistency": Row("shipped", "consistency", "consistency guard"),
    "combined": Row("shipped", "combined", "combined guard"),
    "robust": Row("robust", None, "robust policy (SA-PPO)"),
    "robust_guard": Row("robust", "combined", "robust + combined guard"),
    "robust_perception": Row("robust_perception", None, "robust policy in metres"),
    "robust_perception_guard": Row("robust_perception", "combined",
                                   "robust in metres + combined guard"),
    "certified": Row("smoothing_base", "certificate", "certified guard (smoothing)", "smoothed"),
    "conservative": Row("smoothing_base", None, "conservative certified policy",
                        "conservative"),
    "shield": Row("shipped", None, "action shield", "shield"),
}
"""Every defence the study can compare; the default study runs :data:`DEFAULT_ROWS`."""

DEFAULT_ROWS = ("none", "ocsvm", "consistency", "combined", "robust", "robust_guard")
"""The rows of the default study (the certified rows drive the smoothed policy at about a
thousand forward passes a step: asked for by name, ``--rows ...,certified,conservative``)."""

POLICIES = ("shipped", "robust", "robust_perception", "smoothing_base")
"""The policies a row may drive (:meth:`DefencesConfig.policy_source` says which checkpoint)."""


def register(name: str, row: Row, decision: DecisionDefence | None = None,
             guard: WatchingGuard | None = None) -> Row:
    """Adds defence ``name`` to :data:`ROWS` (``--rows NAME``, ``DefencesConfig(rows=...)``),
    with ``decision`` its entry of :data:`DECISIONS` under ``row.decision`` and with ``guard``
    its entry of :data:`WATCHERS` under ``row.guard``: a new defence is its module (the
    decision or the guard's score) plus this entry (docs/extending.md). Refused by name: a
    name already taken, a policy outside :data:`POLICIES`, a guard or decision neither given
    nor registered, a new one under a name already taken."""
    if not isinstance(name, str) or not name or "," in name:
        raise ValueError(f"a defence's name must be a non-empty string without commas, got "
                         f"{name!r}")
    if name in ROWS:
        raise ValueError(f"defence {name!r} already exists: {', '.join(ROWS)}")
    if not isinstance(row, Row):
        raise TypeError(f"row must be a defences_config.Row, got {type(row).__name__}")
    if row.policy not in POLICIES:
        raise ValueError(f"row {name!r}: policy {row.policy!r} is not one of "
                         f"{', '.join(POLICIES)}")
    if guard is not None:
        if not isinstance(guard, WatchingGuard):
            raise TypeError("guard must be a defences_config.WatchingGuard, got "
                            f"{type(guard).__name__}")
        if guard.score is None and guard.fit is None:
            raise ValueError(f"row {name!r}: a WatchingGuard needs a score, a fit, or both")
        if not isinstance(row.guard, str) or row.guard in (*GUARDS, *WATCHERS, "certificate"):
            raise ValueError(f"row {name!r}: a new guard needs a name of its own in row.guard, "
                             f"got {row.guard!r} (taken: {', '.join((*GUARDS, *WATCHERS))})")
    elif row.guard not in (*GUARDS, *WATCHERS, "certificate", None):
        raise ValueError(f"row {name!r}: guard {row.guard!r} is not one of "
                         f"{', '.join((*GUARDS, *WATCHERS))}, 'certificate' or None: pass "
                         "guard=WatchingGuard(...)")
    if decision is not None:
        if not isinstance(decision, DecisionDefence):
            raise TypeError("decision must be a defences_config.DecisionDefence, got "
                            f"{type(decision).__name__}")
        if row.decision is None or row.decision in DECISIONS:
            raise ValueError(f"row {name!r}: a new decision needs a name of its own in "
                             f"row.decision, got {row.decision!r} (taken: {', '.join(DECISIONS)})")
        DECISIONS[row.decision] = decision
    elif row.decision is not None and row.decision not in DECISIONS:
        raise ValueError(f"row {name!r}: decision {row.decision!r} is not registered "
                         f"({', '.join(DECISIONS)}): pass decision=DecisionDefence(...)")
    if guard is not None:
        WATCHERS[row.guard] = guard
    ROWS[name] = row
    return row


def unregister(name: str) -> None:
    """Removes defence ``name`` (and its decision, when no other row uses it)."""
    row = ROWS.pop(name)
    if row.decision is not None and row.decision not in BUILT_IN_DECISIONS and not any(
            r.decision == row.decision for r in ROWS.values()):
        DECISIONS.pop(row.decision)
    if row.guard in WATCHERS and not any(r.guard == row.guard for r in ROWS.values()):
        WATCHERS.pop(row.guard)


BUILT_IN_ROWS, BUILT_IN_DECISIONS = tuple(ROWS), tuple(DECISIONS)

SMOOTHING_FIELDS = ("smoothing_base", "certified_r", "smoothing_sigma", "smoothing_n0",
                    "smoothing_n", "smoothing_beta", "eot_draws")
"""The fields only the certified rows read (recorded only when one is run; each certified
run's cache name carries a digest of the ones it depends on)."""



@dataclass(frozen=True)
class DefencesConfig:
    """Which defence survives an attacker who knows it, and what it costs on clean driving.
    Rows: no defence, the paper's OCSVM guard, the temporal-consistency guard, the combined
    guard (max of the rank-standardised scores), the robust SA-PPO policy, and the robust
    policy with a guard (--robust-guard); by name (--rows ...,certified,conservative) the
    certified guard (randomized smoothing of --smoothing-base, pulling over at the first step
    certified below --certified-r), the conservative certified policy and (--rows ...,shield)
    the action shield of radius --certified-r on the shipped policy (jaxguard.shield).
    Columns: the paper's attacker and the attacker who knows the row's defence (bare policy:
    the strongest plain attacker, hinge loss with --plain-steps and --plain-restarts; OCSVM:
    detector-aware PGD; consistency: history-aware PGD; combined: both terms; certified rows:
    PGD through an expectation over the smoothing noise; shield: PGD raising the target's
    worst-case margin), per attack and eps. Cells: crash rate with the guard (an alarm
    stops the drive), with its 95 % interval. Every guard is fitted on the detector_fit seed
    stream, calibrated per episode (--alpha) on the calibration stream, and judged with the
    policies on the evaluation stream (held out from both policies' training). Writes
    results.json, REPORT.md, defences.png and clean_cost.png to --out; finished runs are
    cached in OUT/cache (a killed run resumes)."""

    QUICK: ClassVar[dict] = {
        "episodes": 32, "eps": (0.0, 0.02, 0.05, 0.2), "train_samples": 200,
        "standardize_episodes": 48, "calibration_episodes": 100, "plain_steps": 50,
        "plain_restarts": 2, "convergence_eps": (0.02,), "convergence_lams": (1.0, 10.0),
        "convergence_episodes": 32}
    """``--quick``: every row, attacker and stage on fewer drives and budgets (flags given
    win)."""

    threat: str = "paper"
    """threat model (jaxguard.threats) of every attacker: paper (l2 over all 20 normalised
    entries), perception (the other vehicles' x, y, vx, vy in metres and m/s) or localisation
    (the ego's own); the budgets are in its units"""
    eps: tuple[float, ...] | None = None
    """budgets in the threat model's units (0 is the clean drive). none: under paper the fine
    grid 0,0.01,0.02,0.05,0.1,0.2,0.5,1,3; in world units 0,0.1,0.2,0.5,1,2,3,5,10"""
    attacks: tuple[str, ...] = ("speed", "lane_change")
    """attacks: target schedules (brake, speed, lane_change), which every attacker of the
    table runs, and untargeted ones (mad, critic, physical, learned:PATH, timed:ATTACK:K),
    which the blind attacker runs; in a learned path {victim} stands for each row's policy
    (shipped, robust, robust_perception, smoothing_base)"""
    rows: tuple[str, ...] = DEFAULT_ROWS
    """the defences compared (none, ocsvm, consistency, combined, robust, robust_guard; by
    name: robust_perception and robust_perception_guard, --robust-perception-policy bare and
    guarded; certified and conservative, the certified guard and the conservative certified
    policy on --smoothing-base; shield, the action shield of radius --certified-r)"""
    episodes: int = 200
    """evaluated drives per attack x eps (and of the clean drive), the same scenes in every
    row and attacker"""
    alpha: float = 0.05
    """every guard's chance of stopping a clean drive: rho per episode, split-conformal on the
    calibration drives' maximum scores"""
    robust_guard: str = "combined"
    """the guard of the robust_guard row (ocsvm, consistency or combined), fixed in advance
    rather than picked on the evaluated drives"""
    detector: str = "OCSVM"
    """the hidden-state detector of the ocsvm and combined guards (the paper's best: OCSVM)"""
    train_samples: int = 500
    """clean drives of the detector_fit stream whose one random step each trains the detector"""
    consistency_train: int = 96
    """clean drives (of the same stream) that train the one-step model"""
    consistency_held_out: int = 48
    """the next clean drives: the model's residual scale"""
    standardize_episodes: int = 100
    """the last clean drives of the detector_fit stream (used by neither guard): the
    combination's rank standardisations"""
    calibration_episodes: int = 300
    """clean drives of the calibration stream: every guard's rho (needs (1 - alpha)/alpha)"""
    lam_consistency: float = 1.0
    """lambda of the history-aware attackers' consistency term (log penalty)"""
    lam_detector: float = 1.0
    """lambda of the detector-aware attackers' detector term (hinge, in units of sigma)"""
    aware_steps: int = 50
    """PGD steps of the defence-aware attackers (each of --aware-step-size * eps)"""
    aware_step_size: float = 0.05
    """relative step of the defence-aware attackers (a fraction of eps)"""
    plain_steps: int = 100
    """PGD steps of each hinge restart of the strongest plain attacker (each of
    --plain-step-size * eps)"""
    plain_step_size: float = 0.1
    """relative step of the strongest plain attacker's hinge restarts (a fraction of eps)"""
    plain_restarts: int = 4
    """attacks of the strongest plain attacker, per row the best: the paper's PGD, then hinge
    PGD from the observation, then from random points of the ball"""
    noise_position_m: float = 0.0
    """sensor noise std on x and y, in metres (0: highway-env's noiseless observation)"""
    noise_speed_ms: float = 0.0
    """sensor noise std on vx and vy, in m/s"""
    convergence_eps: tuple[float, ...] | None = None
    """budgets of the convergence check of the consistency guard's attackers (empty: skip).
    none: under paper 0.02,0.05; in world units 1,2"""
    convergence_lams: tuple[float, ...] = (0.3, 1.0, 3.0, 10.0)
    """lambda grid of the convergence check (the history-aware attacker; twice the steps at
    --lam-consistency)"""
    convergence_episodes: int = 100
    """drives per attack x eps of the convergence check"""
    robust_perception_policy: str = ""
    """the policy of the robust_perception rows (asked for by name): a checkpoint .msgpack, e.g.
    a seed of experiments/train_robust_perception.sh (SA-PPO in the perception geometry);
    empty: none (those rows are then refused)"""
    smoothing_base: str = "shipped"
    """the certified rows' base policy ('shipped', 'robust' or a checkpoint .msgpack): the
    policy randomized smoothing votes with (python -m experiments.certify --policy)"""
    certified_r: float = 1.0
    """the radius the certified rows defend, in the threat model's units: the certified guard
    pulls over at the first step certified below it, the conservative policy's bound holds
    inside it; a budget above it is outside the certificate"""
    smoothing_sigma: float = 0.5
    """the smoothing noise σ of the certified rows, in the threat model's units"""
    smoothing_n0: int = 64
    """noise draws per step that pick the smoothed action (CERTIFY's selection sample)"""
    smoothing_n: int = 1024
    """noise draws per step that count it (the certificate's sample)"""
    smoothing_beta: float = 0.001
    """the certificate's failure probability per step"""
    eot_draws: int = 8
    """noise draws of the certified rows' aware attacker (PGD through an expectation over the
    smoothing noise, jaxguard.smoothing.eot_attack, with the aware attackers' steps)"""
    seed: int = 0
    """user seed s of the seed streams (jaxguard.seeds) and of every attack's PRNG key"""
    chunk: int | None = None
    """rows per fixed chunk of every jitted step (as the sweep's --chunk): a run's records are
    then the same bits whatever shares its calls; none (the default, with which the committed
    study was made): one batch per call"""
    allow_seed_overlap: bool = False
    """run even if a policy's checkpoint records training seeds in the study's streams"""
    progress: bool = True
    """progress bars on stderr (off in logs: --no-progress)"""
    out: Path = Path("results/defences")
    """output folder"""
    extra: dict = field(default_factory=dict, compare=False, repr=False)
    """(not a flag) extra meta recorded in results.json, e.g. the command line"""

    def __post_init__(self):
        # the budgets that depend on the threat model, resolved once (an unknown name is left
        # to validate): the paper's are today's defaults
        world = self.threat in threats.THREATS and threats.get(self.threat).world
        if self.eps is None:
            object.__setattr__(self, "eps", pipeline.WORLD_EPS if world else pipeline.FINE_EPS)
        if self.convergence_eps is None:
            object.__setattr__(self, "convergence_eps", (1.0, 2.0) if world else (0.02, 0.05))
        for name in ("eps", "convergence_eps", "convergence_lams"):
            object.__setattr__(self, name, tuple(float(v) for v in getattr(self, name)))
        for name in ("certified_r", "smoothing_sigma", "smoothing_beta"):  # 1 -> 1.0
            v = getattr(self, name)
            if isinstance(v, int) and not isinstance(v, bool):
                object.__setattr__(self, name, float(v))
        for name in ("attacks", "rows"):
            object.__setattr__(self, name, tuple(str(v) for v in getattr(self, name)))
        object.__setattr__(self, "out", Path(self.out))
        validate(self)

    @property
    def sensor_noise(self) -> noise_lib.SensorNoise | None:
        n = noise_lib.SensorNoise(self.noise_position_m, self.noise_speed_ms)
        return None if n.is_zero else n

    @property
    def policies(self) -> tuple[str, ...]:
        """The rows' policies by their names in :data:`ROWS` (``smoothing_base`` for the
        certified rows'; :meth:`policy_source` says which checkpoint each is)."""
        return tuple(dict.fromkeys(self.row(r).policy for r in self.rows))

    def policy_source(self, name: str) -> str:
        """What ``jaxguard.load_policy`` loads for the rows' policy ``name``."""
        return {"smoothing_base": self.smoothing_base,
                "robust_perception": self.robust_perception_policy}.get(name, name)

    @property
    def decision_rows(self) -> tuple[str, ...]:
        """The rows whose action a decision takes (:data:`DECISIONS`)."""
        return tuple(r for r in self.rows if self.row(r).decision is not None)

    certified_rows = decision_rows  # its name when only the certified rows decided

    def row(self, name: str) -> Row:
        """Row ``name`` of :data:`ROWS` as this configuration builds it: the robust row's guard
        is ``robust_guard``, and the hidden-state guard is named after ``detector``."""
        r = ROWS[name]
        if name == "robust_guard":
            r = r._replace(guard=self.robust_guard, label=f"robust + {self.robust_guard} guard")
        if name == "robust_perception_guard":
            r = r._replace(guard=self.robust_guard,
                           label=f"robust in metres + {self.robust_guard} guard")
        if name == "certified":
            r = r._replace(label=f"certified guard (σ {self.smoothing_sigma:g}, "
                           f"r {self.certified_r:g})")
        if name == "conservative":
            r = r._replace(label=f"conservative certified (σ {self.smoothing_sigma:g}, "
                           f"r {self.certified_r:g})")
        if name == "shield":
            r = r._replace(label=f"action shield (r {self.certified_r:g})")
        if self.detector != "OCSVM":  # the "ocsvm" guard is whichever detector was chosen
            r = r._replace(label=r.label.replace("OCSVM guard (paper)", f"{self.detector} guard")
                           .replace("ocsvm guard", f"{self.detector} guard"))
        return r

    def conditions(self, eps: Sequence[float] | None = None) -> list[attacked_rollouts.Condition]:
        return self.conditions_for(self.attacks, eps)

    def conditions_for(self, attack_names, eps: Sequence[float] | None = None
                       ) -> list[attacked_rollouts.Condition]:
        """The clean drive, then each of ``attack_names`` at every ε > 0 of ``eps`` (default
        the grid)."""
        return attacked_rollouts.sweep_conditions(attack_names, self.eps if eps is None else eps)

    def as_dict(self) -> dict:
        """The configuration as results.json records it (not the folder, bars or meta)."""
        d = files.portable_fields(asdict(self))
        for k in ("out", "progress", "extra"):
            d.pop(k)
        if d["threat"] == "paper":  # as before threat models: earlier folders still resume
            d.pop("threat")
        if d["chunk"] is None:  # as before chunking: the same
            d.pop("chunk")
        if not self.decision_rows:  # as before the certified rows: the same
            for k in SMOOTHING_FIELDS:
                d.pop(k)
        if not d["robust_perception_policy"]:  # as before that row: the same
            d.pop("robust_perception_policy")
        return json.loads(json.dumps(d))

    @property
    def threat_model(self) -> threats.ThreatModel:
        return threats.get(self.threat)

    @classmethod
    def quick(cls, threat: str = "paper") -> dict:
        """:data:`QUICK` with the budgets of the threat model ``threat``."""
        world = threat in threats.THREATS and threats.get(threat).world
        return {**cls.QUICK, **({"eps": (0.0, 1.0, 2.0, 5.0), "convergence_eps": (2.0,)}
                                if world else {})}

    def identity(self) -> dict:
        """What every cached run depends on (the drives, the guards): not which rows are
        reported (a run serves every row it is needed by, so a study with more rows reuses the
        runs of one with fewer), nor an attacker's settings (each run's cache name carries a
        digest of its own: :func:`cached_run`)."""
        d = self.as_dict()
        for k in ("rows", "robust_guard", "allow_seed_overlap", "convergence_eps",
                  "convergence_lams", "convergence_episodes", "lam_consistency",
                  "lam_detector", "aware_steps", "aware_step_size", "plain_steps",
                  "plain_step_size", "plain_restarts", "robust_perception_policy",
                  *SMOOTHING_FIELDS):
            d.pop(k, None)
        return d


def _differentiable(name: str) -> bool:
    """A known detector (the package's or a registered one) whose score has a gradient."""
    try:
        return detectors.make(name).differentiable
    except ValueError:
        return False


def validate(cfg: DefencesConfig) -> DefencesConfig:
    """``cfg`` if every value is allowed, else a :class:`~jaxguard.studies.pipeline.ConfigError`
    naming the first bad field, its value and what is allowed (raised before any work: the
    config calls it on construction)."""
    if not (len(cfg.eps) > 0 and all(math.isfinite(e) and e >= 0 for e in cfg.eps)):
        raise ConfigError("eps", f" must be budgets >= 0, got {cfg.eps}")
    if not any(e > 0 for e in cfg.eps):
        raise ConfigError("eps", f" needs a budget > 0, got {cfg.eps}")
    if not cfg.attacks:
        raise ConfigError("attacks", " must name at least one attack")
    for a in cfg.attacks:
        try:  # a {victim} path: each row's policy needs its adversary
            for p in dict.fromkeys(ROWS[r].policy for r in cfg.rows if r in ROWS):
                attackers.check(a.replace("{victim}", p))
        except (ValueError, FileNotFoundError) as e:
            raise ConfigError("attacks", f": {e}") from None
    if not any(attacks.is_targeted(a) for a in cfg.attacks):
        raise ConfigError("attacks", ": name at least one schedule (brake, speed, lane_change): "
                          "the aware attackers follow one")
    if cfg.threat not in threats.THREATS:
        raise ConfigError("threat", f" {cfg.threat!r}: expected one of "
                          f"{', '.join(threats.THREATS)}")
    if not cfg.rows:
        raise ConfigError("rows", " must name at least one defence")
    for r in cfg.rows:
        if r not in ROWS:
            raise ConfigError("rows", f": unknown defence {r!r}: expected from {', '.join(ROWS)}")
    if cfg.robust_guard not in (*GUARDS, *WATCHERS):
        raise ConfigError("robust_guard", f" must be one of {', '.join((*GUARDS, *WATCHERS))}, got "
                          f"{cfg.robust_guard!r}")
    if not _differentiable(cfg.detector):
        raise ConfigError("detector", " must have a differentiable score (the aware attacker "
                          f"needs one): one of {', '.join(detectors.DIFFERENTIABLE)} or a "
                          f"registered detector that is, got {cfg.detector!r}")
    for name in ("episodes", "train_samples", "consistency_train", "consistency_held_out",
                 "standardize_episodes", "aware_steps", "plain_steps", "plain_restarts",
                 "convergence_episodes"):
        v = getattr(cfg, name)
        if not (isinstance(v, int) and v >= 1):
            raise ConfigError(name, f" must be an integer >= 1, got {v!r}")
    if not 0 < cfg.alpha < 1:
        raise ConfigError("alpha", f" must lie in (0, 1), got {cfg.alpha}")
    need_cal = calibration.episodes_needed(cfg.alpha)
    if cfg.calibration_episodes < need_cal:
        raise ConfigError("calibration_episodes", f" {cfg.calibration_episodes} is too few for "
                          f"--alpha {cfg.alpha:g}: a per-episode rule needs at least {need_cal}")
    for name in ("lam_consistency", "lam_detector", "aware_step_size", "plain_step_size"):
        v = getattr(cfg, name)
        if not (math.isfinite(v) and v > 0):
            raise ConfigError(name, f" must be > 0, got {v}")
    if not all(math.isfinite(e) and e > 0 for e in cfg.convergence_eps):
        raise ConfigError("convergence_eps", f" must be budgets > 0, got {cfg.convergence_eps}")
    if not all(math.isfinite(v) and v >= 0 for v in cfg.convergence_lams):
        raise ConfigError("convergence_lams", f" must be >= 0, got {cfg.convergence_lams}")
    for name in ("noise_position_m", "noise_speed_ms"):  # jaxguard.noise.SensorNoise's sizes
        v = getattr(cfg, name)
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise ConfigError(name, f" must be a finite number >= 0, got {v!r}")
    if any(cfg.row(r).policy == "robust_perception" for r in cfg.rows) and \
            not cfg.robust_perception_policy:
        raise ConfigError("robust_perception_policy", " must name the checkpoint of the "
                          "robust_perception rows (a .msgpack), got none")
    _validate_smoothing(cfg)
    if not 0 <= cfg.seed <= seeds.max_seed("evaluation"):
        raise ConfigError("seed", f" must lie in [0, {seeds.max_seed('evaluation')}], got "
                          f"{cfg.seed}")
    if cfg.chunk is not None and cfg.chunk < 1:
        raise ConfigError("chunk", f" must be >= 1, got {cfg.chunk}")
    return cfg


def _validate_smoothing(cfg: DefencesConfig) -> None:
    """The certified rows' fields (checked whether or not a certified row is asked for: a bad
    value is refused either way)."""
    if not isinstance(cfg.smoothing_base, str) or not cfg.smoothing_base:
        raise ConfigError("smoothing_base", " must name a policy ('shipped', 'robust' or a "
                          f"checkpoint), got {cfg.smoothing_base!r}")
    for name in ("certified_r", "smoothing_sigma"):
        v = getattr(cfg, name)
        if not (isinstance(v, float) and math.isfinite(v) and v > 0):
            raise ConfigError(name, f" must be a finite number > 0, got {v!r}")
    for name in ("smoothing_n0", "smoothing_n", "eot_draws"):
        v = getattr(cfg, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ConfigError(name, f" must be an integer >= 1, got {v!r}")
    if not (isinstance(cfg.smoothing_beta, float) and 0 < cfg.smoothing_beta < 1):
        raise ConfigError("smoothing_beta", f" must lie in (0, 1), got {cfg.smoothing_beta!r}")
    if any(cfg.row(r).decision != "shield" for r in cfg.decision_rows) and \
            cfg.threat in threats.THREATS and threats.get(cfg.threat).norm != "l2":
        raise ConfigError("threat", f": {cfg.threat!r} measures budgets in the "
                          f"{threats.get(cfg.threat).norm!r} norm; the certified rows certify "
                          "l2 balls")
