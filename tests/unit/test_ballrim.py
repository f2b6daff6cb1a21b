"""The found ball's rim at full resolution: candidate steps per ray, and the outline most rays agree with."""

from __future__ import annotations

import math

import cv2
import numpy as np

from gleam_node.pose import ballrim

SIZE = 220
CX, CY, R = 109.3, 112.6, 80.0


def _disc(inside: float, outside: float, blur_px: float = 0.8) -> np.ndarray:
    """A disc of linear luminance ``inside`` on ``outside``, anti-aliased (8x supersampled), blurred."""
    ss = 8
    yy, xx = np.mgrid[0 : SIZE * ss, 0 : SIZE * ss]
    x = (xx + 0.5) / ss - 0.5
    y = (yy + 0.5) / ss - 0.5
    fine = np.where(np.hypot(x - CX, y - CY) <= R, inside, outside).astype(np.float32)
    img = cv2.resize(fine, (SIZE, SIZE), interpolation=cv2.INTER_AREA)
    return cv2.GaussianBlur(img, (0, 0), blur_px)


def _candidates(lum: np.ndarray, x: float, y: float, r: float, band: float, n_rays: int = 180):
    logl = np.log(lum + 1e-4).astype(np.float32)
    return ballrim.rim_candidates(lum, logl, x, y, lambda a: np.full_like(a, r), band * r, n_rays)


def test_candidates_sit_near_the_half_level_of_a_blurred_step():
    # A dark ball on a bright wall, blurred as a lens and JPEG do: in log luminance the step's
    # derivative peaks on the dark side; the linear half level about it is within a fraction of a
    # pixel of the edge (the polish, ballfinder._polish, places the rim exactly).
    lum = _disc(0.02, 1.0, blur_px=0.8)
    cands = _candidates(lum, CX + 1.0, CY - 0.5, R + 1.5, 0.06)
    best = np.argmax(cands.steps, axis=1)
    pts = cands.points[np.arange(len(best)), best]
    dist = np.hypot(pts[:, 0] - CX, pts[:, 1] - CY) - R
    assert np.all(np.isfinite(dist))
    assert abs(float(np.median(dist))) < 0.5 and float(np.std(dist)) < 0.2, (np.median(dist), np.std(dist))


def test_consensus_ignores_a_strong_reflected_arc_where_the_rim_shows_no_step():
    # Over the top third of the rim the ball reflects what is right behind it (no step), and a bright
    # reflection ends 6 % of r inside: the strongest step on those rays, and a circle fitted to the
    # strongest step per ray sags. The outline most rays agree with is the silhouette.
    lum = _disc(0.2, 0.2, blur_px=0.7)
    yy, xx = np.mgrid[0:SIZE, 0:SIZE]
    ang = np.arctan2(yy - CY, xx - CX)
    rad = np.hypot(xx - CX, yy - CY)
    top = (ang > -2.6) & (ang < -0.55)
    lum = np.where((rad <= R) & ~top, 0.9, lum)  # the rim shows elsewhere
    lum = np.where(top & (rad <= 0.94 * R), 3.0, lum)  # the sky reflected inside the invisible rim
    lum = cv2.GaussianBlur(lum.astype(np.float32), (0, 0), 0.7)
    rng = np.random.default_rng(3)
    lum = np.clip(lum * np.exp(rng.normal(0.0, 0.01, lum.shape)), 1e-4, None).astype(np.float32)
    start = (CX + 2.0, CY + 4.0, 0.97 * R)  # the search's circle, pulled down by the arc
    cands = _candidates(lum, *start, band=0.09)
    strongest = cands.points[np.arange(cands.steps.shape[0]), np.argmax(cands.steps, axis=1)]
    ok = np.isfinite(strongest[:, 0])
    naive = _kasa(strongest[ok])
    assert math.hypot(naive[0] - CX, naive[1] - CY) > 1.5  # the trap is real
    out = ballrim.rim_consensus(cands, *start, max_shift=0.09)
    assert out is not None and out.rays_agreeing > 0.5
    fx, fy, fr = _kasa(out.inliers)
    assert math.hypot(fx - CX, fy - CY) < 0.4 and abs(fr - R) < 0.4, (fx, fy, fr)


def test_no_consensus_on_a_flat_wall():
    rng = np.random.default_rng(5)
    lum = np.clip(0.3 * np.exp(rng.normal(0.0, 0.005, (SIZE, SIZE))), 1e-4, None).astype(np.float32)
    cands = _candidates(lum, CX, CY, R, 0.09)
    assert ballrim.rim_consensus(cands, CX, CY, R, max_shift=0.09) is None


def _kasa(pts: np.ndarray) -> tuple[float, float, float]:
    x, y = pts[:, 0], pts[:, 1]
    sol, *_ = np.linalg.lstsq(np.stack([x, y, np.ones_like(x)], axis=1), x * x + y * y, rcond=None)
    cx, cy = sol[0] / 2, sol[1] / 2
    return float(cx), float(cy), float(math.sqrt(sol[2] + cx * cx + cy * cy))
