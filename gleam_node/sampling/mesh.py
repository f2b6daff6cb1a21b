"""Camera rays against a reflective mesh: which triangle each footprint pixel sees, its smooth normal,
the reflected direction, and whether the reflected ray hits the object again.

Two backends find the triangle under each pixel (measured in bench/bench_sampling.py):
  "raster"  a numba z-buffer rasteriser of the projected triangles over the footprint grid (default:
            faster here, since one pass over ~5k small triangles beats one BVH walk per pixel);
  "embree"  one ray per pixel through the ray caster (Embree, or the BVH without embreex).
Either way the hit point is then recomputed exactly from the pixel's (undistorted) ray and the
triangle's plane, so the rasteriser's screen-space approximation (straight edges under lens
distortion) can only change which of two neighbouring triangles a boundary pixel takes.

Secondary rays (reflection hits the object again) go through gleam_node.sampling.raycast (Embree when
embreex is installed, else a numba BVH), and only for the centre-outward prefix that is being kept;
convex meshes skip them (they cannot self-reflect).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace

import cv2
import numba
import numpy as np

from gleam_node.capture.intrinsics import Intrinsics
from gleam_node.pose.target import MeshObject
from gleam_node.sampling.samples import footprint_grid, order_centre_outward, sphere_bbox

log = logging.getLogger(__name__)

BACKENDS = ("raster", "embree")
_NEAR_M = 1e-3


@dataclass(frozen=True, eq=False)
class MeshCastResult:
    xs: np.ndarray  # (N,) int32 pixel x of each kept sample, ordered centre-outward
    ys: np.ndarray  # (N,) int32
    directions: np.ndarray  # (N, 3) float32 target frame
    rejected: dict
    off_screen: bool = False
    solid_angle_sr: np.ndarray | None = None  # (N,) float32 solid angle each sample's pixel cell reflects


class _Prepared:
    """Per-mesh arrays built once: combined reflective+occluder triangles, normals, the ray caster."""

    def __init__(self, obj: MeshObject) -> None:
        import trimesh

        mesh = obj.mesh
        parts = [mesh] if obj.occluder is None else [mesh, obj.occluder]
        combined = trimesh.util.concatenate(parts) if len(parts) > 1 else mesh
        self.n_reflective = int(len(mesh.faces))
        self.vertices = np.asarray(combined.vertices, dtype=np.float64)
        self.faces = np.asarray(combined.faces, dtype=np.int64)
        self.face_normals = np.asarray(combined.face_normals, dtype=np.float64)
        vn = np.asarray(combined.vertex_normals, dtype=np.float64) if obj.smooth_normals else None
        self.vertex_normals = vn
        self.convex = bool(obj.occluder is None and mesh.is_convex)
        self.combined = combined
        self._rays = None

    @property
    def rays(self):
        """Ray caster over the combined triangles (Embree if installed, else gleam's numba BVH)."""
        if self._rays is None:
            from gleam_node.sampling.raycast import ray_caster

            self._rays = ray_caster(self.combined)
        return self._rays


def prepared(obj: MeshObject) -> _Prepared:
    prep = obj._cache.get("prepared")
    if prep is None:
        prep = obj._cache["prepared"] = _Prepared(obj)
    return prep


@numba.njit(cache=True, nogil=True)
def _raster_kernel(
    tri_px: np.ndarray,
    tri_invz: np.ndarray,
    x0: int,
    y0: int,
    gw: int,
    gh: int,
    step: int,
    ids: np.ndarray,
    zbuf: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """Z-buffer the projected triangles (F, 3, 2) onto the grid x = x0 + step*j, y = y0 + step*i.

    ids (gh, gw) int32 gets the nearest triangle (largest interpolated 1/z), zbuf (gh, gw) float64.
    """
    n = tri_px.shape[0]
    for f in range(n):
        ax, ay = tri_px[f, 0, 0], tri_px[f, 0, 1]
        bx, by = tri_px[f, 1, 0], tri_px[f, 1, 1]
        cx, cy = tri_px[f, 2, 0], tri_px[f, 2, 1]
        area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
        if area == 0.0:
            continue
        inv_area = 1.0 / area
        jx0 = int(math.ceil((min(ax, min(bx, cx)) - x0) / step))
        jx1 = int(math.floor((max(ax, max(bx, cx)) - x0) / step))
        iy0 = int(math.ceil((min(ay, min(by, cy)) - y0) / step))
        iy1 = int(math.floor((max(ay, max(by, cy)) - y0) / step))
        if jx0 < 0:
            jx0 = 0
        if iy0 < 0:
            iy0 = 0
        if jx1 > gw - 1:
            jx1 = gw - 1
        if iy1 > gh - 1:
            iy1 = gh - 1
        za, zb, zc = tri_invz[f, 0], tri_invz[f, 1], tri_invz[f, 2]
        for i in range(iy0, iy1 + 1):
            py = y0 + step * i
            for j in range(jx0, jx1 + 1):
                px = x0 + step * j
                w0 = ((bx - px) * (cy - py) - (by - py) * (cx - px)) * inv_area
                w1 = ((cx - px) * (ay - py) - (cy - py) * (ax - px)) * inv_area
                w2 = 1.0 - w0 - w1
                if w0 < 0.0 or w1 < 0.0 or w2 < 0.0:
                    continue
                iz = w0 * za + w1 * zb + w2 * zc
                if iz > zbuf[i, j]:
                    zbuf[i, j] = iz
                    ids[i, j] = f


def raster_triangle_ids(
    tri_px: np.ndarray, tri_invz: np.ndarray, box: tuple[int, int, int, int], step: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest triangle id per grid pixel of a box: (xs (N,), ys (N,), ids (N,) int32, -1 = none).

    tri_px: (F, 3, 2) float64 projected vertices (pixels); tri_invz: (F, 3) float64 1/depth.
    """
    x0, y0, x1, y1 = box
    gx0 = -(-x0 // step) * step
    gy0 = -(-y0 // step) * step
    gw = max(0, (x1 - 1 - gx0) // step + 1)
    gh = max(0, (y1 - 1 - gy0) // step + 1)
    ids = np.full((gh, gw), -1, np.int32)
    zbuf = np.zeros((gh, gw), np.float64)
    if gw and gh:
        _raster_kernel(
            np.ascontiguousarray(tri_px, dtype=np.float64),
            np.ascontiguousarray(tri_invz, dtype=np.float64),
            gx0,
            gy0,
            gw,
            gh,
            step,
            ids,
            zbuf,
        )
    ys, xs = np.mgrid[0:gh, 0:gw]
    return (gx0 + step * xs).ravel().astype(np.int32), (gy0 + step * ys).ravel().astype(np.int32), ids.ravel()


def raster_triangle_ids_reference(tri_px, tri_invz, box, step):
    """Plain numpy version of raster_triangle_ids (tests check the kernel against it)."""
    x0, y0, x1, y1 = box
    gx0 = -(-x0 // step) * step
    gy0 = -(-y0 // step) * step
    gxs = np.arange(gx0, x1, step)
    gys = np.arange(gy0, y1, step)
    ys, xs = np.meshgrid(gys, gxs, indexing="ij")
    px, py = xs.ravel().astype(np.float64), ys.ravel().astype(np.float64)
    best = np.zeros(px.shape)
    ids = np.full(px.shape, -1, np.int32)
    for f in range(tri_px.shape[0]):
        (ax, ay), (bx, by), (cx, cy) = tri_px[f]
        area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
        if area == 0:
            continue
        w0 = ((bx - px) * (cy - py) - (by - py) * (cx - px)) / area
        w1 = ((cx - px) * (ay - py) - (cy - py) * (ax - px)) / area
        w2 = 1.0 - w0 - w1
        inside = (w0 >= 0) & (w1 >= 0) & (w2 >= 0)
        iz = w0 * tri_invz[f, 0] + w1 * tri_invz[f, 1] + w2 * tri_invz[f, 2]
        better = inside & (iz > best)
        best[better] = iz[better]
        ids[better] = f
    return xs.ravel().astype(np.int32), ys.ravel().astype(np.int32), ids


def mesh_bbox(obj: MeshObject, rot: np.ndarray, tvec: np.ndarray, intr: Intrinsics):
    """Pixel bbox (x0, y0, x1, y1), end-exclusive, of the mesh's bounding sphere; None if unseen."""
    centre_cam = rot @ obj.bounding_centre_m + tvec
    return sphere_bbox(centre_cam, obj.bounding_radius_m * 1.001, intr)


def mesh_pixel_box(obj: MeshObject, rot: np.ndarray, tvec: np.ndarray, intr: Intrinsics):
    """``mesh_bbox`` tightened to the reflective mesh's projected vertices when all of them lie in
    front of the camera (a flat or elongated mesh fills far less than its bounding sphere); None if
    unseen. The rasteriser covers only the projected triangles, so it loses no pixel; the margin
    covers the few that lens distortion bends outside them for the Embree backend."""
    box = mesh_bbox(obj, rot, tvec, intr)
    if box is None:
        return None
    v_cam = prepared(obj).vertices[: len(obj.mesh.vertices)] @ rot.T + tvec
    if not np.all(v_cam[:, 2] > _NEAR_M):
        return box
    px = _project(v_cam, intr)
    pad = 2
    x0 = max(box[0], int(math.floor(px[:, 0].min())) - pad)
    y0 = max(box[1], int(math.floor(px[:, 1].min())) - pad)
    x1 = min(box[2], int(math.ceil(px[:, 0].max())) + 1 + pad)
    y1 = min(box[3], int(math.ceil(px[:, 1].max())) + 1 + pad)
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1, y1


def _project(v_cam: np.ndarray, intr: Intrinsics) -> np.ndarray:
    if intr.has_distortion:
        pts, _ = cv2.projectPoints(
            v_cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), intr.camera_matrix, intr.dist_coeffs
        )
        return pts.reshape(-1, 2)
    p = v_cam @ intr.camera_matrix.T
    return p[:, :2] / p[:, 2:]


def cast_mesh(
    obj: MeshObject,
    rot: np.ndarray,
    tvec: np.ndarray,
    intr: Intrinsics,
    *,
    step: int,
    cos_limit: float,
    saturated: np.ndarray | None,
    to_camera: np.ndarray,
    max_samples: int | None,
    backend: str = "raster",
    box: tuple[int, int, int, int] | None = None,
    mixed_edges: bool = True,
) -> MeshCastResult:
    """Samples of a mesh seen at pose (rot, tvec): pixels, reflected target-frame directions, solid
    angles, rejections.

    box: the pixel box to cast over (``mesh_pixel_box``); by default the bounding sphere's.
    mixed_edges: reject pixels next to one that sees the object itself (an occluder in front of it,
    or a reflection that hits it again): a camera's pixel overlaps its neighbours (its area, the
    lens's blur), so its value mixes theirs in. (The silhouette needs no such rule: a smooth
    surface meets it at grazing incidence, which the grazing limit rejects.) Only neighbours whose
    state is known count: with ``max_samples`` the reflections that hit the object again are traced
    for the kept centre-out prefix only."""
    if backend not in BACKENDS:
        raise ValueError(f"mesh backend must be one of {BACKENDS}, not {backend!r}")
    prep = prepared(obj)
    rejected = {"grazing": 0, "saturated": 0, "reflection_hits_object": 0, "camera_ray_blocked": 0, "mixed_edge": 0}
    empty = MeshCastResult(np.zeros(0, np.int32), np.zeros(0, np.int32), np.zeros((0, 3), np.float32), rejected)
    if box is None:
        box = mesh_bbox(obj, rot, tvec, intr)
    if box is None:
        return replace(empty, off_screen=True)
    v_cam = prep.vertices @ rot.T + tvec
    viewpoint = -rot.T @ tvec
    if backend == "raster" and np.all(v_cam[:, 2] > _NEAR_M):
        px = _project(v_cam, intr)
        tri_px = px[prep.faces]
        tri_invz = (1.0 / v_cam[:, 2])[prep.faces]
        xs, ys, ids = raster_triangle_ids(tri_px, tri_invz, box, step)
    else:
        xs, ys = footprint_grid(box, step)
        rays_t = intr.pixel_rays(xs, ys, np.float64) @ rot  # target frame
        ids = np.asarray(prep.rays.intersects_first(np.broadcast_to(viewpoint, rays_t.shape), rays_t), np.int32)
    # Both grids are the box's pixels of pitch step, row-major: a pixel's grid cell is its index.
    grid = _Grid(box, step)
    blocked = ids >= prep.n_reflective
    rejected["camera_ray_blocked"] = int(np.count_nonzero(blocked))
    itself = blocked.copy()  # cells that show the object itself (what mixed_edges reads)
    cell = np.flatnonzero((ids >= 0) & ~blocked)
    xs, ys, ids = xs[cell], ys[cell], ids[cell]
    rays = intr.pixel_rays(xs, ys, np.float64)
    fn_cam = prep.face_normals @ rot.T
    vn_cam = prep.vertex_normals @ rot.T if prep.vertex_normals is not None else np.zeros((0, 3))
    refl, hit, good = shade_hits(rays, ids, v_cam, prep.faces, fn_cam, vn_cam, cos_limit)
    rejected["grazing"] = int(good.size - np.count_nonzero(good))
    keep = good
    if saturated is not None:
        sat = good & saturated[ys, xs]
        rejected["saturated"] = int(np.count_nonzero(sat))
        keep = good & ~sat
    cell, xs, ys, ids, refl, hit, rays = (a[keep] for a in (cell, xs, ys, ids, refl, hit, rays))
    directions = (refl @ rot).astype(np.float32)

    def unmixed(sel: np.ndarray) -> np.ndarray:
        if not mixed_edges:
            return sel
        edge = grid.next_to(itself, cell[sel])
        rejected["mixed_edge"] += int(np.count_nonzero(edge))
        return sel[~edge]

    def result(sel: np.ndarray) -> MeshCastResult:
        solid = reflected_solid_angles(
            rays[sel], ids[sel], v_cam, prep.faces, fn_cam, vn_cam, pixel_cell_area(intr, xs[sel], ys[sel], step)
        )
        return MeshCastResult(xs[sel], ys[sel], directions[sel], rejected, solid_angle_sr=solid)

    if prep.convex:  # nothing can reflect the object, and there is no occluder
        return result(order_centre_outward(directions, to_camera, xs, ys, max_samples))
    order = order_centre_outward(directions, to_camera, xs, ys, None)
    # Secondary rays in centre-outward chunks until enough samples survive.
    scale = max(obj.bounding_radius_m, 1e-6)
    kept: list[np.ndarray] = []
    n_kept = 0
    chunk = max(1024, 2 * (max_samples or 0))
    start = 0
    while start < order.size and (max_samples is None or n_kept < max_samples):
        idx = order[start : start + chunk]
        start += chunk
        d = directions[idx].astype(np.float64)
        hit_t = (hit[idx] - tvec) @ rot  # R^T (x - t)
        origins = hit_t + 1e-5 * scale * (d + prep.face_normals[ids[idx]])
        again = np.asarray(prep.rays.intersects_any(origins, d), dtype=bool)
        rejected["reflection_hits_object"] += int(np.count_nonzero(again))
        itself[cell[idx[again]]] = True
        good_idx = unmixed(idx[~again])
        if max_samples is not None:
            good_idx = good_idx[: max_samples - n_kept]
        kept.append(good_idx)
        n_kept += good_idx.size
    return result(np.concatenate(kept) if kept else np.zeros(0, np.int64))


class _Grid:
    """The pixel grid of pitch ``step`` over a box (anchored at pixel 0), row-major, as
    raster_triangle_ids and footprint_grid lay it out."""

    def __init__(self, box: tuple[int, int, int, int], step: int) -> None:
        x0, y0, x1, y1 = box
        gx0 = -(-x0 // step) * step
        gy0 = -(-y0 // step) * step
        self.width = max(0, (x1 - 1 - gx0) // step + 1)
        self.height = max(0, (y1 - 1 - gy0) // step + 1)

    def next_to(self, marked: np.ndarray, cells: np.ndarray) -> np.ndarray:
        """(K,) bool: which of the grid cells ``cells`` have one of their 8 neighbours ``marked``
        (flat (H W,) bool)."""
        m = np.pad(marked.reshape(self.height, self.width), 1, constant_values=False)
        r, c = np.divmod(cells, self.width)
        out = np.zeros(cells.shape, bool)
        for dr in (0, 1, 2):
            for dc in (0, 1, 2):
                if dr != 1 or dc != 1:
                    out |= m[r + dr, c + dc]
        return out


def pixel_cell_area(intr: Intrinsics, xs: np.ndarray, ys: np.ndarray, step: int) -> np.ndarray:
    """(N,) float64 area on the z = 1 plane of the grid cell (pitch ``step``) around each pixel: the
    solid angle of its ray beam before the cos^3 of the ray's angle (as gleam_node.sampling.dense)."""
    if intr.has_distortion:
        from gleam_node.sampling.dense import undistortion_jacobian

        return undistortion_jacobian(intr)[ys, xs].astype(np.float64) * float(step * step)
    k = intr.camera_matrix
    return np.full(len(xs), float(step * step) / (k[0, 0] * k[1, 1]))


# Step on the z = 1 plane of the central differences in reflected_solid_angles: ~0.05 px of a
# 60-degree VGA camera, small against any curvature a mesh's normals describe, large against rounding.
_UV_STEP = 1e-4


@numba.njit(cache=True, nogil=True)
def _reflect_uv(u, v, f, v_cam, faces, fn_cam, vn_cam, smooth):  # pragma: no cover - compiled
    """Unit reflection of the ray (u, v, 1) off triangle f's plane, over its normal there (smooth:
    the vertex normals interpolated with barycentrics *unclamped*, so the field continues past the
    triangle's edges); (x, y, z, ok)."""
    inv = 1.0 / math.sqrt(u * u + v * v + 1.0)
    dx, dy, dz = u * inv, v * inv, inv
    nx, ny, nz = fn_cam[f, 0], fn_cam[f, 1], fn_cam[f, 2]
    if smooth:
        i0, i1, i2 = faces[f, 0], faces[f, 1], faces[f, 2]
        denom = nx * dx + ny * dy + nz * dz
        if denom == 0.0:
            return 0.0, 0.0, 0.0, False
        ax, ay, az = v_cam[i0, 0], v_cam[i0, 1], v_cam[i0, 2]
        t = (nx * ax + ny * ay + nz * az) / denom
        e0x, e0y, e0z = v_cam[i1, 0] - ax, v_cam[i1, 1] - ay, v_cam[i1, 2] - az
        e1x, e1y, e1z = v_cam[i2, 0] - ax, v_cam[i2, 1] - ay, v_cam[i2, 2] - az
        e2x, e2y, e2z = dx * t - ax, dy * t - ay, dz * t - az
        d00 = e0x * e0x + e0y * e0y + e0z * e0z
        d01 = e0x * e1x + e0y * e1y + e0z * e1z
        d11 = e1x * e1x + e1y * e1y + e1z * e1z
        d20 = e2x * e0x + e2y * e0y + e2z * e0z
        d21 = e2x * e1x + e2y * e1y + e2z * e1z
        den = d00 * d11 - d01 * d01
        if den == 0.0:
            return 0.0, 0.0, 0.0, False
        wb = (d11 * d20 - d01 * d21) / den
        wc = (d00 * d21 - d01 * d20) / den
        wa = 1.0 - wb - wc
        nx = wa * vn_cam[i0, 0] + wb * vn_cam[i1, 0] + wc * vn_cam[i2, 0]
        ny = wa * vn_cam[i0, 1] + wb * vn_cam[i1, 1] + wc * vn_cam[i2, 1]
        nz = wa * vn_cam[i0, 2] + wb * vn_cam[i1, 2] + wc * vn_cam[i2, 2]
        norm = math.sqrt(nx * nx + ny * ny + nz * nz)
        if norm == 0.0:
            return 0.0, 0.0, 0.0, False
        nx, ny, nz = nx / norm, ny / norm, nz / norm
    c = 2.0 * (nx * dx + ny * dy + nz * dz)
    return dx - c * nx, dy - c * ny, dz - c * nz, True


@numba.njit(cache=True, nogil=True)
def _solid_angle_kernel(rays, ids, v_cam, faces, fn_cam, vn_cam, smooth, cell_area, h, out):  # pragma: no cover
    for k in range(rays.shape[0]):
        f = ids[k]
        u, v = rays[k, 0] / rays[k, 2], rays[k, 1] / rays[k, 2]
        ax, ay, az, oka = _reflect_uv(u + h, v, f, v_cam, faces, fn_cam, vn_cam, smooth)
        bx, by, bz, okb = _reflect_uv(u - h, v, f, v_cam, faces, fn_cam, vn_cam, smooth)
        cx, cy, cz, okc = _reflect_uv(u, v + h, f, v_cam, faces, fn_cam, vn_cam, smooth)
        ex, ey, ez, oke = _reflect_uv(u, v - h, f, v_cam, faces, fn_cam, vn_cam, smooth)
        if not (oka and okb and okc and oke):
            out[k] = np.nan
            continue
        ux, uy, uz = ax - bx, ay - by, az - bz
        vx, vy, vz = cx - ex, cy - ey, cz - ez
        wx, wy, wz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
        out[k] = math.sqrt(wx * wx + wy * wy + wz * wz) / (4.0 * h * h) * cell_area[k]


def _kernel_mesh(rays, ids, v_cam, faces, fn_cam, vn_cam) -> tuple:
    """The shading kernels' leading arguments: rays, triangle ids and the camera-frame mesh as the
    kernels' contiguous dtypes, then whether the normals are smooth (vertex normals given)."""
    return (
        np.ascontiguousarray(rays, dtype=np.float64),
        np.ascontiguousarray(ids, dtype=np.int64),
        np.ascontiguousarray(v_cam, dtype=np.float64),
        np.ascontiguousarray(prep_faces(faces)),
        np.ascontiguousarray(fn_cam, dtype=np.float64),
        np.ascontiguousarray(vn_cam, dtype=np.float64),
        vn_cam.shape[0] > 0,
    )


def reflected_solid_angles(rays, ids, v_cam, faces, fn_cam, vn_cam, cell_area) -> np.ndarray:
    """Solid angle (N,) float32 of each pixel cell's reflection: |dr/du x dr/dv| of the unit reflected
    direction r over the ray's z = 1 plane coordinates (central differences on the hit triangle's
    plane and normal field), times the cell's area there (``pixel_cell_area``). A flat facet keeps
    the beam's own solid angle (a plane mirror); curvature spreads it. NaN where undefined.

    rays (N, 3) camera frame (z > 0), ids (N,) triangle per ray; the rest as shade_hits."""
    n = rays.shape[0]
    out = np.empty(n, np.float64)
    if n:
        _solid_angle_kernel(
            *_kernel_mesh(rays, ids, v_cam, faces, fn_cam, vn_cam),
            np.ascontiguousarray(cell_area, dtype=np.float64),
            _UV_STEP,
            out,
        )
    return out.astype(np.float32)


def _reflect_uv_reference(u, v, ids, v_cam, faces, fn_cam, vn_cam):
    d = np.stack([u, v, np.ones_like(u)], axis=1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    fn = fn_cam[ids]
    if vn_cam.shape[0]:
        tri = np.asarray(faces)[ids]
        a, b, c = v_cam[tri[:, 0]], v_cam[tri[:, 1]], v_cam[tri[:, 2]]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.einsum("ij,ij->i", fn, a) / np.einsum("ij,ij->i", fn, d)
            e0, e1, e2 = b - a, c - a, d * t[:, None] - a
            d00, d01, d11 = (np.einsum("ij,ij->i", x, y) for x, y in ((e0, e0), (e0, e1), (e1, e1)))
            d20, d21 = np.einsum("ij,ij->i", e2, e0), np.einsum("ij,ij->i", e2, e1)
            den = d00 * d11 - d01 * d01
            wb = (d11 * d20 - d01 * d21) / den
            wc = (d00 * d21 - d01 * d20) / den
            wa = 1.0 - wb - wc
            n = wa[:, None] * vn_cam[tri[:, 0]] + wb[:, None] * vn_cam[tri[:, 1]] + wc[:, None] * vn_cam[tri[:, 2]]
            n /= np.linalg.norm(n, axis=1, keepdims=True)
    else:
        n = fn
    return d - 2.0 * np.einsum("ij,ij->i", n, d)[:, None] * n


def reflected_solid_angles_reference(rays, ids, v_cam, faces, fn_cam, vn_cam, cell_area) -> np.ndarray:
    """Plain numpy version of reflected_solid_angles (tests check the kernel against it)."""
    rays = np.asarray(rays, dtype=np.float64)
    u, v, h = rays[:, 0] / rays[:, 2], rays[:, 1] / rays[:, 2], _UV_STEP
    args = (ids, v_cam, faces, fn_cam, vn_cam)
    ju = _reflect_uv_reference(u + h, v, *args) - _reflect_uv_reference(u - h, v, *args)
    jv = _reflect_uv_reference(u, v + h, *args) - _reflect_uv_reference(u, v - h, *args)
    with np.errstate(invalid="ignore"):
        out = np.linalg.norm(np.cross(ju, jv), axis=1) / (4.0 * h * h) * np.asarray(cell_area, np.float64)
    return out.astype(np.float32)


@numba.njit(cache=True, nogil=True)
def _shade_kernel(rays, ids, v_cam, faces, fn_cam, vn_cam, smooth, cos_limit, refl, hit, good):  # pragma: no cover
    for k in range(rays.shape[0]):
        f = ids[k]
        dx, dy, dz = rays[k, 0], rays[k, 1], rays[k, 2]
        i0, i1, i2 = faces[f, 0], faces[f, 1], faces[f, 2]
        nx, ny, nz = fn_cam[f, 0], fn_cam[f, 1], fn_cam[f, 2]
        denom = nx * dx + ny * dy + nz * dz
        good[k] = False
        if not denom < -1e-12:  # parallel, or the face seen from behind (open mesh, flipped winding)
            continue
        ax, ay, az = v_cam[i0, 0], v_cam[i0, 1], v_cam[i0, 2]
        t = (nx * ax + ny * ay + nz * az) / denom
        hx, hy, hz = dx * t, dy * t, dz * t
        hit[k, 0], hit[k, 1], hit[k, 2] = hx, hy, hz
        if smooth:
            e0x, e0y, e0z = v_cam[i1, 0] - ax, v_cam[i1, 1] - ay, v_cam[i1, 2] - az
            e1x, e1y, e1z = v_cam[i2, 0] - ax, v_cam[i2, 1] - ay, v_cam[i2, 2] - az
            e2x, e2y, e2z = hx - ax, hy - ay, hz - az
            d00 = e0x * e0x + e0y * e0y + e0z * e0z
            d01 = e0x * e1x + e0y * e1y + e0z * e1z
            d11 = e1x * e1x + e1y * e1y + e1z * e1z
            d20 = e2x * e0x + e2y * e0y + e2z * e0z
            d21 = e2x * e1x + e2y * e1y + e2z * e1z
            den = d00 * d11 - d01 * d01
            if den == 0.0:
                continue
            wb = (d11 * d20 - d01 * d21) / den
            wc = (d00 * d21 - d01 * d20) / den
            wa = 1.0 - wb - wc
            # A rasterised boundary pixel may sit a hair outside its triangle: clamp.
            wa = min(max(wa, 0.0), 1.0)
            wb = min(max(wb, 0.0), 1.0)
            wc = min(max(wc, 0.0), 1.0)
            nx = wa * vn_cam[i0, 0] + wb * vn_cam[i1, 0] + wc * vn_cam[i2, 0]
            ny = wa * vn_cam[i0, 1] + wb * vn_cam[i1, 1] + wc * vn_cam[i2, 1]
            nz = wa * vn_cam[i0, 2] + wb * vn_cam[i1, 2] + wc * vn_cam[i2, 2]
            norm = math.sqrt(nx * nx + ny * ny + nz * nz)
            if norm == 0.0:
                continue
            nx, ny, nz = nx / norm, ny / norm, nz / norm
        cos_inc = -(nx * dx + ny * dy + nz * dz)
        if cos_inc < cos_limit:
            continue
        refl[k, 0] = dx + 2.0 * cos_inc * nx
        refl[k, 1] = dy + 2.0 * cos_inc * ny
        refl[k, 2] = dz + 2.0 * cos_inc * nz
        good[k] = True


def shade_hits(rays, ids, v_cam, faces, fn_cam, vn_cam, cos_limit):
    """Exact hits of camera rays (N, 3) on their triangles ids (N,), reflected over the (smooth) normal.

    v_cam (V, 3), faces (F, 3), fn_cam (F, 3) unit face normals, vn_cam (V, 3) unit vertex normals or
    (0, 3) for flat shading; all camera frame, float64. Returns refl (N, 3), hit (N, 3) float64 and a
    mask good (N,) of rays whose incidence cosine is at least cos_limit on a front face.
    """
    n = rays.shape[0]
    refl = np.zeros((n, 3))
    hit = np.zeros((n, 3))
    good = np.zeros(n, np.bool_)
    if n:
        _shade_kernel(
            *_kernel_mesh(rays, ids, v_cam, faces, fn_cam, vn_cam),
            float(cos_limit),
            refl,
            hit,
            good,
        )
    return refl, hit, good


def shade_hits_reference(rays, ids, v_cam, faces, fn_cam, vn_cam, cos_limit):
    """Plain numpy version of shade_hits (tests check the kernel against it)."""
    rays = np.asarray(rays, dtype=np.float64)
    tri = np.asarray(faces)[ids]
    a, b, c = v_cam[tri[:, 0]], v_cam[tri[:, 1]], v_cam[tri[:, 2]]
    fn = fn_cam[ids]
    denom = np.einsum("ij,ij->i", fn, rays)
    front = denom < -1e-12
    t = np.einsum("ij,ij->i", fn, a) / np.where(front, denom, -1.0)
    hit = rays * t[:, None]
    if vn_cam.shape[0]:
        e0, e1, e2 = b - a, c - a, hit - a
        d00, d01, d11 = (np.einsum("ij,ij->i", x, y) for x, y in ((e0, e0), (e0, e1), (e1, e1)))
        d20, d21 = np.einsum("ij,ij->i", e2, e0), np.einsum("ij,ij->i", e2, e1)
        den = d00 * d11 - d01 * d01
        wb = (d11 * d20 - d01 * d21) / den
        wc = (d00 * d21 - d01 * d20) / den
        w = np.clip(np.stack([1.0 - wb - wc, wb, wc], axis=1), 0.0, 1.0)
        normal = w[:, 0:1] * vn_cam[tri[:, 0]] + w[:, 1:2] * vn_cam[tri[:, 1]] + w[:, 2:3] * vn_cam[tri[:, 2]]
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    else:
        normal = fn
    cos_inc = -np.einsum("ij,ij->i", normal, rays)
    good = front & (cos_inc >= cos_limit)
    refl = np.where(good[:, None], rays + 2.0 * cos_inc[:, None] * normal, 0.0)
    return refl, np.where(front[:, None], hit, 0.0), good


def prep_faces(faces: np.ndarray) -> np.ndarray:
    return np.asarray(faces, dtype=np.int64)
