"""The exposure stage between a camera source and the pipeline: response, brackets, and accounting.

``ExposureStage.next_frame(read, source)`` reads one frame — or, with a ``Bracketer``, the frames
that complete a bracket (N for photos; for live sources N at first, then one per call: a rolling
bracket), setting each one's exposure first on sources that take a manual exposure, and merges —
re-linearised with a camera ``Response`` when one is given. It counts frames whose exposure is
unknown and says so once in the log (and always in ``to_dict()``, which goes into stats.json under
``camera_feed.exposure``): such frames are taken at exposure 1, so frames or nodes at other
exposures will not agree with them; a bracket of them refuses to merge (BracketError).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from gleam_node.capture.frame import Frame
from gleam_node.capture.response import Response

if TYPE_CHECKING:  # bracket.py loads numba: only runs that merge brackets import it
    from gleam_node.capture.bracket import Bracketer

log = logging.getLogger(__name__)

# Reads per bracket step while a webcam still delivers frames of the previous exposure setting.
MAX_SETTLE_READS = 6


class ExposureStage:
    """See the module docstring. ``bracket``: None = one frame per update."""

    def __init__(self, bracket: Bracketer | None = None, response: Response | None = None) -> None:
        # An auto bracket (gleam_node.capture.auto_bracket) stays even while it needs one frame.
        self.auto = bool(getattr(bracket, "auto", False))
        self.bracket = bracket if bracket is not None and (bracket.n > 1 or self.auto) else None
        self._range_known = False
        self._warned_clipped = False
        self.target_pixels = 0  # of the last frame observe_target saw, and how many clipped in every frame
        self.target_clipped_pixels = 0
        self.response = response
        self.known_frames = 0
        self.unknown_frames = 0
        self.min_exposure: float | None = None
        self.max_exposure: float | None = None
        self.last_exposure: float | None = None
        self.dropped_partial_brackets = 0
        self._warned_unknown = False

    def use_backend(self, backend: str) -> None:
        """Merge brackets on ``backend``'s kernels from the next bracket on (--kernels numpy-first)."""
        if self.bracket is not None:
            self.bracket.backend = backend

    def _prepare(self, frame: Frame) -> Frame:
        if self.response is not None:
            frame = self.response.apply(frame)
        e = frame.exposure
        if e is None:
            self.unknown_frames += 1
            if not self._warned_unknown:
                self._warned_unknown = True
                # INFO, not a warning: one stream at one unknown exposure is consistent, peers' gains
                # absorb a different one; only a bracket of such frames is wrong (and refused).
                log.info(
                    "camera: frame %d has no known exposure (photos: EXIF ExposureTime; webcams: "
                    "--exposure for manual exposure); taking exposure 1, so frames at other exposures "
                    "will not agree with it (counted in stats.json camera_feed.exposure)",
                    frame.index,
                )
        else:
            self.known_frames += 1
            self.last_exposure = float(e)
            self.min_exposure = e if self.min_exposure is None else min(self.min_exposure, e)
            self.max_exposure = e if self.max_exposure is None else max(self.max_exposure, e)
        return frame

    def next_frame(self, read: Callable[[], Frame | None], source: Callable[[], Any]) -> Frame | None:
        """The next frame for the pipeline, or None (no frame now; a partial bracket is dropped)."""
        if self.bracket is None:
            frame = read()
            return None if frame is None else self._prepare(frame)
        b = self.bracket
        while True:
            setting = b.setting_for(b.step)
            src = source()
            if src is not None and not b.merged and not b.pending and not self.auto:
                b.rolling = bool(getattr(src, "is_live", False))  # see gleam_node.capture.bracket
            if self.auto and not self._range_known and src is not None:
                self._range_known = True
                known = getattr(src, "exposure_range", None)  # else learned when the driver clamps
                if known is not None:
                    b.exposure_range = tuple(known)
            expected = None
            if setting is not None and src is not None and hasattr(src, "set_exposure"):
                expected = src.set_exposure(setting)
            frame = None
            for _ in range(MAX_SETTLE_READS if expected is not None else 1):
                frame = read()
                if frame is None or expected is None or _close(frame.exposure, expected):
                    break
            if frame is None:
                if b.pending:
                    self.dropped_partial_brackets += 1
                b.reset()
                return None
            merged = b.add(self._prepare(frame))
            if merged is not None:
                return merged

    def observe_target(self, frame: Frame, xs, ys, marker_corners_px=None) -> None:
        """The target's pixels (xs, ys) in ``frame`` (the one next_frame returned) and its marker's
        image corners: an auto bracket adapts to them; any bracket whose shortest frame still clips
        some of them says so once."""
        if self.bracket is None or len(xs) == 0:
            return
        if self.auto:
            self.bracket.observe(frame, xs, ys, marker_corners_px)
            return
        if frame.saturated is None:
            self.target_clipped_pixels, self.target_pixels = 0, int(len(xs))
            return
        clipped = int(np.count_nonzero(frame.saturated[np.asarray(ys, np.intp), np.asarray(xs, np.intp)]))
        self.target_clipped_pixels, self.target_pixels = clipped, int(len(xs))
        if clipped and not self._warned_clipped:
            self._warned_clipped = True
            log.warning(
                "camera: the shortest frame of the bracket still clips %d of the target's %d pixels "
                "(%.1f %%): the brightest light is clipped in every frame, its energy is a lower bound "
                "(marked clipped in the map; stats.json cubemap.clipped_*)",
                clipped,
                len(xs),
                100.0 * clipped / len(xs),
            )

    def target_missing(self) -> None:
        """The frame next_frame returned gave no pose (an auto bracket may go back to its start)."""
        if self.auto:
            self.bracket.target_missing()

    def source_restarted(self) -> None:
        """A finite source starts again from its first frame: drop a partial bracket."""
        b = self.bracket
        if b is not None and b.pending:
            self.dropped_partial_brackets += 1
            if self.dropped_partial_brackets == 1:
                log.warning(
                    "camera: the source ended inside a bracket of %d frames (is its frame count a "
                    "multiple of --bracket?); dropping the partial bracket",
                    b.n,
                )
        if b is not None:
            b.reset()

    def to_dict(self) -> dict[str, Any]:
        b = self.bracket
        out = {
            "known_frames": self.known_frames,
            "unknown_frames": self.unknown_frames,
            "unknown": bool(self.unknown_frames),
            "min": self.min_exposure,
            "max": self.max_exposure,
            "last": self.last_exposure,
            "bracket": 1 if b is None else b.n,
            "bracket_stops": None if b is None else b.stops,
            # The exposure range the bracket spans (a fixed one: (N - 1) x its stops; photos: None).
            "bracket_range_stops": 0 if b is None else None if b.stops is None else (b.n - 1) * b.stops,
            "bracket_rolling": None if b is None else b.rolling,
            "brackets_merged": 0 if b is None else b.merged,
            "bracket_auto": self.auto,
            "dropped_partial_brackets": self.dropped_partial_brackets,
            "response": "srgb" if self.response is None else self.response.method,
            "target_pixels": self.target_pixels,
            "target_clipped_pixels": self.target_clipped_pixels,
        }
        if self.auto:
            out.update(b.to_dict())
        return out


def _close(exposure: float | None, expected: float) -> bool:
    return exposure is not None and math.isclose(exposure, expected, rel_tol=0.05)


def exposure_stage(
    bracket: int = 1,
    bracket_stops: float | None = None,
    exposure: float | None = None,
    response_path=None,
    *,
    auto: bool = False,
    backend: str = "numba",
) -> ExposureStage:
    """The stage for a node's flags (--bracket N|auto, --bracket-stops, --exposure, --response);
    ``auto``: ``bracket`` frames ``bracket_stops`` apart (default 4) to start from. ``backend``: the
    merge's kernels ("numba": compiled or loaded here; "numpy": no numba; ``use_backend`` switches)."""
    from gleam_node.capture.response import load_response

    bracketer = None
    if auto:
        from gleam_node.capture.auto_bracket import AutoBracket
        from gleam_node.capture.bracket import warm_up

        bracketer = AutoBracket(
            max(int(bracket), 1),
            None,
            1.0 if exposure is None else float(exposure),
            max_spacing_stops=4.0 if bracket_stops is None else float(bracket_stops),
        )
    elif bracket > 1 or bracket_stops is not None:
        from gleam_node.capture.bracket import Bracketer, warm_up

        bracketer = Bracketer(bracket, bracket_stops, 1.0 if exposure is None else float(exposure))
    if bracketer is not None:
        bracketer.backend = backend
        if backend == "numba":
            warm_up()
    response = None if response_path is None else load_response(response_path)
    return ExposureStage(bracketer, response)
