"""Threat models: which entries of the observation an attacker may touch, in what units, and
under which norm its budget ε is measured (docs/attacks.md, 'Threat models').

The paper's budget is an ℓ2 norm over the 20 normalised entries of the Kinematics observation
(5 vehicles × x, y, vx, vy, the ego first). highway-env maps each feature linearly from a
physical range onto [−1, 1] (``KinematicObservation.normalize_obs``, highway-env 1.x, with
``features_range`` left at its default as in the paper's config):

* x: [−5·MAX_SPEED, 5·MAX_SPEED] = [−200, 200] m: one normalised unit is 200 m;
* y: [−W·lanes, W·lanes]: 12 m on highway-fast's 3 lanes, 16 m on highway-v0's 4;
* vx and vy: [−2·MAX_SPEED, 2·MAX_SPEED] = [−80, 80] m/s: one normalised unit is 80 m/s.

(``Vehicle.MAX_SPEED`` = 40 m/s, ``AbstractLane.DEFAULT_WIDTH`` = W = 4 m; the lane count is
``len(all_side_lanes)`` of the ego's lane.) So the paper's ε = 0.02 is up to 4 m along the road,
0.24 m across it or 1.6 m/s, and it lets the attacker move the ego car's own state, which a
spoofer of other vehicles cannot. A :class:`ThreatModel` says instead which rows (the ego, the
other vehicles, all) and which features the attacker may touch, whether its budget is in world
units (metres and m/s: ``u = δ · scale`` per feature, :func:`world_scale`) or normalised ones,
and the norm: ``"l2"`` over every touched entry, ``"vehicle"`` (the ℓ2 of each vehicle's own
change, each at most ε) or ``"box"`` (each touched entry at most ε in its own unit). PGD runs in
that geometry through the one loop, :func:`jaxguard.attacks.pgd` (its ``geometry``): the step is
the steepest descent of the norm in world units, then the projection onto the threat set, then
the observation box. :data:`PAPER` is today's attacker, to the bit (its geometry is None: the
loop's own Foolbox-exact path).

Rows of vehicles not in sight are all zeros; ``present_only`` leaves them so (an attacker who
spoofs an object list moves the objects it reports, and an all-zero row is the observation's
padding, not a vehicle at the ego's position).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

MAX_SPEED = 40.0
"""highway-env's ``Vehicle.MAX_SPEED`` (m/s): sets the x and speed ranges of the normalisation."""
LANE_WIDTH = 4.0
"""highway-env's ``AbstractLane.DEFAULT_WIDTH`` (m): sets the y range with the lane count."""
LANES = 3
"""highway-fast-v0's ``lanes_count``."""

KNOWN_LANES = {"highway-fast-v0": 3, "highway-v0": 4}
"""highway-env's default ``lanes_count`` of the scenarios envpool also has (no import needed)."""

FEATURES = ("x", "y", "vx", "vy")
"""The Kinematics features of the paper's observation, in order (the last axis)."""
UNITS = {"x": "m", "y": "m", "vx": "m/s", "vy": "m/s"}
ROWS = ("all", "ego", "others")
NORMS = ("l2", "vehicle", "box")


def feature_ranges(lanes: int = LANES, features_range: dict | None = None
                   ) -> dict[str, tuple[float, float]]:
    """highway-env's Kinematics ``features_range`` (physical units) on a road of ``lanes``
    lanes: what the normalised observation maps onto [−1, 1]. ``features_range``: the
    observation config's own, where it sets one (its entries win)."""
    if isinstance(lanes, bool) or not isinstance(lanes, numbers.Integral) or lanes < 1:
        raise ValueError(f"lanes must be an integer >= 1, got {lanes!r}")
    out = {"x": (-5.0 * MAX_SPEED, 5.0 * MAX_SPEED),
           "y": (-LANE_WIDTH * lanes, LANE_WIDTH * lanes),
           "vx": (-2.0 * MAX_SPEED, 2.0 * MAX_SPEED),
           "vy": (-2.0 * MAX_SPEED, 2.0 * MAX_SPEED)}
    for f, (lo, hi) in (features_range or {}).items():
        if f in out:
            if not float(lo) < float(hi):
                raise ValueError(f"features_range[{f!r}] must be (lo, hi) with lo < hi, got "
                                 f"{(lo, hi)}")
            out[f] = (float(lo), float(hi))
    return out


def world_scale(lanes: int = LANES, features_range: dict | None = None) -> np.ndarray:
    """``(4,)`` float32: world units per normalised unit of x, y, vx, vy, (hi − lo)/2 (200 m,
    12 m on 3 lanes, 80 m/s, 80 m/s)."""
    r = feature_ranges(lanes, features_range)
    return np.array([(r[f][1] - r[f][0]) / 2.0 for f in FEATURES], np.float32)


def scenario_scale(scenario) -> np.ndarray:
    """:func:`world_scale` of a scenario (:class:`jaxguard.envs.Scenario`): its config's
    ``lanes_count``, else highway-env's default for its id (highway-v0: 4), and its
    observation's ``features_range``, if it sets one."""
    cfg = scenario.config
    lanes = cfg.get("lanes_count", KNOWN_LANES.get(scenario.id))
    if lanes is None:
        from jaxguard import envs  # the simulator's defaults, only when nothing else says

        lanes = envs.default_config(scenario.id).get("lanes_count", LANES)
    return world_scale(int(lanes), (cfg.get("observation") or {}).get("features_range"))


class Geometry(NamedTuple):
    """A threat model made concrete for one road: the touched entries ``mask (V, 4)`` (1.0 or
    0.0), the world scale ``scale (4,)``, the norm and whether absent rows stay untouched. What
    :func:`jaxguard.attacks.pgd` steps, projects and starts in (:func:`step`, :func:`project`,
    :func:`start`); hashable, so a compiled attack is reused per geometry."""

    mask: tuple
    scale: tuple
    norm: str
    present_only: bool

    def entries(self, x0: jax.Array) -> jax.Array:
        """``(R, V, 4)``: 1.0 where the attacker may touch an entry of the rows ``x0``."""
        m = jnp.broadcast_to(jnp.asarray(self.mask, x0.dtype), x0.shape)
        if self.present_only:
            m = m * jnp.any(x0 != 0, axis=-1, keepdims=True).astype(x0.dtype)
        return m


def _ball(u: jax.Array, eps: jax.Array, norm: str) -> jax.Array:
    """``u (R, V, 4)`` in world units onto the norm ball of radius ``eps (R,)``."""
    e = eps[:, None, None]
    if norm == "box":
        return jnp.clip(u, -e, e)
    if norm == "vehicle":
        n = jnp.sqrt(jnp.sum(u * u, axis=-1, keepdims=True))
    else:
        n = jnp.sqrt(jnp.sum(u * u, axis=(-2, -1), keepdims=True))
    return u * jnp.minimum(1.0, e / jnp.maximum(n, 1e-12))


def size(geometry: Geometry, d: jax.Array) -> jax.Array:
    """``(R,)``: the size of perturbations ``d (R, V, 4)`` (normalised units) in the threat
    model's norm and units (over every entry: an untouched one that moved counts)."""
    u = d * jnp.asarray(geometry.scale, d.dtype)
    if geometry.norm == "box":
        return jnp.max(jnp.abs(u), axis=(-2, -1))
    if geometry.norm == "vehicle":
        return jnp.max(jnp.sqrt(jnp.sum(u * u, axis=-1)), axis=-1)
    return jnp.sqrt(jnp.sum(u * u, axis=(-2, -1)))


def project(geometry: Geometry, x0: jax.Array, x: jax.Array, eps: jax.Array) -> jax.Array:
    """``x (R, V, 4)`` onto the threat set around ``x0``: untouched entries back to x0 exactly,
    the touched change onto the ball of radius ``eps (R,)`` in world units. (The caller then
    clips to the observation box, which keeps both.)"""
    scale = jnp.asarray(geometry.scale, x.dtype)
    m = geometry.entries(x0)
    u = _ball((x - x0) * m * scale, eps, geometry.norm)
    return jnp.where(m > 0, x0 + u / scale, x0)


def step(geometry: Geometry, g: jax.Array, alpha: jax.Array, x0: jax.Array) -> jax.Array:
    """The descent step ``(R, V, 4)`` in normalised units for gradients ``g`` (w.r.t. the
    normalised observation): the steepest descent of the norm in world units, of length
    ``alpha (R,)`` there (ℓ2 norms: the ℓ2-normalised world gradient, Foolbox's step; the box:
    its sign, an ℓ∞ step), on the touched entries only."""
    scale = jnp.asarray(geometry.scale, g.dtype)
    gu = g / scale * geometry.entries(x0)  # ∂loss/∂u with u = δ · scale
    if geometry.norm == "box":
        d = jnp.sign(gu)
    else:
        d = gu / jnp.maximum(jnp.sqrt(jnp.sum(gu * gu, axis=(-2, -1), keepdims=True)), 1e-12)
    return alpha[:, None, None] * d / scale


def start(geometry: Geometry, x0: jax.Array, eps: jax.Array, noise: jax.Array) -> jax.Array:
    """A random first iterate in the threat set: ``noise (R, D + 2)`` N(0, I) draws made a
    uniform point of the ℓ2 ball of radius ``eps`` over the touched entries in world units
    (Voelker et al.'s draw restricted to them), then projected onto the threat set (for
    ``"vehicle"`` and ``"box"`` a point of the set, not a uniform one)."""
    rows = x0.shape[0]
    m = geometry.entries(x0).reshape(rows, -1)
    v = jnp.concatenate([noise[:, :-2] * m, noise[:, -2:]], axis=1)
    u = (v / jnp.sqrt(jnp.sum(v * v, axis=1, keepdims=True)))[:, :-2] * eps[:, None]
    scale = jnp.asarray(geometry.scale, x0.dtype)
    return project(geometry, x0, x0 + u.reshape(x0.shape) / scale, eps)


@dataclass(frozen=True)
class ThreatModel:
    """Which entries an attacker may touch and how its budget is measured (module docstring):
    ``rows`` one of :data:`ROWS`, ``features`` a subset of :data:`FEATURES`, ``norm`` one of
    :data:`NORMS`, ``world``: the budget in metres and m/s (else normalised units),
    ``present_only``: rows of absent vehicles stay zero; ``attacker``: what physical attacker
    it stands for."""

    name: str
    rows: str = "all"
    features: tuple[str, ...] = FEATURES
    norm: str = "l2"
    world: bool = True
    present_only: bool = False
    attacker: str = ""

    def __post_init__(self):
        object.__setattr__(self, "features", tuple(str(f) for f in self.features))
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"a threat model needs a name, got {self.name!r}")
        if self.rows not in ROWS:
            raise ValueError(f"threat model {self.name!r}: rows must be one of "
                             f"{', '.join(ROWS)}, got {self.rows!r}")
        bad = [f for f in self.features if f not in FEATURES]
        if bad or len(set(self.features)) != len(self.features):
            raise ValueError(f"threat model {self.name!r}: features must be distinct names from "
                             f"{', '.join(FEATURES)}, got {list(self.features)}")
        if not self.features:
            raise ValueError(f"threat model {self.name!r} touches nothing: name at least one of "
                             f"the features {', '.join(FEATURES)}")
        if self.norm not in NORMS:
            raise ValueError(f"threat model {self.name!r}: norm must be one of "
                             f"{', '.join(NORMS)}, got {self.norm!r}")

    @property
    def is_paper(self) -> bool:
        """The paper's threat model: every entry, ℓ2, normalised units (the loop's own path)."""
        return (self.rows == "all" and set(self.features) == set(FEATURES)
                and self.norm == "l2" and not self.world and not self.present_only)

    @property
    def units(self) -> str:
        """The budget's units: ``"normalised"``, or the touched features' world units."""
        if not self.world:
            return "normalised"
        return " and ".join(dict.fromkeys(UNITS[f] for f in self.features))

    def mask(self, vehicles: int = 5) -> np.ndarray:
        """``(vehicles, 4)`` float32: 1 on the rows and features it may touch."""
        rows = np.zeros(vehicles, bool)
        if self.rows in ("all", "ego"):
            rows[0] = True
        if self.rows in ("all", "others"):
            rows[1:] = True
        feats = np.array([f in self.features for f in FEATURES])
        return (rows[:, None] & feats[None, :]).astype(np.float32)

    def geometry(self, scale=None, vehicles: int = 5) -> Geometry | None:
        """The concrete geometry for a road of world ``scale (4,)`` (:func:`world_scale`,
        default highway-fast's), or None for the paper's threat model (PGD's own path, to the
        bit)."""
        if self.is_paper:
            return None
        s = np.ones(4, np.float32) if not self.world else np.asarray(
            world_scale() if scale is None else scale, np.float32)
        if s.shape != (4,) or not np.all(s > 0):
            raise ValueError(f"scale must be 4 positive numbers (x, y, vx, vy), got {s}")
        return Geometry(tuple(map(tuple, self.mask(vehicles).tolist())),
                        tuple(float(v) for v in s), self.norm, bool(self.present_only))

    def on(self, scenario) -> Geometry | None:
        """:meth:`geometry` on the road of ``scenario`` (a :class:`jaxguard.envs.Scenario`:
        its :func:`scenario_scale`), or None for the paper's threat model."""
        return self.geometry(scenario_scale(scenario)) if self.world else self.geometry()

    def as_dict(self, scale=None) -> dict:
        """For a results file's ``meta.threat``: the name, units and what it touches."""
        s = world_scale() if scale is None else np.asarray(scale)
        return {"name": self.name, "units": self.units, "rows": self.rows,
                "features": list(self.features), "norm": self.norm,
                "present_only": self.present_only, "attacker": self.attacker,
                "world_scale": {f: float(v) for f, v in zip(FEATURES, s)}}


def world_delta(delta, scale=None) -> dict:
    """What recorded perturbations ``delta (n, V, 4)`` (normalised units, the ego first) are in
    the world, for a report: per feature of :data:`FEATURES` (in m and m/s, ``scale`` the
    road's :func:`world_scale`, default highway-fast's), the median over the n states of the
    ego's |δ| (``ego``) and of the largest |δ| over the other vehicles (``others_max``); the
    median over states of the largest other vehicle's shift in position (``others_shift_m``,
    √(Δx² + Δy²)) and in velocity (``others_shift_ms``); and ``ego_energy_share``, the ego
    row's part of Σ‖δ‖² over the states in the budget's own (normalised) units. The medians
    are over states, each its own largest vehicle: the attack spends its budget where one
    vehicle matters, not spread evenly."""
    d = np.asarray(delta, np.float64)
    if d.ndim != 3 or d.shape[1] < 1 or d.shape[2] != len(FEATURES) or not len(d):
        raise ValueError(f"delta must have shape (n >= 1, V, {len(FEATURES)}), got {d.shape}")
    s = np.asarray(world_scale() if scale is None else scale, np.float64)
    u = np.abs(d) * s  # world units per entry
    total = float(np.sum(d * d))
    out = {"states": len(d),
           "ego": {f: float(np.median(u[:, 0, i])) for i, f in enumerate(FEATURES)},
           "ego_energy_share": float(np.sum(d[:, 0] ** 2) / total) if total > 0 else None}
    if d.shape[1] > 1:
        out["others_max"] = {f: float(np.median(u[:, 1:, i].max(axis=1)))
                             for i, f in enumerate(FEATURES)}
        out["others_shift_m"] = float(np.median(np.hypot(u[:, 1:, 0], u[:, 1:, 1]).max(1)))
        out["others_shift_ms"] = float(np.median(np.hypot(u[:, 1:, 2], u[:, 1:, 3]).max(1)))
    return out


class Envelope(NamedTuple):
    """A published perception stack's average error on the attributes the observation has:
    the nuScenes detection benchmark's mean Average Translation Error (mATE: the 2-D centre
    distance of matched detections, metres) and mean Average Velocity Error (mAVE: the 2-D
    velocity error, m/s), each averaged over classes and recall levels (Caesar et al., CVPR
    2020). A perturbation of the other vehicles of that size is one the stack itself makes on
    a clean day (docs/attacks.md, 'The error envelope')."""

    name: str
    detector: str
    modality: str
    translation_m: float
    velocity_ms: float
    source: str

    @property
    def per_vehicle(self) -> float:
        """One vehicle's error in the perception threat model's norm: √(mATE² + mAVE²), its
        centre and velocity errors together (m and m/s, as ε mixes them)."""
        return math.hypot(self.translation_m, self.velocity_ms)


ENVELOPES = (
    Envelope("lidar", "CenterPoint (voxel 0.075 m)", "LiDAR", 0.2880, 0.2155,
             "OpenPCDet's model zoo, nuScenes val: mATE 28.80, mAVE 21.55 (×100; "
             "github.com/open-mmlab/OpenPCDet, README, 'NuScenes 3D Object Detection "
             "Baselines'); CenterPoint: Yin, Zhou and Krähenbühl, CVPR 2021"),
    Envelope("camera", "BEVFormer-Base", "camera", 0.6726, 0.3941,
             "RoboBEV's clean row, nuScenes val: mATE 0.6726, mAVE 0.3941 "
             "(github.com/Daniel-xsy/RoboBEV, docs/results/BEVFormer-Base.md); BEVFormer: Li et "
             "al., ECCV 2022"),
)
"""The error envelopes a budget in world units is measured against: a LiDAR detector and a
camera-only one, both on nuScenes val."""


def envelope_multiples(eps, threat: ThreatModel) -> dict[str, float] | None:
    """``eps`` (in ``threat``'s units) as multiples of each envelope's per-vehicle error, for a
    threat model on the other vehicles' positions and speeds in world units (None for the
    others: the envelopes are a perception stack's, not a GPS's)."""
    if eps is None or not threat.world or threat.rows != "others":
        return None
    return {e.name: float(eps) / e.per_vehicle for e in ENVELOPES}


PAPER = ThreatModel(
    "paper", world=False,
    attacker="the paper's: any change of the normalised observation, the ego's own state "
             "included, ℓ2 over all 20 entries (a white-box attacker on the agent's input)")
PERCEPTION = ThreatModel(
    "perception", rows="others", present_only=True,
    attacker="a spoofed or mis-detected object list: the other vehicles' positions (m) and "
             "speeds (m/s) as the perception stack reports them, ℓ2 over their changes")
LOCALISATION = ThreatModel(
    "localisation", rows="ego",
    attacker="GPS / odometry spoofing: the ego car's own position (m) and speed (m/s)")

THREATS: dict[str, ThreatModel] = {t.name: t for t in (PAPER, PERCEPTION, LOCALISATION)}
"""The named threat models; :func:`register` adds one."""


def register(threat: ThreatModel) -> ThreatModel:
    """Make ``threat`` reachable by name (:func:`get`, ``--threat``); a taken name is refused."""
    if not isinstance(threat, ThreatModel):
        raise TypeError(f"register takes a threats.ThreatModel, got {type(threat).__name__}")
    if THREATS.setdefault(threat.name, threat) is not threat:
        raise ValueError(f"threat model name {threat.name!r} is taken")
    return threat


def unregister(name: str) -> None:
    """Remove a threat model :func:`register` added (the named ones stay)."""
    own = ("paper", "perception", "localisation")
    if name in own or name not in THREATS:
        added = sorted(set(THREATS) - set(own))
        raise ValueError(f"unregister removes a registered threat model, got {name!r}: "
                         f"registered are {added}")
    del THREATS[name]


def get(name: str) -> ThreatModel:
    """The threat model ``name``, or a ValueError naming the choices."""
    if name not in THREATS:
        raise ValueError(f"unknown threat model {name!r}: expected one of {', '.join(THREATS)}")
    return THREATS[name]


def check_budget(eps) -> float:
    """``eps`` as a float if it is a finite budget >= 0, else a ValueError naming it."""
    if isinstance(eps, bool) or not isinstance(eps, numbers.Real) or not (
            math.isfinite(eps) and eps >= 0):
        raise ValueError(f"a budget must be a finite number >= 0, got {eps!r}")
    return float(eps)
