"""Noticing a run that samples nothing: a node whose camera never finds its target exits 0 with empty
maps unless someone reads stats.json, so it says so in the log (once per dry spell, and at exit)."""

from __future__ import annotations

import logging

log = logging.getLogger(__name__)


def describe_target(target) -> str:
    """What the camera must see for the target's pose, in a user's words."""
    if getattr(target, "source", "") == "ball":
        return "a chrome ball (--ball)"
    if getattr(target, "marker", None) is not None:
        m = target.marker
        return f"its marker ({m.dictionary} id {m.marker_id}, {m.side_m * 100:g} cm)"
    if getattr(target, "board", None) is not None:
        b = target.board
        return f"its ChArUco board ({b.dictionary}, {b.squares_x}x{b.squares_y} squares)"
    return "the object at its static pose"


def _failures(pose_failures: dict[str, int]) -> str:
    if not pose_failures:
        return "no frames with a pose failure either"
    return "pose failures: " + ", ".join(f"{k} {v}" for k, v in sorted(pose_failures.items(), key=lambda kv: -kv[1]))


class SampleWatch:
    """Call ``observe`` after every update; it warns when nothing was sampled for ``warn_after_s``."""

    def __init__(self, target, *, warn_after_s: float, now_s: float) -> None:
        self.target = target
        self.warn_after_s = float(warn_after_s)
        self._last_sample_s = now_s
        self._warned = False
        self.warnings = 0

    def observe(self, now_s: float, sampled: bool, pose_failures: dict[str, int]) -> str | None:
        """The warning logged now, if any."""
        if sampled:
            self._last_sample_s = now_s
            self._warned = False
            return None
        dry_s = now_s - self._last_sample_s
        if self._warned or dry_s < self.warn_after_s:
            return None
        self._warned = True
        self.warnings += 1
        text = (
            f"no samples for {dry_s:.0f} s ({_failures(pose_failures)}): is target "
            f"{self.target.target_id!r} with {describe_target(self.target)} in the camera's view?"
        )
        log.warning("%s", text)
        return text

    def at_exit(self, frames_sampled: int, pose_failures: dict[str, int]) -> str | None:
        if frames_sampled:
            return None
        text = (
            f"this run sampled no frames ({_failures(pose_failures)}); target {self.target.target_id!r} "
            f"needs {describe_target(self.target)} in view"
        )
        log.warning("%s", text)
        return text
