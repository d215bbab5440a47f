"""Named, disjoint streams of env-slot seeds: which scenes train, fit, calibrate and evaluate.

A slot seeded ``s`` plays the same scenes on every run (``jaxguard.envs``): its episode k is a
function of ``(s, k)`` alone. Scenes are therefore held out exactly when their slot seeds are.
Each use of scenes draws its slot seeds from its own named stream, a half-open range
``[first, last)`` of seeds:

* ``evaluation``, ``detector_fit``, ``calibration``: for a user seed ``s`` (a command's
  ``--seed``) the stream starts at ``base + s * SPAN`` (:data:`STREAMS`) and spans
  :data:`SPAN` slot seeds, so the three streams of one ``s`` never meet;
* ``policy_train``, ``policy_select``: what the policy was trained on, and the slots of PPO's
  in-training greedy evaluations that picked the checkpoint (model selection counts as
  training). Training records both in the checkpoint's JSON (``train_seeds``,
  ``select_seeds``: lists of ``[first, last)``); :func:`policy_ranges` reads them back.

A condition's episodes are the first N episodes of its stream, run on :data:`WIDTH` slots seeded
``first, first + 1, ...``: the stream's episode i is episode ``i // WIDTH`` of slot
``i % WIDTH``. The width is a constant, never derived from the grid, so the k-th episode of a
stream is the same scene whatever the grid, the set of conditions or the number of workers
(docs/protocol.md, 'Seeds and episodes').

:func:`check_policy` refuses (:class:`SeedOverlap`) a run whose streams overlap the policy's
training or selection seeds, and warns when the checkpoint records none.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass

SEED_LIMIT = 2**31
"""Slot seeds lie in ``[0, SEED_LIMIT)`` (envpool and gymnasium take 31-bit seeds)."""

SPAN = 1_000_000
"""Slot seeds per (stream, user seed): the most slots one stream can give a run."""

WIDTH = 64
"""The stream width W: slots per condition, the same on both backends (so that they evaluate
the same scenes) and never derived from the grid. 64 keeps a sweep's PGD batch at hundreds to a
few thousand rows per jitted step while a 1000-episode condition still runs about 16 episodes
per slot, so few steps go to slots that have finished their quota (measured on envpool, a
19-condition sweep of 300 episodes: W = 16, 32, 64, 128 took 31, 26, 22, 24 s). On highway-env,
whose time is set by its env steps, 40 conditions × 64 slots over 2 workers hold about 0.1 MiB
per slot; docs/protocol.md, 'Seeds and episodes', has the measurements."""

STREAMS = {"evaluation": 10_000_000, "detector_fit": 20_000_000, "calibration": 30_000_000}
"""The base of each named stream: user seed ``s`` starts it at ``base + s * SPAN``."""

ADVERSARY_TRAIN = 50_000_000
"""The first slot seed of a learned adversary's training scenes (:mod:`jaxguard.adversary`):
apart from every stream a study evaluates on, so an adversary is judged on scenes it did not
train on."""

ADVERSARY_SELECT = 51_000_000
"""The first slot seed of the drives that pick the strongest of a learned adversary's
hyper-parameter scan (``python -m experiments.train_adversary --scan``): model selection,
apart from training and from every evaluation stream."""

TRAINING = ("policy_train", "policy_select")
"""The streams a policy's checkpoint records (its JSON keys: ``train_seeds``,
``select_seeds``)."""

POLICY_KEYS = {"policy_train": "train_seeds", "policy_select": "select_seeds"}

FLAG = "--allow-seed-overlap"

Log = Callable[[str], None]


class SeedError(ValueError):
    """A run's seeds cannot be checked or used: a policy's checkpoint JSON that records
    malformed seed ranges (e.g. past 2**31), or an overlap (:class:`SeedOverlap`). Raised
    before any work; a command line reports it with exit 2."""


class SeedOverlap(SeedError):
    """Two named seed ranges that must be disjoint overlap (the message names both)."""


@dataclass(frozen=True, order=True)
class SeedRange:
    """The half-open range ``[first, last)`` of slot seeds."""

    first: int
    last: int

    def __post_init__(self):
        first, last = int(self.first), int(self.last)
        if not 0 <= first <= last <= SEED_LIMIT:
            raise ValueError(f"a seed range [first, last) needs 0 <= first <= last <= 2**31, "
                             f"got [{self.first}, {self.last})")
        object.__setattr__(self, "first", first)
        object.__setattr__(self, "last", last)

    def __len__(self) -> int:
        return self.last - self.first

    def overlaps(self, other: SeedRange) -> bool:
        return max(self.first, other.first) < min(self.last, other.last)

    def as_list(self) -> list[int]:
        """``[first, last]`` (last exclusive), as results files hold it."""
        return [self.first, self.last]

    def __str__(self) -> str:
        return f"[{self.first}, {self.last})"


def _check_stream(stream: str) -> int:
    if stream not in STREAMS:
        raise ValueError(f"unknown seed stream {stream!r}: expected one of {', '.join(STREAMS)}")
    return STREAMS[stream]


def max_seed(stream: str) -> int:
    """The largest user seed whose span of ``stream`` stays below 2**31."""
    return (SEED_LIMIT - _check_stream(stream)) // SPAN - 1


def stream_start(stream: str, seed: int) -> int:
    """The first slot seed of ``stream`` for user seed ``seed``: ``base + seed * SPAN``."""
    base = _check_stream(stream)
    if int(seed) != seed or not 0 <= seed <= max_seed(stream):
        raise ValueError(f"seed must be an integer in [0, {max_seed(stream)}] (the {stream} "
                         f"stream starts at {base} + seed * {SPAN} and must stay below 2**31), "
                         f"got {seed}")
    return base + int(seed) * SPAN


def stream_range(stream: str, seed: int, n: int = WIDTH) -> SeedRange:
    """The slot seeds of ``n`` slots of ``stream`` for user seed ``seed``:
    ``[start, start + n)``."""
    start = stream_start(stream, seed)
    if int(n) != n or not 1 <= n <= SPAN:
        raise ValueError(f"a stream gives 1 to {SPAN} slots, got {n} for {stream!r}")
    return SeedRange(start, start + int(n))


def merge(ranges: Iterable[SeedRange | Sequence[int]]) -> list[SeedRange]:
    """The union of ``ranges`` as sorted, disjoint, non-adjacent ranges (empty ones dropped)."""
    out: list[SeedRange] = []
    for r in sorted(r if isinstance(r, SeedRange) else SeedRange(*r) for r in ranges):
        if not len(r):
            continue
        if out and r.first <= out[-1].last:
            out[-1] = SeedRange(out[-1].first, max(out[-1].last, r.last))
        else:
            out.append(r)
    return out


def to_json(ranges: Iterable[SeedRange]) -> list[list[int]]:
    """Ranges as a JSON list of ``[first, last]`` pairs (merged)."""
    return [r.as_list() for r in merge(ranges)]


def from_seeds(slot_seeds: Iterable[int]) -> list[SeedRange]:
    """The ranges that hold exactly the given slot seeds (runs of consecutive seeds)."""
    return merge(SeedRange(int(s), int(s) + 1) for s in slot_seeds)


def from_meta(meta: Mapping) -> dict[str, list[SeedRange]]:
    """A results file's ``meta.seeds`` back as ranges: each run stream's ``[first, last]`` and
    each policy stream's list of them (:func:`check_policy` writes it)."""
    return {k: [SeedRange(*r) for r in (v if k in TRAINING else [v])] for k, v in meta.items()}


def _as_ranges(v: SeedRange | Sequence[SeedRange]) -> list[SeedRange]:
    return [v] if isinstance(v, SeedRange) else list(v)


def overlaps(named: Mapping[str, SeedRange | Sequence[SeedRange]]) -> list[tuple]:
    """Every overlapping pair of ``named`` ranges (a name may hold one range or several), as
    ``(name_a, range_a, name_b, range_b)`` in the order of ``named``."""
    items = [(k, _as_ranges(v)) for k, v in named.items()]
    found = []
    for i, (a, ra) in enumerate(items):
        for b, rb in items[i + 1:]:
            found += [(a, x, b, y) for x in ra for y in rb if x.overlaps(y)]
    return found


def check_disjoint(named: Mapping[str, SeedRange | Sequence[SeedRange]]) -> None:
    """Raise :class:`SeedOverlap` naming the first two streams (and their ranges) that
    overlap; return None when the named ranges are pairwise disjoint."""
    found = overlaps(named)
    if found:
        a, ra, b, rb = found[0]
        raise SeedOverlap(f"seed streams {a} {ra} and {b} {rb} overlap")


def policy_ranges(config: Mapping) -> tuple[dict[str, list[SeedRange]], str | None]:
    """The training streams a policy's checkpoint JSON records, and why they are incomplete
    (None if they are complete): ``({"policy_train": [...], "policy_select": [...]},
    reason)``. A checkpoint without ``train_seeds`` (older, or not made by jaxguard) gives an
    unknown training range."""
    out: dict[str, list[SeedRange]] = {}
    for stream, key in POLICY_KEYS.items():
        v = config.get(key)
        if v is None:
            continue
        try:
            out[stream] = merge(SeedRange(*r) for r in v)
        except (TypeError, ValueError) as e:
            raise SeedError(f"the policy's checkpoint JSON: {key!r} must be a list of "
                            f"[first, last) seed ranges, got {v!r}: {e}") from None
    if "policy_train" not in out:
        return out, ("its checkpoint JSON records no training seeds (train_seeds: an older "
                     "checkpoint, or one not trained by jaxguard)")
    return out, config.get("seeds_incomplete") or None


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def check_policy(config: Mapping, used: Mapping[str, SeedRange], *, allow: bool = False,
                 flag: str = FLAG, log: Log | None = _stderr) -> dict:
    """Check a run's streams ``used`` (``{stream: range}``) against each other and against the
    policy's training and selection seeds (its checkpoint JSON ``config``); return the
    run's ``meta.seeds``: ``{stream: [first, last]}`` for the run's own streams and, for those
    the checkpoint records, ``policy_train`` / ``policy_select`` as lists of ``[first,
    last]``.

    An overlap with the policy's seeds raises :class:`SeedOverlap` naming both ranges and
    ``flag``, unless ``allow`` (then ``log`` gets a warning). A checkpoint that records no
    training seeds cannot be checked: ``log`` gets a warning and the run goes on. The run's own
    streams must always be disjoint."""
    check_disjoint(used)
    trained, unknown = policy_ranges(config)
    for stream, r in used.items():
        for t_stream, t_ranges in trained.items():
            hit = [t for t in t_ranges if t.overlaps(r)]
            if not hit:
                continue
            what = "trained on" if t_stream == "policy_train" else "selected on"
            msg = (f"the {stream} seeds {r} overlap the policy's {t_stream} seeds "
                   f"{', '.join(map(str, hit))} (its checkpoint JSON): these episodes replay "
                   f"scenes the policy was {what}")
            if not allow:
                raise SeedOverlap(f"{msg}. Choose another --seed, or pass {flag} if you mean "
                                  "it.")
            if log:
                log(f"warning: {msg} ({flag} given)")
    if unknown and log:
        log(f"warning: the policy's training seeds are unknown: {unknown}; cannot check that "
            f"the {', '.join(f'{k} seeds {v}' for k, v in used.items())} are held out")
    meta = {k: to_json(v) for k, v in trained.items()}
    meta.update({k: r.as_list() for k, r in used.items()})
    return meta
