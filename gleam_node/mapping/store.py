"""The sample store: own and peers' sample lists, and which of them compose the next cube map.

Pure and deterministic: no clocks, ``now_s`` is passed in. Lists are keyed by (node_id, sequence);
each has a capture time (s, on one clock the caller chose), a viewpoint (camera centre in the
target frame, m) and its samples, ordered most reliable first (the sampler orders them
centre-outward), so a list cut short keeps its best samples, with the solid angle each stands
for where the sender knows it (lists on the wire come grouped by solid angle, see
gleam_node.sample_lists).

Selection policy (``select``): only lists no older than ``max_age_ms``; the sample budget is shared
fairly between nodes (viewpoints) by water-filling: every node gets an equal share, and shares a
node cannot use (it has fewer fresh samples) go to the others. Within a node, lists are taken
newest first; the last one taken may be cut short. ``exclude_lists`` leaves lists out (the node's
newest own list when its own map uses that whole frame instead, ``with_own_frame``).

``newest_grace`` (gleam's composition; the thesis's tables leave it off): a node's newest list stays
fresh for one more of that node's list intervals (its last gap between captures, at most
``GRACE_MAX_AGES`` max ages). A peer whose updates come slower than the max age (a loaded device:
0.5-1.5 s against coverage-4's 500 ms) would otherwise be in a receiver's map only now and then,
and a node that cannot see its marker would flicker between its peers' light and none.

``supersede_changes`` (gleam's composition, but for resolution priority, which keeps every sample
younger than its max age): where a node's newer list shows that the light
changed (a cell of the sphere, HEALPix order ``CHANGE_CELL_ORDER``, ~7.3 deg: a list of 800
samples has about one in each, whose mean level moved by more than ``CHANGE_STOPS`` against an
older list of the same node), the older lists' samples within ``CHANGE_REACH_DEG`` of that cell's
centre are left out (the cell and a ring of its neighbours: a list has a sample in only some of the
cells a change covers, and one stale sample left in a light's area is what the composition
spreads over it): a lamp switching off vanishes from every map with the first
list that shows it off, not one max age (and grace) later, while unchanged light keeps averaging
over the lists. Only the same node's lists are compared (their gains and exposure agree); clipped
samples (lower bounds) and black ones say nothing of a level.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)

GRACE_MAX_AGES = 4.0  # a newest list's grace is at most this many max ages
CHANGE_CELL_ORDER = 3  # HEALPix order of the cells a change is detected in (768 cells, ~7.3 deg)
CHANGE_STOPS = 1.0  # a cell's mean level moved by more than this (log2 luminance): the light changed
CHANGE_REACH_DEG = 10.0  # older samples this near a changed cell's centre are left out
_LUMA = np.array([0.2126, 0.7152, 0.0722], np.float32)


class SampleStoreError(ValueError):
    """Bad arguments to the sample store (the message says which and why)."""


_CHANGE_CELLS = 12 * 4**CHANGE_CELL_ORDER


def _superseded(entries: list[StoredList]) -> list[np.ndarray | None]:
    """For one node's lists, newest first: per list, which samples stay (bool (N,), None: all) when
    the older lists' samples in the cells where a newer list's level differs by more than
    ``CHANGE_STOPS`` are left out (module docstring: ``supersede_changes``). A cell's level is the
    newest list's that has one there."""
    from protocol.healpix import pixels_to_directions

    level = np.full(_CHANGE_CELLS, np.nan)
    keep: list[np.ndarray | None] = []
    reach = np.cos(np.radians(CHANGE_REACH_DEG))
    for entry in entries:
        cells, have, mean = entry.cell_levels()
        newer = level[have]
        changed = np.abs(mean - newer) > CHANGE_STOPS  # NaN (no newer level there): not a change
        if changed.any():
            centres = pixels_to_directions(have[changed], CHANGE_CELL_ORDER).astype(np.float32)
            keep.append((entry.directions @ centres.T).max(axis=1) < reach)
        else:
            keep.append(None)
        fresh = np.isnan(newer)
        level[have[fresh]] = mean[fresh]
    return keep


@dataclass(frozen=True)
class StoredList:
    node_id: str
    sequence: int
    capture_time_s: float
    viewpoint: np.ndarray  # (3,) float64, m, target frame
    directions: np.ndarray  # (N, 3) float32
    radiance: np.ndarray  # (N, 3) float32
    solid_angle_sr: np.ndarray | None = None  # (N,) float32 each sample's solid angle; None: unknown
    weight: np.ndarray | None = None  # (N,) float32 times its solid angle each counts in a texel mean; None: 1
    clipped_count: int = 0  # the last clipped_count samples are clipped (lower bounds)

    @property
    def count(self) -> int:
        return int(self.directions.shape[0])

    def cell_levels(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(cell of each sample (N,) int64, cells with a level (K,) int64, their mean log2
        luminance (K,) float64): the list's light per cell (``supersede_changes``), made once."""
        got = self.__dict__.get("_cell_levels")
        if got is None:
            from protocol.healpix import directions_to_pixels

            cells = directions_to_pixels(self.directions.astype(np.float64), CHANGE_CELL_ORDER).astype(np.int64)
            lum = self.radiance @ _LUMA
            level_ok = lum > 0
            level_ok[self.count - self.clipped_count :] = False
            n = np.bincount(cells[level_ok], minlength=_CHANGE_CELLS)
            total = np.bincount(cells[level_ok], weights=np.log2(lum[level_ok]), minlength=_CHANGE_CELLS)
            have = np.flatnonzero(n)
            got = (cells, have, total[have] / n[have])
            object.__setattr__(self, "_cell_levels", got)  # (a cache: the list itself never changes)
        return got


@dataclass(frozen=True)
class Selection:
    """Samples chosen for one composition.

    directions (N, 3) float32, radiance (N, 3) float32; node_ids: contributing nodes (sorted);
    clipped (N,) bool or None: samples that are lower bounds (a list's last ``clipped_count``);
    oldest_age_s / newest_age_s: ages of the oldest and newest contributing list (None if empty);
    list_count: lists contributing at least one sample; per_node_samples: node -> samples taken.
    """

    directions: np.ndarray
    radiance: np.ndarray
    node_ids: tuple[str, ...]
    oldest_age_s: float | None
    newest_age_s: float | None
    list_count: int
    per_node_samples: dict[str, int]
    solid_angle_sr: np.ndarray | None = None  # (N,) float32, NaN where unknown; None: all unknown
    weight: np.ndarray | None = None  # (N,) float32, what each sample stands for (StoredList.weight); None: all 1
    clipped: np.ndarray | None = None  # (N,) bool: lower bounds (saturated pixels); None: none clipped

    @property
    def sample_count(self) -> int:
        return int(self.directions.shape[0])


def _fair_shares(available: dict[str, int], budget: int) -> dict[str, int]:
    """Water-filling split of ``budget`` between nodes, none getting more than it has."""
    shares = {node: 0 for node in available}
    remaining = dict(available)
    left = budget
    while left > 0 and remaining:
        share = max(left // len(remaining), 1)
        for node in sorted(remaining):
            take = min(share, remaining[node], left)
            shares[node] += take
            remaining[node] -= take
            left -= take
            if left == 0:
                break
        remaining = {n: c for n, c in remaining.items() if c > 0}
    return shares


class SampleStore:
    """Sample lists keyed by (node_id, sequence), bounded in total samples (oldest lists evicted)."""

    def __init__(self, max_total_samples: int = 200_000) -> None:
        if isinstance(max_total_samples, bool) or not isinstance(max_total_samples, int) or max_total_samples < 1:
            raise SampleStoreError(f"SampleStore: max_total_samples must be a positive int, got {max_total_samples!r}")
        self.max_total_samples = max_total_samples
        self._lists: dict[tuple[str, int], StoredList] = {}
        self._total = 0
        self.evicted_lists = 0
        self._newest_capture_s: dict[str, float] = {}  # per node: its newest list's capture time
        self._interval_s: dict[str, float] = {}  # per node: the last gap between its newest captures

    def __len__(self) -> int:
        return len(self._lists)

    @property
    def total_samples(self) -> int:
        return self._total

    def nodes(self) -> frozenset[str]:
        return frozenset(node for node, _ in self._lists)

    def lists(self) -> list[StoredList]:
        """All stored lists, newest first."""
        return sorted(self._lists.values(), key=lambda s: (-s.capture_time_s, s.node_id, -s.sequence))

    def add(
        self,
        node_id: str,
        sequence: int,
        capture_time_s: float,
        viewpoint,
        directions: np.ndarray,
        radiance: np.ndarray,
        solid_angle_sr: np.ndarray | None = None,
        weight: np.ndarray | None = None,
        clipped_count: int = 0,
    ) -> None:
        """Store a list (replacing one with the same key), then evict oldest lists over the bound.

        directions (N, 3), radiance (N, 3), solid_angle_sr (N,) or None (unknown), weight (N,) or
        None (1), the last ``clipped_count`` of them clipped (lower bounds); a list longer than
        max_total_samples keeps its first max_total_samples samples.
        """
        d = np.asarray(directions, dtype=np.float32)
        rad = np.asarray(radiance, dtype=np.float32)
        if d.ndim != 2 or d.shape[1] != 3 or rad.shape != d.shape:
            raise SampleStoreError(
                f"SampleStore.add({node_id!r}, {sequence}): directions {d.shape} and radiance {rad.shape} must both be (N, 3)"
            )
        vp = np.asarray(viewpoint, dtype=np.float64).reshape(-1)
        if vp.shape != (3,):
            raise SampleStoreError(f"SampleStore.add({node_id!r}, {sequence}): viewpoint must have 3 values")
        if not np.isfinite(capture_time_s):
            raise SampleStoreError(f"SampleStore.add({node_id!r}, {sequence}): capture_time_s must be finite")
        per_sample = []
        for name, a in (("solid_angle_sr", solid_angle_sr), ("weight", weight)):
            a = None if a is None else np.asarray(a, dtype=np.float32).reshape(-1)
            if a is not None and a.shape != (d.shape[0],):
                raise SampleStoreError(
                    f"SampleStore.add({node_id!r}, {sequence}): {name} {a.shape} must be ({d.shape[0]},)"
                )
            per_sample.append(a)
        solid, weight = per_sample
        if d.shape[0] > self.max_total_samples:
            keep = slice(0, self.max_total_samples)
            d, rad = d[keep], rad[keep]
            solid, weight = (None if a is None else a[keep] for a in (solid, weight))
        key = (str(node_id), int(sequence))
        old = self._lists.pop(key, None)
        if old is not None:
            self._total -= old.count
        entry = StoredList(
            key[0],
            key[1],
            float(capture_time_s),
            vp,
            d,
            rad,
            solid,
            weight,
            min(max(int(clipped_count), 0), d.shape[0]),
        )
        self._lists[key] = entry
        self._total += entry.count
        newest = self._newest_capture_s.get(key[0])
        if newest is None or entry.capture_time_s > newest:
            if newest is not None:
                self._interval_s[key[0]] = entry.capture_time_s - newest
            self._newest_capture_s[key[0]] = entry.capture_time_s
        self._evict()

    def fresh_limit_s(self, node_id: str, capture_time_s: float, max_age_ms: float, newest_grace: bool) -> float:
        """The age up to which ``node_id``'s list captured at ``capture_time_s`` is fresh (module
        docstring: ``newest_grace``)."""
        limit_s = max_age_ms / 1000.0
        if newest_grace and capture_time_s >= self._newest_capture_s.get(node_id, math.inf):
            limit_s += min(self._interval_s.get(node_id, 0.0), GRACE_MAX_AGES * limit_s)
        return limit_s

    def _evict(self) -> None:
        if self._total <= self.max_total_samples:
            return
        for entry in sorted(self._lists.values(), key=lambda s: (s.capture_time_s, s.node_id, s.sequence)):
            if self._total <= self.max_total_samples:
                break
            del self._lists[(entry.node_id, entry.sequence)]
            self._total -= entry.count
            self.evicted_lists += 1

    def remove_node(self, node_id: str) -> int:
        """Drop every list of a node (e.g. a peer that left); returns the number of lists dropped."""
        keys = [k for k in self._lists if k[0] == node_id]
        for k in keys:
            self._total -= self._lists.pop(k).count
        self._newest_capture_s.pop(node_id, None)
        self._interval_s.pop(node_id, None)
        return len(keys)

    def lists_seen_from(self, node_id: str, viewpoint, centre_m, within_deg: float) -> set[tuple[str, int]]:
        """Keys of ``node_id``'s lists whose viewpoint, seen from ``centre_m`` (the object), is within
        ``within_deg`` of ``viewpoint``'s direction (a mirror's reflections depend on that alone)."""
        centre = np.asarray(centre_m, np.float64).reshape(3)
        ref = np.asarray(viewpoint, np.float64).reshape(3) - centre
        ref /= max(float(np.linalg.norm(ref)), 1e-12)
        cos_limit = np.cos(np.radians(within_deg))
        out = set()
        for key, entry in self._lists.items():
            if key[0] == node_id:
                v = entry.viewpoint - centre
                if float(v @ ref) >= cos_limit * float(np.linalg.norm(v)):
                    out.add(key)
        return out

    def purge(self, now_s: float, max_age_ms: float, newest_grace: bool = False) -> int:
        """Drop lists older than max_age_ms at now_s (see ``newest_grace``); returns how many were dropped."""
        keys = [
            k
            for k, s in self._lists.items()
            if now_s - s.capture_time_s > self.fresh_limit_s(s.node_id, s.capture_time_s, max_age_ms, newest_grace)
        ]
        for k in keys:
            self._total -= self._lists.pop(k).count
        return len(keys)

    def select(
        self,
        now_s: float,
        max_samples: int,
        max_age_ms: float,
        exclude_lists: frozenset[tuple[str, int]] | set[tuple[str, int]] = frozenset(),
        newest_grace: bool = False,
        supersede_changes: bool = False,
    ) -> Selection:
        """Samples for the next composition: fresh lists only, newest first, fair between nodes
        (module docstring: ``newest_grace``, ``supersede_changes``)."""
        if max_samples < 0:
            raise SampleStoreError(f"SampleStore.select: max_samples must be >= 0, got {max_samples}")
        by_node: dict[str, list[StoredList]] = {}
        for entry in self.lists():  # newest first
            limit_s = self.fresh_limit_s(entry.node_id, entry.capture_time_s, max_age_ms, newest_grace)
            if (
                now_s - entry.capture_time_s <= limit_s
                and entry.count > 0
                and (entry.node_id, entry.sequence) not in exclude_lists
            ):
                by_node.setdefault(entry.node_id, []).append(entry)
        # Per list, the indices of its samples that may be taken (None: all, in order).
        kept: dict[str, list[np.ndarray | None]] = {}
        for node, entries in by_node.items():
            masks = _superseded(entries) if supersede_changes and len(entries) > 1 else [None] * len(entries)
            kept[node] = [None if m is None else np.flatnonzero(m) for m in masks]
        available = {
            node: sum(e.count if k is None else k.size for e, k in zip(entries, kept[node]))
            for node, entries in by_node.items()
        }
        shares = _fair_shares(available, int(max_samples))
        dirs, rads, solids, weights, ages, clipped = [], [], [], [], [], []
        per_node: dict[str, int] = {}
        for node in sorted(by_node):
            left = shares[node]
            for entry, idx in zip(by_node[node], kept[node]):
                if left <= 0:
                    break
                n = entry.count if idx is None else idx.size
                take = min(left, n)
                if take == 0:
                    continue
                part = slice(0, take) if idx is None else idx[:take]
                dirs.append(entry.directions[part])
                rads.append(entry.radiance[part])
                solids.append(None if entry.solid_angle_sr is None else entry.solid_angle_sr[part])
                weights.append(None if entry.weight is None else entry.weight[part])
                first_clipped = entry.count - entry.clipped_count
                clipped.append(
                    (take, first_clipped)
                    if idx is None
                    else (take, take - int(np.count_nonzero(idx[:take] >= first_clipped)))
                )  # (the kept indices are sorted: the clipped tail stays last)
                ages.append(max(now_s - entry.capture_time_s, 0.0))
                per_node[node] = per_node.get(node, 0) + take
                left -= take
        if not dirs:
            empty = np.zeros((0, 3), np.float32)
            return Selection(empty, empty.copy(), (), None, None, 0, {})
        solid = _join(dirs, solids, np.nan)  # None: all unknown; else NaN where unknown (compose_cubemap's)
        weight = _join(dirs, weights, 1.0)
        mask = None
        if any(first < take for take, first in clipped):
            mask = np.concatenate([np.arange(take) >= first for take, first in clipped])
        return Selection(
            np.concatenate(dirs),
            np.concatenate(rads),
            tuple(sorted(per_node)),
            float(max(ages)),
            float(min(ages)),
            len(ages),
            per_node,
            solid,
            weight,
            mask,
        )


def _join(dirs: list[np.ndarray], parts: list[np.ndarray | None], fill: float) -> np.ndarray | None:
    """The per-sample arrays ``parts`` of the lists ``dirs`` concatenated, ``fill`` for a list
    without one; None when no list has one."""
    if all(x is None for x in parts):
        return None
    return np.concatenate([np.full(len(d), fill, np.float32) if x is None else x for d, x in zip(dirs, parts)])


def with_own_frame(
    selection: Selection,
    node_id: str,
    directions: np.ndarray,
    radiance: np.ndarray,
    age_s: float,
    solid_angle_sr: np.ndarray | None = None,
    clipped: np.ndarray | None = None,
) -> Selection:
    """``selection`` plus one node's whole-frame samples, kept in the sorted-node layout of select()
    (each node's samples one contiguous block, nodes in sorted order; the frame goes first in its
    node's block, before that node's older lists)."""
    d = np.asarray(directions, dtype=np.float32)
    rad = np.asarray(radiance, dtype=np.float32)
    if d.ndim != 2 or d.shape[1] != 3 or rad.shape != d.shape:
        raise SampleStoreError(
            f"with_own_frame({node_id!r}): directions {d.shape} and radiance {rad.shape} must be (N, 3)"
        )
    n = d.shape[0]
    before = sum(c for node, c in selection.per_node_samples.items() if node < node_id)
    solid_own = np.full(n, np.nan, np.float32) if solid_angle_sr is None else np.asarray(solid_angle_sr, np.float32)
    solid_sel = (
        np.full(selection.sample_count, np.nan, np.float32)
        if selection.solid_angle_sr is None
        else selection.solid_angle_sr
    )
    weight = (
        None
        if selection.weight is None
        else np.concatenate([selection.weight[:before], np.ones(n, np.float32), selection.weight[before:]])
    )
    per_node = dict(selection.per_node_samples)
    per_node[node_id] = per_node.get(node_id, 0) + n
    ages = [a for a in (selection.oldest_age_s, selection.newest_age_s) if a is not None] + [max(float(age_s), 0.0)]
    mask = None
    if clipped is not None or selection.clipped is not None:
        own = np.zeros(n, bool) if clipped is None else np.asarray(clipped, bool).reshape(n)
        sel = np.zeros(selection.sample_count, bool) if selection.clipped is None else selection.clipped
        mask = np.concatenate([sel[:before], own, sel[before:]])
    return Selection(
        np.concatenate([selection.directions[:before], d, selection.directions[before:]]),
        np.concatenate([selection.radiance[:before], rad, selection.radiance[before:]]),
        tuple(sorted(per_node)),
        float(max(ages)),
        float(min(ages)),
        selection.list_count + 1,
        {k: per_node[k] for k in sorted(per_node)},
        np.concatenate([solid_sel[:before], solid_own, solid_sel[before:]]),
        weight,
        mask,
    )
