"""numba kernels of the whole-frame sphere pass (``gleam_node.sampling.dense``): private, typed, cached.

Kept apart so that a process sampling with the numpy backend (a one-shot ``gleam-node run --once``)
never imports numba; ``dense.sphere_dense_reference`` does the same operations in numpy.
"""

from __future__ import annotations

import numba as nb
import numpy as np

_SIG = nb.types.UniTuple(nb.int64, 3)(
    nb.float32[:, :, ::1], nb.boolean[:, ::1], nb.float64[:, ::1], nb.float64[:, ::1], nb.float64[:, ::1], nb.float64,
    nb.float64[:, ::1], nb.float64[::1], nb.float64, nb.int64, nb.int64, nb.int64, nb.int64, nb.int64,
    nb.float64, nb.float32[::1], nb.int32[:, ::1], nb.float32[:, ::1], nb.float32[:, ::1], nb.float32[::1],
)


@nb.njit(cache=True, nogil=True, error_model="numpy", fastmath={"nsz", "arcp", "contract", "afn", "reassoc"})
def _row_geometry(u_row, v_row, sep, j_row, has_j, cx, cy, cz, cc, inv_r, cos_limit, rot, pix_sr, dx, dy, dz, sa,
                  state):
    # Branch-free over one row, so LLVM can vectorise it: state 0 = misses the ball, 1 = grazing,
    # 2 = usable; directions and solid angles are written for every pixel (used only where 2).
    r00, r01, r02 = rot[0, 0], rot[0, 1], rot[0, 2]
    r10, r11, r12 = rot[1, 0], rot[1, 1], rot[1, 2]
    r20, r21, r22 = rot[2, 0], rot[2, 1], rot[2, 2]
    for ix in range(dx.shape[0]):
        u = u_row[ix]
        v = v_row[0] if sep else v_row[ix]
        inv = 1.0 / np.sqrt(u * u + v * v + 1.0)
        rx, ry, rz = u * inv, v * inv, inv
        b = rx * cx + ry * cy + rz * cz
        disc = b * b - cc
        t = b - np.sqrt(max(disc, 0.0))
        hit = (disc > 0.0) & (t > 0.0)
        nxv = (rx * t - cx) * inv_r
        nyv = (ry * t - cy) * inv_r
        nzv = (rz * t - cz) * inv_r
        cos_inc = -(rx * nxv + ry * nyv + rz * nzv)
        good = cos_inc >= cos_limit
        # Unit ray mirrored over a unit normal stays unit (and so does its rotation): no renormalising.
        c2 = 2.0 * cos_inc
        ex = rx + c2 * nxv
        ey = ry + c2 * nyv
        ez = rz + c2 * nzv
        dx[ix] = r00 * ex + r10 * ey + r20 * ez  # R^T e
        dy[ix] = r01 * ex + r11 * ey + r21 * ez
        dz[ix] = r02 * ex + r12 * ey + r22 * ez
        q = 2.0 * t * inv_r
        ci = max(cos_inc, 1e-12)
        w = pix_sr * j_row[ix] if has_j else pix_sr
        sa[ix] = w * inv * inv * inv * (1.0 + q / ci) * (1.0 + q * ci)
        state[ix] = np.int8(hit) * (np.int8(1) + np.int8(good))


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _row_span(u_row, v, cx, cy, cz, cc):
    # Pixels [lo, hi) of a separable row (u_row increasing, v its height) that can see the ball:
    # rays (u, v, 1) with (u cx + v cy + cz)^2 > cc (u^2 + v^2 + 1) (the hit test of _row_geometry),
    # solved for u and widened by 2 pixels for rounding; the whole row where that is no interval.
    nx = u_row.shape[0]
    if nx < 8:
        return 0, nx
    wv = v * cy + cz
    a = cx * cx - cc
    du = u_row[1] - u_row[0]
    if not (a < 0.0 and du > 0.0):
        return 0, nx
    b = 2.0 * cx * wv
    c = wv * wv - cc * (v * v + 1.0)
    um = -b / (2.0 * a)
    h = np.sqrt(max(b * b - 4.0 * a * c, 0.0)) / (-2.0 * a)
    lo = min(max((um - h - u_row[0]) / du - 2.0, 0.0), float(nx))
    hi = min(max((um + h - u_row[0]) / du + 3.0, 0.0), float(nx))
    return int(lo), int(np.ceil(hi))


@nb.njit(cache=True, nogil=True, inline="always")
def _kernel_setup(u_tab, j_tab, saturated, centre, radius, pix_sr1, step):
    # What the whole-frame sphere kernels derive from their arguments (see _sphere_dense_kernel):
    # separable tables?, a Jacobian?, the Jacobian stand-in, a saturation mask?, the centre, |c|^2 - r^2,
    # 1 / r and a grid pixel's solid angle on the axis.
    cx, cy, cz = centre[0], centre[1], centre[2]
    return (u_tab.shape[0] == 1, j_tab.shape[0] > 0, np.ones(1), saturated.shape[0] > 0, cx, cy, cz,
            cx * cx + cy * cy + cz * cz - radius * radius, 1.0 / radius, pix_sr1 * step * step)


@nb.njit(cache=True, nogil=True, inline="always")
def _row_tables(u_tab, v_tab, j_tab, iy, sep, has_j, no_j):
    # Row iy's (u, v, Jacobian) tables: u shared by all rows when separable, no Jacobian: no_j.
    return u_tab[0] if sep else u_tab[iy], v_tab[iy], j_tab[iy] if has_j else no_j


@nb.njit(_SIG, cache=True, nogil=True)
def _sphere_dense_kernel(image, saturated, u_tab, v_tab, j_tab, pix_sr1, rot, centre, radius, x0, y0, nx, ny, step,
                         cos_limit, inv_refl, pixels, directions, radiance, solid_angle):
    # u_tab/v_tab: normalised image coordinates, either separable ((1, nx) and (ny, 1), no
    # distortion) or full (ny, nx). A pixel's solid angle on the axis: pix_sr1 = 1 / (fx fy), or
    # with distortion pix_sr1 times j_tab (ny, nx), the undistortion's Jacobian (empty: none).
    # Per row: the geometry (vectorised, _row_geometry), then compaction of the usable pixels.
    sep, has_j, no_j, has_sat, cx, cy, cz, cc, inv_r, pix_sr = _kernel_setup(u_tab, j_tab, saturated, centre, radius,
                                                                            pix_sr1, step)
    dx = np.empty(nx)
    dy = np.empty(nx)
    dz = np.empty(nx)
    sa = np.empty(nx)
    state = np.empty(nx, np.int8)
    n = 0
    grazing = 0
    sat = 0
    for iy in range(ny):
        y = y0 + iy * step
        u_row, v_row, j_row = _row_tables(u_tab, v_tab, j_tab, iy, sep, has_j, no_j)
        # Only the pixels that can see the ball (separable rays; else the whole row): the others
        # are misses either way.
        lo, hi = _row_span(u_row, v_row[0], cx, cy, cz, cc) if sep and not has_j else (0, nx)
        m = hi - lo
        _row_geometry(u_row[lo:hi] if sep else u_row, v_row if sep else v_row[lo:hi], sep,
                      j_row[lo:hi] if has_j else no_j, has_j, cx, cy, cz, cc, inv_r, cos_limit, rot, pix_sr, dx[:m],
                      dy[:m], dz[:m], sa[:m], state[:m])
        for ix in range(m):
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
            directions[n, 0] = dx[ix]
            directions[n, 1] = dy[ix]
            directions[n, 2] = dz[ix]
            radiance[n, 0] = image[y, x, 0] * inv_refl[0]
            radiance[n, 1] = image[y, x, 1] * inv_refl[1]
            radiance[n, 2] = image[y, x, 2] * inv_refl[2]
            solid_angle[n] = sa[ix]
            n += 1
    return n, grazing, sat
