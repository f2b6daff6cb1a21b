"""Camera calibration from a ChArUco board seen in a video, a camera or a set of images.

``calibrate_from_source("shots/*.jpg", BoardSpec(...))`` detects the board in each frame, keeps
views with enough corners (spread over the sequence, at most ``max_views``), runs
``cv2.calibrateCamera`` and returns the intrinsics and the RMS reprojection error; ``save_intrinsics``
writes them in the OpenCV FileStorage layout that ``load_intrinsics`` (and OpenCV's own calibration
sample) reads.
"""

from __future__ import annotations

import logging
import time

import cv2
import numpy as np

from gleam_node.capture.camera import CameraDisconnected, open_camera
from gleam_node.capture.colour import linear_to_srgb
from gleam_node.capture.intrinsics import Intrinsics
from gleam_node.pose.target import BoardSpec

log = logging.getLogger(__name__)

MIN_VIEWS = 5


class CalibrationError(Exception):
    """Calibration could not be done (too few views, degenerate views); one-line message."""


def detect_board_points(gray: np.ndarray, board: BoardSpec, detector=None, *, min_corners: int = 8):
    """ChArUco corners of one grey uint8 image: (object points (N, 3) float32, image points (N, 2)) or None."""
    det = detector or cv2.aruco.CharucoDetector(board.cv_board())
    corners, ids, _, _ = det.detectBoard(gray)
    if ids is None or len(ids) < min_corners:
        return None
    cv_board = det.getBoard()
    obj = np.asarray(cv_board.getChessboardCorners(), dtype=np.float32)[ids.ravel()]
    # Collinear corners give no constraint on the focal length; OpenCV errors out on them.
    if cv_board.checkCharucoCornersCollinear(ids):
        return None
    return obj.reshape(-1, 3), corners.reshape(-1, 2).astype(np.float32)


def calibrate_views(
    object_points: list[np.ndarray], image_points: list[np.ndarray], size: tuple[int, int], *, fix_k3: bool = True
) -> tuple[Intrinsics, float]:
    """cv2.calibrateCamera over views; returns (Intrinsics, rms reprojection error in px)."""
    if len(object_points) < MIN_VIEWS:
        raise CalibrationError(f"only {len(object_points)} usable board views; need at least {MIN_VIEWS}")
    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    try:
        rms, k, d, _, _ = cv2.calibrateCamera(object_points, image_points, size, None, None, flags=flags)
    except cv2.error as exc:
        raise CalibrationError(f"cv2.calibrateCamera failed: {str(exc).strip().splitlines()[-1]}") from None
    if not np.all(np.isfinite(k)) or not np.all(np.isfinite(d)):
        raise CalibrationError("calibration diverged (views too similar?)")
    return Intrinsics(k, d.reshape(-1), size[0], size[1]), float(rms)


def calibrate_from_source(
    source_spec: str,
    board: BoardSpec,
    *,
    max_views: int = 40,
    min_corners: int = 8,
    min_interval_s: float = 0.5,
    timeout_s: float = 120.0,
    max_frames: int = 5000,
    fix_k3: bool = True,
) -> tuple[Intrinsics, float]:
    """Calibrate from a camera source spec (webcam, video, images, folder, glob).

    Finite sources are read to the end and max_views views spread evenly over them are used; live
    sources collect views at least ``min_interval_s`` apart until max_views or ``timeout_s``.
    Raises CameraError for a bad source and CalibrationError when there are too few good views.
    """
    source = open_camera(source_spec)
    detector = cv2.aruco.CharucoDetector(board.cv_board())
    views: list[tuple[np.ndarray, np.ndarray]] = []
    size = None
    deadline = time.monotonic() + timeout_s
    last_view_s = -1e9
    frames = 0
    try:
        while frames < max_frames and time.monotonic() < deadline:
            try:
                frame = source.read()
            except CameraDisconnected as exc:
                log.warning("%s", exc)
                continue
            if frame is None:
                break
            frames += 1
            gray = frame.gray if frame.gray is not None else _gray_from_linear(frame.image)
            if size is None:
                size = (gray.shape[1], gray.shape[0])
            elif (gray.shape[1], gray.shape[0]) != size:
                raise CalibrationError(
                    f"{source_spec}: frame {frame.index} is {gray.shape[1]}x{gray.shape[0]}, "
                    f"earlier frames {size[0]}x{size[1]}"
                )
            if source.is_live and frame.capture_time_s - last_view_s < min_interval_s:
                continue
            pts = detect_board_points(gray, board, detector, min_corners=min_corners)
            if pts is None:
                continue
            views.append(pts)
            last_view_s = frame.capture_time_s
            if source.is_live and len(views) >= max_views:
                break
    finally:
        source.close()
    if size is None:
        raise CalibrationError(f"{source_spec}: no frames")
    if len(views) > max_views:
        pick = np.linspace(0, len(views) - 1, max_views).round().astype(int)
        views = [views[i] for i in pick]
    log.info("calibrating from %d views of %d frames", len(views), frames)
    if len(views) < MIN_VIEWS:
        raise CalibrationError(f"{source_spec}: board found in only {len(views)} of {frames} frames; need {MIN_VIEWS}")
    return calibrate_views([v[0] for v in views], [v[1] for v in views], size, fix_k3=fix_k3)


def _gray_from_linear(image: np.ndarray) -> np.ndarray:
    lum = cv2.cvtColor(np.asarray(image, dtype=np.float32), cv2.COLOR_RGB2GRAY)
    scale = float(np.percentile(lum[::8, ::8], 98)) or 1.0
    x = np.clip(lum / scale, 0.0, 1.0)
    return (linear_to_srgb(x) * 255.0 + 0.5).astype(np.uint8)
