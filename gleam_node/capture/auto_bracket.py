"""``--bracket auto``: a bracket that spans what the target shows, as short as the scene allows.

A fixed bracket (3 frames 4 stops apart) spans 8 stops; a sunlit scene on a mirror ball spans 15-20
(the sun's pixels against the shadowed ground), so its sun clips in every frame and most of the
light is lost. ``AutoBracket`` drives a live source's manual exposure (a webcam, the synthetic
camera) and, after every full cycle at its current settings, looks at the target's pixels in the
merged frame (``observe``; the runtime passes the object's pixels, clipped ones included):

- **bright end**: target pixels clipped in every frame (the merged frame's saturated mask: the
  shortest frame clipped them) -> the shortest exposure goes ``SHORTEN_STOPS`` shorter (how much
  brighter they are is unknown); otherwise it is set so the brightest pixel sits at
  ``WHITE_LEVEL`` of white (lengthened only when that gains two stops: no hunting);
- **dark end**: the ``DARK_PERCENTILE`` of the target's pixel values (but no darker than
  ``DARK_DEPTH_STOPS`` below their median) must reach ``DARK_LEVEL`` (8-bit code 16, twice the
  bracket merge's near-black cut-off) in the longest frame;
- **the marker**: the longest frame also keeps the paper around the marker at ``MARKER_LEVEL``
  (the pose comes from the merged frame's best-exposed shot); with no pose for two cycles the
  bracket goes back to where it started;
- the frames in between are spaced at most ``max_spacing_stops`` apart (the merge needs each
  pixel well exposed in at least one frame; 8-bit frames are usable over ~7.5 stops), all whole
  stops from the base setting, within the camera's exposure range (the source's
  ``exposure_range`` where it knows it; otherwise learned when the driver clamps a setting).

So it uses as few frames as the scene allows: a dim room with no lamp in view needs one. Frames
keep rolling (a merged frame per frame read), so a change of the bracket costs no update; what a
wider bracket costs is time: a merged frame spans ``n`` frame reads. When the camera cannot go
short enough the clipped pixels stay marked (their light is a lower bound) and the log says so.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from gleam_node.capture.bracket import MAX_BRACKET, Bracketer, bracket_setting, merge_bracket
from gleam_node.capture.colour import srgb_to_linear
from gleam_node.capture.frame import Frame

log = logging.getLogger(__name__)

WHITE_LEVEL = 0.8  # linear, of white: the brightest target pixel's place in the shortest frame
DARK_LEVEL = float(srgb_to_linear(np.array(16.0 / 255.0)))  # linear value of 8-bit code 16
DARK_PERCENTILE = 2.0  # the darkest pixels that matter: all but the darkest 2 % of the target's
DARK_DEPTH_STOPS = 10  # ... and none more than this below the target's median pixel
MARKER_LEVEL = 0.1  # linear: the marker's paper in the longest frame (8-bit code ~89), so it is found
SHORTEN_STOPS = 4  # a clipped shortest frame goes this much shorter per cycle
LENGTHEN_MARGIN_STOPS = 2  # the shortest frame is lengthened only when it gains this much
_CLAMP_TOLERANCE = 0.05  # a frame exposure this far from the asked-for one: the driver clamped it


@dataclass
class AutoBracket(Bracketer):
    """A rolling Bracketer whose exposures follow the scene (module docstring).

    ``offsets``: whole stops from ``base_setting`` of each frame of the cycle, brightest first.
    ``exposure_range``: (shortest, longest) on the frames' exposure scale, None where unknown.
    """

    auto = True  # (a class attribute: the exposure stage keeps an auto bracket even at one frame)
    max_spacing_stops: float = 4.0
    exposure_range: tuple[float | None, float | None] = (None, None)
    offsets: list[int] = field(default_factory=list)
    changes: int = 0
    limited_by: str | None = None
    target_pixels: int = 0
    target_clipped_pixels: int = 0
    _taken: list[tuple[int, float]] = field(default_factory=list)  # (offset, exposure) of the window
    _since_change: int = 0
    _missing: int = 0
    _start: list[int] = field(default_factory=list)
    _warned_limit: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 1.0 <= self.max_spacing_stops <= 8.0:
            raise ValueError(
                f"--bracket-stops with --bracket auto is the largest spacing, 1..8 stops; got {self.max_spacing_stops}"
            )
        self.rolling = True
        if not self.offsets:  # start as the fixed bracket would: n frames max_spacing apart
            half = (self.n - 1) / 2.0
            self.offsets = [int(round(self.max_spacing_stops * (half - k))) for k in range(self.n)]
        self.n = len(self.offsets)
        self._start = list(self.offsets)
        self.stops = self.max_spacing_stops

    def setting_for(self, step: int) -> float | None:
        return bracket_setting(self.base_setting, self.offsets[step % len(self.offsets)])

    @property
    def pending(self) -> int:
        return 0  # it merges from the first frame on: never a partial bracket to drop

    def add(self, frame: Frame) -> Frame | None:
        offset = self.offsets[(self._count) % len(self.offsets)]
        if frame.exposure is not None:
            self._taken = (self._taken + [(offset, float(frame.exposure))])[-MAX_BRACKET:]
            self._learn_range(offset, float(frame.exposure))
        self._since_change += 1
        self._frames.append(frame)
        self._count += 1
        # Merge whatever the window holds (frames of earlier settings too: each knows its exposure).
        self._frames = self._frames[-self.n :]
        merged = merge_bracket(list(self._frames), self.backend)
        self.merged += 1
        return merged

    # ----------------------------------------------------------------------------- the control

    @property
    def base_exposure(self) -> float | None:
        """The exposure of ``base_setting`` on the frames' scale (the median over the recent frames
        that the camera did not clamp to an end of its range)."""
        lo, hi = self.exposure_range

        def at_end(e: float) -> bool:
            return any(x is not None and abs(math.log2(e / x)) <= _CLAMP_TOLERANCE for x in (lo, hi))

        pairs = self._taken[-MAX_BRACKET:]
        values = [e / 2.0**o for o, e in pairs if not at_end(e)] or [e / 2.0**o for o, e in pairs]
        return float(np.median(values)) if values else None

    @property
    def exposures(self) -> list[float] | None:
        base = self.base_exposure
        return None if base is None else [base * 2.0**o for o in self.offsets]

    @property
    def range_stops(self) -> int:
        return max(self.offsets) - min(self.offsets)

    def _learn_range(self, offset: int, exposure: float) -> None:
        """A driver that clamps a setting gives frames of another exposure than asked: its limit."""
        lo, hi = self.exposure_range
        base = self.base_exposure
        if base is None or len(self._taken) < 2:
            return
        asked = base * 2.0**offset
        if abs(math.log2(exposure / asked)) <= _CLAMP_TOLERANCE:
            return
        if exposure > asked and (lo is None or exposure > lo):
            self.exposure_range = (exposure, hi)
        elif exposure < asked and (hi is None or exposure < hi):
            self.exposure_range = (lo, exposure)

    def _offset_limits(self, base: float) -> tuple[int, int]:
        lo, hi = self.exposure_range
        o_min = -64 if lo is None else math.ceil(math.log2(lo / base) - 1e-9)
        o_max = 64 if hi is None else math.floor(math.log2(hi / base) + 1e-9)
        return o_min, max(o_min, o_max)

    def target_missing(self) -> bool:
        """No pose in a merged frame: after two cycles without one, go back to the starting bracket
        (a shortened longest frame may have left the marker too dark to find). True when it did."""
        self._missing += 1
        if self._missing < 2 * self.n or self.offsets == self._start:
            return False
        self.offsets, self.n = list(self._start), len(self._start)
        self.changes += 1
        self._since_change = self._missing = self._count = 0
        log.info(
            "auto bracket: no target seen for %d frames: back to the starting bracket (%d frames)", 2 * self.n, self.n
        )
        return True

    def _marker_white(self, merged: Frame, corners_px: np.ndarray) -> float | None:
        """The white of the paper around the marker (90th percentile of the brightest channel within
        the marker's quad grown 1.5x about its centre) in the merged frame, or None."""
        c = np.asarray(corners_px, dtype=np.float64).reshape(-1, 2)
        if c.shape[0] < 3:
            return None
        centre = c.mean(axis=0)
        quad = (centre + 1.5 * (c - centre)).astype(np.int32)
        h, w = merged.image.shape[:2]
        x0, y0 = np.clip(quad.min(axis=0), 0, [w - 1, h - 1])
        x1, y1 = np.clip(quad.max(axis=0) + 1, 1, [w, h])
        if x1 <= x0 or y1 <= y0:
            return None
        mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.fillConvexPoly(mask, cv2.convexHull(quad - [x0, y0]), 1)
        values = merged.image[y0:y1, x0:x1].max(axis=2)[mask > 0]
        return float(np.percentile(values, 90.0)) if values.size else None

    def observe(self, merged: Frame, xs: np.ndarray, ys: np.ndarray, marker_corners_px=None) -> bool:
        """Look at the target's pixels (xs, ys) (N,) of a merged frame (and the marker's corners, so
        the longest frame keeps the marker findable: its paper at least ``MARKER_LEVEL``); adjust
        the bracket once a full cycle at the current settings is in. True when it changed."""
        self._missing = 0
        base = self.base_exposure
        if base is None or len(xs) == 0 or self._since_change < self.n:
            return False
        xs = np.asarray(xs, dtype=np.intp)
        ys = np.asarray(ys, dtype=np.intp)
        values = merged.image[ys, xs].max(axis=1).astype(np.float64)  # on the scale of exposure 1
        clipped = merged.saturated[ys, xs] if merged.saturated is not None else np.zeros(len(xs), bool)
        self.target_pixels = int(len(xs))
        self.target_clipped_pixels = int(np.count_nonzero(clipped))
        o_min, o_max = self._offset_limits(base)
        short, long_ = min(self.offsets), max(self.offsets)
        why = []
        if self.target_clipped_pixels:
            new_short = short - SHORTEN_STOPS
            why.append(f"{self.target_clipped_pixels} target pixels clipped in the shortest frame")
        else:
            brightest = float(values.max())
            fit = math.floor(math.log2(WHITE_LEVEL / (brightest * base))) if brightest > 0 else long_
            new_short = fit if fit >= short + LENGTHEN_MARGIN_STOPS or fit < short else short
            if new_short > short:
                why.append("the shortest frame had headroom")
            elif new_short < short:
                why.append("the brightest target pixels were close to white in the shortest frame")
        lit = values[~clipped]
        if lit.size:
            # Darkness that matters: no deeper than DARK_DEPTH_STOPS below the median (a black
            # patch of an HDRI is not worth a longer bracket).
            dark = max(float(np.percentile(lit, DARK_PERCENTILE)), float(np.median(lit)) * 2.0**-DARK_DEPTH_STOPS)
            new_long = math.ceil(math.log2(DARK_LEVEL / (dark * base))) if dark > 0 else long_
        else:  # every target pixel clipped: the dark end is not known yet
            new_long = long_
        white = None if marker_corners_px is None else self._marker_white(merged, marker_corners_px)
        if white is not None and white > 0:
            new_long = max(new_long, math.ceil(math.log2(MARKER_LEVEL / (white * base))))
        if new_long > long_:
            why.append("the darkest target pixels (or the marker) were too dark in the longest frame")
        elif new_long < long_ - 1:
            why.append("the longest frame was longer than the darkest pixels need")
        else:
            new_long = long_
        limited = None
        if new_short < o_min:
            new_short, limited = o_min, "camera_min_exposure"
        new_long = min(max(new_long, new_short), o_max)
        new_short = min(new_short, new_long)
        self.limited_by = limited if self.target_clipped_pixels else None
        if self.limited_by and self.target_clipped_pixels and not self._warned_limit:
            self._warned_limit = True
            log.warning(
                "auto bracket: the camera's shortest exposure (%.3g) still clips %d of the target's %d "
                "pixels: their light is a lower bound (marked clipped in the map)",
                base * 2.0**o_min,
                self.target_clipped_pixels,
                self.target_pixels,
            )
        span = new_long - new_short
        frames = min(MAX_BRACKET, 1 + math.ceil(span / self.max_spacing_stops)) if span > 0 else 1
        offsets = [new_long - int(round(k * span / (frames - 1))) for k in range(frames)] if frames > 1 else [new_long]
        if offsets == self.offsets:
            return False
        self.offsets, self.n = offsets, len(offsets)
        self.changes += 1
        self._since_change = 0
        self._count = 0  # the new cycle starts with its brightest frame
        exposures = self.exposures or []
        log.info(
            "auto bracket: %d frame%s, exposures %s (%d stops) because %s",
            self.n,
            "s" if self.n > 1 else "",
            " / ".join(f"{e:.3g}" for e in exposures),
            self.range_stops,
            "; ".join(why) or "the range changed",
        )
        return True

    def to_dict(self) -> dict:
        exposures = self.exposures
        return {
            "bracket_auto": True,
            "bracket_range_stops": self.range_stops,
            "bracket_offsets_stops": list(self.offsets),
            "bracket_exposures": None if exposures is None else [round(e, 9) for e in exposures],
            "bracket_changes": self.changes,
            "bracket_limited_by": self.limited_by,
            "camera_exposure_range": list(self.exposure_range),
            "target_pixels": self.target_pixels,
            "target_clipped_pixels": self.target_clipped_pixels,
        }
