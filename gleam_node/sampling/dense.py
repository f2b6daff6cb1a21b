"""Every usable pixel of a sphere's image in one pass: ray, hit, reflection, radiance, solid angle.

The numba kernel (``dense_kernels``) walks the pixel grid of pitch ``step`` over the ball's
bounding box once (no per-sample Python, no sort) and writes, for each pixel that hits the ball
within the grazing limit and is not saturated: its pixel, the reflected direction in the target
frame, the radiance divided by the reflectance and the solid angle the pixel's reflection covers
on the direction sphere.

Solid angle of a reflected pixel (first-order optics of a convex mirror, Coddington's equations):
a pixel's ray beam of solid angle ``w_pix`` (``cos^3(a) / (fx fy)`` for a pinhole, times ``step^2``)
meets the sphere (radius r) at distance t with incidence angle i; the reflected beam diverges with
vergences ``1/t + 2/(r cos i)`` (tangential) and ``1/t + 2 cos i / r`` (sagittal), so

    w_refl = w_pix (1 + 2 t / (r cos i)) (1 + 2 t cos i / r)

(far camera: ``4 t^2 w_pix / r^2``, the mirror ball's uniform 4 / r^2 per unit image area).
With lens distortion a pixel's ray beam is not ``1 / (fx fy)`` on the z = 1 plane but the area the
undistortion maps the pixel to, ``|det d(u, v)/d(x, y)|`` (``undistortion_jacobian``: finite
differences over the intrinsics' undistortion table, cached like it), times ``cos^3(a) step^2``.
``sphere_dense_reference`` is the plain-numpy version the tests compare the kernel with.
"""

from __future__ import annotations

import threading
import weakref

import numpy as np

from gleam_node.capture.intrinsics import Intrinsics

_JACOBIANS: "weakref.WeakKeyDictionary[Intrinsics, np.ndarray]" = weakref.WeakKeyDictionary()
_JACOBIANS_LOCK = threading.Lock()


def undistortion_jacobian(intr: Intrinsics) -> np.ndarray:
    """(H, W) float32 |det d(u, v)/d(x, y)| of the intrinsics' undistortion table: the area (on the
    z = 1 plane, so the solid angle on the axis) each pixel covers; cached per intrinsics."""
    with _JACOBIANS_LOCK:
        jac = _JACOBIANS.get(intr)
        if jac is None:
            u, v = (np.asarray(t, np.float64) for t in intr._undistortion_table())
            # Central differences (one-sided at the border) of the table the rays are made from, so
            # the solid angles sum to what those rays actually cover.
            u_y, u_x = np.gradient(u)
            v_y, v_x = np.gradient(v)
            jac = np.abs(u_x * v_y - u_y * v_x).astype(np.float32)
            _JACOBIANS[intr] = jac
        return jac


def _grid_axes(box, step):
    x0, y0, x1, y1 = box
    gx0 = -(-x0 // step) * step
    gy0 = -(-y0 // step) * step
    nx = max(0, -(-(x1 - gx0) // step))
    ny = max(0, -(-(y1 - gy0) // step))
    return gx0, gy0, nx, ny


def sphere_kernel_inputs(image, saturated, rot, centre_cam, radius, intr: Intrinsics, box, step, cos_limit,
                         reflectance) -> tuple:
    """The arguments of the whole-frame sphere kernels (``dense_kernels._sphere_dense_kernel`` up to
    its outputs; the fused photo -> map kernel takes the same): image, saturation mask, ray tables,
    pixel solid angle, pose, grid and 1 / reflectance, typed and contiguous as the kernels want."""
    gx0, gy0, nx, ny = _grid_axes(box, step)
    k = intr.camera_matrix
    j_tab = np.zeros((0, 0))
    pix_sr1 = 1.0 / (k[0, 0] * k[1, 1])
    if intr.has_distortion:
        rows = slice(gy0, gy0 + ny * step, step)
        cols = slice(gx0, gx0 + nx * step, step)
        table_u, table_v = intr._undistortion_table()
        u_tab = table_u[rows, cols].astype(np.float64)
        v_tab = table_v[rows, cols].astype(np.float64)
        j_tab = undistortion_jacobian(intr)[rows, cols].astype(np.float64)
        pix_sr1 = 1.0
    else:
        xs_ax = gx0 + step * np.arange(nx, dtype=np.float64)
        ys_ax = gy0 + step * np.arange(ny, dtype=np.float64)
        v_ax = (ys_ax - k[1, 2]) / k[1, 1]
        u_ax = (xs_ax - k[0, 2]) / k[0, 0]
        if k[0, 1] != 0.0:  # skew: u depends on v, so the table is not separable
            u_tab = u_ax[None, :] - v_ax[:, None] * (k[0, 1] / k[0, 0])
            v_tab = np.broadcast_to(v_ax[:, None], (ny, nx)).copy()
        else:
            u_tab, v_tab = u_ax.reshape(1, nx), v_ax.reshape(ny, 1)
    sat_mask = saturated if saturated is not None else np.zeros((0, 0), bool)
    inv_refl = (1.0 / np.asarray(reflectance, dtype=np.float64)).astype(np.float32)
    img = image if image.dtype == np.float32 and image.flags.c_contiguous else np.ascontiguousarray(image, np.float32)
    return (img, np.ascontiguousarray(sat_mask), np.ascontiguousarray(u_tab, np.float64),
            np.ascontiguousarray(v_tab, np.float64), np.ascontiguousarray(j_tab, np.float64), float(pix_sr1),
            np.ascontiguousarray(rot, np.float64), np.ascontiguousarray(centre_cam, np.float64), float(radius),
            int(gx0), int(gy0), int(nx), int(ny), int(step), float(cos_limit), inv_refl)


def rejected_counts(grazing: int, saturated: int) -> dict:
    """The kernels' rejection counts as ``Samples.rejected`` holds them (only reasons that occurred)."""
    rejected = {}
    if grazing:
        rejected["grazing"] = int(grazing)
    if saturated:
        rejected["saturated"] = int(saturated)
    return rejected


def sphere_dense(image, saturated, rot, centre_cam, radius, intr: Intrinsics, box, step, cos_limit, reflectance):
    """(pixels (N, 2) int32, directions (N, 3) float32, radiance (N, 3) float32, solid_angle (N,)
    float32 sr, rejected dict) of every grid pixel of pitch ``step`` in ``box`` that sees the ball.

    Row-major pixel order; the grid is anchored at pixel (0, 0) as in ``footprint_grid``.
    """
    args = sphere_kernel_inputs(image, saturated, rot, centre_cam, radius, intr, box, step, cos_limit, reflectance)
    m = args[11] * args[12]  # nx * ny
    pixels = np.empty((m, 2), np.int32)
    directions = np.empty((m, 3), np.float32)
    radiance = np.empty((m, 3), np.float32)
    solid = np.empty(m, np.float32)
    from gleam_node.sampling.dense_kernels import _sphere_dense_kernel

    n, grazing, sat = _sphere_dense_kernel(*args, pixels, directions, radiance, solid)
    return pixels[:n], directions[:n], radiance[:n], solid[:n], rejected_counts(grazing, sat)


# A pixel's ray can hit the ball only where (u cx + v cy + cz)^2 >= |c|^2 - r^2 times (u^2 + v^2 + 1)
# (the hit test without the square root and division); the pre-filter keeps a relative margin far
# above rounding, so the exact test, on far fewer pixels, decides as the kernel does.
_HIT_PREFILTER_MARGIN = 1e-9
# Pixels of the box per block of rows: each block's temporaries stay in the CPU cache.
_BLOCK_PIXELS = 32768


def sphere_dense_reference(image, saturated, rot, centre_cam, radius, intr: Intrinsics, box, step, cos_limit,
                           reflectance):
    """The numpy version of ``sphere_dense`` (same definitions and order; float-rounding equal)."""
    gx0, gy0, nx, ny = _grid_axes(box, step)
    k = intr.camera_matrix
    j_g = None
    if intr.has_distortion:
        rows = slice(gy0, gy0 + ny * step, step)
        cols = slice(gx0, gx0 + nx * step, step)
        table_u, table_v = intr._undistortion_table()
        u_g, v_g = table_u[rows, cols], table_v[rows, cols]
        j_g = undistortion_jacobian(intr)[rows, cols]
        pix_sr = float(step * step)
    else:  # separable (ny, 1) and (1, nx) unless skewed; float64 like the kernel
        v_g = ((gy0 + step * np.arange(ny, dtype=np.float64) - k[1, 2]) / k[1, 1]).reshape(ny, 1)
        u_g = ((gx0 + step * np.arange(nx, dtype=np.float64) - k[0, 2]) / k[0, 0]).reshape(1, nx)
        if k[0, 1] != 0.0:
            u_g = u_g - v_g * (k[0, 1] / k[0, 0])
        pix_sr = step * step / (k[0, 0] * k[1, 1])
    img = np.asarray(image)
    geometry = (np.asarray(centre_cam, np.float64), float(radius), np.asarray(rot, np.float64), float(cos_limit))
    inv_refl = (1.0 / np.asarray(reflectance, dtype=np.float64)).astype(np.float32)
    parts, grazing, sat = [], 0, 0
    block_rows = max(1, _BLOCK_PIXELS // max(nx, 1))
    for r0 in range(0, ny, block_rows):
        r1 = min(r0 + block_rows, ny)

        def rows_of(a):
            return a if a is None or a.shape[0] == 1 else a[r0:r1]

        out = _dense_block(rows_of(u_g), rows_of(v_g), rows_of(j_g), pix_sr, geometry, nx)
        if out is None:
            continue
        ix, iy, d, solid, n_grazing = out
        xs, ys = gx0 + step * ix, gy0 + step * (iy + r0)
        grazing += n_grazing
        if saturated is not None:
            keep = ~saturated[ys, xs]
            sat += keep.size - np.count_nonzero(keep)
            xs, ys, d, solid = xs[keep], ys[keep], d[keep], solid[keep]
        rad = np.take(img.reshape(-1, img.shape[-1]), ys * img.shape[1] + xs, axis=0) * inv_refl
        parts.append((np.stack([xs, ys], axis=1).astype(np.int32), d, rad.astype(np.float32), solid))
    rejected = rejected_counts(grazing, sat)
    if not parts:
        return (np.zeros((0, 2), np.int32), np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32),
                np.zeros(0, np.float32), rejected)
    pixels, d, rad, solid = (np.concatenate(p) for p in zip(*parts))
    return pixels, d, rad, solid, rejected


def _dense_block(u_g, v_g, j_g, pix_sr, geometry, nx):
    """(ix, iy, directions (n, 3) float32, solid angles (n,) float32, grazing count) of the usable
    pixels of one block of rows (u_g, v_g: (rows | 1, nx | 1) normalised coordinates)."""
    c, radius, r, cos_limit = geometry
    cx, cy, cz = (float(a) for a in c)
    cc = float(c @ c) - radius * radius
    u_g = u_g.astype(np.float64, copy=False)
    v_g = v_g.astype(np.float64, copy=False)
    a = u_g * cx + (v_g * cy + cz)
    near = a * a >= (u_g * u_g + (v_g * v_g + 1.0)) * (cc * (1.0 - _HIT_PREFILTER_MARGIN))
    cand = np.flatnonzero(near)
    if cand.size == 0:
        return None
    iy, ix = np.divmod(cand, nx)
    u = u_g[iy if u_g.shape[0] > 1 else 0, ix if u_g.shape[1] > 1 else 0]
    v = v_g[iy if v_g.shape[0] > 1 else 0, ix if v_g.shape[1] > 1 else 0]
    inv = 1.0 / np.sqrt(u * u + v * v + 1.0)
    rx, ry, rz = u * inv, v * inv, inv
    b = rx * cx + ry * cy + rz * cz
    disc = b * b - cc
    hit = disc > 0
    t = b - np.sqrt(np.where(hit, disc, 0.0))
    hit &= t > 0
    inv_r = 1.0 / radius
    nxv, nyv, nzv = (rx * t - cx) * inv_r, (ry * t - cy) * inv_r, (rz * t - cz) * inv_r
    cos_inc = -(rx * nxv + ry * nyv + rz * nzv)
    good = hit & (cos_inc >= cos_limit)
    n_good = np.count_nonzero(good)
    grazing = np.count_nonzero(hit) - n_good
    if n_good < good.size:
        g = np.flatnonzero(good)
        ix, iy, inv, t, cos_inc = ix[g], iy[g], inv[g], t[g], cos_inc[g]
        rx, ry, rz, nxv, nyv, nzv = rx[g], ry[g], rz[g], nxv[g], nyv[g], nzv[g]
    c2 = 2.0 * cos_inc
    # A unit ray mirrored over a unit normal stays unit (and so does its rotation, R^T e).
    ex, ey, ez = rx + c2 * nxv, ry + c2 * nyv, rz + c2 * nzv
    d = np.empty((ix.size, 3), np.float32)
    for j in range(3):
        d[:, j] = r[0, j] * ex + r[1, j] * ey + r[2, j] * ez
    w_pix = pix_sr * inv**3
    if j_g is not None:
        w_pix *= j_g[iy, ix]
    q = 2.0 * t * inv_r
    ci = np.maximum(cos_inc, 1e-12)
    solid = (w_pix * (1.0 + q / ci) * (1.0 + q * ci)).astype(np.float32)
    return ix, iy, d, solid, grazing
