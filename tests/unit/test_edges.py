"""Marker corners from fitted edges (gleam_node.pose.edges): unbiased where cornerSubPix is not."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from gleam_node.pose.edges import MAX_SHIFT_PX, refine_corners_by_edges
from gleam_node.pose.target import synthetic_target
from gleam_node.pose.tracking import PoseTracker
from gleam_node.synthetic import SyntheticCamera, SyntheticConfig


def _square_image(corners: np.ndarray, size: int, blur_sigma_px: float, ss: int = 12) -> np.ndarray:
    """Linear grey (size, size) float32: paper 0.8 with a dark convex quad, area-sampled ss x ss, then blurred."""
    # Sample points at pixel centre + (k + 0.5) / ss - 0.5: pixel (0, 0)'s centre is at (0, 0).
    offs = (np.arange(ss) + 0.5) / ss - 0.5
    ys = (np.arange(size)[:, None] + offs[None, :]).ravel()
    px, py = np.meshgrid(ys, ys)
    inside = np.ones(px.shape, bool)
    for k in range(4):
        (ax, ay), (bx, by) = corners[k], corners[(k + 1) % 4]
        inside &= (bx - ax) * (py - ay) - (by - ay) * (px - ax) >= 0  # clockwise on screen (y down)
    cover = inside.reshape(size, ss, size, ss).mean(axis=(1, 3)).astype(np.float32)
    img = 0.8 + cover * (0.03 - 0.8)
    return cv2.GaussianBlur(img, (0, 0), blur_sigma_px) if blur_sigma_px > 0 else img


def _subpix(img: np.ndarray, corners: np.ndarray) -> np.ndarray:
    u8 = np.clip(img / 0.8 * 255, 0, 255).astype(np.uint8)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)
    return cv2.cornerSubPix(u8, corners.astype(np.float32).reshape(-1, 1, 2), (5, 5), (-1, -1), crit).reshape(4, 2)


@pytest.mark.parametrize("angle_deg, blur", [(0.0, 0.0), (17.0, 0.7), (38.0, 1.2), (61.0, 0.5)])
def test_blurred_square_corners_within_hundredths_of_a_pixel(angle_deg, blur):
    a = math.radians(angle_deg)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    # A slightly perspective quad (not a square) around the image centre, about 90 px across.
    base = np.array([[-45.0, -42.0], [44.0, -46.0], [47.0, 43.0], [-43.0, 45.0]])
    truth = base @ rot.T + 80.3
    img = _square_image(truth, 160, blur)
    start = truth + np.array([[0.4, -0.3], [-0.3, -0.4], [-0.2, 0.5], [0.5, 0.2]])  # a detector's first guess
    refined = refine_corners_by_edges(img, start, cells=6)
    err = np.linalg.norm(refined - truth, axis=1)
    assert err.max() < 0.03, err
    if blur >= 0.7:  # the gradient-based refinement rounds blurred corners inward; the edges do not
        assert np.linalg.norm(_subpix(img, start) - truth, axis=1).mean() > 3 * err.mean()


def test_occluded_edge_never_moves_a_corner_far():
    truth = np.array([[30.0, 25.0], [120.0, 28.0], [118.0, 120.0], [27.0, 116.0]])
    img = _square_image(truth, 150, 0.8)
    cv2.circle(img, (75, 120), 30, 0.5, -1)  # something in front of the bottom edge
    refined = refine_corners_by_edges(img, truth + 0.3, cells=6)
    assert np.all(np.linalg.norm(refined - (truth + 0.3), axis=1) <= MAX_SHIFT_PX + 1e-6)
    assert np.linalg.norm(refined - truth, axis=1).max() < 0.45


def test_too_small_marker_keeps_its_corners():
    corners = np.array([[10.0, 10.0], [22.0, 10.0], [22.0, 22.0], [10.0, 22.0]])
    img = _square_image(corners, 40, 0.5)
    assert np.array_equal(refine_corners_by_edges(img, corners, cells=6), corners.astype(np.float32))


@pytest.mark.parametrize("options", ["ldr=0", "ldr=1"])
def test_tracker_puts_the_synthetic_ball_where_it_is(options):
    """Every demo azimuth: corners within 0.05 px and the ball centre within 0.3 mm (was 1.4 mm deep)."""
    target = synthetic_target()
    for azimuth in (0, 120, 240):
        cam = SyntheticCamera(SyntheticConfig.from_options(f"azimuth={azimuth},fps=0,{options}"))
        frame = cam.frame_at(0.0)
        rvec, tvec = frame.truth["rvec"], frame.truth["tvec"]
        pose = PoseTracker(target, cam.intrinsics).estimate(frame)
        assert pose.ok
        true_px = cv2.projectPoints(
            target.marker.object_points().astype(np.float64), rvec, tvec, cam.intrinsics.camera_matrix, None
        )[0].reshape(4, 2)
        assert np.abs(pose.corners_px - true_px).max() < 0.05
        ball_true = cv2.Rodrigues(rvec)[0] @ target.obj.centre_m + tvec
        ball_est = pose.rotation @ target.obj.centre_m + pose.tvec
        assert np.linalg.norm(ball_est - ball_true) < 3e-4


def test_distorted_lens_edges_are_fitted_undistorted():
    """Barrel distortion bends the marker's edges; the fit straightens them first."""
    from gleam_node.capture.intrinsics import Intrinsics
    from gleam_node.pose.edges import refine_corners_by_edges as refine

    cam = SyntheticCamera(SyntheticConfig.from_options("azimuth=120,fps=0,ldr=0,fov=75"))
    frame = cam.frame_at(0.0)
    k = cam.intrinsics.camera_matrix
    dist = np.array([-0.35, 0.12, 0.0, 0.0, 0.0])
    h, w = frame.image.shape[:2]
    # The distorted image: each distorted pixel shows the pinhole image at its undistorted position.
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    und = cv2.undistortPoints(np.stack([xs.ravel(), ys.ravel()], -1).reshape(-1, 1, 2), k, dist, P=k).reshape(h, w, 2)
    grey = cv2.cvtColor(frame.image, cv2.COLOR_RGB2GRAY)
    img = cv2.remap(grey, und[..., 0].astype(np.float32), und[..., 1].astype(np.float32), cv2.INTER_LINEAR)
    target = synthetic_target()
    truth = cv2.projectPoints(
        target.marker.object_points().astype(np.float64), frame.truth["rvec"], frame.truth["tvec"], k, dist
    )[0].reshape(4, 2)
    start = truth + 0.3
    with_lens = refine(img, start, 6, camera_matrix=k, dist_coeffs=dist)
    straight = refine(img, start, 6)
    assert np.linalg.norm(with_lens - truth, axis=1).max() < 0.05
    assert np.linalg.norm(straight - truth, axis=1).max() > 2 * np.linalg.norm(with_lens - truth, axis=1).max()
    # ... and through the tracker, with the lens in the intrinsics.
    intr = Intrinsics(k, dist, w, h)
    pose = PoseTracker(target, intr).estimate(np.ascontiguousarray(img))
    assert pose.ok and np.abs(pose.corners_px - truth).max() < 0.05
