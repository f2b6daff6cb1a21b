"""``gleam-node run --ball auto|X,Y,R``: a chrome ball without a marker, in the camera frame.

Per frame: the ball's circle (gleam_node.pose.ballfinder: found, tracked, or given), a camera-frame
unit-sphere target on it (gleam_node.pose.ballpose), then the ordinary sampler. Without intrinsics
(no file, no --fov-deg, no EXIF focal length) a ball that fills the frame (a crop) is taken as seen
near-orthographically; otherwise that is an error naming what to give.

**Still-photo mode** (the camera is one image file): every ball pixel is sampled, the map's face
size suits the ball (``ballpose.still_face_size``: its texels about the ball's pixels at the
centre), composition uses a one-texel IDW radius, and ``write_previews`` adds two tone-mapped
pictures beside the usual outputs: ``equirect.png`` (the unwrapped map) and ``preview.png`` (the
photo's ball, the ball re-rendered from the map, and the unwrapped map).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import pathlib
import time

import numpy as np

from gleam_node.pose import ballpose
from gleam_node.pose.ballfinder import BallNotFound, BallTracker, parse_ball_spec
from gleam_node.pose.target import SphereObject, Target
from gleam_node.pose.tracking import Pose

log = logging.getLogger(__name__)

STILL_RADIUS_TEXELS = 1
STILL_MAX_STORE_SAMPLES = 2_000_000  # a 16-megapixel photo of a ball filling it has ~10 M; skip beyond
GIVEN_MIN_SCORE = 0.3  # a given circle scoring less is warned about (but used)
PREVIEW_TILE_PX = 320


class BallMode:
    """State of a --ball run: the tracker, the last circle, how the intrinsics were found."""

    def __init__(self, spec: str, *, node_id: str, still: bool) -> None:
        self.spec = str(spec)
        self.given = parse_ball_spec(spec)
        self.tracker = BallTracker(self.given)
        self.still = bool(still)
        self.target = Target(target_id=ballpose.ball_target_id(node_id), marker=None, board=None,
                             static_pose=(np.zeros(3), np.zeros(3)), obj=SphereObject(1.0, np.array([0.0, 0.0, 10.0])),
                             reflectance=np.asarray(ballpose.BALL_REFLECTANCE, dtype=np.float32), source="ball")
        self.circle = None
        self.failure = ""
        self.orthographic = False
        self.still_policy = None
        self.frames_found = 0
        self.frames_lost = 0
        self._photo: np.ndarray | None = None
        self._logged_circle: tuple[float, float, float] | None = None
        self._warned_given = False

    # -------------------------------------------------------------------------------- per frame

    def sample(self, frame, intr, policy, backend: str = "numba"):
        """(pose, samples or None, times_ms) for one frame; a failure leaves ``self.failure`` saying why."""
        from gleam_node.sampling.frame import sample_frame

        times: dict[str, float] = {}
        t0 = time.perf_counter()
        h, w = frame.image.shape[:2]
        try:
            circle = self.tracker.locate(frame.image, intr)
        except BallNotFound as exc:
            if not self.failure:  # once per spell without a ball: why, in the log
                log.warning("ball: %s", exc)
            self.failure = str(exc)
            self.frames_lost += 1
            times["pose"] = (time.perf_counter() - t0) * 1e3
            return Pose.failed("no_ball"), None, times
        self.circle = circle
        if intr is None:
            if not ballpose.fills_frame(circle, w, h):
                self.failure = (f"no intrinsics for the {w}x{h} frame (no --intrinsics, no --fov-deg, no EXIF focal "
                                f"length) and the ball ({circle.describe()}) does not fill it; give one of them, or "
                                "crop the photo to the ball")
                times["pose"] = (time.perf_counter() - t0) * 1e3
                return Pose.failed("no_intrinsics"), None, times
            if not self.orthographic:
                log.info("ball: no intrinsics; the ball fills the frame, taken as seen near-orthographically")
            self.orthographic = True
            intr = ballpose.orthographic_intrinsics(circle, w, h)
        self._log_circle(circle)
        target, pose = ballpose.camera_target(circle, intr, target_id=self.target.target_id,
                                              reflectance=self.target.reflectance)
        t1 = time.perf_counter()
        times["pose"] = (t1 - t0) * 1e3
        if self.still:
            if self.still_policy is None or self.still_policy.face_size != ballpose.still_face_size(circle.r):
                self.still_policy = still_policy(policy, circle.r)
                log.info("still photo: every ball pixel, %d texels a face, IDW radius %d", self.still_policy.face_size,
                         self.still_policy.radius_texels)
            skip = max(0, math.ceil(math.sqrt(math.pi * circle.r ** 2 / STILL_MAX_STORE_SAMPLES)) - 1)
            samples = sample_frame(frame, pose, target, intr, skip_pixels=skip, max_samples=None, backend=backend)
            self._photo = frame.image
        else:
            samples = sample_frame(frame, pose, target, intr, skip_pixels=policy.skip_pixels,
                                   max_samples=policy.samples_per_list, backend=backend)
        times["sampling"] = (time.perf_counter() - t1) * 1e3
        self.failure = ""
        self.frames_found += 1
        return pose, samples, times

    def _log_circle(self, circle) -> None:
        key = (circle.x, circle.y, circle.r)
        last = self._logged_circle
        if last is None or math.hypot(key[0] - last[0], key[1] - last[1]) > 0.1 * key[2] or abs(key[2] - last[2]) > 0.1 * key[2]:
            log.info("ball: %s %s (%s)", circle.how, circle.describe(),
                     ", ".join(f"{k} {v:.2f}" for k, v in circle.details.items() if isinstance(v, float)))
            self._logged_circle = key
        if circle.how == "given" and circle.score < GIVEN_MIN_SCORE and not self._warned_given:
            log.warning("ball: the given circle %s does not look like a mirror ball's outline (score %.2f); "
                        "check --ball X,Y,R", circle.describe(), circle.score)
            self._warned_given = True

    # ---------------------------------------------------------------------------------- outputs

    def to_dict(self) -> dict:
        return {"spec": self.spec, "frame": ballpose.CAMERA_FRAME, "still_photo": self.still,
                "circle": None if self.circle is None else self.circle.to_dict(),
                "orthographic": self.orthographic, "frames_found": self.frames_found,
                "frames_lost": self.frames_lost, "searches": self.tracker.searches, "failure": self.failure}

    def write_previews(self, out_dir: pathlib.Path, faces: np.ndarray) -> None:
        """Still mode: ``equirect.png`` and ``preview.png`` (module docstring) into ``out_dir``."""
        from gleam_node.outputs import preview
        from gleam_node.outputs.files import write_bytes_atomic

        if not self.still or self._photo is None or self.circle is None:
            return
        c = self.circle
        refl = float(np.mean(self.target.reflectance))
        sheet = preview.ball_beside_photo(self._photo, (c.x, c.y, c.r), faces, reflectance=refl,
                                          tile_px=PREVIEW_TILE_PX)
        height = max(256, 2 * faces.shape[1])
        # The exposure the sheet uses for the photo's ball, so the two pictures match.
        write_bytes_atomic(out_dir / "equirect.png", preview.encode_png(preview.camera_equirect_srgb8(faces, height)))
        write_bytes_atomic(out_dir / "preview.png", preview.encode_png(sheet))


def still_policy(policy, radius_px: float):
    """The policy for a still photo of a ball of ``radius_px``: every pixel, a face size to match, radius 1."""
    return dataclasses.replace(policy, face_size=ballpose.still_face_size(radius_px), skip_pixels=0,
                               radius_texels=STILL_RADIUS_TEXELS)
