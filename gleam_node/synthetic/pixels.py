"""Pixels that integrate light over their area, as a camera's do, for the synthetic scene's objects.

A ray through each pixel centre point-samples the environment. On a mirror ball a 5-degree sun is
only 2–3 pixels across, so centre rays catch anywhere from 0.82 to 1.04 times its energy (one frame
of the demo's rig, six azimuths) depending on where the pixel centres fall, and a static camera
keeps that phase for ever. A real sensor pixel averages the light over its area, so its image holds
the sun's energy whatever the phase (within 0.5 % here).

Every pixel first gets its centre ray (which also decides whether the ball covers it, so the
outline is the centre rays'); where a pixel and its 8 neighbours differ by more than
``EDGE_RATIO`` in luminance (light edges, the sun, the lamp) the pixel becomes the mean of
``FINE`` x ``FINE`` rays over its area. Smooth regions, most of the ball, cost one ray.

A curved mesh reflects far more of the sphere into one pixel than the ball does (the figurine's
pixels span 3-7 degrees, about the sun's size), so a light can fall between the centre rays and no
edge shows. Where the caller gives each pixel's footprint (``footprint_deg``), a pixel wider than
``WIDE_FOOTPRINT_DEG`` is averaged too, over enough rays to space them ``SUB_RAY_DEG`` apart.

Each ray is told the share of a pixel it stands for (1 for a centre ray, 1 / n^2 for the n x n
others), so an environment that can average itself over a ray's footprint (a cube map's mip levels,
``scene.CubemapEnvironment``) returns that average: a sun smaller than a pixel's reflection (a
physically sized 0.5-degree sun is a tenth of one on the demo's ball) is then in the pixel, as on a
sensor, instead of in no pixel at all when no centre ray happens to hit it.
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np

FINE = 4  # rays per pixel and axis where the light changes across a pixel
EDGE_RATIO = 1.5  # max / min luminance over a pixel's 3 x 3 neighbourhood above which it is averaged
WIDE_FOOTPRINT_DEG = 3.0  # a pixel whose reflection spans more is averaged even without an edge
SUB_RAY_DEG = 1.0  # ray spacing aimed at within such a pixel ...
MAX_FINE = 10  # ... with at most this many rays per axis

Shade = Callable[[np.ndarray, np.ndarray, float], tuple[np.ndarray, np.ndarray]]


def area_sampled(
    shade: Shade,
    x0: int,
    y0: int,
    x1: int,
    y1: int,
    edge_ratio: float | None = None,
    *,
    centre: tuple[np.ndarray, np.ndarray] | None = None,
    footprint_deg: np.ndarray | None = None,
    fine: int = FINE,
) -> tuple[np.ndarray, np.ndarray]:
    """(values (H, W, 3) float32, drawn (H, W) bool) over the pixel box [x0, x1) x [y0, y1).

    ``shade(px, py, area)`` gives (linear RGB (M, 3), hit (M,) bool) along the rays through continuous
    pixel positions (pixel (0, 0)'s centre at (0, 0)), each standing for ``area`` (a number or (M,))
    of a pixel (the footprint it may average over). A pixel is drawn when its centre ray hits; a refined
    pixel's value is the mean over its sub-rays that hit. ``edge_ratio`` overrides EDGE_RATIO
    (``inf``: centre rays only, point samples). ``centre``: the centre rays' (rgb (M, 3), hit (M,))
    when the caller has cast them already; ``footprint_deg`` (H, W): the angle each pixel's light
    spans (module docstring; ignored for point samples); ``fine``: rays per axis at an edge.
    """
    ratio = np.float32(EDGE_RATIO if edge_ratio is None else edge_ratio)
    h, w = y1 - y0, x1 - x0
    if centre is None:
        ys, xs = np.mgrid[y0:y1, x0:x1].astype(np.float64)
        centre = shade(xs.ravel(), ys.ravel(), 1.0)
    rgb, hit = centre
    values = rgb.reshape(h, w, 3).astype(np.float32, copy=True)
    drawn = hit.reshape(h, w)
    lum = values.mean(axis=2)
    kernel = np.ones((3, 3), np.uint8)
    hi = cv2.dilate(np.where(drawn, lum, 0.0).astype(np.float32), kernel)
    lo = cv2.erode(np.where(drawn, lum, np.float32(1e30)).astype(np.float32), kernel)
    lo = np.where(drawn, np.maximum(lo, np.float32(1e-6)), np.float32(np.inf))  # drawn: lo <= own lum
    rays = np.where(hi > ratio * lo, fine, 0)
    if footprint_deg is not None and np.isfinite(ratio):
        wide = drawn & (footprint_deg > WIDE_FOOTPRINT_DEG)
        n_wide = np.clip(np.ceil(footprint_deg / SUB_RAY_DEG), fine, MAX_FINE)
        rays = np.where(wide, np.maximum(rays, n_wide), rays).astype(np.int64)
    groups, pxs, pys = [], [], []
    for n in np.unique(rays[rays > 0]):  # all the refined pixels' rays in one shade() call
        ey, ex = np.nonzero(rays == n)
        o = (np.arange(n) + 0.5) / n - 0.5
        ox, oy = (g.ravel() for g in np.meshgrid(o, o))
        pxs.append(((ex + x0)[:, None] + ox[None, :]).ravel().astype(np.float64))
        pys.append(((ey + y0)[:, None] + oy[None, :]).ravel().astype(np.float64))
        groups.append((ey, ex, int(n)))
    if groups:
        areas = np.concatenate([np.full(ey.size * n * n, 1.0 / (n * n)) for ey, _, n in groups])
        frgb, fhit = shade(np.concatenate(pxs), np.concatenate(pys), areas)
        start = 0
        for ey, ex, n in groups:
            end = start + ey.size * n * n
            wts = fhit[start:end].reshape(-1, n * n, 1).astype(np.float32)
            mean = (frgb[start:end].reshape(-1, n * n, 3) * wts).sum(axis=1) / np.maximum(wts.sum(axis=1), 1.0)
            values[ey, ex] = mean
            start = end
    return values, drawn
