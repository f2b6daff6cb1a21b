"""A mirror ball photographed by a pinhole camera: a known environment rendered as a real rig sees it.

For tests and benches (and anyone checking gleam against a real light probe): the environment is
given as cube-map faces in the target frame (``envmaps.load_environment``) or as a function of
direction; the ball sits at the target origin on a static rig (no marker: the pose is known), the
camera looks at it from ``view_direction`` at ``distance_m``, with the focal length that makes the
ball ``ball_radius_px`` pixels in radius. Every ball pixel is the environment along the exact
mirror reflection of the ray through its centre (independent of gleam's sampler: plain numpy),
times the ball's reflectance. ``ldr=True`` gives an 8-bit sRGB frame (values above 1 clip, like a
webcam) with its saturation mask; otherwise a linear float HDR frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from collections.abc import Callable

import cv2
import numpy as np

from gleam_node.capture.frame import Frame, frame_from_rgb8
from gleam_node.capture.intrinsics import Intrinsics
from gleam_node.mapping import cubemap
from gleam_node.pose.target import SphereObject, Target
from gleam_node.pose.tracking import Pose


@dataclass(frozen=True, eq=False)
class MirrorBallShot:
    """One rendered photo: the frame, the rig (target, pose, intrinsics) and the ground truth."""

    frame: Frame
    pose: Pose
    target: Target
    intrinsics: Intrinsics
    radiance: Callable[[np.ndarray], np.ndarray]  # (N, 3) unit target-frame directions -> (N, 3) linear RGB

    def truth_faces(self, face_size: int, supersample: int = 4) -> np.ndarray:
        """Ground-truth faces (6, R, R, 3) float32: each texel the mean over ss x ss directions."""
        n = face_size * supersample
        d = cubemap.face_texel_directions(n).reshape(-1, 3).astype(np.float64)
        v = self.radiance(d).reshape(6, face_size, supersample, face_size, supersample, 3)
        return v.mean(axis=(2, 4)).astype(np.float32)


def faces_radiance(faces: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """The bilinear lookup of cube-map faces as a radiance function."""
    f = np.asarray(faces, dtype=np.float32)
    return lambda d: cubemap.sample_cubemap(f, d)


def _look_at(camera_position: np.ndarray) -> np.ndarray:
    """Rows: camera x (right), y (down), z (forward) in the target frame, looking at the origin."""
    forward = -camera_position / np.linalg.norm(camera_position)
    up = np.array([0.0, 0.0, 1.0]) if abs(forward[2]) < 0.95 else np.array([0.0, 1.0, 0.0])
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return np.stack([right, down, forward])


def render_mirror_ball(
    environment: np.ndarray | Callable[[np.ndarray], np.ndarray],
    *,
    size_px: int = 1024,
    ball_radius_px: float = 175.0,
    radius_m: float = 0.05,
    distance_m: float = 0.5,
    view_direction=(1.0, 0.3, 0.4),
    reflectance: float = 0.9,
    exposure: float = 1.0,
    ldr: bool = False,
    capture_time_s: float = 0.0,
    index: int = 0,
) -> MirrorBallShot:
    """Render the ball (see the module docstring). environment: faces (6, R, R, 3) or a function."""
    radiance = environment if callable(environment) else faces_radiance(environment)
    v = np.asarray(view_direction, dtype=np.float64)
    position = distance_m * v / np.linalg.norm(v)
    rot = _look_at(position)
    tvec = -rot @ position
    half = math.asin(radius_m / distance_m)
    f = ball_radius_px / math.tan(half)
    c = (size_px - 1) / 2.0
    intr = Intrinsics(np.array([[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]]), np.zeros(5), size_px, size_px)
    image = np.zeros((size_px, size_px, 3), np.float32)
    r = int(math.ceil(ball_radius_px * 1.05)) + 2
    lo, hi = max(int(c) - r, 0), min(int(c) + r + 2, size_px)
    ys, xs = np.mgrid[lo:hi, lo:hi]
    xs, ys = xs.ravel(), ys.ravel()
    rays = np.stack([(xs - c) / f, (ys - c) / f, np.ones(xs.shape)], axis=1)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    centre = rot @ np.zeros(3) + tvec
    b = rays @ centre
    disc = b * b - (centre @ centre - radius_m**2)
    hit = disc > 0
    t = b - np.sqrt(np.where(hit, disc, 0.0))
    normal = (rays * t[:, None] - centre) / radius_m
    refl = rays - 2.0 * np.sum(rays * normal, axis=1, keepdims=True) * normal
    d = (refl @ rot)[hit]
    image[ys[hit], xs[hit]] = radiance(d / np.linalg.norm(d, axis=1, keepdims=True)) * (reflectance * exposure)
    if ldr:
        from gleam_node.capture.colour import linear_to_srgb

        rgb8 = np.clip(np.round(linear_to_srgb(np.clip(image, 0.0, 1.0)) * 255.0), 0, 255).astype(np.uint8)
        frame = frame_from_rgb8(rgb8, capture_time_s=capture_time_s, index=index)
    else:
        frame = Frame(image, capture_time_s, index, True)
    rvec = cv2.Rodrigues(rot)[0].reshape(3)
    target = Target(
        "mirror-ball",
        None,
        None,
        (rvec, tvec),
        SphereObject(radius_m, np.zeros(3)),
        np.full(3, reflectance, np.float32),
        "render_mirror_ball",
    )
    pose = Pose(rvec, tvec, True, "static", 0.0)
    scaled = radiance if exposure == 1.0 else (lambda dd: radiance(dd) * exposure)
    return MirrorBallShot(frame, pose, target, intr, scaled)


def log_luminance_correlation(estimate: np.ndarray, truth: np.ndarray) -> float:
    """Pearson correlation of ln(luminance + eps) between faces, weighted by texel solid angle
    (eps = 1e-3 x the truth's mean luminance, as ``outputs.metrics`` floors its log errors)."""
    from gleam_node.mapping.lighting import luminance

    e, t = (np.asarray(x, dtype=np.float64) for x in (estimate, truth))
    w = cubemap.texel_solid_angles(t.shape[1]).reshape(-1)
    le, lt = luminance(e.reshape(-1, 3)), luminance(t.reshape(-1, 3))
    eps = 1e-3 * float((lt * w).sum() / w.sum())
    a, b = np.log(np.maximum(le, 0.0) + eps), np.log(np.maximum(lt, 0.0) + eps)
    w = w / w.sum()
    a, b = a - (a * w).sum(), b - (b * w).sum()
    return float((a * b * w).sum() / math.sqrt((a * a * w).sum() * (b * b * w).sum()))
