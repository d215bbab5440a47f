"""The episode book against an env whose every episode is known in advance (probe_envs.TableEnv:
its NEXT_STEP reset steps pay reward 100, so a step the book fails to mask shows)."""

import numpy as np
import pytest
from probe_envs import TableEnv

from jaxguard import episodes
from jaxguard.episodes import Book

LENGTHS = [[3, 1, 2, 5], [1], [4, 2]]


def drive(env, book, stop=None):
    """The caller's loop of the module docstring; ``stop(book) -> mask`` ends episodes early."""
    obs = env.reset()
    book.put("first_obs", obs, book.fresh)
    streamed = []
    while not book.full:
        mask = np.zeros(env.num_envs, bool) if stop is None else stop(book)
        streamed.append(book.end_now(mask, crashed=False, stopped=True))
        obs, reward, term, trunc, info = env.step(np.zeros(env.num_envs, int))
        if mask.any():
            obs[mask] = env.reset_slots(mask)
        book.add("return", reward)
        book.maximum("top_speed", info["speed"])
        book.first("first_fast", info["speed"] >= 2)
        streamed.append(book.end_step(term | trunc, crashed=term, stopped=False))
        book.put("first_obs", obs, book.fresh)
    return streamed


def new_book(quota):
    return (Book(3, quota).track("return").track("top_speed", init=-np.inf)
            .track("first_fast", (), np.int64, init=-1).track("first_obs", (5, 4), np.float32))


def test_records_are_the_table_in_slot_episode_order():
    quota = [4, 3, 1]
    book = new_book(quota)
    streamed = drive(TableEnv(LENGTHS), book)
    rec = book.records()
    want_slot = np.repeat([0, 1, 2], quota)
    want_ep = np.concatenate([np.arange(q) for q in quota])
    want_len = np.array([LENGTHS[s][k % len(LENGTHS[s])] for s, k in zip(want_slot, want_ep)])
    np.testing.assert_array_equal(rec["slot"], want_slot)  # slot 1 finishes first, yet
    np.testing.assert_array_equal(rec["episode"], want_ep)
    np.testing.assert_array_equal(rec["length"], want_len)
    np.testing.assert_array_equal(rec["return"], want_len)  # no reset step's 100 leaked in
    np.testing.assert_array_equal(rec["top_speed"], want_len)  # speed t at step t
    np.testing.assert_array_equal(rec["first_fast"], np.where(want_len >= 2, 1, -1))
    np.testing.assert_array_equal(rec["crashed"], want_len % 2 == 1)
    assert not rec["stopped"].any()
    # each episode's first observation is (slot, episode, step 0)
    np.testing.assert_array_equal(rec["first_obs"][:, 0, :3],
                                  np.stack([want_slot, want_ep, 0 * want_ep], 1))
    # the rows handed back at each step are the same episodes, in the order they ended
    assert sum(len(r["slot"]) for r in streamed) == sum(quota)
    # episodes past the quota ran (slot 1 kept stepping while slot 0 finished) but count not
    assert book.episode[1] > quota[1] and np.all(book.episode >= quota)


def test_end_now_stops_before_the_step_and_keeps_the_scenes():
    # stop slot 0 at step 2 of every episode, slot 2 at step 0 of its episode 1
    def stop(book):
        t, ep = book.t, book.episode
        return book.live & (((np.arange(3) == 0) & (t == 2))
                            | ((np.arange(3) == 2) & (ep == 1) & (t == 0)))

    quota = [4, 2, 3]
    book = new_book(quota)
    drive(TableEnv(LENGTHS), book, stop)
    rec = book.records()
    table = np.array([LENGTHS[s][k % len(LENGTHS[s])] for s, k in zip(rec["slot"],
                                                                      rec["episode"])])
    stop_at = np.where(rec["slot"] == 0, 2, np.where((rec["slot"] == 2) & (rec["episode"] == 1),
                                                     0, 99))
    stopped = stop_at < table
    np.testing.assert_array_equal(rec["stopped"], stopped)
    np.testing.assert_array_equal(rec["length"], np.minimum(stop_at, table))
    np.testing.assert_array_equal(rec["return"], rec["length"])  # the void step is not counted
    np.testing.assert_array_equal(rec["crashed"], ~stopped & (table % 2 == 1))
    # episode k is still scene k of its slot: a stop does not shift the episodes after it
    np.testing.assert_array_equal(rec["first_obs"][:, 0, 1], rec["episode"])
    np.testing.assert_array_equal(rec["first_obs"][:, 0, 2], 0)


def test_write_keeps_each_episode_trajectory():
    """Each record's per-step accumulator holds the observation of every real step at its index
    (the reset steps' observations never land in it) and NaN after the episode's end, also for
    episodes a stop cut short."""
    quota = [4, 2, 3]
    book = Book(3, quota).track("traj", (6, 3), np.float32, init=np.nan)
    env = TableEnv(LENGTHS)
    obs = env.reset()
    while not book.full:
        mask = book.live & (np.arange(3) == 2) & (book.episode == 1) & (book.t == 1)
        book.end_now(mask, crashed=False)
        book.write("traj", obs[:, 0, :3])
        obs, _, term, trunc, _ = env.step(np.zeros(3, int))
        if mask.any():
            obs[mask] = env.reset_slots(mask)
        book.end_step(term | trunc, crashed=term)
    rec = book.records()
    for slot, ep, length, traj in zip(rec["slot"], rec["episode"], rec["length"], rec["traj"]):
        assert length == (1 if (slot, ep) == (2, 1) else LENGTHS[slot][ep % len(LENGTHS[slot])])
        np.testing.assert_array_equal(traj[:length], [[slot, ep, t] for t in range(length)])
        assert np.all(np.isnan(traj[length:]))
    with pytest.raises(ValueError, match="holds 2 steps per episode, but an episode reached "
                                         "step 2"):
        short = Book(3).track("traj", (2,), np.float32, init=np.nan)
        for _ in range(3):
            short.write("traj", np.zeros(3))
            short.end_step(np.zeros(3, bool))
    with pytest.raises(ValueError, match="has no step axis"):
        Book(3).track("x").write("x", np.zeros(3))


def test_a_streaming_book_hands_rows_back_and_keeps_none():
    book = Book(3).track("return")
    env = TableEnv(LENGTHS)
    env.reset()
    rows = []
    for _ in range(20):
        _, reward, term, trunc, _ = env.step(np.zeros(3, int))
        book.add("return", reward)
        rows.append(book.end_step(term | trunc, crashed=term))
    got = {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}
    assert not book.full and len(book.records()["slot"]) == 0
    np.testing.assert_array_equal(got["return"], got["length"])
    for s in range(3):  # each slot's episodes in order, with the table's lengths
        lengths = got["length"][got["slot"] == s]
        np.testing.assert_array_equal(lengths, np.resize(LENGTHS[s], len(lengths)))


@pytest.mark.parametrize("n, s, want", [(10, 4, [3, 3, 2, 2]), (3, 5, [1, 1, 1, 0, 0]),
                                        (8, 4, [2, 2, 2, 2])])
def test_slot_quotas(n, s, want):
    np.testing.assert_array_equal(episodes.slot_quotas(n, s), want)
    q = episodes.slot_quotas([n, 2 * n], s)
    assert q.shape == (2, s) and list(q.sum(1)) == [n, 2 * n] and np.ptp(q, axis=1).max() <= 1


def test_bad_inputs_name_the_value():
    with pytest.raises(ValueError, match="num_slots must be >= 1"):
        Book(0)
    with pytest.raises(ValueError, match="quota must be an int >= 0 or 3 of them"):
        Book(3, [1, 2])
    with pytest.raises(ValueError, match="'length' is taken"):
        Book(3).track("length")
    with pytest.raises(ValueError, match="slots must be >= 1"):
        episodes.slot_quotas(4, 0)
    book = Book(1, 2).track("return")
    book.end_step([True], crashed=True)
    book.end_step([False])
    book.end_step([True])
    with pytest.raises(ValueError, match="different fields"):
        book.records()
