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
- **Weights**: a sample may count ``weight`` times its shares (a peer's list that took a fifth of
  its view's pixels stands for the rest too: weight 5; the pixels it took for their brightness
  stand for themselves: 1), so a texel's mean weighs views by the area they cover, however sparsely
  they were sent; where a sample lands stays its own footprint's.
"""

from __future__ import annotations

import functools
import logging
import threading
from dataclasses import dataclass

import numpy as np

from gleam_node.mapping import cubemap
from gleam_node.mapping.texel_rules import EXACT_HIT_TEXELS, MAX_FOOTPRINT_TEXELS, MIN_FOOTPRINT_TEXELS

log = logging.getLogger(__name__)

MIN_FACE_SIZE = cubemap.MIN_FACE_SIZE
MAX_FACE_SIZE = cubemap.MAX_FACE_SIZE
MAX_RADIUS_TEXELS = 64
_LUMINANCE = np.array([0.2126, 0.7152, 0.0722])  # Rec. 709: which of two texel values is brighter
BACKENDS = ("numba", "numpy")
MODES = ("mean", "thesis")


class ComposeInputError(ValueError):
    """Bad arguments to compose_cubemap (the message says which and why)."""


@dataclass(frozen=True)
class ComposeResult:
    """faces (6, R, R, 3) float32 linear RGB (target frame, OpenGL order); idw_mask (6, R, R) bool;
    clipped_mask (6, R, R) bool: texels whose value is a lower bound (only clipped samples reached
    them, or their clipped samples outshine the rest), None when no sample was clipped."""

    faces: np.ndarray
    idw_mask: np.ndarray
    sample_count: int
    clipped_mask: np.ndarray | None = None

    @property
    def clipped_texels(self) -> int:
        return 0 if self.clipped_mask is None else int(np.count_nonzero(self.clipped_mask))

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


def _kernels():
    """The numba kernels (compose_kernels), imported on first use: the numpy backend never loads numba."""
    from gleam_node.mapping import compose_kernels

    return compose_kernels


# ---------------------------------------------------------------------------------------------
# numpy reference (same definitions, vectorised)


# Samples per block in _idw_numpy's (sample, offset) pairs: their (N, K) temporaries a block's.
_IDW_BLOCK_SAMPLES = 4096


def _idw_pairs_numpy(face, row, col, offsets, ext, face_size, margin, n_texels, s0):
    """(texel, distance, sample) of the samples' (sample s0 onwards) diamond neighbours, sample-major
    then ring order, each (sample, texel) pair once (its nearest ring)."""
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
    sample = np.repeat(np.arange(s0, s0 + len(face)), offsets.shape[0])
    # Keep the first (nearest-ring) occurrence of each (sample, texel) pair, in original order.
    _, first = np.unique(sample * n_texels + texel, return_index=True)
    first.sort()
    return texel[first], d[first], sample[first]


def _idw_numpy(face, row, col, radiance, offsets, ext, face_size, margin, n_texels):
    # The pairs a block of samples at a time: a pair's key holds its sample, so each block's unique
    # pairs, in order, are the whole array's (the sums below then run over the same arrays).
    blocks = [
        _idw_pairs_numpy(face[b], row[b], col[b], offsets, ext, face_size, margin, n_texels, b.start)
        for b in (slice(p0, p0 + _IDW_BLOCK_SAMPLES) for p0 in range(0, len(face), _IDW_BLOCK_SAMPLES))
    ]
    texel, d, sample = (
        (np.concatenate([blk[k] for blk in blocks]) for k in range(3))
        if blocks
        else (np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64))
    )
    del blocks
    exact = d < EXACT_HIT_TEXELS
    rad = radiance.astype(np.float64)
    ecount = np.bincount(texel[exact], minlength=n_texels).astype(np.float64)
    esum = np.stack([np.bincount(texel[exact], rad[sample[exact], ch], minlength=n_texels) for ch in range(3)], 1)
    w = 1.0 / d[~exact]
    t_in = texel[~exact]
    wsum = np.bincount(t_in, w, minlength=n_texels)
    vsum = np.stack([np.bincount(t_in, w * rad[sample[~exact], ch], minlength=n_texels) for ch in range(3)], 1)
    return wsum, vsum, ecount, esum


def _idw_values_numpy(wsum, vsum, ecount, esum):
    """(values (n, 3), reached (n,)) from _idw_numpy's sums: a texel with exact hits takes their
    mean (the d = 0 rule), any other reached texel its 1/d-weighted mean, the rest zero."""
    exact = ecount > 0
    reached = exact | (wsum > 0)
    values = np.zeros((wsum.shape[0], 3))
    weighted = reached & ~exact
    values[weighted] = vsum[weighted] * (1.0 / wsum[weighted, None])
    values[exact] = esum[exact] * (1.0 / ecount[exact, None])
    return values, reached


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
        down = (f * rc + np.floor((i + 0.5) * scale).astype(np.int64)) * rc + np.floor((j + 0.5) * scale).astype(
            np.int64
        )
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
    """_pyramid's coarser levels as flat read-only arrays for _push_pull_sparse_kernel: (off, down,
    up_idx, up_w), level l's texels at [off[l], off[l + 1]) of the whole pyramid (level 0 the map),
    the tables' rows those of fine levels 1.. from off[1] on (level 0's come from _fine_level_1d)."""
    levels = _pyramid(face_size)
    sizes = [6 * face_size * face_size] + [6 * rc * rc for rc, *_ in levels]
    off = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    coarse = levels[1:]
    down = np.concatenate([lv[1] for lv in coarse] + [np.zeros(0)]).astype(np.int64)
    up_idx = np.ascontiguousarray(np.concatenate([lv[2] for lv in coarse] + [np.zeros((0, 4))]), dtype=np.int64)
    up_w = np.ascontiguousarray(np.concatenate([lv[3] for lv in coarse] + [np.zeros((0, 4))]), dtype=np.float64)
    for a in (off, down, up_idx, up_w):
        a.setflags(write=False)
    return off, down, up_idx, up_w


@functools.lru_cache(maxsize=8)
def _fine_level_1d(face_size: int):
    """_pyramid's finest level by row and column (its tables are separable), computed as _pyramid
    computes them: (down (R,) int64: the coarse row of each row, i0 (R,) int64 and fu (R,) float64:
    the bilinear pull's first coarse row and fraction, up_ext: the coarse level's extended grid)."""
    rf = face_size
    rc = (rf + 1) // 2
    i = np.arange(rf)
    scale = rc / rf
    down = np.floor((i + 0.5) * scale).astype(np.int64)
    u = (i + 0.5) * scale - 0.5
    i0 = np.floor(u).astype(np.int64)
    fu = u - i0
    out = (down, i0, fu, _extended_grid(rc, 1))
    for a in out[:3]:
        a.setflags(write=False)
    return out


@functools.lru_cache(maxsize=8)
def _pyramid_down3(face_size: int) -> tuple[np.ndarray, ...]:
    """Per level of _pyramid, the flat (coarse texel, channel) index 3 down + c of each fine texel's
    channels (n_fine, 3): one bincount pushes all three channels."""
    out = tuple(lv[1][:, None] * 3 + np.arange(3) for lv in _pyramid(face_size))
    for a in out:
        a.setflags(write=False)
    return out


def _push_pull(values: np.ndarray, known: np.ndarray, face_size: int) -> np.ndarray:
    """Fill texels not ``known`` (6 R R,) smoothly: push known means down a seam-aware pyramid,
    then pull back up with bilinear interpolation across faces; known texels keep their values."""
    levels = _pyramid(face_size)
    vals, oks = [values], [known]
    for (rc, down, _, _), down3 in zip(levels, _pyramid_down3(face_size)):
        nc = 6 * rc * rc
        ok = oks[-1]
        cnt = np.bincount(down[ok], minlength=nc)
        vs = np.bincount(down3[ok].ravel(), vals[-1][ok].ravel(), 3 * nc).reshape(nc, 3)
        ok = cnt > 0
        vc = np.zeros((nc, 3))
        vc[ok] = vs[ok] / cnt[ok, None]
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
        miss = np.flatnonzero(~oks[level])
        fine = vals[level].copy() if level == 0 else vals[level]
        if miss.size:  # bilinear from the coarser level, summed in the kernel's order
            idx, w = up_idx[miss], up_w[miss]
            up = w[:, 0, None] * final[idx[:, 0]]
            for q in (1, 2, 3):
                up += w[:, q, None] * final[idx[:, q]]
            fine[miss] = up
        final = fine
    return final


def _face_st_reciprocal(d):
    """cubemap.directions_to_face_st, dividing by the major component as x * (1 / major) like the
    texel-mean kernel (one division per sample), so both backends bin every sample alike.
    Returns (face (N,) int64, s, t, major (N,) float64)."""
    x, y, z = np.ascontiguousarray(d.T, dtype=np.float64)  # contiguous rows, not strided columns
    ax, ay, az = np.abs(x), np.abs(y), np.abs(z)
    major_x = (ax >= ay) & (ax >= az)
    major_z = ~major_x & (ay < az)
    major_y = ~(major_x | major_z)
    major = np.maximum(np.maximum(ax, ay), az)
    with np.errstate(divide="ignore"):  # a zero direction is reported by the caller
        inv = 1.0 / major
    neg = np.where(major_x, x, np.where(major_y, y, z)) < 0  # the major component's sign
    face = (2 * (major_y.view(np.int8) + 2 * major_z.view(np.int8)) + neg.view(np.int8)).astype(np.int64)
    # Faces 0/1 (+-x): s = -z/+z, t = -y; 2/3 (+-y): s = x, t = +z/-z; 4/5 (+-z): s = +x/-x, t = -y.
    # Negation is exact, so picking the operand and its sign first gives the kernel's s and t.
    s = np.where(major_x, z, x) * inv
    np.negative(s, out=s, where=np.where(major_x, ~neg, major_z & neg))
    t = np.where(major_y, z, y) * inv
    np.negative(t, out=t, where=~major_y | neg)
    np.clip(s, -1.0, 1.0, out=s)
    np.clip(t, -1.0, 1.0, out=t)
    return face, s, t, major


def _overlap_1d(centre, half, i):
    # Length of [centre - half, centre + half] inside texel i's interval [i - 0.5, i + 0.5].
    return np.minimum(centre + half, i + 0.5) - np.maximum(centre - half, i - 0.5)


def _split_1d(centre, half, i, last):
    """compose_kernels._split_1d over arrays: (own overlap, neighbour overlap or 0, neighbour).
    The footprint is at most a texel wide, so it never crosses both edges of its texel (exactly, as
    i +- 0.5 are floats): the overlap with texel i is min(hi, i + 0.5) - max(lo, i - 0.5) exactly."""
    lo = centre - half
    hi = centre + half
    a = i - 0.5
    b = i + 0.5
    below = lo < a
    above = hi > b
    own = np.minimum(hi, b) - np.maximum(lo, a)
    nbr_w = np.where(below, a - lo, np.maximum(hi - b, 0.0))
    nbr = np.clip(i + (above.view(np.int8) - below.view(np.int8)), 0, last)
    return own, nbr_w, nbr


# Footprints per block in _wide_footprints: its (M, 5, 5) float64 and int64 temporaries a block's.
_FOOTPRINT_BLOCK = 2048


def _wide_footprints(row, col, sp, w, face, face_size):
    """(texel, weight, sample) of footprints wider than a texel (compose_kernels._splat_footprint),
    over the at most 5 x 5 texels a footprint of side <= MAX_FOOTPRINT_TEXELS can reach; a block of
    footprints at a time (each pair's arithmetic its own, the pairs in the same order)."""
    if len(row) <= _FOOTPRINT_BLOCK:
        return _wide_footprints_block(row, col, sp, w, face, face_size)
    blocks = []
    for p0 in range(0, len(row), _FOOTPRINT_BLOCK):
        b = slice(p0, p0 + _FOOTPRINT_BLOCK)
        tx, ww, smp = _wide_footprints_block(row[b], col[b], sp[b], w[b], face[b], face_size)
        blocks.append((tx, ww, smp + p0))
    return tuple(np.concatenate([blk[k] for blk in blocks]) for k in range(3))


def _wide_footprints_block(row, col, sp, w, face, face_size):
    last = face_size - 1
    side = np.clip(np.sqrt(sp / w), MIN_FOOTPRINT_TEXELS, MAX_FOOTPRINT_TEXELS)
    half = 0.5 * side
    inv_area = 1.0 / (side * side)
    span = int(np.floor(MAX_FOOTPRINT_TEXELS)) + 1
    steps = np.arange(span)
    i0 = np.floor(row - half + 0.5)
    j0 = np.floor(col - half + 0.5)
    i = i0[:, None] + steps  # (M, span)
    j = j0[:, None] + steps
    oy = _overlap_1d(row[:, None], half[:, None], i)
    ox = _overlap_1d(col[:, None], half[:, None], j)
    oy[(i > np.floor(row + half + 0.5)[:, None]) | (oy <= 0.0)] = 0.0
    ox[(j > np.floor(col + half + 0.5)[:, None]) | (ox <= 0.0)] = 0.0
    ww = sp[:, None, None] * (ox[:, None, :] * oy[:, :, None] * inv_area[:, None, None])  # (M, i, j)
    ii = np.clip(i, 0, last).astype(np.int64)
    jj = np.clip(j, 0, last).astype(np.int64)
    texel = (face[:, None, None] * face_size + ii[:, :, None]) * face_size + jj[:, None, :]
    hit = (oy[:, :, None] > 0.0) & (ox[:, None, :] > 0.0)
    sample = np.broadcast_to(np.arange(len(row))[:, None, None], hit.shape)
    return texel[hit], ww[hit], sample[hit]


# Samples per block in _texel_means_numpy: a block's temporaries stay in the CPU cache.
_BLOCK_SAMPLES = 65536


def _texel_means_numpy(d, rad, solid, face_size, centroids=True, weight=None):
    """The texel sums of _texel_mean_kernel (wsum (2, n), acc (2, n, 5)), grouped as its branches:
    every sample adds to its own texel (a point, a footprint inside its texel, or the own share of
    one at most a texel wide), then the shares of those in the neighbour column, row and diagonal
    texel, then footprints wider than a texel; each sum is one bincount per group, per block of
    samples. Without ``centroids`` the weighted row and column sums (read only by the IDW) stay 0.
    ``weight`` (N,): each sample's shares times it."""
    n = 6 * face_size * face_size
    wsum = np.zeros(2 * n)
    acc = np.zeros((2 * n, 5))
    for p0 in range(0, d.shape[0], _BLOCK_SAMPLES):
        block = slice(p0, p0 + _BLOCK_SAMPLES)
        _add_texel_sums(
            d[block],
            rad[block],
            None if solid is None else solid[block],
            face_size,
            5 if centroids else 3,
            wsum,
            acc,
            None if weight is None else weight[block],
        )
    return wsum.reshape(2, n), acc.reshape(2, n, 5)


def _add_texel_sums(d, rad, solid, face_size, n_sums, wsum, acc, weight=None):
    """Add one block's sums (the first n_sums of acc's columns) to wsum (2 n,) and acc (2 n, 5)."""
    face, s, t, _ = _face_st_reciprocal(d)
    half = 0.5 * face_size
    col = (s + 1.0) * half - 0.5
    row = (t + 1.0) * half - 0.5
    last = face_size - 1
    # row + 0.5 >= 0, so truncation is the floor
    ri = np.minimum((row + 0.5).astype(np.int64), last)
    ci = np.minimum((col + 0.5).astype(np.int64), last)
    texel = (face * face_size + ri) * face_size + ci
    w = _texel_sr_flat(face_size)[texel]
    n = 6 * face_size * face_size
    key = texel + n  # own texel in set k at k * n + texel; set 1 = point samples
    groups = []  # (texel, weight, sample index or slice) of shares outside the own texel (set 0)
    if solid is not None:
        sp = solid.astype(np.float64)
        known = (sp > 0.0) & np.isfinite(sp)
        sp = np.where(known, sp, w)  # (unknown ones stay points: the masks below exclude them)
        np.copyto(key, texel, where=known)
        fr = row + 0.5 - ri
        fc = col + 0.5 - ci
        m = np.minimum(np.minimum(fr, 1.0 - fr), np.minimum(fc, 1.0 - fc))
        out = (4.0 * m * m * w < np.maximum(sp, (MIN_FOOTPRINT_TEXELS * MIN_FOOTPRINT_TEXELS) * w)) & known
        wide = out & (sp > w)
        split = out & ~wide
        own_w = sp.copy()  # a point (sp = w), or a footprint inside its own texel: all of it there
        if wide.any():
            g = np.flatnonzero(wide)
            own_w[g] = 0.0  # the general splat covers its own texel too
            tx, ww, smp = _wide_footprints(row[g], col[g], sp[g], w[g], face[g], face_size)
            groups.append((tx, ww, g[smp]))
        n_split = np.count_nonzero(split)
        if n_split:
            # Over all samples when most are split (no gathers; weight 0 where not split), else
            # over the split ones.
            every = 2 * n_split > split.size
            g = slice(None) if every else np.flatnonzero(split)
            sw, ss, sr, sc, sri, sci = w[g], sp[g], row[g], col[g], ri[g], ci[g]
            side = np.maximum(np.sqrt(ss / sw), MIN_FOOTPRINT_TEXELS)
            half_side = 0.5 * side
            scale = ss * (1.0 / (side * side))
            if every:
                scale[~split] = 0.0
            oy, oy_n, i_n = _split_1d(sr, half_side, sri, last)
            ox, ox_n, j_n = _split_1d(sc, half_side, sci, last)
            own = scale * (ox * oy)
            if every:
                np.copyto(own_w, own, where=split)
            else:
                own_w[g] = own
            base = face[g] * face_size
            for i_t, j_t, a, b in ((sri, j_n, ox_n, oy), (i_n, sci, ox, oy_n), (i_n, j_n, ox_n, oy_n)):
                groups.append(((base + i_t) * face_size + j_t, scale * (a * b), g))
        w = own_w
    if weight is not None:
        m = weight.astype(np.float64)
        w = w * m
        groups = [(tx, ww * (m[smp] if isinstance(smp, np.ndarray) else m), smp) for tx, ww, smp in groups]
    cols = (rad[:, 0], rad[:, 1], rad[:, 2], row, col)[:n_sums]
    wsum += np.bincount(key, w, 2 * n)
    for q, c in enumerate(cols):
        acc[:, q] += np.bincount(key, w * c, 2 * n)
    for tx, ww, smp in groups:
        wsum[:n] += np.bincount(tx, ww, n)
        for q, c in enumerate(cols):
            acc[:n, q] += np.bincount(tx, ww * c[smp], n)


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
        if not has.any():
            continue
        m = np.where(has, frac, 0.0)
        # (m acc) / wsum where the set has samples, 0 elsewhere (the kernel's order of operations)
        means += np.divide(m[:, None] * acc[k], wsum[k][:, None], out=np.zeros_like(means), where=has[:, None])
        total += m
    return total, means


def _texel_sums(d, rad, solid, r, radius, backend, weight=None, out=None):
    """ "mean" mode's texel sums (wsum (2, n), acc (2, n, 5)) of the samples, by the backend; with
    ``weight`` (N,) float32, each sample's shares times it. ``out`` (numba): (wsum, acc) to add to
    (zero) instead of new arrays."""
    if backend == "numba":
        n_texels = 6 * r * r
        wsum, acc = (np.zeros((2, n_texels)), np.zeros((2, n_texels, 5))) if out is None else out
        has = solid is not None
        sol = solid if has else np.zeros(0, np.float32)
        wt = np.zeros(0, np.float32) if weight is None else np.ascontiguousarray(weight, dtype=np.float32)
        bad = _kernels()._texel_mean_kernel(
            d, rad, sol, has, r, _texel_sr_flat(r), wsum, acc, radius > 0, wt, weight is not None
        )
        if bad >= 0:
            raise ComposeInputError(f"compose_cubemap: sample {bad} is not finite or its direction is the zero vector")
        return wsum, acc
    return _texel_means_numpy(d, rad, solid, r, centroids=radius > 0, weight=weight)


# keep_bright_energy: samples brighter than this quantile (of the samples) are a compact light.
BRIGHT_SAMPLE_QUANTILE = 0.999


def bright_level(rad: np.ndarray) -> float:
    """The ``BRIGHT_SAMPLE_QUANTILE`` of samples' brightest channel (N, 3): above it, a compact light."""
    peak = np.maximum(np.maximum(rad[:, 0], rad[:, 1]), rad[:, 2])  # (a reduction along 3 is slow)
    k = min(int(BRIGHT_SAMPLE_QUANTILE * rad.shape[0]), rad.shape[0] - 1)
    return float(np.partition(peak, k)[k])


def split_bright(
    rad: np.ndarray, solid: np.ndarray | None, level: float | None = None
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """(base radiance (N, 3) float32, indices of the bright samples of known solid angle, indices of
    the bright point samples; None where there are none): samples whose brightest channel exceeds
    ``level`` (default: ``bright_level`` of these) are scaled down to it (colour kept) in the base;
    their excess is ``rad - base`` at the indices. Without solid angles nothing is split."""
    if solid is None or rad.shape[0] < 2:
        return rad, None, None
    peak = np.maximum(np.maximum(rad[:, 0], rad[:, 1]), rad[:, 2])
    level = bright_level(rad) if level is None else float(level)
    over = peak > level
    if level <= 0 or not over.any():
        return rad, None, None
    known = (solid > 0) & np.isfinite(solid)
    base = rad.copy()
    idx = np.flatnonzero(over)
    base[idx] *= (level / peak[idx])[:, None].astype(np.float32)
    bright, points = np.flatnonzero(over & known), np.flatnonzero(over & ~known)
    return base, bright if bright.size else None, points if points.size else None


def _compose_blocks(
    d, rad, solid, r, radius, backend, blocks, *, clipped=None, keep_bright_energy=False
) -> ComposeResult:
    """ "mean" mode over blocks of samples (a view each): ``blocks`` is a list of (start, stop,
    weight (m,) or None, evidence weight (m,) or None, boost); each block's texel sums weigh its
    samples by ``weight``, and count in the map by its evidence (the same shares by the evidence
    weight; None: the sums' own weights) times ``boost`` (compose_views). One block (0, N, weight,
    None, 1) is compose_cubemap's.

    ``clipped`` (N,) bool marks lower bounds: their share of the sums is kept apart too, so a
    texel they light is at least their mean and the texels that take their value are marked.
    ``keep_bright_energy``: a compact light's excess over the bright level (split_bright) goes to
    the texels its footprints cover as energy (radiance x solid angle / texel solid angle) instead
    of into their means, where its share of the weight, not of the texel, would decide: a sun in
    one or two pixels (a physically sized sun on a webcam's ball) then keeps its energy however its
    footprint and its neighbours' tile the texel. Bright point samples (no solid angle, so no
    energy to keep) add their excess as the plain blend would, except in the texels where samples
    of known solid angle measured such a light: one pixel's sun from a peer, standing for the whole
    rest of a texel, would add many times its energy there. Each block's level is its own
    (``bright_level``); views that measured the same light are averaged by their evidence."""
    rad_base, bright, points = rad, None, None
    if keep_bright_energy and d.shape[0] > 1:
        # Each view's bright light by its own level (a view is one measurement of the sky; one
        # level for all, the dense view's, left peers' suns over-weighted: measured worse).
        found_b, found_p = [], []
        for lo, hi, *_ in blocks:
            part = rad[lo:hi]
            if hi - lo < 2:
                continue
            base, bb, pp = split_bright(part, None if solid is None else solid[lo:hi])
            if base is not part:
                rad_base = rad.copy() if rad_base is rad else rad_base
                rad_base[lo:hi] = base
            found_b += [] if bb is None else [bb + lo]
            found_p += [] if pp is None else [pp + lo]
        bright = np.concatenate(found_b) if found_b else None
        points = np.concatenate(found_p) if found_p else None
    is_point = np.zeros(d.shape[0], bool)
    if points is not None:
        is_point[points] = True
    is_bright = np.zeros(d.shape[0], bool)
    if bright is not None:
        is_bright[bright] = True
    clip = clipped if clipped is not None and clipped.any() else None
    wsum = acc = wsum_c = acc_c = acc_p = energy = evidence = None

    def add(total, part):
        return part if total is None else total + part

    def sub(a, i):  # (a block's subset as the kernels take it)
        return None if a is None else np.ascontiguousarray(a[i])

    for start, stop, w, ev_w, boost in blocks:
        if stop <= start:
            continue
        pick = slice(start, stop)
        part = (d[pick], rad_base[pick], None if solid is None else solid[pick])
        ws, ac = _texel_sums(*part, r, radius, backend, w)
        ev = ws.copy() if ev_w is None else _texel_sums(*part, r, 0, backend, ev_w)[0]
        if boost != 1.0:
            ev *= boost
        scale = np.divide(ev, ws, out=np.zeros_like(ws), where=ws > 0)
        ac *= scale[..., None]
        wsum, acc = add(wsum, ev), add(acc, ac)
        if is_bright[pick].any():  # the block's bright light as energy (radiance x solid angle) per texel
            i = start + np.flatnonzero(is_bright[pick])
            _, acc_e = _texel_sums(sub(d, i), np.ascontiguousarray(rad[i] - rad_base[i]), sub(solid, i), r, 0, backend)
            ev_total = ev[0] + ev[1]
            # Views that saw the same light are averaged by their evidence, as their means are (a
            # sum would count a sun once per view that measured it).
            energy = add(energy, (acc_e[0, :, :3] + acc_e[1, :, :3]) * ev_total[:, None])
        evidence = add(evidence, ev[0] + ev[1])
        if clip is not None and clip[pick].any():  # the block's clipped samples, weighed alike
            i = start + np.flatnonzero(clip[pick])
            ws_c, ac_c = _texel_sums(
                sub(d, i), sub(rad_base, i), sub(solid, i), r, radius, backend, None if w is None else sub(w, i - start)
            )
            wsum_c, acc_c = add(wsum_c, ws_c * scale), add(acc_c, ac_c * scale[..., None])
        if points is not None and is_point[pick].any():  # the block's bright points' excess, weighed alike
            i = start + np.flatnonzero(is_point[pick])
            _, ac_p = _texel_sums(
                sub(d, i),
                np.ascontiguousarray(rad[i] - rad_base[i]),
                sub(solid, i),
                r,
                0,
                backend,
                None if w is None else sub(w, i - start),
            )
            acc_p = add(acc_p, ac_p * scale[..., None])
    excess = None
    if energy is not None:
        # (A bright sample's footprint is in its view's evidence too: its base shares are there.)
        excess = np.divide(energy, evidence[:, None], out=np.zeros_like(energy), where=evidence[:, None] > 0)
    clipped_sums = None
    if wsum_c is not None:
        total, total_c = wsum[0] + wsum[1], wsum_c[0] + wsum_c[1]
        clipped_sums = (wsum_c, acc_c, total - total_c > 1e-6 * total)
    # The points' excess in the blend: the blend is linear in the radiance for given weights.
    point_excess = None if acc_p is None else _blend_sets(wsum.copy(), acc_p, _texel_sr_flat(r))[1][:, :3]
    return finish_texel_sums(
        wsum,
        acc,
        r,
        radius,
        backend,
        int(d.shape[0]),
        clipped_sums=clipped_sums,
        excess_energy=excess,
        point_excess=point_excess,
    )


def _compose_mean(d, rad, solid, weight, r, radius, backend, clipped=None, keep_bright_energy=False) -> ComposeResult:
    if clipped is None and not keep_bright_energy:  # (the one block of _compose_blocks, without its loop)
        ws = _workspace(r) if backend == "numba" else None
        if ws is None:
            wsum, acc = _texel_sums(d, rad, solid, r, radius, backend, weight)
            return finish_texel_sums(wsum, acc, r, radius, backend, int(d.shape[0]))
        try:  # the sums in the workspace (zero), left zero again by the blend
            _texel_sums(d, rad, solid, r, radius, backend, weight, out=(ws.wsum2, ws.acc2))
            # (without solid angles every sample is a point sample: set 0 stays empty)
            return _finish(
                ws.wsum2, ws.acc2, r, radius, backend, int(d.shape[0]), ws, True, first_set=solid is not None
            )
        except BaseException:  # (a bad sample left partial sums)
            _drop_workspace(r)
            raise
    return _compose_blocks(
        d,
        rad,
        solid,
        r,
        radius,
        backend,
        [(0, d.shape[0], weight, None, 1.0)],
        clipped=clipped,
        keep_bright_energy=keep_bright_energy,
    )


# The node's own view counts this many times its evidence beside its peers' (compose_views).
# Measured (bench_collab.py, 3 nodes, PSNR (log) against node 0 alone): 1 let a blurrier peer's sun
# into the ball maps of the sharper nodes (-0.8 dB); 16 kept a node with the blurrier view to its own
# (-1.1 dB); 4 kept both within 0.4 dB, the figurine's within 0.25 dB.
OWN_VIEW_EVIDENCE = 4.0


def compose_views(
    directions: np.ndarray,
    radiance: np.ndarray,
    view_sizes,
    *,
    face_size: int = 64,
    radius_texels: int = 0,
    backend: str = "numba",
    solid_angle_sr: np.ndarray | None = None,
    weight: np.ndarray | None = None,
    own_view: int | None = None,
    clipped: np.ndarray | None = None,
    keep_bright_energy: bool = False,
) -> ComposeResult:
    """ "mean"-mode composition of samples from several views, one block of samples each
    (``view_sizes``: the blocks' sizes in order; a node's own frame, each peer's lists; ``own_view``:
    the index of the node's own, whose evidence counts OWN_VIEW_EVIDENCE times, since a peer's
    sample also carries its gain's and its pose's error relative to ours and is older): within a
    view, each texel's mean weighs a sample by ``weight`` (N,) times its shares, as compose_cubemap
    does (what it stands for of its view: a list that took the bright pixels and a fifth of the
    others weighs the others 5x, so the view's mean stays unbiased); the
    views are then combined texel by texel in proportion to their evidence there, their samples'
    shares alone (a view's sparse list counts for the pixels it sent, not for those it stands for,
    beside a dense frame of the same texel). In both, every share is scaled by its sample's
    sharpness (``resolution_weights``), so where a sharper view covers a texel it decides it.
    One view without weights is compose_cubemap(..., weight=resolution_weights(...)).
    ``clipped``, ``keep_bright_energy``: as compose_cubemap's, each view's bright light above its
    own level, views that saw the same light averaged by their evidence (``_compose_blocks``)."""
    _check_params(face_size, radius_texels, backend, "mean")
    r = int(face_size)
    d = np.asarray(directions)
    d = np.ascontiguousarray(d if d.dtype in (np.float32, np.float64) else d.astype(np.float64))
    rad = np.ascontiguousarray(radiance, dtype=np.float32)
    solid = None if solid_angle_sr is None else np.ascontiguousarray(np.asarray(solid_angle_sr, np.float32).reshape(-1))
    _check_shapes(d, rad, solid)
    sizes = [int(k) for k in view_sizes]
    n = d.shape[0]
    if sum(sizes) != n or min(sizes, default=0) < 0 or (weight is not None and np.shape(weight) != (n,)):
        raise ComposeInputError(
            f"compose_views: view sizes adding up to {sum(sizes)} and weight {np.shape(weight)} "
            f"must cover the {n} samples"
        )
    w = np.ones(n, np.float32) if weight is None else np.asarray(weight, np.float32)
    if not np.all(np.isfinite(w) & (w > 0)):
        raise ComposeInputError("compose_views: weights must be finite and > 0")
    if n == 0:
        return ComposeResult(np.zeros((6, r, r, 3), np.float32), np.zeros((6, r, r), bool), 0)
    if backend == "numpy":  # the numpy reference checks what the kernel checks as it goes
        d, rad = _prepare(d, rad, r, radius_texels, backend, "mean", solid)
    sharp = resolution_weights(d, solid, r)
    sharp = np.ones(n, np.float32) if sharp is None else sharp
    clip = None if clipped is None else np.asarray(clipped, dtype=bool).reshape(-1)
    if clip is not None and clip.shape[0] != n:
        raise ComposeInputError(f"compose_views: clipped must be ({n},), got {clip.shape}")
    blocks = []
    starts = np.r_[0, np.cumsum(sizes)]
    for v in range(len(sizes)):
        pick = slice(starts[v], starts[v + 1])
        wv, sv = w[pick], sharp[pick]
        # The view's mean (per set), times its evidence: the same shares without the weights (the
        # same sums when it has none).
        blocks.append(
            (
                int(starts[v]),
                int(starts[v + 1]),
                None if np.all(sv == 1.0) and np.all(wv == 1.0) else wv * sv,
                None if np.all(wv == 1.0) else sv,
                OWN_VIEW_EVIDENCE if v == own_view else 1.0,
            )
        )
    return _compose_blocks(
        d, rad, solid, r, int(radius_texels), backend, blocks, clipped=clip, keep_bright_energy=keep_bright_energy
    )


def finish_texel_sums(
    wsum: np.ndarray,
    acc: np.ndarray,
    r: int,
    radius: int,
    backend: str,
    sample_count: int,
    *,
    clipped_sums=None,
    excess_energy: np.ndarray | None = None,
    point_excess: np.ndarray | None = None,
) -> ComposeResult:
    """The map from the texel sums of "mean" mode (wsum (2, n), acc (2, n, 5), as the texel-mean
    kernel leaves them; consumed): blend the two sample sets, IDW into empty texels, push-pull.

    ``clipped_sums`` (wsum_c, acc_c, has_unclipped (n,) bool): the clipped samples' share of the
    sums; a texel they reached takes their blended mean where it is brighter (luminance) than the
    texel's (an unclipped darker sample never pulls a lower bound down); those texels, and those no
    unclipped sample reached, are marked in ``clipped_mask``. ``excess_energy`` (n, 3): radiance x
    solid angle added to each texel on top of its mean (``_compose_blocks``' bright split);
    ``point_excess`` (n, 3): radiance added to the texels that got no excess energy."""
    return _finish(
        wsum,
        acc,
        r,
        radius,
        backend,
        sample_count,
        _workspace(r) if backend == "numba" else None,
        False,
        clipped_sums,
        excess_energy,
        point_excess,
    )


class _Workspace:
    """Per thread and face size, the map-sized scratch of "mean" mode's numba path, reused so that
    no call zeroes (or faults in) a map's worth of fresh float64 pages. Between calls wsum2, acc2
    and idw_sums are zero (each kernel resets what it wrote) and stamp below stamp_base; values,
    src and src_rc hold anything. Never returned to a caller."""

    def __init__(self, face_size: int, texel_sums: bool = True):
        n = 6 * face_size * face_size
        # (texel_sums False: the finishing scratch only, for sums and values the caller brings)
        self.wsum2 = np.zeros((2, n)) if texel_sums else None
        self.acc2 = np.zeros((2, n, 5)) if texel_sums else None
        self.values = np.empty((n, 3)) if texel_sums else None
        self.idw_sums = np.zeros((4, n))
        self.stamp = np.full(n, -1, np.int64)
        self.stamp_base = 0  # the IDW stamps stamp_base + source index: older stamps are below
        self.src = np.empty(n, np.int64)
        self.src_rc = np.empty((n, 2))


# Above this face size a workspace (about 150 bytes a texel: 15 MB at 128^2) is not kept.
WORKSPACE_MAX_FACE_SIZE = 128
_workspaces = threading.local()


def _workspace(face_size: int) -> _Workspace | None:
    """This thread's workspace for face_size (the last two sizes kept), None above the limit."""
    if face_size > WORKSPACE_MAX_FACE_SIZE:
        return None
    kept = getattr(_workspaces, "by_size", None)
    if kept is None:
        kept = _workspaces.by_size = {}
    ws = kept.pop(face_size, None)
    if ws is None:
        ws = _Workspace(face_size)
        while len(kept) >= 2:
            kept.pop(next(iter(kept)))
    kept[face_size] = ws  # most recent last
    return ws


def _drop_workspace(face_size: int) -> None:
    """Forget this thread's workspace for face_size (after an error left it in any state)."""
    getattr(_workspaces, "by_size", {}).pop(face_size, None)


def _finish(
    wsum,
    acc,
    r,
    radius,
    backend,
    sample_count,
    ws,
    reset,
    clipped_sums=None,
    excess_energy=None,
    point_excess=None,
    first_set=True,
) -> ComposeResult:
    """finish_texel_sums; with the numba backend, ``ws`` the workspace (or None: fresh scratch) and
    ``reset``: wsum, acc are the workspace's, to be left zero (else the caller's, consumed);
    ``first_set`` False: set 0 (samples of known solid angle) is known to be empty."""
    n_texels = 6 * r * r
    if backend != "numba":
        return _finish_numpy(wsum, acc, r, radius, sample_count, clipped_sums, excess_energy, point_excess)
    kernels = _kernels()
    extras = clipped_sums is not None or excess_energy is not None or point_excess is not None
    own = ws if ws is not None else _Workspace(r, texel_sums=False)  # (fresh: the same kernels)
    # The workspace's values are stale where not reached: fine unless the extras below read them.
    values = np.zeros((n_texels, 3)) if extras or ws is None else own.values
    mask = np.empty(n_texels, bool)
    n_src = kernels._blend_sparse_kernel(
        wsum, acc, _texel_sr_flat(r), values, mask, own.src, own.src_rc, reset, first_set
    )
    src, src_rc = own.src[:n_src], own.src_rc[:n_src]
    clipped_mask = None
    if extras:  # (acc[0] holds the blended means: values, centroid row, col)
        values, mask, clipped_mask = _apply_extras(values, mask, r, clipped_sums, excess_energy, point_excess)
        src = np.flatnonzero(mask)
        src_rc = np.ascontiguousarray(acc[0][src, 3:5])
    if radius > 0 and src.size:
        # IDW from each reached texel's weighted sample centroid, only into texels no sample reached.
        margin = max(radius, 1)
        stamp_base = own.stamp_base
        own.stamp_base += src.size  # (first: an interrupted call's stamps stay below the next base)
        kernels._idw_into_empty_kernel(
            src,
            src_rc,
            values,
            mask,
            _diamond_offsets(radius),
            _extended_grid(r, margin),
            r,
            margin,
            own.idw_sums,
            own.stamp,
            stamp_base,
        )
    if not src.size:  # nothing to fill from (every weight was zero): the push-pull would never end
        faces = np.zeros((6, r, r, 3), np.float32)
    else:
        out = np.empty((n_texels, 3), np.float32)
        kernels._push_pull_sparse_kernel(values, mask, r, *_fine_level_1d(r), *_pyramid_flat(r), _adjacency(1), out)
        faces = out.reshape(6, r, r, 3)
    return ComposeResult(faces, mask.reshape(6, r, r), int(sample_count), clipped_mask)


def _apply_extras(values, mask, r, clipped_sums, excess_energy, point_excess):
    """(values, mask, clipped_mask) after finish_texel_sums' clipped floor, excess energy and point
    excess (values (n, 3) zero where not reached, mask the reached texels; both updated in place)."""
    clipped_mask = None
    if clipped_sums is not None:
        wsum_c, acc_c, has_unclipped = clipped_sums
        w_c, mean_c = _blend_sets(wsum_c, acc_c, _texel_sr_flat(r))
        lit = w_c > 0
        brighter = lit & (mean_c[:, :3] @ _LUMINANCE > values @ _LUMINANCE)
        values[brighter] = mean_c[brighter, :3]
        # Marked: the texels whose value is the clipped samples' (a lower bound): those only they
        # reached, and those where they outshine the rest (a sun in one clipped pixel of a texel).
        clipped_mask = (lit & (brighter | ~has_unclipped)).reshape(6, r, r)
    measured = np.zeros(values.shape[0], bool)
    if excess_energy is not None:
        measured = np.any(excess_energy > 0, axis=1)
        got = np.flatnonzero(measured)
        values[got] += excess_energy[got] / _texel_sr_flat(r)[got, None]
        mask[got] = True
    if point_excess is not None:
        add = np.flatnonzero(~measured & np.any(point_excess > 0, axis=1))
        values[add] += point_excess[add]
    return values, mask, clipped_mask


def _finish_numpy(wsum, acc, r, radius, sample_count, clipped_sums, excess_energy, point_excess) -> ComposeResult:
    """finish_texel_sums with the numpy reference."""
    n_texels = 6 * r * r
    wsum, acc = _blend_sets(wsum, acc, _texel_sr_flat(r))
    reached = wsum > 0
    values = np.zeros((n_texels, 3))
    values[reached] = acc[reached, :3]
    mask = reached.copy()
    values, mask, clipped_mask = _apply_extras(values, mask, r, clipped_sums, excess_energy, point_excess)
    reached = mask.copy()
    src = np.flatnonzero(reached) if radius > 0 else np.zeros(0, np.intp)
    if radius > 0 and src.size:
        # IDW from each reached texel's weighted sample centroid, only into texels no sample reached.
        face_t = (src // (r * r)).astype(np.int64)
        val = np.ascontiguousarray(values[src], dtype=np.float32)
        margin = max(radius, 1)
        spread_val, got = _idw_values_numpy(
            *_idw_numpy(
                face_t,
                acc[src, 3],
                acc[src, 4],
                val,
                _diamond_offsets(radius),
                _extended_grid(r, margin),
                r,
                margin,
                n_texels,
            )
        )
        spread = got & ~reached
        values[spread] = spread_val[spread]
        mask |= spread
    if not mask.any():  # nothing to fill from (every weight was zero): the push-pull would never end
        faces = np.zeros((6, r, r, 3), np.float32)
    elif mask.all():  # nothing to fill (the push-pull keeps known texels as they are)
        faces = values.astype(np.float32).reshape(6, r, r, 3)
    else:
        faces = _push_pull(values, mask, r).astype(np.float32).reshape(6, r, r, 3)
    return ComposeResult(faces, mask.reshape(6, r, r), int(sample_count), clipped_mask)


# ---------------------------------------------------------------------------------------------
# public API


# How fast a sample's weight falls as its footprint outgrows its texel: blur is a bias, which
# averaging with sharper samples does not remove, so the sharpest measurement of a texel should all
# but decide it. Measured on the figurine (its pixels span 3-7 degrees, 1-2 texels at 32^2): a
# power of 1 (a sample counts by the share of its value from the texel) left the lone node's sun
# halo and let a blurrier peer widen it (PSNR (log) 32.4 alone, 31.8 with two peers); 3 kept the
# sharpest view's (33.4 alone, 33.3-33.9 with peers); 6 began to cost the sun's energy (SH9 1.8 %).
RESOLUTION_POWER = 3


def resolution_weights(
    directions: np.ndarray, solid_angle_sr: np.ndarray | None, face_size: int, weight: np.ndarray | None = None
) -> np.ndarray | None:
    """``weight`` (N,) (default 1) times min(1, texel / footprint) ** RESOLUTION_POWER of every
    sample (footprint: its solid angle; texel: its texel's at ``face_size``), in factors of 2: a
    sample whose footprint is wider than its texel (a curved mirror's pixel seeing several degrees)
    counts for less than a sharper one in the same texel, so where a sharper view covers a texel it
    decides it. None when every result is 1 (no solid angles, or none wider than its texel)."""
    if solid_angle_sr is None:
        return weight
    solid = np.asarray(solid_angle_sr, np.float32)
    texel_sr = _texel_sr_flat(face_size)
    factor = np.ones(solid.shape, np.float32)
    # Only a footprint over 2^(1/6) of its texel changes (factors of 2); NaN (unknown) never does.
    wide = np.flatnonzero(solid > 2.0 ** (1.0 / (2 * RESOLUTION_POWER)) * texel_sr.min())
    if wide.size:
        f, i, j = cubemap.directions_to_texels(np.asarray(directions, np.float64)[wide], face_size)
        ratio = np.minimum(texel_sr[(f * face_size + i) * face_size + j] / solid[wide], 1.0)
        factor[wide] = np.exp2(-np.round(-RESOLUTION_POWER * np.log2(ratio)))
    out = factor if weight is None else (np.asarray(weight, np.float32) * factor)
    return None if np.all(out == 1.0) else out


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
    if d.shape[0] and np.any((d[:, 0] == 0.0) & (d[:, 1] == 0.0) & (d[:, 2] == 0.0)):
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
    weight: np.ndarray | None = None,
    clipped: np.ndarray | None = None,
    keep_bright_energy: bool = False,
) -> ComposeResult:
    """Compose a cube map from samples (see the module docstring for the exact definitions).

    directions (N, 3) float, non-zero (need not be unit), target frame, pointing to the light;
    radiance (N, 3) float linear RGB. face_size 16..512; radius_texels 0..min(64, face_size).
    mode "mean" (default): each texel is the solid-angle weighted mean of its samples
    (``solid_angle_sr`` (N,), a value <= 0 or NaN = unknown = the texel's solid angle; ``weight``
    (N,) > 0, default 1: a sample counts weight x its share in the texels its footprint covers, as
    a list's sample that stands for others of its sender's view does), IDW within the radius only
    into texels no sample reached, push-pull fill of the rest; "thesis": GLEAM's IDW +
    nearest-neighbour fill (solid angles and weights ignored).
    ``clipped`` (N,) bool: samples whose radiance is a lower bound (saturated pixels); no texel
    they light is darker than their mean, and texels whose value is theirs are marked in
    ``ComposeResult.clipped_mask``. ``keep_bright_energy`` (mode "mean"): the brightest samples'
    energy is kept exactly (``_compose_blocks``), not only their share of a texel's mean.
    Returns ComposeResult(faces (6, R, R, 3) float32, idw_mask (6, R, R) bool, sample_count,
    clipped_mask).
    """
    clip = None if clipped is None else np.asarray(clipped, dtype=bool).reshape(-1)
    if clip is not None and clip.shape[0] != np.shape(directions)[0]:
        raise ComposeInputError(f"compose_cubemap: clipped must be ({np.shape(directions)[0]},), got {clip.shape}")
    if clip is not None and not clip.any():
        clip = None
    if mode == "thesis":
        res = _compose_thesis(directions, radiance, face_size, radius_texels, backend)
        return res if clip is None else _with_own_texel_clipped_mask(res, directions, radiance, clip)
    _check_params(face_size, radius_texels, backend, mode)
    solid = None if solid_angle_sr is None else np.asarray(solid_angle_sr, dtype=np.float32).reshape(-1)
    if weight is not None:
        weight = np.asarray(weight, dtype=np.float32).reshape(-1)
        if weight.shape[0] != np.shape(directions)[0]:
            raise ComposeInputError(f"compose_cubemap: weight must be ({np.shape(directions)[0]},), got {weight.shape}")
        if not np.all(np.isfinite(weight) & (weight > 0)):
            raise ComposeInputError("compose_cubemap: weights must be finite and > 0")
        if np.all(weight == 1.0):
            weight = None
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
    return _compose_mean(d, rad, solid, weight, r, int(radius_texels), backend, clip, keep_bright_energy)


def _with_own_texel_clipped_mask(res: ComposeResult, directions, radiance, clipped: np.ndarray) -> ComposeResult:
    """The thesis mode's result with its own texels of clipped samples at least their mean (by
    luminance; the fill copied the values before), marked where that is their value or only clipped
    samples are in them."""
    r = res.face_size
    f, i, j = cubemap.directions_to_texels(np.asarray(directions, dtype=np.float64), r)
    texel = (f * r + i) * r + j
    n = 6 * r * r
    count_c = np.bincount(texel[clipped], minlength=n)
    marked = (count_c > 0) & (np.bincount(texel[~clipped], minlength=n) == 0)
    rad = np.asarray(radiance, dtype=np.float64)[clipped]
    lit = np.flatnonzero(count_c)
    mean_c = np.stack([np.bincount(texel[clipped], rad[:, ch], n) for ch in range(3)], 1)[lit] / count_c[lit, None]
    faces = res.faces.reshape(-1, 3).copy()
    brighter = mean_c @ _LUMINANCE > faces[lit] @ _LUMINANCE
    faces[lit[brighter]] = mean_c[brighter]
    marked[lit[brighter]] = True
    return ComposeResult(faces.reshape(res.faces.shape), res.idw_mask, res.sample_count, marked.reshape(6, r, r))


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
        kernels = _kernels()
        face = np.empty(n, np.int64)
        row = np.empty(n, np.float64)
        col = np.empty(n, np.float64)
        kernels._face_coords_kernel(np.ascontiguousarray(d), r, face, row, col)
        wsum = np.zeros(n_texels)
        vsum = np.zeros((n_texels, 3))
        # Stamps only guard projected (off-face) texels, which radius 0 never produces.
        stamp = np.full(n_texels if radius > 0 else 1, -1, dtype=np.int32)
        kernels._idw_kernel(face, row, col, rad, offsets, ext, r, margin, wsum, vsum, stamp)
        out = np.empty((n_texels, 3), np.float32)
        kernels._fill_kernel(wsum, vsum, adjacency, out)
        reached = wsum != 0.0
        return ComposeResult(out.reshape(6, r, r, 3), reached.reshape(6, r, r), int(n))
    face, s, t = cubemap.directions_to_face_st(d)
    row, col = cubemap.st_to_texel_coords(s, t, r)
    values, reached = _idw_values_numpy(
        *_idw_numpy(face.astype(np.int64), row, col, rad, offsets, ext, r, margin, n_texels)
    )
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
    weight: np.ndarray | None = None,
    clipped: np.ndarray | None = None,
    keep_bright_energy: bool = False,
) -> ComposeResult:
    """The plain-numpy reference of compose_cubemap (same definitions, same result)."""
    return compose_cubemap(
        directions,
        radiance,
        face_size=face_size,
        radius_texels=radius_texels,
        backend="numpy",
        mode=mode,
        solid_angle_sr=solid_angle_sr,
        weight=weight,
        clipped=clipped,
        keep_bright_energy=keep_bright_energy,
    )


def warm_up() -> None:
    """Load (or compile, first time) the numba kernels so the first real update is not slow."""
    rng = np.random.default_rng(0)
    d = rng.normal(size=(8, 3))
    for mode in MODES:
        compose_cubemap(d, np.ones((8, 3), np.float32), face_size=MIN_FACE_SIZE, radius_texels=1, mode=mode)
