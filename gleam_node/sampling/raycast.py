"""Ray casting against a triangle mesh: Embree when embreex is installed, else a numba BVH.

``ray_caster(mesh)`` returns an object with trimesh's RayMeshIntersector interface as far as gleam
uses it: ``intersects_first(origins, directions) -> (N,) int`` (triangle index, -1 = none) and
``intersects_any(origins, directions) -> (N,) bool``. Embree (the ``embree`` extra, ``embreex``)
has wheels for Linux x86-64, macOS and Windows x86-64; elsewhere (Linux aarch64: single-board
computers, arm64 images) gleam's own bounding-volume hierarchy with Möller–Trumbore triangle tests
does the same work, slower (bench/bench_sampling.py measures both). ``GLEAM_MESH_RAYS=bvh`` forces the
fallback (tests, comparisons); ``embree`` requires Embree.

Both count hits at any positive distance along the ray, on either side of a triangle.
"""

from __future__ import annotations

import logging
import os

import numba
import numpy as np

log = logging.getLogger(__name__)

RAY_BACKENDS = ("auto", "embree", "bvh")
ENV_VAR = "GLEAM_MESH_RAYS"
_LEAF_TRIANGLES = 4
_STACK_DEPTH = 64
_reported = False


# The distribution is gleam-light (PyPI's "gleam" is another project); it is installed from a clone.
EMBREE_HINT = 'python3 -m pip install ".[embree]" in the gleam clone (the distribution gleam-light)'


def embree_available() -> bool:
    try:
        import embreex  # noqa: F401
    except ImportError:
        return False
    return True


def ray_caster(mesh, backend: str | None = None):
    """A ray caster for a trimesh.Trimesh: backend "auto" (default; ``$GLEAM_MESH_RAYS`` overrides),
    "embree" or "bvh". Logs once per process when the slower fallback is chosen automatically."""
    global _reported
    backend = backend or os.environ.get(ENV_VAR, "").strip().lower() or "auto"
    if backend not in RAY_BACKENDS:
        raise ValueError(f"{ENV_VAR}={backend!r}: use one of {', '.join(RAY_BACKENDS)}")
    if backend == "bvh":
        return BvhRayCaster(mesh.vertices, mesh.faces)
    if embree_available():
        from trimesh.ray.ray_pyembree import RayMeshIntersector

        return RayMeshIntersector(mesh)
    if backend == "embree":
        raise RuntimeError(f"{ENV_VAR}=embree but embreex is not installed ({EMBREE_HINT})")
    if not _reported:
        _reported = True
        log.info(
            "embreex is not installed: mesh reflections are ray-cast with gleam's numba BVH "
            "(slower; on x86-64 and macOS: %s)",
            EMBREE_HINT,
        )
    return BvhRayCaster(mesh.vertices, mesh.faces)


class BvhRayCaster:
    """A bounding-volume hierarchy over triangles (median splits on the widest centroid axis)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces, dtype=np.int64)]  # (F, 3, 3)
        n = tri.shape[0]
        centroids = tri.mean(axis=1)
        lo_t, hi_t = tri.min(axis=1), tri.max(axis=1)
        order = np.arange(n, dtype=np.int64)
        bmin, bmax, left, right, start, count = [], [], [], [], [], []

        def new_node(s: int, e: int) -> int:
            idx = order[s:e]
            bmin.append(lo_t[idx].min(axis=0) if e > s else np.zeros(3))
            bmax.append(hi_t[idx].max(axis=0) if e > s else np.zeros(3))
            left.append(-1)
            right.append(-1)
            start.append(s)
            count.append(e - s)
            return len(bmin) - 1

        root = new_node(0, n)
        todo = [root]
        while todo:
            node = todo.pop()
            s, c = start[node], count[node]
            if c <= _LEAF_TRIANGLES:
                continue
            idx = order[s : s + c]
            cen = centroids[idx]
            axis = int(np.argmax(cen.max(axis=0) - cen.min(axis=0)))
            half = c // 2
            part = np.argpartition(cen[:, axis], half)
            order[s : s + c] = idx[part]
            left[node] = new_node(s, s + half)
            right[node] = new_node(s + half, s + c)
            count[node] = 0  # inner node
            todo.extend((left[node], right[node]))
        sorted_tri = tri[order]
        self.n_triangles = n
        self._order = order
        self._v0 = np.ascontiguousarray(sorted_tri[:, 0])
        self._e1 = np.ascontiguousarray(sorted_tri[:, 1] - sorted_tri[:, 0])
        self._e2 = np.ascontiguousarray(sorted_tri[:, 2] - sorted_tri[:, 0])
        self._bmin = np.ascontiguousarray(np.array(bmin, dtype=np.float64).reshape(-1, 3))
        self._bmax = np.ascontiguousarray(np.array(bmax, dtype=np.float64).reshape(-1, 3))
        self._left = np.array(left, dtype=np.int64)
        self._right = np.array(right, dtype=np.int64)
        self._start = np.array(start, dtype=np.int64)
        self._count = np.array(count, dtype=np.int64)

    def _trace(self, origins, directions, any_hit: bool) -> np.ndarray:
        d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        o = np.broadcast_to(np.asarray(origins, dtype=np.float64), d.shape)
        out = np.full(d.shape[0], -1, np.int64)
        if d.shape[0] and self.n_triangles:
            _trace_kernel(
                np.ascontiguousarray(o),
                np.ascontiguousarray(d),
                self._v0,
                self._e1,
                self._e2,
                self._bmin,
                self._bmax,
                self._left,
                self._right,
                self._start,
                self._count,
                self._order,
                any_hit,
                out,
            )
        return out

    def intersects_first(self, ray_origins, ray_directions) -> np.ndarray:
        """Index of the nearest triangle each ray hits (t > 0), -1 for none."""
        return self._trace(ray_origins, ray_directions, False)

    def intersects_any(self, ray_origins, ray_directions) -> np.ndarray:
        """Whether each ray hits any triangle (t > 0)."""
        return self._trace(ray_origins, ray_directions, True) >= 0


@numba.njit(cache=True, nogil=True)
def _trace_kernel(
    orig, dirs, v0, e1, e2, bmin, bmax, left, right, start, count, order, any_hit, out
):  # pragma: no cover - compiled
    stack = np.empty(_STACK_DEPTH, np.int64)
    for r in range(orig.shape[0]):
        ox, oy, oz = orig[r, 0], orig[r, 1], orig[r, 2]
        dx, dy, dz = dirs[r, 0], dirs[r, 1], dirs[r, 2]
        ix = 1.0 / dx if dx != 0.0 else 1e300
        iy = 1.0 / dy if dy != 0.0 else 1e300
        iz = 1.0 / dz if dz != 0.0 else 1e300
        best_t = np.inf
        best = -1
        sp = 0
        stack[sp] = 0
        sp += 1
        while sp > 0:
            sp -= 1
            node = stack[sp]
            # Slab test against the node's box, clipped to the nearest hit so far.
            t0x, t1x = (bmin[node, 0] - ox) * ix, (bmax[node, 0] - ox) * ix
            t0y, t1y = (bmin[node, 1] - oy) * iy, (bmax[node, 1] - oy) * iy
            t0z, t1z = (bmin[node, 2] - oz) * iz, (bmax[node, 2] - oz) * iz
            tmin = max(max(min(t0x, t1x), min(t0y, t1y)), max(min(t0z, t1z), 0.0))
            tmax = min(min(max(t0x, t1x), max(t0y, t1y)), min(max(t0z, t1z), best_t))
            if tmin > tmax:
                continue
            c = count[node]
            if c == 0:
                if sp + 2 > _STACK_DEPTH:  # cannot happen for balanced median splits below 2^60 triangles
                    continue
                stack[sp] = left[node]
                stack[sp + 1] = right[node]
                sp += 2
                continue
            s = start[node]
            for k in range(s, s + c):
                # Möller–Trumbore, both faces.
                ax, ay, az = e1[k, 0], e1[k, 1], e1[k, 2]
                bx, by, bz = e2[k, 0], e2[k, 1], e2[k, 2]
                px, py, pz = dy * bz - dz * by, dz * bx - dx * bz, dx * by - dy * bx
                det = ax * px + ay * py + az * pz
                if det == 0.0:
                    continue
                inv = 1.0 / det
                tx, ty, tz = ox - v0[k, 0], oy - v0[k, 1], oz - v0[k, 2]
                u = (tx * px + ty * py + tz * pz) * inv
                if u < 0.0 or u > 1.0:
                    continue
                qx, qy, qz = ty * az - tz * ay, tz * ax - tx * az, tx * ay - ty * ax
                v = (dx * qx + dy * qy + dz * qz) * inv
                if v < 0.0 or u + v > 1.0:
                    continue
                t = (bx * qx + by * qy + bz * qz) * inv
                if t > 0.0 and t < best_t:
                    best_t = t
                    best = order[k]
                    if any_hit:
                        break
            if any_hit and best >= 0:
                break
        out[r] = best


def ray_triangle_reference(origins, directions, vertices, faces, *, chunk: int = 256):
    """Plain numpy brute force (every ray against every triangle): (index (N,) int64 of the nearest
    triangle hit at t > 0 or -1, t (N,) float64 or inf). Tests check the BVH and Embree against it."""
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    o = np.broadcast_to(np.asarray(origins, dtype=np.float64), d.shape)
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces, dtype=np.int64)]
    v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    index = np.full(d.shape[0], -1, np.int64)
    dist = np.full(d.shape[0], np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for s in range(0, d.shape[0], chunk):
            dd, oo = d[s : s + chunk, None, :], o[s : s + chunk, None, :]
            p = np.cross(dd, e2[None])
            det = np.einsum("rfk,fk->rf", p, e1)
            inv = 1.0 / det
            tv = oo - v0[None]
            u = np.einsum("rfk,rfk->rf", tv, p) * inv
            q = np.cross(tv, e1[None])
            v = np.einsum("rfk,rfk->rf", np.broadcast_to(dd, q.shape), q) * inv
            t = np.einsum("rfk,fk->rf", q, e2) * inv
            ok = (det != 0) & (u >= 0) & (u <= 1) & (v >= 0) & (u + v <= 1) & (t > 0)
            t = np.where(ok, t, np.inf)
            best = np.argmin(t, axis=1)
            bt = t[np.arange(t.shape[0]), best]
            hit = np.isfinite(bt)
            index[s : s + chunk] = np.where(hit, best, -1)
            dist[s : s + chunk] = bt
    return index, dist
