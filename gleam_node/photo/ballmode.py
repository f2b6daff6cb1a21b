"""``gleam-node run --ball auto|X,Y,R``: a chrome ball without a marker, in the camera frame.

Per frame: the ball's circle (gleam_node.pose.ballfinder: found, tracked, or given), a camera-frame
unit-sphere target on it (gleam_node.pose.ballpose), then the ordinary sampler. Without intrinsics
(no file, no --fov-deg, no EXIF focal length) a ball that fills the frame (a crop) is taken as seen
near-orthographically; otherwise that is an error naming what to give.

**Still-photo mode** (the camera is one image file): the map's face size suits the ball
(``ballpose.still_face_size``: its texels about the ball's pixels at the centre) up to
``STILL_MAX_FACE_SIZE``; a ball larger than such a map resolves is area-averaged to it first (its
pixels then match the texels: a pixel's mean is the mean radiance of its footprint), and every
pixel of it is sampled. Composition uses a one-texel IDW radius, and ``write_previews`` adds two
tone-mapped pictures beside the usual outputs: ``equirect.png`` (the unwrapped map) and
``preview.png`` (the photo's ball with the circle used, the ball re-rendered from the map, and the
unwrapped map). A photo whose ball is not clearly found keeps the finder's best circles
(``choices``); ``write_candidates`` draws them into ``candidates.png``.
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
STILL_MAX_FACE_SIZE = 128  # texels a face of a still photo's map at most (equirect 512 x 256)
GIVEN_MIN_SCORE = 0.3  # a given circle scoring less is warned about (but used)
PREVIEW_TILE_PX = 320
PREVIEW_MARGIN = 1.2  # preview.ball_beside_photo's crop: half its side in radii


class BallMode:
    """State of a --ball run: the tracker, the last circle, how the intrinsics were found."""

    def __init__(self, spec: str, *, node_id: str, still: bool) -> None:
        self.spec = str(spec)
        self.given = parse_ball_spec(spec)
        self.tracker = BallTracker(self.given)
        self.still = bool(still)
        self.target = Target(
            target_id=ballpose.ball_target_id(node_id),
            marker=None,
            board=None,
            static_pose=(np.zeros(3), np.zeros(3)),
            obj=SphereObject(1.0, np.array([0.0, 0.0, 10.0])),
            reflectance=np.asarray(ballpose.BALL_REFLECTANCE, dtype=np.float32),
            source="ball",
        )
        self.circle = None
        self.failure = ""
        self.orthographic = False
        self.still_policy = None
        self.frames_found = 0
        self.frames_lost = 0
        self.choices: list = []  # the finder's best circles when it refused (BallNotFound.choices)
        self.exif_missing = "no EXIF focal length"  # what the photo lacks for intrinsics (the runtime says)
        self.missing_intrinsics = False  # the last frame failed for want of a focal length (bad input)
        # The still photo around the ball (preview.png's crop), a copy: (pixels, x0, y0) of its corner.
        self._photo: tuple[np.ndarray, int, int] | None = None
        self._photo_frame = None  # the still photo without a ball (candidates.png draws on its 8-bit levels)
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
            circle = self.tracker.locate(frame.image if frame.gray is None else None, intr, gray8=frame.gray)
        except BallNotFound as exc:
            if not self.failure:  # once per spell without a ball: why, in the log
                log.warning("ball: %s", exc)
            self.failure = str(exc)
            self.choices = list(exc.choices)
            if self.still:
                self._photo_frame = frame
            self.frames_lost += 1
            times["pose"] = (time.perf_counter() - t0) * 1e3
            return Pose.failed("no_ball"), None, times
        self.circle = circle
        if intr is None:
            if not ballpose.fills_frame(circle, w, h):
                self.failure = (
                    f"no intrinsics for the {w}x{h} frame (no --intrinsics, no --fov-deg, "
                    f"{self.exif_missing}) and the ball ({circle.describe()}) does not fill it; give "
                    "--fov-deg F (the horizontal field of view) or --intrinsics FILE, or crop the photo "
                    "to the ball"
                )
                self.missing_intrinsics = True
                times["pose"] = (time.perf_counter() - t0) * 1e3
                return Pose.failed("no_intrinsics"), None, times
            if not self.orthographic:
                log.info("ball: no intrinsics; the ball fills the frame, taken as seen near-orthographically")
            self.orthographic = True
            intr = ballpose.orthographic_intrinsics(circle, w, h)
        self.missing_intrinsics = False
        self._log_circle(circle)
        target, pose = ballpose.camera_target(
            circle, intr, target_id=self.target.target_id, reflectance=self.target.reflectance
        )
        t1 = time.perf_counter()
        times["pose"] = (t1 - t0) * 1e3
        if self.still:
            if self.still_policy is None or self.still_policy.face_size != still_face_size(circle.r):
                self.still_policy = still_policy(policy, circle.r)
                log.info(
                    "still photo: %d texels a face, IDW radius %d",
                    self.still_policy.face_size,
                    self.still_policy.radius_texels,
                )
            ball_frame, ball_intr, ball_r = area_averaged(frame, intr, circle, self.still_policy.face_size)
            skip = max(0, math.ceil(math.sqrt(math.pi * ball_r**2 / STILL_MAX_STORE_SAMPLES)) - 1)
            samples = sample_frame(
                ball_frame, pose, target, ball_intr, skip_pixels=skip, max_samples=None, backend=backend
            )
            # Only the preview's crop outlives this call: the frame (17 bytes a pixel of an 8-bit
            # photo) is freed once sampled, before composition and the outputs.
            self._photo = _preview_crop(frame, circle)
            self._photo_frame = None
        else:
            samples = sample_frame(
                frame,
                pose,
                target,
                intr,
                skip_pixels=policy.skip_pixels,
                max_samples=policy.samples_per_list,
                backend=backend,
            )
        times["sampling"] = (time.perf_counter() - t1) * 1e3
        self.failure = ""
        self.frames_found += 1
        return pose, samples, times

    def _log_circle(self, circle) -> None:
        key = (circle.x, circle.y, circle.r)
        last = self._logged_circle
        if (
            last is None
            or math.hypot(key[0] - last[0], key[1] - last[1]) > 0.1 * key[2]
            or abs(key[2] - last[2]) > 0.1 * key[2]
        ):
            log.info(
                "ball: %s %s (%s)",
                circle.how,
                circle.describe(),
                ", ".join(f"{k} {v:.2f}" for k, v in circle.details.items() if isinstance(v, float)),
            )
            self._logged_circle = key
        if circle.how == "given" and circle.score < GIVEN_MIN_SCORE and not self._warned_given:
            log.warning(
                "ball: the given circle %s does not look like a mirror ball's outline (score %.2f); check --ball X,Y,R",
                circle.describe(),
                circle.score,
            )
            self._warned_given = True

    # ---------------------------------------------------------------------------------- outputs

    def to_dict(self) -> dict:
        return {
            "spec": self.spec,
            "frame": ballpose.CAMERA_FRAME,
            "still_photo": self.still,
            "circle": None if self.circle is None else self.circle.to_dict(),
            "orthographic": self.orthographic,
            "frames_found": self.frames_found,
            "frames_lost": self.frames_lost,
            "searches": self.tracker.searches,
            "failure": self.failure,
        }

    def write_candidates(self, out_dir: pathlib.Path) -> pathlib.Path | None:
        """Still mode, ball not clearly found: ``candidates.png`` (the photo with the finder's best
        circles, numbered, and their scores) into ``out_dir``; its path, or None without choices."""
        from gleam_node.capture.colour import linear_to_srgb
        from gleam_node.outputs import preview
        from gleam_node.outputs.files import write_bytes_atomic

        frame = self._photo_frame
        if not self.still or frame is None or not self.choices:
            return None
        levels = frame.levels
        if levels is None:  # an HDR photo: tone-mapped for the picture
            img = frame.image
            step = max(1, max(img.shape[:2]) // 1280)
            small = img[::step, ::step]
            levels = np.round(linear_to_srgb(np.clip(small * preview.auto_exposure(small), 0, 1)) * 255).astype(
                np.uint8
            )
            scale = small.shape[1] / img.shape[1]
        else:
            scale = 1.0
        circles = [((c.x + 0.5) * scale - 0.5, (c.y + 0.5) * scale - 0.5, c.r * scale, c.score) for c in self.choices]
        path = pathlib.Path(out_dir) / "candidates.png"
        write_bytes_atomic(path, preview.encode_png(preview.candidates_sheet(levels, circles)))
        return path

    def write_previews(self, out_dir: pathlib.Path, faces: np.ndarray) -> None:
        """Still mode: ``equirect.png`` and ``preview.png`` (module docstring) into ``out_dir``."""
        from gleam_node.outputs import preview
        from gleam_node.outputs.files import write_bytes_atomic

        if not self.still or self._photo is None or self.circle is None:
            return
        c = self.circle
        photo, x0, y0 = self._photo
        refl = float(np.mean(self.target.reflectance))
        height = max(256, 2 * faces.shape[1])
        linear = preview.camera_equirect_linear(faces, height)  # once, for both pictures
        sheet = preview.ball_beside_photo(
            photo, (c.x - x0, c.y - y0, c.r), faces, reflectance=refl, tile_px=PREVIEW_TILE_PX, equirect_linear=linear
        )
        write_bytes_atomic(
            out_dir / "equirect.png", preview.encode_png(preview.camera_equirect_srgb8(faces, height, linear=linear))
        )
        write_bytes_atomic(out_dir / "preview.png", preview.encode_png(sheet))


def _preview_crop(frame, circle) -> tuple[np.ndarray, int, int]:
    """(copy of the photo around the ball, x0, y0): the pixels ``preview.ball_beside_photo`` reads
    (its margin of 20 % of r, and two more for the interpolation), clipped to the photo."""
    from gleam_node.capture.frame import linear_region

    h, w = frame.image.shape[:2]
    half = PREVIEW_MARGIN * circle.r + 2.0
    x0 = min(max(0, int(math.floor(circle.x - half))), w - 1)
    y0 = min(max(0, int(math.floor(circle.y - half))), h - 1)
    x1 = max(min(w, int(math.ceil(circle.x + half)) + 1), x0 + 1)
    y1 = max(min(h, int(math.ceil(circle.y + half)) + 1), y0 + 1)
    return linear_region(frame, y0, y1, x0, x1), x0, y0


def still_face_size(radius_px: float) -> int:
    """A still photo's face size: ``ballpose.still_face_size`` up to STILL_MAX_FACE_SIZE."""
    return min(ballpose.still_face_size(radius_px), STILL_MAX_FACE_SIZE)


def still_policy(policy, radius_px: float):
    """The policy for a still photo of a ball of ``radius_px``: every pixel, a face size to match, radius 1."""
    return dataclasses.replace(
        policy, face_size=still_face_size(radius_px), skip_pixels=0, radius_texels=STILL_RADIUS_TEXELS
    )


def area_averaged(frame, intr, circle, face_size: int):
    """(frame, intrinsics, ball radius px) of the photo around the ball, area-averaged so that its
    pixels at the ball's centre are about the map's texels (``ballpose.still_face_size`` inverted),
    or the frame itself when the ball is no larger than that (of a frame linearised on demand, its
    region around the ball at its own pixels). A pixel of the result is the mean of
    the pixels it covers (the mean radiance of its footprint); one with any saturated pixel under it
    is saturated. The intrinsics follow the crop (principal point) and the scale (focal length)."""
    import cv2

    from gleam_node.capture.frame import Frame, is_deferred, linear_region
    from gleam_node.capture.intrinsics import Intrinsics

    r_map = 4.0 * face_size / math.pi
    no_smaller = circle.r <= 1.25 * r_map
    if no_smaller and not is_deferred(frame):
        return frame, intr, circle.r
    h, w = frame.image.shape[:2]
    pad = 1.05 * circle.r + 4.0
    x0, y0 = max(0, int(math.floor(circle.x - pad))), max(0, int(math.floor(circle.y - pad)))
    x1, y1 = min(w, int(math.ceil(circle.x + pad)) + 1), min(h, int(math.ceil(circle.y + pad)) + 1)
    s = 1.0 if no_smaller else r_map / circle.r
    size = (max(1, round((x1 - x0) * s)), max(1, round((y1 - y0) * s)))
    sx, sy = size[0] / (x1 - x0), size[1] / (y1 - y0)
    image = linear_region(frame, y0, y1, x0, x1)
    if not no_smaller:
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    saturated = None
    if frame.saturated is not None:
        saturated = cv2.resize(frame.saturated[y0:y1, x0:x1].astype(np.uint8), size, interpolation=cv2.INTER_AREA) > 0
    k = np.array(intr.camera_matrix, dtype=np.float64)
    k[0, 0] *= sx
    k[1, 1] *= sy
    k[0, 1] *= sx
    k[0, 2] = (k[0, 2] - x0 + 0.5) * sx - 0.5
    k[1, 2] = (k[1, 2] - y0 + 0.5) * sy - 0.5
    small = Frame(
        image=np.ascontiguousarray(image),
        capture_time_s=frame.capture_time_s,
        index=frame.index,
        is_hdr=frame.is_hdr,
        saturated=saturated,
        exposure=frame.exposure,
    )
    return small, Intrinsics(k, intr.dist_coeffs, size[0], size[1]), circle.r * 0.5 * (sx + sy)
