"""Combinators: one attacker made of several, and one attacker on fixed chunks of rows.

* :class:`BestOf` runs every attempt on the batch and keeps, per row, the first that its judge
  says won (else the nearest): restarts (:func:`jaxguard.attacks.restarts`) and λ grids
  (:func:`jaxguard.adaptive.lam_grid`) are this one combinator, with one key scheme
  (:func:`attempt_keys`).
* :class:`Chunked` runs an attack on fixed-size chunks of rows, so that a row's bits do not
  depend on its batch (docs/batching.md); :func:`chunk_map` is what it and the rollouts'
  chunked step stand on.

Both take and give :data:`jaxguard.attacks.AttackFn`; ``jaxguard.attacks`` hands their names on.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from jaxguard.pgd import Model

# --------------------------------------------------------------------------- combinators: one
# attacker from several

# A judge ranks one attempt's result per row: ``judge(model, x (R, *S), target (R,)) -> (won (R,)
# bool, rank (R,) float)``, ``won`` the attacker's goal met at ``x``, ``rank`` how near it came
# (lower is nearer; looked at only where no attempt won).
Judge = Callable[[Model, jax.Array, jax.Array], tuple[jax.Array, jax.Array]]


def target_margin(logits: jax.Array, target: jax.Array) -> jax.Array:
    """``(R,)``: the runner-up logit minus the target's (< 0: the target is the greedy
    action, up to ties)."""
    t_logit = jnp.take_along_axis(logits, target[:, None], axis=-1)[:, 0]
    others = jnp.where(jax.nn.one_hot(target, logits.shape[-1], dtype=bool), -jnp.inf, logits)
    return jnp.max(others, axis=-1) - t_logit


def target_judge(model: Model, x: jax.Array, target: jax.Array):
    """The detector-blind attacker's judge: won = the greedy action is the target; rank = the
    target's margin (:func:`target_margin`)."""
    logits, _ = model(x)
    return jnp.argmax(logits, -1) == target, target_margin(logits, target)


def attempt_keys(keys: jax.Array, i: int) -> jax.Array:
    """The one key scheme of every combinator: attempt ``i`` of an attacker runs on the rows'
    own keys when ``i = 0`` and on ``fold_in(row key, i)`` after, so that attempt 0 of a
    best-of is the attacker it wraps, to the bit, and no two attempts share a random start."""
    return keys if i == 0 else jax.vmap(lambda k: jax.random.fold_in(k, i))(keys)


@dataclass(frozen=True, eq=False)
class BestOf:
    """An :data:`AttackFn` made of several: every attempt runs on the batch (attempt ``i`` on
    :func:`attempt_keys`), and per row the first attempt that ``judge`` says won is kept, else
    the one of the lowest rank (the first of equals). Restarts (:func:`restarts`) and a grid
    of λ (:func:`jaxguard.adaptive.lam_grid`) are this one combinator; an attacker that can
    query its goal tries them all and keeps what works. :meth:`picked` also returns each row's
    attempt. Hashed by identity, as the engine's compiled step is memoised per attacker.
    Attempts that are one function (the same object) are traced once and mapped over their
    keys, and the judge once over all results: a compiled program holds one copy of each
    distinct attack, whatever the number of restarts (the same bits as one call per attempt,
    compiled)."""

    attempts: tuple
    judge: Judge

    def __post_init__(self):
        object.__setattr__(self, "attempts", tuple(self.attempts))
        if not self.attempts:
            raise ValueError("BestOf needs at least one attempt")

    def picked(self, model, obs, target, eps, keys):
        """``(x_adv (R, *S), attempt (R,) int32)``: each row's kept result and its attempt."""
        if len(self.attempts) == 1:
            return (self.attempts[0](model, obs, target, eps, keys),
                    jnp.zeros(obs.shape[0], jnp.int32))
        # One traced copy per distinct attack, not per attempt: the attempts that are one
        # function (restarts: one PGD on other keys) run mapped over their keys, and the judge
        # once over every attempt's result (lax.map: a loop over one compiled body, the same
        # shapes and operations as the calls one by one, so the same bits; a program with k
        # restarts compiles its PGD once, not k times).
        groups: dict[int, tuple[Callable, list[int]]] = {}
        for i, attack in enumerate(self.attempts):
            groups.setdefault(id(attack), (attack, []))[1].append(i)
        xs = [None] * len(self.attempts)
        for attack, idx in groups.values():
            if len(idx) == 1:
                xs[idx[0]] = attack(model, obs, target, eps, attempt_keys(keys, idx[0]))
                continue
            out = jax.lax.map(lambda k, attack=attack: attack(model, obs, target, eps, k),
                              jnp.stack([attempt_keys(keys, i) for i in idx]))
            for j, i in enumerate(idx):
                xs[i] = out[j]
        xs = jnp.stack(xs)
        won, rank = jax.lax.map(lambda x: self.judge(model, x, target), xs)
        pick = jnp.where(won.any(0), jnp.argmax(won, 0), jnp.argmin(rank, 0)).astype(jnp.int32)
        return xs[pick, jnp.arange(obs.shape[0])], pick

    def __call__(self, model, obs, target, eps, keys):
        return self.picked(model, obs, target, eps, keys)[0]


def best_of(attempts, judge: Judge = target_judge) -> Callable:
    """:class:`BestOf` of ``attempts``; one attempt is that attacker itself."""
    attempts = tuple(attempts)
    return attempts[0] if len(attempts) == 1 else BestOf(attempts, judge)


@dataclass(frozen=True, eq=False)
class Chunked:
    """An :data:`AttackFn` run on fixed-size chunks of ``chunk`` rows, one after another
    (``lax.map`` over the batch cut into chunks, the last one padded with copies of the last
    row, whose results are dropped): XLA compiles the attack for a ``chunk``-row batch whatever
    the caller's batch, so a row's result does not depend on how many rows share the call,
    only on the chunk it falls in (XLA picks kernels by shape: without chunking a row's
    iterates can differ in the last bits between batches of different sizes, and PGD can
    amplify them; docs/batching.md). A batch of at most ``chunk`` rows is padded to one chunk.
    Hashed by identity, as :class:`BestOf`."""

    attack: Callable
    chunk: int

    def __post_init__(self):
        if isinstance(self.chunk, bool) or not isinstance(self.chunk, int) or self.chunk < 1:
            raise ValueError(f"chunk must be an integer >= 1, got {self.chunk!r}")

    def __call__(self, model, obs, target, eps, keys):
        return chunk_map(lambda o, t, e, k: self.attack(model, o, t, e, k),
                         (obs, target, eps, keys), self.chunk)


def chunk_map(fn: Callable, rows, chunk: int):
    """``fn(*rows)`` computed on fixed chunks of ``chunk`` rows: every leaf of the pytree
    ``rows`` (its leading axis the rows) cut into chunks, the last padded with copies of the
    last row, ``fn`` run on one chunk after another (``lax.map``, not vmap: vmap would merge
    the chunks back into one batch-sized GEMM), the results put back in order and the padding
    dropped. What :class:`Chunked` and the rollouts' chunked step
    (:func:`jaxguard.attacked_rollouts.make_step_fn`) both stand on."""
    n_rows = jax.tree_util.tree_leaves(rows)[0].shape[0]
    n = -(-n_rows // chunk)
    pad = n * chunk - n_rows

    def cut(a):
        if pad:
            a = jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)])
        return a.reshape(n, chunk, *a.shape[1:])

    out = jax.lax.map(lambda r: fn(*r), jax.tree_util.tree_map(cut, tuple(rows)))
    return jax.tree_util.tree_map(lambda a: a.reshape(n * chunk, *a.shape[2:])[:n_rows], out)


def chunked(attack, chunk: int | None):
    """``attack`` on fixed chunks of ``chunk`` rows (:class:`Chunked`), memoised per (attack,
    chunk) so that the engine's compiled step is reused; None: ``attack`` itself, one batch."""
    if chunk is None:
        return attack
    try:
        return _chunked(attack, chunk)
    except TypeError:  # an unhashable chunk: Chunked names it
        return Chunked(attack, chunk)


@functools.lru_cache(maxsize=128)
def _chunked(attack, chunk: int) -> Chunked:
    return Chunked(attack, chunk)
