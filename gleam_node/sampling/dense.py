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

The geometry runs in float32 (the kernel's loops take 8 or 16 pixels at a time), on each ray's
offset from the ray through the ball's centre rather than on the ray itself
(``dense_kernels._pixel_geometry``): a ball 20000 radii away spans 1e-4 rad, near float32's
resolution of a direction, so the ray alone would lose the ball's own angles. Against float64,
directions agree to ~2e-7 rad, and within ~7e-7 / cos(incidence) rad towards the rim (there
cos(incidence) is a float32 square root of r^2 - |w|^2: 5e-5 rad in the last ring, 2e-3 of a 64²
texel).
``sphere_dense_reference`` is the plain-numpy version (a one-shot's path): the same float32
operations in the same order, so the same values.
"""

from __future__ import annotations

import threading
import weakref

import numpy as np

from gleam_node.capture.intrinsics import Intrinsics

_JACOBIANS: weakref.WeakKeyDictionary[Intrinsics, np.ndarray] = weakref.WeakKeyDictionary()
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


def _ray_tables(intr: Intrinsics, box, step, centre_cam):
    """The pixel grid's rays for the sphere kernels: (gx0, gy0, nx, ny, u, v, du, dv, Jacobian or
    None, pix_sr1, c x p0). u, v: float32 normalised image coordinates, separable ((1, nx) and
    (ny, 1)) without distortion or skew, else full (ny, nx); du, dv (the same shapes): their
    offsets from a reference ray p0 = (u0, v0, 1), the ray through the ball's centre when it is in
    front of the camera, taken in float64 before rounding, so that float32 geometry sees the ball's
    own small angles exactly (``dense_kernels._pixel_geometry``)."""
    gx0, gy0, nx, ny = _grid_axes(box, step)
    k = intr.camera_matrix
    j_tab = None
    pix_sr1 = 1.0 / (k[0, 0] * k[1, 1])
    if intr.has_distortion:
        rows = slice(gy0, gy0 + ny * step, step)
        cols = slice(gx0, gx0 + nx * step, step)
        table_u, table_v = intr._undistortion_table()
        u_tab = table_u[rows, cols].astype(np.float64)
        v_tab = table_v[rows, cols].astype(np.float64)
        j_tab = undistortion_jacobian(intr)[rows, cols].astype(np.float32)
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
    c = np.asarray(centre_cam, np.float64)
    if c[2] > 0.2 * np.linalg.norm(c):
        u0, v0 = c[0] / c[2], c[1] / c[2]
    else:  # far off the axis, beside or behind the camera (a near ball): the grid's middle
        u0, v0 = 0.5 * (u_tab.min() + u_tab.max()), 0.5 * (v_tab.min() + v_tab.max())
    ray0_cross = np.cross(c, np.array([u0, v0, 1.0]))
    f32 = np.float32
    return (
        gx0,
        gy0,
        nx,
        ny,
        u_tab.astype(f32),
        v_tab.astype(f32),
        (u_tab - u0).astype(f32),
        (v_tab - v0).astype(f32),
        j_tab,
        float(pix_sr1),
        ray0_cross,
    )


def _geometry_constants(rot, centre_cam, radius, ray0_cross, cos_limit, pix_sr) -> np.ndarray:
    """``dense_kernels._pixel_geometry``'s float32 constants, the kernels' and the numpy reference's:
    c x p0 (3), the centre (3), r^2, 1 / r, the grazing limit cos, a grid pixel's solid angle on the
    axis, then the rotation row by row (9)."""
    c = np.asarray(centre_cam, np.float64)
    return np.concatenate(
        [
            np.asarray(ray0_cross, np.float64),
            c,
            [radius * radius, 1.0 / radius, cos_limit, pix_sr],
            np.asarray(rot, np.float64).ravel(),
        ]
    ).astype(np.float32)


def sphere_kernel_inputs(
    image, saturated, rot, centre_cam, radius, intr: Intrinsics, box, step, cos_limit, reflectance
) -> tuple:
    """The arguments of the whole-frame sphere kernels (``dense_kernels._sphere_dense_kernel`` up to
    its outputs; the fused photo -> map kernel takes the same): image, saturation mask, ray tables
    (``_ray_tables``), the geometry's constants (``_geometry_constants``), the centre and radius in
    float64, the grid and 1 / reflectance, typed and contiguous as the kernels want."""
    gx0, gy0, nx, ny, u_tab, v_tab, du_tab, dv_tab, j_tab, pix_sr1, ray0_cross = _ray_tables(
        intr, box, step, centre_cam
    )
    if j_tab is None:
        j_tab = np.zeros((0, 0), np.float32)
    consts = _geometry_constants(rot, centre_cam, radius, ray0_cross, cos_limit, pix_sr1 * step * step)
    sat_mask = saturated if saturated is not None else np.zeros((0, 0), bool)
    inv_refl = (1.0 / np.asarray(reflectance, dtype=np.float64)).astype(np.float32)
    img = image if image.dtype == np.float32 and image.flags.c_contiguous else np.ascontiguousarray(image, np.float32)
    c = np.ascontiguousarray
    return (
        img,
        c(sat_mask),
        c(u_tab),
        c(v_tab),
        c(du_tab),
        c(dv_tab),
        c(j_tab),
        consts,
        c(centre_cam, np.float64),
        float(radius),
        int(gx0),
        int(gy0),
        int(nx),
        int(ny),
        int(step),
        inv_refl,
    )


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
    m = args[12] * args[13]  # nx * ny
    pixels = np.empty((m, 2), np.int32)
    directions = np.empty((m, 3), np.float32)
    radiance = np.empty((m, 3), np.float32)
    solid = np.empty(m, np.float32)
    from gleam_node.sampling.dense_kernels import _sphere_dense_kernel

    n, grazing, sat = _sphere_dense_kernel(*args, pixels, directions, radiance, solid)
    return pixels[:n], directions[:n], radiance[:n], solid[:n], rejected_counts(grazing, sat)


# A pixel's ray can hit the ball only where (u cx + v cy + cz)^2 >= |c|^2 - r^2 times (u^2 + v^2 + 1)
# (the hit test without the square root and division, in float64); the pre-filter lowers |c|^2 - r^2
# by a margin (a fraction of r^2) far above float32's rounding of the kernel's test, so the exact
# test, on far fewer pixels, decides as the kernel does.
_HIT_PREFILTER_MARGIN = 1e-4
# Pixels of the box per block of rows: each block's temporaries stay in the CPU cache.
_BLOCK_PIXELS = 32768


def sphere_dense_reference(
    image, saturated, rot, centre_cam, radius, intr: Intrinsics, box, step, cos_limit, reflectance
):
    """The numpy version of ``sphere_dense``: the same float32 operations in the same order, so the
    same values (the kernel runs without fastmath)."""
    gx0, gy0, nx, ny, u_g, v_g, du_g, dv_g, j_g, pix_sr1, ray0_cross = _ray_tables(intr, box, step, centre_cam)
    img = np.asarray(image)
    c = np.asarray(centre_cam, np.float64)
    consts = _geometry_constants(rot, c, radius, ray0_cross, cos_limit, pix_sr1 * step * step)
    cc = float(c @ c) - radius * radius
    inv_refl = (1.0 / np.asarray(reflectance, dtype=np.float64)).astype(np.float32)
    parts, grazing, sat = [], 0, 0
    block_rows = max(1, _BLOCK_PIXELS // max(nx, 1))
    for r0 in range(0, ny, block_rows):
        r1 = min(r0 + block_rows, ny)

        def rows_of(a):
            return a if a is None or a.shape[0] == 1 else a[r0:r1]  # noqa: B023 - called in this iteration only

        out = _dense_block(
            rows_of(u_g), rows_of(v_g), rows_of(du_g), rows_of(dv_g), rows_of(j_g), c, cc, radius, consts, nx
        )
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
        return (
            np.zeros((0, 2), np.int32),
            np.zeros((0, 3), np.float32),
            np.zeros((0, 3), np.float32),
            np.zeros(0, np.float32),
            rejected,
        )
    pixels, d, rad, solid = (np.concatenate(p) for p in zip(*parts))
    return pixels, d, rad, solid, rejected


def _dense_block(u_g, v_g, du_g, dv_g, j_g, c, cc, radius, consts, nx):
    """(ix, iy, directions (n, 3) float32, solid angles (n,) float32, grazing count) of the usable
    pixels of one block of rows (u_g, v_g, du_g, dv_g: (rows | 1, nx | 1) float32 tables), with
    ``dense_kernels._pixel_geometry``'s operations."""
    cx, cy, cz = (float(a) for a in c)
    u64 = u_g.astype(np.float64)
    v64 = v_g.astype(np.float64)
    a = u64 * cx + (v64 * cy + cz)
    near = a * a >= (u64 * u64 + (v64 * v64 + 1.0)) * (cc - _HIT_PREFILTER_MARGIN * radius * radius)
    cand = np.flatnonzero(near)
    if cand.size == 0:
        return None
    iy, ix = np.divmod(cand, nx)

    def at(t):
        return t[iy if t.shape[0] > 1 else 0, ix if t.shape[1] > 1 else 0]

    u, v, du, dv = at(u_g), at(v_g), at(du_g), at(dv_g)
    k1, k2, k3, fx, fy, fz, r2, inv_r, cos_limit, pix_sr = consts[:10]
    r = consts[10:].reshape(3, 3)
    one, zero, two = np.float32(1.0), np.float32(0.0), np.float32(2.0)
    inv = one / np.sqrt(u * u + v * v + one)
    rx, ry, rz = u * inv, v * inv, inv
    wx = (k1 - fz * dv) * inv
    wy = (k2 + fz * du) * inv
    wz = (k3 + (fx * dv - fy * du)) * inv
    disc = r2 - (wx * wx + wy * wy + wz * wz)
    root = np.sqrt(np.maximum(disc, zero))
    t = (rx * fx + ry * fy + rz * fz) - root
    hit = (disc > zero) & (t > zero)
    cos_inc = root * inv_r
    good = hit & (cos_inc >= cos_limit)
    n_good = np.count_nonzero(good)
    grazing = np.count_nonzero(hit) - n_good
    if n_good < good.size:
        g = np.flatnonzero(good)
        ix, iy, inv, t, cos_inc, root = ix[g], iy[g], inv[g], t[g], cos_inc[g], root[g]
        rx, ry, rz, wx, wy, wz = rx[g], ry[g], rz[g], wx[g], wy[g], wz[g]
    c2 = two * cos_inc * inv_r
    # The ray mirrored over the normal, e = ray + 2 cos(incidence) n, stays unit (so does R^T e).
    ex = rx - c2 * ((ry * wz - rz * wy) + rx * root)
    ey = ry - c2 * ((rz * wx - rx * wz) + ry * root)
    ez = rz - c2 * ((rx * wy - ry * wx) + rz * root)
    d = np.empty((ix.size, 3), np.float32)
    for j in range(3):
        d[:, j] = r[0, j] * ex + r[1, j] * ey + r[2, j] * ez
    w = pix_sr * at(j_g) if j_g is not None else pix_sr
    q = two * t * inv_r
    ci = np.maximum(cos_inc, np.float32(1e-12))
    solid = w * inv * inv * inv * (one + q / ci) * (one + q * ci)
    return ix, iy, d, solid, grazing
