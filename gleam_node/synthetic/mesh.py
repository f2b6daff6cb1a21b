"""The synthetic scene's mesh objects: a reflective mesh (and its occluder) drawn by ray casting.

Used by gleam_node.synthetic when the scene renders a target file's mesh (``synthetic:target=FILE``
or ``gleam-node run --camera synthetic --target FILE``). Each pixel over the mesh's bounding sphere
casts one camera ray (gleam_node.sampling.raycast: Embree or the numba BVH); on a reflective
triangle the ray is reflected over the interpolated vertex normal (or the face normal) and looks up
the environment, times the reflectance, as the ball does. Reflections that hit the object again
show a dark grey (the sampler rejects those pixels: their light comes from the object itself), and
occluder triangles a mid grey.

Pixels average the light over their area, as a sensor's do (gleam_node.synthetic.pixels): where the
light changes across a pixel, and wherever a pixel's reflection is wide — a curved mesh reflects
3-7 degrees of the sphere into one of the figurine's pixels, so centre rays alone caught 0.58-1.35x
of the sun's energy depending on where they fell. A pixel's footprint is the angle between its
reflected ray and its neighbours' (the smaller of the two on each axis, so a silhouette next to it
does not count). ``pixel_area=False`` keeps centre rays only.

This is deliberately not the sampler's path (no rasteriser, its own hit and normal arithmetic in
numpy), so tests that sample these frames compare two implementations.
"""

from __future__ import annotations

import cv2
import numpy as np

from gleam_node.capture.intrinsics import Intrinsics
from gleam_node.pose.target import MeshObject
from gleam_node.sampling import mesh as meshcast
from gleam_node.mapping import cubemap
from gleam_node.synthetic.pixels import EDGE_RATIO, WIDE_FOOTPRINT_DEG, area_sampled

# A mesh pixel is 3-7 degrees wide, so neighbours differ more than the ball's across smooth light
# (the walls' colours): averaging at EDGE_RATIO refined 3 in 10 pixels and made a frame 4x dearer.
# Edges of lights and of the object's reflection of itself are well above these.
MESH_EDGE_RATIO = 2.5
MESH_FINE = 3
_LIGHT_FACE = 32  # texels a face of the environment's light search (2.8 degrees a texel)
_LIGHT_OF_MEDIAN = 4.0  # a texel this much brighter than the median is a light
_LUMA = np.array([0.2126, 0.7152, 0.0722])
SELF_REFLECTION_RGB = np.array([0.03, 0.03, 0.03], np.float32)
OCCLUDER_RGB = np.array([0.18, 0.18, 0.18], np.float32)


def draw_mesh(
    image: np.ndarray,
    obj: MeshObject,
    reflectance: np.ndarray,
    environment,
    rot: np.ndarray,
    tvec: np.ndarray,
    intrinsics: Intrinsics,
    time_s: float,
    *,
    pixel_area: bool = True,
) -> None:
    """Draw the mesh into the linear image (H, W, 3) float32 seen from pose (rot, tvec), in place.

    Intrinsics without distortion (the synthetic camera is an ideal pinhole)."""
    box = meshcast.mesh_bbox(obj, rot, tvec, intrinsics)
    if box is None:
        return
    x0, y0, x1, y1 = box
    kinv = np.linalg.inv(intrinsics.camera_matrix)
    eye = -rot.T @ tvec
    prep = meshcast.prepared(obj)
    scale = max(obj.bounding_radius_m, 1e-6)
    refl_rgb = np.asarray(reflectance, np.float32)

    def trace(px: np.ndarray, py: np.ndarray, may_see_itself: np.ndarray | None = None):
        """(rgb (M, 3), hit (M,), reflected direction (M, 3), NaN off the reflective mesh, again (M,):
        the reflection hits the object) of the rays through continuous pixel positions; only the rays
        ``may_see_itself`` (M,) (default all) are traced again after the reflection."""
        rays = np.stack([px, py, np.ones_like(px)], axis=-1) @ kinv.T
        rays = (rays / np.linalg.norm(rays, axis=1, keepdims=True)) @ rot  # target frame, unit
        ids = np.asarray(prep.rays.intersects_first(np.broadcast_to(eye, rays.shape), rays), dtype=np.int64)
        rgb = np.zeros((px.size, 3), np.float32)
        out_dir = np.full((px.size, 3), np.nan)
        hit = ids >= 0
        seen_again = np.zeros(px.size, bool)
        rgb[hit & (ids >= prep.n_reflective)] = OCCLUDER_RGB
        mirror = np.flatnonzero(hit & (ids < prep.n_reflective))
        if mirror.size == 0:
            return rgb, hit, out_dir, seen_again
        ids_m, d = ids[mirror], rays[mirror]
        tri = prep.faces[ids_m]
        a, b, c = (prep.vertices[tri[:, k]] for k in range(3))
        fn = prep.face_normals[ids_m]
        t = np.einsum("ij,ij->i", fn, a - eye) / np.einsum("ij,ij->i", fn, d)
        p = eye + d * t[:, None]
        if prep.vertex_normals is not None:
            # Barycentric weights of p from sub-triangle areas (p lies in the triangle's plane).
            n_abc = np.cross(b - a, c - a)
            area2 = np.einsum("ij,ij->i", n_abc, n_abc)
            wa = np.einsum("ij,ij->i", np.cross(b - p, c - p), n_abc) / area2
            wb = np.einsum("ij,ij->i", np.cross(c - p, a - p), n_abc) / area2
            w = np.clip(np.stack([wa, wb, 1.0 - wa - wb], axis=1), 0.0, 1.0)
            vn = prep.vertex_normals
            normal = w[:, :1] * vn[tri[:, 0]] + w[:, 1:2] * vn[tri[:, 1]] + w[:, 2:] * vn[tri[:, 2]]
            normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
        else:
            normal = fn
        refl = d - 2.0 * np.einsum("ij,ij->i", d, normal)[:, None] * normal
        refl /= np.linalg.norm(refl, axis=1, keepdims=True)
        again = np.zeros(mirror.size, bool)
        test = np.arange(mirror.size) if may_see_itself is None else np.flatnonzero(may_see_itself[mirror])
        if test.size:
            origins = p[test] + 1e-5 * scale * (refl[test] + fn[test])
            again[test] = np.asarray(prep.rays.intersects_any(origins, refl[test]), dtype=bool)
        colour = environment.radiance(refl, time_s) * refl_rgb
        colour[again] = SELF_REFLECTION_RGB
        rgb[mirror] = colour
        out_dir[mirror] = refl
        seen_again[mirror] = again
        return rgb, hit, out_dir, seen_again

    h, w = y1 - y0, x1 - x0
    ys, xs = np.mgrid[y0:y1, x0:x1].astype(np.float64)
    rgb, hit, refl, again = trace(xs.ravel(), ys.ravel())
    if not np.any(hit):
        return
    footprint = None
    if pixel_area:
        footprint = _footprint_deg(refl.reshape(h, w, 3))
        footprint *= _light_in_reach(environment, time_s, refl, rgb, footprint.ravel(), refl_rgb).reshape(
            footprint.shape
        )
    # A pixel's sub-rays are traced past the mirror only where the pixel or a neighbour sees the
    # object itself (self-reflected patches are wider than a pixel): that halves the rays.
    near_again = cv2.dilate(again.reshape(h, w).astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)

    def shade(px: np.ndarray, py: np.ndarray, area=None):  # (the environment is point-sampled here)
        ix = np.clip(np.floor(px + 0.5).astype(np.int64) - x0, 0, w - 1)
        iy = np.clip(np.floor(py + 0.5).astype(np.int64) - y0, 0, h - 1)
        return trace(px, py, near_again[iy, ix])[:2]

    values, drawn = area_sampled(
        shade,
        x0,
        y0,
        x1,
        y1,
        edge_ratio=MESH_EDGE_RATIO if pixel_area else np.inf,
        centre=(rgb, hit),
        footprint_deg=footprint,
        fine=MESH_FINE,
    )
    region = image[y0:y1, x0:x1]
    region[drawn] = values[drawn]


def _light_in_reach(
    environment, time_s: float, refl: np.ndarray, rgb: np.ndarray, footprint_deg: np.ndarray, reflectance: np.ndarray
) -> np.ndarray:
    """(M,) bool: pixels wider than WIDE_FOOTPRINT_DEG whose footprint may hold a light brighter than
    EDGE_RATIO x what their centre ray sees. Lights are the environment's texels (``_LIGHT_FACE``
    a face) above ``_LIGHT_OF_MEDIAN`` x its median luminance; a pixel reaches the texels within
    its footprint's half-diagonal plus a texel of its reflected ray. Only those pixels can miss a
    light between their centre rays, and they are few: averaging every wide pixel cost 20x the frame."""
    wide = np.flatnonzero((footprint_deg > WIDE_FOOTPRINT_DEG) & ~np.isnan(refl[:, 0]))
    out = np.zeros(refl.shape[0], bool)
    if wide.size == 0:
        return out
    dirs, lum = _lights(environment, time_s)
    if not lum.size:
        return out
    reach = np.radians(footprint_deg[wide] * (0.5 * np.sqrt(2.0)) + 90.0 / _LIGHT_FACE)
    cos = refl[wide] @ dirs.T  # (wide, lights)
    light = np.where(cos >= np.cos(reach)[:, None], lum[None, :], 0.0).max(axis=1)
    own = (rgb[wide] @ _LUMA) / max(float(reflectance @ _LUMA), 1e-6)  # the environment's scale
    out[wide] = light > EDGE_RATIO * np.maximum(own, 1e-6)
    return out


_LIGHTS_CACHE: dict = {}


def _lights(environment, time_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The environment's light texels (directions (K, 3), luminance (K,)) at time_s, found again once
    per scene second (a lamp that switches off is still searched for up to a second later: a few
    more pixels averaged, no other difference)."""
    key = (id(environment), int(np.floor(time_s)))
    found = _LIGHTS_CACHE.get(key)
    if found is None or found[0] is not environment:
        dirs = cubemap.face_texel_directions(_LIGHT_FACE).reshape(-1, 3)
        lum = environment.radiance(dirs, time_s) @ _LUMA
        bright = lum > _LIGHT_OF_MEDIAN * np.median(lum)
        found = (environment, dirs[bright], lum[bright])
        _LIGHTS_CACHE.clear()  # one entry: the scene's current second
        _LIGHTS_CACHE[key] = found
    return found[1], found[2]


def _footprint_deg(refl: np.ndarray) -> np.ndarray:
    """(H, W) angle in degrees a pixel's reflection spans: per image axis the smaller angle to its two
    neighbours' reflected rays (NaN, off the mirror, is ignored), the larger of the two axes."""
    pad = np.pad(refl, ((1, 1), (1, 1), (0, 0)), constant_values=np.nan)
    centre = pad[1:-1, 1:-1]

    def angle(other: np.ndarray) -> np.ndarray:
        cos = np.clip(np.einsum("ijk,ijk->ij", centre, other), -1.0, 1.0)
        return np.where(np.isnan(cos), np.inf, np.degrees(np.arccos(cos)))

    with np.errstate(invalid="ignore"):
        span_x = np.minimum(angle(pad[1:-1, :-2]), angle(pad[1:-1, 2:]))
        span_y = np.minimum(angle(pad[:-2, 1:-1]), angle(pad[2:, 1:-1]))
    span = np.maximum(np.where(np.isinf(span_x), 0.0, span_x), np.where(np.isinf(span_y), 0.0, span_y))
    return np.where(np.isnan(centre[..., 0]), 0.0, span)
