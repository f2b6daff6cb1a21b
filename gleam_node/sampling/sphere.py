"""Sphere targets: every pixel of the ball's image (sampling.dense), the thesis's centre-out order and
its centre-first search over a smaller box."""

from __future__ import annotations

import math

import numpy as np

from gleam_node.sampling.dense import sphere_dense, sphere_dense_reference
from gleam_node.sampling.samples import order_centre_outward, sphere_bbox


def sphere_samples(
    frame,
    rot,
    centre_cam,
    radius,
    intr,
    box,
    step,
    cos_limit,
    to_camera,
    max_samples,
    reflectance=(1.0, 1.0, 1.0),
    order="centre",
    backend="numba",
):
    """(xs, ys, directions, rejected, deviation of the last kept sample in radians, radiance,
    solid angles) over a box, in ``order`` "centre" (thesis 4.2.2, cut to max_samples) or "image"."""
    dense = sphere_dense if backend == "numba" else sphere_dense_reference
    pixels, directions, radiance, solid, rejected = dense(
        frame.image, frame.saturated, rot, centre_cam, radius, intr, box, step, cos_limit, reflectance
    )
    xs, ys = pixels[:, 0], pixels[:, 1]
    if order == "centre":
        idx = order_centre_outward(directions, to_camera, xs, ys, max_samples)
        xs, ys, directions, radiance, solid = xs[idx], ys[idx], directions[idx], radiance[idx], solid[idx]
    last = math.acos(float(np.clip(directions[-1] @ to_camera, -1.0, 1.0))) if len(xs) else math.pi
    return xs, ys, directions, rejected, last, radiance, solid


def sphere_centre_first(
    frame,
    rot,
    centre_cam,
    radius,
    intr,
    box,
    step,
    cos_limit,
    to_camera,
    max_samples,
    reflectance=(1.0, 1.0, 1.0),
    backend="numba",
):
    """The same result as sphere_samples for a max_samples prefix, computed over a smaller box.

    With gamma the angle between a camera ray and the ray to the ball's centre, the incidence angle
    is i = asin(|c| sin(gamma) / r) and the sample's deviation from the direction to the camera is
    within gamma of 2 i. So every pixel outside the cone gamma <= gamma_R deviates by at least
    2 i(gamma_R) - gamma_R; if the max_samples-th sample inside deviates less, the prefix is exact.
    Otherwise (rare: many saturated pixels) return None and the caller does the full box.
    """
    dist = float(np.linalg.norm(centre_cam))
    x0, y0, x1, y1 = box
    # Rough count of grid pixels on the ball -> fraction q of the disc radius that holds max_samples.
    f = float(intr.camera_matrix[0, 0])
    disc_px = math.pi * (f * radius / math.sqrt(max(dist * dist - radius * radius, 1e-12))) ** 2 / (step * step)
    q = 1.2 * math.sqrt(max_samples / max(disc_px, 1.0)) + 0.05
    if q >= 0.9:
        return None
    sin_gamma_r = q * radius / dist
    gamma_r = math.asin(sin_gamma_r)
    small = sphere_bbox(centre_cam, dist * sin_gamma_r, intr)
    if small is None:
        return None
    small = (max(small[0], x0), max(small[1], y0), min(small[2], x1), min(small[3], y1))
    result = sphere_samples(
        frame,
        rot,
        centre_cam,
        radius,
        intr,
        small,
        step,
        cos_limit,
        to_camera,
        max_samples,
        reflectance,
        "centre",
        backend,
    )
    xs, last = result[0], result[4]
    bound = 2.0 * math.asin(min(q, 1.0)) - gamma_r
    if len(xs) < max_samples or last > bound:
        return None
    # Rejection counts then cover only the searched region; outside it every pixel was beyond the
    # prefix anyway, so nothing that could have been a sample went uncounted.
    return result
