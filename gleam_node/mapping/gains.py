"""Devices that agree: each peer's per-channel gain relative to this node, from directions both see.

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

Peer samples are multiplied by their gain before composing, so a node whose gains are off leaves
no seams in its peers' maps; each node's map stays on its own scale. With fewer than
``MIN_TEXELS`` co-covered texels the last estimate is kept (1 until there is one), and the stats
say "insufficient overlap". The estimates go into stats.json under ``peer_gains``.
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
_MEDIAN_SE = 1.2533 * 1.4826  # standard error of a median from the MAD, Gaussian residuals


@dataclass(frozen=True)
class GainEstimate:
    """A peer's gain (3,) to multiply its radiance by, its log standard error (3,), texels used."""

    gain: np.ndarray
    sigma_log: np.ndarray
    texels: int

    def to_dict(self) -> dict[str, Any]:
        return {"gain": [round(float(v), 5) for v in self.gain],
                "sigma_log": [round(float(v), 5) for v in self.sigma_log], "texels": int(self.texels)}


def _texel_means(directions: np.ndarray, radiance: np.ndarray, face_size: int) -> tuple[np.ndarray, np.ndarray]:
    f, i, j = cubemap.directions_to_texels(directions, face_size)
    idx = (f * face_size + i) * face_size + j
    n = 6 * face_size * face_size
    counts = np.bincount(idx, minlength=n).astype(np.float64)
    sums = np.stack([np.bincount(idx, weights=radiance[:, c].astype(np.float64), minlength=n) for c in range(3)], 1)
    means = np.divide(sums, counts[:, None], out=np.zeros_like(sums), where=counts[:, None] > 0)
    return means, counts


def estimate_gain(own_directions: np.ndarray, own_radiance: np.ndarray, peer_directions: np.ndarray,
                  peer_radiance: np.ndarray, *, face_size: int = GAIN_FACE_SIZE,
                  min_texels: int = MIN_TEXELS) -> GainEstimate | None:
    """The peer's gain relative to ours (module docstring), or None with too little overlap."""
    if own_directions.shape[0] == 0 or peer_directions.shape[0] == 0:
        return None
    own, n_own = _texel_means(own_directions, own_radiance, face_size)
    peer, n_peer = _texel_means(peer_directions, peer_radiance, face_size)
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


class PeerGains:
    """Per-peer gain estimates of one node, updated on every composition (see module docstring)."""

    def __init__(self, node_id: str, *, face_size: int = GAIN_FACE_SIZE, smoothing: float = SMOOTHING) -> None:
        self.node_id = node_id
        self.face_size = face_size
        self.smoothing = smoothing
        self._estimates: dict[str, GainEstimate] = {}
        self._state: dict[str, str] = {}
        self._logged: set[str] = set()

    def gain_of(self, peer: str) -> np.ndarray:
        e = self._estimates.get(peer)
        return np.ones(3) if e is None else e.gain

    def correct(self, selection: Any) -> np.ndarray:
        """The selection's radiance with every peer's samples scaled to our own (new array; the
        selection's own is returned unchanged when there is nothing to scale).

        ``selection``: a mapping.store.Selection (nodes concatenated in sorted order)."""
        counts = selection.per_node_samples
        if len(counts) < 2 or self.node_id not in counts:
            for peer in counts:
                if peer != self.node_id:
                    self._state[peer] = "no own samples"
            return selection.radiance if not self._estimates else self._scale_known(selection)
        slices, start = {}, 0
        for node in sorted(counts):
            slices[node] = slice(start, start + counts[node])
            start += counts[node]
        d, rad = selection.directions, selection.radiance
        own = slices[self.node_id]
        for peer, sl in slices.items():
            if peer == self.node_id:
                continue
            est = estimate_gain(d[own], rad[own], d[sl], rad[sl], face_size=self.face_size)
            if est is None:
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
                log.info("peer %s: gain %s relative to %s (from %d shared directions)", peer,
                         " ".join(f"{g:.3f}" for g in est.gain), self.node_id, est.texels)
        return self._scale_known(selection, slices)

    def _scale_known(self, selection: Any, slices: dict[str, slice] | None = None) -> np.ndarray:
        if slices is None:
            slices, start = {}, 0
            for node in sorted(selection.per_node_samples):
                n = selection.per_node_samples[node]
                slices[node] = slice(start, start + n)
                start += n
        out = selection.radiance.copy()
        for peer, sl in slices.items():
            e = self._estimates.get(peer)
            if peer != self.node_id and e is not None:
                out[sl] *= e.gain.astype(np.float32)
        return out

    def to_dict(self) -> dict[str, Any]:
        estimates, state = dict(self._estimates), dict(self._state)  # copies: composes run in a thread
        peers = sorted(set(estimates) | set(state))
        return {p: {**(estimates[p].to_dict() if p in estimates else
                       {"gain": [1.0, 1.0, 1.0], "sigma_log": None, "texels": 0}),
                    "state": state.get(p, "estimated")} for p in peers}
