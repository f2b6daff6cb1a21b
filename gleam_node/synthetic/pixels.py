"""Pixels that integrate light over their area, as a camera's do, for the synthetic scene's ball.

A ray through each pixel centre point-samples the environment. On a mirror ball a 5-degree sun is
only 2–3 pixels across, so centre rays catch anywhere from 0.82 to 1.04 times its energy (one frame
of the demo's rig, six azimuths) depending on where the pixel centres fall, and a static camera
keeps that phase for ever. A real sensor pixel averages the light over its area, so its image holds
the sun's energy whatever the phase (within 0.5 % here).

Every pixel first gets its centre ray (which also decides whether the ball covers it, so the
outline is the centre rays'); where a pixel and its 8 neighbours differ by more than
``EDGE_RATIO`` in luminance (light edges, the sun, the lamp) the pixel becomes the mean of
``FINE`` x ``FINE`` rays over its area. Smooth regions, most of the ball, cost one ray.

Each ray is told the share of a pixel it stands for (1 for a centre ray, 1 / FINE^2 for the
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

Shade = Callable[[np.ndarray, np.ndarray, float], tuple[np.ndarray, np.ndarray]]


def area_sampled(shade: Shade, x0: int, y0: int, x1: int, y1: int,
                 edge_ratio: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(values (H, W, 3) float32, drawn (H, W) bool) over the pixel box [x0, x1) x [y0, y1).

    ``shade(px, py, area)`` gives (linear RGB (M, 3), hit (M,) bool) along the rays through continuous
    pixel positions (pixel (0, 0)'s centre at (0, 0)), each standing for ``area`` of a pixel (the
    footprint it may average over). A pixel is drawn when its centre ray hits; a refined
    pixel's value is the mean over its sub-rays that hit. ``edge_ratio`` overrides EDGE_RATIO
    (``inf``: centre rays only, point samples).
    """
    ratio = np.float32(EDGE_RATIO if edge_ratio is None else edge_ratio)
    h, w = y1 - y0, x1 - x0
    ys, xs = np.mgrid[y0:y1, x0:x1].astype(np.float64)
    rgb, hit = shade(xs.ravel(), ys.ravel(), 1.0)
    values = rgb.reshape(h, w, 3).astype(np.float32, copy=True)
    drawn = hit.reshape(h, w)
    lum = values.mean(axis=2)
    kernel = np.ones((3, 3), np.uint8)
    hi = cv2.dilate(np.where(drawn, lum, 0.0).astype(np.float32), kernel)
    lo = cv2.erode(np.where(drawn, lum, np.float32(1e30)).astype(np.float32), kernel)
    lo = np.where(drawn, np.maximum(lo, np.float32(1e-6)), np.float32(np.inf))  # drawn: lo <= own lum
    edge = hi > ratio * lo
    if np.any(edge):
        ey, ex = np.nonzero(edge)
        o = (np.arange(FINE) + 0.5) / FINE - 0.5
        ox, oy = (g.ravel() for g in np.meshgrid(o, o))
        px = ((ex + x0)[:, None] + ox[None, :]).ravel().astype(np.float64)
        py = ((ey + y0)[:, None] + oy[None, :]).ravel().astype(np.float64)
        frgb, fhit = shade(px, py, 1.0 / (FINE * FINE))
        wts = fhit.reshape(-1, FINE * FINE, 1).astype(np.float32)
        mean = (frgb.reshape(-1, FINE * FINE, 3) * wts).sum(axis=1) / np.maximum(wts.sum(axis=1), 1.0)
        values[ey, ex] = mean
    return values, drawn
