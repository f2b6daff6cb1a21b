"""Sphere targets: analytic camera-ray hits, reflection and the centre-first search over the ball's image."""

from __future__ import annotations

import math

import numpy as np

from gleam_node.sampling.samples import footprint_grid, order_centre_outward, sphere_bbox

def _sphere_hits(rays: np.ndarray, centre_cam: np.ndarray, radius: float):
    """Normals (N, 3) float64 at the nearest hits of unit rays from the origin; mask of rays that hit."""
    rays = rays.astype(np.float64, copy=False)
    b = rays @ centre_cam
    disc = b * b - (centre_cam @ centre_cam - radius * radius)
    hit = disc > 0.0
    t = b - np.sqrt(np.where(hit, disc, 0.0))
    hit &= t > 0.0
    normal = (rays * t[:, None] - centre_cam) * (1.0 / radius)
    return normal, hit


def sphere_samples(frame, rot, centre_cam, radius, intr, box, step, cos_limit, to_camera, max_samples):
    """(xs, ys, directions, rejected, deviation of the last kept sample in radians) over a box."""
    rejected: dict[str, int] = {}
    xs, ys = footprint_grid(box, step)
    # float64 rays: near the silhouette the hit point is sensitive to the ray's length
    rays = intr.pixel_rays(xs, ys, np.float64)
    normal, hit = _sphere_hits(rays, centre_cam, radius)
    cos_inc = -np.sum(rays * normal, axis=1)
    good = hit & (cos_inc >= cos_limit)
    n_grazing = int(np.count_nonzero(hit & ~good))
    if n_grazing:
        rejected["grazing"] = n_grazing
    xs, ys, rays, normal, cos_inc = xs[good], ys[good], rays[good], normal[good], cos_inc[good]
    refl_cam = rays + (2.0 * cos_inc)[:, None] * normal
    directions = (refl_cam @ rot).astype(np.float32)  # row vectors: R^T r
    if frame.saturated is not None:
        keep = ~frame.saturated[ys, xs]
        n_sat = int(keep.size - np.count_nonzero(keep))
        if n_sat:
            rejected["saturated"] = n_sat
            xs, ys, directions = xs[keep], ys[keep], directions[keep]
    order = order_centre_outward(directions, to_camera, xs, ys, max_samples)
    xs, ys, directions = xs[order], ys[order], directions[order]
    last = math.acos(float(np.clip(directions[-1] @ to_camera, -1.0, 1.0))) if len(order) else math.pi
    return xs, ys, directions, rejected, last


def sphere_centre_first(frame, rot, centre_cam, radius, intr, box, step, cos_limit, to_camera, max_samples):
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
    result = sphere_samples(frame, rot, centre_cam, radius, intr, small, step, cos_limit, to_camera, max_samples)
    xs, _, _, rejected, last = result
    bound = 2.0 * math.asin(min(q, 1.0)) - gamma_r
    if len(xs) < max_samples or last > bound:
        return None
    # Rejection counts then cover only the searched region; outside it every pixel was beyond the
    # prefix anyway, so nothing that could have been a sample went uncounted.
    return result
