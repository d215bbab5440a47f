"""The episode book: gymnasium's NEXT_STEP autoreset bookkeeping for a vector env, in one place.

A vector env steps its N slots together. When slot i's episode ends (terminated or truncated),
gymnasium 1.x's NEXT_STEP autoreset makes slot i's *next* step a reset step: its action is
ignored, its reward is 0 and it returns the first observation of slot i's next episode. Whatever
counts steps, sums rewards or records episodes must leave that step out. A :class:`Book` does it
for all of jaxguard (evaluation, attacked rollouts, PPO, the guarded loop):

* ``live (N,)``: the coming step of each slot is a real one (not a reset step);
* ``t (N,)``: the step index within each slot's episode (0 on its first observation);
* accumulators registered by name (:meth:`Book.track`), updated on live steps only
  (:meth:`Book.add`, :meth:`Book.maximum`, :meth:`Book.first`, and :meth:`Book.write`, which
  keeps a per-step trajectory) or where the caller says (:meth:`Book.put`), and started afresh
  with each episode;
* quotas fixed in advance: slot i records its first ``quota[i]`` episodes. Later episodes still
  run (a vector env steps every slot) but are not recorded. Which episodes count is thus fixed
  before any is run: taking them in the order they finish would favour short (crashed) ones;
* records: one row per recorded episode (``slot, episode, length``, every accumulator, and the
  fields given when it ended), ordered by (slot, episode).

One step of a caller reads::

    action = act(obs, book.t)
    obs, reward, term, trunc, info = env.step(action)
    book.add("return", reward)
    book.end_step(term | trunc, crashed=info["crashed"])

An episode may also end before a step, without the env (:meth:`Book.end_now`: the guard's
failsafe stop); its slot then spends the coming step as a reset step, as after the env's own end.
"""

from __future__ import annotations

import numpy as np

# names every record has; accumulators may not take them
RESERVED = ("slot", "episode", "length")


def slot_quotas(episodes, slots: int) -> np.ndarray:
    """How many episodes each of ``slots`` slots records so that they make ``episodes`` in all:
    slot j records ``episodes // slots + (j < episodes % slots)``. ``episodes`` is an int
    (→ ``(slots,)``) or one count per condition (C,) (→ ``(C, slots)``)."""
    episodes = np.asarray(episodes, np.int64)
    if int(slots) < 1:
        raise ValueError(f"slots must be >= 1, got {slots}")
    if np.any(episodes < 0):
        raise ValueError(f"episodes must be >= 0, got {episodes}")
    j = np.arange(int(slots))
    return episodes[..., None] // slots + (j < episodes[..., None] % slots)


class Book:
    """NEXT_STEP autoreset bookkeeping for ``num_slots`` slots (see the module docstring).

    ``quota``: episodes to record per slot (an int or ``(num_slots,)``); None streams: every
    episode is counted and handed back by :meth:`end_step`, none is kept (PPO's statistics).
    The book holds host-side NumPy state and is updated in place, one call per env step.
    """

    def __init__(self, num_slots: int, quota=None):
        n = int(num_slots)
        if n < 1:
            raise ValueError(f"num_slots must be >= 1, got {num_slots}")
        self.num_slots = n
        self.keep = quota is not None
        if quota is None:
            self.quota = np.full(n, np.iinfo(np.int64).max, np.int64)
        else:
            q = np.asarray(quota, np.int64)
            if q.ndim > 1 or (q.ndim == 1 and q.shape != (n,)) or np.any(q < 0):
                raise ValueError(f"quota must be an int >= 0 or {n} of them, got {quota}")
            self.quota = np.broadcast_to(q, (n,)).copy()
        self._t = np.zeros(n, np.int64)
        self._episode = np.zeros(n, np.int64)
        # the coming step is a reset step: the slot's episode ended at the last step
        self.resetting = np.zeros(n, bool)
        # the slot's current observation is the first of an episode (all of them after reset())
        self.fresh = np.ones(n, bool)
        self._acc: dict[str, tuple[np.ndarray, object]] = {}
        self._rows: list[dict[str, np.ndarray]] = []

    # ------------------------------------------------------------------ state

    @property
    def t(self) -> np.ndarray:
        """(N,) int64: each slot's step index within its episode (a copy: the book moves on)."""
        return self._t.copy()

    @property
    def episode(self) -> np.ndarray:
        """(N,) int64: the index of each slot's current episode (a copy)."""
        return self._episode.copy()

    @property
    def live(self) -> np.ndarray:
        """(N,) bool: the coming step of each slot is real (its action is taken)."""
        return ~self.resetting

    @property
    def counting(self) -> np.ndarray:
        """(N,) bool: the slot's current episode will be recorded (within its quota)."""
        return self._episode < self.quota

    @property
    def full(self) -> bool:
        """Every slot has finished its quota."""
        return bool(np.all(self._episode >= self.quota))

    # ------------------------------------------------------------------ accumulators

    def track(self, name: str, shape: tuple[int, ...] = (), dtype=np.float64, init=0) -> Book:
        """Register an accumulator ``(N, *shape)`` that starts each episode at ``init``;
        returns the book (calls chain)."""
        if name in RESERVED or name in self._acc:
            raise ValueError(f"accumulator name {name!r} is taken (reserved: {RESERVED}, "
                             f"tracked: {tuple(self._acc)})")
        self._acc[name] = (np.full((self.num_slots, *shape), init, dtype), init)
        return self

    def add(self, name: str, value) -> None:
        """Sum ``value (N, ...)`` over the episode's real steps."""
        acc, live = self._acc[name][0], self.live
        acc[live] += np.asarray(value)[live]

    def maximum(self, name: str, value) -> None:
        """Keep the largest ``value (N, ...)`` of the episode's real steps."""
        acc, live = self._acc[name][0], self.live
        acc[live] = np.maximum(acc[live], np.asarray(value)[live])

    def first(self, name: str, hit) -> None:
        """Keep the step index of the episode's first real step where ``hit (N, ...)`` holds
        (track it with ``dtype=np.int64, init=-1``: −1 means never)."""
        acc = self._acc[name][0]
        expand = (slice(None),) + (None,) * (acc.ndim - 1)
        new = np.asarray(hit, bool) & self.live[expand] & (acc < 0)
        acc[new] = np.broadcast_to(self._t[expand], acc.shape)[new]

    def write(self, name: str, value) -> None:
        """Store ``value (N, ...)`` at index ``t`` of each live slot's per-step accumulator
        ``(N, T, ...)`` (track it with ``shape=(T, ...)`` and ``init=np.nan``: the steps after
        the episode's end stay NaN), so an episode's record holds its whole trajectory."""
        acc = self._acc[name][0]
        if acc.ndim < 2:
            raise ValueError(f"accumulator {name!r} of shape {acc.shape[1:]} has no step axis "
                             "(track it with shape=(T, ...))")
        live = np.flatnonzero(self.live)
        t = self._t[live]
        if np.any(t >= acc.shape[1]):
            raise ValueError(f"accumulator {name!r} holds {acc.shape[1]} steps per episode, "
                             f"but an episode reached step {int(t.max())}")
        acc[live, t] = np.asarray(value)[live]

    def put(self, name: str, value, where) -> None:
        """Set the accumulator to ``value (N, ...)`` on the slots ``where (N,)`` holds, live or
        not (e.g. a reservoir sample, or an episode's first observation where ``fresh``)."""
        acc, where = self._acc[name][0], np.asarray(where, bool)
        acc[where] = np.asarray(value)[where]

    # ------------------------------------------------------------------ episode ends

    def end_step(self, done, **fields) -> dict[str, np.ndarray]:
        """Close an env step: count it for the live slots, end the episodes of the live slots
        where ``done (N,)`` holds (recording those within quota, with ``fields``, each an
        (N, ...) array or a scalar), and start the episodes of the slots whose step was a reset
        step. Returns the rows recorded at this step (as :meth:`records`, in slot order)."""
        live = self.live
        self._t[live] += 1
        ended = live & np.asarray(done, bool)
        rows = self._close(ended, fields)
        # the slots that spent this step resetting now hold a new episode's first observation
        self.fresh = self.resetting
        self._t[self.fresh] = 0
        for acc, init in self._acc.values():
            acc[self.fresh] = init
        self.resetting = ended
        return rows

    def end_now(self, mask, **fields) -> dict[str, np.ndarray]:
        """End the episodes of the live slots in ``mask (N,)`` before the coming step, after
        ``t`` steps (the guard's failsafe: the episode stops without the env ending it). The
        caller restarts those slots' envs; their coming step is then a reset step, as after an
        env's own episode end. Returns the rows recorded."""
        ended = self.live & np.asarray(mask, bool)
        rows = self._close(ended, fields)
        self.resetting = self.resetting | ended
        return rows

    def _close(self, ended: np.ndarray, fields: dict) -> dict[str, np.ndarray]:
        idx = np.flatnonzero(ended & self.counting)
        row = {"slot": idx, "episode": self._episode[idx], "length": self._t[idx]}
        row.update({name: acc[idx] for name, (acc, _) in self._acc.items()})
        for key, v in fields.items():
            if key in row:
                raise ValueError(f"field name {key!r} is taken (by the book or an accumulator)")
            row[key] = np.asarray(v)[idx] if np.ndim(v) else np.full(len(idx), v)
        self._episode[ended] += 1
        if self.keep and len(idx):
            self._rows.append(row)
        return row

    # ------------------------------------------------------------------ records

    def records(self) -> dict[str, np.ndarray]:
        """One row per recorded episode, ordered by (slot, episode): ``slot``, ``episode``,
        ``length`` (the real steps it took), every accumulator and every field."""
        if not self._rows:
            out = {"slot": np.zeros(0, np.int64), "episode": np.zeros(0, np.int64),
                   "length": np.zeros(0, np.int64)}
            out.update({name: acc[:0] for name, (acc, _) in self._acc.items()})
            return out
        keys = self._rows[0].keys()
        for r in self._rows:
            if r.keys() != keys:
                raise ValueError(f"episodes ended with different fields: {sorted(keys)} and "
                                 f"{sorted(r.keys())}")
        cols = {k: np.concatenate([r[k] for r in self._rows]) for k in keys}
        order = np.lexsort((cols["episode"], cols["slot"]))
        return {k: v[order] for k, v in cols.items()}
