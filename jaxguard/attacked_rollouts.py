"""Attacked rollouts, batched: every (attack, ε) condition of a sweep in one vector env.

A condition's N episodes are the first N episodes of a seed stream of width W (``slots``,
default :data:`jaxguard.seeds.WIDTH`): slot j is seeded ``seed + j`` and keeps its first
``N // W + (j < N % W)`` episodes, so the stream's episode i is episode ``i // W`` of slot
``i % W`` (:func:`jaxguard.episodes.slot_quotas`; taking episodes in the order they finish would
favour short, i.e. crashed, episodes at the end of a run, and bias the crash rate upwards). Only
the ``min(W, N)`` slots that keep an episode run. Every condition uses the same seeds (common
random numbers: conditions differ only by the attack), and W never depends on the number of
conditions, so a condition's episodes are the same scenes whatever grid it runs in. At every
step one jitted call attacks all slots' observations with their own target and ε, through an
:data:`jaxguard.attacks.AttackFn` (the engine knows no attacker: the paper's PGD, a
detector-aware one or any other is handed in), and the agent acts greedily on what it received.
Records are ordered by (slot, episode).

A slot's trajectory depends only on its seed, its condition and the step count (the attack's
PRNG key of row i at vector step s is ``fold_in(fold_in(key, seed_i), s)``), so a condition
meets the same scenes and draws whether it runs alone or next to others. In exact arithmetic
its records are the same too; in floats XLA picks kernels by the batch's shape, so an
attacked row in a batch of another size can differ in the last bits, which PGD can amplify
(``docs/protocol.md``, 'Seeds and episodes'). By default one call is one batch: the same
call gives the same bits wherever it runs (``jaxguard.executors``). With ``block`` each
condition's slots run in fixed blocks, one jitted call per block, so a block gives the same
bits alone or beside any others: an executor may then split a call into condition × block
units.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from jaxguard import attacks, envs, seeds
from jaxguard import noise as noise_lib
from jaxguard import progress as progress_lib
from jaxguard.episodes import Book, slot_quotas
from jaxguard.policy import Actor, Policy, flatten_obs


@dataclass(frozen=True)
class Condition:
    """One cell of a sweep: an attack schedule at a budget ε."""

    attack: str
    eps: float

    def __post_init__(self):
        attacks.check_attack(self.attack, attacks.NAMED)
        if not np.isfinite(self.eps) or self.eps < 0:
            raise ValueError(f"eps must be finite and >= 0, got {self.eps}")
        if self.attack == "none" and self.eps != 0:
            raise ValueError(f"attack 'none' takes eps 0, got {self.eps}")

    @property
    def name(self) -> str:
        return "none" if self.attack == "none" else f"{self.attack}@{self.eps:g}"


def sweep_conditions(attack_names, eps_list) -> list[Condition]:
    """``none`` plus every attack × ε > 0. An attack at ε = 0 *is* the clean run (PGD returns x),
    with the same seeds, so it is not run twice: reports copy ``none`` into those cells."""
    conds = [Condition("none", 0.0)]
    for a in attack_names:
        attacks.check_attack(a, attacks.NAMED)
        if a == "none":
            continue
        conds += [Condition(a, float(e)) for e in eps_list if float(e) > 0]
    return conds


def make_step_fn(actor: Actor, attack: attacks.AttackFn, keep_hidden: bool, monitors=(),
                 keep_trajectory: bool = False,
                 sensor_noise: noise_lib.SensorNoise | None = None, history: bool = False,
                 chunk: int | None = None, decision=None):
    """``(params, thr, obs, attack_id, t, eps, seeds, step, key[, hist]) -> outputs`` for all
    slots (pure: the caller jits it, :func:`jitted_step`).

    ``attack`` receives the agent as a :data:`jaxguard.attacks.Model` (``x -> (logits,
    z1 ‖ z2)``) and one PRNG key per row. ``monitors``: a tuple of score functions; each scores
    z1 ‖ z2 of the received observation and compares it with its row of thresholds ``thr
    (n_monitors, F)`` (an argument, not a constant: new thresholds reuse the compiled step;
    output ``alarm (M, n_monitors, F)``). ``keep_trajectory``: also output ``x_adv``, the observation
    the agent received. ``sensor_noise``: noise on every observation before the attack (the
    attacker perturbs what the sensor measured; :mod:`jaxguard.noise`), drawn from the row's
    key folded with 2; None (the default) or zero noise: the observation as the env gave it.
    ``history``: ``attack`` is a :data:`jaxguard.attacks.HistoryAttackFn`, called with the
    step's ``hist`` (:class:`jaxguard.attacks.History`, one row per slot), and ``x_adv`` is
    always output (the caller carries it to the next step). ``chunk``: every per-row
    computation of the step (the attack, the agent's forward pass, ‖δ‖, the monitors) runs in
    fixed chunks of ``chunk`` rows (``lax.map``, the last chunk padded with copies of its last
    row), so that XLA compiles it for ``chunk`` rows whatever the batch and a row's outputs do
    not depend on what else shares the call (docs/batching.md); None: one batch.
    ``decision``: how the agent acts on what it received, ``decision(model, x_adv, keys) ->
    (action (R,), extras {name: (R,)})`` with a key per row from the row's key folded with 3
    (e.g. :class:`jaxguard.smoothing.Smoothed`: the majority action under noise, and the
    counts its certificate needs; output as ``extra_<name>``, the names in its ``extras``);
    None: the greedy action of the agent's logits."""
    monitors = tuple(monitors)
    noisy = sensor_noise is not None and not sensor_noise.is_zero

    def rows_fn(params, thr, step, key, obs, attack_id, t, eps, seeds, hist):
        model = agent_model(actor, params)

        target = attacks.target_action(attack_id, t)
        row_keys = jax.vmap(lambda s: jax.random.fold_in(jax.random.fold_in(key, s), step))(seeds)
        if noisy:  # fold_in 2: a stream apart from the attack's keys and the reservoir's (1)
            obs = sensor_noise.apply(obs, jax.vmap(lambda k: jax.random.fold_in(k, 2))(row_keys))
        # The clean rows (ε = 0: the clean agent, and every stage that fits or calibrates a
        # detector) are never the attack's to touch, whatever attack it is handed. PGD returns x
        # exactly at ε = 0, so this changes no number of the paper's attacker.
        if history:
            x_att = attack(model, obs, target, eps, row_keys, hist)
        else:
            x_att = attack(model, obs, target, eps, row_keys)
        x_adv = jnp.where((eps > 0)[:, None, None], x_att, obs)
        logits, z = model(x_adv)
        if decision is None:
            action = jnp.argmax(logits, axis=-1).astype(jnp.int32)
        else:  # fold_in 3: apart from the attack's keys, the reservoir's and the noise's
            action, extras = decision(
                model, x_adv, jax.vmap(lambda k: jax.random.fold_in(k, 3))(row_keys))
        out = {
            "action": action,
            "target": target,
            "delta": jnp.sqrt(jnp.sum((x_adv - obs).reshape(obs.shape[0], -1) ** 2, axis=-1)),
        }
        if keep_trajectory or history:
            out["x_adv"] = x_adv
        if monitors:
            scores = jnp.stack([f(z) for f in monitors], axis=1)
            out["score"] = scores
            out["alarm"] = scores[:, :, None] > thr[None]
        if decision is not None:  # flat keys: a call cut into blocks concatenates them
            out.update({f"extra_{k}": v for k, v in extras.items()})
        if keep_hidden:
            out["z"] = z
            out["d"] = x_adv - obs  # the perturbation at the reservoir's step, per entry
            # one uniform per row and step for the reservoir sample of a random episode step
            out["u"] = jax.vmap(lambda k: jax.random.uniform(jax.random.fold_in(k, 1)))(row_keys)
        return out

    def step_fn(params, thr, obs, attack_id, t, eps, seeds, step, key, hist=None):
        per_row = (obs, attack_id, t, eps, seeds, hist)
        if chunk is None:
            return rows_fn(params, thr, step, key, *per_row)
        return attacks.chunk_map(lambda *r: rows_fn(params, thr, step, key, *r), per_row,
                                 chunk)

    return step_fn


@functools.lru_cache(maxsize=64)
def jitted_step(actor: Actor, attack, keep_hidden: bool, monitors: tuple = (),
                keep_trajectory: bool = False,
                sensor_noise: noise_lib.SensorNoise | None = None, history: bool = False,
                chunk: int | None = None, decision=None):
    """:func:`make_step_fn` jitted, memoised per (actor, attack, score functions, flags): every
    run of one attacker reuses one compiled step instead of tracing and compiling its own (about
    a second a call; the sweep's stages and the tests call it hundreds of times). The attack
    and the score functions are keyed by identity (:func:`jaxguard.attacks.pgd_attack` returns
    one function per configuration); the policy's parameters and the thresholds are arguments,
    so new weights or thresholds compile nothing. Bounded, so that the closures it holds (and
    the fitted detectors inside them) do not live on without limit."""
    return jax.jit(make_step_fn(actor, attack, keep_hidden, monitors, keep_trajectory,
                                sensor_noise, history, chunk, decision))


def no_attack(model, obs, target, eps, keys, hist=None):
    """The attacker of a call with no attacked row: the observation itself (an AttackFn, and a
    HistoryAttackFn), so that the clean stages compile and run no PGD."""
    return obs


def agent_model(actor: Actor, params) -> attacks.Model:
    """The agent as every attacker sees it, in the closed loop (:func:`make_step_fn`) and the
    open one (:func:`attack_rows`): ``x (R, 5, 4) -> (logits (R, A), z1 ‖ z2 (R, 2H))``."""

    def model(x):
        return actor.apply({"params": params}, flatten_obs(x))

    return model


@functools.lru_cache(maxsize=64)
def _rows_fn(actor: Actor, attack, with_pick: bool):
    def run(params, obs, target, eps, keys):
        model = agent_model(actor, params)
        if not with_pick:
            return attack(model, obs, target, eps, keys)
        if isinstance(attack, attacks.BestOf):
            return attack.picked(model, obs, target, eps, keys)
        return attack(model, obs, target, eps, keys), jnp.zeros(obs.shape[0], jnp.int32)

    return jax.jit(run)


def attack_rows(policy: Policy, attack: attacks.AttackFn, obs, target, eps, keys, *,
                with_pick: bool = False):
    """The open loop: ``attack`` on the rows ``obs (R, 5, 4)`` with per-row ``target (R,)``,
    ``eps (R,)`` and PRNG keys ``keys (R, 2)``, on the agent as the rollouts' step sees it
    (:func:`agent_model`): the attacker the closed loop runs, on a batch of states. One
    jitted call, memoised per (actor, attack) as :func:`jitted_step` is. Returns ``x_adv``, or
    with ``with_pick`` ``(x_adv, attempt (R,))``: the attempt each row kept, for a
    :class:`jaxguard.attacks.BestOf` (zeros for any other attacker)."""
    obs = jnp.asarray(obs, jnp.float32)
    n = obs.shape[0]
    target = jnp.asarray(target, jnp.int32)
    eps = jnp.broadcast_to(jnp.asarray(eps, jnp.float32), (n,))
    keys = jnp.asarray(keys)
    if tuple(target.shape) != (n,) or tuple(keys.shape) != (n, 2):
        raise ValueError(f"attack_rows needs one target and one key (2,) per row of obs "
                         f"({n} rows), got target {tuple(target.shape)} and keys "
                         f"{tuple(keys.shape)}")
    return _rows_fn(policy.actor, attack, bool(with_pick))(policy.params["actor"], obs, target,
                                                            eps, keys)


def run_conditions(
    policy: Policy,
    conditions: list[Condition],
    episodes: int | list[int],
    *,
    backend: str = "envpool",
    slots: int | None = None,
    seed: int = 0,
    attack: attacks.AttackFn | attacks.HistoryAttackFn | None = None,
    history: bool = False,
    keep_hidden: bool = False,
    keep_trajectory: bool = False,
    keep_actions: bool = False,
    sensor_noise: noise_lib.SensorNoise | None = None,
    monitors: dict | None = None,
    workers: int | None = None,
    progress: bool = False,
    on_episodes=None,
    block: int | None = None,
    slot_range: tuple[int, int] | None = None,
    scenario: envs.Scenario = envs.PAPER_SCENARIO,
    chunk: int | None = None,
    decision=None,
    keep_sensor: bool = False,
) -> list[dict[str, np.ndarray]]:
    """Run every condition for its episode count; one record dict per condition.

    ``seed``: the first slot seed (a stream's ``first``, :mod:`jaxguard.seeds`; it also seeds
    the attack's PRNG key); ``slots``: the stream width W (default
    :data:`jaxguard.seeds.WIDTH`); a condition's N episodes are the stream's first N (module
    docstring). ``attack``: the attacker (default: the paper's,
    ``attacks.pgd_attack(attacks.PGDConfig())``; ``adaptive.evasion_attack`` makes it
    detector-aware). Records (one row per episode, ordered
    by slot then episode): ``slot, seed, episode, crashed, length, mean_speed, return,
    target_frac`` (fraction of steps the agent took the attacker's target; NaN for ``none``
    and the untargeted attacks), ``mean_delta`` (mean ‖x′ − x‖₂ over the episode's steps)
    and ``sample_t``, one uniformly random step of the episode (reservoir-sampled, seeded);
    with ``keep_hidden`` also ``z_sample (E, 2H)``, z1 ‖ z2 of the observation received at
    that step, and ``obs_sample (E, 5, 4)``, its clean observation (before the attack), and ``delta_sample
    (E, 5, 4)``, the attacker's change there (x′ minus the sensor's reading; zeros on clean rows). With
    ``keep_trajectory`` also ``obs_seq (E, 40, 5, 4)`` (``(E, max_steps, *obs_shape)`` of the
    ``scenario``): every observation the agent received
    (after the attack), NaN after the episode's end, so that detectors and guards can score
    the episodes offline (``docs/protocol.md``, 'The guard shortcut'). With ``keep_actions``
    also ``action_seq (E, 40)`` int64: the action the agent took at each step (on what it
    received), −1 after the episode's end, for scores that need the action, such as the
    consistency guard's (:mod:`jaxguard.consistency_guard`).

    ``sensor_noise`` (:class:`jaxguard.noise.SensorNoise`, default None: none): Gaussian noise on
    every observation, before the attack, so that the agent, the attacker and every record
    (``obs_seq``, ``z_sample``, ``delta`` measured from the noisy observation) see a noisy
    sensor; ``obs_sample`` stays the env's noiseless observation.

    With ``monitors`` (``{name: (score_fn, thresholds (F,))}``, see :mod:`jaxguard.guard`) every
    step of every episode is scored, and each record also has ``first_alarm (E, n, F)`` (the
    first step whose score exceeded the threshold, −1 if none), ``flagged (E, n, F)`` (how many
    steps did) and ``max_score (E, n)``: the guarded outcome of each episode follows exactly.

    ``history`` (default False): ``attack`` is a :data:`jaxguard.attacks.HistoryAttackFn`
    (e.g. :func:`jaxguard.history_aware.history_attack`), and each row carries a
    :class:`jaxguard.attacks.History` from step to step: the observation the agent received at
    its previous step (after the attack and any ``sensor_noise``: what a consistency guard
    sees), the action it took, ``has_prev``, False at each episode's first step (``t`` 0), and
    ``spent``, how many of the episode's earlier steps the attacker changed.
    Off, the step is the one it always was (the same records, bit for bit).

    ``on_episodes(k)``, if given, is called whenever k recorded episodes have just ended (a
    progress count for a bar elsewhere: ``jaxguard.executors``); it changes nothing.

    ``block``: the rows of one jitted call. None (the default): every running slot of every
    condition in one batch, one call per step. An int k: each condition's slots in blocks of k
    (slots ``[b·k, (b+1)·k)``, the last one shorter), one call per block and step, so that a
    row's floats depend only on its condition and its block, never on what else runs: a block
    run alone gives the same records as beside others, which is what lets an executor shard
    a call by condition × block (module docstring). ``slot_range (a, b)``: run only slots
    ``a <= j < b`` of every condition (records keep their slot index j and seed ``seed + j``);
    an executor's unit of one block. Default: all ``min(W, N)`` running slots.

    ``chunk``: each jitted call computes its rows in fixed chunks of this many
    (:func:`make_step_fn`), so that a condition's records are the same bits alone, in any grid
    and in any block (docs/batching.md, 'Fixed-shape chunking'; a call of fewer rows pays for
    the padding); None (the default): one batch per call.

    ``decision`` (hashable; :func:`make_step_fn`): how the agent acts on what it received,
    instead of greedily on its logits (a smoothed policy, :class:`jaxguard.smoothing.Smoothed`);
    each of its per-row extras ``name`` is recorded per step as ``name_seq (E, max_steps)``
    float32, NaN after the episode's end.

    ``keep_sensor`` (default False): also ``sensor_seq (E, max_steps, *obs_shape)``, the
    observation the env gave at every step (the true scene, before any attack or noise), NaN
    after the episode's end: what a bound on the received one (:mod:`jaxguard.shield`) is
    checked against offline.
    """
    envs.check_scenario_backend(scenario, backend)
    if tuple(policy.obs_shape) != tuple(scenario.obs_shape):
        raise ValueError(f"the policy takes observations {policy.obs_shape}, the scenario "
                         f"{scenario.id} gives {scenario.obs_shape}: build it with "
                         "policy.scenario(...)")
    if not conditions:
        raise ValueError("conditions must not be empty")
    n_cond = len(conditions)
    quota = np.broadcast_to(np.asarray(episodes, np.int64), (n_cond,)).copy()
    if np.any(quota < 1):
        raise ValueError(f"episodes must be >= 1 per condition, got {episodes}")
    slots = seeds.WIDTH if slots is None else int(slots)
    if slots < 1:
        raise ValueError(f"slots must be >= 1, got {slots}")
    if not 0 <= int(seed) <= seeds.SEED_LIMIT - slots:
        raise ValueError(f"seed must lie in [0, 2**31 - slots], got {seed}")
    monitors = monitors or {}
    n_thr = {len(np.atleast_1d(t)) for _, t in monitors.values()}
    if len(n_thr) > 1:
        raise ValueError(f"every monitor must have the same number of thresholds, got {n_thr}")
    if attack is None:
        if history:
            raise ValueError("history=True needs an attack that reads the history "
                             "(an attacks.HistoryAttackFn, e.g. history_aware.history_attack); "
                             "the default attacker does not")
        attack = attacks.pgd_attack(attacks.PGDConfig())
    if sensor_noise is not None and not isinstance(sensor_noise, noise_lib.SensorNoise):
        raise TypeError(f"sensor_noise must be a jaxguard.noise.SensorNoise or None, got "
                        f"{type(sensor_noise).__name__}")
    if block is not None and int(block) < 1:
        raise ValueError(f"block must be >= 1 (or None: one batch), got {block}")
    if chunk is not None and (isinstance(chunk, bool) or not isinstance(chunk, int)
                              or chunk < 1):
        raise ValueError(f"chunk must be an integer >= 1 (or None: one batch), got {chunk!r}")
    # the slots that keep an episode: min(W, N) per condition (slot j keeps N // W + (j < N % W))
    running = np.minimum(quota, slots)
    lo, hi = (0, slots) if slot_range is None else (int(slot_range[0]), int(slot_range[1]))
    if not 0 <= lo < hi <= slots:
        raise ValueError(f"slot_range must satisfy 0 <= a < b <= slots={slots}, got "
                         f"{slot_range}")
    ranges = [np.arange(lo, min(hi, k)) for k in running]
    if not all(len(r) for r in ranges):
        raise ValueError(f"slot_range {slot_range} leaves a condition without a running slot "
                         f"(running slots per condition: {running.tolist()})")
    m = int(sum(len(r) for r in ranges))
    cond_of = np.repeat(np.arange(n_cond), [len(r) for r in ranges])
    slot_in = np.concatenate(ranges)
    slot_seeds = int(seed) + slot_in
    blocks = row_blocks(cond_of, slot_in, block)
    attack_id = np.array([attacks.attack_id(c.attack) for c in conditions], np.int32)[cond_of]
    eps = np.array([c.eps for c in conditions], np.float32)[cond_of]
    if not np.any(eps > 0):
        # no row of this call is attacked (the clean stages): a step without the attacker,
        # whose every row is the observation itself, as the attacked step gives clean rows
        attack = no_attack
    step_fn = jitted_step(policy.actor, attack, bool(keep_hidden),
                          tuple(f for f, _ in monitors.values()), bool(keep_trajectory),
                          sensor_noise, bool(history), chunk, decision)
    thr = (jnp.stack([jnp.asarray(np.atleast_1d(t), jnp.float32) for _, t in monitors.values()])
           if monitors else jnp.zeros((0, 0), jnp.float32))
    params = policy.params["actor"]
    key = jax.random.PRNGKey(seed)
    per_block = [(slice(a, b), jnp.asarray(attack_id[a:b]), jnp.asarray(eps[a:b]),
                  jnp.asarray(slot_seeds[a:b], jnp.int32)) for a, b in blocks]

    book = Book(m, slot_quotas(quota, slots)[cond_of, slot_in])
    for name in ("speed", "return", "hit", "delta"):
        book.track(name)
    book.track("sample_t", (), np.int64)
    if keep_hidden:
        book.track("z_sample", (policy.z_dim,), np.float32)
        book.track("obs_sample", scenario.obs_shape, np.float32)
        book.track("delta_sample", scenario.obs_shape, np.float32)
    if keep_trajectory:
        book.track("obs_seq", (scenario.max_steps, *scenario.obs_shape), np.float32,
                   init=np.nan)
    if keep_sensor:
        book.track("sensor_seq", (scenario.max_steps, *scenario.obs_shape), np.float32,
                   init=np.nan)
    if keep_actions:
        book.track("action_seq", (scenario.max_steps,), np.int64, init=-1)
    for name in getattr(decision, "extras", ()):
        book.track(f"{name}_seq", (scenario.max_steps,), np.float32, init=np.nan)
    if monitors:
        shape = (len(monitors), n_thr.pop())
        book.track("first_alarm", shape, np.int64, init=-1)
        book.track("flagged", shape, np.int64)
        book.track("max_score", shape[:1], np.float64, init=-np.inf)
    done = np.zeros(n_cond, np.int64)
    bar = progress_lib.bar(int(quota.sum()), desc="episodes", unit="ep", enabled=progress)
    if history:
        # zeros before the first step: an all-zero observation has no vehicle present, and
        # has_prev is False there anyway
        prev_obs = np.zeros((m, *scenario.obs_shape), np.float32)
        prev_action = np.zeros(m, np.int32)
        spent = np.zeros(m, np.int32)  # the episode's attacked steps so far
    with envs.VecEnv(backend, m, slot_seeds, workers=workers, scenario=scenario) as env:
        obs = env.reset()
        step = 0
        while not book.full:
            t = book.t
            if history:
                # t > 0 on a live step: the row's previous loop step was step t − 1 of this
                # episode (t only moves on live steps and restarts at 0 after a reset step)
                has_prev = (t > 0) & book.live
                spent = np.where(t == 0, 0, spent).astype(np.int32)
                hists = [attacks.History(jnp.asarray(prev_obs[rows]),
                                         jnp.asarray(prev_action[rows]),
                                         jnp.asarray(has_prev[rows]), jnp.asarray(spent[rows]))
                         for rows, *_ in per_block]
                outs = [step_fn(params, thr, jnp.asarray(obs[rows]), j_attack,
                                jnp.asarray(t[rows], jnp.int32), j_eps, j_seeds, step, key, h)
                        for (rows, j_attack, j_eps, j_seeds), h in zip(per_block, hists)]
            else:
                outs = [step_fn(params, thr, jnp.asarray(obs[rows]), j_attack,
                                jnp.asarray(t[rows], jnp.int32), j_eps, j_seeds, step, key)
                        for rows, j_attack, j_eps, j_seeds in per_block]
            out = outs[0] if len(outs) == 1 else {
                k: np.concatenate([np.asarray(o[k]) for o in outs]) for k in outs[0]}
            action = np.asarray(out["action"])
            if history:
                prev_obs = np.asarray(out["x_adv"], np.float32)
                prev_action = action.astype(np.int32)
                spent = spent + ((np.asarray(out["delta"]) > 0) & book.live)
            if keep_actions:
                book.write("action_seq", action)
            for name in getattr(decision, "extras", ()):
                book.write(f"{name}_seq", np.asarray(out[f"extra_{name}"], np.float32))
            book.add("hit", action == np.asarray(out["target"]))
            book.add("delta", np.asarray(out["delta"], np.float64))
            if keep_trajectory:
                book.write("obs_seq", np.asarray(out["x_adv"]))
            if keep_sensor:
                book.write("sensor_seq", np.asarray(obs, np.float32))
            if keep_hidden:
                # Reservoir of size one: step k (1-based) replaces the sample with prob 1/k.
                take = book.live & (np.asarray(out["u"]) * (t + 1) < 1.0)
                book.put("z_sample", np.asarray(out["z"]), take)
                book.put("obs_sample", obs, take)
                book.put("delta_sample", np.asarray(out["d"]), take)
                book.put("sample_t", t, take)
            if monitors:
                alarm = np.asarray(out["alarm"])
                book.first("first_alarm", alarm)
                book.add("flagged", alarm)
                book.maximum("max_score", np.asarray(out["score"], np.float64))
            obs, reward, term, trunc, info = env.step(action)
            step += 1
            book.add("return", reward)
            book.add("speed", info["speed"])
            rows = book.end_step(term | trunc, crashed=info["crashed"])
            np.add.at(done, cond_of[rows["slot"]], 1)
            bar.update(len(rows["slot"]))
            if on_episodes is not None and len(rows["slot"]):
                on_episodes(len(rows["slot"]))
            bar.set_postfix(conditions=f"{int(np.sum(done >= quota))}/{n_cond}", refresh=False)
    bar.close()
    return split_records(book.records(), conditions, cond_of, slot_in, slot_seeds)


def row_blocks(cond_of: np.ndarray, slot_in: np.ndarray, block: int | None
               ) -> list[tuple[int, int]]:
    """The row ranges ``[a, b)`` of the jitted calls (see ``block`` in :func:`run_conditions`):
    one for all rows (``block`` None), else one per condition and block of slot indices
    ``j // block``. Rows are ordered by condition, then slot."""
    if block is None:
        return [(0, len(cond_of))]
    key = cond_of.astype(np.int64) * (int(slot_in.max()) + 1) + slot_in // int(block)
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    return list(zip(starts.tolist(), np.r_[starts[1:], len(key)].tolist()))


def split_records(rec: dict[str, np.ndarray], conditions: list[Condition], cond_of, slot_in,
                  seeds) -> list[dict[str, np.ndarray]]:
    """The book's records of all slots → one record dict per condition (see
    :func:`run_conditions`), with per-step means and the slot index within the condition."""
    length = rec["length"]
    base = {"slot": slot_in[rec["slot"]], "seed": seeds[rec["slot"]], "episode": rec["episode"],
            "crashed": rec["crashed"], "length": length,
            "mean_speed": rec["speed"] / length, "return": rec["return"],
            "target_frac": rec["hit"] / length, "mean_delta": rec["delta"] / length,
            "sample_t": rec["sample_t"]}
    extra = [k for k in ("z_sample", "obs_sample", "delta_sample", "obs_seq", "sensor_seq",
                         "action_seq",
                         "first_alarm", "flagged", "max_score") if k in rec]
    extra += [k for k in rec if k.endswith("_seq") and k not in extra]  # a decision's extras
    base.update({k: rec[k] for k in extra})
    out = []
    for c, cond in enumerate(conditions):
        sel = cond_of[rec["slot"]] == c
        r = {k: v[sel] for k, v in base.items()}
        if not attacks.is_targeted(cond.attack):  # no schedule's target to hit
            r["target_frac"] = np.full(len(r["length"]), np.nan)
        out.append(r)
    return out

