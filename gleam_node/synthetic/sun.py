"""A physically sized sun added to an equirect HDRI: the hard outdoor case for tests and benchmarks.

The real sun is a disc 0.53 degrees across whose direct light is about as much as the whole sky's
on a clear day; most shared HDRIs store it blurred over a few pixels or clipped. ``add_sun``
puts a disc of a given angular diameter into a y-up (three.js equirectUv) image, each pixel
covered in part getting its covered fraction (8 x 8 points a pixel), with the radiance that makes
the disc hold ``energy_share`` of the result's integral of luminance x solid angle.
"""

from __future__ import annotations

import math

import numpy as np

from gleam_node.mapping import cubemap, lighting

_POINTS_PER_PIXEL_AXIS = 8


def add_sun(
    image: np.ndarray, direction_y_up, *, diameter_deg: float = 0.5, energy_share: float = 0.5, colour=(1.0, 0.95, 0.85)
) -> tuple[np.ndarray, float]:
    """(image with the sun, the sun's radiance): ``image`` (H, 2H, 3) float32 y-up equirect; the disc
    centred on ``direction_y_up`` (3,), holding ``energy_share`` in (0, 1) of the luminance integral."""
    img = np.array(image, dtype=np.float64)
    height, width = img.shape[:2]
    if width != 2 * height or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"add_sun: expected an (H, 2H, 3) equirect, got {img.shape}")
    if not (0.0 < energy_share < 1.0 and diameter_deg > 0):
        raise ValueError(f"add_sun: energy_share {energy_share} must be in (0, 1), diameter_deg {diameter_deg} > 0")
    sun = np.asarray(direction_y_up, dtype=np.float64)
    sun = sun / np.linalg.norm(sun)
    cos_r = math.cos(math.radians(diameter_deg / 2.0))
    # Pixels whose centre is within the disc's radius plus two pixel diagonals: the rest cannot touch it.
    centres = cubemap.equirect_directions(height, up="y")
    near = centres @ sun > math.cos(math.radians(diameter_deg / 2.0) + 4.0 * math.pi / height)
    rows, cols = np.nonzero(near)
    k = _POINTS_PER_PIXEL_AXIS
    sub = (np.arange(k) + 0.5) / k
    th = math.pi * (rows[:, None, None] + sub[None, :, None]) / height
    ph = 2.0 * math.pi * (cols[:, None, None] + sub[None, None, :]) / width - math.pi
    x, y, z = np.broadcast_arrays(np.sin(th) * np.cos(ph), np.cos(th), np.sin(th) * np.sin(ph))
    d = np.stack([x, y, z], axis=-1)  # (M, k, k, 3), three.js equirectUv's y-up frame
    covered = (d @ sun > cos_r).mean(axis=(1, 2))  # (M,) fraction of each pixel inside the disc
    row_sr = cubemap.equirect_pixel_solid_angles(height)
    colour = np.asarray(colour, dtype=np.float64)
    sky = float((lighting.luminance(img) * row_sr[:, None]).sum())
    disc = float((covered * row_sr[rows]).sum()) * float(lighting.luminance(colour))
    radiance = energy_share / (1.0 - energy_share) * sky / disc  # the disc's share of sky + disc
    img[rows, cols] += radiance * covered[:, None] * colour
    return img.astype(np.float32), float(radiance)
