"""Cube-map and equirect projections, in inverse pairs.

Faces follow the OpenGL cube-map table: order +X, -X, +Y, -Y, +Z, -Z; a face image has rows going
down and columns going right; face-local ``s`` runs left to right and ``t`` top to bottom, both in
[-1, 1], and texel (row i, col j) of an R x R face has its centre at
``s = 2 (j + 0.5) / R - 1``, ``t = 2 (i + 0.5) / R - 1``. The direction of (face, s, t) is

    +X (1, -t, -s)   -X (-1, -t, s)   +Y (s, 1, t)   -Y (s, -1, -t)   +Z (s, -t, 1)   -Z (-s, -t, -1)

The cube's axes are the axes of whatever frame the directions are in (gleam's target frame unless a
caller rotated them). Faces arrays are ``(6, R, R, C)``.

Equirect images are ``(H, 2H, C)``; row 0 is straight up. ``up="z"`` (the target frame: marker
normal up): ``d = (sin th cos ph, sin th sin ph, cos th)`` with ``th = pi (i + 0.5) / H`` and
``ph = pi - 2 pi (j + 0.5) / W``. ``up="y"`` (renderers, three.js' equirectUv):
``d = (sin th cos ph, cos th, sin th sin ph)`` with ``ph = 2 pi (j + 0.5) / W - pi``. Both put +x at
the centre column and turn right as columns increase, as seen from inside the sphere.
"""

from __future__ import annotations

import functools

import numpy as np

FACE_NAMES = ("+X", "-X", "+Y", "-Y", "+Z", "-Z")
FACE_FILE_NAMES = ("px", "nx", "py", "ny", "pz", "nz")

# The face sizes gleam composes, loads and writes (texels per face edge).
MIN_FACE_SIZE = 16
MAX_FACE_SIZE = 512

# Target frame (x right, y along the marker, z out of the marker) -> a renderer's y-up frame.
# Right-handed: x' = x, y' = z, z' = -y.
TARGET_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def check_faces(faces: np.ndarray, where: str, error: type[Exception] = ValueError, dtype=None) -> np.ndarray:
    """``faces`` as an array (6, R, R, 3) (of ``dtype`` if given); else ``error`` naming ``where``."""
    f = np.asarray(faces, dtype=dtype)
    if f.ndim != 4 or f.shape[0] != 6 or f.shape[1] != f.shape[2] or f.shape[3] != 3:
        raise error(f"{where}: faces must be (6, R, R, 3), got {f.shape}")
    return f


# Per face, the direction's components as (1, s, t)[axis] x sign: +X (1, -t, -s), -X (-1, -t, s),
# +Y (s, 1, t), -Y (s, -1, -t), +Z (s, -t, 1), -Z (-s, -t, -1) (negation is exact).
_FACE_AXES = np.array([[0, 2, 1], [0, 2, 1], [1, 0, 2], [1, 0, 2], [1, 2, 0], [1, 2, 0]])
_FACE_SIGNS = np.array([[1, -1, -1], [-1, -1, 1], [1, 1, 1], [1, -1, -1], [1, -1, 1], [-1, -1, -1]], np.float64)


def face_st_to_directions(face: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Unit directions (N, 3) float64 of face ids (N,) and face coordinates s, t (N,) in [-1, 1]."""
    face, s, t = np.broadcast_arrays(
        np.asarray(face).astype(np.intp), np.asarray(s, dtype=np.float64), np.asarray(t, dtype=np.float64)
    )
    d = np.empty(face.shape + (3,))
    for k in range(3):
        axis = _FACE_AXES[face, k]
        d[..., k] = np.where(axis == 0, 1.0, np.where(axis == 1, s, t)) * _FACE_SIGNS[face, k]
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def directions_to_face_st(directions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Face ids (N,) int8 and face coordinates s, t (N,) float64 of directions (N, 3).

    Directions need not be unit length but must be non-zero. Ties between faces go to the
    earlier axis (x before y before z).
    """
    d = np.asarray(directions, dtype=np.float64)
    x, y, z = np.moveaxis(d, -1, 0).copy()  # contiguous components, not strided columns
    ax, ay, az = np.abs(x), np.abs(y), np.abs(z)
    major_x = (ax >= ay) & (ax >= az)
    major_z = ~major_x & (ay < az)
    major_y = ~(major_x | major_z)
    neg = np.where(major_x, x, np.where(major_y, y, z)) < 0  # the major component's sign
    face = (2 * (major_y.view(np.int8) + 2 * major_z.view(np.int8)) + neg.view(np.int8)).astype(np.int8)
    # Dividing by the largest component keeps every quotient in [-1, 1] (no overflow).
    major = np.maximum(np.maximum(ax, ay), az)
    # +X: s = -z, t = -y; -X: s = z, t = -y; +Y: s = x, t = z; -Y: s = x, t = -z; +Z: s = x, t = -y;
    # -Z: s = -x, t = -y. Negation is exact: pick the operand, divide, then set the sign.
    s = np.where(major_x, z, x) / major
    np.negative(s, out=s, where=np.where(major_x, ~neg, major_z & neg))
    t = np.where(major_y, z, y) / major
    np.negative(t, out=t, where=~major_y | neg)
    return face, np.clip(s, -1.0, 1.0, out=s), np.clip(t, -1.0, 1.0, out=t)


def texel_centres_st(face_size: int) -> np.ndarray:
    """Face coordinates (R,) float64 of texel centres, shared by s (columns) and t (rows)."""
    return (np.arange(face_size, dtype=np.float64) + 0.5) * (2.0 / face_size) - 1.0


def face_texel_directions(face_size: int) -> np.ndarray:
    """Unit direction (6, R, R, 3) float32 of every texel centre."""
    c = texel_centres_st(face_size)
    t, s = np.meshgrid(c, c, indexing="ij")
    face = np.broadcast_to(np.arange(6)[:, None, None], (6, face_size, face_size))
    s6 = np.broadcast_to(s, face.shape)
    t6 = np.broadcast_to(t, face.shape)
    return face_st_to_directions(face, s6, t6).astype(np.float32)


def st_to_texel_coords(s: np.ndarray, t: np.ndarray, face_size: int) -> tuple[np.ndarray, np.ndarray]:
    """Continuous texel coordinates (row, col) float64 of s, t; texel centres are integers."""
    col = (np.asarray(s) + 1.0) * (0.5 * face_size) - 0.5
    row = (np.asarray(t) + 1.0) * (0.5 * face_size) - 0.5
    return row, col


def directions_to_texels(directions: np.ndarray, face_size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The texel (face, row, col) (N,) int of each direction (N, 3): the texel that contains it."""
    face, s, t = directions_to_face_st(directions)
    row, col = st_to_texel_coords(s, t, face_size)
    row_i = np.clip(np.floor(row + 0.5), 0, face_size - 1).astype(np.intp)
    col_i = np.clip(np.floor(col + 0.5), 0, face_size - 1).astype(np.intp)
    return face.astype(np.intp), row_i, col_i


def _solid_angle_corner(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.arctan2(x * y, np.sqrt(x * x + y * y + 1.0))


def texel_solid_angles(face_size: int) -> np.ndarray:
    """Exact solid angle (6, R, R) float64 of every texel; the whole array sums to 4 pi."""
    edges = np.linspace(-1.0, 1.0, face_size + 1)
    a0, a1 = edges[:-1], edges[1:]
    t0, s0 = np.meshgrid(a0, a0, indexing="ij")
    t1, s1 = np.meshgrid(a1, a1, indexing="ij")
    omega = (
        _solid_angle_corner(s0, t0)
        - _solid_angle_corner(s0, t1)
        - _solid_angle_corner(s1, t0)
        + _solid_angle_corner(s1, t1)
    )
    return np.broadcast_to(omega, (6, face_size, face_size)).copy()


@functools.lru_cache(maxsize=8)
def texel_geometry(face_size: int) -> tuple[np.ndarray, np.ndarray]:
    """Read-only unit directions (6 R R, 3) float64 and solid angles (6 R R,) float64 of all texels.

    Cached: integrals over the sphere (SH projection, coverage, weighted errors) reuse them.
    """
    directions = face_texel_directions(face_size).reshape(-1, 3).astype(np.float64)
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    solid_angles = texel_solid_angles(face_size).reshape(-1)
    directions.setflags(write=False)
    solid_angles.setflags(write=False)
    return directions, solid_angles


def sample_cubemap(faces: np.ndarray, directions: np.ndarray, *, bilinear: bool = True) -> np.ndarray:
    """Values (N, C) float32 of faces (6, R, R, C) along directions (N, 3).

    Bilinear interpolation clamps at face edges (half a texel of error at seams, no more).
    """
    faces = np.asarray(faces)
    face_size = faces.shape[1]
    shape = np.asarray(directions).shape[:-1]
    flat = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    face, s, t = directions_to_face_st(flat)
    face = face.astype(np.intp)
    row, col = st_to_texel_coords(s, t, face_size)
    if not bilinear:
        r = np.clip(np.floor(row + 0.5), 0, face_size - 1).astype(np.intp)
        c = np.clip(np.floor(col + 0.5), 0, face_size - 1).astype(np.intp)
        out = faces[face, r, c]
    else:
        row = np.clip(row, 0.0, face_size - 1.0)
        col = np.clip(col, 0.0, face_size - 1.0)
        r0 = np.minimum(np.floor(row).astype(np.intp), face_size - 2) if face_size > 1 else np.zeros_like(face)
        c0 = np.minimum(np.floor(col).astype(np.intp), face_size - 2) if face_size > 1 else np.zeros_like(face)
        r1 = np.minimum(r0 + 1, face_size - 1)
        c1 = np.minimum(c0 + 1, face_size - 1)
        fr = (row - r0)[:, None]
        fc = (col - c0)[:, None]
        out = (
            faces[face, r0, c0] * (1 - fr) * (1 - fc)
            + faces[face, r0, c1] * (1 - fr) * fc
            + faces[face, r1, c0] * fr * (1 - fc)
            + faces[face, r1, c1] * fr * fc
        )
    return np.asarray(out, dtype=np.float32).reshape(*shape, faces.shape[-1])


def _check_up(up: str) -> None:
    if up not in ("z", "y"):
        raise ValueError(f"up must be 'z' or 'y', not {up!r}")


def equirect_directions(height: int, *, up: str = "z", rows: slice | None = None) -> np.ndarray:
    """Unit direction (H, 2H, 3) float64 of every pixel centre of an equirect image; ``rows``: only
    those rows (the same values as the whole image's: a look-up in blocks of rows)."""
    _check_up(up)
    width = 2 * height
    theta = np.pi * (np.arange(height) + 0.5) / height
    if rows is not None:
        theta = theta[rows]
    if up == "z":
        phi = np.pi - 2.0 * np.pi * (np.arange(width) + 0.5) / width
    else:
        phi = 2.0 * np.pi * (np.arange(width) + 0.5) / width - np.pi
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    a, b, c = np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)
    return np.stack([a, b, c] if up == "z" else [a, c, b], axis=-1)


def directions_to_equirect_xy(directions: np.ndarray, height: int, *, up: str = "z") -> tuple[np.ndarray, np.ndarray]:
    """Continuous pixel coordinates (x, y) of directions (N, 3); pixel centres are integers."""
    _check_up(up)
    d = np.asarray(directions, dtype=np.float64)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    width = 2 * height
    if up == "z":
        vertical, phi = d[..., 2], np.arctan2(d[..., 1], d[..., 0])
        x = (np.pi - phi) / (2.0 * np.pi) * width - 0.5
    else:
        vertical, phi = d[..., 1], np.arctan2(d[..., 2], d[..., 0])
        x = (phi + np.pi) / (2.0 * np.pi) * width - 0.5
    theta = np.arccos(np.clip(vertical, -1.0, 1.0))
    y = theta / np.pi * height - 0.5
    return x, y


def sample_equirect(image: np.ndarray, directions: np.ndarray, *, up: str = "z") -> np.ndarray:
    """Bilinear values (N, C) float32 of an equirect image (H, 2H, C) along directions (N, 3)."""
    image = np.asarray(image)
    height, width = image.shape[:2]
    shape = np.asarray(directions).shape[:-1]
    x, y = directions_to_equirect_xy(np.asarray(directions).reshape(-1, 3), height, up=up)
    y = np.clip(y, 0.0, height - 1.0)
    x0 = np.floor(x).astype(np.intp)
    y0 = np.minimum(np.floor(y).astype(np.intp), max(height - 2, 0))
    fx = (x - x0)[:, None]
    fy = (y - y0)[:, None]
    x1 = (x0 + 1) % width  # longitude wraps around
    x0 = x0 % width
    y1 = np.minimum(y0 + 1, height - 1)
    out = (
        image[y0, x0] * (1 - fx) * (1 - fy)
        + image[y0, x1] * fx * (1 - fy)
        + image[y1, x0] * (1 - fx) * fy
        + image[y1, x1] * fx * fy
    )
    return np.asarray(out, dtype=np.float32).reshape(*shape, image.shape[-1])


def cubemap_to_equirect(faces: np.ndarray, height: int, *, up: str = "z") -> np.ndarray:
    """Equirect image (H, 2H, C) float32 resampled from faces (6, R, R, C)."""
    return sample_cubemap(faces, equirect_directions(height, up=up))


def equirect_to_cubemap(image: np.ndarray, face_size: int, *, up: str = "z") -> np.ndarray:
    """Faces (6, R, R, C) float32 resampled from an equirect image (H, 2H, C)."""
    return sample_equirect(image, face_texel_directions(face_size), up=up)


def equirect_pixel_solid_angles(height: int) -> np.ndarray:
    """Exact solid angle (H,) float64 of one pixel in each row of an equirect image (H, 2H)."""
    edges = np.cos(np.pi * np.arange(height + 1) / height)
    return (edges[:-1] - edges[1:]) * (np.pi / height)  # (2 pi / W) per column, W = 2H


def downsample_faces(faces: np.ndarray, face_size: int) -> np.ndarray:
    """Faces (6, face_size, face_size, C) float32 whose texels are the solid-angle weighted means of
    the finer ``faces`` (6, R, R, C) they cover (R >= face_size): each coarse texel keeps the
    integral of radiance x solid angle of the fine texels in it, so a small bright source keeps its
    energy. Block means when R is a multiple of face_size, else area (overlap) weights."""
    f = np.asarray(faces, dtype=np.float64)
    r = f.shape[1]
    if face_size > r:
        raise ValueError(f"downsample_faces: {face_size} is larger than the faces' {r}")
    if face_size == r:
        return f.astype(np.float32)
    w = texel_solid_angles(r)[..., None]
    if r % face_size == 0:
        k = r // face_size
        num = (f * w).reshape(6, face_size, k, face_size, k, -1).sum(axis=(2, 4))
        den = w.reshape(6, face_size, k, face_size, k, 1).sum(axis=(2, 4))
        return (num / den).astype(np.float32)
    import cv2  # (only for sizes that are not a divisor: INTER_AREA weighs by overlap)

    def area(a: np.ndarray) -> np.ndarray:
        out = [
            cv2.resize(np.ascontiguousarray(x, dtype=np.float64), (face_size, face_size), interpolation=cv2.INTER_AREA)
            for x in a
        ]
        return np.stack(out).reshape(6, face_size, face_size, -1)

    return (area(f * w) / area(np.broadcast_to(w, f.shape[:3] + (1,)))).astype(np.float32)


# Equirect pixels whose brightest channel exceeds this solid-angle quantile of the image are a
# compact light (a sun, a bulb); equirect_to_cubemap_exact moves their excess energy exactly.
BRIGHT_QUANTILE = 0.999
_BRIGHT_SUBDIVISIONS = 4


def equirect_to_cubemap_exact(image: np.ndarray, face_size: int, *, up: str = "z") -> np.ndarray:
    """Faces (6, R, R, C) float32 of an equirect image (H, 2H, C) that keep its light.

    Point samples at texel centres miss a sun a few pixels wide, or hit it, depending on where it
    falls (near the poles an equirect has many pixels per texel): a 1k HDRI's cube map kept 0.85x
    of its energy that way. Here the image is split at the ``BRIGHT_QUANTILE`` of its brightest
    channel: the part below (every pixel scaled to at most that level, colour kept) is sampled
    bilinearly at the texel centres; the excess of the bright pixels (a few
    hundred) is integrated exactly: each pixel split into 4 x 4 cells of their exact solid angle,
    each cell's radiance x solid angle added to the texel holding its centre. The faces' integral
    of radiance x solid angle equals the image's up to the smooth part's sampling (< 0.1 %).
    """
    img = np.asarray(image, dtype=np.float32)
    height, width = img.shape[:2]
    row_sr = equirect_pixel_solid_angles(height)
    peak = img.max(axis=2)
    order = np.argsort(peak, axis=None)
    cum = np.cumsum(np.broadcast_to(row_sr[:, None], peak.shape).ravel()[order])
    level = float(peak.ravel()[order[min(int(np.searchsorted(cum, BRIGHT_QUANTILE * cum[-1])), order.size - 1)]])
    scale = np.ones_like(peak)
    bright = peak > level
    scale[bright] = level / peak[bright]
    base = img * scale[..., None]
    faces = sample_equirect(base, face_texel_directions(face_size), up=up).astype(np.float64)
    rows, cols = np.nonzero(bright)
    if rows.size:
        excess = (img - base)[rows, cols].astype(np.float64)  # (M, C)
        k = _BRIGHT_SUBDIVISIONS
        sub = (np.arange(k) + 0.5) / k
        th_edges = np.pi * (rows[:, None] + np.arange(k + 1)[None, :] / k) / height  # (M, k + 1)
        cell_sr = (np.cos(th_edges[:, :-1]) - np.cos(th_edges[:, 1:])) * (2.0 * np.pi / width / k)  # (M, k)
        th = np.pi * (rows[:, None] + sub[None, :]) / height  # (M, k) cell centres
        u = (cols[:, None] + sub[None, :]) / width  # (M, k)
        ph = np.pi - 2.0 * np.pi * u if up == "z" else 2.0 * np.pi * u - np.pi
        st, ct = np.sin(th)[:, :, None], np.cos(th)[:, :, None]  # (M, k_th, 1)
        a, b = st * np.cos(ph)[:, None, :], st * np.sin(ph)[:, None, :]  # (M, k_th, k_ph)
        c = np.broadcast_to(ct, a.shape)
        d = np.stack([a, b, c] if up == "z" else [a, c, b], axis=-1).reshape(-1, 3)
        f, i, j = directions_to_texels(d, face_size)
        texel = (f * face_size + i) * face_size + j
        energy = np.broadcast_to(excess[:, None, None, :] * cell_sr[:, :, None, None], a.shape + excess.shape[1:])
        energy = energy.reshape(-1, excess.shape[1])
        n = 6 * face_size * face_size
        sums = np.stack([np.bincount(texel, energy[:, ch], n) for ch in range(energy.shape[1])], axis=1)
        faces += (sums / texel_solid_angles(face_size).reshape(-1, 1)).reshape(faces.shape)
    return faces.astype(np.float32)


def rotate_cubemap(faces: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """Faces (6, R, R, C) of the same environment seen in a frame where ``d_new = rotation @ d_old``.

    Axis permutations (such as TARGET_TO_Y_UP) map texels onto texels exactly.
    """
    rotation = np.asarray(rotation, dtype=np.float64)
    new_dirs = face_texel_directions(faces.shape[1]).astype(np.float64)
    old_dirs = new_dirs @ rotation  # row vectors: d_old = R^T d_new
    return sample_cubemap(faces, old_dirs, bilinear=not _is_signed_permutation(rotation))


def _is_signed_permutation(rotation: np.ndarray) -> bool:
    rounded = np.round(rotation)
    return bool(np.allclose(rotation, rounded) and np.all(np.abs(rounded).sum(axis=0) == 1))
