"""Devices that agree: one colour reference for the room, from the directions the cameras share.

Two cameras see the same light with different sensor gains and white balance (and, when one's
exposure is unknown, a different exposure). Samples carry radiance divided by the exposure each node
knows, so what remains between two nodes is one unknown factor per channel. Where both nodes have
samples in the same direction they see the same radiance, so the factor is the ratio of their
values there:

1. Both nodes' samples are binned into the texels of a coarse cube map (``GAIN_FACE_SIZE``, about 11
   degrees a texel: an 800-sample list leaves finer texels mostly empty) and averaged per texel.
2. Texels both cover, with values above a floor (``DARK_FLOOR_OF_MEDIAN`` x the median: near-black
   ratios are noise), give one log ratio per channel, ln(own / peer).
3. The gain is exp(median of the log ratios) — a robust median, so texels where the two views
   differ (a bright source's edge falling differently into a texel, a reflection of the ball's
   own post) do not pull it — and its uncertainty is the standard error of that median,
   1.2533 x 1.4826 x MAD / sqrt(n), in log units (``sigma_log``; 0.01 is 1 %).

Each node publishes its newest estimates with its lists (``SampleList.gain_peers`` and
``gain_report``), and every node solves the same small problem over every live node's report, its
own included (``solve_room_gains``, after Brown & Lowe's gain compensation for panoramas): per
channel, the log gains ``x`` of all cameras minimising ``sum (x_r - x_p - ln f_rp)^2 / sigma^2``
over the reported pairs (``sigma`` floored at ``SIGMA_FLOOR``), with the mean of ``x`` over each
connected group of cameras pinned to 0 — the room's reference is the cameras' geometric mean, so no
camera is privileged and none needs to overlap every other. Peers' samples are then scaled before
composing:

- a node that has estimated a peer (it has, or had, samples of its own) keeps its map on its own
  camera's scale: a peer's samples times ``exp(x_self - x_peer)`` — consistent over the whole
  room, also for a peer it shares no directions with, through the others;
- a node that has no samples of its own (its camera sees no marker) cannot estimate anyone, so it
  adopts the room's solution: a peer's samples times ``exp(-x_peer)``, the room's reference, rather
  than every peer's raw colour mixed in one map (``reference`` in the stats is "room").

A peer the solution does not reach (no overlap with anyone yet) is used as it comes (gain 1), and
the stats say "insufficient overlap". Estimates are smoothed over composes (``SMOOTHING``); with
fewer than ``MIN_TEXELS`` co-covered texels the last estimate is kept. The figures go into
stats.json under ``peer_gains``.

Cost: our texel means are computed once per composition for all peers, and a peer is estimated
again only when its newest stored list changed (else its gain is applied as it is); the room's
solve is a few small linear systems; peers that left are forgotten (their reports too), so one that
restarts does not inherit its old gain.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from gleam_node.mapping import cubemap

log = logging.getLogger(__name__)

GAIN_FACE_SIZE = 8
MIN_TEXELS = 12
MIN_SAMPLES_PER_TEXEL = 1
DARK_FLOOR_OF_MEDIAN = 0.02
# Smooths estimates over composes: a new estimate moves the gain this fraction of the way (in log).
SMOOTHING = 0.3
# No pair is trusted beyond 0.5 %: the median's standard error ignores what views share (their
# bias: a texel's edge, a reflection of the post), and a few hundred texels give ~0.15 %.
SIGMA_FLOOR = 0.005
_MEDIAN_SE = 1.2533 * 1.4826  # standard error of a median from the MAD, Gaussian residuals


@dataclass(frozen=True)
class GainEstimate:
    """A peer's gain (3,) to multiply its radiance by, its log standard error (3,), texels used."""

    gain: np.ndarray
    sigma_log: np.ndarray
    texels: int

    def to_dict(self) -> dict[str, Any]:
        return {
            "gain": [round(float(v), 5) for v in self.gain],
            "sigma_log": [round(float(v), 5) for v in self.sigma_log],
            "texels": int(self.texels),
        }


def texel_means(directions: np.ndarray, radiance: np.ndarray, face_size: int) -> tuple[np.ndarray, np.ndarray]:
    f, i, j = cubemap.directions_to_texels(directions, face_size)
    idx = (f * face_size + i) * face_size + j
    n = 6 * face_size * face_size
    counts = np.bincount(idx, minlength=n).astype(np.float64)
    sums = np.stack([np.bincount(idx, weights=radiance[:, c].astype(np.float64), minlength=n) for c in range(3)], 1)
    means = np.divide(sums, counts[:, None], out=np.zeros_like(sums), where=counts[:, None] > 0)
    return means, counts


def estimate_gain(
    own_directions: np.ndarray,
    own_radiance: np.ndarray,
    peer_directions: np.ndarray,
    peer_radiance: np.ndarray,
    *,
    face_size: int = GAIN_FACE_SIZE,
    min_texels: int = MIN_TEXELS,
    own_means: tuple[np.ndarray, np.ndarray] | None = None,
) -> GainEstimate | None:
    """The peer's gain relative to ours (module docstring), or None with too little overlap.

    own_means: our samples' texel means and counts (``texel_means``), when already computed: they
    are the same for every peer of one composition.
    """
    if own_directions.shape[0] == 0 or peer_directions.shape[0] == 0:
        return None
    own, n_own = own_means if own_means is not None else texel_means(own_directions, own_radiance, face_size)
    peer, n_peer = texel_means(peer_directions, peer_radiance, face_size)
    both = (n_own >= MIN_SAMPLES_PER_TEXEL) & (n_peer >= MIN_SAMPLES_PER_TEXEL)
    if np.count_nonzero(both) < min_texels:
        return None
    own, peer = own[both], peer[both]
    floor_own = DARK_FLOOR_OF_MEDIAN * np.median(own, axis=0)
    floor_peer = DARK_FLOOR_OF_MEDIAN * np.median(peer, axis=0)
    gains, sigmas, used = np.ones(3), np.zeros(3), []
    for c in range(3):
        ok = (own[:, c] > max(floor_own[c], 1e-12)) & (peer[:, c] > max(floor_peer[c], 1e-12))
        k = int(np.count_nonzero(ok))
        if k < min_texels:
            return None
        r = np.log(own[ok, c]) - np.log(peer[ok, c])
        med = float(np.median(r))
        gains[c] = math.exp(med)
        sigmas[c] = _MEDIAN_SE * float(np.median(np.abs(r - med))) / math.sqrt(k)
        used.append(k)
    return GainEstimate(gains, sigmas, min(used))


@dataclass(frozen=True)
class GainReport:
    """One node's estimates of its peers: ln f (K, 3) (the factor it multiplies a peer's radiance by
    to bring it to its own scale) and standard errors sigma_log (K, 3), for ``peers`` (K,)."""

    peers: tuple[str, ...]
    log_gain: np.ndarray
    sigma_log: np.ndarray


@dataclass(frozen=True)
class RoomGains:
    """The room's solution: each camera's ln gain (3,) relative to the geometric mean of its group
    (``log_gain``) and the group it is in (cameras linked by reports, ``group``)."""

    log_gain: dict[str, np.ndarray]
    group: dict[str, int]

    def factor(self, node: str, to: str | None = None) -> np.ndarray | None:
        """(3,) factor that brings ``node``'s radiance to ``to``'s camera scale (None: the room's
        reference), or None when the solution does not relate them."""
        if node not in self.log_gain:
            return None
        if to is None:
            return np.exp(-self.log_gain[node])
        if self.group.get(to) != self.group[node]:
            return None
        return np.exp(self.log_gain[to] - self.log_gain[node])


def solve_room_gains(reports: dict[str, GainReport], nodes=None, cameras=()) -> RoomGains:
    """Least-squares camera log gains over all reported pairs (module docstring), the mean pinned to
    0 in each connected group. ``nodes``: only pairs with both ends among them count (the live
    nodes; None: all); ``cameras``: nodes known to have samples, each its own group (log gain 0)
    when no pair links it. Deterministic in the reports' content (nodes are ordered by id), so
    every node that holds the same reports gets the same solution."""
    edges: list[tuple[str, str, np.ndarray, np.ndarray]] = []
    for reporter in sorted(reports):
        rep = reports[reporter]
        for k, peer in enumerate(rep.peers):
            if peer == reporter or (nodes is not None and (peer not in nodes or reporter not in nodes)):
                continue
            edges.append(
                (reporter, peer, np.asarray(rep.log_gain[k], np.float64), np.asarray(rep.sigma_log[k], np.float64))
            )
    names = sorted({n for e in edges for n in e[:2]} | set(cameras))
    parent = {n: n for n in names}

    def root(n: str) -> str:
        while parent[n] != n:
            parent[n] = parent[parent[n]]
            n = parent[n]
        return n

    for r, p, _, _ in edges:
        a, b = root(r), root(p)
        if a != b:
            parent[max(a, b)] = min(a, b)
    groups: dict[str, list[str]] = {}
    for n in names:
        groups.setdefault(root(n), []).append(n)
    log_gain: dict[str, np.ndarray] = {}
    group_of: dict[str, int] = {}
    for g, members in enumerate(groups[k] for k in sorted(groups)):
        index = {n: i for i, n in enumerate(members)}
        m = len(members)
        if m == 1:  # a camera no pair links: it is its own reference
            log_gain[members[0]], group_of[members[0]] = np.zeros(3), g
            continue
        a = np.zeros((3, m, m))
        b = np.zeros((3, m))
        for r, p, y, sigma in edges:
            if r not in index:
                continue
            i, j = index[r], index[p]
            w = 1.0 / np.maximum(sigma, SIGMA_FLOOR) ** 2
            a[:, i, i] += w
            a[:, j, j] += w
            a[:, i, j] -= w
            a[:, j, i] -= w
            b[:, i] += w * y
            b[:, j] -= w * y
        # The graph Laplacian is singular along (1, ..., 1); adding that direction pins the mean:
        # b sums to 0, so the solution of the completed system has mean 0.
        pin = np.trace(a, axis1=1, axis2=2)[:, None, None] / (m * m)
        x = np.linalg.solve(a + pin * np.ones((m, m)), b[..., None])[..., 0]  # (3, m)
        x -= x.mean(axis=1, keepdims=True)  # exact, whatever the rounding
        for n, i in index.items():
            log_gain[n] = x[:, i].copy()
            group_of[n] = g
    return RoomGains(log_gain, group_of)


class PeerGains:
    """One node's view of the room's gains, updated on every composition (see module docstring)."""

    def __init__(self, node_id: str, *, face_size: int = GAIN_FACE_SIZE, smoothing: float = SMOOTHING) -> None:
        self.node_id = node_id
        self.face_size = face_size
        self.smoothing = smoothing
        self._estimates: dict[str, GainEstimate] = {}  # our own estimates of peers
        self._state: dict[str, str] = {}
        self._versions: dict[str, Any] = {}  # each peer's newest list when it was last estimated
        self._reports: dict[str, tuple[int, GainReport]] = {}  # peers' newest reports, with their list's sequence
        self._applied: dict[str, np.ndarray] = {}  # the factor each peer's samples got last
        self._room: RoomGains | None = None
        self._logged: set[str] = set()
        self.estimates_made = 0  # peer estimates computed (the rest of the composes reused one)

    def prune(self, present: Any) -> None:
        """Forget peers not in ``present`` (ids): one that comes back (a restart) starts from 1."""
        for table in (self._estimates, self._state, self._versions, self._reports, self._applied):
            for peer in [p for p in table if p not in present and p != self.node_id]:
                table.pop(peer, None)
        self._logged &= set(present)

    def record_report(self, node: str, sequence: int, peers, log_gain, sigma_log) -> None:
        """A peer's gain report (from its list ``sequence``): the newest list's report is kept."""
        if node == self.node_id:
            return
        old = self._reports.get(node)
        if old is not None and old[0] > sequence:
            return
        self._reports[node] = (
            int(sequence),
            GainReport(
                tuple(peers),
                np.asarray(log_gain, np.float64).reshape(-1, 3),
                np.asarray(sigma_log, np.float64).reshape(-1, 3),
            ),
        )

    def report(self) -> GainReport:
        """Our own estimates, to publish with our next list (peers in id order; safe to call from
        another thread than the composing one)."""
        estimates = dict(self._estimates)
        peers = tuple(sorted(estimates))
        return GainReport(
            peers,
            np.array([np.log(estimates[p].gain) for p in peers]).reshape(-1, 3),
            np.array([np.maximum(estimates[p].sigma_log, 1e-6) for p in peers]).reshape(-1, 3),
        )

    def room(self, present: Any = None, cameras=()) -> RoomGains:
        """The room's solution over our report and the peers' (only live nodes' pairs with
        ``present``); ``cameras``: the nodes whose samples we compose (in it even without a pair)."""
        reports = {node: rep for node, (_, rep) in self._reports.items()}
        reports[self.node_id] = self.report()
        nodes = None if present is None else set(present) | {self.node_id}
        self._room = solve_room_gains(reports, nodes, cameras)
        return self._room

    @property
    def reference(self) -> str:
        """The scale our map is on: "own camera" (we relate to the room through our estimates, or
        there is nothing to relate) or "room" (no samples of our own: the room's reference)."""
        room = self._room
        if room is None or self.node_id in room.log_gain or not room.log_gain:
            return "own camera"
        return "room"

    def gain_of(self, peer: str) -> np.ndarray:
        """The factor a peer's samples were last scaled by (1 before any)."""
        return self._applied.get(peer, np.ones(3))

    def correct(self, selection: Any, *, present: Any = None, versions: dict[str, Any] | None = None) -> np.ndarray:
        """The selection's radiance with every peer's samples scaled to our map's scale (new array; the
        selection's own is returned unchanged when there is nothing to scale).

        ``selection``: a mapping.store.Selection (nodes concatenated in sorted order). ``present``:
        the peers still connected (others are forgotten, ``prune``); ``versions``: node -> a key of
        its newest stored list — a peer whose key is unchanged since its last estimate keeps its
        estimate without a new one (None: estimate every peer)."""
        if present is not None:
            self.prune(present)
        counts = selection.per_node_samples
        slices, start = {}, 0
        for node in sorted(counts):
            slices[node] = slice(start, start + counts[node])
            start += counts[node]
        if self.node_id in counts:
            self._estimate(selection, slices, versions)
        else:
            for peer in counts:
                self._state[peer] = "no own samples"
        room = self.room(present, cameras=counts)
        out = None
        for peer, sl in slices.items():
            if peer == self.node_id:
                continue
            f = room.factor(peer, self.node_id) if self.node_id in room.log_gain else room.factor(peer)
            if f is None:
                self._state.setdefault(peer, "insufficient overlap")
                self._applied.pop(peer, None)
                continue
            if peer not in self._estimates:
                self._state[peer] = "room"
            self._applied[peer] = f
            if np.all(f == 1.0):
                continue
            if out is None:
                out = selection.radiance.copy()
            out[sl] *= f.astype(np.float32)
        return selection.radiance if out is None else out

    def _estimate(self, selection: Any, slices: dict[str, slice], versions: dict[str, Any] | None) -> None:
        """Our estimates of the peers whose newest list changed since their last estimate."""
        d, rad = selection.directions, selection.radiance
        own = slices[self.node_id]
        own_means = None  # computed once, for the first peer that needs an estimate
        for peer, sl in slices.items():
            if peer == self.node_id:
                continue
            version = None if versions is None else versions.get(peer)
            if version is not None and peer in self._state and self._versions.get(peer) == version:
                continue  # nothing new from this peer since its estimate: keep it
            self._versions[peer] = version
            if own_means is None:
                own_means = texel_means(d[own], rad[own], self.face_size)
            self.estimates_made += 1
            est = estimate_gain(d[own], rad[own], d[sl], rad[sl], face_size=self.face_size, own_means=own_means)
            if est is None:
                if peer not in self._estimates:
                    self._state[peer] = "insufficient overlap"
                continue
            old = self._estimates.get(peer)
            if old is not None:
                a = self.smoothing
                gain = np.exp((1 - a) * np.log(old.gain) + a * np.log(est.gain))
                est = GainEstimate(gain, est.sigma_log, est.texels)
            self._estimates[peer] = est
            self._state[peer] = "estimated"
            if peer not in self._logged:
                self._logged.add(peer)
                log.info(
                    "peer %s: gain %s relative to %s (from %d shared directions)",
                    peer,
                    " ".join(f"{g:.3f}" for g in est.gain),
                    self.node_id,
                    est.texels,
                )

    def to_dict(self) -> dict[str, Any]:
        """Per peer: the ``gain`` its samples get, our own estimate's ``sigma_log`` and ``texels``
        (None / 0 without one), and ``state``."""
        estimates, state, applied = (
            dict(self._estimates),
            dict(self._state),
            dict(self._applied),
        )  # composes run in a thread
        out: dict[str, Any] = {}
        for p in sorted((set(estimates) | set(state)) - {self.node_id}):
            e = estimates.get(p)
            gain = applied.get(p, e.gain if e is not None else np.ones(3))
            out[p] = {
                "gain": [round(float(v), 5) for v in gain],
                "sigma_log": None if e is None else [round(float(v), 5) for v in e.sigma_log],
                "texels": 0 if e is None else int(e.texels),
                "state": state.get(p, "estimated"),
            }
        return out

    def room_dict(self) -> dict[str, Any]:
        """Our map's ``reference`` ("own camera" or "room") and every camera's ``log_gain`` (3,)
        relative to the room's reference, as of the last composition."""
        room = self._room
        return {
            "reference": self.reference,
            "log_gain": {}
            if room is None
            else {n: [round(float(v), 5) for v in x] for n, x in sorted(room.log_gain.items())},
        }
