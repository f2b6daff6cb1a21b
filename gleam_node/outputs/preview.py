"""Pictures of a cubemap estimate: a virtual mirror sphere, a diffuse sphere, and a comparison sheet.

Pure functions on arrays. Faces are ``(6, R, R, 3)`` float32 linear RGB in the order and orientation
of :mod:`gleam_node.mapping.cubemap`, cube axes = the frame the caller chose (gleam's target frame: z out of
the marker, i.e. "up" in the room). Images come back as linear ``(S, S, 3)`` float32 until
:func:`tonemap_srgb8` turns them into ``uint8`` sRGB, RGB order.

The comparison sheet adds, per estimate, a map of its luminance error against the first row (the
ground truth), so that missing or wrong regions stand out. The spheres are seen orthographically by a viewer at ``DEFAULT_VIEW_FROM`` (the unit direction from
the sphere to the viewer) with ``up`` as the image's up. A mirror sphere shows, at each pixel, the
radiance arriving from the reflected view ray; a diffuse sphere shows ``albedo * E(n) / pi`` with the
irradiance ``E`` from the cubemap's nine spherical-harmonic coefficients
(:func:`gleam_node.mapping.lighting.sh9_coefficients` / :func:`~gleam_node.mapping.lighting.sh9_irradiance`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from gleam_node.mapping import cubemap, lighting
from gleam_node.capture.colour import linear_to_srgb8
from gleam_node.outputs.files import remap_cubemap, remap_equirect

log = logging.getLogger(__name__)

# Slightly above the horizon, looking towards +y: shows the sky and the floor in the mirror sphere.
DEFAULT_VIEW_FROM = (0.0, -math.cos(math.radians(20.0)), math.sin(math.radians(20.0)))
DEFAULT_UP = (0.0, 0.0, 1.0)
# Linear value of the backdrop outside the spheres (mid-dark grey once tone-mapped).
BACKGROUND_LINEAR = np.array([0.02, 0.02, 0.025], dtype=np.float32)


class PreviewError(ValueError):
    """Bad input to a preview function (wrong shape, non-finite exposure, ...)."""


def _check_faces(faces: np.ndarray, where: str) -> np.ndarray:
    return cubemap.check_faces(faces, where, PreviewError, np.float32)


def _view_basis(view_from: Sequence[float], up: Sequence[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    v = np.asarray(view_from, dtype=np.float64)
    v = v / np.linalg.norm(v)
    up_v = np.asarray(up, dtype=np.float64)
    up_v = up_v - np.dot(up_v, v) * v  # image up = the part of `up` perpendicular to the view
    norm = np.linalg.norm(up_v)
    if norm < 1e-6:
        raise PreviewError("sphere view: up is parallel to the view direction")
    up_v /= norm
    right = np.cross(-v, up_v)  # forward x up = right for a right-handed viewer
    return v, up_v, right


def sphere_normals(
    size_px: int, *, view_from: Sequence[float] = DEFAULT_VIEW_FROM, up: Sequence[float] = DEFAULT_UP
) -> tuple[np.ndarray, np.ndarray]:
    """Unit surface normals (S, S, 3) float64 of a unit sphere filling an S x S image, and its mask (S, S) bool.

    Pixel (row i, col j) has image coordinates ``u = 2 (j + 0.5) / S - 1`` (right) and
    ``w = 1 - 2 (i + 0.5) / S`` (up); inside the disk ``u^2 + w^2 < 1`` the normal is
    ``u * right + w * up + sqrt(1 - u^2 - w^2) * view_from``. Outside the mask normals are zero.
    """
    if size_px < 2:
        raise PreviewError(f"sphere view: size_px must be at least 2, got {size_px}")
    v, up_v, right = _view_basis(view_from, up)
    c = (np.arange(size_px, dtype=np.float64) + 0.5) * (2.0 / size_px) - 1.0
    w, u = np.meshgrid(-c, c, indexing="ij")
    r2 = u * u + w * w
    mask = r2 < 1.0
    z = np.sqrt(np.clip(1.0 - r2, 0.0, 1.0))
    normals = u[..., None] * right  # in place from here: (u right + w up) + z v, one (S, S, 3) array
    normals += w[..., None] * up_v
    normals += z[..., None] * v
    normals[~mask] = 0.0
    return normals, mask


def render_mirror_sphere(
    faces: np.ndarray,
    size_px: int = 128,
    *,
    view_from: Sequence[float] = DEFAULT_VIEW_FROM,
    up: Sequence[float] = DEFAULT_UP,
) -> np.ndarray:
    """Linear image (S, S, 3) float32 of a perfect mirror sphere lit by ``faces`` (6, R, R, 3).

    The centre pixel reflects ``view_from`` (the environment behind the viewer); the rim reflects
    ``-view_from``. Outside the sphere: ``BACKGROUND_LINEAR``. Looked up with ``files.remap_cubemap``.
    """
    faces = _check_faces(faces, "mirror sphere")
    normals, mask = sphere_normals(size_px, view_from=view_from, up=up)
    v, _, _ = _view_basis(view_from, up)
    d = -v  # the view ray travels from the viewer towards the sphere
    along = normals @ d
    along *= 2.0
    reflected = along[..., None] * normals  # in place from here: d - 2 (n . d) n
    del normals, along
    np.subtract(d, reflected, out=reflected)
    reflected[~mask] = d  # (outside the sphere: any direction, overwritten below)
    image = remap_cubemap(faces, reflected)
    image[~mask] = BACKGROUND_LINEAR
    return image


def render_diffuse_sphere(
    faces: np.ndarray,
    size_px: int = 128,
    *,
    albedo: float = 0.8,
    view_from: Sequence[float] = DEFAULT_VIEW_FROM,
    up: Sequence[float] = DEFAULT_UP,
) -> np.ndarray:
    """Linear image (S, S, 3) float32 of a Lambertian sphere (``albedo``) lit by ``faces`` (6, R, R, 3).

    Radiance ``albedo * E(n) / pi`` with the SH9 irradiance ``E`` (Ramamoorthi & Hanrahan), so a
    uniform environment of radiance L gives a uniform sphere of ``albedo * L``.
    """
    faces = _check_faces(faces, "diffuse sphere")
    if not (0.0 <= albedo <= 1.0):
        raise PreviewError(f"diffuse sphere: albedo must be in [0, 1], got {albedo}")
    normals, mask = sphere_normals(size_px, view_from=view_from, up=up)
    coeffs = lighting.sh9_coefficients(faces)
    irradiance = np.asarray(lighting.sh9_irradiance(coeffs, normals[mask]), dtype=np.float64)
    image = np.empty((size_px, size_px, 3), dtype=np.float32)
    image[:] = BACKGROUND_LINEAR
    # SH9 rings slightly negative behind a strong light; radiance cannot be.
    image[mask] = np.clip(irradiance * (albedo / math.pi), 0.0, None).astype(np.float32)
    return image


def auto_exposure(linear: np.ndarray, *, key: float = 0.3) -> float:
    """A scale that puts the log-average luminance of ``linear`` (..., 3) at ``key`` (Reinhard 2002).

    Use the ground truth's exposure for every estimate so that brightness errors stay visible.
    Returns 1.0 for an all-black input.
    """
    lum = lighting.luminance(np.asarray(linear, dtype=np.float64)).ravel()
    lum = lum[np.isfinite(lum) & (lum > 0.0)]
    if lum.size == 0:
        return 1.0
    log_average = float(np.exp(np.mean(np.log(lum + 1e-6))))
    return key / max(log_average, 1e-12)


def tonemap_srgb8(linear: np.ndarray, exposure: float = 1.0) -> np.ndarray:
    """8-bit sRGB (..., 3) uint8 of linear RGB (..., 3): scale by ``exposure``, Reinhard on luminance, sRGB curve.

    Reinhard's ``L / (1 + L)`` keeps a 1000x brighter sun from washing out the rest; applying it to
    luminance keeps hues. Non-finite values become black.
    """
    if not (math.isfinite(exposure) and exposure > 0.0):
        raise PreviewError(f"tone map: exposure must be a positive finite number, got {exposure}")
    linear = np.asarray(linear)
    pixels = linear.reshape(-1, linear.shape[-1])
    out = np.empty(pixels.shape, np.uint8)
    for p0 in range(0, pixels.shape[0], _TONEMAP_BLOCK):  # blocks: float64 temporaries of ~1 MB, not 30
        x = np.nan_to_num(
            np.asarray(pixels[p0 : p0 + _TONEMAP_BLOCK], dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0
        )
        x = np.clip(x, 0.0, None) * exposure
        lum = lighting.luminance(x)
        scale = np.where(lum > 0.0, 1.0 / (1.0 + lum), 1.0)
        out[p0 : p0 + _TONEMAP_BLOCK] = linear_to_srgb8(np.clip(x * scale[..., None], 0.0, 1.0))
    return out.reshape(linear.shape)


_TONEMAP_BLOCK = 1 << 15


# |ln(estimate / truth)| of luminance that maps to the top of the colour scale (a factor e ~ 2.7).
ERROR_SCALE_MAX_LN = 1.0


def log_error_image(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per-pixel ``|ln(L_est / L_truth)|`` (...) float64 of two linear RGB images (..., 3) of one shape.

    A floor of 1e-3 x the truth's mean luminance keeps black texels finite (a missing estimate of a
    dark region is a small error, of a bright one a large error).
    """
    est = lighting.luminance(np.clip(np.nan_to_num(np.asarray(estimate, dtype=np.float64)), 0.0, None))
    ref = lighting.luminance(np.clip(np.nan_to_num(np.asarray(truth, dtype=np.float64)), 0.0, None))
    if est.shape != ref.shape:
        raise PreviewError(f"error map: estimate {est.shape} and truth {ref.shape} differ in shape")
    floor = max(float(ref.mean()) * 1e-3, 1e-9)
    return np.abs(np.log((est + floor) / (ref + floor)))


def error_colours(error_ln: np.ndarray, *, scale_max_ln: float = ERROR_SCALE_MAX_LN) -> np.ndarray:
    """RGB (..., 3) uint8 of errors (...) in ln units: black = exact, yellow-white >= ``scale_max_ln``."""
    level = np.clip(np.asarray(error_ln, dtype=np.float64) / scale_max_ln, 0.0, 1.0)
    level8 = np.round(level * 255.0).astype(np.uint8)
    flat = level8.reshape(1, -1)
    bgr = cv2.applyColorMap(flat, cv2.COLORMAP_INFERNO).reshape(*level8.shape, 3)
    return np.ascontiguousarray(bgr[..., ::-1])


@dataclasses.dataclass(frozen=True)
class PreviewRow:
    """One row of the comparison sheet: a cubemap and the text beside it.

    ``faces``: (6, R, R, 3) float32 linear RGB in the target frame (z up), or None when that
    estimate does not exist (the row then says so). ``lines``: label lines, the first in bold.
    """

    lines: tuple[str, ...]
    faces: np.ndarray | None


_FONT = cv2.FONT_HERSHEY_SIMPLEX
_TEXT = (235, 235, 235)
_DIM = (170, 170, 170)


def _put_lines(canvas: np.ndarray, lines: Sequence[str], x: int, y: int, scale: float) -> None:
    line_h = int(round(22 * scale / 0.5))
    for k, line in enumerate(lines):
        colour, thickness = (_TEXT, 2) if k == 0 else (_DIM, 1)
        cv2.putText(canvas, line, (x, y + k * line_h), _FONT, scale, colour, thickness, cv2.LINE_AA)


def comparison_sheet(
    rows: Sequence[PreviewRow],
    *,
    tile_px: int = 160,
    exposure: float | None = None,
    title: str = "",
    label_width_px: int = 300,
) -> np.ndarray:
    """Comparison picture (H, W, 3) uint8 sRGB, RGB order.

    One row per entry of ``rows``; the first is the reference (ground truth). Four columns: the
    cubemap as an equirect image (target frame, z up, +x at the centre, height ``tile_px``), a mirror
    sphere and a diffuse sphere rendered with it, and the equirect of ``|ln(L / L_truth)|`` (black =
    right, bright = off by a factor e or more; empty for the reference row). Every row uses the same
    ``exposure`` (default: the reference's :func:`auto_exposure`), so a too-dark or too-bright
    estimate looks too dark or too bright.
    """
    if not rows:
        raise PreviewError("comparison sheet: no rows")
    if tile_px < 16:
        raise PreviewError(f"comparison sheet: tile_px must be at least 16, got {tile_px}")
    reference = rows[0].faces
    reference_equirect = None
    if reference is not None:
        reference = _check_faces(reference, "comparison sheet reference row")
        reference_equirect = cubemap.cubemap_to_equirect(reference, tile_px, up="z")
    if exposure is None:
        exposure = auto_exposure(reference) if reference is not None else 1.0
    pad = 8
    header_h = 56 if title else 34
    col_widths = (2 * tile_px, tile_px, tile_px, 2 * tile_px)
    width = label_width_px + sum(col_widths) + pad * (len(col_widths) + 1)
    height = header_h + len(rows) * (tile_px + pad) + pad
    canvas = np.full((height, width, 3), 32, dtype=np.uint8)
    x_cols = []
    x = label_width_px + pad
    for w in col_widths:
        x_cols.append(x)
        x += w + pad
    if title:
        _put_lines(canvas, [title], pad, 22, 0.55)
    headers = (
        "environment (equirect, z up)",
        "mirror sphere",
        "diffuse sphere",
        f"error |ln(L/L_truth)|, bright = {ERROR_SCALE_MAX_LN:g}+",
    )
    for xc, text in zip(x_cols, headers):
        cv2.putText(canvas, text, (xc, header_h - 10), _FONT, 0.42, _DIM, 1, cv2.LINE_AA)
    for k, row in enumerate(rows):
        y = header_h + k * (tile_px + pad)
        _put_lines(canvas, row.lines, pad, y + 22, 0.5)
        if row.faces is None:
            cv2.putText(canvas, "no estimate", (x_cols[0] + 10, y + tile_px // 2), _FONT, 0.6, _DIM, 1, cv2.LINE_AA)
            continue
        faces = _check_faces(row.faces, f"comparison sheet row {k}")
        equirect = cubemap.cubemap_to_equirect(faces, tile_px, up="z")
        tiles = [
            tonemap_srgb8(equirect, exposure),
            tonemap_srgb8(render_mirror_sphere(faces, tile_px), exposure),
            tonemap_srgb8(render_diffuse_sphere(faces, tile_px), exposure),
        ]
        if k > 0 and reference_equirect is not None:
            tiles.append(error_colours(log_error_image(equirect, reference_equirect)))
        for xc, tile in zip(x_cols, tiles):
            canvas[y : y + tile.shape[0], xc : xc + tile.shape[1]] = tile
    return canvas


def encode_png(image_rgb: np.ndarray) -> bytes:
    """PNG bytes of an RGB (H, W, 3) uint8 image."""
    image_rgb = np.asarray(image_rgb)
    if image_rgb.dtype != np.uint8 or image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
        raise PreviewError(f"png: need an (H, W, 3) uint8 image, got {image_rgb.shape} {image_rgb.dtype}")
    ok, buffer = cv2.imencode(".png", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise PreviewError("png: OpenCV could not encode the image")
    return buffer.tobytes()


def write_comparison_png(path: str | Path, rows: Sequence[PreviewRow], **sheet_options) -> Path:
    """Render :func:`comparison_sheet` and write it to ``path`` atomically; returns the path."""
    from gleam_node.outputs.files import write_bytes_atomic

    path = Path(path)
    write_bytes_atomic(path, encode_png(comparison_sheet(rows, **sheet_options)))
    log.info("wrote %s", path)
    return path


# --- still photos of a ball (camera-frame maps) ---------------------------------------------------

# Camera frame (x right, y down, z forward) -> a viewing frame with z up (the camera's up, -y) and
# +x towards the camera (-z), so that an equirect of it is centred on what the ball shows the most.
CAMERA_TO_VIEW = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def camera_equirect_linear(faces_camera: np.ndarray, height: int) -> np.ndarray:
    """Linear equirect (height, 2 height, 3) float32 of a camera-frame map, the camera's up at the top
    and the direction towards the camera at the centre column (behind the ball at the left and
    right edges)."""
    faces = _check_faces(faces_camera, "camera equirect")
    # d_view = CAMERA_TO_VIEW d_camera: look the view directions up in the camera-frame faces.
    return remap_equirect(faces, int(height), "z", CAMERA_TO_VIEW)


def camera_equirect_srgb8(
    faces_camera: np.ndarray, height: int, exposure: float | None = None, *, linear: np.ndarray | None = None
) -> np.ndarray:
    """Tone-mapped (Reinhard) :func:`camera_equirect_linear` (height, 2 height, 3) uint8. ``exposure``
    defaults to :func:`auto_exposure` of the map; ``linear``: that equirect already made (at any
    height: area-resized to ``height``)."""
    faces = _check_faces(faces_camera, "camera equirect")
    if linear is None:
        linear = camera_equirect_linear(faces, height)
    elif linear.shape[0] != int(height):
        linear = cv2.resize(
            linear,
            (2 * int(height), int(height)),
            interpolation=cv2.INTER_AREA if linear.shape[0] > height else cv2.INTER_LINEAR,
        )
    return tonemap_srgb8(linear, auto_exposure(faces) if exposure is None else exposure)


def ball_beside_photo(
    photo_linear: np.ndarray,
    circle_xyr: Sequence[float],
    faces_camera: np.ndarray,
    *,
    reflectance: float = 1.0,
    tile_px: int = 256,
    equirect_height_px: int | None = None,
    equirect_linear: np.ndarray | None = None,
) -> np.ndarray:
    """Preview sheet (H, W, 3) uint8: the photo's ball, the ball re-rendered from the map, and the
    unwrapped map, all with one Reinhard exposure (set on the photo's ball, so equal brightness means
    the map reproduces the photo).

    photo_linear: (H, W, 3) linear RGB; circle_xyr: the ball's image circle (x, y, r) in pixels;
    faces_camera: the camera-frame map (6, R, R, 3). The re-rendered ball is an orthographic mirror
    sphere seen from the camera (its centre reflects -z), times ``reflectance``. ``equirect_linear``:
    :func:`camera_equirect_linear` of the map if already made.
    """
    faces = _check_faces(faces_camera, "ball preview")
    x, y, r = (float(v) for v in circle_xyr)
    if not r > 0:
        raise PreviewError(f"ball preview: radius must be > 0, got {r}")
    half = 1.2 * r  # the crop shows a margin of 20 % of r around the ball
    src = np.float32([[x - half, y - half], [x + half, y - half], [x - half, y + half]])
    dst = np.float32([[-0.5, -0.5], [tile_px - 0.5, -0.5], [-0.5, tile_px - 0.5]])
    crop = cv2.warpAffine(
        np.asarray(photo_linear, dtype=np.float32),
        cv2.getAffineTransform(src, dst),
        (tile_px, tile_px),
        flags=cv2.INTER_AREA if 2 * half > tile_px else cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=tuple(float(v) for v in BACKGROUND_LINEAR),
    )
    ball_px = max(2, int(round(tile_px * r / half)))
    ball = render_mirror_sphere(faces, ball_px, view_from=(0.0, 0.0, -1.0), up=(0.0, -1.0, 0.0))
    ball *= np.float32(reflectance)  # (in place: the same float32 products)
    rendered = np.empty_like(crop)
    rendered[:] = BACKGROUND_LINEAR
    o = (tile_px - ball_px) // 2
    rendered[o : o + ball_px, o : o + ball_px] = ball
    del ball
    yy, xx = np.ogrid[0:tile_px, 0:tile_px]  # (broadcast: the same distances without two int64 grids)
    inside = np.hypot(xx - (tile_px - 1) / 2, yy - (tile_px - 1) / 2) < tile_px * r / half / 2
    exposure = auto_exposure(crop[inside]) if np.any(inside) else auto_exposure(crop)
    del inside
    photo_tile = tonemap_srgb8(crop, exposure)
    rendered_tile = tonemap_srgb8(rendered, exposure)
    del crop, rendered  # (before the unwrapped map's resize and tone map)
    eq_h = int(equirect_height_px or tile_px)
    equirect = camera_equirect_srgb8(faces, eq_h, exposure / max(reflectance, 1e-6), linear=equirect_linear)
    pad, head = 8, 28
    width = 2 * tile_px + 2 * eq_h + 4 * pad
    canvas = np.full((head + max(tile_px, eq_h) + pad, width, 3), 32, dtype=np.uint8)
    # The circle the map was made from, on the photo (a wrong circle shows at a glance).
    c = (tile_px - 1) / 2.0
    cv2.circle(
        photo_tile,
        (int(round(c * 16)), int(round(c * 16))),
        int(round(tile_px * r / half / 2 * 16)),
        _CIRCLE,
        1,
        cv2.LINE_AA,
        shift=4,
    )
    tiles = (photo_tile, rendered_tile, equirect)
    labels = ("photo", "re-rendered from the map", "unwrapped (camera up, centre = towards the camera)")
    xc = pad
    for tile, label in zip(tiles, labels):
        canvas[head : head + tile.shape[0], xc : xc + tile.shape[1]] = tile
        cv2.putText(canvas, label, (xc, head - 9), _FONT, 0.45, _DIM, 1, cv2.LINE_AA)
        xc += tile.shape[1] + pad
    return canvas


_CIRCLE = (255, 64, 160)


def candidates_sheet(
    photo_srgb8: np.ndarray, circles: Sequence[tuple[float, float, float, float]], *, max_width_px: int = 1280
) -> np.ndarray:
    """The photo (H, W, 3) uint8 sRGB RGB, at most ``max_width_px`` wide, with numbered circles
    (x, y, r, score) in photo pixels and their scores: what ``--ball X,Y,R`` could choose from."""
    img = np.asarray(photo_srgb8)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise PreviewError(f"candidates: expected (H, W, 3) uint8, got {img.shape} {img.dtype}")
    h, w = img.shape[:2]
    s = min(1.0, max_width_px / w)
    sheet = (
        cv2.resize(img, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
        if s < 1
        else img.copy()
    )
    sheet = np.ascontiguousarray(sheet)
    thick = max(1, round(sheet.shape[1] / 640))
    for k, (x, y, r, score) in enumerate(circles, start=1):
        cx, cy, cr = ((x + 0.5) * s - 0.5), ((y + 0.5) * s - 0.5), r * s
        centre = (int(round(cx * 16)), int(round(cy * 16)))
        cv2.circle(sheet, centre, int(round(cr * 16)), (0, 0, 0), thick + 2, cv2.LINE_AA, shift=4)
        cv2.circle(sheet, centre, int(round(cr * 16)), _CIRCLE, thick, cv2.LINE_AA, shift=4)
        label = f"{k}: {score:.2f}"
        font = 0.5 * thick + 0.2
        (tw, th), _ = cv2.getTextSize(label, _FONT, font, thick + 2)
        org = (
            int(np.clip(cx - 0.5 * tw, 2, sheet.shape[1] - tw - 2)),
            int(np.clip(cy - cr - 6, th + 2, sheet.shape[0] - 4)),
        )
        for colour, t in (((0, 0, 0), thick + 2), ((255, 255, 255), thick)):
            cv2.putText(sheet, label, org, _FONT, font, colour, t, cv2.LINE_AA)
    return sheet
