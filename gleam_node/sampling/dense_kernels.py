"""numba kernels of the whole-frame sphere pass (``gleam_node.sampling.dense``): private, typed, cached.

Kept apart so that a process sampling with the numpy backend (a one-shot ``gleam-node run --once``)
never imports numba; ``dense.sphere_dense_reference`` does the same operations in numpy.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from gleam_node.sampling.llvm_ops import prefer_wide_vectors

_F32_2D = nb.float32[:, ::1]
_SIG = nb.types.UniTuple(nb.int64, 3)(
    nb.float32[:, :, ::1],
    nb.boolean[:, ::1],
    _F32_2D,
    _F32_2D,
    _F32_2D,
    _F32_2D,
    _F32_2D,
    nb.float32[::1],
    nb.float64[::1],
    nb.float64,
    nb.int64,
    nb.int64,
    nb.int64,
    nb.int64,
    nb.int64,
    nb.float32[::1],
    nb.int32[:, ::1],
    nb.float32[:, ::1],
    nb.float32[:, ::1],
    nb.float32[::1],
)


@nb.njit(cache=True, nogil=True, inline="always")
def _pixel_geometry(u, v, du, dv, w_pix, g):
    # One pixel's (reflected direction x, y, z, solid angle, state: 0 = misses the ball, 1 =
    # grazing, 2 = usable), branch-free. The ray p = (u, v, 1) meets the ball where it passes within
    # r of the centre c: w = c x p / |p| (c x p = c x p0 + c x (du, dv, 0), p0 the tables' reference
    # ray, du, dv the offsets from it) has |w|^2 = |c|^2 - (ray.c)^2, so disc = r^2 - |w|^2, the hit
    # t = ray.c - sqrt(disc), hit - c = -(ray x w) - ray sqrt(disc) and cos(incidence) = sqrt(disc) / r.
    # Offsets instead of rays keep float32 within ~2e-7 rad of float64 however far the ball (one
    # 20000 radii away spans 1e-4 rad, near float32's resolution of a ray): no differences of large
    # numbers (towards the rim ~7e-7 / cos(incidence): sqrt(disc) carries the rounding of disc).
    (k1, k2, k3, cx, cy, cz, r2, inv_r, cos_limit, pix_sr, r00, r01, r02, r10, r11, r12, r20, r21, r22) = g
    one = np.float32(1.0)
    zero = np.float32(0.0)
    two = np.float32(2.0)
    inv = one / np.sqrt(u * u + v * v + one)
    rx, ry, rz = u * inv, v * inv, inv
    wx = (k1 - cz * dv) * inv
    wy = (k2 + cz * du) * inv
    wz = (k3 + (cx * dv - cy * du)) * inv
    disc = r2 - (wx * wx + wy * wy + wz * wz)
    root = np.sqrt(max(disc, zero))
    t = (rx * cx + ry * cy + rz * cz) - root
    hit = (disc > zero) & (t > zero)
    cos_inc = root * inv_r
    good = cos_inc >= cos_limit
    # the normal n = (hit - c) / r; the ray mirrored, e = ray + 2 cos(incidence) n, stays unit
    c2 = two * cos_inc * inv_r
    ex = rx - c2 * ((ry * wz - rz * wy) + rx * root)
    ey = ry - c2 * ((rz * wx - rx * wz) + ry * root)
    ez = rz - c2 * ((rx * wy - ry * wx) + rz * root)
    q = two * t * inv_r
    ci = max(cos_inc, np.float32(1e-12))
    return (
        r00 * ex + r10 * ey + r20 * ez,
        r01 * ex + r11 * ey + r21 * ez,
        r02 * ex + r12 * ey + r22 * ez,  # R^T e
        (pix_sr * w_pix) * inv * inv * inv * (one + q / ci) * (one + q * ci),
        np.int8(hit) * (np.int8(1) + np.int8(good)),
    )


# The row loops, vectorised by LLVM (16 lanes of float32 with AVX-512, 8 with AVX2), write every
# pixel's values (used only where the state is 2). No fastmath (no fused multiply-adds, no
# reordering): dense.sphere_dense_reference's float32 numpy computes the same values, bit for bit.
@nb.njit(cache=True, nogil=True, error_model="numpy")
def _row_geometry_separable(u_row, du_row, v, dv, g, dx, dy, dz, sa, state):
    prefer_wide_vectors()
    one = np.float32(1.0)
    for ix in range(dx.shape[0]):
        dx[ix], dy[ix], dz[ix], sa[ix], state[ix] = _pixel_geometry(u_row[ix], v, du_row[ix], dv, one, g)


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _row_geometry_full(u_row, v_row, du_row, dv_row, j_row, g, dx, dy, dz, sa, state):
    prefer_wide_vectors()
    for ix in range(dx.shape[0]):
        dx[ix], dy[ix], dz[ix], sa[ix], state[ix] = _pixel_geometry(
            u_row[ix], v_row[ix], du_row[ix], dv_row[ix], j_row[ix], g
        )


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _row_span(u_row, v, cx, cy, cz, cc):
    # Pixels [lo, hi) of a separable row (u_row increasing, evenly spaced, v its height) that can
    # see the ball: rays (u, v, 1) with (u cx + v cy + cz)^2 > cc (u^2 + v^2 + 1) (the hit test),
    # solved for u in float64 and widened by 2 pixels for rounding; the whole row where that is no
    # interval.
    nx = u_row.shape[0]
    if nx < 8:
        return 0, nx
    u0 = np.float64(u_row[0])
    du = (np.float64(u_row[nx - 1]) - u0) / (nx - 1)
    v = np.float64(v)
    wv = v * cy + cz
    a = cx * cx - cc
    if not (a < 0.0 and du > 0.0):
        return 0, nx
    b = 2.0 * cx * wv
    c = wv * wv - cc * (v * v + 1.0)
    um = -b / (2.0 * a)
    h = np.sqrt(max(b * b - 4.0 * a * c, 0.0)) / (-2.0 * a)
    lo = min(max((um - h - u0) / du - 2.0, 0.0), float(nx))
    hi = min(max((um + h - u0) / du + 3.0, 0.0), float(nx))
    return int(lo), int(np.ceil(hi))


@nb.njit(cache=True, nogil=True, inline="always")
def _kernel_setup(u_tab, v_tab, du_tab, dv_tab, j_tab, saturated, consts, centre, radius):
    # What the whole-frame sphere kernels derive from their arguments (see _sphere_dense_kernel):
    # rows = what _row_pass reads (the tables, whether they are separable, the Jacobian's stand-in
    # (ones), the centre and |c|^2 - r^2 in float64 for _row_span, _pixel_geometry's constants as
    # scalars, and the row buffer: geo (directions x, y, z and solid angles, pad apart; rows padded
    # off multiples of 4 KiB, no false store/load address aliasing) and state), then geo, pad and
    # state themselves, and whether there is a saturation mask.
    nx = u_tab.shape[1]
    cx, cy, cz = centre[0], centre[1], centre[2]
    g = (
        consts[0],
        consts[1],
        consts[2],
        consts[3],
        consts[4],
        consts[5],
        consts[6],
        consts[7],
        consts[8],
        consts[9],
        consts[10],
        consts[11],
        consts[12],
        consts[13],
        consts[14],
        consts[15],
        consts[16],
        consts[17],
        consts[18],
    )
    pad = nx + 24
    geo = np.empty(4 * pad, np.float32)
    state = np.empty(nx, np.int8)
    rows = (
        u_tab,
        v_tab,
        du_tab,
        dv_tab,
        j_tab,
        u_tab.shape[0] == 1,
        np.ones(nx, np.float32),
        cx,
        cy,
        cz,
        cx * cx + cy * cy + cz * cz - radius * radius,
        g,
        geo,
        pad,
        state,
    )
    return rows, geo, pad, state, saturated.shape[0] > 0


@nb.njit(cache=True, nogil=True, inline="always")
def _row_pass(rows, iy):
    # Row iy's geometry over the pixels that can see the ball (separable rays; else the whole row:
    # the others are misses either way) into the row buffer (_kernel_setup). u and du are shared by
    # all rows when separable. Returns the pixels' range [lo, hi) in the row.
    u_tab, v_tab, du_tab, dv_tab, j_tab, sep, ones, cx, cy, cz, cc, g, geo, pad, state = rows
    if sep:
        lo, hi = _row_span(u_tab[0], v_tab[iy, 0], cx, cy, cz, cc)
        m = hi - lo
        _row_geometry_separable(
            u_tab[0, lo:hi],
            du_tab[0, lo:hi],
            v_tab[iy, 0],
            dv_tab[iy, 0],
            g,
            geo[:m],
            geo[pad : pad + m],
            geo[2 * pad : 2 * pad + m],
            geo[3 * pad : 3 * pad + m],
            state[:m],
        )
        return lo, hi
    m = u_tab.shape[1]
    _row_geometry_full(
        u_tab[iy],
        v_tab[iy],
        du_tab[iy],
        dv_tab[iy],
        j_tab[iy] if j_tab.shape[0] else ones,
        g,
        geo[:m],
        geo[pad : pad + m],
        geo[2 * pad : 2 * pad + m],
        geo[3 * pad : 3 * pad + m],
        state[:m],
    )
    return 0, m


@nb.njit(_SIG, cache=True, nogil=True)
def _sphere_dense_kernel(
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
    pixels,
    directions,
    radiance,
    solid_angle,
):
    # u_tab/v_tab: normalised image coordinates, either separable ((1, nx) and (ny, 1), no
    # distortion) or full (ny, nx); du_tab/dv_tab (the same shapes): their offsets from a reference
    # ray p0 = (u0, v0, 1); consts: dense._geometry_constants (c x p0 among them). A pixel's solid
    # angle on the axis is in consts; with distortion each pixel's is that times j_tab (ny, nx), the
    # undistortion's Jacobian (empty: none). Per row: the geometry (vectorised, _row_pass), then
    # compaction of the usable pixels.
    rows, geo, pad, state, has_sat = _kernel_setup(
        u_tab, v_tab, du_tab, dv_tab, j_tab, saturated, consts, centre, radius
    )
    n = 0
    grazing = 0
    sat = 0
    for iy in range(ny):
        y = y0 + iy * step
        lo, hi = _row_pass(rows, iy)
        for ix in range(hi - lo):
            st = state[ix]
            if st == 0:
                continue
            if st == 1:
                grazing += 1
                continue
            x = x0 + (lo + ix) * step
            if has_sat and saturated[y, x]:
                sat += 1
                continue
            pixels[n, 0] = x
            pixels[n, 1] = y
            directions[n, 0] = geo[ix]
            directions[n, 1] = geo[pad + ix]
            directions[n, 2] = geo[2 * pad + ix]
            radiance[n, 0] = image[y, x, 0] * inv_refl[0]
            radiance[n, 1] = image[y, x, 1] * inv_refl[1]
            radiance[n, 2] = image[y, x, 2] * inv_refl[2]
            solid_angle[n] = geo[3 * pad + ix]
            n += 1
    return n, grazing, sat
