"""Load environment maps from files into gleam cubemaps (target frame, OpenGL face table).

``load_environment(path, face_size=None, frame="target")`` returns faces ``(6, R, R, 3)`` float32,
linear RGB, order +X, -X, +Y, -Y, +Z, -Z (see ``gleam_node.mapping.cubemap``). Every format below is y-up;
in the target frame (z up) the file's +y becomes +z: a target direction ``d`` reads the file at
``TARGET_TO_Y_UP @ d``. ``frame="file"`` keeps the file's own axes instead (SH9 of a Debevec probe
loaded that way is in the frame Ramamoorthi & Hanrahan 2001 used). Accepted inputs:

- **Vertical cross** ``.hdr``/``.exr`` (Debevec's ``*_cross`` files; width:height = 3:4), in the
  probe frame (x = image right, y = image up, z = front cell).
- **Angular map** (file name containing ``probe``, square; ``.hdr``/``.exr``/``.jpg``/``.png``):
  Debevec's light-probe mapping, same probe frame as the cross.
- **Equirect** (width:height = 2:1; ``.hdr``/``.exr``/LDR): a y-up renderer HDRI (three.js
  ``equirectUv``: +y up, centre column +x).
- **Six-face folder** (``px nx py ny pz nz`` or ``posx negx posy negy posz negz``, any of the
  extensions above): an OpenGL cube map in a y-up renderer frame (three.js). Rotations between
  these frames are axis permutations, so texels move exactly.
- **gleam's own** ``cubemap.npz`` (``faces`` array, rotated back from ``y_up`` if its metadata
  says so).

Where the output face size differs from the source's natural one, each face is resampled with
area averaging (down) or bilinear interpolation (up); texel edges coincide with face edges, so
this never mixes faces (``cubemap.downsample_faces`` is the solid-angle weighted mean, for where an
integral must hold exactly). Equirects are converted at their natural size so that their integral
is kept (a sun a few pixels wide included; ``cubemap.equirect_to_cubemap_exact``). 8-bit images are sRGB and get linearised to [0, 1]; HDR stays as stored.
"""

from __future__ import annotations

import json
import logging
import os
import pathlib

import cv2
import numpy as np

from gleam_node.mapping import cubemap
from gleam_node.capture.camera import read_image
from gleam_node.capture.colour import srgb_to_linear
from gleam_node.capture.frame import CameraError

log = logging.getLogger(__name__)

MIN_FACE_SIZE = cubemap.MIN_FACE_SIZE
MAX_FACE_SIZE = cubemap.MAX_FACE_SIZE

_IMAGE_SUFFIXES = (".hdr", ".exr", ".png", ".jpg", ".jpeg", ".tif", ".tiff")
_FACE_NAME_SETS = (
    ("px", "nx", "py", "ny", "pz", "nz"),
    ("posx", "negx", "posy", "negy", "posz", "negz"),
)


class EnvironmentFileError(ValueError):
    """An environment-map file or folder that cannot be loaded; the message names it and why."""


def read_image_rgb(path: str | os.PathLike) -> np.ndarray:
    """Image (H, W, 3) float32 linear RGB from a file (HDR as stored, 8/16-bit sRGB linearised)."""
    p = pathlib.Path(path)
    try:
        image = read_image(p)
    except CameraError as exc:
        raise EnvironmentFileError(str(exc)) from exc
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    if image.shape[2] == 4:
        image = image[:, :, :3]
    if image.shape[2] != 3:
        raise EnvironmentFileError(f"{p}: expected 3 colour channels, found {image.shape[2]}")
    rgb = image[:, :, ::-1]
    if rgb.dtype == np.uint8:
        out = srgb_to_linear(rgb.astype(np.float32) / 255.0)
    elif rgb.dtype == np.uint16:
        out = srgb_to_linear(rgb.astype(np.float32) / 65535.0)
    else:
        out = np.ascontiguousarray(rgb, dtype=np.float32)
    if not np.all(np.isfinite(out)):
        raise EnvironmentFileError(f"{p}: image contains non-finite values")
    return out


def _resize_faces(faces: np.ndarray, face_size: int) -> np.ndarray:
    # (Plain area means, as before: within a 2 x 2 .. 8 x 8 block texel solid angles differ by a few
    # per cent at most; cubemap.downsample_faces weighs them exactly where an integral must hold.)
    if faces.shape[1] == face_size:
        return np.ascontiguousarray(faces, dtype=np.float32)
    interp = cv2.INTER_AREA if face_size < faces.shape[1] else cv2.INTER_LINEAR
    return np.stack(
        [
            cv2.resize(np.ascontiguousarray(f, dtype=np.float32), (face_size, face_size), interpolation=interp)
            for f in faces
        ]
    ).astype(np.float32)


def _check_face_size(face_size: int | None, where: pathlib.Path) -> None:
    if face_size is None:
        return
    if not isinstance(face_size, (int, np.integer)) or not MIN_FACE_SIZE <= face_size <= MAX_FACE_SIZE:
        raise EnvironmentFileError(
            f"{where}: face_size must be an integer in {MIN_FACE_SIZE}..{MAX_FACE_SIZE}, got {face_size!r}"
        )


def _native_size(size: int) -> int:
    return int(min(MAX_FACE_SIZE, max(MIN_FACE_SIZE, size)))


def _sampling_size(native: int, face_size: int | None) -> int:
    # Resampled sources are sampled at up to twice the output size, then area-averaged down:
    # enough to anti-alias without paying for the full native resolution.
    return native if face_size is None else min(native, max(2 * face_size, MIN_FACE_SIZE))


# Cross cells as (column, row) of the 3 x 4 grid of c x c cells (shared/data/README).
_CROSS_CELLS = {"up": (1, 0), "left": (0, 1), "front": (1, 1), "right": (2, 1), "down": (1, 2), "back": (1, 3)}


def _cross_cell_st(d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cell index (N,) into _CROSS_ORDER and cell coordinates s (left->right), t (bottom->top).

    Inverts the README's formulas: front F+sR+tU, left -R+sF+tU, right R-sF+tU, up U+sR-tF,
    down -U+sR+tF, back -F+sR-tU, with F=+z, R=+x, U=+y.
    """
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    ax, ay, az = np.abs(x), np.abs(y), np.abs(z)
    major_x = (ax >= ay) & (ax >= az)
    major_y = ~major_x & (ay >= az)
    # 0 up, 1 left, 2 front, 3 right, 4 down, 5 back
    cell = np.where(major_x, np.where(x >= 0, 3, 1), np.where(major_y, np.where(y >= 0, 0, 4), np.where(z >= 0, 2, 5)))
    m = np.maximum(np.maximum(ax, ay), az)
    x, y, z = x / m, y / m, z / m
    s = np.select([cell == 0, cell == 1, cell == 2, cell == 3, cell == 4], [x, z, x, -z, x], default=x)
    t = np.select([cell == 0, cell == 1, cell == 2, cell == 3, cell == 4], [-z, y, y, y, z], default=-y)
    return cell, np.clip(s, -1, 1), np.clip(t, -1, 1)


_CROSS_ORDER = ("up", "left", "front", "right", "down", "back")


def _bilinear_in_cell(
    image: np.ndarray, row: np.ndarray, col: np.ndarray, r0: np.ndarray, c0: np.ndarray, size: int
) -> np.ndarray:
    """Bilinear samples of image at (row, col) local to cells whose top-left pixel is (r0, c0).

    Clamped inside the cell so that neighbouring (or black, unused) cells never bleed in.
    """
    row = np.clip(row, 0.0, size - 1.0)
    col = np.clip(col, 0.0, size - 1.0)
    i0 = np.minimum(np.floor(row).astype(np.intp), size - 2)
    j0 = np.minimum(np.floor(col).astype(np.intp), size - 2)
    fr = (row - i0)[:, None]
    fc = (col - j0)[:, None]
    a = image[r0 + i0, c0 + j0]
    b = image[r0 + i0, c0 + j0 + 1]
    c = image[r0 + i0 + 1, c0 + j0]
    e = image[r0 + i0 + 1, c0 + j0 + 1]
    return (a * (1 - fr) * (1 - fc) + b * (1 - fr) * fc + c * fr * (1 - fc) + e * fr * fc).astype(np.float32)


def vertical_cross_to_cubemap(image: np.ndarray, face_size: int | None = None) -> np.ndarray:
    """Faces (6, R, R, 3) float32 of a Debevec vertical cross (4c, 3c, 3); probe frame = cube frame.

    At the native size R = c every texel is an exact copy of one cross pixel.
    """
    height, width = image.shape[:2]
    cell = width // 3
    native = _native_size(cell)
    d = cubemap.face_texel_directions(native).reshape(-1, 3).astype(np.float64)
    which, s, t = _cross_cell_st(d)
    cols = np.array([_CROSS_CELLS[n][0] for n in _CROSS_ORDER])[which] * cell
    rows = np.array([_CROSS_CELLS[n][1] for n in _CROSS_ORDER])[which] * cell
    col = (s + 1.0) * 0.5 * cell - 0.5
    row = (1.0 - t) * 0.5 * cell - 0.5
    faces = _bilinear_in_cell(image, row, col, rows, cols, cell).reshape(6, native, native, 3)
    return _resize_faces(faces, face_size or native)


def angular_map_to_cubemap(image: np.ndarray, face_size: int | None = None) -> np.ndarray:
    """Faces (6, R, R, 3) float32 of a Debevec angular map (N, N, 3); probe frame = cube frame."""
    n = image.shape[0]
    native = _sampling_size(_native_size(int(round(n / 4))), face_size)
    d = cubemap.face_texel_directions(native).reshape(-1, 3).astype(np.float64)
    theta = np.arccos(np.clip(d[:, 2], -1.0, 1.0))
    phi = np.arctan2(d[:, 1], d[:, 0])
    # Stay a pixel inside the rim so bilinear taps never reach the black outside the circle.
    r = np.minimum(theta / np.pi, 1.0 - 2.0 / n)
    u, v = r * np.cos(phi), r * np.sin(phi)
    # README: u = (j - N/2)/(N/2), v = (N/2 - i)/(N/2) with (i, j) pixel coordinates.
    col = u * (n / 2) + n / 2
    row = n / 2 - v * (n / 2)
    zeros = np.zeros(len(d), dtype=np.intp)
    faces = _bilinear_in_cell(image, row, col, zeros, zeros, n).reshape(6, native, native, 3)
    return _resize_faces(faces, face_size or native)


def equirect_y_up_to_cubemap(image: np.ndarray, face_size: int | None = None) -> np.ndarray:
    """Faces (6, R, R, 3) float32, target frame, of a y-up (three.js equirectUv) image (H, 2H, 3).

    Made at the native size (a texel about a pixel wide) by ``cubemap.equirect_to_cubemap_exact``,
    which keeps the image's integral of radiance x solid angle (a sun a few pixels wide included),
    then solid-angle averaged down (or bilinear up) to ``face_size``.
    """
    native = _native_size(image.shape[1] // 4)
    faces_y_up = cubemap.equirect_to_cubemap_exact(image, native, up="y")
    # The y-up cube's faces are the target cube's, permuted and turned (exact texel moves).
    return _resize_faces(y_up_faces_to_target(faces_y_up), face_size or native)


def y_up_faces_to_target(faces_y_up: np.ndarray) -> np.ndarray:
    """Faces (6, R, R, C) of a y-up-frame cube map re-expressed in the target frame (exact)."""
    return cubemap.rotate_cubemap(faces_y_up, cubemap.TARGET_TO_Y_UP.T)


def _load_face_folder(folder: pathlib.Path, face_size: int | None) -> np.ndarray:
    entries = {p.stem.lower(): p for p in folder.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES}
    for names in _FACE_NAME_SETS:
        if all(n in entries for n in names):
            break
    else:
        raise EnvironmentFileError(
            f"{folder}: folder needs six faces named px/nx/py/ny/pz/nz or posx/negx/posy/negy/posz/negz"
        )
    images = [read_image_rgb(entries[n]) for n in names]
    size = images[0].shape[0]
    for n, im in zip(names, images):
        if im.shape[0] != im.shape[1] or im.shape[0] != size:
            raise EnvironmentFileError(f"{entries[n]}: face is {im.shape[1]}x{im.shape[0]}, expected {size}x{size}")
    # Resize first: rotating by an axis permutation only moves texels, so the order is free.
    faces = _resize_faces(np.stack(images), face_size or _native_size(size))
    return y_up_faces_to_target(faces)


def _load_npz(path: pathlib.Path, face_size: int | None) -> np.ndarray:
    try:
        with np.load(path, allow_pickle=False) as data:
            faces = np.asarray(data["faces"], dtype=np.float32)
            meta = json.loads(str(data["metadata"])) if "metadata" in data else {}
    except (OSError, ValueError, KeyError) as exc:
        raise EnvironmentFileError(f"{path}: not a gleam cubemap.npz ({exc})") from None
    cubemap.check_faces(faces, str(path), EnvironmentFileError)
    if meta.get("frame") == "y_up":
        faces = y_up_faces_to_target(faces)
    return _resize_faces(faces, face_size or _native_size(faces.shape[1]))


def load_environment(path: str | os.PathLike, face_size: int | None = None, *, frame: str = "target") -> np.ndarray:
    """Faces (6, R, R, 3) float32 linear RGB of an environment-map file/folder.

    ``frame="target"`` (default): in the target frame, z up. Every file format here is y-up (the
    Debevec probes' frame, and renderer HDRIs), so the file's +y becomes +z
    (``d_target = TARGET_TO_Y_UP.T @ d_file``). ``frame="file"``: the file's own axes, unrotated
    (e.g. to compare SH9 with coefficients published in the probe frame).
    ``face_size`` None keeps the source's natural resolution (clamped to 16..512). Raises
    EnvironmentFileError (one line naming the path and the problem) for anything unusable.
    """
    if frame not in ("target", "file"):
        raise ValueError(f"frame must be 'target' or 'file', not {frame!r}")
    p = pathlib.Path(path)
    _check_face_size(face_size, p)
    # Loaders below return target-frame faces for equirects and face folders, probe-frame faces for
    # crosses and angular maps; one rotation puts either into the frame asked for.
    in_file_frame = False
    if p.is_dir():
        faces = _load_face_folder(p, face_size)
    elif not p.exists():
        raise EnvironmentFileError(f"{p}: no such file or folder")
    elif p.suffix.lower() == ".npz":
        faces = _load_npz(p, face_size)
    elif p.suffix.lower() not in _IMAGE_SUFFIXES:
        raise EnvironmentFileError(f"{p}: unsupported file type {p.suffix!r} (use .hdr, .exr, .png, .jpg or .npz)")
    else:
        image = read_image_rgb(p)
        height, width = image.shape[:2]
        if "probe" in p.stem.lower():
            if height != width:
                raise EnvironmentFileError(f"{p}: an angular map (*probe*) must be square, found {width}x{height}")
            faces, in_file_frame = angular_map_to_cubemap(image, face_size), True
        elif width * 4 == height * 3 and width % 3 == 0:
            faces, in_file_frame = vertical_cross_to_cubemap(image, face_size), True
        elif width == 2 * height:
            faces = equirect_y_up_to_cubemap(image, face_size)
        else:
            raise EnvironmentFileError(
                f"{p}: cannot tell the layout of a {width}x{height} image (expected a 3:4 vertical cross, "
                "a 2:1 equirect, or a square angular map named *probe*)"
            )
    if frame == "target" and in_file_frame:
        faces = cubemap.rotate_cubemap(faces, cubemap.TARGET_TO_Y_UP.T)
    elif frame == "file" and not in_file_frame and p.suffix.lower() != ".npz":
        faces = cubemap.rotate_cubemap(faces, cubemap.TARGET_TO_Y_UP)
    log.debug("loaded %s as faces %s (%s frame)", p, faces.shape, frame)
    return faces
