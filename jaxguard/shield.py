"""The action shield: each action checked against every scene a bounded perception error
allows (docs/shield.md).

If the reported objects may be off by r (a threat model's set of radius r around the received
observation, :mod:`jaxguard.threats`), an action is let through only if it is safe for every
true scene in that set. Its safety margin (metres) is RSS's idea (Shalev-Shwartz et al., 2017:
keep a distance from which the worst reasonable behaviour of the others can still be answered)
with highway-env's own dynamics (highway-env 1.12, ``MDPVehicle`` and ``ControlledVehicle``):

* the ego's speed follows its controller exactly, frame by frame, ``v ← v + (v_target − v)·dt
  / 0.6 s`` (``KP_A``; 5 frames a step on highway-fast, 15 on highway-v0), towards one of the
  target speeds 20, 25, 30 m/s: FASTER and SLOWER move one index from the speed nearest the
  current one, IDLE and the lane changes keep it (after a step of tracking the speed is within
  1.4 m/s of its target, so the target is the nearest one); **there is no stop**;
* the action holds for one policy step, then the ego answers (the RSS response) on every
  later step of the ``horizon`` by one of its plans (:func:`plans`): SLOWER throughout, or
  SLOWER with one lane change on one of those steps; an action is as safe as its best plan
  (recursive feasibility over the horizon: an action that leaves no way out is unsafe);
* a plan ends with a terminal condition (``Rule.settle_time``): the ego must not be closing
  on a vehicle it is in conflict with faster than the gap left allows for that long, the ego
  holding its end speed and the other the speed it was seen with;
* a lane change moves the ego across by the measured profile :data:`LANE_PROGRESS` (most of it
  within one step, all of it within two), between a slowest and a fastest reading;
* every other vehicle it sees keeps its lateral speed and accelerates by at most ``rear_accel``
  when behind, brakes by at most ``front_brake`` when ahead (highway-env's IDM clips both at
  6 m/s²);
* two vehicles (5 m × 2 m) conflict while their lateral distance is below 2 m + the
  ``lateral_margin``; while they do, the gap between their centres must stay above 5 m + the
  ``buffer``.

The margin of a plan is the smallest of those clearances over the vehicles and the frames
of the horizon and its terminal frame (:data:`CAP` when nothing is in conflict); an action's
is its best plan's. Each clearance is linear in the perturbed entries (the vehicle's x and
vx, the ego's own speed), so its worst case over an ℓ2 ball is exact: ``nominal − r·‖a‖``
(``‖a‖₁`` for a box, per row for the per-vehicle norm); the minimum over vehicles and frames
of those worst cases is the exact worst case of a plan's minimum, and the largest over the
plans of those is a sound bound of the action's (exact with one plan per action).
Whether a vehicle is in conflict depends on the lateral entries and the lane the ego is in:
there each entry is moved by its whole share of the budget at once (a box around the ball), a
sound, looser bound, and so is the ``max`` that picks a vehicle's side (ahead or behind). What
the bound assumes: the true scene lies in the threat set around the received observation (the
attacker stays within r), the vehicles present are the ones received (nobody hidden or
invented), and the others move as said above. What it does not cover: vehicles it does not see
(more than 10 m behind, or beyond the four nearest), and others that change lanes after the
observation (a cut-in).

:meth:`Shield.act` lets the agent's action through when its worst-case margin is ≥ 0; else
the first safe action of :data:`PREFERENCE` (keep the lane before swerving, IDLE before
SLOWER); where none is safe at r, the same at the largest of the radii r·:data:`LEVELS` at
which one is (its guarantee shrinks to that radius), and where none is safe even on the
received scene, the action with the largest margin there. It never stops the drive. As the
rollout engine's ``decision`` (:func:`jaxguard.attacked_rollouts.run_conditions`) it records,
per step, the five margins, whether it overrode the agent and whether any action was safe.
"""

from __future__ import annotations

import functools
import math
import numbers
from dataclasses import asdict, dataclass
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from jaxguard import envs, threats

LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER = range(5)

CAP = 100.0
"""A margin (m) where nothing is in conflict over the horizon: plenty of room."""
LENGTH = 5.0
"""highway-env's ``Vehicle.LENGTH`` (m): two centres closer than this along the road collide."""
WIDTH = 2.0
"""highway-env's ``Vehicle.WIDTH`` (m): two centres closer than this across the road overlap."""
TAU_ACC = 0.6
"""highway-env's ``ControlledVehicle.TAU_ACC`` (s): the ego's speed controller."""
LANE_PROGRESS = (
    (0.0, 0.0), (0.10, 0.28), (0.40, 0.56), (0.58, 0.76), (0.72, 0.88), (0.80, 0.96),
    (0.86, 1.0), (0.90, 1.0), (0.93, 1.0), (0.95, 1.0), (0.96, 1.0))
"""The share of a lane change done after 0, 0.2, …, 2 s (then (0.96, 1)): the slowest and the
fastest of highway-env's lateral controller at 20, 25 and 30 m/s, at 5 and 15 frames a second
(measured, docs/shield.md: at 1 s 0.90–0.93 done at 5 Hz, 0.85–0.86 at 15 Hz; at 2 s
0.98–1.0), widened by about 0.05 either way."""

PREFERENCE = np.array([
    [IDLE, SLOWER, FASTER, LANE_RIGHT],       # LANE_LEFT unsafe: keep the lane, then the other way
    [SLOWER, FASTER, LANE_LEFT, LANE_RIGHT],  # IDLE
    [IDLE, SLOWER, FASTER, LANE_LEFT],        # LANE_RIGHT
    [IDLE, SLOWER, LANE_LEFT, LANE_RIGHT],    # FASTER
    [IDLE, FASTER, LANE_LEFT, LANE_RIGHT],    # SLOWER
], np.int32)
"""Row a: the actions tried, in order, when the agent's action a is unsafe: keep the lane before
swerving; IDLE before SLOWER where both are safe."""

KNOWN_DYNAMICS = {
    "highway-fast-v0": {"simulation_frequency": 5, "policy_frequency": 1, "lanes_count": 3},
    "highway-v0": {"simulation_frequency": 15, "policy_frequency": 1, "lanes_count": 4},
}
"""The scenarios whose dynamics the rule knows (highway-env's defaults; a scenario's config may
change them): a straight road of parallel lanes, IDM traffic, the ego an MDPVehicle."""
TARGET_SPEEDS = (20.0, 25.0, 30.0)
"""``MDPVehicle.DEFAULT_TARGET_SPEEDS`` (m/s)."""


# --------------------------------------------------------------------------- the rule


@dataclass(frozen=True)
class Rule:
    """The constants of the safety rule (module docstring): what it assumes of the others and
    how much room it keeps."""

    horizon: int = 3
    """Policy steps looked ahead: the action's own step, then ``horizon − 1`` steps of the
    ego's response (:func:`plans`)."""
    escape: bool = True
    """Whether the response may change lanes once (:func:`plans`); False: SLOWER only."""
    settle_time: float = 3.0
    """s: the terminal condition of a plan. At the horizon's end the ego must not close on
    a vehicle it is in conflict with faster than the gap left (beyond the car length and
    the buffer) allows for ``settle_time`` more seconds, the ego holding its end speed and
    the other the speed it was seen with (its deviation by the rule kept). The ego cannot
    slow below its lowest target speed, so a lane whose traffic ahead drives slower is a
    trap the horizon alone does not see; 0: no terminal condition."""
    front_brake: float = 1.0
    """m/s²: the most a vehicle ahead is assumed to brake (IDM clips at 6), for at most
    ``brake_time``; then it keeps its speed."""
    brake_time: float = 1.0
    """s: how long a vehicle ahead may brake at ``front_brake`` within the horizon."""
    rear_accel: float = 1.0
    """m/s²: the most a vehicle behind is assumed to accelerate over the horizon."""
    buffer: float = 0.5
    """m: the gap kept between two vehicles in conflict beyond the car length (5 m), for what
    the model leaves out (the ego's heading in a lane change, the frames between samples)."""
    lateral_margin: float = 0.1
    """m: added to the width (2 m) within which two vehicles conflict."""
    lateral_time: float = 0.6
    """s: how long another vehicle is assumed to keep the lateral speed it was seen with
    (a lane change it has begun), after which it holds its lateral position."""

    def __post_init__(self):
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, numbers.Integral) \
                or not 1 <= self.horizon <= 5:
            raise ValueError(f"horizon must be an integer number of policy steps in 1..5, got "
                             f"{self.horizon!r}")
        if not isinstance(self.escape, (bool, np.bool_)):
            raise TypeError(f"escape must be True or False, got {self.escape!r}")
        object.__setattr__(self, "escape", bool(self.escape))
        for name in ("front_brake", "brake_time", "rear_accel", "buffer", "lateral_margin",
                     "lateral_time", "settle_time"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not (
                    math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
            object.__setattr__(self, name, float(v))

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Road:
    """The dynamics of one scenario, as the rule needs them: frames per policy step, the frame
    length (s), the lane count, the target speeds and the world scale of the observation."""

    frames: int
    dt: float
    lanes: int
    target_speeds: tuple
    scale: tuple

    @property
    def lane_width(self) -> float:
        return threats.LANE_WIDTH


def road_of(scenario: envs.Scenario | None = None) -> Road:
    """:class:`Road` of ``scenario`` (default: the paper's), or a ValueError naming a scenario
    whose dynamics the rule does not know (:data:`KNOWN_DYNAMICS`) or whose observation is not
    the paper's relative, normalised x, y, vx, vy."""
    scenario = envs.PAPER_SCENARIO if scenario is None else scenario
    if not isinstance(scenario, envs.Scenario):
        raise TypeError(f"scenario must be a jaxguard.envs.Scenario or None, got "
                        f"{type(scenario).__name__}")
    if scenario.id not in KNOWN_DYNAMICS:
        raise ValueError(f"the shield knows the dynamics of {', '.join(KNOWN_DYNAMICS)}, not "
                         f"{scenario.id!r} (its road, traffic and ego vehicle are another "
                         "model)")
    cfg = {**KNOWN_DYNAMICS[scenario.id], **scenario.config}
    obs = envs._kinematics(cfg.get("observation") or {})
    if list(obs["features"]) != list(threats.FEATURES) or obs["absolute"] or not obs[
            "normalize"] or obs["see_behind"]:
        raise ValueError(f"{scenario.id}: the shield reads the paper's observation (features "
                         f"{list(threats.FEATURES)}, relative, normalised, not seeing behind), "
                         f"got {obs}")
    sim, pol = int(cfg["simulation_frequency"]), int(cfg["policy_frequency"])
    if sim < 1 or pol < 1 or sim % pol:
        raise ValueError(f"{scenario.id}: simulation_frequency {sim} must be a multiple of "
                         f"policy_frequency {pol}")
    speeds = tuple(float(v) for v in (cfg.get("action") or {}).get("target_speeds",
                                                                     TARGET_SPEEDS))
    return Road(sim // pol, 1.0 / sim, int(cfg["lanes_count"]), speeds,
                tuple(float(v) for v in threats.scenario_scale(scenario)))


# --------------------------------------------------------------------------- the margins


class _Threat:
    """The threat set as the bound reads it: per entry (V, 4) the world units one unit of
    budget moves it by (``per``, 0 where untouched) and the norm."""

    def __init__(self, threat: threats.ThreatModel, road: Road, vehicles: int):
        world = np.asarray(road.scale, np.float64)
        if threat.is_paper:
            mask, unit, norm = np.ones((vehicles, 4)), world, "l2"
            self.present_only = False
        else:
            geo = threat.geometry(world if threat.world else None, vehicles)
            mask, unit, norm = np.asarray(geo.mask), world / np.asarray(geo.scale), geo.norm
            self.present_only = geo.present_only
        self.per = mask * unit[None, :]
        self.norm = norm


def plans(rule: Rule) -> np.ndarray:
    """``(P, horizon)`` int32: the action sequences the rule looks through, the first action
    first (every one of the five), then the ego's response on the later steps: SLOWER
    throughout, or (``escape``) SLOWER with one lane change, left or right, on one later
    step. An action is safe if one of its plans is: the ego cannot stop (20 m/s at the least)
    and traffic ahead may drive slower than that, so the way out of a lane that closes may be
    the next lane, and an action that leaves none is not safe (recursive feasibility over the
    horizon, docs/shield.md)."""
    tails = [[SLOWER] * (rule.horizon - 1)]
    if rule.escape:
        for k in range(1, rule.horizon):
            for lane in (LANE_LEFT, LANE_RIGHT):
                tail = [SLOWER] * (rule.horizon - 1)
                tail[k - 1] = lane
                tails.append(tail)
    return np.array([[a, *tail] for a in range(5) for tail in tails], np.int32)


def _speed_terms(road: Road, rule: Rule):
    """Per base speed index n (the target nearest the ego's speed) and plan p
    (:func:`plans`): the ego's extra displacement over constant speed at every frame of the
    horizon, ``v0·A[k] + B[n, p, k]`` (A (K,) the same for every target, as the controller is
    linear in v0), and the ego's speed at the end, ``c^K·v0 + V[n, p]``. K = horizon ·
    frames + 1 frames (0 first). FASTER and SLOWER move the target one index, the other
    actions keep it."""
    speeds = np.asarray(road.target_speeds, np.float64)
    n_idx = len(speeds)
    frames, dt = road.frames, road.dt
    c = 1.0 - dt / TAU_ACC
    k_total = rule.horizon * frames
    a = np.zeros(k_total + 1)
    table = plans(rule)
    b = np.zeros((n_idx, len(table), k_total + 1))
    v_end = np.zeros((n_idx, len(table)))
    # A: with v_j = c^j v0 + B_j, the displacement beyond v0·t is dt·Σ_{j<k} (c^j − 1)·v0
    a[1:] = dt * np.cumsum(c ** np.arange(k_total) - 1.0)
    for n in range(n_idx):
        for p, plan in enumerate(table):
            v, idx, out = 0.0, n, np.zeros(k_total + 1)
            for j in range(k_total):
                if j % frames == 0:  # a new policy step: its action moves the target speed
                    act = plan[j // frames]
                    idx = int(np.clip(idx + (act == FASTER) - (act == SLOWER), 0, n_idx - 1))
                out[j + 1] = out[j] + dt * v
                v = v + (speeds[idx] - v) * dt / TAU_ACC
            b[n, p], v_end[n, p] = out, v
    return a, b, v_end


def _progress(road: Road, rule: Rule) -> np.ndarray:
    """``(K, 2)``: the slowest and fastest share of a lane change done at each frame."""
    table = np.asarray(LANE_PROGRESS)
    t = np.arange(rule.horizon * road.frames + 1) * road.dt
    grid = np.arange(len(table)) * 0.2
    return np.stack([np.interp(t, grid, table[:, 0]), np.interp(t, grid, table[:, 1])], -1)


def _lateral_terms(road: Road, rule: Rule):
    """Per plan p (:func:`plans`) the lane moves it makes: ``first (P,)`` the lane shift of its
    first action (−1, 0, +1; 0 converges to the lane's centre with the same profile),
    ``later (P,)`` the shift of the lane change on a later step (0 if none), ``prog_later (P,
    K, 2)`` that one's progress envelope, started on its step (0 before it). The ego's offset
    across is the sum of the two moves, each within its envelope (highway-env's lateral
    controller is close to linear in the offset it is given)."""
    table = plans(rule)
    shift = np.array([-1, 0, 1, 0, 0])
    first = shift[table[:, 0]]
    base = _progress(road, rule)
    later = np.zeros(len(table), np.int64)
    prog_later = np.zeros((len(table), *base.shape))
    for p, plan in enumerate(table):
        for step in range(1, rule.horizon):
            if plan[step] in (LANE_LEFT, LANE_RIGHT):
                later[p] = shift[plan[step]]
                k0 = step * road.frames
                prog_later[p, k0:] = base[:base.shape[0] - k0]
    return first, later, prog_later


@functools.lru_cache(maxsize=32)
def _tables(road: Road, rule: Rule):
    """The per-frame tables of :func:`margins_fn`, the K frames of the horizon and one more,
    the terminal frame (``Rule.settle_time`` after the end): ``a (K+1,)``, ``b (n, P, K+1)``
    (the ego's displacement, holding its end speed in the terminal frame), ``t_long`` (the
    time the others' seen speeds act over), ``t_dyn`` (the time their deviations by the rule
    and their lateral moves act over: the end's in the terminal frame), the lane-change
    envelopes (the end's in the terminal frame)."""
    a, b, v_end = _speed_terms(road, rule)
    k_total = rule.horizon * road.frames
    t = np.arange(k_total + 1) * road.dt
    c = 1.0 - road.dt / TAU_ACC
    ts = rule.settle_time
    # the terminal frame: the ego holds its end speed c^K·v0 + v_end for ts more seconds
    a = np.append(a, a[-1] + ts * (c ** k_total - 1.0))
    b = np.concatenate([b, (b[..., -1] + ts * v_end)[..., None]], -1)
    t_long = np.append(t, t[-1] + ts)
    t_dyn = np.append(t, t[-1])
    first, later, prog_later = _lateral_terms(road, rule)
    prog = _progress(road, rule)
    prog = np.concatenate([prog, prog[-1:]])
    prog_later = np.concatenate([prog_later, prog_later[:, -1:]], 1)
    return (a.astype(np.float32), b.astype(np.float32), t_long.astype(np.float32),
            t_dyn.astype(np.float32), prog.astype(np.float32), first.astype(np.int32),
            later.astype(np.int32), prog_later.astype(np.float32))


def _amin(x: jax.Array) -> jax.Array:
    """The minimum over the last axis, its gradient on the element picked (``jnp.min``'s
    gradient finds the minimum again by equality, which a jitted, fused recomputation can
    miss by a rounding, leaving a zero gradient for the attackers)."""
    i = jnp.argmin(x, axis=-1)
    return jnp.take_along_axis(x, i[..., None], axis=-1)[..., 0]


def _sqrt(u: jax.Array) -> jax.Array:
    """√max(u, 0) with a zero gradient at 0 (attackers differentiate the margins)."""
    pos = u > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, u, 1.0)), 0.0)


def margins_fn(road: Road, rule: Rule, threat: _Threat | None, r: float, obs: jax.Array,
               *, smooth: float | None = None) -> jax.Array:
    """``(R, 5)``: each action's worst-case margin (m) over the threat set of radius ``r``
    around the received rows ``obs (R, V, 4)`` (``threat`` None or ``r`` 0: the margin of the
    scene ``obs`` itself). Traceable. ``smooth`` (m): a smooth surrogate for attackers (the
    minimum over vehicles and frames a soft-min at that temperature, the conflict gate a
    sigmoid of that width); None: the exact margin."""
    obs = jnp.asarray(obs, jnp.float32)
    rows, vehicles = obs.shape[0], obs.shape[1]
    scale = jnp.asarray(road.scale, jnp.float32)
    w = obs * scale
    a_tab, b_tab, t, t_dyn, prog, first, later, prog_later = (
        jnp.asarray(v) for v in _tables(road, rule))
    n_plans = b_tab.shape[1]
    speeds = jnp.asarray(road.target_speeds, jnp.float32)
    n_idx = speeds.shape[0]

    y_e, v_e = w[:, 0, 1], w[:, 0, 2]
    dx, dy, dvx = w[:, 1:, 0], w[:, 1:, 1], w[:, 1:, 2]
    vy_o = w[:, 1:, 3] + w[:, :1, 3]  # the other's own lateral speed (its row is relative)
    present = jnp.any(obs[:, 1:] != 0, axis=-1)

    if threat is None or r == 0:
        per = jnp.zeros((vehicles, 4), jnp.float32)
        norm = "l2"
    else:
        per = jnp.asarray(threat.per, jnp.float32)
        norm = threat.norm
    rad = jnp.float32(r) * per  # (V, 4): the most one entry may move, in world units

    # --- which target speeds: the index nearest the ego's speed, over its uncertainty
    def nearest(v):
        step = (speeds[-1] - speeds[0]) / jnp.maximum(n_idx - 1, 1)
        return jnp.clip(jnp.round((v - speeds[0]) / step), 0, n_idx - 1).astype(jnp.int32)

    n_lo, n_hi = nearest(v_e - rad[0, 2]), nearest(v_e + rad[0, 2])
    # the candidates n_lo, n_lo + 1, …, n_hi, as many as the budget on the ego's speed can
    # span (known before tracing: one where it is untouched, as under perception), the
    # surplus repeating n_hi (which leaves the minimum over them as it is)
    rad_v = float(r) * float(threat.per[0, 2]) if threat is not None and r else 0.0
    step_v = (road.target_speeds[-1] - road.target_speeds[0]) / max(len(road.target_speeds) - 1,
                                                                    1)
    n_cand = 1 if rad_v == 0 else min(len(road.target_speeds), int(2 * rad_v // step_v) + 2)
    cand = jnp.minimum(n_lo[:, None] + jnp.arange(n_cand)[None], n_hi[:, None])  # (R, C)

    # --- who may be in conflict: the ego's lateral corridor against the other's
    lw = road.lane_width
    lane_c = jnp.arange(road.lanes, dtype=jnp.float32) * lw
    l_lo = jnp.clip(jnp.round((y_e - rad[0, 1]) / lw), 0, road.lanes - 1).astype(jnp.int32)
    l_hi = jnp.clip(jnp.round((y_e + rad[0, 1]) / lw), 0, road.lanes - 1).astype(jnp.int32)

    def corridor(lane):
        """(R, P, K, 2): the ego's lateral offset range from where it is now, per plan, for
        the ego's lane ``lane (R,)`` (keep-lane actions converge to its centre with the same
        profile; a later lane change adds its own move from its step on)."""
        tgt0 = jnp.clip(lane[:, None] + first[None], 0, road.lanes - 1)  # (R, P)
        tgt1 = jnp.clip(tgt0 + later[None], 0, road.lanes - 1)
        off0 = lane_c[tgt0] - y_e[:, None]  # (R, P): where its first target lane's centre is
        off1 = lane_c[tgt1] - lane_c[tgt0]  # and the later move's
        a0, b0 = off0[..., None] * prog[None, None, :, 0], off0[..., None] * prog[None, None, :, 1]
        a1 = off1[..., None] * prog_later[None, :, :, 0]
        b1 = off1[..., None] * prog_later[None, :, :, 1]
        lo_k = jnp.minimum(a0, b0) + jnp.minimum(a1, b1)
        hi_k = jnp.maximum(a0, b0) + jnp.maximum(a1, b1)
        return jnp.stack([lo_k, hi_k], -1)

    lanes_all = jnp.arange(road.lanes)
    cors = jax.vmap(lambda ln: corridor(jnp.full((rows,), ln, jnp.int32)), out_axes=1)(
        lanes_all)  # (R, L, 5, K, 2)
    lane_ok = (lanes_all[None] >= l_lo[:, None]) & (lanes_all[None] <= l_hi[:, None])
    e_lo = jnp.min(jnp.where(lane_ok[:, :, None, None], cors[..., 0], jnp.inf), 1)
    e_hi = jnp.max(jnp.where(lane_ok[:, :, None, None], cors[..., 1], -jnp.inf), 1)
    # the ego's own y moves its corridor: its whole share of the budget (a box, sound)
    e_lo, e_hi = e_lo - rad[0, 1], e_hi + rad[0, 1]  # (R, P, K)

    # the other keeps its lateral speed for at most lateral_time (under highway-env's lateral
    # controller the offset left to a lane change's end is about 0.6 s of its lateral speed)
    t_lat = jnp.minimum(t_dyn, rule.lateral_time)  # (K,)
    move = vy_o[:, :, None] * t_lat[None, None]  # (R, O, K)
    o_lo = dy[:, :, None] + jnp.minimum(move, 0.0)
    o_hi = dy[:, :, None] + jnp.maximum(move, 0.0)
    gap_lat = jnp.maximum(o_lo[:, None] - e_hi[:, :, None], e_lo[:, :, None] - o_hi[:, None])
    need_lat = jnp.maximum(gap_lat - (WIDTH + rule.lateral_margin), 0.0)  # (R, P, O, K)

    # what one unit of budget moves: the other's interval across (its y, its vy and the
    # ego's vy, over t_lat), its clearance along (its x, its vx over t, the ego's speed
    # through the controller's A)
    py, pvy, pvy0 = per[1:, 1][:, None], per[1:, 3][:, None], per[0, 3]
    px, pvx, pvx0 = per[1:, 0][:, None], per[1:, 2][:, None], per[0, 2]
    lat_row = _sqrt(py ** 2 + (pvy * t_lat[None]) ** 2)  # (O, K)
    lat_ego = pvy0 * t_lat[None]
    long_row = _sqrt(px ** 2 + (pvx * t[None]) ** 2)
    long_ego = jnp.abs(pvx0 * a_tab)[None]  # (1, K)
    rr = jnp.float32(r)
    if r == 0:  # the scene itself: nothing to spend (and no sqrt at 0 in the gradient)
        possible = need_lat <= 0
        drop = jnp.zeros_like(need_lat)
    elif norm == "box":  # every entry its own budget: across and along independent
        possible = need_lat <= rr * (py + pvy * t_lat[None] + lat_ego)
        drop = rr * (px + pvx * t[None] + long_ego) * jnp.ones_like(need_lat)
    else:
        if norm == "vehicle":  # the ego's row and the other's each have r
            need_row = jnp.maximum(need_lat - rr * lat_ego, 0.0)
            n_lat = lat_row
        else:  # ℓ2: across and along share one budget, ‖across‖² + ‖along‖² ≤ r²
            need_row = need_lat
            n_lat = _sqrt(lat_row ** 2 + lat_ego ** 2)
        cost = jnp.where(need_row > 0, need_row / jnp.maximum(n_lat, 1e-9), 0.0)
        cost = jnp.where((need_row > 0) & (n_lat <= 0), jnp.inf, cost)
        possible = cost <= rr
        left = _sqrt(rr ** 2 - jnp.minimum(cost, rr) ** 2)
        if norm == "vehicle":
            drop = left * long_row + rr * long_ego
        else:
            drop = left * _sqrt(long_row ** 2 + long_ego ** 2)
    possible = possible & present[:, None, :, None]  # (R, P, O, K)

    # --- the clearances, ahead and behind: (R, C, P, O, K), each at its worst over the
    # budget left once the vehicle is in conflict (exact for the ℓ2 ball along the road)
    extra = v_e[:, None, None, None] * a_tab[None, None, None, :] + b_tab[cand]  # (R, C, P, K)
    tt = t[None, None, None, None, :]
    base = dx[:, None, None, :, None] + dvx[:, None, None, :, None] * tt
    td = t_dyn[None, None, None, None, :]
    tb = jnp.minimum(td, rule.brake_time)  # braking for at most brake_time, then steady
    braked = 0.5 * rule.front_brake * tb ** 2 + rule.front_brake * tb * (td - tb)
    g_front = base - braked - extra[:, :, :, None, :]
    g_rear = base + 0.5 * rule.rear_accel * td ** 2 - extra[:, :, :, None, :]
    need = LENGTH + rule.buffer
    front_w = g_front - need - drop[:, None]
    rear_w = -g_rear - need - drop[:, None]
    if smooth is None:
        clear = jnp.maximum(front_w, rear_w)
        per_v = jnp.where(possible[:, None], clear, CAP)
        m = _amin(per_v.reshape(*per_v.shape[:3], -1))
    else:
        clear = smooth * jnp.logaddexp(front_w / smooth, rear_w / smooth)
        slack = (WIDTH + rule.lateral_margin) - gap_lat
        weight = jax.nn.sigmoid(slack / smooth) * present[:, None, :, None]
        if r > 0:
            weight = jnp.maximum(weight, possible.astype(weight.dtype))
        per_v = weight[:, None] * clear + (1 - weight[:, None]) * CAP
        flat = per_v.reshape(*per_v.shape[:3], -1)
        m = -smooth * jax.nn.logsumexp(-flat / smooth, axis=-1)
    m = jnp.minimum(m, CAP)  # (R, C, P)
    m = _amin(jnp.moveaxis(m, 1, -1))  # (R, P): the worst candidate
    # an action is as safe as its best plan (each plan's worst case is sound, so is their
    # largest: the worst case of the largest is at least the largest of the worst cases)
    return -_amin(-m.reshape(rows, 5, n_plans // 5))


def choose(margins: jax.Array, actions: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``(action (R,), overrode (R,), no_safe (R,))``: the agent's ``actions`` where their
    margin is ≥ 0, else the first safe action of :data:`PREFERENCE`, else the largest margin."""
    actions = jnp.asarray(actions, jnp.int32)
    safe = margins >= 0
    own = jnp.take_along_axis(safe, actions[:, None], 1)[:, 0]
    order = jnp.asarray(PREFERENCE)[actions]  # (R, 4)
    order_safe = jnp.take_along_axis(safe, order, 1)
    first = jnp.take_along_axis(order, jnp.argmax(order_safe, 1)[:, None], 1)[:, 0]
    # no safe action: the largest margin, ties (within 1 cm) to the agent's own action, then
    # in PREFERENCE's order (keep the lane)
    ranked = jnp.concatenate([actions[:, None], order], 1)  # (R, 5)
    top = jnp.take_along_axis(margins, ranked, 1) >= jnp.max(margins, 1, keepdims=True) - 0.01
    best = jnp.take_along_axis(ranked, jnp.argmax(top, 1)[:, None], 1)[:, 0]
    no_safe = ~jnp.any(safe, 1)
    out = jnp.where(own, actions, jnp.where(no_safe, best, first)).astype(jnp.int32)
    return out, out != actions, no_safe


LEVELS = (1.0, 0.75, 0.5, 0.25, 0.0)
"""Where no action is safe at the shield's radius r: the radii r·level tried next, in order
(0: the received scene itself), the first with a safe action deciding (:func:`choose_graded`)."""


def choose_graded(levels: jax.Array, actions: jax.Array
                  ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """:func:`choose` over margins at falling radii ``levels (L, R, 5)`` (the shield's own
    first): at the first radius where some action is safe, the agent's action if it is, else
    the first safe of :data:`PREFERENCE`; where none is safe at any, the largest margin of the
    last. So the action taken is safe for every scene within the largest radius of the list
    at which any action is, not only the largest margin at r, which an attacker beyond what a
    step can certify could steer (docs/shield.md). ``no_safe``: none safe at the first."""
    actions = jnp.asarray(actions, jnp.int32)
    picks = [choose(m, actions) for m in levels]
    out = picks[-1][0]
    for a, _, none in reversed(picks[:-1]):
        out = jnp.where(none, out, a)
    return out, out != actions, picks[0][2]


# --------------------------------------------------------------------------- the shield


def _radius(r) -> float:
    if isinstance(r, bool) or not isinstance(r, numbers.Real) or not (
            math.isfinite(r) and r >= 0):
        raise ValueError(f"the shield's radius r must be a finite number >= 0 (in the threat "
                         f"model's units), got {r!r}")
    return float(r)


def _threat(threat) -> threats.ThreatModel:
    if isinstance(threat, str):
        return threats.get(threat)
    if not isinstance(threat, threats.ThreatModel):
        raise TypeError(f"threat must be a threat model's name ({', '.join(threats.THREATS)}) "
                        f"or a jaxguard.threats.ThreatModel with a geometry, got "
                        f"{type(threat).__name__}")
    return threat


@dataclass(frozen=True)
class Shield:
    """The shield of radius ``r`` in ``threat``'s set, on ``road``'s dynamics, by ``rule``
    (module docstring; :func:`make` builds one). Hashable by value, so the rollout engine
    compiles its step once per setting. As the engine's ``decision``: the greedy action of
    the agent on what it received, then :meth:`act`; extras per step: ``agent_action``,
    ``overrode``, ``no_safe`` and ``margin_0`` … ``margin_4``."""

    threat: threats.ThreatModel
    r: float
    road: Road
    rule: Rule = Rule()
    vehicles: int = 5

    extras: ClassVar[tuple[str, ...]] = (
        "agent_action", "overrode", "no_safe", *(f"margin_{a}" for a in range(5)))

    def __post_init__(self):
        object.__setattr__(self, "r", _radius(self.r))
        if not isinstance(self.rule, Rule):
            raise TypeError(f"rule must be a shield.Rule, got {type(self.rule).__name__}")

    @property
    def _bound(self) -> _Threat:
        return _Threat(self.threat, self.road, self.vehicles)

    def margins_jax(self, obs: jax.Array, *, r: float | None = None,
                    smooth: float | None = None) -> jax.Array:
        """:meth:`margins`, traceable (``r``: another radius in the same threat set)."""
        r = self.r if r is None else _radius(r)
        return margins_fn(self.road, self.rule, self._bound, r, obs, smooth=smooth)

    def margins(self, obs):
        """``(R, 5)``: each action's worst-case margin (m) over the threat set, for received
        observations ``obs (R, V, 4)`` as the policy sees them; numpy in, numpy out (one
        compiled call), JAX in, JAX out (traceable)."""
        if isinstance(obs, np.ndarray):
            return np.asarray(_jit_margins(self)(jnp.asarray(self._check(obs))))
        return self.margins_jax(obs)

    def nominal(self, obs):
        """The margins of the scene ``obs`` itself (r = 0): what the worst case bounds."""
        if isinstance(obs, np.ndarray):
            return np.asarray(_jit_margins(self.at(0.0))(jnp.asarray(self._check(obs))))
        return margins_fn(self.road, self.rule, None, 0.0, obs)

    def act(self, obs, actions):
        """The actions it lets through ``(R,)`` int32 for the agent's ``actions (R,)`` on
        received ``obs (R, V, 4)`` (numpy in, numpy out; JAX in, JAX out)."""
        if isinstance(obs, np.ndarray):
            obs = self._check(obs)
            actions = np.asarray(actions)
            if actions.shape != (obs.shape[0],) or not np.issubdtype(actions.dtype, np.integer) \
                    or actions.size and (actions.min() < 0 or actions.max() > 4):
                raise ValueError(f"actions must be ({obs.shape[0]},) integers in 0..4, got "
                                 f"shape {actions.shape} dtype {actions.dtype}")
            return np.asarray(_jit_act(self)(jnp.asarray(obs), jnp.asarray(actions, jnp.int32)))
        return self.decide(obs, actions)[0]

    def decide(self, obs, actions):
        """``(action, overrode, no_safe, margins)``, traceable: :func:`choose_graded` at the
        radii r·:data:`LEVELS`, and the margins at r."""
        ms = [self.margins_jax(obs, r=self.r * lv) for lv in (LEVELS if self.r > 0 else (1.0,))]
        a, over, none = choose_graded(jnp.stack(ms), actions)
        return a, over, none, ms[0]

    def __call__(self, model, x, keys):
        """The rollout engine's ``decision`` (:func:`jaxguard.attacked_rollouts.make_step_fn`)."""
        logits, _ = model(x)
        agent = jnp.argmax(logits, -1).astype(jnp.int32)
        a, over, none, m = self.decide(x, agent)
        extras = {"agent_action": agent, "overrode": over, "no_safe": none}
        extras.update({f"margin_{i}": m[:, i] for i in range(5)})
        return a, extras

    def at(self, r: float) -> Shield:
        """The same shield at radius ``r``."""
        return Shield(self.threat, r, self.road, self.rule, self.vehicles)

    def _check(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, np.float32)
        if obs.ndim != 3 or obs.shape[1:] != (self.vehicles, 4):
            raise ValueError(f"obs must be received observations (R, {self.vehicles}, 4), got "
                             f"shape {obs.shape}")
        if not np.all(np.isfinite(obs)):
            raise ValueError("obs holds NaN or inf")
        return obs

    def as_dict(self) -> dict:
        """For a results file: the threat model's name, the radius, the rule, the road."""
        return {"threat": self.threat.name, "r": self.r, "rule": self.rule.as_dict(),
                "frames_per_step": self.road.frames, "lanes": self.road.lanes,
                "target_speeds": list(self.road.target_speeds)}


def shares(rec: dict) -> dict:
    """Of a run behind a shield (the engine's records ``overrode_seq`` and ``no_safe_seq``):
    the shares of all driven steps where it overrode the agent and where no action was safe
    at its radius; of a run without one, nothing (``{}``). Each share is there when its own
    record is (another deciding defence may name an extra ``overrode`` alone)."""
    out = {}
    for name, key in (("override", "overrode_seq"), ("no_safe", "no_safe_seq")):
        if key in rec:
            v = np.asarray(rec[key], np.float64)
            out[f"{name}_share"] = float(np.nanmean(v)) if np.isfinite(v).any() else 0.0
    return out


@functools.lru_cache(maxsize=64)
def _jit_margins(shield: Shield):
    return jax.jit(shield.margins_jax)


@functools.lru_cache(maxsize=64)
def jit_decide(shield: Shield):
    """``shield.decide``, compiled once per shield (cached)."""
    return jax.jit(shield.decide)


@functools.lru_cache(maxsize=64)
def _jit_act(shield: Shield):
    return jax.jit(lambda o, a: shield.decide(o, a)[0])


def make(threat, r, scenario: envs.Scenario | None = None, rule: Rule | None = None) -> Shield:
    """The shield of radius ``r`` (in ``threat``'s units: m and m/s for ``perception`` and
    ``localisation``, normalised for ``paper``) over ``threat``'s set (a name or a
    :class:`jaxguard.threats.ThreatModel`), on ``scenario``'s road (default: the paper's
    highway-fast). Bad settings are refused by name before any work: a negative, NaN or
    infinite radius, an unknown threat model or an object that is not one, a scenario whose
    dynamics the rule does not know."""
    r = _radius(r)
    threat = _threat(threat)
    road = road_of(scenario)
    vehicles = (envs.PAPER_SCENARIO if scenario is None else scenario).obs_shape[0]
    return Shield(threat, r, road, Rule() if rule is None else rule, vehicles)
