"""numba kernels of the cube-map composition (``gleam_node.mapping.compose``): private, typed, cached.

Kept apart from compose.py so that a process composing with the numpy backend (a one-shot
``gleam-node run --once``) never imports numba (~0.3 s before its first cached kernel runs).
Every kernel does the operations of its numpy counterpart in compose.py, in the same order.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from gleam_node.sampling.llvm_ops import prefer_wide_vectors, select, sqrt
from gleam_node.mapping.texel_rules import EXACT_HIT_TEXELS, MAX_FOOTPRINT_TEXELS, MIN_FOOTPRINT_TEXELS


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
        nb.int64[::1],
        nb.float64[::1],
        nb.float64[::1],
        nb.float32[:, ::1],
        _RO_I64_2D,
        _RO_I32_3D,
        nb.int64,
        nb.int64,
        nb.float64[::1],
        nb.float64[:, ::1],
        nb.int32[::1],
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
def _add_to_texel(wsum, acc, key, centroids, s_w, s0, s1, s2, s3, s4):
    # wsum (2 n,) and acc (2 n 5,) flat over the two sample sets: key = k n + texel. Unsigned
    # indices (no negative-index wraparound) and a constant row length. The weighted row and
    # column (s3, s4) only with centroids (only the IDW spread reads them).
    k = np.uint64(key)
    a = np.uint64(5) * k
    wsum[k] += s_w
    acc[a] += s0
    acc[a + np.uint64(1)] += s1
    acc[a + np.uint64(2)] += s2
    if centroids:
        acc[a + np.uint64(3)] += s3
        acc[a + np.uint64(4)] += s4


@nb.njit(cache=True, nogil=True, inline="always")
def _overlap(centre, half, i):
    # Length of [centre - half, centre + half] inside texel i's interval [i - 0.5, i + 0.5].
    return min(centre + half, i + 0.5) - max(centre - half, i - 0.5)


@nb.njit(cache=True, nogil=True)
def _splat_footprint(wsum, acc, centroids, f, row, col, w, area_texels, face_size, r0, r1, r2):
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
            _add_to_texel(
                wsum,
                acc,
                (f * face_size + ii) * face_size + jj,
                centroids,
                ww,
                ww * r0,
                ww * r1,
                ww * r2,
                ww * row,
                ww * col,
            )


@nb.njit(cache=True, nogil=True, inline="always")
def _split_1d(centre, half, i, last):
    # A footprint at most a texel wide, [centre - half, centre + half] with centre in texel i:
    # (overlap with i, overlap with its one neighbour or 0, the neighbour clamped to 0..last).
    # Branch-free (selects), so the block pass vectorises.
    lo = centre - half
    hi = centre + half
    below = (i - 0.5) - lo
    above = hi - (i + 0.5)
    nbr = select(below > 0.0, i - 1.0, i + 1.0)
    return min(hi, i + 0.5) - max(lo, i - 0.5), max(max(below, above), 0.0), min(max(nbr, 0.0), last)


# Texel binning of "mean" mode works in blocks of BIN_BLOCK samples (bin_block): branch-free passes
# over the block (validity, face, texel, footprint split: LLVM vectorises them) into scratch rows,
# a pass that adds each sample's own share straight to its texel (_own_pass; measured faster than
# summing runs of samples that share a texel first) and lists the samples with neighbour shares,
# then the scatter of those and of the wide footprints. _texel_mean_kernel and kernels that make
# their samples themselves (the fused photo -> map pass) feed the same blocks of the same samples,
# so they get the same sums, bit for bit.
# The scratch is one flat float64 array of _S_ROWS rows (integers held exactly as floats): the
# vectoriser then sees one output array at constant offsets, no aliasing checks between rows.
# 256 samples (25 KB of scratch, in the L1 data cache): measured faster than 128 or 512.
BIN_BLOCK = 256
# Row stride: not a multiple of 4 KiB, so the rows do not all fall into the same L1 cache sets.
_S_STRIDE = BIN_BLOCK + 8
_S_KEY, _S_ROW, _S_COL, _S_TSR, _S_OWN, _S_W1, _S_W2, _S_W3, _S_DJ, _S_DI, _S_WIDE, _S_CROSS, _S_MUL = range(13)
_S_ROWS = 13


@nb.njit(cache=True, nogil=True, inline="always")
def bin_scratch(texel_sr, centroids):
    """Scratch of the block binning: rows, the spill list, 1 / texel solid angle, and whether to sum
    the weighted row and column (centroids: only the IDW spread reads them)."""
    return np.empty(_S_ROWS * _S_STRIDE), np.empty(BIN_BLOCK, np.int64), 1.0 / texel_sr, centroids


@nb.njit(cache=True, nogil=True, inline="always")
def _first_bad(d, radiance, start, count):
    for p in range(start, start + count):
        if not (
            np.isfinite(d[p, 0])
            and np.isfinite(d[p, 1])
            and np.isfinite(d[p, 2])
            and np.isfinite(radiance[p, 0])
            and np.isfinite(radiance[p, 1])
            and np.isfinite(radiance[p, 2])
        ):
            return p
        if max(max(abs(d[p, 0]), abs(d[p, 1])), abs(d[p, 2])) == 0.0:
            return p
    return -1


@nb.njit(cache=True, nogil=True, error_model="numpy", boundscheck=False, fastmath={"nsz", "contract"})
def _own_pass(sc, rf, count, sp_q, wsum, acc, centroids):
    # Each sample's own share straight into its texel's sums (_add_to_texel; key = k n + texel);
    # the samples with neighbour shares (CROSS) listed in sp_q (a branch-free append). Returns
    # (listed samples, NaN if a radiance is not finite: then the sums are partial). Its own
    # function with unsigned counters, so that its loop stays in registers (inside bin_block it
    # did not).
    B = _S_STRIDE
    n_sp = np.uint64(0)
    bad_r = 0.0
    for q in range(count):
        w = sc[_S_OWN * B + q]
        r0, r1, r2 = rf[3 * q], rf[3 * q + 1], rf[3 * q + 2]
        bad_r += (r0 + r1 + r2) * 0.0  # NaN from a NaN or inf (finite float32 sums cannot overflow)
        _add_to_texel(
            wsum,
            acc,
            sc[_S_KEY * B + q],
            centroids,
            w,
            w * r0,
            w * r1,
            w * r2,
            w * sc[_S_ROW * B + q],
            w * sc[_S_COL * B + q],
        )
        sp_q[n_sp] = q
        n_sp += np.uint64(sc[_S_CROSS * B + q] != 0.0)
    return np.int64(n_sp), bad_r


@nb.njit(cache=True, nogil=True, inline="always")
def _face_texel(x, y, z, size, half, last):
    """(texel key as a float, row, column, flagged) of a direction (float64 components): the rules of
    _face_select as selects (branch-free, so the passes over blocks vectorise); texel indices as
    exact floats (no integer conversions or 64-bit multiplies in the loop). flagged: a NaN or inf
    somewhere, or a zero direction (or an overflowing sum of finite values: _first_bad checks each);
    its texel is any (the sample is not added)."""
    total = x + y + z
    ax, ay, az = abs(x), abs(y), abs(z)
    major = max(max(ax, ay), az)
    flagged = (total - total != 0.0) | (major == 0.0)
    inv = 1.0 / major
    x, y, z = x * inv, y * inv, z * inv
    is_x = (ax >= ay) & (ax >= az)
    is_y = (ay >= az) & (not is_x)
    f = select(is_x, select(x >= 0, 0.0, 1.0), select(is_y, select(y >= 0, 2.0, 3.0), select(z >= 0, 4.0, 5.0)))
    s = select(is_x, select(x >= 0, -z, z), select(is_y, x, select(z >= 0, x, -x)))
    t = select(is_y, select(y >= 0, z, -z), -y)
    col = (min(max(s, -1.0), 1.0) + 1.0) * half - 0.5
    row = (min(max(t, -1.0), 1.0) + 1.0) * half - 0.5
    row = select(row == row, row, 0.0)
    col = select(col == col, col, 0.0)
    # row + 0.5 >= 0, so truncation is the floor
    ri = min(np.floor(row + 0.5), last)
    ci = min(np.floor(col + 0.5), last)
    return (f * size + ri) * size + ci, row, col, flagged


@nb.njit(cache=True, nogil=True, inline="always")
def _face_pass(df, count, face_size, sc):
    # _face_texel of a block's directions (df flat (count, 3)) into the scratch rows KEY, ROW, COL;
    # returns how many are flagged.
    prefer_wide_vectors()
    size = np.float64(face_size)
    half = 0.5 * size
    last = size - 1.0
    B = _S_STRIDE
    flagged = 0
    for q in range(count):
        key, row, col, bad = _face_texel(
            np.float64(df[3 * q]), np.float64(df[3 * q + 1]), np.float64(df[3 * q + 2]), size, half, last
        )
        flagged += bad
        sc[_S_KEY * B + q] = key
        sc[_S_ROW * B + q] = row
        sc[_S_COL * B + q] = col
    return flagged


@nb.njit(cache=True, nogil=True, inline="always")
def _texel_weights(sc, sf, has_solid, count, face_size, texel_sr, inv_sr):
    """The block's texel solid angles (a gather pass) and footprints (scratch rows KEY, ROW, COL ->
    KEY with the set, OWN, W1-W3, DJ, DI, WIDE; solid angles sf). Returns the number of footprints
    wider than a texel."""
    prefer_wide_vectors()
    B = _S_STRIDE
    n_texels = np.float64(texel_sr.shape[0])
    size = np.float64(face_size)
    last = size - 1.0
    for q in range(count):  # apart: the vectoriser would not take the loop with these gathers
        texel = np.uint64(sc[_S_KEY * B + q])
        sc[_S_TSR * B + q] = texel_sr[texel]
        sc[_S_WIDE * B + q] = inv_sr[texel]  # the WIDE row holds 1 / w until the footprint pass
    n_wide = 0
    for q in range(count):  # footprints
        row = sc[_S_ROW * B + q]
        col = sc[_S_COL * B + q]
        texel = sc[_S_KEY * B + q]
        w = sc[_S_TSR * B + q]
        ri = min(np.floor(row + 0.5), last)
        ci = min(np.floor(col + 0.5), last)
        sp = np.float64(sf[q]) if has_solid else 0.0
        # A sample of known solid angle covers a square footprint of that area around it (compose's
        # module docstring, "Footprints"), side sqrt(sp / w) texels; one at most a texel wide
        # overlaps its own texel and at most one neighbour row and column (the overlaps of
        # _splat_footprint); a wider one (the rim of a ball) takes the general splat (it adds
        # nothing here). Unknown solid angle: a point sample of its texel's solid angle, set k = 1.
        known = (sp > 0.0) & (sp < np.inf)
        narrow = known & (sp <= w)
        area = sp * sc[_S_WIDE * B + q]
        side = max(sqrt(area), MIN_FOOTPRINT_TEXELS)
        # sp / side^2 = w unless the side is clamped
        scale = select(area >= MIN_FOOTPRINT_TEXELS * MIN_FOOTPRINT_TEXELS, w, sp * (1.0 / MIN_FOOTPRINT_TEXELS**2))
        oy, oy_n, i_n = _split_1d(row, 0.5 * side, ri, last)
        ox, ox_n, j_n = _split_1d(col, 0.5 * side, ci, last)
        inside = (ox_n == 0.0) & (oy_n == 0.0)
        own = select(narrow, select(inside, sp, scale * (ox * oy)), select(known, 0.0, w))
        sc[_S_KEY * B + q] = select(known, texel, texel + n_texels)
        sc[_S_OWN * B + q] = own
        sc[_S_W1 * B + q] = select(narrow, scale * (ox_n * oy), 0.0)
        sc[_S_W2 * B + q] = select(narrow, scale * (ox * oy_n), 0.0)
        sc[_S_W3 * B + q] = select(narrow, scale * (ox_n * oy_n), 0.0)
        sc[_S_DJ * B + q] = j_n - ci
        sc[_S_DI * B + q] = (i_n - ri) * size
        sc[_S_CROSS * B + q] = select(narrow & (not inside), 1.0, 0.0)
        wide = known & (sp > w)
        n_wide += wide
        sc[_S_WIDE * B + q] = select(wide, sp, 0.0)
    return n_wide


@nb.njit(cache=True, nogil=True, inline="always")
def _weigh_shares(sc, wf, count):
    # Every share of each sample times its weight wf (count,): the own and neighbour shares here,
    # the wide footprints' splat through the MUL row.
    B = _S_STRIDE
    for q in range(count):
        m = np.float64(wf[q])
        sc[_S_OWN * B + q] *= m
        sc[_S_W1 * B + q] *= m
        sc[_S_W2 * B + q] *= m
        sc[_S_W3 * B + q] *= m
        sc[_S_MUL * B + q] = m


@nb.njit(cache=True, nogil=True, inline="always")
def _scatter_shares(sc, rf, count, n_sp, sp_q, n_wide, face_size, wsum, acc, centroids, has_weight):
    """Add the block's neighbour shares (listed by _own_pass) and its footprints wider than a texel
    to the sums (with has_weight, each wide one times its MUL row)."""
    B = _S_STRIDE
    u3 = np.uint64(3)
    # Neighbour shares: the column's and the row's always (a 0 where there is none changes no sum,
    # and costs less than the branch), the diagonal's where there is one.
    for e in range(n_sp):
        q = np.uint64(sp_q[e])
        key = sc[_S_KEY * B + q]
        dj = sc[_S_DJ * B + q]
        di = sc[_S_DI * B + q]
        r0, r1, r2 = rf[u3 * q], rf[u3 * q + np.uint64(1)], rf[u3 * q + np.uint64(2)]
        row, col = sc[_S_ROW * B + q], sc[_S_COL * B + q]
        w1 = sc[_S_W1 * B + q]
        _add_to_texel(wsum, acc, key + dj, centroids, w1, w1 * r0, w1 * r1, w1 * r2, w1 * row, w1 * col)
        w2 = sc[_S_W2 * B + q]
        _add_to_texel(wsum, acc, key + di, centroids, w2, w2 * r0, w2 * r1, w2 * r2, w2 * row, w2 * col)
        w3 = sc[_S_W3 * B + q]
        if w3 > 0.0:
            _add_to_texel(wsum, acc, key + dj + di, centroids, w3, w3 * r0, w3 * r1, w3 * r2, w3 * row, w3 * col)
    for q in range(count if n_wide else 0):  # footprints wider than a texel (the rim of a ball)
        sp = sc[_S_WIDE * B + q]
        if sp > 0.0:
            key = int(sc[_S_KEY * B + q])
            w = sp * sc[_S_MUL * B + q] if has_weight else sp
            _splat_footprint(
                wsum,
                acc,
                centroids,
                key // (face_size * face_size),
                sc[_S_ROW * B + q],
                sc[_S_COL * B + q],
                w,
                sp / sc[_S_TSR * B + q],
                face_size,
                rf[3 * q],
                rf[3 * q + 1],
                rf[3 * q + 2],
            )


@nb.njit(cache=True, nogil=True, inline="always")
def bin_block(d, radiance, solid, has_solid, start, count, face_size, texel_sr, wsum, acc, scratch, weight, has_weight):
    """Add samples start .. start + count (<= BIN_BLOCK) of (d, radiance, solid) to the texel sums,
    wsum (2 n,) and acc (2 n 5,) flat (_texel_mean_kernel says what they hold), with has_weight each
    sample's shares times weight[sample]. Returns the index of the first non-finite or zero sample
    (then the sums are partial), or -1."""
    sc, sp_q, inv_sr, centroids = scratch
    # Flat views from the block's start: constant strides and offsets >= 0 let LLVM vectorise the loads.
    df = d.reshape(d.size)[3 * start : 3 * (start + count)]
    rf = radiance.reshape(radiance.size)[3 * start : 3 * (start + count)]
    sf = solid[start : start + count]
    flagged = _face_pass(df, count, face_size, sc)
    if flagged:
        bad = _first_bad(d, radiance, start, count)
        if bad >= 0:
            return bad
    n_wide = _texel_weights(sc, sf, has_solid, count, face_size, texel_sr, inv_sr)
    if has_weight:
        _weigh_shares(sc, weight[start : start + count], count)
    n_sp, bad_r = _own_pass(sc, rf, count, sp_q, wsum, acc, centroids)
    if bad_r != 0.0:
        bad = _first_bad(d, radiance, start, count)
        if bad >= 0:
            return bad
    _scatter_shares(sc, rf, count, n_sp, sp_q, n_wide, face_size, wsum, acc, centroids, has_weight)
    return -1


# Inputs typed read-only (writable arrays convert), float32 or float64 directions.
_MEAN_SIG = [
    nb.int64(
        nb.types.Array(dt, 2, "C", readonly=True),
        nb.types.Array(nb.float32, 2, "C", readonly=True),
        nb.types.Array(nb.float32, 1, "C", readonly=True),
        nb.boolean,
        nb.int64,
        nb.types.Array(nb.float64, 1, "C", readonly=True),
        nb.float64[:, ::1],
        nb.float64[:, :, ::1],
        nb.boolean,
        nb.types.Array(nb.float32, 1, "C", readonly=True),
        nb.boolean,
    )
    for dt in (nb.float32, nb.float64)
]


@nb.njit(_MEAN_SIG, cache=True, nogil=True, error_model="numpy", boundscheck=False, fastmath={"nsz", "contract"})
def _texel_mean_kernel(d, radiance, solid, has_solid, face_size, texel_sr, wsum, acc, centroids, weight, has_weight):
    # Face coordinates (the operations of _face_coords_kernel), then add each sample's weight w to
    # set k: k = 0 with w its solid angle, spread over its footprint's texels (_splat_footprint),
    # k = 1 (solid angle unknown: a point sample) with w its texel's solid angle, to its own texel:
    # wsum[k] += w, acc[k, :, 0:3] += w L, and with centroids acc[k, :, 3] += w row, acc[k, :, 4]
    # += w col (else those stay as they are); with has_weight, w times weight[sample]. Returns the
    # index of the first non-finite or zero sample, or -1.
    wf = wsum.reshape(wsum.size)
    af = acc.reshape(acc.size)
    scratch = bin_scratch(texel_sr, centroids)
    n = d.shape[0]
    for start in range(0, n, BIN_BLOCK):
        bad = bin_block(
            d,
            radiance,
            solid,
            has_solid,
            start,
            min(BIN_BLOCK, n - start),
            face_size,
            texel_sr,
            wf,
            af,
            scratch,
            weight,
            has_weight,
        )
        if bad >= 0:
            return bad
    return -1


# The finishing kernels of "mean" mode (compose.finish_texel_sums): the blend, the IDW into empty
# texels and the push-pull touch whole-map float64 arrays only where the map has something (the
# reached texels, the texels the IDW reaches, the empty ones the pull fills); a map's worth of
# float64 passes and fresh pages cost more than the arithmetic (issue 25 item 3).

_RO_I64_1D = nb.types.Array(nb.int64, 1, "C", readonly=True)
_RO_F64_1D = nb.types.Array(nb.float64, 1, "C", readonly=True)
_RO_F64_2D = nb.types.Array(nb.float64, 2, "C", readonly=True)


@nb.njit(
    nb.int64(
        nb.float64[:, ::1],
        nb.float64[:, :, ::1],
        _RO_F64_1D,
        nb.float64[:, ::1],
        nb.boolean[::1],
        nb.int64[::1],
        nb.float64[:, ::1],
        nb.boolean,
        nb.boolean,
    ),
    cache=True,
    nogil=True,
)
def _blend_sparse_kernel(wsum2, acc2, texel_sr, values, mask, src, src_rc, reset, first_set):
    # The operations of compose._blend_sets, texel by texel (same order, same result). Writes mask
    # (n,) for every texel, values (n, 3) only where reached (the caller's values hold zeros or
    # nothing elsewhere), and lists the reached texels in src (ascending) with their blended
    # centroid (row, col) in src_rc; returns how many. reset: the sums go back to zero as they
    # are read (a reused workspace); else the blended means (values, row, col) go to acc2[0].
    # first_set False: the caller knows set 0 holds nothing (no sample of known solid angle), so
    # its sums are neither read nor reset (half the map-sized reads, no scattered writes to it).
    m = np.empty(5)
    n_src = 0
    for t in range(wsum2.shape[1]):
        has_k = first_set and wsum2[0, t] > 0
        has_p = wsum2[1, t] > 0
        if not (has_k or has_p):
            mask[t] = False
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
        for j in range(3):
            values[t, j] = m[j]
        mask[t] = tot > 0
        if tot > 0:
            src[n_src] = t
            src_rc[n_src, 0] = m[3]
            src_rc[n_src, 1] = m[4]
            n_src += 1
        if reset:
            wsum2[1, t] = 0.0
            for j in range(5):
                acc2[1, t, j] = 0.0
            if first_set:
                wsum2[0, t] = 0.0
                for j in range(5):
                    acc2[0, t, j] = 0.0
        else:
            for j in range(5):
                acc2[0, t, j] = m[j]
    return n_src


@nb.njit(cache=True, nogil=True, inline="always", error_model="numpy", boundscheck=False)
def _idw_add(sums, texel, d, v0, v1, v2):
    # _idw_kernel's update of one texel at distance d; sums (4, n): weight, the 3 weighted sums.
    # Returns whether it was an exact hit.
    w_old = sums[0, texel]
    if d < EXACT_HIT_TEXELS:
        if w_old >= 0.0:
            sums[0, texel] = 0.0
            sums[1, texel] = 0.0
            sums[2, texel] = 0.0
            sums[3, texel] = 0.0
        sums[0, texel] -= 1.0
        sums[1, texel] += v0
        sums[2, texel] += v1
        sums[3, texel] += v2
        return True
    if w_old >= 0.0:
        w = 1.0 / d
        sums[0, texel] = w_old + w
        sums[1, texel] += w * v0
        sums[2, texel] += w * v1
        sums[3, texel] += w * v2
    return False


@nb.njit(
    nb.int64(
        _RO_I64_1D,
        _RO_F64_2D,
        nb.float64[:, ::1],
        nb.boolean[::1],
        _RO_I64_2D,
        _RO_I32_3D,
        nb.int64,
        nb.int64,
        nb.float64[:, ::1],
        nb.int64[::1],
        nb.int64,
    ),
    cache=True,
    nogil=True,
    boundscheck=False,
    error_model="numpy",
)
def _idw_into_empty_kernel(src, src_rc, values, mask, offsets, ext, face_size, margin, sums, stamp, stamp_base):
    # _idw_kernel from the reached texels src (ascending; centroids src_rc (row, col), values
    # float32 of values[src]), then _spread_into_empty_kernel: each texel not in mask that it
    # reached takes its IDW value (the d = 0 rule) and joins mask. sums (4, n) (weight, the 3
    # weighted sums) must be zero and is left so: only the touched texels' bounding box per face is read and zeroed.
    # stamp (n,) holds values below stamp_base (this call stamps stamp_base + source index).
    # Returns how many texels it filled.
    k = offsets.shape[0]
    last = face_size - 1
    rr = face_size * face_size
    radius = abs(offsets[k - 1, 0]) + abs(offsets[k - 1, 1])  # ring order: the last is the farthest
    dist_col = np.empty(2 * radius + 1)
    # Per face, the bounding box of the texels the diamonds touched (rows, columns): the final pass
    # walks only those (the rest of a face holds zero sums). Empty faces: lo > hi.
    row_lo = np.full(6, face_size, np.int64)
    row_hi = np.full(6, -1, np.int64)
    col_lo = np.full(6, face_size, np.int64)
    col_hi = np.full(6, -1, np.int64)
    w_sum, s0_sum, s1_sum, s2_sum = sums[0], sums[1], sums[2], sums[3]
    any_exact = False  # no texel holds exact hits (w < 0) yet: the rows below need no check
    # A diamond wholly on its face (most of them) in one loop over its K texels, not 2 radius + 1
    # short row loops: flat texel offsets, and the offsets as floats, so that its K weights take
    # one vectorised pass (ri + di as a float is exact, so d is bit for bit the rows' d).
    flat = np.empty(k, np.int64)
    di_f = np.empty(k)
    dj_f = np.empty(k)
    for q in range(k):
        flat[q] = offsets[q, 0] * face_size + offsets[q, 1]
        di_f[q] = offsets[q, 0]
        dj_f[q] = offsets[q, 1]
    w_q = np.empty(k)
    for p in range(src.shape[0]):
        t = src[p]
        f = t // rr
        r = src_rc[p, 0]
        c = src_rc[p, 1]
        # The value as float32 (as the sources' values always were), held exactly as a float64.
        v0 = np.float64(np.float32(values[t, 0]))
        v1 = np.float64(np.float32(values[t, 1]))
        v2 = np.float64(np.float32(values[t, 2]))
        ri = min(max(int(np.floor(r + 0.5)), 0), last)
        ci = min(max(int(np.floor(c + 0.5)), 0), last)
        base = (f * face_size + ri) * face_size + ci
        row_lo[f] = min(row_lo[f], max(ri - radius, 0))
        row_hi[f] = max(row_hi[f], min(ri + radius, last))
        col_lo[f] = min(col_lo[f], max(ci - radius, 0))
        col_hi[f] = max(col_hi[f], min(ci + radius, last))
        # The diamond's texels on the face, row by row (contiguous texels; one contribution each,
        # so their order changes no sum), d = |row - vr| + |col - vc| from per-row and per-column
        # terms. An exact hit (d < EXACT_HIT_TEXELS) on the face can only be at (ri, ci), the one
        # texel centre within half a texel; where none can be and no texel holds exact hits yet,
        # the rows take no per-texel checks.
        on_face = ri >= radius and ri + radius <= last and ci >= radius and ci + radius <= last
        if on_face and not any_exact and abs(r - ri) + abs(c - ci) >= EXACT_HIT_TEXELS:
            rf, cf = np.float64(ri), np.float64(ci)
            for q in range(k):
                w_q[q] = 1.0 / (abs(r - (rf + di_f[q])) + abs(c - (cf + dj_f[q])))
            for q in range(k):
                at = np.uint64(base + flat[q])
                w = w_q[q]
                w_sum[at] += w
                s0_sum[at] += w * v0
                s1_sum[at] += w * v1
                s2_sum[at] += w * v2
            continue
        for e in range(2 * radius + 1):
            dist_col[e] = abs(c - (ci + e - radius))
        checked = any_exact or abs(r - ri) + dist_col[radius] < EXACT_HIT_TEXELS
        for di in range(max(-radius, -ri), min(radius, last - ri) + 1):
            dist_row = abs(r - (ri + di))
            span = radius - abs(di)
            lo = max(-span, -ci)
            row0 = base + di * face_size
            n_row = min(span, last - ci) - lo + 1
            if checked:
                for e in range(n_row):
                    hit = _idw_add(sums, row0 + lo + e, dist_row + dist_col[radius + lo + e], v0, v1, v2)
                    any_exact |= hit
                continue
            for e in range(n_row):
                w = 1.0 / (dist_row + dist_col[radius + lo + e])
                w_sum[row0 + lo + e] += w
                s0_sum[row0 + lo + e] += w * v0
                s1_sum[row0 + lo + e] += w * v1
                s2_sum[row0 + lo + e] += w * v2
        if on_face:
            continue
        for q in range(k):  # the texels off the face: projected onto its neighbours, in ring order
            vr = ri + offsets[q, 0]
            vc = ci + offsets[q, 1]
            if 0 <= vr <= last and 0 <= vc <= last:
                continue
            # Only projected texels can coincide; the nearer (earlier in ring order) counts.
            texel = ext[f, vr + margin, vc + margin]
            if stamp[texel] == stamp_base + p:
                continue
            stamp[texel] = stamp_base + p
            g = texel // rr
            gr = (texel - g * rr) // face_size
            gc = texel - g * rr - gr * face_size
            row_lo[g] = min(row_lo[g], gr)
            row_hi[g] = max(row_hi[g], gr)
            col_lo[g] = min(col_lo[g], gc)
            col_hi[g] = max(col_hi[g], gc)
            any_exact |= _idw_add(sums, texel, abs(r - vr) + abs(c - vc), v0, v1, v2)
    filled = 0
    for f in range(6):
        for i in range(row_lo[f], row_hi[f] + 1):
            t0 = (f * face_size + i) * face_size
            for t in range(t0 + col_lo[f], t0 + col_hi[f] + 1):
                w = w_sum[t]
                if w == 0.0:  # (untouched: its sums are zero)
                    continue
                if not mask[t]:
                    inv = 1.0 / abs(w)
                    values[t, 0] = s0_sum[t] * inv
                    values[t, 1] = s1_sum[t] * inv
                    values[t, 2] = s2_sum[t] * inv
                    mask[t] = True
                    filled += 1
                w_sum[t] = s0_sum[t] = s1_sum[t] = s2_sum[t] = 0.0
    return filled


@nb.njit(cache=True, nogil=True, inline="always")
def _pull_texel(vals, j0, j1, j2, j3, w0, w1, w2, w3, c):
    return (((0.0 + w0 * vals[j0, c]) + w1 * vals[j1, c]) + w2 * vals[j2, c]) + w3 * vals[j3, c]


@nb.njit(
    nb.types.void(
        nb.float64[:, ::1],
        nb.boolean[::1],
        nb.int64,
        _RO_I64_1D,
        _RO_I64_1D,
        _RO_F64_1D,
        _RO_I32_3D,
        _RO_I64_1D,
        _RO_I64_1D,
        _RO_I64_2D,
        _RO_F64_2D,
        _RO_I32_2D,
        nb.float32[:, ::1],
    ),
    cache=True,
    nogil=True,
    boundscheck=False,
    error_model="numpy",
)
def _push_pull_sparse_kernel(
    values, known, face_size, down_1d, up_i0, up_fu, up_ext, off, down, up_idx, up_w, adj1, out
):
    # The operations of compose._push_pull (as the flat-pyramid kernel did them): push the known
    # means down the pyramid, pull back up bilinearly, known texels kept; out (n, 3) float32.
    # The finest level is read in place (values at known texels only) and its tables come per
    # row and column (down_1d, up_i0, up_fu: compose._fine_level_1d; up_ext: the first coarse
    # level's extended grid), computed as compose._pyramid computes them; the coarser levels use
    # compose._pyramid_flat (level l >= 1 at [off[l], off[l + 1]) - off[1] of vals and of the
    # tables' rows, which are the fine level's). The push stops at the first
    # level without an empty texel: the pull never reads below it.
    levels = off.shape[0] - 2
    c1 = off[1]
    vals = np.empty((off[levels + 1] - c1, 3))  # levels 1.. at their offsets minus c1
    vals[off[2] - c1 :] = 0.0  # (levels 2.. are sums; level 1 below is set or zeroed)
    ok = np.zeros(off[levels + 1] - c1, dtype=np.bool_)
    rf = face_size
    rc = (rf + 1) // 2
    if rf == 2 * rc:  # each coarse texel the mean of its 2 x 2 fine ones: summed in registers
        cnt = np.empty(off[2] - c1)  # (every coarse texel set below)
        for f in range(6):
            for ic in range(rc):
                t_up = (f * rf + 2 * ic) * rf
                t_down = t_up + rf
                for jc in range(rc):
                    s0 = s1 = s2 = 0.0
                    n_known = 0
                    for t in (t_up + 2 * jc, t_up + 2 * jc + 1, t_down + 2 * jc, t_down + 2 * jc + 1):
                        if known[t]:  # (the fine texels in ascending order, as the scatter adds them)
                            v0, v1, v2 = values[t, 0], values[t, 1], values[t, 2]
                            s0 += v0
                            s1 += v1
                            s2 += v2
                            n_known += 1
                            out[t, 0] = v0  # (a known texel's output is its value: written while read)
                            out[t, 1] = v1
                            out[t, 2] = v2
                    j = (f * rc + ic) * rc + jc
                    vals[j, 0] = s0
                    vals[j, 1] = s1
                    vals[j, 2] = s2
                    cnt[j] = n_known
    else:
        cnt = np.zeros(off[2] - c1)
        vals[: off[2] - c1] = 0.0
        for f in range(6):
            for i in range(rf):
                row_c = (f * rc + down_1d[i]) * rc
                t0 = (f * rf + i) * rf
                for j in range(rf):
                    if known[t0 + j]:
                        jc = row_c + down_1d[j]
                        cnt[jc] += 1.0
                        for ch in range(3):
                            vals[jc, ch] += values[t0 + j, ch]
                            out[t0 + j, ch] = values[t0 + j, ch]
    top = 1  # the coarsest level pushed
    all_ok = True
    for jc in range(cnt.shape[0]):
        if cnt[jc] > 0:
            for ch in range(3):
                vals[jc, ch] = vals[jc, ch] / cnt[jc]
            ok[jc] = True
        else:
            all_ok = False
    while not all_ok and top < levels:
        lo, hi = off[top] - c1, off[top + 1] - c1
        c0 = hi
        cnt = np.zeros(off[top + 2] - off[top + 1])
        for i in range(lo, hi):
            if ok[i]:
                jc = c0 + down[i]
                cnt[jc - c0] += 1.0
                for ch in range(3):
                    vals[jc, ch] += vals[i, ch]
        all_ok = True
        for j in range(cnt.shape[0]):
            if cnt[j] > 0:
                for ch in range(3):
                    vals[c0 + j, ch] = vals[c0 + j, ch] / cnt[j]
                ok[c0 + j] = True
            else:
                all_ok = False
        top += 1
    if not all_ok:  # 1 texel a face: empty faces take the mean of their known neighbours
        t0 = off[levels] - c1
        done = False
        while not done:
            done = True
            new = ok[t0 : t0 + 6].copy()
            for f in range(6):
                if not ok[t0 + f]:
                    done = False
                    n_ok = 0
                    acc = np.zeros(3)
                    for b in range(4):
                        nbr = adj1[f, b]
                        if ok[t0 + nbr]:
                            n_ok += 1
                            for ch in range(3):
                                acc[ch] += vals[t0 + nbr, ch]
                    if n_ok:
                        for ch in range(3):
                            vals[t0 + f, ch] = acc[ch] / n_ok
                        new[f] = True
            ok[t0 : t0 + 6] = new
    for lev in range(top - 1, 0, -1):
        c0 = off[lev + 1] - c1
        for i in range(off[lev] - c1, off[lev + 1] - c1):
            if not ok[i]:
                j0, j1, j2, j3 = c0 + up_idx[i, 0], c0 + up_idx[i, 1], c0 + up_idx[i, 2], c0 + up_idx[i, 3]
                w0, w1, w2, w3 = up_w[i, 0], up_w[i, 1], up_w[i, 2], up_w[i, 3]
                for ch in range(3):
                    vals[i, ch] = _pull_texel(vals, j0, j1, j2, j3, w0, w1, w2, w3, ch)
    # The finest level straight into out: a known texel as it is (written by the push), an empty
    # one pulled from level 1
    # (weights (1 - fu)(1 - fv), (1 - fu) fv, fu (1 - fv), fu fv of corners (0,0), (0,1), (1,0), (1,1)).
    last_c = rc - 1
    for f in range(6):
        for i in range(rf):
            i0 = up_i0[i]
            fu = up_fu[i]
            t0 = (f * rf + i) * rf
            row_inside = 0 <= i0 and i0 < last_c
            for j in range(rf):
                t = t0 + j
                if known[t]:
                    continue
                j0 = up_i0[j]
                fv = up_fu[j]
                if row_inside and 0 <= j0 and j0 < last_c:  # the four coarse texels on this face
                    a0 = (f * rc + i0) * rc + j0
                    a1, a2, a3 = a0 + 1, a0 + rc, a0 + rc + 1
                else:
                    a0, a1 = up_ext[f, i0 + 1, j0 + 1], up_ext[f, i0 + 1, j0 + 2]
                    a2, a3 = up_ext[f, i0 + 2, j0 + 1], up_ext[f, i0 + 2, j0 + 2]
                w0, w1 = (1 - fu) * (1 - fv), (1 - fu) * fv
                w2, w3 = fu * (1 - fv), fu * fv
                for ch in range(3):
                    out[t, ch] = _pull_texel(vals, a0, a1, a2, a3, w0, w1, w2, w3, ch)
