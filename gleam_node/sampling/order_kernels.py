"""numba kernels of ``gleam_node.sampling.order.spread_order`` (its ``backend="numba"``).

A module of its own because the explicit signatures compile (or load from numba's cache) when it is
imported: only the numba backend imports it, so a node on the numpy kernels never waits for them.
``order.spread_order_reference`` is the numpy version they are tested against.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

_WARP = 4.0 / math.pi  # order._WARP: the cube face coordinates' equal-area warp


@nb.njit(
    nb.types.void(nb.float32[:, ::1], nb.int64, nb.int64[::1], nb.int64[::1], nb.int64[::1]), cache=True, nogil=True
)
def finest_cells(d, levels, face, ci, cj):
    g = 1 << levels
    for p in range(d.shape[0]):
        x, y, z = np.float64(d[p, 0]), np.float64(d[p, 1]), np.float64(d[p, 2])
        ax, ay, az = abs(x), abs(y), abs(z)
        if ax >= ay and ax >= az:
            f = 0 if x >= 0 else 1
            s = (-z if f == 0 else z) / ax
            t = -y / ax
        elif ay >= az:
            f = 2 if y >= 0 else 3
            s = x / ay
            t = (z if f == 2 else -z) / ay
        else:
            f = 4 if z >= 0 else 5
            s = (x if f == 4 else -x) / az
            t = -y / az
        s = _WARP * math.atan(min(max(s, -1.0), 1.0))
        t = _WARP * math.atan(min(max(t, -1.0), 1.0))
        face[p] = f
        cj[p] = min(max(int((s + 1.0) * 0.5 * g), 0), g - 1)
        ci[p] = min(max(int((t + 1.0) * 0.5 * g), 0), g - 1)


@nb.njit(
    nb.types.void(nb.int64[::1], nb.int64[::1], nb.int64[::1], nb.float64[::1], nb.int64, nb.int64[::1]),
    cache=True,
    nogil=True,
)
def rank_kernel(face, ci, cj, key, levels, rank):
    n = face.shape[0]
    for p in range(n):
        rank[p] = levels + 1
    for k in range(levels + 1):
        g = 1 << k
        shift = levels - k
        best = np.full(6 * g * g, -1, dtype=np.int64)
        for p in range(n):
            c = (face[p] * g + (ci[p] >> shift)) * g + (cj[p] >> shift)
            b = best[c]
            if b < 0 or key[p] < key[b]:
                best[c] = p
        for c in range(best.shape[0]):
            b = best[c]
            if b >= 0 and rank[b] > k:
                rank[b] = k
