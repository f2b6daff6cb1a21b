"""numba kernel of ``gleam_node.mapping.photo_map``: a sphere's pixels straight into texel sums.

One pass over the ball's pixel box: per row the float32 geometry of ``sampling.dense``
(``dense_kernels._row_pass``), the usable pixels gathered into blocks as ``sample_frame`` stores
them, each block binned by compose's ``bin_block``: the blocks are the ones ``_texel_mean_kernel``
makes of ``sample_frame``'s samples, so the sums are the same, bit for bit, without the ~30 MB of
sample arrays in between.

numba's cache checks only this file's time stamp: after editing ``bin_block`` (compose_kernels.py)
or the geometry (dense_kernels.py) in a source checkout, touch this file (or use a fresh
``NUMBA_CACHE_DIR``), or the cached kernel keeps the old code. An install rewrites every file.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from gleam_node.mapping.compose_kernels import BIN_BLOCK, bin_block, bin_scratch
from gleam_node.sampling.dense_kernels import _SIG, _kernel_setup, _row_pass

# _sphere_dense_kernel's inputs, then _texel_mean_kernel's outputs: compiled (or loaded from the
# cache) on import, so ``python -m gleam_node.fast_start`` warms it too.
_SUMS_SIG = nb.types.UniTuple(nb.int64, 4)(
    *_SIG.args[:-4],
    nb.int64,
    nb.types.Array(nb.float64, 1, "C", readonly=True),
    nb.float64[:, ::1],
    nb.float64[:, :, ::1],
    nb.boolean,
)


@nb.njit(cache=True, nogil=True, error_model="numpy", boundscheck=False)
def _compact_row(state, geo, pad, img, sat_row, has_sat, x0, step, g0, g1, g2, buf, cap, n):
    # Append the row's usable pixels (state 2, not saturated) to the sample buffer from sample n on,
    # as _sphere_dense_kernel stores them (float32): buf = directions (cap, 3), radiance (cap, 3),
    # solid angles (cap,); geo = the row's directions x, y, z and solid angles, pad apart. Returns
    # (samples in the buffer, saturated pixels, grazing pixels). Few arrays and unsigned indices (no
    # negative-index wraparound), so its loop keeps everything in registers.
    sat = 0
    grazing = 0
    u3 = np.uint64(3)
    un = np.uint64(n)
    upad = np.uint64(pad)
    rad0 = u3 * np.uint64(cap)
    sol0 = np.uint64(6) * np.uint64(cap)
    ux = np.uint64(x0)
    ustep = np.uint64(step)
    for i in range(state.shape[0]):
        ix = np.uint64(i)
        x = ux + ix * ustep
        good = state[ix] == 2
        grazing += state[ix] == 1
        is_sat = sat_row[x] if has_sat else False
        sat += good & is_sat
        k = u3 * un
        buf[k] = geo[ix]
        buf[k + np.uint64(1)] = geo[upad + ix]
        buf[k + np.uint64(2)] = geo[np.uint64(2) * upad + ix]
        buf[rad0 + k] = img[u3 * x] * g0
        buf[rad0 + k + np.uint64(1)] = img[u3 * x + np.uint64(1)] * g1
        buf[rad0 + k + np.uint64(2)] = img[u3 * x + np.uint64(2)] * g2
        buf[sol0 + un] = geo[u3 * upad + ix]
        un += np.uint64(good & (not is_sat))
    return np.int64(un), sat, grazing


@nb.njit(_SUMS_SIG, cache=True, nogil=True, error_model="numpy", boundscheck=False, fastmath={"nsz", "contract"})
def _sphere_texel_sums_kernel(
    image,
    saturated,
    u_tab,
    v_tab,
    du_tab,
    dv_tab,
    j_tab,
    consts,
    centre,
    radius,
    x0,
    y0,
    nx,
    ny,
    step,
    inv_refl,
    face_size,
    texel_sr,
    wsum,
    acc,
    centroids,
):
    # The arguments of _sphere_dense_kernel up to inv_refl, then those of _texel_mean_kernel.
    # Returns (samples, grazing, saturated, index of the first non-finite sample or -1).
    rows, geo, pad, state, has_sat = _kernel_setup(
        u_tab, v_tab, du_tab, dv_tab, j_tab, saturated, consts, centre, radius
    )
    cap = BIN_BLOCK + nx
    # One flat sample buffer (see _compact_row), viewed as bin_block's (cap, 3), (cap, 3), (cap,).
    buf = np.empty(7 * cap, np.float32)
    bdf = buf[: 3 * cap]
    brf = buf[3 * cap : 6 * cap]
    bd = bdf.reshape((cap, 3))
    br = brf.reshape((cap, 3))
    bs = buf[6 * cap :]
    wf = wsum.reshape(wsum.size)
    af = acc.reshape(acc.size)
    scratch = bin_scratch(texel_sr, centroids)
    g0, g1, g2 = inv_refl[0], inv_refl[1], inv_refl[2]
    no_sat = np.zeros(1, np.bool_)
    no_weight = np.zeros(1, np.float32)
    n = 0  # samples in the buffer
    base = 0  # index of the buffer's first sample
    grazing = 0
    sat = 0
    for iy in range(ny):
        y = y0 + iy * step
        lo, hi = _row_pass(rows, iy)
        m = hi - lo
        st_span = state[:m]
        img = image[y].reshape(image.shape[1] * 3)
        xs = x0 + lo * step
        if has_sat:
            n, s, gr = _compact_row(st_span, geo, pad, img, saturated[y], True, xs, step, g0, g1, g2, buf, cap, n)
            sat += s
        else:
            n, _, gr = _compact_row(st_span, geo, pad, img, no_sat, False, xs, step, g0, g1, g2, buf, cap, n)
        grazing += gr
        o = 0
        while n - o >= BIN_BLOCK:
            bad = bin_block(bd, br, bs, True, o, BIN_BLOCK, face_size, texel_sr, wf, af, scratch, no_weight, False)
            if bad >= 0:
                return base + bad, grazing, sat, base + bad
            o += BIN_BLOCK
        if o:
            for k in range(3 * (n - o)):
                bdf[k] = bdf[3 * o + k]
                brf[k] = brf[3 * o + k]
            for k in range(n - o):
                bs[k] = bs[o + k]
            n -= o
            base += o
    if n:
        bad = bin_block(bd, br, bs, True, 0, n, face_size, texel_sr, wf, af, scratch, no_weight, False)
        if bad >= 0:
            return base + bad, grazing, sat, base + bad
    return base + n, grazing, sat, -1
