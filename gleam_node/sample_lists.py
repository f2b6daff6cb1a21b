"""A node's sample lists on the wire: what goes into a SampleList, and what a received one gives.

Sending (``list_message``): the samples chosen for the list (``sampling.frame.select_list``) and
thinned to the scheduler's budget travel grouped into runs of equal weight (what each stands for)
and similar solid angle — at most ``MAX_RUNS`` runs of samples whose solid angles are within
``RUN_RATIO`` of each other where the range allows (equal steps in log solid angle), each run's
value the mean of its samples', so the list's total solid angle is kept — in the order they were
chosen within a run; the list carries the node's newest gain report too (gleam_node.mapping.gains).
Per-sample error of a run's value: within the run's ratio (a ball's samples fall in one or two runs
per weight; a figurine's span ~50x).

Receiving (``read_list``): the block's directions and radiance, every sample's solid angle and
weight from the runs (None when the sender sent none: an older node) and the gain report.

Encodings (protocol.samples): ``oct16_rgb9e5`` (8 bytes a sample, every host and node takes it)
or ``hpx_lc_rice`` (3-4.5 bytes: HEALPix directions at ``healpix_order_for`` the sender's face size,
log intensity and chromaticity, Rice-coded; its samples travel sorted by direction within each run,
so the runs and a kept tail still name the same samples). A node sends the densest encoding its
host takes (``choose_encoding``: the host's Welcome lists them).

``list_wire_bytes_bound``: the most bytes a list of N samples from this node can take (16 runs
and a report on every peer), for the bandwidth scheduler; the dense block's size is estimated
from the node's recent lists (``BlockSizeEstimate``; a list that comes out over its budget is cut
and encoded again, ``fit_list``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

MAX_RUNS = 16
RUN_RATIO = 2.0**0.25  # the widest solid-angle ratio within one run, where MAX_RUNS allow


def group_by_solid_angle(
    solid_angle_sr: np.ndarray,
    weight: np.ndarray | None = None,
    *,
    max_runs: int = MAX_RUNS,
    ratio: float = RUN_RATIO,
    keep_last: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(order (N,) intp, counts (K,) int64, solid angles (K,) float64, weights (K,) float64): the
    samples reordered (stable) into runs of equal weight (default 1) and similar solid angle, and
    each run's mean solid angle. Solid angles that are not finite and > 0 take the median of the
    others (none valid: one run of NaN, which the caller must not send). ``keep_last``: the last
    samples form their own runs and stay last (a list's tail that must stay a tail)."""
    s = np.asarray(solid_angle_sr, dtype=np.float64).reshape(-1)
    n = s.size
    w = np.ones(n) if weight is None else np.asarray(weight, dtype=np.float64).reshape(-1)
    if keep_last:
        head = group_by_solid_angle(s[: n - keep_last], w[: n - keep_last], max_runs=max(1, max_runs // 2), ratio=ratio)
        tail = group_by_solid_angle(
            s[n - keep_last :], w[n - keep_last :], max_runs=max(1, max_runs - max_runs // 2), ratio=ratio
        )
        return (
            np.concatenate([head[0], tail[0] + (n - keep_last)]),
            *(np.concatenate([a, b]) for a, b in zip(head[1:], tail[1:])),
        )
    if n == 0:
        return np.zeros(0, np.intp), np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
    ok = np.isfinite(s) & (s > 0)
    if not ok.any():
        return np.arange(n), np.array([n]), np.array([np.nan]), np.array([1.0])
    s = np.where(ok, s, np.median(s[ok]))
    classes, cls = np.unique(w, return_inverse=True)
    per_class = max(1, max_runs // len(classes))
    log_s = np.log(s)
    run = np.empty(n, np.int64)
    for c in range(len(classes)):
        m = cls == c
        lo, hi = float(log_s[m].min()), float(log_s[m].max())
        k = min(per_class, max(1, math.ceil((hi - lo) / math.log(ratio))))
        width = (hi - lo) / k if hi > lo else 1.0
        run[m] = c * per_class + np.minimum(((log_s[m] - lo) / width).astype(np.int64), k - 1)
    order = np.argsort(run, kind="stable")
    total = per_class * len(classes)
    counts = np.bincount(run, minlength=total)
    sums = np.bincount(run, weights=s, minlength=total)
    used = counts > 0
    return (order, counts[used].astype(np.int64), sums[used] / counts[used], np.repeat(classes, per_class)[used])


def healpix_order_for(face_size: int) -> int:
    """The HEALPix order a dense list is sent at: pixels at least 8x finer (in side) than the texels
    of a ``face_size`` map, and never coarser than order 9 (0.11 deg; a peer may map finer)."""
    return int(min(max(9, math.ceil(math.log2(max(1, face_size))) + 3), 13))


def choose_encoding(host_decodes, wanted: str = "auto") -> str:
    """The encoding of our lists: ``wanted`` if the host takes it, else (and for "auto") the densest
    the host takes (its Welcome's ``decodes``); oct16_rgb9e5, which every host takes, otherwise."""
    from protocol import SAMPLE_ENCODING, SAMPLE_ENCODINGS

    takes = set(host_decodes or ())
    if wanted != "auto":
        return wanted if wanted in takes else SAMPLE_ENCODING
    return next((e for e in SAMPLE_ENCODINGS if e in takes), SAMPLE_ENCODING)


def _segments(counts: np.ndarray | None, n: int, keep_last: int):
    """The spans a dense block keeps together (sorted within each): the runs, else the tail."""
    if counts is not None:
        return counts
    if 0 < keep_last < n:
        return [n - keep_last, keep_last]
    return None


def list_message(
    samples,
    idx: np.ndarray,
    *,
    node_id: str,
    target_id: str,
    sequence: int,
    max_age_ms: int,
    report=None,
    even: bool = True,
    keep_last: int = 0,
    encoding: str | None = None,
    healpix_order: int = 10,
):
    """The SampleList of ``samples`` (a list from sampling.frame.select_list) at indices ``idx``
    (the scheduler's cut, in the order chosen), grouped by solid angle when the samples know
    theirs, with ``report`` (mapping.gains.GainReport) when given. ``even``: the cut thins the list
    evenly (a spread list's prefix, a stride), so the samples it keeps but for the bright ones stand
    for the ones it drops too (their weights grow: ``sampling.frame.spread_weights``); else (the
    head of a centre-out list) each still stands for its own cell. ``keep_last``: the list's last
    samples stay last (grouped among themselves: a tail the receiver reads as such). ``encoding``:
    the block's (default oct16_rgb9e5); a dense block at ``healpix_order``."""
    from gleam_node.sampling.frame import spread_weights
    from protocol import SAMPLE_ENCODING, SampleList, encode_block, encode_gain_report, encode_solid_angle_runs

    encoding = encoding or SAMPLE_ENCODING
    idx = np.asarray(idx)
    runs = b""
    counts = None
    solid = samples.solid_angle_sr
    keep_last = min(keep_last, max(len(idx) - 1, 0))
    if solid is not None and len(idx):
        weight = np.ones(samples.count, np.float32) if samples.weight is None else samples.weight
        bright = np.zeros(samples.count, bool) if samples.bright is None else samples.bright
        weight = weight[idx]
        if even and len(idx) < samples.count:  # the kept ones take over the area of the ones cut
            area = solid * (1.0 if samples.weight is None else samples.weight)
            weight = spread_weights(
                solid[idx], bright[idx], float(np.nansum(area[~bright])), float(np.nansum(area[bright]))
            )
        order, run_counts, values, weights = group_by_solid_angle(solid[idx], weight, keep_last=keep_last)
        if np.all(np.isfinite(values)):
            idx = idx[order]
            runs = encode_solid_angle_runs(run_counts, values, weights)
            counts = run_counts
    peers, gains = (), b""
    if report is not None and report.peers:
        peers, gains = report.peers, encode_gain_report(report.log_gain, report.sigma_log)
    block, _ = encode_block(
        samples.directions[idx],
        samples.radiance[idx],
        encoding=encoding,
        segments=_segments(counts, len(idx), keep_last),
        order=healpix_order,
    )
    return SampleList(
        node_id=node_id,
        target_id=target_id,
        sequence=sequence,
        capture_time_ms=int(round(samples.capture_time_s * 1000.0)),
        max_age_ms=max_age_ms,
        viewpoint=tuple(float(x) for x in samples.viewpoint),
        view_direction=tuple(float(x) for x in samples.view_direction),
        encoding=encoding,
        count=len(idx),
        block=block,
        solid_angle_runs=runs,
        gain_peers=peers,
        gain_report=gains,
    )


@dataclass(frozen=True)
class ReceivedList:
    """A peer's list decoded: directions (N, 3) and radiance (N, 3) float32, solid_angle_sr (N,) and
    weight (N,) float32 or None (unknown), and its gain report (peers, ln f (K, 3), sigma (K, 3))."""

    directions: np.ndarray
    radiance: np.ndarray
    solid_angle_sr: np.ndarray | None
    weight: np.ndarray | None
    report_peers: tuple[str, ...]
    report_log_gain: np.ndarray
    report_sigma_log: np.ndarray


def read_list(sl) -> ReceivedList:
    """Decode a received SampleList (raises protocol.ProtocolError on a bad block)."""
    from protocol import decode_block, decode_gain_report, solid_angles_from_runs

    d, rad = decode_block(sl.block, sl.count, sl.encoding)
    log_gain, sigma = decode_gain_report(sl.gain_report, len(sl.gain_peers))
    runs = solid_angles_from_runs(sl.solid_angle_runs, sl.count)
    solid, weight = (None, None) if runs is None else runs
    return ReceivedList(d, rad, solid, weight, tuple(sl.gain_peers), log_gain, sigma)


class BlockSizeEstimate:
    """What a dense block of N samples will take, from the node's recent lists: each list's bytes
    per sample (``observe``), smoothed; a list of fewer samples costs more per sample (its
    directions are further apart: about log2 of the ratio more bits each), which the estimate adds.
    Before the first list: ``INITIAL_BYTES_PER_SAMPLE``."""

    INITIAL_BYTES_PER_SAMPLE = 5.0
    SMOOTHING = 0.3  # weight of the newest list
    MARGIN = 1.03

    def __init__(self) -> None:
        self.bytes_per_sample = self.INITIAL_BYTES_PER_SAMPLE
        self.at_count = 0

    def observe(self, count: int, block_bytes: int) -> None:
        if count <= 0:
            return
        bps = block_bytes / count
        if self.at_count:
            # Bring the old estimate to this count before blending.
            old = self.bytes_per_sample + math.log2(self.at_count / count) / 8.0
            bps = (1.0 - self.SMOOTHING) * old + self.SMOOTHING * bps
        self.bytes_per_sample, self.at_count = bps, count

    def block_bytes(self, count: int) -> int:
        if count <= 0:
            return 0
        bps = self.bytes_per_sample
        if self.at_count:
            bps += max(0.0, math.log2(self.at_count / count)) / 8.0
        return int(math.ceil(count * bps * self.MARGIN))


def list_wire_bytes_bound(
    count: int,
    *,
    node_id: str,
    target_id: str,
    peers=(),
    encoding: str | None = None,
    estimate: BlockSizeEstimate | None = None,
) -> int:
    """Most wire bytes of a list of ``count`` samples from ``node_id``: MAX_RUNS runs (or one per
    sample, if fewer) and a gain report on every peer in ``peers``; a dense block as ``estimate``
    (a BlockSizeEstimate) expects."""
    from protocol import SAMPLE_ENCODING, list_wire_bytes

    encoding = encoding or SAMPLE_ENCODING
    block = None
    if encoding != SAMPLE_ENCODING:
        block = (estimate or BlockSizeEstimate()).block_bytes(count)
    return list_wire_bytes(
        count,
        node_id=node_id,
        target_id=target_id,
        solid_angle_runs=min(count, MAX_RUNS),
        gain_peers=tuple(p for p in peers if p != node_id),
        encoding=encoding,
        block_bytes=block,
    )


_FIT_PASSES = 3


def fit_list(
    build, idx: np.ndarray, budget_bytes: float, estimate: BlockSizeEstimate | None = None, *, keep_last: int = 0
):
    """``build(idx)`` -> SampleList, cut while its wire size is over ``budget_bytes`` (at most 3
    times: a dense block's size is known only once encoded): the end of ``idx`` before its last
    ``keep_last`` is dropped, those stay (a clipped tail). Feeds ``estimate``."""
    from protocol import SAMPLE_ENCODING, encode_message, frames_wire_bytes

    msg = build(idx)
    for _ in range(_FIT_PASSES):  # fewer samples cost a little more each: a second cut is rare
        if msg.encoding == SAMPLE_ENCODING or not math.isfinite(budget_bytes) or len(idx) <= 1:
            break
        size = frames_wire_bytes(encode_message(msg))
        if size <= budget_bytes:
            break
        over = size - budget_bytes
        keep = max(1, len(idx) - math.ceil(over / max(len(msg.block) / len(idx), 1e-9) * 1.02))
        head = max(keep - keep_last, 1 if keep_last < len(idx) else 0)
        idx = np.concatenate([idx[:head], idx[len(idx) - keep_last :]]) if keep_last else idx[:keep]
        msg = build(idx)
    if estimate is not None and msg.encoding != SAMPLE_ENCODING:
        estimate.observe(msg.count, len(msg.block))
    return msg
