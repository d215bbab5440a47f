"""Learned adversaries: the SA-MDP "optimal attack" of ATLA (Zhang et al., ICLR 2021), trained
with jaxguard's own PPO (:mod:`jaxguard.ppo`) on the batched envs.

The adversary is a Gaussian policy that sees the true observation and chooses the perturbation:
its action ``a ∈ R^(V·4)`` is squashed, ``tanh(a)``, scaled to the budget ε on the threat
model's entries (in its units: metres and m/s under ``perception``), and projected onto its
threat set (:func:`perturb`), the observation box last. The victim acts greedily on what it
receives; the adversary's reward is ``− r_victim + crash_bonus · crashed`` (ATLA's − the
victim's reward, with a crash bonus since a crash is what a driving attacker is judged by).
Training is PPO's one update (:func:`jaxguard.ppo.make_update` with this policy's loss) on
rollouts of the environment seen through the victim (:class:`VictimEnv`); the episodes'
bookkeeping (NEXT_STEP resets, truncation) is PPO's.

The victim may drive behind a defence the adversary then learns: the action shield
(``shield``: each action checked against every scene the threat set allows) or the certified
guard (``certified_r``: the smoothed policy, which pulls over at the first step whose
certified radius is below r; :mod:`jaxguard.studies.certify`). A stop ends the drive there
(:meth:`jaxguard.envs.VecEnv.reset_slots`, as the failsafe does) and costs the adversary what
the victim's remaining steps could have earned at most (1 a step, highway-env's normalised
reward), so that forcing a stop is never worth more to it than the drive it ends.

A trained adversary is saved as ``NAME.msgpack`` (flax serialization bytes) and ``NAME.json``
(its training config, the victim's spec and sha256, the threat model and ε, the training slot
seeds and the reward curve); :func:`load` returns it and :func:`learned_attack` makes it an
:data:`jaxguard.attacks.AttackFn` that every study runs as it runs PGD (``learned:PATH``):
the mean action, deterministic, at each row's ε.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import flax.linen as nn
import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np

from jaxguard import attacks, envs, episodes, files, ppo, seeds, threats
from jaxguard import policy as policy_lib
from jaxguard import progress as progress_lib

FORMAT = "jaxguard-adversary/1"
LOG_STD_INIT = -0.5


# --------------------------------------------------------------------------- the networks


class GaussianActor(nn.Module):
    """obs (..., D_in) -> (mean (..., D), log_std (D,)): a diagonal Gaussian policy, the
    continuous-action head PPO needs (CleanRL's ``ppo_continuous_action``: a state-independent
    log standard deviation)."""

    dim: int
    layers: tuple[int, ...] = (64, 64)

    @nn.compact
    def __call__(self, x):
        init = nn.initializers.orthogonal
        h = x
        for width in self.layers:
            h = nn.tanh(nn.Dense(width, kernel_init=init(np.sqrt(2)))(h))
        mean = nn.Dense(self.dim, kernel_init=init(0.01))(h)
        log_std = self.param("log_std", nn.initializers.constant(LOG_STD_INIT), (self.dim,))
        return mean, log_std


def gaussian_logp(a, mean, log_std):
    """Per-row log-density of ``a (R, D)`` under N(mean, exp(log_std)²)."""
    z = (a - mean) / jnp.exp(log_std)
    return jnp.sum(-0.5 * z * z - log_std - 0.5 * math.log(2 * math.pi), axis=-1)


def gaussian_entropy(log_std):
    return jnp.sum(log_std + 0.5 * (1.0 + math.log(2 * math.pi)))


# --------------------------------------------------------------------------- the perturbation


def perturb(raw, obs, eps, geometry: threats.Geometry | None,
            bounds: tuple[float, float] = (-1.0, 1.0)):
    """The observation the victim receives: ``obs (R, V, 4)`` moved by ``tanh(raw) · ε``
    (``raw (R, V·4)``, ``eps (R,)``) on the threat model's entries in its units, projected onto
    its set of radius ε (the paper's: the normalised ℓ2 ball over every entry), then clipped
    to the box. Every point of the set is reachable (the set lies inside the ε-box)."""
    u = (jnp.tanh(raw) * eps[:, None]).reshape(obs.shape)
    lo, hi = bounds
    if geometry is None:
        d = u.reshape(obs.shape[0], -1)
        n = jnp.sqrt(jnp.sum(d * d, axis=-1, keepdims=True))
        d = d * jnp.minimum(1.0, eps[:, None] / jnp.maximum(n, 1e-12))
        return jnp.clip(obs + d.reshape(obs.shape), lo, hi)
    scale = jnp.asarray(geometry.scale, obs.dtype)
    x = obs + u * geometry.entries(obs) / scale
    return jnp.clip(threats.project(geometry, obs, x, eps), lo, hi)


KINDS = ("optimal_attack", "pa_ad")
"""ATLA's optimal attack (the policy's action is the perturbation) and PA-AD (the policy, the
"director", picks a direction in the victim's policy space; PGD, the "actor", realises it)."""


@dataclass(frozen=True)
class Realiser:
    """How an adversary's action becomes the observation the victim receives: ``kind`` (one
    of :data:`KINDS`), the threat model's ``geometry`` and, for PA-AD, the actor's PGD
    (``pgd``) and the weight ``c`` of its magnitude term. Hashable: one compiled step per
    setting."""

    kind: str = "optimal_attack"
    geometry: threats.Geometry | None = None
    pgd: attacks.PGDConfig = attacks.PAPER_PGD
    c: float = 1.0
    actor: str = "ce"

    def dim(self, obs_shape, num_actions: int) -> int:
        """The adversary's action size: every entry of the observation, or one per action."""
        return int(np.prod(obs_shape)) if self.kind == "optimal_attack" else int(num_actions)

    def __call__(self, model, raw, obs, eps, keys):
        """``x_adv (R, V, 4)`` for the adversary's actions ``raw (R, D)`` on the true ``obs``
        at budgets ``eps (R,)``, the victim being ``model`` (:data:`jaxguard.attacks.Model`),
        ``keys (R, 2)`` the PGD's random starts (PA-AD only)."""
        if self.kind == "optimal_attack":
            return perturb(raw, obs, eps, self.geometry)
        loss = (pa_ad_loss(model, obs, raw, self.c) if self.actor == "cos"
                else target_policy_loss(model, raw))
        return attacks.pgd(loss, obs, eps, self.pgd.alpha(eps),
                           steps=self.pgd.steps, bounds=self.pgd.bounds,
                           noise=attacks.row_noise(keys, obs[0].size), geometry=self.geometry)


def pa_ad_loss(model, x0, raw, c: float) -> attacks.LossFn:
    """PA-AD's actor loss (Sun et al., ICLR 2022): minus ``cos(Δ, d) + c·‖Δ‖``, ``Δ`` the
    change of the victim's policy from ``x0`` to ``x`` and ``d`` the director's direction,
    its action ``raw (R, A)`` made a direction in the simplex's tangent space (its mean
    removed). The policy change is measured in the simplex's natural coordinates, the centred
    log-probabilities (``log π(x) − log π(x0)``, its mean removed), not in probabilities: a
    trained agent's probabilities saturate, and their gradient with them (on 19 real scenes
    at 1.5 m the probability form sent 11-26 % to FASTER when told to, this one as many as
    the targeted CE). Success is not used."""
    d = raw - jnp.mean(raw, axis=-1, keepdims=True)
    d = d / jnp.maximum(jnp.linalg.norm(d, axis=-1, keepdims=True), 1e-12)
    l0 = jax.lax.stop_gradient(jax.nn.log_softmax(model(x0)[0], axis=-1))

    def loss_fn(x):
        dl = jax.nn.log_softmax(model(x)[0], axis=-1) - l0
        dl = dl - jnp.mean(dl, axis=-1, keepdims=True)
        n = jnp.sqrt(jnp.sum(dl * dl, axis=-1) + 1e-12)
        return -(jnp.sum(dl * d, axis=-1) / n + c * n), jnp.zeros(x.shape[0], bool)

    return loss_fn


TARGET_SHARPNESS = 5.0
"""PA-AD with the cross-entropy actor: the director's action ``raw`` is the target policy
``softmax(5 · raw)``; at the Gaussian's initial spread (σ ≈ 0.6) it mostly picks one action,
so the untrained director explores as a random schedule would."""


def target_policy_loss(model, raw) -> attacks.LossFn:
    """The cross-entropy actor: ``CE(q, π(x))`` with the director's target policy ``q =
    softmax(5 · raw)`` (its direction in the simplex is ``q − π(x0)``); for a one-hot ``q``
    the paper's targeted CE exactly. Success: the greedy action is q's most likely one."""
    q = jax.nn.softmax(TARGET_SHARPNESS * raw, axis=-1)
    aim = jnp.argmax(q, axis=-1)

    def loss_fn(x):
        logits = model(x)[0]
        return (-jnp.sum(q * jax.nn.log_softmax(logits, axis=-1), axis=-1),
                jnp.argmax(logits, axis=-1) == aim)

    return loss_fn


# --------------------------------------------------------------------------- training


@dataclass(frozen=True)
class AdversaryConfig:
    """A learned adversary's training; each field is a flag of ``python -m
    experiments.train_adversary``."""

    victim: str = "shipped"
    """the victim: shipped, robust, or a policy checkpoint (PATH.msgpack)"""
    shield: float | None = None
    """the victim drives behind the action shield of this radius (jaxguard.shield, in the
    threat model's units) and the adversary learns against the shielded agent; None: none"""
    certified_r: float | None = None
    """the victim is the smoothed policy behind the certified guard of this radius (in the
    threat model's units; jaxguard.studies.certify): the drive ends as a stop at the first
    step whose certified radius is below it; None: no guard"""
    smoothing_sigma: float = 0.5
    """with certified_r: the smoothing noise sigma (the threat model's units)"""
    smoothing_n0: int = 64
    """with certified_r: noise draws per step that pick the action"""
    smoothing_n: int = 256
    """with certified_r: noise draws per step that count it (the certify study's 1024 cost
    four times the training time; fewer draws give a looser bound, so the guard trained
    against stops a little more often than the one the study judges)"""
    smoothing_beta: float = 0.001
    """with certified_r: the certificate's failure probability per step"""
    eps: float = 1.0
    """the budget ε in the threat model's units (m and m/s under perception)"""
    threat: str = "perception"
    """threat model (jaxguard.threats): which entries the adversary moves, in what units"""
    kind: str = "optimal_attack"
    """optimal_attack (ATLA: the policy outputs the perturbation) or pa_ad (PA-AD: the policy
    picks a direction in the victim's action simplex, PGD realises it)"""
    crash_bonus: float = 5.0
    """reward on the step the victim crashes, on top of minus the victim's reward"""
    pa_ad_actor: str = "ce"
    """PA-AD's actor: ce (descend the cross-entropy of the director's target policy, its
    direction q − π(x); measured the stronger here) or cos (the paper's cosine objective,
    in the centred log-probabilities)"""
    pa_ad_c: float = 1.0
    """PA-AD with the cos actor: weight of its ‖Δ‖ term beside the cosine"""
    total_steps: int = 1_000_000
    """environment steps to train for (all slots together)"""
    num_envs: int = 32
    """parallel env slots"""
    num_steps: int = 64
    """rollout length per slot and update"""
    epochs: int = 10
    """passes over each batch"""
    minibatches: int = 4
    """minibatches per epoch"""
    lr: float = 3e-4
    """Adam learning rate (annealed linearly to 0)"""
    gamma: float = 0.99
    """discount factor"""
    gae_lambda: float = 0.95
    """λ of generalised advantage estimation"""
    clip_eps: float = 0.2
    """PPO ratio clip"""
    ent_coef: float = 0.0
    """entropy bonus weight"""
    vf_coef: float = 0.5
    """value loss weight"""
    hidden: int = 64
    """units per hidden layer of the adversary's actor and critic (two layers each)"""
    seed: int = 0
    """seed of the init, the action sampling and the training slots (slot seeds start at
    seeds.ADVERSARY_TRAIN + seed · num_envs)"""
    backend: str = "envpool"
    """simulator backend to train on"""

    def ppo(self) -> ppo.PPOConfig:
        """The PPO hyper-parameters of the one update (:func:`jaxguard.ppo.make_update`)."""
        return ppo.PPOConfig(backend=self.backend, total_steps=self.total_steps,
                             num_envs=self.num_envs, num_steps=self.num_steps,
                             epochs=self.epochs, minibatches=self.minibatches, lr=self.lr,
                             gamma=self.gamma, gae_lambda=self.gae_lambda,
                             clip_eps=self.clip_eps, ent_coef=self.ent_coef,
                             vf_coef=self.vf_coef, hidden=self.hidden, seed=self.seed)

    def validate(self) -> AdversaryConfig:
        threats.get(self.threat)  # a ValueError naming the choices
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {self.kind!r}")
        if self.shield is not None and not (math.isfinite(self.shield) and self.shield >= 0):
            raise ValueError(f"shield must be a radius >= 0 (or None), got {self.shield}")
        if self.certified_r is not None:
            if self.shield is not None:
                raise ValueError("shield and certified_r: the victim drives behind one "
                                 "defence; give one of them")
            if not (math.isfinite(self.certified_r) and self.certified_r > 0):
                raise ValueError(f"certified_r must be a radius > 0 (or None), got "
                                 f"{self.certified_r}")
            if not (math.isfinite(self.smoothing_sigma) and self.smoothing_sigma > 0):
                raise ValueError(f"smoothing_sigma must be finite and > 0, got "
                                 f"{self.smoothing_sigma}")
            for name in ("smoothing_n0", "smoothing_n"):
                v = getattr(self, name)
                if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                    raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
            if not 0 < self.smoothing_beta < 1:
                raise ValueError(f"smoothing_beta must lie in (0, 1), got "
                                 f"{self.smoothing_beta}")
            from jaxguard import smoothing

            top = float(smoothing.certified_radius(smoothing.clopper_pearson_lower(
                self.smoothing_n, self.smoothing_n, self.smoothing_beta), self.smoothing_sigma))
            if self.certified_r > top:  # every drive would stop at its first step
                raise ValueError(
                    f"certified_r {self.certified_r:g} is beyond the largest radius "
                    f"{self.smoothing_n} draws can certify ({top:.3g}: sigma times the normal "
                    f"quantile of the bound at n of n): raise smoothing_n or lower certified_r")
        if self.pa_ad_actor not in ("ce", "cos"):
            raise ValueError(f"pa_ad_actor must be ce or cos, got {self.pa_ad_actor!r}")
        if not (math.isfinite(self.pa_ad_c) and self.pa_ad_c >= 0):
            raise ValueError(f"pa_ad_c must be finite and >= 0, got {self.pa_ad_c}")
        if not (math.isfinite(self.eps) and self.eps > 0):
            raise ValueError(f"eps must be finite and > 0, got {self.eps}")
        if not (math.isfinite(self.crash_bonus) and self.crash_bonus >= 0):
            raise ValueError(f"crash_bonus must be finite and >= 0, got {self.crash_bonus}")
        self.ppo().validate()
        return self

    def realiser(self, scenario: envs.Scenario) -> Realiser:
        """The adversary's :class:`Realiser` on ``scenario``'s road; PA-AD's actor is the
        sweep's PGD in the threat model (20 steps, α = 0.1, relative to ε in world units)."""
        threat = threats.get(self.threat)
        return Realiser(self.kind, threat.on(scenario),
                        attacks.PGDConfig(relative_step=bool(threat.world)), float(self.pa_ad_c),
                        self.pa_ad_actor)

    def decision(self, scenario: envs.Scenario):
        """How the victim acts on what it receives: None (greedily), the shield of radius
        :attr:`shield` on ``scenario``'s road, or the smoothed policy of the certified guard
        (the rollout engine's ``decision``)."""
        if self.certified_r is not None:
            from jaxguard import smoothing

            return smoothing.Smoothed(self.smoothing_sigma, self.smoothing_n0,
                                      self.smoothing_n,
                                      threats.get(self.threat).on(scenario))
        if self.shield is None:
            return None
        from jaxguard import shield as shield_lib

        return shield_lib.make(self.threat, self.shield, scenario)

    def stops(self, extras: dict) -> np.ndarray | None:
        """``(N,)``: the rows the certified guard pulls over on this step, from the decision's
        ``extras`` (its vote counts); None without the guard."""
        if self.certified_r is None:
            return None
        from jaxguard import smoothing

        R = smoothing.radii(np.asarray(extras["top_count"])[:, None], self.smoothing_n,
                            self.smoothing_beta, self.smoothing_sigma)[:, 0]
        return R < self.certified_r

    def guarded_crashes(self, rec: dict) -> np.ndarray:
        """Each recorded drive's crash as the victim's defence leaves it: with the certified
        guard, a drive it stopped (its first step certified below r) did not crash; else the
        drive's own."""
        crashed = np.asarray(rec["crashed"], bool)
        if self.certified_r is None:
            return crashed
        from jaxguard import smoothing

        R = smoothing.radii(rec["top_count_seq"], self.smoothing_n, self.smoothing_beta,
                            self.smoothing_sigma)
        return crashed & (smoothing.first_below(R, self.certified_r) < 0)

    @property
    def slot_seed(self) -> int:
        return seeds.ADVERSARY_TRAIN + self.seed * self.num_envs


def _nets(dim: int, hidden: int):
    return GaussianActor(dim, (hidden, hidden)), policy_lib.Critic((hidden, hidden))


def init_params(key, obs_dim: int, dim: int, hidden: int):
    actor, critic = _nets(dim, hidden)
    ka, kc = jax.random.split(key)
    x = jnp.zeros((1, obs_dim), jnp.float32)
    return {"actor": actor.init(ka, x)["params"], "critic": critic.init(kc, x)["params"]}


def _mean(params, obs, dim, hidden):
    """The actor's mean action (what a trained adversary plays), without the critic."""
    actor, _ = _nets(dim, hidden)
    return actor.apply({"params": params["actor"]}, policy_lib.flatten_obs(obs))[0]


def _heads(params, obs, dim, hidden):
    actor, critic = _nets(dim, hidden)
    x = policy_lib.flatten_obs(obs)
    mean, log_std = actor.apply({"params": params["actor"]}, x)
    return mean, log_std, critic.apply({"params": params["critic"]}, x)


def gaussian_ppo_loss(params, mb, cfg: ppo.PPOConfig, dim: int):
    """PPO's clipped surrogate, value loss and entropy bonus for the Gaussian adversary, on a
    minibatch ``(obs, action, logp, adv, ret, valid)`` (:func:`jaxguard.ppo.ppo_loss`'s, with
    a density in place of the categorical)."""
    obs, action, old_logp, adv, ret, w = mb
    mean, log_std, value = _heads(params, obs, dim, cfg.hidden)
    logp = gaussian_logp(action, mean, log_std)
    ratio = jnp.exp(logp - old_logp)
    wmean = ppo._wmean
    mu = wmean(adv, w)
    adv = (adv - mu) / (jnp.sqrt(wmean((adv - mu) ** 2, w)) + 1e-8)
    pg = -jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - cfg.clip_eps, 1 + cfg.clip_eps) * adv)
    v_loss = 0.5 * (value - ret) ** 2
    ent = gaussian_entropy(log_std)
    loss = wmean(pg, w) + cfg.vf_coef * wmean(v_loss, w) - cfg.ent_coef * ent
    return loss, {"pg_loss": wmean(pg, w), "v_loss": wmean(v_loss, w), "entropy": ent,
                  "approx_kl": wmean((ratio - 1) - (logp - old_logp), w),
                  "std": jnp.mean(jnp.exp(log_std))}


class VictimEnv:
    """The environment as the adversary plays it: ``step(raw (N, D))`` perturbs the current
    observation (:func:`perturb`), lets the victim act on it (greedily, or through
    ``decision``), steps the driving env and returns ``(obs, − r + crash_bonus · crashed,
    terminated, truncated, info)``; ``info`` keeps the victim's ``crashed`` and ``speed`` and
    adds its ``reward`` and ``stopped``. NEXT_STEP resets pass through (their reward is 0).

    ``stops(extras) -> (N,) bool`` (a guard that pulls over, read from the decision's extras;
    :meth:`AdversaryConfig.stops`): a stopping row's drive ends before its step, as the
    failsafe ends it (the step is void, the slot starts its next drive); the adversary's
    episode terminates with reward − (the drive's remaining steps), not a crash."""

    def __init__(self, env: envs.VecEnv, victim, eps: float, realiser: Realiser,
                 crash_bonus: float, seed: int = 0, decision=None, stops=None):
        self.env, self.num_envs = env, env.num_envs
        self.seeds = getattr(env, "seeds", None)
        self.crash_bonus = float(crash_bonus)
        self._eps = jnp.full((env.num_envs,), float(eps), jnp.float32)
        self._act = _victim_step(victim.actor, realiser, decision)
        self._victim_params = victim.params["actor"]
        self._key = jax.random.PRNGKey(seed)  # the PA-AD actor's random starts
        self._stops = stops
        self._max_steps = env.scenario.max_steps if stops is not None else None
        self._t = 0
        self._obs = None
        self._driven = np.zeros(self.num_envs, np.int64)  # steps of each slot's drive
        self._resetting = np.zeros(self.num_envs, bool)   # a NEXT_STEP reset step is next

    def reset(self):
        self._obs = self.env.reset()
        self._driven[:] = 0
        self._resetting[:] = False
        return self._obs

    def step(self, raw):
        keys = jax.random.split(jax.random.fold_in(self._key, self._t), self.num_envs)
        self._t += 1
        action, extras = self._act(self._victim_params, jnp.asarray(self._obs),
                                   jnp.asarray(raw), self._eps, keys)
        action = np.asarray(action)
        stop = (np.zeros(self.num_envs, bool) if self._stops is None
                else np.asarray(self._stops(extras), bool) & ~self._resetting)
        obs, reward, term, trunc, info = self.env.step(action)
        crashed = np.asarray(info["crashed"], bool) & ~stop
        reward = np.where(stop, 0.0, np.asarray(reward, np.float32)).astype(np.float32)
        adv = -reward + self.crash_bonus * crashed  # float64, as it always was
        term = np.asarray(term, bool)
        trunc = np.asarray(trunc, bool)
        if stop.any():  # the guard pulled over before this step: it was void
            obs = np.array(obs)
            obs[stop] = self.env.reset_slots(stop)
            adv[stop] = -np.maximum(self._max_steps - self._driven[stop], 0)
            term, trunc = term | stop, trunc & ~stop
        self._driven = np.where(self._resetting, 0, self._driven + 1)
        ended = (term | trunc) & ~stop
        self._driven[stop] = 0
        self._resetting = ended
        self._obs = obs
        return obs, adv, term, trunc, {
            **info, "crashed": crashed, "reward": reward, "stopped": stop}

    def close(self):
        self.env.close()


@functools.lru_cache(maxsize=16)
def _victim_step(actor, realiser: Realiser, decision=None):
    def act(vparams, obs, raw, eps, keys):
        def model(x):
            return actor.apply({"params": vparams}, policy_lib.flatten_obs(x))

        x = realiser(model, raw, obs, eps, keys)
        if decision is not None:  # fold_in 3, as the rollout engine keys a decision
            return decision(model, x, jax.vmap(lambda k: jax.random.fold_in(k, 3))(keys))[:2]
        return jnp.argmax(model(x)[0], -1).astype(jnp.int32), {}

    return jax.jit(act)


def train(cfg: AdversaryConfig, out: str | Path | None = None, *, victim=None,
          progress: bool = True, env=None) -> tuple[dict, list[dict]]:
    """Train the adversary of ``cfg`` against ``victim`` (default: ``cfg.victim`` loaded);
    returns ``(params, history)``, one history row per update (the adversary's mean episode
    reward, the victim's crash rate over the last 200 training episodes, PPO's stats). With
    ``out`` (``PATH`` without suffix or ``PATH.msgpack``) it saves the checkpoint at the end
    (:func:`save`). ``env``: the driving env (default: ``cfg.num_envs`` slots of
    ``cfg.backend`` from :attr:`AdversaryConfig.slot_seed`)."""
    cfg.validate()
    victim = policy_lib.load_policy(cfg.victim) if victim is None else victim
    pcfg = cfg.ppo()
    scn = victim.scenario()
    realiser = cfg.realiser(scn)
    obs_dim = int(np.prod(scn.obs_shape))
    dim = realiser.dim(scn.obs_shape, victim.actor.num_actions)
    key = jax.random.PRNGKey(cfg.seed)
    key, k_init = jax.random.split(key)
    params = init_params(k_init, obs_dim, dim, cfg.hidden)
    tx = ppo.make_optimizer(pcfg)
    opt_state = tx.init(params)
    update = jax.jit(ppo.make_update(pcfg, tx, loss=functools.partial(
        gaussian_ppo_loss, cfg=pcfg, dim=dim)))
    step_fn = _sample_fn(dim, cfg.hidden)
    value_fn = jax.jit(lambda p, o: _heads(p, o, dim, cfg.hidden)[2])
    buffers = (("obs", scn.obs_shape, np.float32), ("action", (dim,), np.float32),
               *ppo._BUFFERS[2:])
    own = env is None
    base = env or envs.make_vec_env(cfg.backend, cfg.num_envs, cfg.slot_seed, scenario=scn)
    venv = VictimEnv(base, victim, cfg.eps, realiser, cfg.crash_bonus, seed=cfg.seed,
                     decision=cfg.decision(scn),
                     stops=None if cfg.certified_r is None else cfg.stops)
    book = episodes.Book(venv.num_envs).track("return")
    recent: list = []
    history = []
    t0 = time.time()
    bar = progress_lib.bar(pcfg.num_updates * pcfg.batch_size, desc="adversary", unit="step",
                           unit_scale=True, enabled=progress)
    try:
        obs = venv.reset()
        for u in range(pcfg.num_updates):
            buf, obs, key, finished = ppo.rollout(venv, book, obs, params, key, step_fn,
                                                  pcfg.num_steps, buffers=buffers)
            for rows in finished:
                recent.extend(zip(rows["return"], rows["length"], rows["crashed"]))
            recent = recent[-200:]
            key, k = jax.random.split(key)
            batch = ppo.Batch(**{name: jnp.asarray(buf[name]) for name in ppo.Batch._fields})
            params, opt_state, stats = update(params, opt_state, batch, value_fn(params, obs), k)
            row = {"update": u + 1, "steps": (u + 1) * pcfg.batch_size,
                   "wall_s": round(time.time() - t0, 2),
                   **{k_: float(x) for k_, x in stats.items()}}
            if recent:
                r = np.array(recent, np.float64)
                row.update(adv_return=r[:, 0].mean(), ep_length=r[:, 1].mean(),
                           victim_crash_rate=r[:, 2].mean())
            history.append(row)
            if not progress and (u + 1) % max(1, pcfg.num_updates // 10) == 0:
                # a line per tenth of the run where there is no bar (a log file)
                print(f"adversary {row['steps']} steps, {row['wall_s']:.0f} s: victim crashes "
                      f"{100 * row.get('victim_crash_rate', 0):.1f} % of the last "
                      f"{len(recent)} training drives", flush=True)
            bar.update(pcfg.batch_size)
            bar.set_postfix_str(f"victim crash {100 * row.get('victim_crash_rate', 0):.0f}% "
                                f"len {row.get('ep_length', 0):.1f}", refresh=False)
    finally:
        bar.close()
        if own:
            venv.close()
    if out is not None:
        save(out, params, cfg, victim_sha256=policy_lib.policy_sha256(cfg.victim),
             history=history,
             train_seeds=seeds.to_json(seeds.from_seeds(np.asarray(base.seeds)))
             if getattr(base, "seeds", None) is not None else None, dim=dim, obs_dim=obs_dim)
    return params, history


def _sample_fn(dim: int, hidden: int):
    @jax.jit
    def sample(params, obs, key):
        mean, log_std, value = _heads(params, obs, dim, hidden)
        a = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
        return a, gaussian_logp(a, mean, log_std), value

    return sample


# --------------------------------------------------------------------------- checkpoints


def checkpoint_paths(path) -> tuple[Path, Path]:
    """``(PATH.msgpack, PATH.json)`` of ``PATH`` or ``PATH.msgpack`` (a dot in the name stays)."""
    p = Path(path)
    if p.suffix != ".msgpack":
        p = p.with_name(p.name + ".msgpack")
    return p, p.with_suffix(".json")


def save(path, params, cfg: AdversaryConfig, *, victim_sha256: str | None, history,
         train_seeds, dim: int, obs_dim: int) -> Path:
    """The checkpoint: ``PATH.msgpack`` (flax bytes) and ``PATH.json`` (what made it)."""
    mp, js = checkpoint_paths(path)
    mp.parent.mkdir(parents=True, exist_ok=True)
    tail = history[-1] if history else {}
    meta = {"format": FORMAT, "kind": cfg.kind, "dim": dim, "obs_dim": obs_dim,
            "config": files.portable_fields(dataclasses.asdict(cfg)),
            "victim": files.portable_spec(cfg.victim), "victim_sha256": victim_sha256,
            "threat": cfg.threat, "eps": cfg.eps, "train_seeds": train_seeds,
            "trained_steps": tail.get("steps"), "wall_s": tail.get("wall_s"),
            "final": {k: tail.get(k) for k in ("victim_crash_rate", "adv_return",
                                               "ep_length")},
            "curve": [{k: r.get(k) for k in ("steps", "victim_crash_rate", "adv_return",
                                             "ep_length")} for r in history[::10]]}
    files.atomic_write(mp, flax.serialization.to_bytes(params))
    files.write_json(js, meta)
    return mp


@dataclass(frozen=True, eq=False)
class Adversary:
    """A trained adversary: its parameters and the JSON it was saved with."""

    params: Any
    meta: dict

    @property
    def hidden(self) -> int:
        return int(self.meta["config"]["hidden"])

    @property
    def dim(self) -> int:
        return int(self.meta["dim"])

    def raw(self, obs):
        """The mean action (R, D) on observations (R, V, 4): the deterministic attacker."""
        return _mean(self.params, obs, self.dim, self.hidden)


def check(path) -> dict:
    """The JSON of the adversary saved at ``path`` (of the first of a ``{eps}`` set); a
    FileNotFoundError or ValueError naming what is wrong (no weights are read)."""
    if EPS_FIELD in str(path):
        return check(next(iter(expand(str(path)).values())))
    mp, js = checkpoint_paths(path)
    if not mp.exists() or not js.exists():
        raise FileNotFoundError(f"no adversary at {str(path)!r} (needs {mp.name} and "
                                f"{js.name}; python -m experiments.train_adversary makes one)")
    meta = json.loads(js.read_text())
    if meta.get("format") != FORMAT:
        raise ValueError(f"{js} is not a jaxguard adversary (format {meta.get('format')!r}, "
                         f"expected {FORMAT!r})")
    return meta


def load(path) -> Adversary:
    """A saved adversary (never a pickle: flax bytes into the networks its JSON describes); a
    FileNotFoundError or ValueError naming what is wrong."""
    meta = check(path)
    mp, _ = checkpoint_paths(path)
    dim, hidden = int(meta["dim"]), int(meta["config"]["hidden"])
    template = init_params(jax.random.PRNGKey(0), int(meta.get("obs_dim", dim)), dim, hidden)
    params = flax.serialization.from_bytes(template, mp.read_bytes())
    return Adversary(params, meta)


@functools.lru_cache(maxsize=16)
def _learned_attack(path: str, geometry):
    adv = load(path)
    cfg = AdversaryConfig(**{k: v for k, v in adv.meta["config"].items()
                             if k in AdversaryConfig.__dataclass_fields__})
    realiser = dataclasses.replace(cfg.realiser(envs.PAPER_SCENARIO), geometry=geometry)

    def attack(model, obs, target, eps, keys):
        return realiser(model, adv.raw(obs), obs, eps, keys)

    attack.adversary = adv
    attack.realiser = realiser
    return attack


EPS_FIELD = "{eps}"
"""In a learned attack's path, the budget an adversary was trained at: ``learned:DIR/adv_e{eps}
.msgpack`` names one adversary per ε (:func:`learned_attack`)."""


def learned_attack(path, geometry: threats.Geometry | None = None):
    """The adversary saved at ``path`` as an :data:`jaxguard.attacks.AttackFn`: its mean
    action at each row's ε, realised as in training (PA-AD: by PGD from the row's key), in
    ``geometry`` (the study's threat model on its road); the target is ignored. A path with
    ``{eps}`` (:data:`EPS_FIELD`) names a set, one adversary per budget it was trained at:
    each row is attacked by the one trained nearest its ε (in log ε). Memoised per (path,
    geometry)."""
    if EPS_FIELD in str(path):
        return _learned_set(str(path), geometry)
    return _learned_attack(str(path), geometry)


def expand(pattern: str) -> dict[float, Path]:
    """``{ε: checkpoint}`` of the adversaries a ``{eps}`` path names (ε read from each one's
    JSON); a FileNotFoundError where none exists."""
    head, _, tail = str(pattern).partition(EPS_FIELD)
    found = {}
    for mp in sorted(Path(head).parent.glob(Path(head).name + "*" + tail)):
        if mp.name.endswith(".msgpack") and "-scan" not in mp.name:
            found[float(check(mp)["eps"])] = mp
    if not found:
        raise FileNotFoundError(f"no adversary matches {pattern!r} ({EPS_FIELD} stands for the "
                                "budget; python -m experiments.train_adversary makes them)")
    return found


@functools.lru_cache(maxsize=16)
def _learned_set(pattern: str, geometry):
    members = expand(pattern)
    budgets = jnp.log(jnp.asarray(sorted(members), jnp.float32))
    parts = [_learned_attack(str(members[e]), geometry) for e in sorted(members)]

    shared = len({p.realiser for p in parts}) == 1  # one realiser: pick the action, realise once

    def attack(model, obs, target, eps, keys):
        pick = jnp.argmin(jnp.abs(jnp.log(jnp.maximum(eps, 1e-12))[:, None] - budgets[None]),
                          axis=1)
        rows = jnp.arange(obs.shape[0])
        if shared:
            raw = jnp.stack([p.adversary.raw(obs) for p in parts])[pick, rows]
            return parts[0].realiser(model, raw, obs, eps, keys)
        xs = jnp.stack([p(model, obs, target, eps, keys) for p in parts])
        return xs[pick, rows]

    attack.members = {e: str(p) for e, p in members.items()}
    return attack


def digest(path) -> str:
    """The sha256 of the adversary's weights (of every member of a ``{eps}`` set, in order
    of ε): what names a study's cached runs of it."""
    import hashlib

    paths = list(expand(str(path)).values()) if EPS_FIELD in str(path) else [
        checkpoint_paths(path)[0]]
    h = hashlib.sha256()
    for p in paths:
        h.update(p.read_bytes())
    return h.hexdigest()
