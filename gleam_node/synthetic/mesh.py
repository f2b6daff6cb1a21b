"""The synthetic scene's mesh objects: a reflective mesh (and its occluder) drawn by ray casting.

Used by gleam_node.synthetic when the scene renders a target file's mesh (``synthetic:target=FILE``
or ``gleam-node run --camera synthetic --target FILE``). Each pixel over the mesh's bounding sphere
casts one camera ray (gleam_node.sampling.raycast: Embree or the numba BVH); on a reflective
triangle the ray is reflected over the interpolated vertex normal (or the face normal) and looks up
the environment, times the reflectance, as the ball does. Reflections that hit the object again
show a dark grey (the sampler rejects those pixels: their light comes from the object itself), and
occluder triangles a mid grey.

This is deliberately not the sampler's path (no rasteriser, its own hit and normal arithmetic in
numpy), so tests that sample these frames compare two implementations.
"""

from __future__ import annotations

import numpy as np

from gleam_node.capture.intrinsics import Intrinsics
from gleam_node.pose.target import MeshObject
from gleam_node.sampling import mesh as meshcast

SELF_REFLECTION_RGB = np.array([0.03, 0.03, 0.03], np.float32)
OCCLUDER_RGB = np.array([0.18, 0.18, 0.18], np.float32)


def draw_mesh(image: np.ndarray, obj: MeshObject, reflectance: np.ndarray, environment, rot: np.ndarray,
              tvec: np.ndarray, intrinsics: Intrinsics, time_s: float) -> None:
    """Draw the mesh into the linear image (H, W, 3) float32 seen from pose (rot, tvec), in place."""
    box = meshcast.mesh_bbox(obj, rot, tvec, intrinsics)
    if box is None:
        return
    x0, y0, x1, y1 = box
    ys, xs = np.mgrid[y0:y1, x0:x1]
    xs, ys = xs.ravel(), ys.ravel()
    rays = intrinsics.pixel_rays(xs, ys, np.float64) @ rot  # target frame, unit
    eye = -rot.T @ tvec
    prep = meshcast.prepared(obj)
    ids = np.asarray(prep.rays.intersects_first(np.broadcast_to(eye, rays.shape), rays), dtype=np.int64)
    hit = ids >= 0
    if not np.any(hit):
        return
    xs, ys, ids, rays = xs[hit], ys[hit], ids[hit], rays[hit]
    occluded = ids >= prep.n_reflective
    image[ys[occluded], xs[occluded]] = OCCLUDER_RGB
    keep = ~occluded
    xs, ys, ids, d = xs[keep], ys[keep], ids[keep], rays[keep]
    tri = prep.faces[ids]
    a, b, c = (prep.vertices[tri[:, k]] for k in range(3))
    fn = prep.face_normals[ids]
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
    scale = max(obj.bounding_radius_m, 1e-6)
    again = np.asarray(prep.rays.intersects_any(p + 1e-5 * scale * (refl + fn), refl), dtype=bool)
    colour = environment.radiance(refl, time_s) * np.asarray(reflectance, np.float32)
    colour[again] = SELF_REFLECTION_RGB
    image[ys, xs] = colour
