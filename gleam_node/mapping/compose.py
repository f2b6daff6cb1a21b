"""Cube-map composition from radiance samples: IDW within a texel radius, then nearest-neighbour fill.

This is GLEAM's composition (thesis §3.3): inverse-distance weighting with the Manhattan distance,
each sample adding its weighted radiance to the texels within a neighbourhood radius, then every
texel that no sample reached takes the value of its nearest reached texel.

Definitions (shared exactly by the numba kernels and the numpy reference):

- A sample at direction ``d`` has face ``f`` and continuous texel coordinates ``(row, col)`` on that
  face (``cubemap.directions_to_face_st`` + ``st_to_texel_coords``; texel centres are integers). Its
  own texel is ``(f, round(row), round(col))``.
- **Neighbourhood** of radius ``r`` (texels): the virtual texels ``(ri + di, ci + dj)`` of the
  sample's face grid with ``|di| + |dj| <= r`` (a Manhattan diamond, the same metric as the
  weights). Virtual texels off the face continue on the face's plane and are projected onto the
  neighbouring face (the texel containing that direction), so neighbourhoods cross edges and
  corners. If two virtual texels land on the same real texel, only the first in ring order (the
  nearer one) counts, so no texel gets a sample twice.
- **Distance** ``d = |row - vr| + |col - vc|`` in texel units on the sample's face grid, from the
  sample's exact position to the virtual texel's centre. Weight ``1 / d``. A texel with an exact
  hit (``d < EXACT_HIT_TEXELS``) takes the mean of its exact hits instead (the thesis's d = 0 case).
  At radius 0 every sample lands only in its own texel with ``d`` in [0, 1]: a texel holding several
  samples gets their 1/d-weighted mean, a texel with one sample gets that sample exactly.
- **Nearest-neighbour fill**: breadth-first over the seam-connected 4-neighbour texel graph of the
  cube (precomputed once per face size), so "nearest" is the fewest texel steps (Manhattan distance
  on the cube's surface grid); equidistant ties go to the reached texel with the lowest flat index
  ``(face * R + row) * R + col``. The result is independent of traversal order.
- Empty input gives zero faces and an all-False mask; one sample fills every texel with its value.

``idw_mask`` marks texels that IDW reached (as opposed to hole-filled).

"mean" mode (the default) takes texel means instead, weighted by each sample's solid angle:

- **Footprints**: a sample of known solid angle ``w`` stands for the square of that area (side
  ``sqrt(w / texel solid angle)`` texels, clamped to [MIN, MAX]_FOOTPRINT_TEXELS) centred on its
  ``(row, col)``; each texel its footprint overlaps gets ``w`` times the overlapping fraction
  (indices clamped to the sample's face, so nothing is lost at seams). With a pixel's footprint about
  a texel wide, assigning the whole ``w`` to one texel made a small sun's energy depend on where its
  few samples fell (0.7–1.15x of the truth in one frame of the demo's ball); spread over what it
  covers, the sun keeps its energy (within a few %). Samples of unknown solid angle are points in
  their own texel, weighted by its solid angle.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass

import numba as nb
import numpy as np

from gleam_node.mapping import cubemap

log = logging.getLogger(__name__)

MIN_FACE_SIZE = cubemap.MIN_FACE_SIZE
MAX_FACE_SIZE = cubemap.MAX_FACE_SIZE
MAX_RADIUS_TEXELS = 64
EXACT_HIT_TEXELS = 1e-6
# Footprint side limits, texels: below, a sample is a point in one texel; above, it is capped (the
# rim of a ball, where one pixel sees many degrees, spreads no further than this).
MIN_FOOTPRINT_TEXELS = 1e-3
MAX_FOOTPRINT_TEXELS = 4.0
BACKENDS = ("numba", "numpy")
MODES = ("mean", "thesis")


class ComposeInputError(ValueError):
    """Bad arguments to compose_cubemap (the message says which and why)."""


@dataclass(frozen=True)
class ComposeResult:
    """faces (6, R, R, 3) float32 linear RGB (target frame, OpenGL order); idw_mask (6, R, R) bool."""

    faces: np.ndarray
    idw_mask: np.ndarray
    sample_count: int

    @property
    def face_size(self) -> int:
        return int(self.faces.shape[1])


# ---------------------------------------------------------------------------------------------
# Geometry tables, computed once per face size (and radius) and shared by both backends.


def _project_virtual(face: np.ndarray, vr: np.ndarray, vc: np.ndarray, face_size: int) -> np.ndarray:
    """Flat texel index (N,) int32 of virtual texel centres (vr, vc) on face's extended plane."""
    step = 2.0 / face_size
    s = (vc + 0.5) * step - 1.0
    t = (vr + 0.5) * step - 1.0
    # Unnormalised directions are fine: directions_to_face_st divides by the major component.
    d = cubemap.face_st_to_directions(face, s, t)
    f, row, col = cubemap.directions_to_texels(d, face_size)
    return ((f * face_size + row) * face_size + col).astype(np.int32)


@functools.lru_cache(maxsize=8)
def _adjacency(face_size: int) -> np.ndarray:
    """Flat indices (6 R R, 4) int32 of each texel's up/down/left/right neighbour across seams."""
    r = face_size
    f, i, j = np.meshgrid(np.arange(6), np.arange(r), np.arange(r), indexing="ij")
    f, i, j = f.ravel(), i.ravel(), j.ravel()
    out = np.empty((f.size, 4), dtype=np.int32)
    for k, (di, dj) in enumerate(((-1, 0), (1, 0), (0, -1), (0, 1))):
        out[:, k] = _project_virtual(f, (i + di).astype(np.float64), (j + dj).astype(np.float64), r)
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=8)
def _extended_grid(face_size: int, margin: int) -> np.ndarray:
    """Flat texel index (6, R + 2m, R + 2m) int32 of every virtual texel of each face's plane.

    Entry ``[f, vr + m, vc + m]`` is the real texel for virtual texel (vr, vc) of face f.
    """
    r, m = face_size, margin
    n = r + 2 * m
    f, vr, vc = np.meshgrid(np.arange(6), np.arange(n) - m, np.arange(n) - m, indexing="ij")
    table = _project_virtual(f.ravel(), vr.ravel().astype(np.float64), vc.ravel().astype(np.float64), r)
    table = table.reshape(6, n, n)
    table.setflags(write=False)
    return table


@functools.lru_cache(maxsize=16)
def _diamond_offsets(radius: int) -> np.ndarray:
    """Offsets (K, 2) int64 (di, dj) with |di| + |dj| <= radius, in ring order (nearest first)."""
    rng = np.arange(-radius, radius + 1)
    di, dj = np.meshgrid(rng, rng, indexing="ij")
    di, dj = di.ravel(), dj.ravel()
    keep = np.abs(di) + np.abs(dj) <= radius
    di, dj = di[keep], dj[keep]
    order = np.lexsort((dj, di, np.abs(di) + np.abs(dj)))
    out = np.stack([di[order], dj[order]], axis=1).astype(np.int64)
    out.setflags(write=False)
    return out


# ---------------------------------------------------------------------------------------------
# numba kernels (private, typed, cached)

# The cached geometry tables are read-only so that no caller can corrupt them.
_RO_I64_2D = nb.types.Array(nb.int64, 2, "C", readonly=True)
_RO_I32_2D = nb.types.Array(nb.int32, 2, "C", readonly=True)
_RO_I32_3D = nb.types.Array(nb.int32, 3, "C", readonly=True)


@nb.njit(cache=True, nogil=True, inline="always")
def _face_select(x, y, z, ax, ay, az):
    # Face and clamped (s, t) of a direction already divided by its major component, |x|, |y|, |z|
    # of the original: the rules of cubemap.directions_to_face_st.
    if ax >= ay and ax >= az:
        f = 0 if x >= 0 else 1
        s = -z if f == 0 else z
        t = -y
    elif ay >= az:
        f = 2 if y >= 0 else 3
        s = x
        t = z if f == 2 else -z
    else:
        f = 4 if z >= 0 else 5
        s = x if f == 4 else -x
        t = -y
    return f, min(max(s, -1.0), 1.0), min(max(t, -1.0), 1.0)


@nb.njit(
    nb.types.void(nb.float64[:, ::1], nb.int64, nb.int64[::1], nb.float64[::1], nb.float64[::1]),
    cache=True,
    nogil=True,
)
def _face_coords_kernel(d, face_size, face, row, col):
    # Same operations, in the same order, as cubemap.directions_to_face_st + st_to_texel_coords,
    # so both backends see bit-identical sample positions.
    half = 0.5 * face_size
    for p in range(d.shape[0]):
        x, y, z = d[p, 0], d[p, 1], d[p, 2]
        ax, ay, az = abs(x), abs(y), abs(z)
        major = max(max(ax, ay), az)
        x, y, z = x / major, y / major, z / major
        f, s, t = _face_select(x, y, z, ax, ay, az)
        face[p] = f
        col[p] = (s + 1.0) * half - 0.5
        row[p] = (t + 1.0) * half - 0.5


@nb.njit(
    nb.types.void(
        nb.int64[::1], nb.float64[::1], nb.float64[::1], nb.float32[:, ::1], _RO_I64_2D,
        _RO_I32_3D, nb.int64, nb.int64, nb.float64[::1], nb.float64[:, ::1], nb.int32[::1],
    ),
    cache=True,
    nogil=True,
)
def _idw_kernel(face, row, col, radiance, offsets, ext, face_size, margin, wsum, vsum, stamp):
    # wsum > 0: sum of 1/d weights, vsum the weighted sums. wsum < 0: -(number of exact hits) and
    # vsum their plain sum; the first exact hit discards weighted sums (the d = 0 rule).
    n = face.shape[0]
    k = offsets.shape[0]
    last = face_size - 1
    for p in range(n):
        f = face[p]
        r = row[p]
        c = col[p]
        ri = min(max(int(np.floor(r + 0.5)), 0), last)
        ci = min(max(int(np.floor(c + 0.5)), 0), last)
        for q in range(k):
            vr = ri + offsets[q, 0]
            vc = ci + offsets[q, 1]
            if 0 <= vr <= last and 0 <= vc <= last:
                texel = (f * face_size + vr) * face_size + vc
            else:
                # Only projected texels can coincide; the nearer (earlier in ring order) counts.
                texel = ext[f, vr + margin, vc + margin]
                if stamp[texel] == p:
                    continue
                stamp[texel] = p
            d = abs(r - vr) + abs(c - vc)
            if d < EXACT_HIT_TEXELS:
                if wsum[texel] >= 0.0:
                    wsum[texel] = 0.0
                    vsum[texel, 0] = 0.0
                    vsum[texel, 1] = 0.0
                    vsum[texel, 2] = 0.0
                wsum[texel] -= 1.0
                vsum[texel, 0] += radiance[p, 0]
                vsum[texel, 1] += radiance[p, 1]
                vsum[texel, 2] += radiance[p, 2]
            elif wsum[texel] >= 0.0:
                w = 1.0 / d
                wsum[texel] += w
                vsum[texel, 0] += w * radiance[p, 0]
                vsum[texel, 1] += w * radiance[p, 1]
                vsum[texel, 2] += w * radiance[p, 2]


@nb.njit(
    nb.types.void(nb.float64[::1], nb.float64[:, ::1], _RO_I32_2D, nb.float32[:, ::1]),
    cache=True,
    nogil=True,
)
def _fill_kernel(wsum, vsum, adjacency, out):
    # BFS with a FIFO queue visits texels level by level. Each texel holds one packed key
    # (level << 32 | source); a texel first reached at level L keeps the smallest key, i.e. the
    # lowest source index among all its level L-1 parents, so visiting order does not matter.
    n = wsum.shape[0]
    unvisited = np.int64(1) << 62
    one_level = np.int64(1) << 32
    key = np.full(n, unvisited, dtype=np.int64)
    queue = np.empty(n, dtype=np.int32)
    tail = 0
    for texel in range(n):
        if wsum[texel] != 0.0:
            key[texel] = texel
            queue[tail] = texel
            tail += 1
    head = 0
    while head < tail:
        texel = queue[head]
        head += 1
        candidate = key[texel] + one_level
        for b in range(4):
            nbr = adjacency[texel, b]
            old = key[nbr]
            if candidate < old:
                key[nbr] = candidate
                if old == unvisited:
                    queue[tail] = nbr
                    tail += 1
    low = one_level - 1
    for texel in range(n):
        src = key[texel] & low
        inv = 1.0 / abs(wsum[src])
        out[texel, 0] = vsum[src, 0] * inv
        out[texel, 1] = vsum[src, 1] * inv
        out[texel, 2] = vsum[src, 2] * inv


@nb.njit(cache=True, nogil=True, inline="always")
def _add_run(wsum, acc, k, texel, s_w, s0, s1, s2, s3, s4):
    wsum[k, texel] += s_w
    acc[k, texel, 0] += s0
    acc[k, texel, 1] += s1
    acc[k, texel, 2] += s2
    acc[k, texel, 3] += s3
    acc[k, texel, 4] += s4


@nb.njit(cache=True, nogil=True, inline="always")
def _overlap(centre, half, i):
    # Length of [centre - half, centre + half] inside texel i's interval [i - 0.5, i + 0.5].
    return min(centre + half, i + 0.5) - max(centre - half, i - 0.5)


@nb.njit(cache=True, nogil=True)
def _splat_footprint(wsum, acc, f, row, col, w, area_texels, face_size, r0, r1, r2):
    side = min(max(np.sqrt(area_texels), MIN_FOOTPRINT_TEXELS), MAX_FOOTPRINT_TEXELS)
    half = 0.5 * side
    inv_area = 1.0 / (side * side)
    last = face_size - 1
    for i in range(int(np.floor(row - half + 0.5)), int(np.floor(row + half + 0.5)) + 1):
        oy = _overlap(row, half, i)
        if oy <= 0.0:
            continue
        ii = min(max(i, 0), last)
        for j in range(int(np.floor(col - half + 0.5)), int(np.floor(col + half + 0.5)) + 1):
            ox = _overlap(col, half, j)
            if ox <= 0.0:
                continue
            jj = min(max(j, 0), last)
            ww = w * (ox * oy * inv_area)
            _add_run(wsum, acc, 0, (f * face_size + ii) * face_size + jj, ww, ww * r0, ww * r1, ww * r2,
                     ww * row, ww * col)


@nb.njit(cache=True, nogil=True, inline="always")
def _split_1d(centre, half, i, last):
    # A footprint at most a texel wide, [centre - half, centre + half] with centre in texel i:
    # (overlap with i, overlap with its one neighbour or 0, the neighbour clamped to 0..last).
    lo = centre - half
    hi = centre + half
    if lo < i - 0.5:
        return hi - (i - 0.5), (i - 0.5) - lo, max(i - 1, 0)
    if hi > i + 0.5:
        return (i + 0.5) - lo, hi - (i + 0.5), min(i + 1, last)
    return hi - lo, 0.0, i


# Inputs typed read-only (writable arrays convert), float32 or float64 directions.
_MEAN_SIG = [
    nb.int64(nb.types.Array(dt, 2, "C", readonly=True), nb.types.Array(nb.float32, 2, "C", readonly=True),
             nb.types.Array(nb.float32, 1, "C", readonly=True), nb.boolean, nb.int64,
             nb.types.Array(nb.float64, 1, "C", readonly=True), nb.float64[:, ::1], nb.float64[:, :, ::1])
    for dt in (nb.float32, nb.float64)
]


@nb.njit(_MEAN_SIG, cache=True, nogil=True, error_model="numpy", boundscheck=False, fastmath={"nsz", "contract"})
def _texel_mean_kernel(d, radiance, solid, has_solid, face_size, texel_sr, wsum, acc):
    # One pass: validate, face coordinates (the operations of _face_coords_kernel), then add the
    # sample's weight w to set k: k = 0 with w its solid angle, spread over its footprint's texels
    # (_splat_footprint), k = 1 (solid angle unknown: a point sample) with w its texel's solid
    # angle, to its own texel:
    # wsum[k] += w, acc[k, :, 0:3] += w L, acc[k, :, 3] += w row, acc[k, :, 4] += w col.
    # Returns the index of the first non-finite or zero sample, or -1.
    half = 0.5 * face_size
    last = face_size - 1
    cur = -1
    cur_k = 0
    s_w = s0 = s1 = s2 = s3 = s4 = 0.0
    for p in range(d.shape[0]):
        x, y, z = np.float64(d[p, 0]), np.float64(d[p, 1]), np.float64(d[p, 2])
        r0, r1, r2 = radiance[p, 0], radiance[p, 1], radiance[p, 2]
        total = x + y + z + r0 + r1 + r2
        if total - total != 0.0:  # a NaN or inf somewhere (or an overflowing sum: check each)
            if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)
                    and np.isfinite(r0) and np.isfinite(r1) and np.isfinite(r2)):
                return p
        ax, ay, az = abs(x), abs(y), abs(z)
        major = max(max(ax, ay), az)
        if major == 0.0:
            return p
        inv = 1.0 / major
        x, y, z = x * inv, y * inv, z * inv
        f, s, t = _face_select(x, y, z, ax, ay, az)
        col = (s + 1.0) * half - 0.5
        row = (t + 1.0) * half - 0.5
        # row + 0.5 >= 0, so truncation is the floor
        ri = min(int(row + 0.5), last)
        ci = min(int(col + 0.5), last)
        texel = (f * face_size + ri) * face_size + ci
        w = texel_sr[texel]
        k = 1
        if has_solid:
            sp = np.float64(solid[p])
            if sp > 0.0 and np.isfinite(sp):
                # A sample of known solid angle covers a square footprint of that area around it
                # (module docstring, "Footprints"), of side sqrt(sp / w) texels. It stays inside its
                # own texel when half its side is at most the distance m to the texel's nearest
                # edge: (2 m)^2 w >= sp, no square root (the clamp to MIN_FOOTPRINT_TEXELS kept).
                fr = row + 0.5 - ri
                fc = col + 0.5 - ci
                m = min(min(fr, 1.0 - fr), min(fc, 1.0 - fc))
                if 4.0 * m * m * w < max(sp, (MIN_FOOTPRINT_TEXELS * MIN_FOOTPRINT_TEXELS) * w):
                    if sp > w:  # wider than a texel (the rim of a ball): the general splat
                        _splat_footprint(wsum, acc, f, row, col, sp, sp / w, face_size, r0, r1, r2)
                        continue
                    # At most a texel wide: it overlaps its own texel and at most one neighbour
                    # row and column (the overlaps of _splat_footprint, computed directly); the
                    # own texel's share joins the run below, the others go straight to memory.
                    side = max(np.sqrt(sp / w), MIN_FOOTPRINT_TEXELS)
                    half_side = 0.5 * side
                    scale = sp * (1.0 / (side * side))
                    oy, oy_n, i_n = _split_1d(row, half_side, ri, last)
                    ox, ox_n, j_n = _split_1d(col, half_side, ci, last)
                    base = f * face_size
                    if ox_n > 0.0:
                        ww = scale * (ox_n * oy)
                        _add_run(wsum, acc, 0, (base + ri) * face_size + j_n, ww, ww * r0, ww * r1, ww * r2,
                                 ww * row, ww * col)
                    if oy_n > 0.0:
                        ww = scale * (ox * oy_n)
                        _add_run(wsum, acc, 0, (base + i_n) * face_size + ci, ww, ww * r0, ww * r1, ww * r2,
                                 ww * row, ww * col)
                        if ox_n > 0.0:
                            ww = scale * (ox_n * oy_n)
                            _add_run(wsum, acc, 0, (base + i_n) * face_size + j_n, ww, ww * r0, ww * r1,
                                     ww * r2, ww * row, ww * col)
                    w = scale * (ox * oy)
                else:
                    w = sp  # inside its own texel
                k = 0
        if texel != cur or k != cur_k:
            # Dense samples come in image order, so runs share a texel: sum a run in registers
            # and add it once (no store-to-load chain through memory for every sample).
            if cur >= 0:
                _add_run(wsum, acc, cur_k, cur, s_w, s0, s1, s2, s3, s4)
            cur = texel
            cur_k = k
            s_w = s0 = s1 = s2 = s3 = s4 = 0.0
        s_w += w
        s0 += w * r0
        s1 += w * r1
        s2 += w * r2
        s3 += w * row
        s4 += w * col
    if cur >= 0:
        _add_run(wsum, acc, cur_k, cur, s_w, s0, s1, s2, s3, s4)
    return -1


@nb.njit(
    nb.types.void(nb.float64[:, ::1], nb.float64[:, :, ::1], nb.types.Array(nb.float64, 1, "C", readonly=True),
                  nb.float64[:, ::1], nb.boolean[::1]),
    cache=True,
    nogil=True,
)
def _blend_kernel(wsum2, acc2, texel_sr, values, reached):
    # The operations of _blend_sets, texel by texel (same order, same result), in place: the
    # blended means (values, centroid row, col) go to acc2[0], their weight to wsum2[0]; values
    # (n, 3) and reached (n,) are written for every texel.
    m = np.empty(5)
    for t in range(wsum2.shape[1]):
        has_k = wsum2[0, t] > 0
        has_p = wsum2[1, t] > 0
        if not (has_k or has_p):
            wsum2[0, t] = 0.0
            reached[t] = False
            values[t, 0] = values[t, 1] = values[t, 2] = 0.0
            continue
        c = min(wsum2[0, t] / texel_sr[t], 1.0) if has_p else 1.0
        if not has_k:
            c = 0.0
        tot = 0.0
        for j in range(5):
            m[j] = 0.0
        if has_k:
            for j in range(5):
                m[j] += c * acc2[0, t, j] / wsum2[0, t]
            tot += c
        if has_p:
            for j in range(5):
                m[j] += (1.0 - c) * acc2[1, t, j] / wsum2[1, t]
            tot += 1.0 - c
        for j in range(5):
            acc2[0, t, j] = m[j]
        wsum2[0, t] = tot
        reached[t] = tot > 0
        for j in range(3):
            values[t, j] = m[j]


@nb.njit(nb.types.void(nb.float64[::1], nb.float64[:, ::1], nb.float64[:, ::1], nb.boolean[::1]),
         cache=True, nogil=True)
def _spread_into_empty_kernel(wsum, vsum, values, mask):
    # IDW results (the _idw_kernel convention: wsum < 0 counts exact hits) only where no sample was.
    for t in range(wsum.shape[0]):
        if wsum[t] != 0.0 and not mask[t]:
            inv = 1.0 / abs(wsum[t])
            for c in range(3):
                values[t, c] = vsum[t, c] * inv
            mask[t] = True


_RO_I64_1D = nb.types.Array(nb.int64, 1, "C", readonly=True)
_RO_F64_2D = nb.types.Array(nb.float64, 2, "C", readonly=True)


@nb.njit(
    nb.types.void(nb.float64[:, ::1], nb.boolean[::1], _RO_I64_1D, _RO_I64_1D, _RO_I64_2D, _RO_F64_2D, _RO_I32_2D,
                  nb.float32[:, ::1]),
    cache=True,
    nogil=True,
)
def _push_pull_kernel(values, known, off, down, up_idx, up_w, adj1, out):
    # The operations of _push_pull over the flattened pyramid (_pyramid_flat): level l occupies
    # [off[l], off[l + 1]) of one buffer; down/up_idx/up_w rows use the fine level's offsets.
    levels = off.shape[0] - 2
    total = off[levels + 1]
    vals = np.zeros((total, 3))
    ok = np.zeros(total, dtype=np.bool_)
    for i in range(off[1]):
        for c in range(3):
            vals[i, c] = values[i, c]
        ok[i] = known[i]
    for lev in range(levels):
        c0 = off[lev + 1]
        cnt = np.zeros(off[lev + 2] - c0)
        for i in range(off[lev], off[lev + 1]):
            if ok[i]:
                j = c0 + down[i]
                cnt[j - c0] += 1.0
                for c in range(3):
                    vals[j, c] += vals[i, c]
        for j in range(cnt.shape[0]):
            if cnt[j] > 0:
                for c in range(3):
                    vals[c0 + j, c] = vals[c0 + j, c] / cnt[j]
                ok[c0 + j] = True
    t0 = off[levels]
    done = False
    while not done:  # 1 texel a face: empty faces take the mean of their known neighbours
        done = True
        new = ok[t0:t0 + 6].copy()
        for f in range(6):
            if not ok[t0 + f]:
                done = False
                n_ok = 0
                acc = np.zeros(3)
                for b in range(4):
                    nbr = adj1[f, b]
                    if ok[t0 + nbr]:
                        n_ok += 1
                        for c in range(3):
                            acc[c] += vals[t0 + nbr, c]
                if n_ok:
                    for c in range(3):
                        vals[t0 + f, c] = acc[c] / n_ok
                    new[f] = True
        ok[t0:t0 + 6] = new
    for lev in range(levels - 1, -1, -1):
        c0 = off[lev + 1]
        for i in range(off[lev], off[lev + 1]):
            if not ok[i]:
                j0, j1, j2, j3 = c0 + up_idx[i, 0], c0 + up_idx[i, 1], c0 + up_idx[i, 2], c0 + up_idx[i, 3]
                w0, w1, w2, w3 = up_w[i, 0], up_w[i, 1], up_w[i, 2], up_w[i, 3]
                for c in range(3):
                    vals[i, c] = (((0.0 + w0 * vals[j0, c]) + w1 * vals[j1, c]) + w2 * vals[j2, c]) + w3 * vals[j3, c]
    for i in range(off[1]):
        for c in range(3):
            out[i, c] = vals[i, c]


# ---------------------------------------------------------------------------------------------
# numpy reference (same definitions, vectorised)


def _idw_numpy(face, row, col, radiance, offsets, ext, face_size, margin, n_texels):
    last = face_size - 1
    ri = np.clip(np.floor(row + 0.5), 0, last).astype(np.int64)
    ci = np.clip(np.floor(col + 0.5), 0, last).astype(np.int64)
    vr = ri[:, None] + offsets[None, :, 0]  # (N, K), sample-major then ring order
    vc = ci[:, None] + offsets[None, :, 1]
    fb = np.broadcast_to(face[:, None], vr.shape)
    texel = ext[fb, vr + margin, vc + margin].astype(np.int64)
    inside = (vr >= 0) & (vr <= last) & (vc >= 0) & (vc <= last)
    texel = np.where(inside, (fb * face_size + vr) * face_size + vc, texel)
    d = np.abs(row[:, None] - vr) + np.abs(col[:, None] - vc)
    texel, d = texel.ravel(), d.ravel()
    sample = np.repeat(np.arange(len(face)), offsets.shape[0])
    # Keep the first (nearest-ring) occurrence of each (sample, texel) pair, in original order.
    _, first = np.unique(sample * n_texels + texel, return_index=True)
    first.sort()
    texel, d, sample = texel[first], d[first], sample[first]
    exact = d < EXACT_HIT_TEXELS
    rad = radiance.astype(np.float64)
    ecount = np.bincount(texel[exact], minlength=n_texels).astype(np.float64)
    esum = np.stack([np.bincount(texel[exact], rad[sample[exact], ch], minlength=n_texels) for ch in range(3)], 1)
    w = 1.0 / d[~exact]
    t_in = texel[~exact]
    wsum = np.bincount(t_in, w, minlength=n_texels)
    vsum = np.stack([np.bincount(t_in, w * rad[sample[~exact], ch], minlength=n_texels) for ch in range(3)], 1)
    return wsum, vsum, ecount, esum


def _nn_fill_numpy(reached, adjacency):
    n = reached.shape[0]
    source = np.full(n, -1, dtype=np.int64)
    level = np.full(n, -1, dtype=np.int64)
    frontier = np.flatnonzero(reached)
    source[frontier] = frontier
    level[frontier] = 0
    depth = 0
    while frontier.size:
        depth += 1
        nbrs = adjacency[frontier].ravel().astype(np.int64)
        parents = np.repeat(source[frontier], adjacency.shape[1])
        new = level[nbrs] == -1
        nbrs, parents = nbrs[new], parents[new]
        if nbrs.size == 0:
            break
        best = np.full(n, np.iinfo(np.int64).max, dtype=np.int64)
        np.minimum.at(best, nbrs, parents)
        frontier = np.unique(nbrs)
        level[frontier] = depth
        source[frontier] = best[frontier]
    return source


# ---------------------------------------------------------------------------------------------
# "mean" mode: texel means, IDW only into empty texels, push-pull fill (shared by both backends)


@functools.lru_cache(maxsize=8)
def _texel_sr_flat(face_size: int) -> np.ndarray:
    out = cubemap.texel_solid_angles(face_size).reshape(-1).astype(np.float64)
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=8)
def _pyramid(face_size: int) -> tuple[tuple[int, np.ndarray, np.ndarray, np.ndarray], ...]:
    """Per coarser level (size, down (n_fine,), up_idx (n_fine, 4), up_w (n_fine, 4)): the coarse
    texel each fine texel falls in, and the four coarse texels (across seams) and bilinear weights
    at each fine texel's centre. Sizes halve (rounding up) down to 1 texel a face."""
    levels = []
    rf = face_size
    while rf > 1:
        rc = (rf + 1) // 2
        f, i, j = (a.ravel() for a in np.meshgrid(np.arange(6), np.arange(rf), np.arange(rf), indexing="ij"))
        scale = rc / rf
        down = (f * rc + np.floor((i + 0.5) * scale).astype(np.int64)) * rc + np.floor((j + 0.5) * scale).astype(np.int64)
        u = (i + 0.5) * scale - 0.5
        v = (j + 0.5) * scale - 0.5
        i0, j0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
        fu, fv = u - i0, v - j0
        ext = _extended_grid(rc, 1)
        idx = np.stack([ext[f, i0 + 1 + di, j0 + 1 + dj] for di, dj in ((0, 0), (0, 1), (1, 0), (1, 1))], 1)
        w = np.stack([(1 - fu) * (1 - fv), (1 - fu) * fv, fu * (1 - fv), fu * fv], 1)
        for a in (down, idx, w):
            a.setflags(write=False)
        levels.append((rc, down, idx.astype(np.int64), w))
        rf = rc
    return tuple(levels)


@functools.lru_cache(maxsize=8)
def _pyramid_flat(face_size: int):
    """_pyramid as flat read-only arrays for _push_pull_kernel: (off, down, up_idx, up_w)."""
    levels = _pyramid(face_size)
    sizes = [6 * face_size * face_size] + [6 * rc * rc for rc, *_ in levels]
    off = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    down = np.concatenate([lv[1] for lv in levels]).astype(np.int64)
    up_idx = np.ascontiguousarray(np.concatenate([lv[2] for lv in levels]), dtype=np.int64)
    up_w = np.ascontiguousarray(np.concatenate([lv[3] for lv in levels]), dtype=np.float64)
    for a in (off, down, up_idx, up_w):
        a.setflags(write=False)
    return off, down, up_idx, up_w


def _push_pull(values: np.ndarray, known: np.ndarray, face_size: int) -> np.ndarray:
    """Fill texels not ``known`` (6 R R,) smoothly: push known means down a seam-aware pyramid,
    then pull back up with bilinear interpolation across faces; known texels keep their values."""
    levels = _pyramid(face_size)
    vals, oks = [values], [known]
    for rc, down, _, _ in levels:
        nc = 6 * rc * rc
        w = oks[-1].astype(np.float64)
        wsum = np.bincount(down, w, nc)
        vs = np.stack([np.bincount(down, w * vals[-1][:, c], nc) for c in range(3)], 1)
        ok = wsum > 0
        vc = np.zeros((nc, 3))
        vc[ok] = vs[ok] / wsum[ok, None]
        vals.append(vc)
        oks.append(ok)
    final, ok = vals[-1].copy(), oks[-1].copy()
    adjacency = _adjacency(1) if levels else _adjacency(face_size)
    while not ok.all():  # 1 texel a face: empty faces take the mean of their known neighbours
        new = ok.copy()
        for f in np.flatnonzero(~ok):
            nbr = [b for b in adjacency[f] if ok[b]]
            if nbr:
                final[f] = final[nbr].mean(axis=0)
                new[f] = True
        ok = new
    for level in range(len(levels) - 1, -1, -1):
        _, _, up_idx, up_w = levels[level]
        up = np.einsum("nk,nkc->nc", up_w, final[up_idx])
        final = np.where(oks[level][:, None], vals[level], up)
    return final


def _face_st_reciprocal(d):
    """cubemap.directions_to_face_st, dividing by the major component as x * (1 / major) like the
    texel-mean kernel (one division per sample), so both backends bin every sample alike."""
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    ax, ay, az = np.abs(x), np.abs(y), np.abs(z)
    major_x = (ax >= ay) & (ax >= az)
    major_y = ~major_x & (ay >= az)
    face = np.where(major_x, np.where(x >= 0, 0, 1), np.where(major_y, np.where(y >= 0, 2, 3), np.where(z >= 0, 4, 5)))
    inv = 1.0 / np.maximum(np.maximum(ax, ay), az)
    x, y, z = x * inv, y * inv, z * inv
    s = np.select([face == 0, face == 1, face == 4, face == 5], [-z, z, x, -x], default=x)
    t = np.select([face == 2, face == 3], [z, -z], default=-y)
    return face, np.clip(s, -1.0, 1.0), np.clip(t, -1.0, 1.0)


def _texel_means_numpy(d, rad, solid, face_size):
    face, s, t = _face_st_reciprocal(d)
    row, col = cubemap.st_to_texel_coords(s, t, face_size)
    last = face_size - 1
    ri = np.clip(np.floor(row + 0.5), 0, last).astype(np.int64)
    ci = np.clip(np.floor(col + 0.5), 0, last).astype(np.int64)
    texel = (face.astype(np.int64) * face_size + ri) * face_size + ci
    texel_w = _texel_sr_flat(face_size)[texel]
    known = np.zeros(texel.shape, bool)
    if solid is not None:
        sp = solid.astype(np.float64)
        known = (sp > 0) & np.isfinite(sp)
    n = 6 * face_size * face_size
    r64 = rad.astype(np.float64)
    cols = [r64[:, 0], r64[:, 1], r64[:, 2], row, col]
    wsum = np.zeros((2, n))
    acc = np.zeros((2, n, 5))
    unknown = ~known
    wsum[1] = np.bincount(texel[unknown], texel_w[unknown], n)
    acc[1] = np.stack([np.bincount(texel[unknown], (texel_w * c)[unknown], n) for c in cols], 1)
    if known.any():  # footprints (module docstring)
        k = np.flatnonzero(known)
        w, r, c, f = sp[k], row[k], col[k], face[k].astype(np.int64)
        side = np.clip(np.sqrt(w / texel_w[k]), MIN_FOOTPRINT_TEXELS, MAX_FOOTPRINT_TEXELS)
        half = 0.5 * side
        reach = int(np.ceil(0.5 * MAX_FOOTPRINT_TEXELS)) + 1
        for di in range(-reach, reach + 1):
            i = ri[k] + di
            oy = np.minimum(r + half, i + 0.5) - np.maximum(r - half, i - 0.5)
            for dj in range(-reach, reach + 1):
                j = ci[k] + dj
                ox = np.minimum(c + half, j + 0.5) - np.maximum(c - half, j - 0.5)
                hit = (oy > 0) & (ox > 0)
                if not hit.any():
                    continue
                tx = (f * face_size + np.clip(i, 0, last)) * face_size + np.clip(j, 0, last)
                ww = w * (ox * oy / (side * side))
                wsum[0] += np.bincount(tx[hit], ww[hit], n)
                for q, vals in enumerate(cols):
                    acc[0, :, q] += np.bincount(tx[hit], (ww * vals[k])[hit], n)
    return wsum, acc


def _blend_sets(wsum, acc, texel_sr):
    """Per texel (weight (n,), weighted sums (n, 5)) of the two sample sets: samples of known solid
    angle cover a fraction c = min(1, sum / texel solid angle) of the texel; point samples (unknown
    solid angle) stand for the rest. A texel holding one set only takes that set's mean."""
    has_k, has_p = wsum[0] > 0, wsum[1] > 0
    c = np.where(has_p, np.minimum(wsum[0] / texel_sr, 1.0), 1.0)
    c = np.where(has_k, c, 0.0)
    total = np.zeros(wsum.shape[1])
    means = np.zeros(acc.shape[1:])
    for k, frac, has in ((0, c, has_k), (1, 1.0 - c, has_p)):
        m = np.where(has, frac, 0.0)
        means[has] += m[has, None] * acc[k, has] / wsum[k, has, None]
        total += m
    return total, means


def _compose_mean(d, rad, solid, r, radius, backend) -> ComposeResult:
    n_texels = 6 * r * r
    if backend == "numba":
        wsum = np.zeros((2, n_texels))
        acc = np.zeros((2, n_texels, 5))
        has = solid is not None
        sol = solid if has else np.zeros(0, np.float32)
        bad = _texel_mean_kernel(d, rad, sol, has, r, _texel_sr_flat(r), wsum, acc)
        if bad >= 0:
            raise ComposeInputError(f"compose_cubemap: sample {bad} is not finite or its direction is the zero vector")
    else:
        wsum, acc = _texel_means_numpy(d, rad, solid, r)
    # From here on acc holds per-texel means (values, centroid row, col) and wsum marks reached.
    if backend == "numba":
        values = np.empty((n_texels, 3))
        mask = np.empty(n_texels, bool)
        _blend_kernel(wsum, acc, _texel_sr_flat(r), values, mask)
        acc = acc[0]
        reached = mask  # src below is taken before the spread marks more texels
    else:
        wsum, acc = _blend_sets(wsum, acc, _texel_sr_flat(r))
        reached = wsum > 0
        values = np.zeros((n_texels, 3))
        values[reached] = acc[reached, :3]
        mask = reached.copy()
    src = np.flatnonzero(reached) if radius > 0 else np.zeros(0, np.intp)
    if radius > 0 and src.size:
        # IDW from each reached texel's weighted sample centroid, only into texels no sample reached.
        face_t = (src // (r * r)).astype(np.int64)
        row_c = acc[src, 3]
        col_c = acc[src, 4]
        val = np.ascontiguousarray(values[src], dtype=np.float32)
        offsets = _diamond_offsets(radius)
        margin = max(radius, 1)
        ext = _extended_grid(r, margin)
        if backend == "numba":
            w2 = np.zeros(n_texels)
            v2 = np.zeros((n_texels, 3))
            stamp = np.full(n_texels, -1, dtype=np.int32)
            _idw_kernel(face_t, row_c, col_c, val, offsets, ext, r, margin, w2, v2, stamp)
            _spread_into_empty_kernel(w2, v2, values, mask)
        else:
            w2, v2, ecount, esum = _idw_numpy(face_t, row_c, col_c, val, offsets, ext, r, margin, n_texels)
            exact = ecount > 0
            got = exact | (w2 > 0)
            spread_val = np.zeros((n_texels, 3))
            weighted = got & ~exact
            spread_val[weighted] = v2[weighted] * (1.0 / w2[weighted, None])
            spread_val[exact] = esum[exact] * (1.0 / ecount[exact, None])
            spread = got & ~reached
            values[spread] = spread_val[spread]
            mask |= spread
    if backend == "numba":
        out = np.empty((n_texels, 3), np.float32)
        _push_pull_kernel(values, mask, *_pyramid_flat(r), _adjacency(1), out)
        faces = out.reshape(6, r, r, 3)
    else:
        faces = _push_pull(values, mask, r).astype(np.float32).reshape(6, r, r, 3)
    return ComposeResult(faces, mask.reshape(6, r, r), int(d.shape[0]))


# ---------------------------------------------------------------------------------------------
# public API


def _check_params(face_size, radius_texels, backend, mode):
    if backend not in BACKENDS:
        raise ComposeInputError(f"compose_cubemap: backend must be one of {BACKENDS}, not {backend!r}")
    if mode not in MODES:
        raise ComposeInputError(f"compose_cubemap: mode must be one of {MODES}, not {mode!r}")
    if isinstance(face_size, bool) or not isinstance(face_size, (int, np.integer)):
        raise ComposeInputError(f"compose_cubemap: face_size must be an int, got {face_size!r}")
    if not MIN_FACE_SIZE <= face_size <= MAX_FACE_SIZE:
        raise ComposeInputError(f"compose_cubemap: face_size {face_size} outside {MIN_FACE_SIZE}..{MAX_FACE_SIZE}")
    if isinstance(radius_texels, bool) or not isinstance(radius_texels, (int, np.integer)):
        raise ComposeInputError(f"compose_cubemap: radius_texels must be an int, got {radius_texels!r}")
    if not 0 <= radius_texels <= min(MAX_RADIUS_TEXELS, face_size):
        raise ComposeInputError(
            f"compose_cubemap: radius_texels {radius_texels} outside 0..{min(MAX_RADIUS_TEXELS, face_size)}"
        )


def _check_shapes(d, rad, solid):
    if d.ndim != 2 or d.shape[1] != 3:
        raise ComposeInputError(f"compose_cubemap: directions must be (N, 3), got shape {d.shape}")
    if rad.shape != d.shape:
        raise ComposeInputError(f"compose_cubemap: radiance shape {rad.shape} does not match directions {d.shape}")
    if solid is not None and solid.shape != (d.shape[0],):
        raise ComposeInputError(f"compose_cubemap: solid_angle_sr must be ({d.shape[0]},), got {solid.shape}")


def _prepare(directions, radiance, face_size, radius_texels, backend, mode="thesis", solid=None):
    _check_params(face_size, radius_texels, backend, mode)
    d = np.asarray(directions, dtype=np.float64)
    rad = np.asarray(radiance, dtype=np.float32)
    _check_shapes(d, rad, solid)
    if not np.all(np.isfinite(d)) or not np.all(np.isfinite(rad)):
        raise ComposeInputError("compose_cubemap: directions and radiance must be finite")
    if d.shape[0] and np.any(np.max(np.abs(d), axis=1) == 0.0):
        raise ComposeInputError("compose_cubemap: a direction is the zero vector")
    return d, np.ascontiguousarray(rad)


def compose_cubemap(
    directions: np.ndarray,
    radiance: np.ndarray,
    *,
    face_size: int = 64,
    radius_texels: int = 0,
    backend: str = "numba",
    mode: str = "mean",
    solid_angle_sr: np.ndarray | None = None,
) -> ComposeResult:
    """Compose a cube map from samples (see the module docstring for the exact definitions).

    directions (N, 3) float, non-zero (need not be unit), target frame, pointing to the light;
    radiance (N, 3) float linear RGB. face_size 16..512; radius_texels 0..min(64, face_size).
    mode "mean" (default): each texel is the solid-angle weighted mean of its samples
    (``solid_angle_sr`` (N,), a value <= 0 or NaN = unknown = the texel's solid angle), IDW within
    the radius only into texels no sample reached, push-pull fill of the rest; "thesis": GLEAM's
    IDW + nearest-neighbour fill (solid angles ignored).
    Returns ComposeResult(faces (6, R, R, 3) float32, idw_mask (6, R, R) bool, sample_count).
    """
    if mode == "thesis":
        return _compose_thesis(directions, radiance, face_size, radius_texels, backend)
    _check_params(face_size, radius_texels, backend, mode)
    solid = None if solid_angle_sr is None else np.asarray(solid_angle_sr, dtype=np.float32).reshape(-1)
    r = int(face_size)
    if backend == "numba":
        # No float64 copy and no separate finiteness scan: the kernel reads float32 or float64 and
        # checks every value as it goes (dense frames reach a million samples).
        d = np.asarray(directions)
        if d.dtype not in (np.float32, np.float64):
            d = d.astype(np.float64)
        d = np.ascontiguousarray(d)
        rad = np.ascontiguousarray(radiance, dtype=np.float32)
        _check_shapes(d, rad, solid)
        if solid is not None:
            solid = np.ascontiguousarray(solid)
    else:
        d, rad = _prepare(directions, radiance, face_size, radius_texels, backend, mode, solid)
    if d.shape[0] == 0:
        return ComposeResult(np.zeros((6, r, r, 3), np.float32), np.zeros((6, r, r), bool), 0)
    return _compose_mean(d, rad, solid, r, int(radius_texels), backend)


def _compose_thesis(directions, radiance, face_size, radius_texels, backend) -> ComposeResult:
    d, rad = _prepare(directions, radiance, face_size, radius_texels, backend)
    r = int(face_size)
    radius = int(radius_texels)
    n_texels = 6 * r * r
    n = d.shape[0]
    if n == 0:
        return ComposeResult(np.zeros((6, r, r, 3), np.float32), np.zeros((6, r, r), bool), 0)
    offsets = _diamond_offsets(radius)
    margin = max(radius, 1)
    ext = _extended_grid(r, margin)
    adjacency = _adjacency(r)
    if backend == "numba":
        face = np.empty(n, np.int64)
        row = np.empty(n, np.float64)
        col = np.empty(n, np.float64)
        _face_coords_kernel(np.ascontiguousarray(d), r, face, row, col)
        wsum = np.zeros(n_texels)
        vsum = np.zeros((n_texels, 3))
        # Stamps only guard projected (off-face) texels, which radius 0 never produces.
        stamp = np.full(n_texels if radius > 0 else 1, -1, dtype=np.int32)
        _idw_kernel(face, row, col, rad, offsets, ext, r, margin, wsum, vsum, stamp)
        out = np.empty((n_texels, 3), np.float32)
        _fill_kernel(wsum, vsum, adjacency, out)
        reached = wsum != 0.0
        return ComposeResult(out.reshape(6, r, r, 3), reached.reshape(6, r, r), int(n))
    face, s, t = cubemap.directions_to_face_st(d)
    row, col = cubemap.st_to_texel_coords(s, t, r)
    wsum, vsum, ecount, esum = _idw_numpy(face.astype(np.int64), row, col, rad, offsets, ext, r, margin, n_texels)
    exact = ecount > 0
    reached = exact | (wsum > 0)
    values = np.zeros((n_texels, 3))
    weighted = reached & ~exact
    values[weighted] = vsum[weighted] * (1.0 / wsum[weighted, None])
    values[exact] = esum[exact] * (1.0 / ecount[exact, None])
    source = _nn_fill_numpy(reached, adjacency)
    faces = values[source].astype(np.float32).reshape(6, r, r, 3)
    return ComposeResult(faces, reached.reshape(6, r, r), int(n))


def compose_cubemap_reference(
    directions: np.ndarray,
    radiance: np.ndarray,
    *,
    face_size: int = 64,
    radius_texels: int = 0,
    mode: str = "mean",
    solid_angle_sr: np.ndarray | None = None,
) -> ComposeResult:
    """The plain-numpy reference of compose_cubemap (same definitions, same result)."""
    return compose_cubemap(directions, radiance, face_size=face_size, radius_texels=radius_texels, backend="numpy",
                           mode=mode, solid_angle_sr=solid_angle_sr)


def warm_up() -> None:
    """Load (or compile, first time) the numba kernels so the first real update is not slow."""
    rng = np.random.default_rng(0)
    d = rng.normal(size=(8, 3))
    for mode in MODES:
        compose_cubemap(d, np.ones((8, 3), np.float32), face_size=MIN_FACE_SIZE, radius_texels=1, mode=mode)
