"""ChArUco calibration from rendered board photos with a known (distorted) camera; markers for printing."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from gleam_node.pose.calibration import CalibrationError, calibrate_from_source
from gleam_node.capture.camera import CameraError
from gleam_node.capture.intrinsics import Intrinsics, load_intrinsics, save_intrinsics
from gleam_node.pose.markers import MarkerError, board_image, marker_image, write_board_png, write_marker_png
from gleam_node.pose.target import BoardSpec, aruco_dictionary

BOARD = BoardSpec("DICT_4X4_50", 5, 7, 0.04, 0.02)
TRUE = Intrinsics(
    np.array([[700.0, 0, 483.0], [0, 702.0, 355.0], [0, 0, 1]]), np.array([-0.18, 0.05, 0.0, 0.0, 0.0]), 960, 720
)


def _render_view(rvec, tvec) -> np.ndarray:
    """8-bit grey photo of the board through TRUE (with its distortion), board frame as OpenCV's."""
    img = BOARD.cv_board().generateImage((1000, 1400), marginSize=0, borderBits=1)
    rot = cv2.Rodrigues(rvec)[0]
    s = 0.2 / 1000
    a = np.array([[s, 0, 0.5 * s], [0, s, 0.5 * s], [0, 0, 1]])  # texel -> board point (OpenCV board frame)
    pin = cv2.warpPerspective(
        img,
        TRUE.camera_matrix @ np.column_stack([rot[:, 0], rot[:, 1], tvec]) @ a,
        (TRUE.width, TRUE.height),
        flags=cv2.INTER_AREA,
        borderValue=200,
    )
    # distort: each output pixel reads the pinhole image where its undistorted ray lands
    u, v = TRUE._undistortion_table()
    k = TRUE.camera_matrix
    map_x = (u * k[0, 0] + k[0, 2]).astype(np.float32)
    map_y = (v * k[1, 1] + k[1, 2]).astype(np.float32)
    return cv2.remap(pin, map_x, map_y, cv2.INTER_LINEAR, borderValue=200)


def _views(tmp_path, n):
    centre = np.array([0.1, 0.14, 0.0])
    rng = np.random.default_rng(5)
    paths = []
    for i in range(n):
        az = rng.uniform(0, 2 * np.pi)
        tilt = rng.uniform(0.1, 0.6)
        d = rng.uniform(0.45, 0.6)
        pos = centre + d * np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), -np.cos(tilt)])
        # OpenCV's board frame has z into the board, so the camera sits at negative z looking at +z.
        fwd = centre + rng.normal(0, 0.02, 3) - pos
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, [0, 1.0, 0])
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        rot = np.stack([right, down, fwd])
        rvec = cv2.Rodrigues(rot)[0].ravel()
        img = _render_view(rvec, -rot @ pos)
        path = tmp_path / f"view{i:02d}.png"
        cv2.imwrite(str(path), img)
        paths.append(path)
    return paths


def test_calibration_recovers_a_distorted_camera(tmp_path):
    _views(tmp_path, 12)
    intr, rms = calibrate_from_source(str(tmp_path / "view*.png"), BOARD)
    assert rms < 0.5
    assert (intr.width, intr.height) == (960, 720)
    np.testing.assert_allclose(intr.camera_matrix[[0, 1, 0, 1], [0, 1, 2, 2]], [700, 702, 483, 355], rtol=0.01)
    assert intr.dist_coeffs[0] == pytest.approx(-0.18, abs=0.03)
    save_intrinsics(tmp_path / "cam.yaml", intr, rms_px=rms)
    back = load_intrinsics(tmp_path / "cam.yaml")
    np.testing.assert_allclose(back.camera_matrix, intr.camera_matrix)


def test_too_few_views_and_bad_sources(tmp_path):
    _views(tmp_path, 2)
    with pytest.raises(CalibrationError) as info:
        calibrate_from_source(str(tmp_path), BOARD)
    assert "2 of 2" in str(info.value) and "\n" not in str(info.value)
    with pytest.raises(CameraError):
        calibrate_from_source(str(tmp_path / "nothing*.png"), BOARD)


def test_marker_png_detects_with_the_right_id(tmp_path):
    path = write_marker_png(tmp_path / "m.png", "DICT_4X4_50", 7, 240).path
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    assert img.shape == (240 + 2 * 40, 240 + 2 * 40)  # 6 cells of 40 px, one cell of white margin
    det = cv2.aruco.ArucoDetector(aruco_dictionary("DICT_4X4_50"))
    _, ids, _ = det.detectMarkers(img)
    assert ids is not None and ids.ravel().tolist() == [7]
    with pytest.raises(MarkerError, match="not in DICT_4X4_50"):
        marker_image("DICT_4X4_50", 50, 240)
    with pytest.raises(MarkerError, match="unknown ArUco dictionary"):
        marker_image("DICT_3X3_9", 0, 240)
    with pytest.raises(MarkerError, match="cannot write"):
        write_marker_png(tmp_path / "missing" / "m.png", "DICT_4X4_50", 0, 240)


def test_board_png(tmp_path):
    path = write_board_png(tmp_path / "b.png", BOARD, 1000)
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    corners, ids, _, _ = cv2.aruco.CharucoDetector(BOARD.cv_board()).detectBoard(img)
    assert ids is not None and len(ids) == (5 - 1) * (7 - 1)
    assert board_image(BOARD, 500).shape[1] == 500 + 100
