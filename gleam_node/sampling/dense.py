"""Every usable pixel of a sphere's image in one numba pass: ray, hit, reflection, radiance, solid angle.

The kernel walks the pixel grid of pitch ``step`` over the ball's bounding box once (no per-sample
Python, no sort) and writes, for each pixel that hits the ball within the grazing limit and is not
saturated: its pixel, the reflected direction in the target frame, the radiance divided by the
reflectance and the solid angle the pixel's reflection covers on the direction sphere.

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
from gleam_node.sampling.samples import footprint_grid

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


def sphere_dense_reference(image, saturated, rot, centre_cam, radius, intr: Intrinsics, box, step, cos_limit,
                           reflectance):
    """The numpy version of ``sphere_dense`` (same definitions and order; float-rounding equal)."""
    xs, ys = footprint_grid(box, step)
    u, v = intr.normalized_coordinates(xs, ys)
    if not intr.has_distortion:  # the kernel computes these in float64
        k = intr.camera_matrix
        u = (xs - k[0, 2]) / k[0, 0] - ((ys - k[1, 2]) / k[1, 1]) * (k[0, 1] / k[0, 0])
        v = (ys - k[1, 2]) / k[1, 1]
    u, v = np.asarray(u, np.float64), np.asarray(v, np.float64)
    inv = 1.0 / np.sqrt(u * u + v * v + 1.0)
    rays = np.stack([u * inv, v * inv, inv], axis=1)
    c = np.asarray(centre_cam, np.float64)
    b = rays @ c
    disc = b * b - (c @ c - radius * radius)
    hit = disc > 0
    t = b - np.sqrt(np.where(hit, disc, 0.0))
    hit &= t > 0
    normal = (rays * t[:, None] - c) / radius
    cos_inc = -np.sum(rays * normal, axis=1)
    good = hit & (cos_inc >= cos_limit)
    rejected = {}
    if np.count_nonzero(hit & ~good):
        rejected["grazing"] = int(np.count_nonzero(hit & ~good))
    if saturated is not None:
        sat = good & saturated[ys, xs]
        if np.count_nonzero(sat):
            rejected["saturated"] = int(np.count_nonzero(sat))
        good &= ~sat
    rays, normal, cos_inc, t, inv = rays[good], normal[good], cos_inc[good], t[good], inv[good]
    e = rays + 2.0 * cos_inc[:, None] * normal
    d = e @ np.asarray(rot, np.float64)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    k = intr.camera_matrix
    if intr.has_distortion:
        w_pix = step * step * undistortion_jacobian(intr)[ys[good], xs[good]].astype(np.float64) * inv**3
    else:
        w_pix = step * step / (k[0, 0] * k[1, 1]) * inv**3
    solid = w_pix * (1.0 + 2.0 * t / (radius * cos_inc)) * (1.0 + 2.0 * t * cos_inc / radius)
    inv_refl = (1.0 / np.asarray(reflectance, dtype=np.float64)).astype(np.float32)
    rad = (image[ys[good], xs[good]] * inv_refl).astype(np.float32)
    pixels = np.stack([xs[good], ys[good]], axis=1).astype(np.int32)
    return pixels, d.astype(np.float32), rad, solid.astype(np.float32), rejected
