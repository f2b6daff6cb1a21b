"""Marker and board pose on synthetic frames (error < 1 degree), failures with reasons, static poses."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from gleam_node.capture.intrinsics import intrinsics_from_fov
from gleam_node.synthetic import SyntheticCamera, SyntheticConfig, look_at_pose
from gleam_node.pose.target import BoardSpec, MarkerSpec, synthetic_target
from gleam_node.pose.tracking import Pose, PoseTracker, estimate_pose, rotation_angle_deg


@pytest.mark.parametrize("width, height", [(640, 480), (1920, 1080)])
def test_marker_pose_error_below_one_degree(width, height):
    target = synthetic_target()
    worst_deg, worst_mm = 0.0, 0.0
    views = [(az, el) for az in (0, 45, 100, 170, 230, 300) for el in (20, 35, 50)]
    for az, el in views if width < 1000 else views[::3]:
        cam = SyntheticCamera(
            SyntheticConfig(
                width=width,
                height=height,
                azimuth_deg=az,
                elevation_deg=el,
                jitter_deg=2.0,
                noise=0.004,
                seed=az + el,
                ldr=True,
            )
        )
        frame = cam.frame_at(0.37)
        pose = estimate_pose(frame, target, cam.intrinsics)
        assert pose.ok, (az, el, pose.reason)
        assert pose.reprojection_error_px < 0.5
        worst_deg = max(worst_deg, rotation_angle_deg(pose.rvec, frame.truth["rvec"]))
        worst_mm = max(worst_mm, 1000 * np.linalg.norm(pose.camera_position_m - frame.truth["camera_position_m"]))
    assert worst_deg < 1.0
    assert worst_mm < 10.0


def test_hdr_frames_and_roi_tracking():
    target = synthetic_target()
    cam = SyntheticCamera(SyntheticConfig(ldr=False, orbit_deg_per_s=20.0, jitter_deg=1.0))
    tracker = PoseTracker(target, cam.intrinsics)
    for i in range(6):
        frame = cam.frame_at(i / 15.0)
        pose = tracker.estimate(frame.image)  # linear float RGB input
        assert pose.ok and rotation_angle_deg(pose.rvec, frame.truth["rvec"]) < 1.0
        assert tracker._last_corners is not None  # the next frame searches near it first


def test_no_marker_and_wrong_id_give_reasons():
    target = synthetic_target()
    blank = np.full((480, 640, 3), 0.3, np.float32)
    assert estimate_pose(blank, target, intrinsics_from_fov(60, 640, 480)).reason == "no_marker"
    cam = SyntheticCamera(SyntheticConfig())
    frame = cam.frame_at(0.0)
    other = replace(target, marker=MarkerSpec("DICT_4X4_50", 7, 0.1))
    pose = estimate_pose(frame, other, cam.intrinsics)
    assert not pose.ok and pose.reason == "no_marker"
    # marker seen but far too small to trust
    tiny = SyntheticCamera(SyntheticConfig(width=64, height=48))
    assert not estimate_pose(tiny.frame_at(0.0), target, tiny.intrinsics).ok


def test_static_pose_is_returned_as_is():
    target = replace(synthetic_target(), marker=None, static_pose=(np.array([0.1, 0.2, 0.3]), np.array([0, 0, 0.5])))
    pose = estimate_pose(np.zeros((10, 10), np.uint8), target, intrinsics_from_fov(60, 10, 10))
    assert pose.ok and pose.reason == "static"
    np.testing.assert_allclose(pose.rvec, [0.1, 0.2, 0.3])


def test_charuco_board_pose():
    board = BoardSpec("DICT_4X4_50", 5, 7, 0.04, 0.02)
    target = replace(synthetic_target(), marker=None, board=board)
    intr = intrinsics_from_fov(60, 1280, 960)
    img = board.cv_board().generateImage((1000, 1400), marginSize=0, borderBits=1)
    rvec, tvec = look_at_pose(np.array([0.15, -0.35, 0.45]), np.zeros(3))
    rot = cv2.Rodrigues(rvec)[0]
    # board image pixel (u, v) -> board point (u s, v s, 0) in OpenCV's board frame -> target frame
    s = 0.2 / 1000
    w, h = 0.2, 0.28
    a = np.array([[s, 0, -w / 2 + 0.5 * s], [0, -s, h / 2 - 0.5 * s], [0, 0, 1]])
    hom = intr.camera_matrix @ np.column_stack([rot[:, 0], rot[:, 1], tvec]) @ a
    big = cv2.warpPerspective(
        img,
        np.diag([4.0, 4.0, 1.0]) @ np.array([[1, 0, 0.375], [0, 1, 0.375], [0, 0, 1]]) @ hom,
        (4 * 1280, 4 * 960),
        flags=cv2.INTER_LINEAR,
        borderValue=128,
    )
    frame_img = cv2.resize(big, (1280, 960), interpolation=cv2.INTER_AREA)
    pose = estimate_pose(frame_img, target, intr)
    assert pose.ok, pose.reason
    assert rotation_angle_deg(pose.rvec, rvec) < 1.0
    assert np.linalg.norm(pose.tvec - tvec) < 0.005


def test_pose_camera_position():
    rvec, tvec = look_at_pose(np.array([0.3, 0.1, 0.4]))
    np.testing.assert_allclose(Pose(rvec, tvec, True).camera_position_m, [0.3, 0.1, 0.4], atol=1e-12)
