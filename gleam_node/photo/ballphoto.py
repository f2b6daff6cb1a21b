"""Synthetic photos of a chrome ball in a cluttered room, with ground truth (tests, benches, docs).

An environment (a cube map, lights at infinity) is seen by a pinhole camera: the background is the
environment along each camera ray, the ball is a perfect mirror sphere (supersampled, so its
silhouette is anti-aliased like a real photo's), and clutter can be drawn around it: flat and
textured discs, rings, a matte ball, bricks and lines — the things plain circle detectors pick.
Everything is linear RGB in the camera frame (OpenCV: x right, y down, z forward).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from gleam_node.capture.colour import linear_to_srgb
from gleam_node.capture.intrinsics import Intrinsics
from gleam_node.mapping import cubemap
from gleam_node.pose.ballfinder import cone_outline, kasa_circle_fit

# Camera frame -> target frame (z up) for a camera looking along the target's +y, level: the
# columns are the camera's x, y, z axes in the target frame.
LEVEL_CAMERA_TO_TARGET = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def camera_faces(faces_target: np.ndarray, camera_to_target: np.ndarray = LEVEL_CAMERA_TO_TARGET) -> np.ndarray:
    """The environment ``faces_target`` (6, R, R, 3) re-expressed as a camera-frame cube map (6, R, R, 3)."""
    r = faces_target.shape[1]
    d = cubemap.face_texel_directions(r).reshape(-1, 3)
    return (
        cubemap.sample_cubemap(faces_target, d @ np.asarray(camera_to_target).T).reshape(6, r, r, 3).astype(np.float32)
    )


def sphere_circle(centre_cam: np.ndarray, radius: float, intr: Intrinsics, n: int = 360) -> tuple[float, float, float]:
    """The image circle (x, y, r) best fitting a camera-frame sphere's silhouette (its exact outline
    is an ellipse off the optical axis)."""
    c = np.asarray(centre_cam, dtype=np.float64)
    dist = float(np.linalg.norm(c))
    return kasa_circle_fit(cone_outline(c / dist, math.asin(radius / dist), intr, n=n))


def _rays(intr: Intrinsics, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    k = intr.camera_matrix
    u = (xs - k[0, 2]) / k[0, 0]
    v = (ys - k[1, 2]) / k[1, 1]
    d = np.stack([u, v, np.ones_like(u)], axis=-1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def background(faces_cam: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """The environment seen directly by the camera, (H, W, 3) float32 linear."""
    ys, xs = np.mgrid[0 : intr.height, 0 : intr.width].astype(np.float64)
    d = _rays(intr, xs.ravel(), ys.ravel())
    return cubemap.sample_cubemap(faces_cam, d).reshape(intr.height, intr.width, 3).astype(np.float32)


def draw_ball(
    image: np.ndarray,
    faces_cam: np.ndarray,
    intr: Intrinsics,
    centre_cam,
    radius: float,
    *,
    reflectance: float = 1.0,
    supersample: int = 4,
) -> np.ndarray:
    """``image`` (H, W, 3) linear with a mirror sphere drawn in (anti-aliased); returns a new array."""
    out = np.array(image, dtype=np.float32, copy=True)
    c = np.asarray(centre_cam, dtype=np.float64)
    x, y, r = sphere_circle(c, radius, intr)
    pad = 0.15 * r + 3
    x0, y0 = max(int(x - r - pad), 0), max(int(y - r - pad), 0)
    x1, y1 = min(int(x + r + pad) + 1, intr.width), min(int(y + r + pad) + 1, intr.height)
    if x1 <= x0 or y1 <= y0:
        return out
    ys, xs = np.mgrid[y0:y1, x0:x1].astype(np.float64)
    s = supersample
    offs = (np.arange(s) + 0.5) / s - 0.5
    acc = np.zeros(xs.shape + (3,))
    cover = np.zeros(xs.shape)
    for oy in offs:
        for ox in offs:
            d = _rays(intr, (xs + ox).ravel(), (ys + oy).ravel())
            b = d @ c
            disc = b * b - (c @ c - radius * radius)
            hit = disc > 0
            t = b - np.sqrt(np.where(hit, disc, 0.0))
            n = (d * t[:, None] - c) / radius
            refl = d - 2.0 * np.sum(d * n, axis=1, keepdims=True) * n
            col = np.zeros((d.shape[0], 3))
            col[hit] = cubemap.sample_cubemap(faces_cam, refl[hit]) * reflectance
            acc += col.reshape(xs.shape + (3,))
            cover += hit.reshape(xs.shape)
    cover /= s * s
    acc /= s * s
    region = out[y0:y1, x0:x1]
    out[y0:y1, x0:x1] = (region * (1.0 - cover[..., None]) + acc).astype(np.float32)
    return out


def _aa_mask(shape, x: float, y: float, r: float, ring: float | None = None) -> np.ndarray:
    """Anti-aliased disc (or ring of width ``ring``) coverage (H, W) float32."""
    h, w = shape
    ys, xs = np.mgrid[0:h, 0:w]
    dist = np.hypot(xs - x, ys - y)
    m = np.clip(r + 0.5 - dist, 0.0, 1.0)
    if ring is not None:
        m = np.minimum(m, np.clip(dist - (r - ring) + 0.5, 0.0, 1.0))
    return m.astype(np.float32)


def add_clutter(image: np.ndarray, avoid: tuple[float, float, float], *, seed: int = 0, count: int = 10) -> np.ndarray:
    """Distractors drawn around (not over) the circle ``avoid`` = (x, y, r): flat and textured discs of
    similar size, rings, a matte shaded ball, bricks and lines. Returns a new linear image."""
    rng = np.random.default_rng(seed)
    out = np.array(image, dtype=np.float32, copy=True)
    h, w = out.shape[:2]
    ax, ay, ar = avoid
    level = float(np.median(out)) + 1e-3
    # Bricks and lines first (background texture), kept off the ball.
    ball_mask = _aa_mask((h, w), ax, ay, 1.15 * ar + 4)
    texture = np.zeros((h, w, 3), np.float32)
    bh = max(8, int(ar * 0.3))
    for row in range(0, h, bh):
        shift = (row // bh % 2) * bh
        for col in range(-shift, w, 2 * bh):
            colour = level * rng.uniform(0.4, 1.6, 3)
            cv2.rectangle(texture, (col + 1, row + 1), (col + 2 * bh - 2, row + bh - 2), colour.tolist(), -1)
    brick_area = np.zeros((h, w), np.float32)
    bx0, by0 = int(rng.uniform(0, w * 0.5)), int(rng.uniform(0, h * 0.5))
    brick_area[by0 : by0 + h // 3, bx0 : bx0 + w // 3] = 1.0
    for _ in range(6):
        p = (int(rng.uniform(0, w)), int(rng.uniform(0, h)))
        q = (int(rng.uniform(0, w)), int(rng.uniform(0, h)))
        cv2.line(brick_area, p, q, 1.0, 2, cv2.LINE_AA)
        cv2.line(texture, p, q, (level * 3.0,) * 3, 2, cv2.LINE_AA)
    keep = (brick_area * (1.0 - ball_mask))[..., None]
    out = out * (1 - keep) + texture * keep
    placed = [(ax, ay, ar)]
    kinds = ["flat", "textured", "ring", "matte", "flat", "textured", "ring", "flat", "textured", "matte"]
    for k in range(count):
        kind = kinds[k % len(kinds)]
        for _ in range(200):
            r = ar * rng.uniform(0.6, 1.5)
            x, y = rng.uniform(r + 2, w - r - 2), rng.uniform(r + 2, h - r - 2)
            if all(math.hypot(x - px, y - py) > r + pr + 6 for px, py, pr in placed):
                break
        else:
            continue
        placed.append((x, y, r))
        m = _aa_mask((h, w), x, y, r, ring=3.0 if kind == "ring" else None)[..., None]
        if kind in ("flat", "ring"):
            fill = np.broadcast_to((level * rng.uniform(0.3, 4.0, 3)).astype(np.float32), out.shape)
        elif kind == "textured":
            noise = rng.uniform(0.2, 3.0, (max(4, int(r / 4)), max(4, int(r / 4)), 3)).astype(np.float32)
            fill = np.zeros_like(out)
            x0, y0 = int(x - r) - 1, int(y - r) - 1
            size = int(2 * r) + 3
            tile = cv2.resize(noise, (size, size), interpolation=cv2.INTER_NEAREST) * level
            ys0, xs0 = max(y0, 0), max(x0, 0)
            ys1, xs1 = min(y0 + size, h), min(x0 + size, w)
            fill[ys0:ys1, xs0:xs1] = tile[ys0 - y0 : ys1 - y0, xs0 - x0 : xs1 - x0]
        else:  # matte: a Lambertian ball lit from the upper left
            ys, xs = np.mgrid[0:h, 0:w]
            nx, ny = (xs - x) / r, (ys - y) / r
            nz = np.sqrt(np.clip(1 - nx * nx - ny * ny, 0, 1))
            light = np.array([-0.5, -0.6, 0.62])
            shade = np.clip(nx * light[0] + ny * light[1] + nz * light[2], 0, None) + 0.05
            fill = (shade[..., None] * level * 3.0 * rng.uniform(0.5, 1.0, 3)).astype(np.float32)
        out = out * (1 - m) + fill * m
    return out.astype(np.float32)


def ball_photo(
    faces_cam: np.ndarray,
    intr: Intrinsics,
    circle_xy_r: tuple[float, float, float],
    *,
    reflectance: float = 0.8,
    clutter_seed: int | None = 0,
) -> tuple[np.ndarray, np.ndarray, tuple[float, float, float]]:
    """(linear image (H, W, 3), the unit sphere's camera-frame centre (3,), its true image circle) of a
    mirror ball whose circle is about ``circle_xy_r`` = (x, y, r) pixels, in front of the environment,
    with clutter around it unless ``clutter_seed`` is None."""
    x, y, r = circle_xy_r
    k = intr.camera_matrix
    ray = np.array([(x - k[0, 2]) / k[0, 0], (y - k[1, 2]) / k[1, 1], 1.0])
    centre = ray / np.linalg.norm(ray) / math.sin(math.atan(r / k[0, 0]))
    truth = sphere_circle(centre, 1.0, intr)
    image = background(faces_cam, intr)
    if clutter_seed is not None:
        image = add_clutter(image, truth, seed=clutter_seed)
    return draw_ball(image, faces_cam, intr, centre, 1.0, reflectance=reflectance), centre, truth


def to_srgb8(linear: np.ndarray, exposure: float = 1.0) -> np.ndarray:
    """8-bit sRGB RGB (H, W, 3) uint8 of linear RGB scaled by ``exposure``, clipped like a camera."""
    x = np.clip(np.asarray(linear, dtype=np.float64) * exposure, 0.0, 1.0)
    return np.round(linear_to_srgb(x) * 255.0).astype(np.uint8)


def _log_luminance_pearson(a: np.ndarray, b: np.ndarray) -> float:
    """Pearson correlation of log luminance of two linear RGB arrays (..., 3) of one shape, unweighted:
    for a subset of texels (map_agreement's), where ``mirror_ball.log_luminance_correlation``
    weighs whole faces by solid angle."""
    from gleam_node.mapping.lighting import luminance

    la = np.log(np.maximum(luminance(np.asarray(a, dtype=np.float64)), 1e-6)).ravel()
    lb = np.log(np.maximum(luminance(np.asarray(b, dtype=np.float64)), 1e-6)).ravel()
    return float(np.corrcoef(la, lb)[0, 1])


def map_agreement(
    faces: np.ndarray,
    idw_mask: np.ndarray,
    faces_truth: np.ndarray,
    towards_camera: np.ndarray,
    *,
    face_size: int = 16,
    within_deg: float = 120.0,
    white: float | None = None,
) -> tuple[float, int]:
    """(log-luminance correlation, texels compared) of a composed camera-frame map and the true one.

    Both are area-averaged to ``face_size`` (a ball a few dozen pixels wide resolves a few degrees,
    so the comparison is at the ball's resolution, not the reference's), and compared where the
    map was reached by samples (IDW, not filled) within ``within_deg`` of the direction towards the
    camera. ``white``: the radiance at which the photo clipped (8-bit photos), applied to the truth
    first, so that a window brighter than the camera's white is compared with what the camera saw.
    """
    from gleam_node.outputs.metrics import resample_faces

    est = resample_faces(faces, face_size)
    truth = np.asarray(faces_truth, dtype=np.float32)
    tru = resample_faces(truth if white is None else np.minimum(truth, np.float32(white)), face_size)
    reached = resample_faces(np.asarray(idw_mask, np.float32)[..., None], face_size)[..., 0] >= 0.5
    d = cubemap.face_texel_directions(face_size)
    t = np.asarray(towards_camera, dtype=np.float64)
    keep = reached & (d @ (t / np.linalg.norm(t)) >= math.cos(math.radians(within_deg)))
    return _log_luminance_pearson(est[keep], tru[keep]), int(np.count_nonzero(keep))
