"""Attacked rollouts, batched: every (attack, ε) condition of a sweep in one vector env.

Each condition owns ``slots`` env slots, seeded ``seed, seed + 1, ...`` (the same seeds in every
condition: common random numbers, so conditions differ only by the attack). At every step one
jitted call attacks all slots' observations with their own target and ε (``pgd_l2`` rows),
and the agent acts greedily on what it received. Which episodes count is fixed before any is run:
slot j of a condition with N episodes over S slots keeps its first ``N // S + (j < N % S)``
episodes. (Taking episodes in the order they finish would favour short, i.e. crashed, episodes
at the end of a run, and bias the crash rate upwards.) Records are ordered by (slot, episode).

A slot's trajectory depends only on its seed, its condition and the step count (the random start
of row i at vector step s uses ``fold_in(fold_in(key, seed_i), s)``), so a condition gives the same
records whether it runs alone or next to others.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from jaxguard import adaptive, attacks, envs
from jaxguard.policy import Actor, Policy, flatten_obs


@dataclass(frozen=True)
class Condition:
    """One cell of a sweep: an attack schedule at a budget ε."""

    attack: str
    eps: float

    def __post_init__(self):
        attacks.check_attack(self.attack)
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
        attacks.check_attack(a)
        if a == "none":
            continue
        conds += [Condition(a, float(e)) for e in eps_list if float(e) > 0]
    return conds


@dataclass(frozen=True)
class PGDConfig:
    """The attacker's PGD settings (SPEC §3; defaults are the paper's)."""

    steps: int = 20
    step_size: float = 0.1
    relative_step: bool = False
    random_start: bool = True
    bounds: tuple[float, float] = (-1.0, 1.0)


RECORD_FIELDS = ("slot", "seed", "episode", "crashed", "length", "mean_speed", "return",
                 "target_frac", "mean_delta")


def make_step_fn(hidden: int, pgd: PGDConfig, keep_hidden: bool, monitors=None, evade=None):
    """Jitted ``(params, obs, attack_id, t, eps, seeds, step, key) -> outputs`` for all slots.

    ``monitors``: ``{name: (score_fn, thresholds (F,))}``; each scores z1 ‖ z2 of the received
    observation and compares it with its thresholds (output ``alarm (M, n_monitors, F)``).
    ``evade``: an :class:`jaxguard.adaptive.Evasion` makes the attacker detector-aware (PGD on
    its evasion loss); a tuple ``(score_fn, lam, rho, sigma)`` means CE(target) + lam ·
    (score(z) − rho) / sigma with the last iterate (``Evasion(..., loss="ce", keep_best=False)``)."""
    monitors = monitors or {}
    ev = evade
    if isinstance(ev, tuple):
        ev = adaptive.Evasion(*ev, loss="ce", keep_best=False)
    lo, hi = pgd.bounds
    actor = Actor(hidden)

    def actor_apply(params, x):
        return actor.apply({"params": params}, flatten_obs(x))

    @jax.jit
    def step_fn(params, obs, attack_id, t, eps, seeds, step, key):
        target = attacks.target_action(attack_id, t)
        row_keys = jax.vmap(lambda s: jax.random.fold_in(jax.random.fold_in(key, s), step))(seeds)
        alpha = pgd.step_size * eps if pgd.relative_step else jnp.full_like(eps, pgd.step_size)
        noise = None
        if pgd.random_start:
            noise = jax.vmap(lambda k: jax.random.normal(k, (obs[0].size + 2,)))(row_keys)
        def logits_fn(x):
            return actor_apply(params, x)[0]

        if ev is None:
            x_adv = attacks._pgd_flat(logits_fn, obs, target, eps, alpha, noise, pgd.steps, lo, hi)
        else:
            def hidden_fn(x):
                _, z1, z2 = actor_apply(params, x)
                return jnp.concatenate([z1, z2], axis=-1)

            x_adv = adaptive.evasion_pgd(
                logits_fn, hidden_fn, ev.score_fn, obs, target, eps, alpha, noise, pgd.steps,
                lo, hi, lam=ev.lam, rho=ev.rho, sigma=ev.sigma, loss=ev.loss,
                keep_best=ev.keep_best, surrogate_fn=ev.surrogate_fn)
        logits, z1, z2 = actor_apply(params, x_adv)
        out = {
            "action": jnp.argmax(logits, axis=-1).astype(jnp.int32),
            "target": target,
            "delta": jnp.sqrt(jnp.sum((x_adv - obs).reshape(obs.shape[0], -1) ** 2, axis=-1)),
        }
        z = jnp.concatenate([z1, z2], axis=-1)
        if monitors:
            scores = jnp.stack([f(z) for f, _ in monitors.values()], axis=1)
            thr = jnp.stack([jnp.asarray(t, jnp.float32) for _, t in monitors.values()])
            out["score"] = scores
            out["alarm"] = scores[:, :, None] > thr[None]
        if keep_hidden:
            out["z"] = z
            # one uniform per row and step for the reservoir sample of a random episode step
            out["u"] = jax.vmap(lambda k: jax.random.uniform(jax.random.fold_in(k, 1)))(row_keys)
        return out

    return step_fn


def run_conditions(
    policy: Policy,
    conditions: list[Condition],
    episodes: int | list[int],
    *,
    backend: str = "envpool",
    slots: int | None = None,
    seed: int = 0,
    pgd: PGDConfig = PGDConfig(),
    keep_hidden: bool = False,
    monitors: dict | None = None,
    evade: tuple | None = None,
    workers: int | None = None,
    progress: bool = False,
) -> list[dict[str, np.ndarray]]:
    """Run every condition for its episode count; one record dict per condition.

    Records (one row per episode, ordered by slot then episode): ``slot, seed, episode, crashed, length,
    mean_speed, return, target_frac`` (fraction of steps the agent took the attacker's target;
    NaN for ``none``), ``mean_delta`` (mean ‖x′ − x‖₂ over the episode's steps) and, with
    ``keep_hidden``, ``z_sample (E, 2H)``: z1 ‖ z2 of the observation received at one uniformly
    random step of the episode (reservoir-sampled, seeded), with ``sample_t`` its step index and
    ``obs_sample (E, 5, 4)`` the clean observation of that step (before the attack).

    With ``monitors`` (``{name: (score_fn, thresholds (F,))}``, see :mod:`jaxguard.guard`) every
    step of every episode is scored, and each record also has ``first_alarm (E, n, F)`` (the
    first step whose score exceeded the threshold, −1 if none), ``flagged (E, n, F)`` (how many
    steps did) and ``max_score (E, n)``: the guarded outcome of each episode follows exactly.
    With ``evade`` (see :func:`make_step_fn`) the attacker also minimises a detector's score.
    """
    envs.check_backend(backend)
    if not conditions:
        raise ValueError("conditions must not be empty")
    n_cond = len(conditions)
    quota = np.broadcast_to(np.asarray(episodes, np.int64), (n_cond,)).copy()
    if np.any(quota < 1):
        raise ValueError(f"episodes must be >= 1 per condition, got {episodes}")
    if slots is None:
        slots = default_slots(backend, n_cond, int(quota.max()))
    if int(slots) < 1:
        raise ValueError(f"slots must be >= 1, got {slots}")
    slots = int(slots)
    m = n_cond * slots
    cond_of = np.repeat(np.arange(n_cond), slots)
    slot_in = np.tile(np.arange(slots), n_cond)
    seeds = seed + slot_in
    attack_id = np.array([attacks.ATTACK_IDS[c.attack] for c in conditions], np.int32)[cond_of]
    eps = np.array([c.eps for c in conditions], np.float32)[cond_of]
    hidden = policy.hidden_size
    step_fn = make_step_fn(hidden, pgd, keep_hidden, monitors, evade)
    n_mon = len(monitors or {})
    n_thr = max((len(np.atleast_1d(t)) for _, t in (monitors or {}).values()), default=0)
    if monitors and any(len(np.atleast_1d(t)) != n_thr for _, t in monitors.values()):
        raise ValueError("every monitor must have the same number of thresholds")
    first_alarm = np.full((m, n_mon, n_thr), -1, np.int64)
    flagged = np.zeros((m, n_mon, n_thr), np.int64)
    max_score = np.full((m, n_mon), -np.inf)
    params = policy.params["actor"]
    key = jax.random.PRNGKey(seed)
    j_attack, j_eps, j_seeds = jnp.asarray(attack_id), jnp.asarray(eps), jnp.asarray(seeds, jnp.int32)

    t = np.zeros(m, np.int64)
    acc_speed, acc_ret, acc_hit, acc_delta = (np.zeros(m) for _ in range(4))
    z_keep = np.zeros((m, 2 * hidden), np.float32) if keep_hidden else None
    obs_keep = np.zeros((m, *envs.OBS_SHAPE), np.float32) if keep_hidden else None
    t_keep = np.zeros(m, np.int64)
    ep_index = np.zeros(m, np.int64)
    # per-slot quotas, fixed in advance (see the module docstring)
    slot_quota = quota[cond_of] // slots + (slot_in < quota[cond_of] % slots)
    done = np.zeros(n_cond, np.int64)
    resetting = np.zeros(m, bool)
    rows: list[list[tuple]] = [[] for _ in range(n_cond)]
    zs: list[list[np.ndarray]] = [[] for _ in range(n_cond)]
    mons: list[list[tuple]] = [[] for _ in range(n_cond)]
    bar = tqdm(total=int(quota.sum()), disable=not progress, unit="ep", desc="episodes",
               leave=False)
    with envs.VecEnv(backend, m, seeds, workers=workers) as env:
        obs = env.reset()
        step = 0
        while np.any(ep_index < slot_quota):
            obs_in = obs
            out = step_fn(params, jnp.asarray(obs), j_attack, jnp.asarray(t, jnp.int32), j_eps,
                          j_seeds, step, key)
            action = np.asarray(out["action"])
            target = np.asarray(out["target"])
            delta = np.asarray(out["delta"], np.float64)
            obs, reward, term, trunc, info = env.step(action)
            step += 1
            live = ~resetting
            acc_ret[live] += reward[live]
            acc_speed[live] += info["speed"][live]
            acc_hit[live] += (action == target)[live]
            acc_delta[live] += delta[live]
            if keep_hidden:
                # Reservoir of size one: step k (1-based) replaces the sample with prob 1/k.
                take = live & (np.asarray(out["u"]) * (t + 1) < 1.0)
                z_keep[take] = np.asarray(out["z"])[take]
                obs_keep[take] = obs_in[take]
                t_keep[take] = t[take]
            if n_mon:
                alarm = np.asarray(out["alarm"]) & live[:, None, None]
                new = alarm & (first_alarm < 0)
                first_alarm[new] = np.broadcast_to(t[:, None, None], new.shape)[new]
                flagged += alarm
                sc = np.asarray(out["score"], np.float64)
                max_score[live] = np.maximum(max_score[live], sc[live])
            t[live] += 1
            ended = live & (term | trunc)
            for i in np.flatnonzero(ended):
                c = cond_of[i]
                if ep_index[i] < slot_quota[i]:
                    is_none = conditions[c].attack == "none"
                    rows[c].append((slot_in[i], seeds[i], ep_index[i],
                                    bool(info["crashed"][i] or term[i]), t[i], acc_speed[i] / t[i],
                                    acc_ret[i], np.nan if is_none else acc_hit[i] / t[i],
                                    acc_delta[i] / t[i], t_keep[i]))
                    if keep_hidden:
                        zs[c].append((z_keep[i].copy(), obs_keep[i].copy()))
                    if n_mon:
                        mons[c].append((first_alarm[i].copy(), flagged[i].copy(),
                                        max_score[i].copy()))
                    done[c] += 1
                    bar.update(1)
                    bar.set_postfix(conditions=f"{int(np.sum(done >= quota))}/{n_cond}")
                ep_index[i] += 1
            # Slots that were resetting now hold the first observation of a new episode.
            for a in (t, acc_speed, acc_ret, acc_hit, acc_delta, flagged):
                a[resetting] = 0
            first_alarm[resetting] = -1
            max_score[resetting] = -np.inf
            resetting = ended
    bar.close()
    results = []
    for c in range(n_cond):
        order = sorted(range(len(rows[c])), key=lambda j: (rows[c][j][0], rows[c][j][2]))
        rows[c] = [rows[c][j] for j in order]
        zs[c] = [zs[c][j] for j in order] if keep_hidden else zs[c]
        mons[c] = [mons[c][j] for j in order] if n_mon else mons[c]
        cols = list(zip(*rows[c]))
        rec = {name: np.asarray(col) for name, col in zip(RECORD_FIELDS, cols)}
        rec["crashed"] = rec["crashed"].astype(bool)
        rec["sample_t"] = np.asarray(cols[-1], np.int64)
        if keep_hidden:
            rec["z_sample"] = np.stack([z for z, _ in zs[c]])
            rec["obs_sample"] = np.stack([o for _, o in zs[c]])
        if n_mon:
            fa, fl, mx = zip(*mons[c])
            rec["first_alarm"], rec["flagged"], rec["max_score"] = (np.stack(fa), np.stack(fl),
                                                                    np.stack(mx))
        results.append(rec)
    return results


def default_slots(backend: str, n_conditions: int, episodes: int) -> int:
    """Slots per condition: about 1024 slots in all on envpool (one large PGD batch per step);
    4 per condition on highway-env (its Python simulator is the bottleneck, so the total number
    of env steps sets the time; a few slots keep every worker busy even when one condition
    runs alone); never more than the episodes needed."""
    if backend == "envpool":
        return max(1, min(int(episodes), -(-1024 // int(n_conditions))))
    return max(1, min(int(episodes), 4))
