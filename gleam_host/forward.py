"""What each downlink carries when the host selects (``gleam-host --forward select``), sans-IO.

The relay keeps, per target, the newest lists of every sender (its *window*: up to ``WINDOW_LISTS``
each, within their max age), each as integers (protocol.dense.DenseBlock) with every sample's coarse cell on the sphere
(HEALPix order ``CELL_ORDER``: 3072 cells of ~3.7 degrees, about a 32^2 map's texels). For every
receiver it remembers, per cell, until when its own lists cover it (``own_until``: its own lists
say what its camera sees) and until when it holds a sample we sent it (``got_until``: a list's
samples count until its max age), and when it last got one (``got_at``). For every sender, per
cell, the level of its samples and when that level last changed by more than ``CHANGE_STOPS``.

A receiver's turn (at most every ``SELECT_INTERVAL_S``, or at once when a list arrives whose light
changed in ``CHANGE_TURN_CELLS`` cells or more: a change does not wait out the interval, as it
would not with ``--forward all``; with what its downlink bucket holds) fills
the budget from the window's lists it has not had, sample by sample in this order of classes:

0. *lacking*: cells it has no recent sample of, neither its own nor ours;
1. *changed*: cells whose light changed at the sender since the receiver last got a sample there
   (in its own view too: what it holds of ours there is from before the change);
2. *rest*: other cells it does not see itself;
3. *own*: cells its own camera sees.

Within a class, samples that stand for themselves (the runs' weight 1: a list's lights and their
rings) go first, the others in random order (a random subset of a spread list is a thinner spread
list): one order per list, drawn when it enters the window (``WindowList.rank``). Each list that contributes becomes one forwarded list: the same sender, sequence, capture
time, viewpoint, runs and clipped tail (recounted for the samples it keeps) and gain report, so a list still names
the camera that took its samples (README "Reliability") and a receiver's per-peer colour gains
keep working; a list a receiver has had is not offered to it again. A list worth too few samples
for its framing waits for the receiver's next turn (``MIN_SAMPLES_PER_LIST``). With no downlink cap
every list goes whole (what ``--forward all`` does).

All functions are plain functions of arrays and ``now_s`` (seconds, the relay's clock).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from protocol import (
    DENSE_ENCODING,
    SAMPLE_ENCODING,
    SampleList,
    decode_samples,
    encode_message,
    encode_samples,
    encode_solid_angle_runs,
    list_wire_bytes,
)
from protocol.dense import DEFAULT_ORDER, DenseBlock, pack_dense, parse_dense, quantise_dense
from protocol.healpix import directions_to_pixels, pixel_count
from protocol.list_fields import decode_solid_angle_runs

__all__ = [
    "CELL_ORDER",
    "CELLS",
    "SELECT_INTERVAL_S",
    "MIN_SAMPLES_PER_LIST",
    "WindowList",
    "SenderCells",
    "ReceiverCells",
    "window_list",
    "classify",
    "choose",
    "forwarded_frames",
    "best_encoding",
    "window_room_bytes",
    "window_wait_s",
]

CELL_ORDER = 4
CELLS = pixel_count(CELL_ORDER)
SELECT_INTERVAL_S = 0.2  # a receiver's turns are at least this far apart (the policies' update interval)
WINDOW_LISTS = 4  # a sender's newest lists kept (those within their max age)
CAP_WINDOW_S = 1.0  # a downlink carries at most its cap times this in any window this long
_WINDOW_SLACK_S = 1e-6
MIN_SAMPLES_PER_LIST = 64  # a forwarded list carries at least this many (its framing is ~300-600 bytes)
CHANGE_STOPS = 1.0  # a cell's level at a sender moved by more than this: a change
CHANGE_TURN_CELLS = 2  # a list that changed this many cells gives every receiver a turn at once
_CHANGE_SMOOTHING = 0.3  # weight of a list's cell level in the sender's running level
LACKING, CHANGED, REST, OWN = 0, 1, 2, 3
CLASSES = ("lacking", "changed", "rest", "own")
_LUM_CODES_PER_STOP = 32.0  # protocol.dense.LOG_STEPS_PER_STOP


@dataclass(eq=False)
class WindowList:
    """A sender's list as the relay keeps it for selection (``window_list``)."""

    msg: SampleList
    frames: tuple
    nbytes: int
    arrived_s: float
    expires_s: float
    block: DenseBlock  # the samples as integers, in the order they go out
    cells: np.ndarray  # (N,) int32 coarse cell of each sample
    run_of: np.ndarray | None  # (N,) int32 run of each sample (block order), None without runs
    runs: tuple[np.ndarray, np.ndarray, np.ndarray] | None  # (counts, sr, weight) of the runs
    first: np.ndarray  # (N,) bool: samples that stand for themselves (weight 1 beside heavier ones)
    raw8: np.ndarray | None  # (N, 8) uint8 oct16_rgb9e5 samples in block order (an oct16 list), else None
    rank: np.ndarray | None = None  # (N,) the samples' random order within their class (None: drawn per turn)
    sent_to: set = field(default_factory=set)
    _dense_bps: float | None = None
    _overhead_bytes: int | None = None

    @property
    def count(self) -> int:
        return self.block.count

    def dense_bytes_per_sample(self) -> float:
        """Bytes a sample of this list takes in a dense block (its own, or once packed)."""
        if self._dense_bps is None:
            size = len(self.msg.block) if self.msg.encoding == DENSE_ENCODING else len(pack_dense(self.block))
            self._dense_bps = size / max(self.count, 1)
        return self._dense_bps


def window_list(
    msg: SampleList, frames, nbytes: int, now_s: float, rng: np.random.Generator | None = None
) -> WindowList:
    """A received list (already validated) as a WindowList: parsed into integers (an oct16 list is
    quantised as the dense encoding would, its own 8-byte samples kept for receivers that only take
    those), cells and runs per sample, and (``rng`` given) the samples' random order."""
    n = msg.count
    raw8 = None
    if msg.encoding == DENSE_ENCODING:
        block = parse_dense(msg.block, n)
    else:
        d, rad = decode_samples(msg.block, n)
        block, _ = quantise_dense(d, rad, order=DEFAULT_ORDER, sort=False)  # in the list's own order
        raw8 = np.frombuffer(msg.block, np.uint8).reshape(n, 8)
    shift = 2 * (block.order - CELL_ORDER)
    if shift >= 0:
        cells = (block.pixel >> shift).astype(np.int32)
    else:
        cells = directions_to_pixels(block.samples(np.float64)[0], CELL_ORDER).astype(np.int32)
    run_of = runs = None
    first = np.zeros(n, bool)
    if len(msg.solid_angle_runs):
        counts, sr, w = decode_solid_angle_runs(msg.solid_angle_runs, n)
        runs = (counts, sr, w)
        run_of = np.repeat(np.arange(len(counts), dtype=np.int32), counts)
        if w.size and w.max() > w.min():
            first = np.repeat(w <= w.min(), counts)
    rank = None if rng is None else rng.permutation(n).astype(np.int32)
    return WindowList(
        msg,
        tuple(frames),
        nbytes,
        now_s,
        now_s + msg.max_age_ms / 1000.0,
        block,
        cells,
        run_of,
        runs,
        first,
        raw8,
        rank,
    )


def _cell_levels(wl: WindowList) -> tuple[np.ndarray, np.ndarray]:
    """(cells (K,), mean intensity code (K,)) of the cells the list's samples fall in (black left out)."""
    lit = wl.block.lum > 0
    cells = wl.cells[lit]
    if not cells.size:
        return np.zeros(0, np.int64), np.zeros(0)
    n = np.bincount(cells, minlength=CELLS)
    s = np.bincount(cells, weights=wl.block.lum[lit].astype(np.float64), minlength=CELLS)
    have = np.flatnonzero(n)
    return have, s[have] / n[have]


class SenderCells:
    """Per cell, a sender's running level (intensity code, NaN: never seen) and when it last changed."""

    __slots__ = ("level", "changed_at")

    def __init__(self) -> None:
        self.level = np.full(CELLS, np.nan, np.float32)
        self.changed_at = np.full(CELLS, -np.inf, np.float64)

    def update(self, wl: WindowList, now_s: float) -> int:
        """Take in the sender's new list; returns how many of its cells changed."""
        cells, level = _cell_levels(wl)
        old = self.level[cells].astype(np.float64)
        moved = np.abs(level - old) > CHANGE_STOPS * _LUM_CODES_PER_STOP  # NaN (new cell): not a change
        self.changed_at[cells[moved]] = now_s
        blend = np.where(np.isnan(old) | moved, level, (1.0 - _CHANGE_SMOOTHING) * old + _CHANGE_SMOOTHING * level)
        self.level[cells] = blend
        return int(moved.sum())


class ReceiverCells:
    """Per cell, what a receiver holds: its own view until, our samples until, and when it last got one."""

    __slots__ = ("own_until", "got_until", "got_at")

    def __init__(self) -> None:
        self.own_until = np.full(CELLS, -np.inf, np.float64)
        self.got_until = np.full(CELLS, -np.inf, np.float64)
        self.got_at = np.full(CELLS, -np.inf, np.float64)

    def saw_own(self, wl: WindowList, now_s: float) -> None:
        """Its own list arrived: the cells it covers are in its view until the list's max age."""
        cells = wl.cells  # (repeats are fine: every one gets the same value)
        self.own_until[cells] = np.maximum(self.own_until[cells], wl.expires_s)

    def got(self, cells: np.ndarray, now_s: float, until_s: float) -> None:
        """We sent it samples in ``cells`` (they count until ``until_s``)."""
        self.got_until[cells] = np.maximum(self.got_until[cells], until_s)  # (repeats get the same value)
        self.got_at[cells] = now_s


def classify(wl: WindowList, sender: SenderCells, receiver: ReceiverCells, now_s: float) -> np.ndarray:
    """(N,) int8 class of each sample of ``wl`` (LACKING, CHANGED, REST, OWN) for this receiver at
    ``now_s``. A change counts for the lists that came with it or after (older ones show what was)."""
    cells = wl.cells
    own = receiver.own_until[cells] > now_s
    lacking = ~own & (receiver.got_until[cells] <= now_s)
    changed_at = sender.changed_at[cells]
    # A change goes before the rest in the receiver's own view too: its own samples there are as new
    # as its camera's last frame, its store still holds what we sent before the change.
    changed = ~lacking & (changed_at > receiver.got_at[cells]) & (changed_at <= wl.arrived_s)
    out = np.full(cells.shape, REST, np.int8)
    out[own] = OWN
    out[changed] = CHANGED  # (in its own view as well)
    out[lacking] = LACKING
    return out


def _ordered(
    pool: np.ndarray, first: np.ndarray, rng: np.random.Generator, rank: np.ndarray | None = None
) -> np.ndarray:
    """The indices ``pool`` with those marked ``first`` first, each part in random order: by
    ``rank`` (N,) where given, else drawn from ``rng``."""
    if rank is not None:
        return pool[np.lexsort((rank[pool], ~first[pool]))]
    head = pool[first[pool]]
    tail = pool[~first[pool]]
    return np.concatenate([rng.permutation(head), rng.permutation(tail)])


def choose(
    classes: list[np.ndarray],
    firsts: list[np.ndarray],
    bytes_per_sample: list[float],
    overhead_bytes: list[float],
    budget_bytes: float,
    rng: np.random.Generator,
    min_samples: int = MIN_SAMPLES_PER_LIST,
    ranks: list[np.ndarray | None] | None = None,
) -> list[np.ndarray]:
    """Which samples of each candidate list to send (sorted indices; empty: not this turn).

    classes[j] (N_j,): each sample's class for the receiver; firsts[j] (N_j,) bool: samples that go
    first within their class; bytes_per_sample[j] and overhead_bytes[j] (the framing of list j):
    its cost. The classes are taken in order; a class that does not fit whole is shared between
    the lists in proportion to what they hold of it, largest first, as long as each share is worth
    ``min_samples`` (a list that opens pays its framing), each list's share in its order (``ranks[j]``
    (N_j,) where given, else random from ``rng``). Budget ``inf``: everything."""
    k = len(classes)
    picked: list[list[np.ndarray]] = [[] for _ in range(k)]
    taken = np.zeros(k, np.int64)
    left = float(budget_bytes)
    for c in range(len(CLASSES)):
        pools = [np.flatnonzero(cl == c) for cl in classes]
        sizes = np.array([p.size for p in pools], np.int64)
        if not sizes.any():
            continue
        cost = sizes * np.asarray(bytes_per_sample) + np.where((taken == 0) & (sizes > 0), overhead_bytes, 0.0)
        if cost.sum() <= left:
            for j in np.flatnonzero(sizes):
                picked[j].append(pools[j])
            taken += sizes
            left -= float(cost.sum())
            continue
        # Share what is left: open lists (largest pools first) while each share stays worth it.
        share_set: list[int] = []
        fraction = 0.0
        for j in sorted(np.flatnonzero(sizes), key=lambda j: -sizes[j]):
            trial = share_set + [j]
            opening = sum(overhead_bytes[i] for i in trial if taken[i] == 0)
            value = sum(sizes[i] * bytes_per_sample[i] for i in trial)
            f = min(1.0, max(0.0, (left - opening) / value)) if value > 0 else 0.0
            if any(taken[i] == 0 and f * sizes[i] < min_samples for i in trial):
                break
            share_set, fraction = trial, f
        for j in share_set:
            n = int(math.floor(fraction * sizes[j]))
            if n:
                picked[j].append(_ordered(pools[j], firsts[j], rng, None if ranks is None else ranks[j])[:n])
                taken[j] += n
        break
    out = []
    for j in range(k):
        idx = np.sort(np.concatenate(picked[j])) if picked[j] else np.zeros(0, np.int64)
        out.append(idx if idx.size >= min(min_samples, classes[j].size) else np.zeros(0, np.int64))
    return out


def _drop_old(sends, now_s: float, window_s: float) -> None:
    # Closed windows: a send at now - window still counts (and a clock summed in steps may land
    # a hair past it).
    while sends and sends[0][0] < now_s - window_s - _WINDOW_SLACK_S:
        sends.popleft()


def window_room_bytes(sends, now_s: float, rate_bytes_per_s: float, window_s: float = CAP_WINDOW_S) -> float:
    """Bytes a downlink may still send at ``now_s`` so that no window of ``window_s`` (closed at both
    ends) holds more than ``rate_bytes_per_s * window_s``: ``sends`` (a deque of (time s, bytes), oldest first, the
    downlink's sends; those out of the window are dropped from it). Any longer window is a run of
    such windows, so a mean over k windows stays within the rate too; the token bucket alone lets
    its burst through on top."""
    _drop_old(sends, now_s, window_s)
    return rate_bytes_per_s * window_s - sum(n for _, n in sends)


def window_wait_s(sends, nbytes: float, now_s: float, rate_bytes_per_s: float, window_s: float = CAP_WINDOW_S) -> float:
    """Seconds from ``now_s`` until ``window_room_bytes`` reaches ``nbytes`` (0: now)."""
    missing = nbytes - window_room_bytes(sends, now_s, rate_bytes_per_s, window_s)
    if missing <= 0:
        return 0.0
    for t, n in sends:  # oldest first: each leaves the window just after t + window_s
        missing -= n
        if missing <= 0:
            return t + window_s - now_s + 2 * _WINDOW_SLACK_S  # (just past the slack)
    return window_s  # more than a window holds: once every send has left it


def best_encoding(decodes) -> str:
    """The densest block encoding a receiver takes (its Hello's ``decodes``)."""
    return DENSE_ENCODING if DENSE_ENCODING in decodes else SAMPLE_ENCODING


def list_overhead_bytes(wl: WindowList) -> int:
    """Framing bytes of a forwarded part of ``wl`` (its ids, runs and gain report; no samples),
    worked out once per list."""
    if wl._overhead_bytes is None:
        m = wl.msg
        wl._overhead_bytes = list_wire_bytes(
            0,
            node_id=m.node_id,
            target_id=m.target_id,
            solid_angle_runs=0 if wl.runs is None else len(wl.runs[0]),
            gain_peers=m.gain_peers,
            encoding=DENSE_ENCODING,
            block_bytes=16,
        )
    return wl._overhead_bytes


def forwarded_frames(wl: WindowList, idx: np.ndarray, encoding: str):
    """The frames of ``wl`` with only the samples ``idx`` (sorted), in ``encoding``: the list as
    received when that is all of it in its own encoding, else a new SampleList with the same
    header, the runs and the clipped tail recounted (``idx`` sorted keeps that tail last) and the
    gain report as it was."""
    m = wl.msg
    if idx.size == wl.count and encoding == m.encoding:
        return wl.frames
    if encoding == DENSE_ENCODING:
        block = pack_dense(wl.block.take(idx))
    elif wl.raw8 is not None:
        block = wl.raw8[idx].tobytes()
    else:
        d, rad = wl.block.take(idx).samples(np.float64)
        block = encode_samples(d, rad)
    runs = b""
    if wl.runs is not None and idx.size:
        counts = np.bincount(wl.run_of[idx], minlength=len(wl.runs[0]))
        keep = counts > 0
        runs = encode_solid_angle_runs(counts[keep], wl.runs[1][keep], wl.runs[2][keep])
    # (unchecked: the received list was checked, and checking the part would parse its block again)
    sub = SampleList.unchecked(
        node_id=m.node_id,
        target_id=m.target_id,
        sequence=m.sequence,
        capture_time_ms=m.capture_time_ms,
        max_age_ms=m.max_age_ms,
        viewpoint=m.viewpoint,
        view_direction=m.view_direction,
        encoding=encoding,
        count=int(idx.size),
        block=block,
        solid_angle_runs=runs,
        gain_peers=m.gain_peers,
        gain_report=m.gain_report,
        clipped_count=int(np.count_nonzero(idx >= m.count - m.clipped_count)) if m.clipped_count else 0,
    )
    return tuple(encode_message(sub))
