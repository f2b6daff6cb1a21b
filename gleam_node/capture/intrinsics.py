"""Camera intrinsics: OpenCV FileStorage files, a field-of-view fallback, and per-pixel camera rays.

Files are what OpenCV's calibration sample (and ``gleam-node calibrate``) writes: YAML, JSON or XML
read by ``cv2.FileStorage`` with ``camera_matrix`` (3x3), ``distortion_coefficients`` (k = 4, 5, 8,
12 or 14 values) and ``image_width`` / ``image_height``. Lens distortion is honoured when rays are
made: pixel coordinates go through ``cv2.undistortPoints``, cached per intrinsics as a full-image
table so that a frame costs one gather, not an iterative solve per pixel.
"""

from __future__ import annotations

import logging
import math
import os
import pathlib
import re
import threading
from dataclasses import dataclass, field

import cv2
import numpy as np

log = logging.getLogger(__name__)

_VALID_DIST_COUNTS = (0, 4, 5, 8, 12, 14)


class IntrinsicsError(Exception):
    """Bad intrinsics input (file or parameters); the message is one line naming the problem."""


@dataclass(frozen=True, eq=False)
class Intrinsics:
    """Pinhole camera with OpenCV distortion.

    camera_matrix: (3, 3) float64 [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], pixels.
    dist_coeffs: (k,) float64 OpenCV distortion coefficients (k = 0 means none).
    width, height: image size in pixels the matrix belongs to.
    """

    camera_matrix: np.ndarray
    dist_coeffs: np.ndarray
    width: int
    height: int
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        k = np.array(self.camera_matrix, dtype=np.float64).reshape(3, 3)
        d = np.array(self.dist_coeffs, dtype=np.float64).reshape(-1)
        k.flags.writeable = False
        d.flags.writeable = False
        object.__setattr__(self, "camera_matrix", k)
        object.__setattr__(self, "dist_coeffs", d)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        if d.size not in _VALID_DIST_COUNTS:
            raise IntrinsicsError(f"distortion_coefficients: {d.size} values; OpenCV takes 4, 5, 8, 12 or 14")
        if not (np.all(np.isfinite(k)) and np.all(np.isfinite(d))):
            raise IntrinsicsError("camera_matrix / distortion_coefficients contain non-finite values")
        if k[0, 0] <= 0 or k[1, 1] <= 0 or k[2, 2] != 1.0:
            raise IntrinsicsError(f"camera_matrix is not a camera matrix (fx, fy > 0, last row 0 0 1): {k.tolist()}")
        if self.width <= 0 or self.height <= 0:
            raise IntrinsicsError(f"image size must be positive, not {self.width}x{self.height}")

    @property
    def has_distortion(self) -> bool:
        return bool(self.dist_coeffs.size and np.any(self.dist_coeffs != 0.0))

    @property
    def fov_deg(self) -> tuple[float, float]:
        """Horizontal and vertical field of view in degrees (pinhole part only)."""
        fx, fy = self.camera_matrix[0, 0], self.camera_matrix[1, 1]
        return (math.degrees(2 * math.atan(self.width / (2 * fx))), math.degrees(2 * math.atan(self.height / (2 * fy))))

    def for_size(self, width: int, height: int) -> Intrinsics:
        """These intrinsics for frames of another size with the same aspect ratio (scaled matrix)."""
        if (width, height) == (self.width, self.height):
            return self
        sx, sy = width / self.width, height / self.height
        if abs(sx - sy) > 0.01 * max(sx, sy):
            raise IntrinsicsError(
                f"intrinsics are for {self.width}x{self.height} but frames are {width}x{height} (different aspect ratio)"
            )
        k = self.camera_matrix.copy()
        # Pixel centres sit at integer coordinates, so the principal point scales about -0.5.
        k[0, 0] *= sx
        k[1, 1] *= sy
        k[0, 2] = (k[0, 2] + 0.5) * sx - 0.5
        k[1, 2] = (k[1, 2] + 0.5) * sy - 0.5
        key = ("for_size", width, height)
        with _CACHE_LOCK:
            if key not in self._cache:
                self._cache[key] = Intrinsics(k, self.dist_coeffs, width, height)
            return self._cache[key]

    def normalized_coordinates(self, xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Undistorted normalized image coordinates (x/z, y/z) (N,) float32 of pixel coords (N,) int.

        Integer pixel coordinates must lie inside the image.
        """
        xs = np.asarray(xs)
        ys = np.asarray(ys)
        if not self.has_distortion:
            k = self.camera_matrix
            u = (xs.astype(np.float32) - np.float32(k[0, 2])) * np.float32(1.0 / k[0, 0])
            v = (ys.astype(np.float32) - np.float32(k[1, 2])) * np.float32(1.0 / k[1, 1])
            # skew (k[0,1]) is essentially always 0; honour it anyway
            if k[0, 1] != 0.0:
                u = u - v * np.float32(k[0, 1] / k[0, 0])
            return u, v
        table = self._undistortion_table()
        return table[0][ys, xs], table[1][ys, xs]

    def pixel_rays(self, xs: np.ndarray, ys: np.ndarray, dtype=np.float32) -> np.ndarray:
        """Unit camera-frame ray directions (N, 3) (float32 or float64) through integer pixel centres (N,)."""
        u, v = self.normalized_coordinates(xs, ys)
        u = u.astype(dtype, copy=False)
        v = v.astype(dtype, copy=False)
        inv = 1.0 / np.sqrt(u * u + v * v + 1.0)
        return np.stack([u * inv, v * inv, inv], axis=-1).astype(dtype, copy=False)

    def undistort_points(self, points_px: np.ndarray) -> np.ndarray:
        """Normalized coordinates (N, 2) float64 of arbitrary pixel points (N, 2)."""
        pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 1, 2)
        if not self.has_distortion:
            return cv2.undistortPoints(pts, self.camera_matrix, self.dist_coeffs).reshape(-1, 2)
        # OpenCV's default stops after 5 iterations, which leaves wide, strongly distorted lenses
        # hundreds of pixels off in the corners; iterate until the reprojection converges.
        return cv2.undistortPoints(
            pts, self.camera_matrix, self.dist_coeffs, None, None, None, _UNDISTORT_CRITERIA
        ).reshape(-1, 2)

    def _undistortion_table(self) -> tuple[np.ndarray, np.ndarray]:
        with _CACHE_LOCK:
            table = self._cache.get("undistort")
            if table is None:
                ys, xs = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
                pts = np.stack([xs.ravel(), ys.ravel()], axis=-1)
                und = self.undistort_points(pts).astype(np.float32)
                table = (und[:, 0].reshape(self.height, self.width), und[:, 1].reshape(self.height, self.width))
                self._cache["undistort"] = table
            return table


_CACHE_LOCK = threading.Lock()
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)


def intrinsics_from_fov(fov_deg: float, width: int, height: int) -> Intrinsics:
    """Ideal pinhole intrinsics with horizontal field of view ``fov_deg``, square pixels, centred."""
    if not (0.0 < float(fov_deg) < 179.0):
        raise IntrinsicsError(f"--fov-deg must be in (0, 179) degrees, not {fov_deg}")
    f = (width / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    k = np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
    return Intrinsics(k, np.zeros(5), width, height)


def _read_matrix(fs: cv2.FileStorage, name: str, path: pathlib.Path) -> np.ndarray | None:
    node = fs.getNode(name)
    if node.empty() or node.isNone():
        return None
    if node.isSeq():
        # Plain lists (e.g. JSON written by other tools) are accepted as well as !!opencv-matrix.
        values = [node.at(i).real() for i in range(node.size())]
        return np.array(values, dtype=np.float64)
    mat = node.mat()
    if mat is None:
        raise IntrinsicsError(f"{path}: field {name!r} is not a matrix")
    return np.asarray(mat, dtype=np.float64)


def _cv_reason(exc: BaseException) -> str:
    """OpenCV's one-line reason from a cv2.error ("Assertion failed: isMap()" and the like)."""
    text = " ".join(str(exc).split())
    m = re.search(r"error: \(-?\d+:([^)]*)\) (.*?)(?: in function.*)?$", text)
    return f"OpenCV: {m.group(1)}: {m.group(2)}" if m else text[:160]


def _cv_parse_reason(text: str) -> str:
    """The user's part of a FileStorage parse error: "line 2: Missing , between the elements" from
    OpenCV's "... persistence_yml.cpp:684: error: (-212:Parsing error) parseValue in function
    'cam.yaml(2): Missing , between the elements'" (its source file and function are not the user's)."""
    text = " ".join(text.split())
    m = re.search(r"\((\d+)\): (.+?)'?$", text)
    if m:
        return f"line {m.group(1)}: {m.group(2).strip()}"
    m = re.search(r"error: \(-?\d+:([^)]*)\)", text)
    return m.group(1).strip().lower() if m else "parse error"


def load_intrinsics(path: str | os.PathLike) -> Intrinsics:
    """Intrinsics from an OpenCV FileStorage file (.yaml/.yml/.json/.xml).

    Raises IntrinsicsError naming the file and field when something is missing or malformed.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise IntrinsicsError(f"{path}: intrinsics file not found")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:  # the binding raises SystemError for some parse errors
        text = str(getattr(exc, "__cause__", None) or exc).strip()
        raise IntrinsicsError(f"{path}: not an OpenCV FileStorage file ({_cv_parse_reason(text)})") from None
    if not fs.isOpened():
        raise IntrinsicsError(f"{path}: not an OpenCV FileStorage file")
    try:
        k = _read_matrix(fs, "camera_matrix", path)
        if k is None:
            raise IntrinsicsError(f"{path}: missing field 'camera_matrix'")
        if k.size != 9:
            raise IntrinsicsError(f"{path}: field 'camera_matrix' has {k.size} values, expected 9 (3x3)")
        d = _read_matrix(fs, "distortion_coefficients", path)
        if d is None:
            raise IntrinsicsError(f"{path}: missing field 'distortion_coefficients'")
        width = fs.getNode("image_width")
        height = fs.getNode("image_height")
        k = k.reshape(3, 3)
        if width.empty() or height.empty():
            # Older files omit the size; the principal point is the best guess (sizes get checked
            # against real frames later through for_size).
            w, h = int(round(2 * k[0, 2] + 1)), int(round(2 * k[1, 2] + 1))
            log.warning("%s: no image_width/image_height; assuming %dx%d from the principal point", path, w, h)
        else:
            w, h = int(width.real()), int(height.real())
    except cv2.error as exc:  # a truncated or hand-broken file trips OpenCV's own asserts
        raise IntrinsicsError(f"{path}: truncated or malformed ({_cv_reason(exc)})") from None
    finally:
        fs.release()
    try:
        return Intrinsics(k, d.reshape(-1), w, h)
    except IntrinsicsError as exc:
        raise IntrinsicsError(f"{path}: {exc}") from None


def save_intrinsics(path: str | os.PathLike, intr: Intrinsics, *, rms_px: float | None = None) -> None:
    """Write intrinsics as OpenCV FileStorage (format from the suffix: .yaml/.yml/.json/.xml)."""
    path = pathlib.Path(path)
    tmp = path.with_name(path.name + ".tmp" + path.suffix)
    fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
    if not fs.isOpened():
        raise IntrinsicsError(f"{path}: cannot write intrinsics here")
    try:
        fs.write("image_width", int(intr.width))
        fs.write("image_height", int(intr.height))
        fs.write("camera_matrix", np.asarray(intr.camera_matrix, dtype=np.float64))
        fs.write("distortion_coefficients", np.asarray(intr.dist_coeffs, dtype=np.float64).reshape(-1, 1))
        if rms_px is not None:
            fs.write("avg_reprojection_error", float(rms_px))
    finally:
        fs.release()
    os.replace(tmp, path)


def intrinsics_from_exif(path: str | os.PathLike, width: int, height: int) -> tuple[Intrinsics, str] | None:
    """(ideal pinhole intrinsics of a width x height photo from its EXIF focal length, how) or None.

    FocalLengthIn35mmFilm (on the 36x24 mm diagonal), else FocalLength with the focal-plane
    resolution (gleam_node.capture.exif); square pixels, principal point at the centre, no
    distortion. None when the photo says neither.
    """
    from gleam_node.capture.exif import read_exif

    found = read_exif(path).focal_length_px(width, height)
    if found is None:
        return None
    f, how = found
    k = np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
    return Intrinsics(k, np.zeros(5), width, height), f"{how}: f = {f:.1f} px for {width}x{height}"
