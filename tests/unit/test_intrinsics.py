"""Intrinsics files (OpenCV FileStorage), the FOV fallback, scaling and distorted pixel rays."""

from __future__ import annotations

import pathlib

import cv2
import numpy as np
import pytest

from gleam_node.capture.intrinsics import (
    Intrinsics,
    IntrinsicsError,
    intrinsics_from_fov,
    load_intrinsics,
    save_intrinsics,
)

EXAMPLE = pathlib.Path(__file__).resolve().parents[2] / "gleam_node" / "examples" / "intrinsics-webcam-640x480.yaml"


def test_example_file_loads():
    intr = load_intrinsics(EXAMPLE)
    assert (intr.width, intr.height) == (640, 480)
    assert intr.camera_matrix[0, 0] == pytest.approx(610.5)
    assert intr.dist_coeffs.shape == (5,) and intr.has_distortion


@pytest.mark.parametrize("suffix", [".yaml", ".json", ".xml"])
def test_save_load_round_trip(tmp_path, suffix):
    k = np.array([[800.0, 0, 639.5], [0, 805.0, 359.5], [0, 0, 1]])
    intr = Intrinsics(k, np.array([-0.1, 0.05, 0.001, -0.002, 0.0]), 1280, 720)
    path = tmp_path / f"cam{suffix}"
    save_intrinsics(path, intr, rms_px=0.4)
    back = load_intrinsics(path)
    np.testing.assert_allclose(back.camera_matrix, k)
    np.testing.assert_allclose(back.dist_coeffs, intr.dist_coeffs)
    assert (back.width, back.height) == (1280, 720)
    # OpenCV's own reader sees the names its calibration sample writes.
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    assert fs.getNode("camera_matrix").mat().shape == (3, 3)
    assert fs.getNode("distortion_coefficients").mat().size == 5
    fs.release()


def _one_line(exc: BaseException, *needles: str) -> None:
    msg = str(exc)
    assert "\n" not in msg
    for needle in needles:
        assert needle in msg, msg


@pytest.mark.parametrize(
    "body, field",
    [
        ("%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\n", "camera_matrix"),
        (
            "%YAML:1.0\n---\ncamera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [1,0,0,0,1,0,0,0,1]\n",
            "distortion_coefficients",
        ),
        (
            "%YAML:1.0\n---\ncamera_matrix: !!opencv-matrix\n   rows: 2\n   cols: 2\n   dt: d\n   data: [1,0,0,1]\n"
            "distortion_coefficients: [0,0,0,0]\n",
            "camera_matrix",
        ),
        (
            "%YAML:1.0\n---\ncamera_matrix: [500,0,320,0,500,240,0,0,1]\ndistortion_coefficients: [0.1,0.2,0.3]\n"
            "image_width: 640\nimage_height: 480\n",
            "distortion_coefficients",
        ),
        (
            "%YAML:1.0\n---\ncamera_matrix: [-5,0,320,0,500,240,0,0,1]\ndistortion_coefficients: [0,0,0,0,0]\n"
            "image_width: 640\nimage_height: 480\n",
            "camera_matrix",
        ),
        ("%YAML:1.0\n---\ncamera_matrix: [1, 2\n", "FileStorage"),
    ],
)
def test_bad_files_name_file_and_field(tmp_path, body, field):
    path = tmp_path / "bad.yaml"
    path.write_text(body)
    with pytest.raises(IntrinsicsError) as info:
        load_intrinsics(path)
    _one_line(info.value, "bad.yaml", field)


def test_missing_file():
    with pytest.raises(IntrinsicsError) as info:
        load_intrinsics("/nonexistent/cam.yaml")
    _one_line(info.value, "cam.yaml", "not found")


def test_fov_intrinsics_and_errors():
    intr = intrinsics_from_fov(60.0, 640, 480)
    assert intr.fov_deg[0] == pytest.approx(60.0)
    assert not intr.has_distortion
    with pytest.raises(IntrinsicsError, match="fov"):
        intrinsics_from_fov(0.0, 640, 480)


def test_for_size_scales_and_checks_aspect():
    intr = intrinsics_from_fov(60.0, 640, 480)
    big = intr.for_size(1280, 960)
    assert big.fov_deg[0] == pytest.approx(60.0)
    # the image centre stays the image centre
    assert big.camera_matrix[0, 2] == pytest.approx((1280 - 1) / 2)
    assert intr.for_size(640, 480) is intr
    with pytest.raises(IntrinsicsError, match="aspect"):
        intr.for_size(1280, 720)


def test_distorted_pixel_rays_reproject_to_their_pixels():
    intr = load_intrinsics(EXAMPLE)
    rng = np.random.default_rng(0)
    xs = rng.integers(0, intr.width, 500)
    ys = rng.integers(0, intr.height, 500)
    rays = intr.pixel_rays(xs, ys, np.float64)
    assert np.allclose(np.linalg.norm(rays, axis=1), 1.0)
    proj, _ = cv2.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), intr.camera_matrix, intr.dist_coeffs)
    err = np.linalg.norm(proj.reshape(-1, 2) - np.stack([xs, ys], 1), axis=1)
    assert err.max() < 0.01
    # and distortion matters: the pinhole rays would land pixels away near the corners
    pin = Intrinsics(intr.camera_matrix, np.zeros(5), intr.width, intr.height)
    ang = np.degrees(np.arccos(np.clip(np.sum(pin.pixel_rays(xs, ys, np.float64) * rays, 1), -1, 1)))
    assert ang.max() > 0.5


def test_strong_wide_angle_distortion_still_reprojects_in_the_corners():
    # A 100 degree lens with heavy barrel distortion: OpenCV's default 5 iterations leave the corners
    # hundreds of pixels off; the rays must land back on their pixels everywhere.
    w, h = 1280, 960
    f = (w / 2) / np.tan(np.radians(50))
    intr = Intrinsics(np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]]), np.array([-0.3, 0.08, 0, 0, 0]), w, h)
    ys, xs = (a.ravel() for a in np.mgrid[0:h:16, 0:w:16])
    rays = intr.pixel_rays(xs, ys, np.float64)
    proj, _ = cv2.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), intr.camera_matrix, intr.dist_coeffs)
    err = np.linalg.norm(proj.reshape(-1, 2) - np.stack([xs, ys], 1), axis=1)
    assert err.max() < 0.05, f"worst reprojection {err.max():.2f} px"
