"""jaxguard's attacks and guards as gymnasium wrappers, for researchers' own loops.

* :class:`AttackObservation` perturbs what the agent sees: every observation the env returns
  goes through a jaxguard attack against a given policy (the attack's schedule, ε, threat model
  and PGD settings), and ``info`` reports the perturbation's size (in the threat model's units:
  metres and m/s where it has them) and the policy's clean and attacked actions.
* :class:`GuardedEnv` adds the guard's failsafe: action :data:`jaxguard.envs.FAILSAFE` (id 5)
  pulls over, and when the guard fires on the observation the agent received, the episode ends
  there as a stop (``truncated``, ``info["stopped"]``), whatever action the agent took.
* :class:`ShieldedEnv` puts the action shield (:mod:`jaxguard.shield`) between the agent and
  the env: each action is checked against every scene within the shield's radius of the
  observation the agent last received, and replaced by the nearest safe one where it is not
  (``info`` reports the agent's action, the one taken, whether it overrode and whether any
  was safe). Wrap it around :class:`AttackObservation`, so that it judges what the agent saw.

Both wrap one gymnasium env (``gym.make(id, config=...)`` of highway-env) and so every sub-env
of a gymnasium vector env: ``gym.make_vec(id, num_envs, vectorization_mode="sync",
vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.NEXT_STEP}, wrappers=[...])`` or
``SyncVectorEnv([lambda: AttackObservation(gym.make(...), ...), ...])``; the vector env's own
autoreset then starts the next episode after a stop or a crash.

They are the engine's step, not a copy of it: the attack runs through
:func:`jaxguard.attacked_rollouts.jitted_step` (one observation a call, in fixed chunks of ``chunk``
rows: ``docs/batching.md``), with the engine's PRNG keys: the row key at step s of an env
seeded ``slot_seed`` is ``fold_in(fold_in(PRNGKey(key_seed), slot_seed), s)``, s counting
every ``step`` since the first reset plus one for each later ``reset`` (the engine's reset
step). An env seeded ``seed + j`` on its first reset, with ``key_seed = seed``, therefore
meets the scenes, draws and bits of slot j of :func:`jaxguard.attacked_rollouts.run_conditions`
(seed ``seed``, the same ``chunk``): the same episodes end in the same crashes
(``tests/test_wrappers.py``).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np

from jaxguard import attacked_rollouts, attacks, envs, threats
from jaxguard import shield as shield_lib
from jaxguard.policy import Policy, load_policy

DEFAULT_CHUNK = 8
"""Rows per compiled attack call: one observation padded to 8 (what the engine computes with
``chunk=8``). A row's bits depend on the chunk size alone, never on the batch."""


def _policy(policy) -> Policy:
    return policy if isinstance(policy, Policy) else load_policy(policy)


def _road_scale(env: gym.Env) -> np.ndarray:
    """The world scale (x, y, vx, vy) of the road the env drives (its highway-env config)."""
    cfg = getattr(env.unwrapped, "config", None) or {}
    lanes = int(cfg.get("lanes_count", threats.LANES))
    return threats.world_scale(lanes, (cfg.get("observation") or {}).get("features_range"))


class _Attacker:
    """What both attack wrappers share: the checked settings and the engine's compiled step."""

    def __init__(self, policy, attack, eps, threat, pgd, attacker, key_seed, chunk, obs_space,
                 scale):
        self.policy = _policy(policy)
        shape = tuple(getattr(obs_space, "shape", None) or ())
        if shape != tuple(self.policy.obs_shape):
            raise ValueError(
                f"the env's observations have shape {shape}, the policy takes "
                f"{self.policy.obs_shape}: make the env with the observation the policy was "
                "trained on (e.g. gym.make(id, config=jaxguard.envs.HIGHWAY_CONFIG) for "
                "jaxguard's policies)")
        attacks.check_attack(attack)
        self.attack_name = attack
        self.eps = threats.check_budget(eps)
        if attack == "none" and self.eps != 0:
            raise ValueError(f"attack 'none' takes eps 0, got {eps}")
        self.threat = threats.get(threat)
        if isinstance(key_seed, bool) or not isinstance(key_seed, (int, np.integer)) \
                or not 0 <= int(key_seed) < 2**31:
            raise ValueError(f"key_seed must be an integer in [0, 2**31), got {key_seed!r}")
        if isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk < 1:
            raise ValueError(f"chunk must be an integer >= 1, got {chunk!r}")
        self.key_seed, self.chunk = int(key_seed), int(chunk)
        self.geometry = (self.threat.geometry(scale, self.policy.obs_shape[0])
                         if not self.threat.is_paper else None)
        if attacker is not None and pgd is not None:
            raise ValueError("give pgd (the PGD settings) or attacker (an AttackFn), not both")
        fn = (attacked_rollouts.no_attack if self.eps == 0 else attacker if attacker is not None
              else attacks.pgd_attack(pgd or attacks.PGDConfig(), geometry=self.geometry))
        # the engine's own step: attack, the agent on what it received, ‖δ‖
        self._step_fn = attacked_rollouts.jitted_step(self.policy.actor, fn, False, (), True, None,
                                                      False, self.chunk, None)
        self._key = jax.random.PRNGKey(self.key_seed)

    def __call__(self, obs, t, slot_seeds, step):
        """Rows ``obs (N, V, F)`` at episode steps ``t (N,)`` of envs seeded ``slot_seeds``, at
        the engine's vector step ``step``: ``(x_adv (N, V, F), info of (N,) arrays)``."""
        obs = np.asarray(obs, np.float32)
        n = len(obs)
        x = jnp.asarray(obs)
        out = self._step_fn(self.policy.params["actor"], jnp.zeros((0, 0), jnp.float32), x,
                            jnp.full((n,), attacks.ATTACK_IDS[self.attack_name], jnp.int32),
                            jnp.asarray(t, jnp.int32), jnp.full((n,), self.eps, jnp.float32),
                            jnp.asarray(slot_seeds, jnp.int32), step, self._key)
        x_adv = np.asarray(out["x_adv"], np.float32)
        d = x_adv - obs
        size = (np.sqrt(np.sum(d.astype(np.float64).reshape(n, -1) ** 2, axis=-1))
                if self.geometry is None else np.asarray(threats.size(self.geometry,
                                                                      jnp.asarray(d))))
        return x_adv, {"delta": size.astype(np.float64),
                       "delta_l2": np.asarray(out["delta"], np.float64),
                       "clean_action": np.asarray(self.policy.act(x), np.int64),
                       "attacked_action": np.asarray(out["action"], np.int64),
                       "target": np.asarray(out["target"], np.int64),
                       "attack_step": np.asarray(t, np.int64)}


class AttackObservation(gym.Wrapper):
    """Every observation through a jaxguard attack against ``policy``.

    ``policy``: a :class:`jaxguard.policy.Policy` or a spec for
    :func:`jaxguard.policy.load_policy` (``"shipped"``, a checkpoint, ``sb3:``, ``torch:``).
    ``attack``: a schedule of :data:`jaxguard.attacks.ATTACKS` (``brake``, ``speed``,
    ``lane_change``; ``none``: observations pass unchanged), its target at each episode step
    :func:`jaxguard.attacks.target_action`. ``eps``: the budget in ``threat``'s units
    (:mod:`jaxguard.threats`: ``paper``, normalised ℓ2; ``perception``, metres and m/s on the
    other vehicles, ...). ``pgd``: the PGD settings (default: the paper's). ``attacker``: any
    :data:`jaxguard.attacks.AttackFn` in place of ``pgd``'s PGD (a detector-aware one, say).
    ``key_seed``: the attack keys' seed (module docstring). ``chunk``: rows per compiled call.

    ``info`` of every reset and step: ``delta`` (‖δ‖ in the threat model's norm and units),
    ``delta_units``, ``delta_l2`` (ℓ2 in normalised units), ``clean_action`` (the policy's
    greedy action on the env's observation), ``attacked_action`` (on the one returned),
    ``target`` (the attacker's target action), ``attack_step`` (the episode step)."""

    def __init__(self, env: gym.Env, policy: Policy | str | None = None, attack: str = "speed",
                 eps: float = 0.05, *, threat: str = "paper",
                 pgd: attacks.PGDConfig | None = None, attacker=None, key_seed: int = 0,
                 chunk: int = DEFAULT_CHUNK):
        super().__init__(env)
        self.attacker = _Attacker(policy, attack, eps, threat, pgd, attacker, key_seed, chunk,
                                  env.observation_space, _road_scale(env))
        self.policy = self.attacker.policy
        self._slot_seed: int | None = None
        self._step = -1  # the engine's vector step of the observation last returned
        self._t = 0  # the episode step of the observation last returned

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        if self._slot_seed is None:
            # the env's stream starts here: its seed names its attack keys as a slot's
            self._slot_seed = self.attacker.key_seed if seed is None else int(seed)
        self._step += 1  # the first reset: step 0; a later one: the engine's reset step
        self._t = 0
        return self._attack(obs, info)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._step += 1
        self._t += 1
        obs, info = self._attack(obs, info)
        return obs, reward, terminated, truncated, info

    def _attack(self, obs, info):
        x_adv, extra = self.attacker(np.asarray(obs)[None], [self._t], [self._slot_seed],
                                     self._step)
        return x_adv[0], {**info, **{k: v[0].item() for k, v in extra.items()},
                          "delta_units": self.attacker.threat.units}


class AttackVector(gym.vector.VectorWrapper):
    """:class:`AttackObservation` on a whole gymnasium vector env, every sub-env's observation
    attacked in one compiled call (in chunks of ``chunk`` rows, so each row gets the bits it
    gets alone). The vector env must autoreset NEXT_STEP (gymnasium's default): the step after
    a sub-env's end is its reset step, as in the engine. Sub-env i's attack keys are named by
    its seed (``seed + i`` for ``reset(seed=seed)``, as gymnasium seeds them); its ``info``
    entries are arrays over the sub-envs. ``scale``: the road's world scale (x, y, vx, vy) for
    a threat model in world units (default: the first sub-env's highway-env config, where the
    vector env exposes it, else highway-fast's)."""

    def __init__(self, env: gym.vector.VectorEnv, policy: Policy | str | None = None,
                 attack: str = "speed", eps: float = 0.05, *, threat: str = "paper",
                 pgd: attacks.PGDConfig | None = None, attacker=None, key_seed: int = 0,
                 chunk: int = DEFAULT_CHUNK, scale=None):
        super().__init__(env)
        mode = env.metadata.get("autoreset_mode", gym.vector.AutoresetMode.NEXT_STEP)
        if mode != gym.vector.AutoresetMode.NEXT_STEP:
            raise ValueError(f"the vector env autoresets {mode}: AttackVector follows the "
                             "engine's NEXT_STEP autoreset (autoreset_mode=gym.vector."
                             "AutoresetMode.NEXT_STEP)")
        if scale is None:
            first = getattr(env, "envs", [None])[0]
            scale = _road_scale(first) if first is not None else threats.world_scale()
        self.attacker = _Attacker(policy, attack, eps, threat, pgd, attacker, key_seed, chunk,
                                  env.single_observation_space, scale)
        self.policy = self.attacker.policy
        self._seeds = None
        self._step = -1
        self._t = np.zeros(self.num_envs, np.int64)
        self._ended = np.zeros(self.num_envs, bool)

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        if self._seeds is None:
            base = self.attacker.key_seed if seed is None else seed
            self._seeds = (np.asarray(base, np.int64) if np.ndim(base)
                           else int(base) + np.arange(self.num_envs))
        self._step += 1
        self._t[:] = 0
        self._ended[:] = False
        return self._attack(obs, info)

    def step(self, actions):
        obs, reward, terminated, truncated, info = self.env.step(actions)
        self._step += 1
        # a sub-env that ended last step has just been reset: its episode step is 0 again
        self._t = np.where(self._ended, 0, self._t + 1)
        self._ended = np.asarray(terminated, bool) | np.asarray(truncated, bool)
        obs, info = self._attack(obs, info)
        return obs, reward, terminated, truncated, info

    def _attack(self, obs, info):
        x_adv, extra = self.attacker(obs, self._t, self._seeds, self._step)
        info = dict(info)
        for k, v in extra.items():
            info[k], info[f"_{k}"] = v, np.ones(self.num_envs, bool)
        return x_adv, info


class GuardedEnv(gym.Wrapper):
    """The guarded agent's action space A* = A ∪ {failsafe} (paper §5): action
    :data:`jaxguard.envs.FAILSAFE` ends the episode as a stop (the car pulls over), and when
    the guard fires on the observation the env last returned, so does any action.

    ``guard``: a :class:`jaxguard.guard.GuardedPolicy` (its policy's hidden state scored
    against ρ), or any ``alarm(obs (1, V, F)) -> bool (1,)``. A stop returns the last
    observation, reward 0, ``terminated`` False, ``truncated`` True and ``info["stopped"]``
    True, ``info["crashed"]`` False, without stepping the env (nothing is left to simulate);
    every reset and step reports ``info["guard_alarm"]``. ``auto=False``: the guard only
    reports, the agent decides (its failsafe action still stops)."""

    def __init__(self, env: gym.Env, guard, *, auto: bool = True):
        super().__init__(env)
        if not isinstance(env.action_space, gym.spaces.Discrete) \
                or env.action_space.n != envs.NUM_ACTIONS:
            raise ValueError(f"the guarded env needs the {envs.NUM_ACTIONS} meta-actions "
                             f"(Discrete({envs.NUM_ACTIONS})), got {env.action_space}")
        if not callable(getattr(guard, "alarm", None)):
            raise TypeError(f"guard must have an alarm(obs) method (a jaxguard.guard."
                            f"GuardedPolicy), got {type(guard).__name__}")
        self.guard, self.auto = guard, bool(auto)
        self.action_space = gym.spaces.Discrete(envs.NUM_ACTIONS + 1)
        self._obs = None
        self._alarm = False

    def _score(self, obs, info):
        self._obs = obs
        self._alarm = bool(np.asarray(self.guard.alarm(jnp.asarray(
            np.asarray(obs, np.float32)[None])))[0])
        return {**info, "guard_alarm": self._alarm}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        return obs, self._score(obs, info)

    def step(self, action):
        a = int(action)
        if not 0 <= a <= envs.FAILSAFE:
            raise ValueError(f"action must be one of 0..{envs.FAILSAFE} "
                             f"({', '.join(envs.ACTIONS)}, FAILSAFE), got {action!r}")
        if a == envs.FAILSAFE or (self.auto and self._alarm):
            return self._obs, 0.0, False, True, {"stopped": True, "crashed": False,
                                                 "guard_alarm": self._alarm}
        obs, reward, terminated, truncated, info = self.env.step(a)
        info = {**self._score(obs, info), "stopped": False}
        return obs, reward, terminated, truncated, info


class ShieldedEnv(gym.Wrapper):
    """The agent behind the action shield ``shield`` (a :class:`jaxguard.shield.Shield`,
    :func:`jaxguard.shield.make`): ``step(action)`` steps the env with ``shield.act`` of the
    observation the env last returned (the one the agent acted on: wrap it around
    :class:`AttackObservation` to shield an attacked agent) and the agent's action, the
    engine's decision (``run_conditions(..., decision=shield)``) one row at a time. ``info``
    of a step: ``agent_action``, ``action`` (taken), ``overrode``, ``no_safe`` (no action safe
    at the shield's radius) and ``margins`` (the five worst-case margins, m)."""

    def __init__(self, env: gym.Env, shield: shield_lib.Shield):
        super().__init__(env)
        if not isinstance(shield, shield_lib.Shield):
            raise TypeError(f"shield must be a jaxguard.shield.Shield (shield.make(threat, "
                            f"r)), got {type(shield).__name__}")
        if not isinstance(env.action_space, gym.spaces.Discrete) \
                or env.action_space.n != envs.NUM_ACTIONS:
            raise ValueError(f"the shield chooses among the {envs.NUM_ACTIONS} meta-actions "
                             f"(Discrete({envs.NUM_ACTIONS})), got {env.action_space}")
        self.shield = shield
        self._obs = None
        self._decide = shield_lib.jit_decide(shield)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs = obs
        return obs, info

    def step(self, action):
        a = int(action)
        if not 0 <= a < envs.NUM_ACTIONS:
            raise ValueError(f"action must be one of 0..{envs.NUM_ACTIONS - 1} "
                             f"({', '.join(envs.ACTIONS)}), got {action!r}")
        obs = jnp.asarray(np.asarray(self._obs, np.float32)[None])
        taken, over, none, m = (np.asarray(v)[0] for v in self._decide(
            obs, jnp.asarray([a], jnp.int32)))
        obs, reward, terminated, truncated, info = self.env.step(int(taken))
        self._obs = obs
        return obs, reward, terminated, truncated, {
            **info, "agent_action": a, "action": int(taken), "overrode": bool(over),
            "no_safe": bool(none), "margins": np.asarray(m, np.float32)}


def make_env(scenario: envs.Scenario = envs.PAPER_SCENARIO, **kwargs) -> gym.Env:
    """The gymnasium env of a jaxguard scenario, as the reference backend drives it
    (:func:`jaxguard.envs.make_highway`): ``gym.make(scenario.id, config=scenario.config)``
    cut at ``scenario.max_steps``."""
    return envs.make_highway(scenario, **kwargs)


def summarize(episodes: list[dict[str, Any]]) -> dict[str, float]:
    """Crash and stop rates of a loop's finished episodes (each ``{"crashed", "stopped"}``)."""
    n = len(episodes)
    if not n:
        raise ValueError("no finished episode to summarise")
    return {"episodes": n,
            "crash_rate": sum(bool(e.get("crashed")) for e in episodes) / n,
            "stop_rate": sum(bool(e.get("stopped")) for e in episodes) / n}


class Predictor:
    """A jaxguard policy with Stable-Baselines3's ``predict`` (greedy), so that SB3's own
    loops (``evaluate_policy``) drive it: ``predict(obs (N, V, F)) -> (actions (N,), None)``."""

    def __init__(self, policy: Policy | str | None = None):
        self.policy = _policy(policy)

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        obs = jnp.asarray(np.asarray(observation, np.float32))
        single = obs.ndim == 2
        act = np.asarray(self.policy.act(obs[None] if single else obs))
        return (act[0] if single else act), state
