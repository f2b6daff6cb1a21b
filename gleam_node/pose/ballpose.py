"""A camera-frame target from a ball's image circle: no marker, no size, no pose file.

A mirror sphere's reflection directions depend only on the cone of camera rays that graze it (its
image circle and the intrinsics), not on its size: scaling the sphere and its distance together
leaves every pixel's ray, hit normal and reflection unchanged. So the ball becomes a unit sphere
(``radius_m = 1``, the unit is arbitrary) on the ray through its centre, at the distance where its
silhouette is the seen one, with the identity pose: the target frame *is* the camera frame (OpenCV:
x right, y down, z forward), and the existing sampler does the rest.

The silhouette cone is fitted to the sub-pixel edge points (undistorted to unit rays v_i): a cone
with unit axis a and half angle b satisfies a . v_i = cos b, linear in a / cos b. A given circle
is turned into rim points first. With no intrinsics at all, a ball that fills a crop is seen
(near) orthographically: ``orthographic_intrinsics`` makes a camera with a focal length so long
that the ball subtends ``ORTHO_HALF_ANGLE_DEG``.
"""

from __future__ import annotations

import math
import re

import numpy as np

from gleam_node.capture.intrinsics import Intrinsics
from gleam_node.pose.ballfinder import BallCircle
from gleam_node.pose.target import SphereObject, Target
from gleam_node.pose.tracking import Pose

CAMERA_FRAME = "camera"
BALL_REFLECTANCE = (1.0, 1.0, 1.0)  # unmeasured: the map is the ball's reflection as seen
ORTHO_HALF_ANGLE_DEG = 0.1  # a near-orthographic view: reflection directions within ~0.2 deg of exact
FILLS_FRAME_FRACTION = 0.6  # the ball's diameter / the frame's short side above which it "fills" a crop
MIN_FACE_SIZE, MAX_FACE_SIZE = 16, 512


def ball_target_id(node_id: str) -> str:
    """A target id private to this node: camera-frame maps of two cameras do not align."""
    return re.sub(r"[^A-Za-z0-9_.-]", "-", f"ball-{node_id}")[:64]


def rim_points(x: float, y: float, r: float, n: int = 72) -> np.ndarray:
    """(n, 2) float64 points on the circle (x, y, r)."""
    a = np.arange(n) * (2 * math.pi / n)
    return np.stack([x + r * np.cos(a), y + r * np.sin(a)], axis=1)


def fit_cone(points_px: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, float]:
    """(unit axis (3,), half angle rad) of the cone of camera rays through silhouette points (N, 2)."""
    pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    if pts.shape[0] < 3:
        raise ValueError("fit_cone: need at least 3 silhouette points")
    uv = intr.undistort_points(pts)
    rays = np.concatenate([uv, np.ones((uv.shape[0], 1))], axis=1)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    sol, *_ = np.linalg.lstsq(rays, np.ones(rays.shape[0]), rcond=None)
    norm = float(np.linalg.norm(sol))
    axis = sol / norm
    if axis[2] <= 0:
        raise ValueError("fit_cone: the ball's centre is behind the camera")
    return axis, math.acos(min(1.0 / norm, 1.0))


def ball_centre_camera(circle: BallCircle, intr: Intrinsics) -> np.ndarray:
    """Camera-frame centre (3,) of a unit sphere whose silhouette is the ball's (edge points or circle)."""
    pts = (
        circle.edge_points
        if circle.edge_points is not None and len(circle.edge_points) >= 24
        else rim_points(circle.x, circle.y, circle.r)
    )
    axis, half = fit_cone(pts, intr)
    return axis / math.sin(max(half, 1e-9))


def camera_target(
    circle: BallCircle, intr: Intrinsics, *, target_id: str, reflectance=BALL_REFLECTANCE
) -> tuple[Target, Pose]:
    """(Target with a unit SphereObject in the camera frame, identity Pose) for ``sample_frame``."""
    centre = ball_centre_camera(circle, intr)
    target = Target(
        target_id=target_id,
        marker=None,
        board=None,
        static_pose=(np.zeros(3), np.zeros(3)),
        obj=SphereObject(1.0, centre),
        reflectance=np.asarray(reflectance, dtype=np.float32),
        source="ball",
    )
    return target, Pose(np.zeros(3), np.zeros(3), True, "ball", 0.0)


def fills_frame(circle: BallCircle, width: int, height: int) -> bool:
    """Whether the ball fills a crop (so that, without intrinsics, it may be taken as orthographic)."""
    return 2.0 * circle.r >= FILLS_FRAME_FRACTION * min(width, height)


def orthographic_intrinsics(
    circle: BallCircle, width: int, height: int, half_angle_deg: float = ORTHO_HALF_ANGLE_DEG
) -> Intrinsics:
    """A long-focus pinhole centred on the ball so that it subtends ``half_angle_deg`` (near-orthographic)."""
    f = circle.r / math.tan(math.radians(half_angle_deg))
    k = np.array([[f, 0.0, circle.x], [0.0, f, circle.y], [0.0, 0.0, 1.0]])
    return Intrinsics(k, np.zeros(5), width, height)


def still_face_size(radius_px: float) -> int:
    """Cube face size whose texels match the ball's pixels at its centre (2 / r rad per pixel there).

    A face spans pi / 2 over R texels, so R = pi r / 4, in steps of 8, within [16, 512].
    """
    size = int(round(math.pi * radius_px / 4.0 / 8.0)) * 8
    return int(np.clip(size, MIN_FACE_SIZE, MAX_FACE_SIZE))
