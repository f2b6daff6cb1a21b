"""Exposure brackets: N frames of one scene at different exposures merged into one HDR frame.

``merge_bracket(frames)`` is the Debevec-Malik merge on frames that are already linear (each
source's camera response, sRGB by default or ``--response FILE``, was applied on decoding):

    radiance = sum_k w_k * image_k / exposure_k  /  sum_k w_k,   w_k = hat(level_k) * exposure_k

``hat`` is a triangle over the 8-bit code values that is zero below ``NEAR_BLACK_LEVEL`` (noise
and quantisation) and at or above ``SATURATED_LEVEL_8BIT`` (clipped: the value is only a lower
bound); pixels a frame marks saturated get no weight from that frame at all (JPEG chroma bleeds
from a clipped channel into the others). The extra ``exposure_k`` factor favours the longer of two
well-exposed shots (more photons, less quantisation). A pixel no frame exposes well takes the
frame that comes closest: the shortest exposure where every frame clipped (and the merged frame
marks it saturated, so the sampler rejects it as before), the longest where every frame is near
black. Float (HDR) frames carry no code values and count with weight ``exposure_k`` everywhere.

Every frame of a bracket must know its exposure (``BracketError`` otherwise): averaging
unnormalised exposures would make a map darker than any single shot. The merged frame has
exposure 1 (its image is radiance on the frames' common scale), the grey image of the frame with
the most well-exposed pixels (for marker detection) and the oldest frame's capture time.

``Bracketer`` groups a stream of frames into brackets of N and, for sources that take a manual
exposure (webcams, the synthetic camera), says which exposure to set before each frame:
``N`` settings ``stops`` apart around a base setting.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from gleam_node.capture.colour import linear_to_srgb
from gleam_node.capture.frame import SATURATED_LEVEL_8BIT, CameraError, Frame

log = logging.getLogger(__name__)

NEAR_BLACK_LEVEL = 8  # 8-bit code values below this carry mostly noise and quantisation
MAX_BRACKET = 16


class BracketError(CameraError):
    """A bracket that cannot be merged (unknown exposure, mismatched sizes); one-line message."""


def _hat_lut() -> np.ndarray:
    z = np.arange(256, dtype=np.float64)
    lo, hi = float(NEAR_BLACK_LEVEL), float(SATURATED_LEVEL_8BIT)
    mid = 0.5 * (lo + hi)
    w = np.where(z < mid, (z - lo) / (mid - lo), (hi - z) / (hi - mid))
    w[(z < lo) | (z >= hi)] = 0.0
    return np.clip(w, 0.0, 1.0).astype(np.float32)


HAT_WEIGHTS = _hat_lut()


def _levels(frame: Frame) -> np.ndarray | None:
    """8-bit code values (H, W, 3) of a frame: its own, or the sRGB encoding of a 16-bit frame's image."""
    if frame.levels is not None:
        return frame.levels
    if frame.is_hdr:
        return None
    return np.clip(np.round(linear_to_srgb(np.clip(frame.image, 0.0, 1.0)) * 255.0), 0, 255).astype(np.uint8)


def _well_exposed_count(frame: Frame) -> int:
    gray = frame.gray
    if gray is None:
        return 0
    return int(np.count_nonzero((gray >= 32) & (gray <= 224)))


def merge_bracket(frames: Sequence[Frame]) -> Frame:
    """One HDR frame (exposure 1) from frames of one view at different known exposures."""
    if not frames:
        raise BracketError("bracket: no frames")
    shape = frames[0].image.shape
    for k, f in enumerate(frames):
        if f.exposure is None or not f.exposure > 0:
            raise BracketError(f"bracket of {len(frames)} frames: frame {k + 1} (index {f.index}) has no known "
                               "exposure (photos: EXIF ExposureTime; webcams: --exposure); not merging "
                               "unnormalised exposures")
        if f.image.shape != shape:
            raise BracketError(f"bracket: frame {k + 1} is {f.image.shape[1]}x{f.image.shape[0]}, the first "
                               f"{shape[1]}x{shape[0]}")
    order = sorted(range(len(frames)), key=lambda k: frames[k].exposure)
    num = np.zeros(shape, np.float32)
    den = np.zeros(shape, np.float32)
    clipped_everywhere = np.ones(shape[:2], bool)
    for k in order:
        f = frames[k]
        t = np.float32(f.exposure)
        levels = _levels(f)
        if levels is None:
            w = np.full(shape, t, np.float32)
        else:
            w = cv2.LUT(levels, HAT_WEIGHTS) * t
        if f.saturated is not None:
            w[f.saturated] = 0.0
            clipped_everywhere &= f.saturated
        else:
            clipped_everywhere[:] = False
        num += w * (f.image / t)
        den += w
    merged = np.empty(shape, np.float32)
    good = den > 0
    np.divide(num, den, out=merged, where=good)
    if not good.all():
        # No frame exposed these well: where every frame clipped, the shortest exposure is the best
        # lower bound; otherwise (near black everywhere) the longest exposure.
        shortest, longest = frames[order[0]], frames[order[-1]]
        bright = np.broadcast_to(clipped_everywhere[..., None], shape)
        fallback = np.where(bright, shortest.image / np.float32(shortest.exposure),
                            longest.image / np.float32(longest.exposure))
        merged = np.where(good, merged, fallback).astype(np.float32, copy=False)
    best = max(frames, key=_well_exposed_count)
    oldest = min(frames, key=lambda f: f.capture_time_s)
    truth = dict(best.truth) if best.truth else None
    if truth is not None:
        truth["exposure"] = 1.0
    return Frame(image=merged, capture_time_s=oldest.capture_time_s, index=frames[-1].index, is_hdr=True,
                 saturated=clipped_everywhere if clipped_everywhere.any() else None, truth=truth,
                 gray=best.gray, exposure=1.0, levels=None)


def bracket_setting(base: float, offset_stops: float) -> float:
    """A driver exposure setting ``offset_stops`` from ``base``: multiplied for linear settings
    (V4L2 100 us units, synthetic), added for log2-seconds settings (DirectShow/MSMF, <= 0)."""
    return base + offset_stops if base <= 0 else base * 2.0 ** offset_stops


@dataclass
class Bracketer:
    """Collects N consecutive frames into one merged frame; drives a manual exposure if ``stops``.

    ``setting_for(step)``: the exposure setting for frame ``step`` of a bracket (None: the source's
    own exposures, e.g. photos or a synthetic ``exposures=`` cycle).
    """

    n: int
    stops: float | None = None
    base_setting: float = 1.0
    merged: int = 0
    _frames: list[Frame] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not 1 <= self.n <= MAX_BRACKET:
            raise ValueError(f"--bracket must be between 1 and {MAX_BRACKET}, got {self.n}")
        if self.stops is not None and not 0.0 < self.stops <= 8.0:
            raise ValueError(f"--bracket-stops must be in (0, 8], got {self.stops}")

    def setting_for(self, step: int) -> float | None:
        if self.stops is None:
            return None
        # Brightest first: a webcam settles faster going down, and the marker frame comes early.
        offset = self.stops * ((self.n - 1) / 2.0 - step)
        return bracket_setting(self.base_setting, offset)

    @property
    def step(self) -> int:
        return len(self._frames)

    def reset(self) -> None:
        self._frames.clear()

    def add(self, frame: Frame) -> Frame | None:
        """Add one frame; the merged frame when this completes a bracket, else None."""
        self._frames.append(frame)
        if len(self._frames) < self.n:
            return None
        frames, self._frames = self._frames, []
        merged = merge_bracket(frames)
        self.merged += 1
        return merged
