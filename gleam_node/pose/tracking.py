"""Target pose from a camera frame: ArUco marker (IPPE square), ChArUco board, or a static pose.

Detection runs on a grey 8-bit image. Large frames are searched at reduced size (at most
``detect_max_width_px`` wide) and the corners are then refined with ``cv2.cornerSubPix`` on the full
frame, so the pose keeps full-resolution accuracy at a fraction of the detection cost. Marker corners
are then placed where the square's four fitted edge lines meet (gleam_node.pose.edges), on the
frame's linear grey: the gradient-based corner refinement alone sits 0.1–0.3 px inside a blurred
square, which put the synthetic ball 1.4 mm too deep. A ``PoseTracker`` also remembers where the
marker was and searches a region around it first.

A frame without a confident pose gives ``Pose(ok=False, reason=...)``; reasons are short snake_case
codes the stats count: "no_marker", "too_small", "reprojection", "behind_camera", "too_few_corners",
"pnp_failed".
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

import cv2
import numpy as np

from gleam_node.capture.colour import srgb_to_linear
from gleam_node.capture.intrinsics import Intrinsics
from gleam_node.pose.edges import refine_corners_by_edges
from gleam_node.pose.target import BoardSpec, MarkerSpec, Target, aruco_dictionary

log = logging.getLogger(__name__)

DETECT_MAX_WIDTH_PX = 960
MIN_MARKER_SIDE_PX = 12.0
MAX_REPROJECTION_ERROR_PX = 2.0
TRACK_MARKER_SIDE_PX = 120.0


@dataclass(frozen=True, eq=False)
class Pose:
    """Target pose in the camera: x_camera = R(rvec) x_target + tvec (metres); ok=False: unusable."""

    rvec: np.ndarray  # (3,) float64
    tvec: np.ndarray  # (3,) float64
    ok: bool
    reason: str = ""
    reprojection_error_px: float = float("nan")
    corners_px: np.ndarray | None = None  # (N, 2) float32 image points used (marker corners)

    @property
    def rotation(self) -> np.ndarray:
        return cv2.Rodrigues(np.asarray(self.rvec, dtype=np.float64))[0]

    @property
    def camera_position_m(self) -> np.ndarray:
        """Camera centre (3,) in the target frame."""
        return -self.rotation.T @ np.asarray(self.tvec, dtype=np.float64)

    @staticmethod
    def failed(reason: str) -> Pose:
        return Pose(np.zeros(3), np.zeros(3), False, reason)


def rotation_angle_deg(rvec_a: np.ndarray, rvec_b: np.ndarray) -> float:
    """Angle in degrees of the rotation between two rvecs."""
    ra = cv2.Rodrigues(np.asarray(rvec_a, dtype=np.float64))[0]
    rb = cv2.Rodrigues(np.asarray(rvec_b, dtype=np.float64))[0]
    cos = (np.trace(ra.T @ rb) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def detection_image(image) -> np.ndarray:
    """Grey uint8 (H, W) for detection from a Frame, an 8-bit grey/RGB image or a linear float RGB image."""
    # Detection runs on *linear* grey: a pixel half covered by black ink is then half as bright, so
    # sub-pixel corners sit on the true edge. On sRGB-encoded grey, edge pixels look too bright, the
    # black square shrinks by ~0.3 px and the pose comes out ~0.5 % too far away.
    gray, srgb = _gray_for_detection(image)
    return cv2.LUT(gray, _SRGB8_TO_LINEAR8) if srgb else gray


def _gray_for_detection(image) -> tuple[np.ndarray, bool]:
    """(grey uint8 image, whether it is still sRGB-encoded): linearising only the searched region is cheaper."""
    gray = getattr(image, "gray", None)
    if gray is not None:
        return gray, True
    img = getattr(image, "image", image)
    img = np.asarray(img)
    if img.dtype == np.uint8:
        return (img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)), True
    lum = img if img.ndim == 2 else cv2.cvtColor(img.astype(np.float32, copy=False), cv2.COLOR_RGB2GRAY)
    # Linear (possibly HDR) input: scale so that the bright paper is near white.
    sample = lum[:: max(1, lum.shape[0] // 64), :: max(1, lum.shape[1] // 64)]
    scale = float(np.percentile(sample, 98)) or 1.0
    return cv2.convertScaleAbs(lum, alpha=255.0 / scale), False


def _detector_parameters() -> cv2.aruco.DetectorParameters:
    params = cv2.aruco.DetectorParameters()
    # Sub-pixel corners are what keeps single-marker pose error under a degree.
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return params


def _srgb8_to_linear8() -> np.ndarray:
    x = np.arange(256) / 255.0
    lin = srgb_to_linear(x)
    return np.round(lin * 255.0).astype(np.uint8)


_SRGB8_TO_LINEAR8 = _srgb8_to_linear8()
_SRGB8_TO_LINEAR_F = srgb_to_linear(np.arange(256) / 255.0).astype(np.float32)


def _linear_gray_crop(image, gray: np.ndarray, srgb: bool, roi: tuple[int, int, int, int]) -> np.ndarray:
    """Linear float32 grey of roi (x0, y0, x1, y1): the frame's own linear image where it has one."""
    x0, y0, x1, y1 = roi
    img = np.asarray(getattr(image, "image", image))
    if img.dtype != np.uint8 and img.shape[:2] == gray.shape[:2]:
        crop = img[y0:y1, x0:x1].astype(np.float32, copy=False)
        return crop if crop.ndim == 2 else cv2.cvtColor(crop, cv2.COLOR_RGB2GRAY)
    crop = gray[y0:y1, x0:x1]
    return _SRGB8_TO_LINEAR_F[crop] if srgb else crop.astype(np.float32)


def _refine_on_edges(
    image, gray: np.ndarray, srgb: bool, corners: np.ndarray, spec: MarkerSpec, intr: Intrinsics
) -> np.ndarray:
    """Corners moved to the intersections of the marker's fitted outer edges (module docstring)."""
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    pad = 0.2 * float((hi - lo).max()) + 12  # the edge profiles reach a cell beyond the square
    h, w = gray.shape[:2]
    roi = (
        int(max(lo[0] - pad, 0)),
        int(max(lo[1] - pad, 0)),
        int(min(hi[0] + pad + 1, w)),
        int(min(hi[1] + pad + 1, h)),
    )
    crop = _linear_gray_crop(image, gray, srgb, roi)
    offset = np.array(roi[:2], np.float32)
    cells = int(aruco_dictionary(spec.dictionary).markerSize) + 2  # bits plus the 1-bit black border
    return (
        refine_corners_by_edges(
            crop,
            corners - offset,
            cells,
            camera_matrix=intr.camera_matrix,
            dist_coeffs=intr.dist_coeffs,
            offset_px=offset,
        )
        + offset
    )


_DETECTORS: dict = {}
_DETECTORS_LOCK = threading.Lock()


def _aruco_detector(dictionary: str) -> cv2.aruco.ArucoDetector:
    key = (threading.get_ident(), dictionary)  # detectors are not documented as thread-safe
    with _DETECTORS_LOCK:
        det = _DETECTORS.get(key)
        if det is None:
            det = _DETECTORS[key] = cv2.aruco.ArucoDetector(aruco_dictionary(dictionary), _detector_parameters())
        return det


def _detect_marker(
    gray: np.ndarray,
    spec: MarkerSpec,
    roi: tuple[int, int, int, int] | None,
    detect_max_width_px: int,
    scale: float = 1.0,
    srgb: bool = False,
) -> np.ndarray | None:
    """Corners (4, 2) float32 of marker spec.marker_id in full-frame pixels, or None.

    The region is searched at ``scale`` (or smaller, to fit detect_max_width_px); corners found at
    reduced size are refined on the full-resolution region.
    """
    det = _aruco_detector(spec.dictionary)
    x0, y0 = 0, 0
    region = gray
    if roi is not None:
        x0, y0, x1, y1 = roi
        region = gray[y0:y1, x0:x1]
    if srgb:
        region = cv2.LUT(region, _SRGB8_TO_LINEAR8)
    scale = min(scale, detect_max_width_px / region.shape[1], 1.0)
    if scale < 0.95:
        small = cv2.resize(region, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        scale_x, scale_y = small.shape[1] / region.shape[1], small.shape[0] / region.shape[0]
    else:
        scale, small = 1.0, region
    corners, ids, _ = det.detectMarkers(small)
    if ids is None:
        return None
    best = None
    for c, i in zip(corners, ids.ravel()):
        if int(i) != spec.marker_id:
            continue
        c = c.reshape(4, 2)
        area = cv2.contourArea(c)
        if best is None or area > best[0]:
            best = (area, c)
    if best is None:
        return None
    c = best[1].astype(np.float32)
    if scale != 1.0:
        # Map corner positions (pixel-centre convention) back to full resolution, then refine there.
        c = (c + 0.5) / np.array([scale_x, scale_y], np.float32) - 0.5
        side = float(np.min(np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1)))
        win = int(np.clip(side / 12.0, 2, 2.0 / scale + 3))
        criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)
        c = cv2.cornerSubPix(region, c.reshape(-1, 1, 2), (win, win), (-1, -1), criteria).reshape(4, 2)
    c[:, 0] += x0
    c[:, 1] += y0
    return c


def _solve_marker(corners: np.ndarray, spec: MarkerSpec, intr: Intrinsics, max_reprojection_px: float) -> Pose:
    side_px = float(np.min(np.linalg.norm(corners - np.roll(corners, 1, axis=0), axis=1)))
    if side_px < MIN_MARKER_SIDE_PX:
        return Pose.failed("too_small")
    obj = spec.object_points()
    try:
        n, rvecs, tvecs, errs = cv2.solvePnPGeneric(
            obj, corners.reshape(-1, 1, 2), intr.camera_matrix, intr.dist_coeffs, flags=cv2.SOLVEPNP_IPPE_SQUARE
        )
    except cv2.error:
        return Pose.failed("pnp_failed")
    candidates = [
        (float(e), r.reshape(3), t.reshape(3))
        for e, r, t in zip(np.asarray(errs).ravel(), rvecs[:n], tvecs[:n])
        if np.isfinite(e) and np.all(np.isfinite(r)) and np.all(np.isfinite(t))
    ]
    if not candidates:
        # IPPE_SQUARE returns NaN for some exactly symmetric views; the general IPPE solver does not.
        try:
            n, rvecs, tvecs, errs = cv2.solvePnPGeneric(
                obj, corners.reshape(-1, 1, 2), intr.camera_matrix, intr.dist_coeffs, flags=cv2.SOLVEPNP_IPPE
            )
        except cv2.error:
            return Pose.failed("pnp_failed")
        candidates = [
            (float(e), r.reshape(3), t.reshape(3))
            for e, r, t in zip(np.asarray(errs).ravel(), rvecs[:n], tvecs[:n])
            if np.isfinite(e) and np.all(np.isfinite(r)) and np.all(np.isfinite(t))
        ]
    if not candidates:
        return Pose.failed("pnp_failed")
    err, rvec, tvec = min(candidates, key=lambda c: c[0])
    if tvec[2] <= 0:
        return Pose(rvec, tvec, False, "behind_camera", err, corners)
    if err > max_reprojection_px:
        return Pose(rvec, tvec, False, "reprojection", err, corners)
    return Pose(rvec.astype(np.float64), tvec.astype(np.float64), True, "marker", err, corners)


def _solve_board(gray: np.ndarray, board: BoardSpec, intr: Intrinsics, max_reprojection_px: float) -> Pose:
    det = _charuco_detector(board)
    ch_corners, ch_ids, _, _ = det.detectBoard(gray)
    if ch_ids is None or len(ch_ids) < 6:
        return Pose.failed("too_few_corners" if ch_ids is not None else "no_marker")
    obj = board.to_target_frame(np.asarray(det.getBoard().getChessboardCorners())[ch_ids.ravel()])
    img = ch_corners.reshape(-1, 2).astype(np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, img, intr.camera_matrix, intr.dist_coeffs, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return Pose.failed("pnp_failed")
    proj, _ = cv2.projectPoints(obj, rvec, tvec, intr.camera_matrix, intr.dist_coeffs)
    err = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
    rvec, tvec = rvec.reshape(3), tvec.reshape(3)
    if tvec[2] <= 0:
        return Pose(rvec, tvec, False, "behind_camera", err)
    if err > max_reprojection_px:
        return Pose(rvec, tvec, False, "reprojection", err)
    return Pose(rvec, tvec, True, "board", err, img.astype(np.float32))


_CHARUCO: dict = {}


def _charuco_detector(board: BoardSpec) -> cv2.aruco.CharucoDetector:
    key = (threading.get_ident(), board)
    with _DETECTORS_LOCK:
        det = _CHARUCO.get(key)
        if det is None:
            det = _CHARUCO[key] = cv2.aruco.CharucoDetector(board.cv_board())
        return det


class PoseTracker:
    """Pose per frame for one target, searching near the last detection first (cheaper at 1080p)."""

    def __init__(
        self,
        target: Target,
        intrinsics: Intrinsics,
        *,
        detect_max_width_px: int = DETECT_MAX_WIDTH_PX,
        max_reprojection_px: float = MAX_REPROJECTION_ERROR_PX,
    ) -> None:
        self.target = target
        self.intrinsics = intrinsics
        self.detect_max_width_px = int(detect_max_width_px)
        self.max_reprojection_px = float(max_reprojection_px)
        self._last_corners: np.ndarray | None = None

    def estimate(self, image) -> Pose:
        t = self.target
        if t.static_pose is not None:
            return Pose(
                np.asarray(t.static_pose[0], dtype=np.float64),
                np.asarray(t.static_pose[1], dtype=np.float64),
                True,
                "static",
                0.0,
            )
        gray, srgb = _gray_for_detection(image)
        intr = self.intrinsics.for_size(gray.shape[1], gray.shape[0])
        if t.board is not None:
            return _solve_board(
                cv2.LUT(gray, _SRGB8_TO_LINEAR8) if srgb else gray, t.board, intr, self.max_reprojection_px
            )
        assert t.marker is not None
        corners = None
        if self._last_corners is not None:
            # Near the last marker, search at a size where it is ~TRACK_MARKER_SIDE_PX wide: enough
            # for the bits, and the full-resolution corner refinement keeps the accuracy.
            side = float(np.max(np.linalg.norm(self._last_corners - np.roll(self._last_corners, 1, axis=0), axis=1)))
            corners = _detect_marker(
                gray,
                t.marker,
                self._roi(gray.shape),
                self.detect_max_width_px,
                scale=TRACK_MARKER_SIDE_PX / max(side, 1.0),
                srgb=srgb,
            )
        if corners is None:
            corners = _detect_marker(gray, t.marker, None, self.detect_max_width_px, srgb=srgb)
        if corners is None:
            self._last_corners = None
            return Pose.failed("no_marker")
        corners = _refine_on_edges(image, gray, srgb, corners, t.marker, intr)
        pose = _solve_marker(corners, t.marker, intr, self.max_reprojection_px)
        self._last_corners = corners if pose.ok else None
        return pose

    def _roi(self, shape) -> tuple[int, int, int, int]:
        c = self._last_corners
        lo, hi = c.min(axis=0), c.max(axis=0)
        pad = 0.75 * (hi - lo).max() + 16  # room for motion between frames and the quiet zone
        h, w = shape[:2]
        x0, y0 = int(max(lo[0] - pad, 0)), int(max(lo[1] - pad, 0))
        x1, y1 = int(min(hi[0] + pad, w)), int(min(hi[1] + pad, h))
        return x0, y0, x1, y1


def estimate_pose(
    image,
    target: Target,
    intrinsics: Intrinsics,
    *,
    detect_max_width_px: int = DETECT_MAX_WIDTH_PX,
    max_reprojection_px: float = MAX_REPROJECTION_ERROR_PX,
) -> Pose:
    """Pose of ``target`` in one frame (a Frame, grey/RGB uint8, or linear float RGB image), no memory."""
    return PoseTracker(
        target, intrinsics, detect_max_width_px=detect_max_width_px, max_reprojection_px=max_reprojection_px
    ).estimate(image)
