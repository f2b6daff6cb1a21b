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


@nb.njit(
    nb.types.void(
        nb.float64[:, ::1],
        nb.float64[:, :, ::1],
        nb.types.Array(nb.float64, 1, "C", readonly=True),
        nb.float64[:, ::1],
        nb.boolean[::1],
    ),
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


@nb.njit(
    nb.types.void(nb.float64[::1], nb.float64[:, ::1], nb.float64[:, ::1], nb.boolean[::1]), cache=True, nogil=True
)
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
    nb.types.void(
        nb.float64[:, ::1],
        nb.boolean[::1],
        _RO_I64_1D,
        _RO_I64_1D,
        _RO_I64_2D,
        _RO_F64_2D,
        _RO_I32_2D,
        nb.float32[:, ::1],
    ),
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
                        for c in range(3):
                            acc[c] += vals[t0 + nbr, c]
                if n_ok:
                    for c in range(3):
                        vals[t0 + f, c] = acc[c] / n_ok
                    new[f] = True
        ok[t0 : t0 + 6] = new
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
