"""Coverage-first sample order: a prefix of any length is spread evenly over the directions seen.

Directions are binned on a hierarchy of direction grids: level k splits each cube face into
2^k x 2^k cells, with the face coordinates warped by ``(4 / pi) atan(s)`` so that cells are of
nearly equal solid angle (within 1.4x instead of the plain cube's 5x). Every sample gets a random
key (from ``seed``); the sample with the smallest key in a cell represents that cell, and a
sample's rank is the coarsest level at which it represents its cell (the representative of a cell
also represents its sub-cell, so ranks nest). Sorting by (rank, key) puts first one sample per
occupied coarse cell, then one per occupied finer cell, and so on: any prefix covers the directions
the object shows as evenly as that many samples can, and a list cut short (by the bandwidth
scheduler) stays spread. Different seeds choose different representatives and a different subset
of the finest level used, so successive lists fill different directions.

``spread_order_reference`` is the plain-numpy version the tests compare the kernels with; it is
also the ``backend="numpy"`` path. The numba kernels live in ``order_kernels`` and are imported
only by ``backend="numba"``: their explicit signatures compile (or load from the cache) on import,
which a node on the numpy kernels (``--kernels numpy|numpy-first``) must not wait for.
"""

from __future__ import annotations

import math

import numpy as np

MAX_LEVEL = 9  # 6 * 4^9 = 1.6 M cells of ~0.16 deg: finer than any cube map gleam composes
_WARP = 4.0 / math.pi


def _levels(n: int, max_samples: int) -> int:
    """Finest level: cells enough for 4x the samples wanted, never much finer than the samples."""
    want = 4 * max(1, max_samples)
    k = 0
    while k < MAX_LEVEL and 6 * 4**k < want and 6 * 4**k < n:
        k += 1
    return k


def _keys(n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed & 0xFFFFFFFFFFFFFFFF).random(n)


def _take(rank: np.ndarray, key: np.ndarray, max_samples: int) -> np.ndarray:
    n = rank.shape[0]
    k = min(n, max_samples)
    if k == 0:
        return np.zeros(0, np.intp)
    # Sort key (rank, key) in one float: key is in [0, 1).
    combined = rank.astype(np.float64) + key
    if k < n:
        part = np.argpartition(combined, k - 1)[:k]
        return part[np.argsort(combined[part], kind="stable")]
    return np.argsort(combined, kind="stable")


def spread_order(directions: np.ndarray, max_samples: int | None, seed: int, backend: str = "numba") -> np.ndarray:
    """Indices (K,) of the first ``max_samples`` (all if None) samples in coverage-first order;
    ``backend`` "numba" (the kernels) or "numpy" (the reference: the same indices, no numba)."""
    if backend == "numpy":
        return spread_order_reference(directions, max_samples, seed)
    if backend != "numba":
        raise ValueError(f"spread_order: backend must be numba or numpy, not {backend!r}")
    from gleam_node.sampling.order_kernels import finest_cells, rank_kernel

    d = np.ascontiguousarray(directions, dtype=np.float32)
    n = d.shape[0]
    limit = n if max_samples is None else int(max_samples)
    if n == 0 or limit <= 0:
        return np.zeros(0, np.intp)
    levels = _levels(n, limit)
    face = np.empty(n, np.int64)
    ci = np.empty(n, np.int64)
    cj = np.empty(n, np.int64)
    finest_cells(d, levels, face, ci, cj)
    key = _keys(n, seed)
    rank = np.empty(n, np.int64)
    rank_kernel(face, ci, cj, key, levels, rank)
    return _take(rank, key, limit)


def spread_order_reference(directions: np.ndarray, max_samples: int | None, seed: int) -> np.ndarray:
    """Plain-numpy ``spread_order`` (same definitions, same result)."""
    d = np.asarray(directions, dtype=np.float32).astype(np.float64)
    n = d.shape[0]
    limit = n if max_samples is None else int(max_samples)
    if n == 0 or limit <= 0:
        return np.zeros(0, np.intp)
    levels = _levels(n, limit)
    a = np.abs(d)
    xm = (a[:, 0] >= a[:, 1]) & (a[:, 0] >= a[:, 2])
    ym = ~xm & (a[:, 1] >= a[:, 2])
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        face = np.where(xm, np.where(x >= 0, 0, 1), np.where(ym, np.where(y >= 0, 2, 3), np.where(z >= 0, 4, 5)))
        s = np.where(
            xm, np.where(face == 0, -z, z) / a[:, 0], np.where(ym, x / a[:, 1], np.where(face == 4, x, -x) / a[:, 2])
        )
        t = np.where(xm, -y / a[:, 0], np.where(ym, np.where(face == 2, z, -z) / a[:, 1], -y / a[:, 2]))
    g = 1 << levels
    s = _WARP * np.arctan(np.clip(s, -1, 1))
    t = _WARP * np.arctan(np.clip(t, -1, 1))
    cj = np.clip(((s + 1.0) * 0.5 * g).astype(np.int64), 0, g - 1)
    ci = np.clip(((t + 1.0) * 0.5 * g).astype(np.int64), 0, g - 1)
    key = _keys(n, seed)
    rank = np.full(n, levels + 1, np.int64)
    for k in range(levels + 1):
        gk, shift = 1 << k, levels - k
        cell = (face * gk + (ci >> shift)) * gk + (cj >> shift)
        order = np.lexsort((key, cell))
        first = order[np.r_[True, cell[order][1:] != cell[order][:-1]]]
        rank[first] = np.minimum(rank[first], k)
    return _take(rank, key, limit)
