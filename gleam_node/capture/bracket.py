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
the most well-exposed pixels (for marker detection) and the newest frame's capture time: a rolling
bracket (below) is always partly N-1 frames old, and taking its oldest shot's time would make every
list it publishes look that much older to its peers (with a 500 ms age limit, about to expire).

``Bracketer`` groups a stream of frames into brackets of N and, for sources that take a manual
exposure (webcams, the synthetic camera), says which exposure to set before each frame:
``N`` settings ``stops`` apart around a base setting. Photos are grouped N by N (each group one
capture); live sources bracket *rolling*: once N frames are in, every new frame replaces the oldest
and the last N (always one full exposure cycle) are merged, so a node merges a bracket per frame
instead of per N frames and keeps its update rate.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field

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


def merge_bracket(frames: Sequence[Frame], backend: str = "numba") -> Frame:
    """One HDR frame (exposure 1) from frames of one view at different known exposures; ``backend``
    "numba" (the kernels, ``bracket_kernels``) or "numpy" (the same image, no numba)."""
    if not frames:
        raise BracketError("bracket: no frames")
    shape = frames[0].image.shape
    for k, f in enumerate(frames):
        if f.exposure is None or not f.exposure > 0:
            raise BracketError(
                f"bracket of {len(frames)} frames: frame {k + 1} (index {f.index}) has no known "
                "exposure (photos: EXIF ExposureTime; webcams: --exposure); not merging "
                "unnormalised exposures"
            )
        if f.image.shape != shape:
            raise BracketError(
                f"bracket: frame {k + 1} is {f.image.shape[1]}x{f.image.shape[0]}, the first {shape[1]}x{shape[0]}"
            )
    if backend == "numpy":
        merged, clipped_everywhere = _merge_float32(frames)
    elif backend == "numba":
        merged, clipped_everywhere = _merge_kernels(frames)
    else:
        raise ValueError(f"merge_bracket: backend must be numba or numpy, not {backend!r}")
    best = max(frames, key=_well_exposed_count)
    newest = max(frames, key=lambda f: f.capture_time_s)
    truth = dict(best.truth) if best.truth else None
    if truth is not None:
        truth["exposure"] = 1.0
    return Frame(
        image=merged,
        capture_time_s=newest.capture_time_s,
        index=frames[-1].index,
        is_hdr=True,
        saturated=clipped_everywhere if clipped_everywhere.any() else None,
        truth=truth,
        gray=best.gray,
        exposure=1.0,
        levels=None,
    )


def _merge_kernels(frames: Sequence[Frame]) -> tuple[np.ndarray, np.ndarray]:
    """merge_bracket's image and clipped-everywhere mask on the numba kernels (bracket_kernels)."""
    from gleam_node.capture import bracket_kernels

    shape = frames[0].image.shape
    order = sorted(range(len(frames)), key=lambda k: frames[k].exposure)
    num = np.zeros(shape, np.float32)
    den = np.zeros(shape, np.float32)
    clipped_everywhere = np.ones(shape[:2], np.bool_)
    no_levels = np.zeros((1, 1, 3), np.uint8)
    no_mask = np.zeros((1, 1), np.bool_)
    for k in order:
        f = frames[k]
        levels = _levels(f)
        bracket_kernels.accumulate(
            num,
            den,
            clipped_everywhere,
            np.ascontiguousarray(f.image, dtype=np.float32),
            no_levels if levels is None else np.ascontiguousarray(levels),
            levels is not None,
            no_mask if f.saturated is None else np.ascontiguousarray(f.saturated),
            f.saturated is not None,
            np.float32(f.exposure),
            HAT_WEIGHTS,
        )
    # No frame exposed some pixels well: where every frame clipped, the shortest exposure is the best
    # lower bound; otherwise (near black everywhere) the longest exposure.
    shortest, longest = frames[order[0]], frames[order[-1]]
    merged = np.empty(shape, np.float32)
    bracket_kernels.finish(
        num,
        den,
        clipped_everywhere,
        np.ascontiguousarray(shortest.image, dtype=np.float32),
        np.float32(shortest.exposure),
        np.ascontiguousarray(longest.image, dtype=np.float32),
        np.float32(longest.exposure),
        merged,
    )
    return merged, clipped_everywhere


def _merge_float32(frames: Sequence[Frame]) -> tuple[np.ndarray, np.ndarray]:
    """merge_bracket on numpy (``backend="numpy"``): the kernels' float32 operations in their order,
    one frame at a time, so both backends give the same image; no numba import."""
    order = sorted(range(len(frames)), key=lambda k: frames[k].exposure)
    shape = frames[0].image.shape
    num = np.zeros(shape, np.float32)
    den = np.zeros(shape, np.float32)
    product = np.empty(shape, np.float32)
    clipped = np.ones(shape[:2], np.bool_)
    for k in order:
        f = frames[k]
        levels = _levels(f)
        image = np.asarray(f.image, dtype=np.float32)
        weight = np.ones(shape, np.float32) if levels is None else HAT_WEIGHTS[levels]
        if f.saturated is not None:
            weight[f.saturated] = 0.0  # (the kernel skips these pixels)
            clipped &= f.saturated
        else:
            clipped[:] = False
        use = weight > 0
        # In place, where the weight is positive (the kernel's test): no boolean-indexed copies.
        np.multiply(weight, image, out=product, where=use)
        np.add(num, product, out=num, where=use)
        np.multiply(weight, np.float32(f.exposure), out=product, where=use)
        np.add(den, product, out=den, where=use)
    shortest, longest = frames[order[0]], frames[order[-1]]
    short = np.asarray(shortest.image, dtype=np.float32) / np.float32(shortest.exposure)
    long_ = np.asarray(longest.image, dtype=np.float32) / np.float32(longest.exposure)
    with np.errstate(divide="ignore", invalid="ignore"):
        merged = np.where(den > 0, num / den, np.where(clipped[..., None], short, long_))
    return merged.astype(np.float32, copy=False), clipped


def _merge_numpy(frames: Sequence[Frame]) -> tuple[np.ndarray, np.ndarray]:
    """The merged image and clipped-everywhere mask of merge_bracket, in numpy (the kernels' reference)."""
    order = sorted(range(len(frames)), key=lambda k: frames[k].exposure)
    shape = frames[0].image.shape
    num, den = np.zeros(shape, np.float64), np.zeros(shape, np.float64)
    clipped = np.ones(shape[:2], bool)
    for k in order:
        f = frames[k]
        levels = _levels(f)
        hat = np.ones(shape) if levels is None else HAT_WEIGHTS[levels].astype(np.float64)
        if f.saturated is not None:
            hat[f.saturated] = 0.0
            clipped &= f.saturated
        else:
            clipped[:] = False
        num += hat * f.image
        den += hat * f.exposure
    short, long_ = frames[order[0]], frames[order[-1]]
    fallback = np.where(clipped[..., None], short.image / short.exposure, long_.image / long_.exposure)
    merged = np.where(den > 0, num / np.where(den > 0, den, 1.0), fallback)
    return merged.astype(np.float32), clipped


def warm_up() -> None:
    """Compile (or load) the merge kernels now (a numba node calls this at start, not in its first update)."""
    img = np.zeros((2, 2, 3), np.float32)
    f = Frame(
        image=img,
        capture_time_s=0.0,
        index=0,
        is_hdr=False,
        saturated=np.zeros((2, 2), bool),
        exposure=1.0,
        levels=np.zeros((2, 2, 3), np.uint8),
    )
    merge_bracket([f, f])


def bracket_setting(base: float, offset_stops: float) -> float:
    """A driver exposure setting ``offset_stops`` from ``base``: multiplied for linear settings
    (V4L2 100 us units, synthetic), added for log2-seconds settings (DirectShow/MSMF, <= 0)."""
    return base + offset_stops if base <= 0 else base * 2.0**offset_stops


@dataclass
class Bracketer:
    """Collects N consecutive frames into one merged frame; drives a manual exposure if ``stops``.

    ``setting_for(step)``: the exposure setting for frame ``step`` of a bracket (None: the source's
    own exposures, e.g. photos or a synthetic ``exposures=`` cycle).
    """

    n: int
    stops: float | None = None
    base_setting: float = 1.0
    rolling: bool = False
    merged: int = 0
    backend: str = "numba"  # merge_bracket's kernels ("numpy" until a numpy-first node switches)
    _frames: list[Frame] = field(default_factory=list)
    _count: int = 0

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
        """Position of the next frame in the exposure cycle."""
        return self._count % self.n

    @property
    def pending(self) -> int:
        """Frames collected towards the next (first, when rolling) merge."""
        return len(self._frames) if not self.rolling or len(self._frames) < self.n else 0

    def reset(self) -> None:
        self._frames.clear()
        self._count = 0

    def add(self, frame: Frame) -> Frame | None:
        """Add one frame; the merged frame when this completes a bracket, else None."""
        self._frames.append(frame)
        self._count += 1
        if len(self._frames) < self.n:
            return None
        if self.rolling:
            self._frames = self._frames[-self.n :]
            frames = list(self._frames)
        else:
            frames, self._frames = self._frames, []
        merged = merge_bracket(frames, self.backend)
        self.merged += 1
        return merged
