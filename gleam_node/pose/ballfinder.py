"""Find a chrome ball's image circle in a photo: candidates, sub-pixel silhouette fit, mirror-ball score.

Plain Hough circles pick TVs, plates and bricks, so every candidate is checked against what a
mirror ball looks like:

1. **Candidates** from ``cv2.HoughCircles`` (gradient and the stricter "ALT" variant) and from
   circles fitted to Canny contours, on a display-referred grey image at most ``SEARCH_MAX_PX``
   wide, plus one circle filling the frame (a crop of a ball).
2. **Refinement**: along ``n`` rays from the candidate's centre the radial luminance profile is read
   (bilinear, quarter-pixel steps); the silhouette edge on each ray is the steepest step of log
   luminance near the circle, located to sub-pixel on the *linear* profile (the half-way point of a
   blurred step is the edge; on sRGB or log values it would shift towards the dark side). A robust
   (Tukey-weighted) geometric circle fit to those points follows, three times with a narrowing band.
3. **Score** in [0, 1], the product of
   - ``coverage``: the fraction of the rim (inside the frame) with a real edge on the fitted circle
     (a strong *closed* edge; a textured patch or an arc of a larger shape has gaps);
   - ``compression``: a mirror ball squeezes the world radially near its rim (a pixel at normalised
     radius 0.85 spans about three times more angle radially than tangentially), so there the
     radial gradients of log luminance dominate the tangential ones; a printed disc or a textured
     plate shows no preference, a flat disc no gradients at all;
   - ``texture``: the disc is not one flat colour (a reflected world has contrast).

``find_ball`` returns the best ``BallCircle`` or raises ``BallNotFound`` naming the best candidate
and its score. ``BallTracker`` refines the last circle first in live runs, and searches the whole
frame only when the tracked circle stops looking like a ball. ``check_target_outline`` scores the
same silhouette edge where a marker target's sphere projects (a misplaced ``[object]`` has none).

Coordinates: pixels, the centre of pixel (0, 0) at (0, 0), x right, y down.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from gleam_node.pose.target import SphereObject

log = logging.getLogger(__name__)

SEARCH_MAX_PX = 800  # candidate search size (refinement always runs at full resolution)
MIN_RADIUS_PX = 8.0
MIN_SCORE = 0.4  # below: "no convincing ball"
OUTLINE_MIN_SCORE = 0.3  # a marker target whose projected outline has less edge support is warned about
TRACK_MIN_SCORE = 0.35  # a tracked circle is kept while it scores at least this
MAX_CANDIDATES = 32
MIN_INSIDE_FRACTION = 0.6  # of the rim inside the frame
OUTERMOST_FRACTION = 0.15
COARSE_OUTERMOST_FRACTION = 1.0
PASSES_PER_BAND = 5
POLISH_STEP = 0.02
COARSE_BANDS = (0.2, 0.08)
FULL_FITS = 10
DETAIL_MEDIAN = 0.03  # median fine detail / mean (display values) of a disc that counts as fully detailed
HALF_LEVEL_MIN_STEP = 0.08
HALF_LEVEL_OUTSIDE_PX = (1.25, 2.75)  # the background reference, beyond the expected outline  # log luminance change that counts as leaving the background


class BallNotFound(Exception):
    """No circle in the image looks like a mirror ball (the message names the best candidate)."""


@dataclass(frozen=True, eq=False)
class BallCircle:
    """A ball's image circle (x, y centre, r radius; pixels) and how much it looks like a mirror ball.

    edge_points: (N, 2) float64 sub-pixel silhouette points the circle was fitted to (None if the
    circle was given). details: the score's parts and the search's counts.
    """

    x: float
    y: float
    r: float
    score: float
    how: str  # "auto", "given" or "tracked"
    edge_points: np.ndarray | None = None
    details: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"x": round(self.x, 3), "y": round(self.y, 3), "r": round(self.r, 3), "score": round(self.score, 4),
                "how": self.how, **{k: (round(v, 4) if isinstance(v, float) else v) for k, v in self.details.items()}}

    def describe(self) -> str:
        return f"({self.x:.1f}, {self.y:.1f}) r {self.r:.1f} px, score {self.score:.2f}"


def parse_ball_spec(text: str) -> tuple[float, float, float] | None:
    """``"auto"`` -> None; ``"X,Y,R"`` (pixels) -> (x, y, r); ValueError naming --ball otherwise."""
    t = str(text).strip().lower()
    if t == "auto":
        return None
    parts = [p.strip() for p in t.split(",")]
    try:
        x, y, r = (float(p) for p in parts)
    except ValueError:
        raise ValueError(f"--ball {text!r}: expected auto or X,Y,R in pixels, e.g. 640,360,80") from None
    if not all(math.isfinite(v) for v in (x, y, r)) or r <= 0:
        raise ValueError(f"--ball {text!r}: X, Y must be finite and R > 0")
    return x, y, r


# --- images ---------------------------------------------------------------------------------------


def luminance(image: np.ndarray) -> np.ndarray:
    """Linear luminance (H, W) float32 of a linear RGB (H, W, 3) or grey (H, W) image."""
    img = np.asarray(image, dtype=np.float32)
    if img.ndim == 2:
        return np.ascontiguousarray(img)
    return np.ascontiguousarray(img[..., 0] * 0.2126 + img[..., 1] * 0.7152 + img[..., 2] * 0.0722, dtype=np.float32)


def _log_luminance(lum: np.ndarray) -> np.ndarray:
    floor = max(float(np.percentile(lum[:: max(1, lum.shape[0] // 128), :: max(1, lum.shape[1] // 128)], 50)) * 1e-3, 1e-6)
    return np.log(lum + floor).astype(np.float32)


def _search_greys(lum: np.ndarray) -> tuple[list[np.ndarray], float]:
    """Display-referred greys uint8 at most SEARCH_MAX_PX wide, and their scale: a photo-like one
    (gamma 1/2.2 up to the 99.5th percentile) and a log one (1st-99th percentile) that still shows
    edges in the shadows and highlights of HDR input."""
    h, w = lum.shape
    scale = min(1.0, SEARCH_MAX_PX / max(h, w))
    small = cv2.resize(lum, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) if scale < 1.0 else lum
    top = max(float(np.percentile(small, 99.5)), 1e-9)
    photo = (np.clip(small / top, 0.0, 1.0) ** (1 / 2.2) * 255.0).astype(np.uint8)
    logl = _log_luminance(small)
    lo, hi = np.percentile(logl, [1, 99])
    logg = np.clip((logl - lo) * (255.0 / max(hi - lo, 1e-6)), 0, 255).astype(np.uint8)
    return [photo, logg], scale


# --- candidates -----------------------------------------------------------------------------------


def _candidates(lum: np.ndarray, min_radius_px: float) -> list[tuple[float, float, float]]:
    """Candidate circles (x, y, r) in full-resolution pixels, best guesses first, de-duplicated."""
    greys, scale = _search_greys(lum)
    h, w = greys[0].shape
    blurs = [cv2.GaussianBlur(g, (5, 5), 1.2) for g in greys]
    min_r = max(4, int(min_radius_px * scale))
    max_r = int(0.55 * min(h, w))
    found: list[tuple[float, float, float]] = []
    for k, blur in enumerate(blurs):
        for method, dp, p1, p2 in ((cv2.HOUGH_GRADIENT_ALT, 1.5, 150, 0.6), (cv2.HOUGH_GRADIENT, 1.2, 120, 22)):
            if k > 0 and method == cv2.HOUGH_GRADIENT:
                continue  # the slower detector only on the photo-like grey
            circles = cv2.HoughCircles(blur, method, dp=dp, minDist=max(min_r, 6), param1=p1, param2=p2,
                                       minRadius=min_r, maxRadius=max_r)
            if circles is not None:
                found.extend((float(c[0]), float(c[1]), float(c[2])) for c in circles.reshape(-1, 3)[:MAX_CANDIDATES // 3])
    blur = blurs[0]
    edges = cv2.Canny(blur, 40, 120)
    contours, _ = cv2.findContours(edges, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    fits = []
    for c in contours:
        if len(c) < 24:
            continue
        pts = c.reshape(-1, 2).astype(np.float64)
        x, y, r = kasa_circle_fit(pts)
        if not (min_r <= r <= max_r) or not math.isfinite(x):
            continue
        resid = np.abs(np.hypot(pts[:, 0] - x, pts[:, 1] - y) - r)
        if np.median(resid) > max(1.0, 0.05 * r):
            continue
        ang = np.arctan2(pts[:, 1] - y, pts[:, 0] - x)
        extent = np.count_nonzero(np.histogram(ang, bins=24, range=(-math.pi, math.pi))[0]) / 24.0
        if extent >= 0.4:
            fits.append((extent * r, (x, y, r)))
    fits.sort(key=lambda t: -t[0])
    found.extend(f[1] for f in fits[:MAX_CANDIDATES // 2])
    full = [((w - 1) / 2.0, (h - 1) / 2.0, 0.48 * min(h, w))]  # a crop of a ball
    out: list[tuple[float, float, float]] = []
    for x, y, r in full + found:
        x, y, r = (x + 0.5) / scale - 0.5, (y + 0.5) / scale - 0.5, r / scale
        if any(math.hypot(x - a, y - b) < 0.2 * max(r, c) and abs(r - c) < 0.2 * max(r, c) for a, b, c in out):
            continue
        out.append((x, y, r))
    return out[: MAX_CANDIDATES + 1]


def kasa_circle_fit(pts: np.ndarray) -> tuple[float, float, float]:
    """Algebraic (Kasa) circle fit (x, y, r) of points (N, 2); NaNs when degenerate."""
    x, y = pts[:, 0], pts[:, 1]
    a = np.stack([x, y, np.ones_like(x)], axis=1)
    b = x * x + y * y
    try:
        sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    except np.linalg.LinAlgError:
        return math.nan, math.nan, math.nan
    cx, cy = sol[0] / 2.0, sol[1] / 2.0
    r2 = sol[2] + cx * cx + cy * cy
    return float(cx), float(cy), float(math.sqrt(r2)) if r2 > 0 else math.nan


# --- refinement -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Shape:
    """The silhouette: an ellipse (centre x, y; semi-axes a, b; angle phi of a, radians). A sphere
    seen in perspective off the optical axis is an ellipse stretched towards the image edge."""

    x: float
    y: float
    a: float
    b: float
    phi: float = 0.0

    @property
    def r(self) -> float:
        return 0.5 * (self.a + self.b)

    def radius_at(self, ang: np.ndarray) -> np.ndarray:
        c, s = np.cos(ang - self.phi), np.sin(ang - self.phi)
        return 1.0 / np.sqrt((c / self.a) ** 2 + (s / self.b) ** 2)

    def residuals(self, pts: np.ndarray) -> np.ndarray:
        """Approximate signed distances (N,) px of points (N, 2) from the ellipse (outside > 0)."""
        dx, dy = pts[:, 0] - self.x, pts[:, 1] - self.y
        return np.hypot(dx, dy) - self.radius_at(np.arctan2(dy, dx))


@dataclass
class _Edges:
    points: np.ndarray  # (K, 2) edge point per ray (NaN where none)
    steps: np.ndarray  # (K,) |log-luminance step| across the edge
    inside: np.ndarray  # (K,) bool: the ray's search band lies in the image


def _half_level_edges(lin: np.ndarray, lg: np.ndarray, off: np.ndarray, tt: np.ndarray, band_px: float,
                      fallback: np.ndarray) -> np.ndarray:
    """Edges (K,) as the outermost crossing, coming in from the background, of the linear level half-way
    between the background (just outside the band) and the ball one pixel inside the first visible
    change. Unlike the steepest step, this does not jump to a reflected edge a pixel inside the rim
    when the rim itself is faint (a mirror's rim reflects what is right behind the ball)."""
    step = off[1] - off[0]
    n_rays, n_t = lin.shape
    outside = (off > HALF_LEVEL_OUTSIDE_PX[0]) & (off <= HALF_LEVEL_OUTSIDE_PX[1])
    l_out = np.median(lg[:, outside], axis=1)
    b_out = np.median(lin[:, outside], axis=1)
    seen = (np.abs(lg - l_out[:, None]) >= HALF_LEVEL_MIN_STEP) & ((off >= -band_px) & (off <= HALF_LEVEL_OUTSIDE_PX[0]))[None, :]
    has = seen.any(axis=1)
    i1 = n_t - 1 - np.argmax(seen[:, ::-1], axis=1)  # outermost visible change
    rows = np.arange(n_rays)
    i_in = np.clip(i1 - int(round(1.0 / step)), 0, n_t - 1)
    level = 0.5 * (b_out + lin[rows, i_in])
    sign = lin - level[:, None]
    cross = (np.sign(sign[:, :-1]) != np.sign(sign[:, 1:]))
    j = np.arange(n_t - 1)[None, :]
    cross &= (j >= i_in[:, None]) & (j <= np.minimum(i1 + int(round(0.5 / step)), n_t - 2)[:, None])
    has &= cross.any(axis=1)
    k = n_t - 2 - np.argmax(cross[:, ::-1], axis=1)
    s0, s1 = sign[rows, k], sign[rows, k + 1]
    frac = np.clip(s0 / np.where(s0 - s1 != 0, s0 - s1, 1.0), 0.0, 1.0)
    te = tt[rows, k] + frac * step
    return np.where(has, te, fallback)


def _ray_edges(lum: np.ndarray, logl: np.ndarray, shape: _Shape, band_px: float, n_rays: int, *,
               half_level: bool = False) -> _Edges:
    """The silhouette edge on each of ``n_rays`` rays within ``band_px`` of the expected outline.

    On a mirror ball the world is squeezed just inside the rim, so the steepest step on a ray is
    often a reflected edge a pixel or two inside; the silhouette is the *outermost* strong step.
    """
    h, w = lum.shape
    ang = (np.arange(n_rays) + 0.5) * (2 * math.pi / n_rays)
    expect = shape.radius_at(ang)
    step = 0.25
    off = np.arange(-band_px - 4.0, band_px + 4.0 + 1e-9, step, dtype=np.float64)
    tt = np.maximum(expect[:, None] + off[None, :], 0.5)
    cos, sin = np.cos(ang)[:, None], np.sin(ang)[:, None]
    mx = (shape.x + tt * cos).astype(np.float32)
    my = (shape.y + tt * sin).astype(np.float32)
    inside_px = (mx >= 0) & (mx <= w - 1) & (my >= 0) & (my <= h - 1)
    lin = cv2.remap(lum, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
    lg = cv2.remap(logl, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
    # Smooth a little (sigma 0.5 px) before differentiating: JPEG noise and aliasing.
    k = np.exp(-0.5 * (np.arange(-4, 5) * step / 0.5) ** 2)
    kern = (k / k.sum()).reshape(1, -1)
    lg_s = cv2.filter2D(lg, cv2.CV_64F, kern, borderType=cv2.BORDER_REPLICATE)
    lin_s = cv2.filter2D(lin, cv2.CV_64F, kern, borderType=cv2.BORDER_REPLICATE)
    dlog = np.abs(np.gradient(lg_s, axis=1))
    dlin = np.abs(np.gradient(lin_s, axis=1))
    in_band = np.abs(off) <= band_px
    dlog[:, ~in_band] = 0.0
    n_t = len(off)
    rows = np.arange(n_rays)
    # Coarse passes: the steepest step of log luminance (smoothed over neighbouring rays). Fine
    # passes: the outermost local maximum that reaches OUTERMOST_FRACTION of it, then the half level.
    dlog = (dlog + np.roll(dlog, 1, axis=0) + np.roll(dlog, -1, axis=0)) / 3.0
    local_max = np.zeros_like(dlog, dtype=bool)
    local_max[:, 1:-1] = (dlog[:, 1:-1] >= dlog[:, :-2]) & (dlog[:, 1:-1] >= dlog[:, 2:])
    fraction = OUTERMOST_FRACTION if half_level else COARSE_OUTERMOST_FRACTION
    strong = local_max & (dlog >= fraction * dlog.max(axis=1, keepdims=True)) & (dlog > 0.02 * step)
    peak = np.where(strong.any(axis=1), n_t - 1 - np.argmax(strong[:, ::-1], axis=1), np.argmax(dlog, axis=1))
    # Sub-pixel: the steepest *linear* slope within 0.75 px of the log peak, then a parabola.
    win = int(round(0.75 / step))
    idx = np.clip(peak[:, None] + np.arange(-win, win + 1)[None, :], 1, n_t - 2)
    best = idx[rows, np.argmax(dlin[rows[:, None], idx], axis=1)]
    y0, y1, y2 = dlin[rows, best - 1], dlin[rows, best], dlin[rows, best + 1]
    denom = y0 - 2 * y1 + y2
    safe = np.where(np.abs(denom) > 1e-12, denom, 1.0)
    frac = np.clip(np.where(np.abs(denom) > 1e-12, 0.5 * (y0 - y2) / safe, 0.0), -0.5, 0.5)
    te = tt[rows, best] + frac * step
    if half_level:
        te = _half_level_edges(lin_s, lg_s, off, tt, band_px, te)
    # Step height in log luminance: mean 1-3 px inside minus 1-3 px outside the edge.
    inner = (tt >= te[:, None] - 3.0) & (tt <= te[:, None] - 1.0)
    outer = (tt >= te[:, None] + 1.0) & (tt <= te[:, None] + 3.0)
    mean_in = np.sum(lg * inner, axis=1) / np.maximum(inner.sum(axis=1), 1)
    mean_out = np.sum(lg * outer, axis=1) / np.maximum(outer.sum(axis=1), 1)
    steps = np.abs(mean_in - mean_out)
    lo_i = int(np.searchsorted(off, -band_px))
    hi_i = min(int(np.searchsorted(off, band_px)), n_t - 1)
    band_inside = inside_px[:, lo_i] & inside_px[:, hi_i]
    pts = np.stack([shape.x + te * cos[:, 0], shape.y + te * sin[:, 0]], axis=1)
    pts[~band_inside] = np.nan
    return _Edges(pts, np.where(band_inside, steps, 0.0), band_inside)


def _tukey(res: np.ndarray, weights: np.ndarray) -> np.ndarray:
    scale = max(0.3, 1.4826 * float(np.median(np.abs(res))))
    u = res / (4.685 * scale)
    return weights * np.where(np.abs(u) < 1, (1 - u * u) ** 2, 0.0)


def _robust_circle_fit(pts: np.ndarray, shape: _Shape, weights: np.ndarray) -> _Shape:
    """Geometric circle fit (Gauss-Newton, Tukey weights) from a start."""
    p = np.array([shape.x, shape.y, shape.r], dtype=np.float64)
    for _ in range(8):
        dx, dy = pts[:, 0] - p[0], pts[:, 1] - p[1]
        dist = np.maximum(np.hypot(dx, dy), 1e-9)
        res = dist - p[2]
        wt = _tukey(res, weights)
        if np.count_nonzero(wt) < 6:
            break
        jac = np.stack([-dx / dist, -dy / dist, -np.ones_like(dist)], axis=1)
        jw = jac * wt[:, None]
        try:
            delta = np.linalg.solve(jw.T @ jac + 1e-9 * np.eye(3), -(jw.T @ res))
        except np.linalg.LinAlgError:
            break
        p += delta
        if np.max(np.abs(delta)) < 1e-4:
            break
    return _Shape(float(p[0]), float(p[1]), float(p[2]), float(p[2]))


def _unit_rays(pts: np.ndarray, intr) -> np.ndarray:
    uv = intr.undistort_points(pts)
    rays = np.concatenate([uv, np.ones((uv.shape[0], 1))], axis=1)
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def _robust_cone_fit(pts: np.ndarray, intr, weights: np.ndarray) -> tuple[np.ndarray, float] | None:
    """(unit axis, half angle) of the cone of camera rays through silhouette points (N, 2), Tukey-weighted.

    A sphere's silhouette is exactly such a cone: a . v = cos b is linear in a / cos b.
    """
    rays = _unit_rays(pts, intr)
    f = float(intr.camera_matrix[0, 0])
    wt = np.asarray(weights, dtype=np.float64)
    axis, half = None, None
    for _ in range(6):
        sw = np.sqrt(wt)
        try:
            sol, *_ = np.linalg.lstsq(rays * sw[:, None], sw, rcond=None)
        except np.linalg.LinAlgError:
            return None
        norm = float(np.linalg.norm(sol))
        if not np.isfinite(norm) or norm <= 1.0 or sol[2] <= 0:
            return None
        axis, half = sol / norm, math.acos(1.0 / norm)
        # Residuals in pixels (angle off the cone times the focal length).
        res = (np.arccos(np.clip(rays @ axis, -1.0, 1.0)) - half) * f
        wt = _tukey(res, weights)
        if np.count_nonzero(wt) < 6:
            return None
    return axis, half


def cone_outline(axis: np.ndarray, half_angle: float, intr, n: int = 180) -> np.ndarray:
    """(n, 2) image points of the silhouette of the cone (unit axis, half angle) through ``intr``."""
    ref = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(axis, ref)
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    ang = np.arange(n) * (2 * math.pi / n)
    rim = math.cos(half_angle) * axis + math.sin(half_angle) * (np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * v)
    if intr.has_distortion:
        pts, _ = cv2.projectPoints(rim.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), intr.camera_matrix, intr.dist_coeffs)
        return pts.reshape(-1, 2)
    p = rim @ intr.camera_matrix.T
    return p[:, :2] / p[:, 2:]


def _cone_shape(pts: np.ndarray, intr, shape: _Shape, weights: np.ndarray) -> _Shape:
    """The outline of the best cone through the points, as the ellipse it projects to."""
    cone = _robust_cone_fit(pts, intr, weights)
    if cone is None:
        return shape
    outline = cone_outline(*cone, intr).astype(np.float32)
    (cx, cy), (d1, d2), ang = cv2.fitEllipseDirect(outline)
    if not (np.isfinite(d1) and np.isfinite(d2) and min(d1, d2) > 4.0):
        return shape
    return _Shape(float(cx), float(cy), d1 / 2.0, d2 / 2.0, math.radians(float(ang)))


def _n_rays(r: float) -> int:
    return int(np.clip(2 * math.pi * r / 1.5, 48, 720))


def _refine(lum: np.ndarray, logl: np.ndarray, shape: _Shape, bands: tuple[float, ...], intr=None) -> tuple[_Shape, _Edges, np.ndarray]:
    """Fit the silhouette near ``shape``: each pass searches ``band * r`` (at least 2.5 px) around the
    current outline, so clutter further away is ignored. A circle first; then, with intrinsics, the
    exact outline of a sphere in perspective (a cone of rays, an ellipse off the optical axis);
    without, a circle (the crop of a ball, seen near-orthographically)."""
    start = shape
    for k, band in enumerate(bands):
        # Each band is repeated until the outline stops moving (an edge outside the band's reach
        # is approached a band at a time).
        for _ in range(PASSES_PER_BAND if band <= 0.05 else 1):
            band_px = max(2.5, band * shape.r)
            edges = _ray_edges(lum, logl, shape, band_px, _n_rays(shape.r), half_level=band <= 0.05)
            ok = np.isfinite(edges.points[:, 0]) & (edges.steps > 0.02)
            if np.count_nonzero(ok) < 12:
                return shape, edges, shape.residuals(edges.points)
            wts = np.minimum(edges.steps[ok], 1.0)
            new = _robust_circle_fit(edges.points[ok], shape, wts)
            if k > 0 and intr is not None:
                new = _cone_shape(edges.points[ok], intr, new, wts)
            if not (math.isfinite(new.x) and new.r > 2.0) or math.hypot(new.x - start.x, new.y - start.y) > 0.5 * start.r \
                    or abs(new.r - start.r) > 0.5 * start.r:
                return shape, edges, shape.residuals(edges.points)
            moved = max(math.hypot(new.x - shape.x, new.y - shape.y), abs(new.a - shape.a), abs(new.b - shape.b))
            shape = new
            if moved < 0.05:
                break
    edges = _ray_edges(lum, logl, shape, max(2.5, bands[-1] * shape.r), _n_rays(shape.r), half_level=True)
    return shape, edges, shape.residuals(edges.points)


def refine_circle(lum: np.ndarray, x: float, y: float, r: float, *, logl: np.ndarray | None = None,
                  bands: tuple[float, ...] = (0.2, 0.08, 0.04, 0.03), intrinsics=None):
    """Fit the silhouette near circle (x, y, r) of linear luminance ``lum`` (H, W).

    Returns (shape, the last rays' edges, residuals (K,) px).
    """
    if logl is None:
        logl = _log_luminance(lum)
    if intrinsics is not None:
        intrinsics = intrinsics.for_size(lum.shape[1], lum.shape[0])
    return _refine(lum, logl, _Shape(x, y, r, r), bands, intrinsics)


# --- score ----------------------------------------------------------------------------------------


def score_circle(lum: np.ndarray, shape: _Shape, edges: _Edges, residuals: np.ndarray, *,
                 logl: np.ndarray | None = None) -> tuple[float, dict]:
    """Mirror-ball score in [0, 1] of a fitted outline and its parts (module docstring)."""
    if logl is None:
        logl = _log_luminance(lum)
    h, w = lum.shape
    x, y, r = shape.x, shape.y, shape.r
    n_inside = int(np.count_nonzero(edges.inside))
    inside_fraction = n_inside / max(len(edges.inside), 1)
    good = _on_outline(shape, edges, residuals)
    coverage = float(np.count_nonzero(good)) / max(n_inside, 1)
    if inside_fraction < MIN_INSIDE_FRACTION:
        coverage *= inside_fraction / MIN_INSIDE_FRACTION
    # Fine detail (log luminance minus a blur at r / 16) in the disc: a mirror reflects the world
    # sharply, a matte or painted ball is smooth. Its gradients near the rim: radial vs tangential.
    x0, x1 = max(int(x - r) - 2, 0), min(int(x + r) + 3, w)
    y0, y1 = max(int(y - r) - 2, 0), min(int(y + r) + 3, h)
    compression = texture = detail = 0.0
    if x1 - x0 > 4 and y1 - y0 > 4:
        patch = logl[y0:y1, x0:x1]
        yy, xx = np.mgrid[y0:y1, x0:x1]
        dx, dy = xx - x, yy - y
        dist = np.maximum(np.hypot(dx, dy), 1e-9)
        rho = dist / shape.radius_at(np.arctan2(dy, dx))
        # Blur inside the disc only (normalised convolution), so the silhouette is no "detail".
        sigma = max(1.0, r / 16.0)
        inner = (rho < 0.92).astype(np.float32)
        # Normalised convolution is biased within ~2.5 sigma of its mask's edge (by the local
        # gradient: a shaded matte ball would look detailed there), so judge only further in.
        judged = 0.92 - 2.5 * sigma / max(r, 1e-9)
        norm = np.maximum(cv2.GaussianBlur(inner, (0, 0), sigma), 1e-6)
        fine = patch - cv2.GaussianBlur(patch * inner, (0, 0), sigma) / norm
        # Detail is judged on display-like values (a gamma of 1/2.2), where the dark side of a matte
        # ball is as smooth as it looks; log values would turn its shadow into "detail".
        gamma = np.power(np.maximum(lum[y0:y1, x0:x1], 0.0), 1 / 2.2)
        gamma_fine = gamma - cv2.GaussianBlur(gamma * inner, (0, 0), sigma) / norm
        gx = cv2.Sobel(fine, cv2.CV_32F, 1, 0, ksize=3)
        gy = cv2.Sobel(fine, cv2.CV_32F, 0, 1, ksize=3)
        # Away from the rim: a ring or a rim highlight is not the reflected world.
        ring = (rho > 0.5) & (rho < judged)
        disc = rho < judged
        if np.count_nonzero(ring) > 20:
            ux, uy = dx[ring] / dist[ring], dy[ring] / dist[ring]
            grad_r = gx[ring] * ux + gy[ring] * uy
            grad_t = -gx[ring] * uy + gy[ring] * ux
            er, et = float(np.sum(grad_r * grad_r)), float(np.sum(grad_t * grad_t))
            ratio = er / max(er + et, 1e-12)
            # Isotropic texture gives 0.5; a mirror ball ~0.75-0.9 there.
            compression = float(np.clip((ratio - 0.5) / 0.2, 0.0, 1.0))
            texture = float(np.clip(float(np.std(patch[disc])) / 0.25, 0.0, 1.0))
            # The median, not the spread: a matte ball's one sharp terminator is no reflected world.
            detail = float(np.clip(float(np.median(np.abs(gamma_fine[disc]))) / max(float(np.mean(gamma[disc])), 1e-9)
                                   / DETAIL_MEDIAN, 0.0, 1.0))
    score = coverage * (0.3 + 0.7 * compression) * (0.2 + 0.8 * texture) * (0.25 + 0.75 * detail)
    details = {"coverage": coverage, "compression": compression, "texture": texture, "detail": detail,
               "rim_inside_frame": inside_fraction,
               "edge_residual_px": float(np.sqrt(np.mean(residuals[good] ** 2))) if np.any(good) else None,
               "ellipse_axes_px": [round(shape.a, 3), round(shape.b, 3)],
               "ellipse_angle_deg": round(math.degrees(shape.phi), 2)}
    return float(score), details


def _on_outline(shape: _Shape, edges: _Edges, residuals: np.ndarray, tol_fraction: float = 0.015) -> np.ndarray:
    """Rays (K,) bool whose edge is a real step on the outline."""
    tol = max(0.8, tol_fraction * shape.r)
    return edges.inside & (np.abs(np.nan_to_num(residuals, nan=1e9)) <= tol) & (edges.steps >= 0.05)


def _circle(shape: _Shape, score: float, how: str, edges: _Edges | None, residuals, details: dict) -> BallCircle:
    points = None if edges is None else edges.points[_on_outline(shape, edges, residuals)]
    return BallCircle(shape.x, shape.y, shape.r, score, how, points, details)


# --- public API -----------------------------------------------------------------------------------


def find_ball(image: np.ndarray, *, intrinsics=None, min_radius_px: float = MIN_RADIUS_PX,
              min_score: float = MIN_SCORE) -> BallCircle:
    """The circle in linear RGB ``image`` (H, W, 3) (or luminance (H, W)) that looks most like a mirror ball.

    With ``intrinsics`` the outline is fitted as a sphere's in perspective (the reported circle is
    then the one best fitting that outline). Raises BallNotFound when the best candidate scores
    below ``min_score``.
    """
    lum = luminance(image)
    logl = _log_luminance(lum)
    cands = _candidates(lum, min_radius_px)
    best: BallCircle | None = None
    intr = None if intrinsics is None else intrinsics.for_size(lum.shape[1], lum.shape[0])
    best_shape = None
    # A coarse fit and score of every candidate; the full fit for the most promising few.
    coarse = []
    for cx, cy, cr in cands:
        shape, edges, res = _refine(lum, logl, _Shape(cx, cy, cr, cr), COARSE_BANDS, None)
        if shape.r >= min_radius_px:
            coarse.append((score_circle(lum, shape, edges, res, logl=logl)[0], (shape.x, shape.y, shape.r)))
    coarse.sort(key=lambda t: -t[0])
    for _, (cx, cy, cr) in coarse[:FULL_FITS]:
        shape, edges, res = refine_circle(lum, cx, cy, cr, logl=logl, intrinsics=intr)
        if shape.r < min_radius_px:
            continue
        score, details = score_circle(lum, shape, edges, res, logl=logl)
        if best is None or score > best.score:
            best, best_shape = _circle(shape, score, "auto", edges, res, details), shape
    if best is not None and best.score >= 0.5 * min_score:
        best = _polish(lum, logl, best, best_shape, intr)
    if best is None or best.score < min_score:
        what = "no circle" if best is None else f"the best candidate {best.describe()}"
        raise BallNotFound(f"no convincing chrome ball in the image ({what}, {len(cands)} candidates; "
                           f"need a score of {min_score:g}); give its circle with --ball X,Y,R")
    best.details["candidates"] = len(cands)
    log.debug("ball: %s from %d candidates (%s)", best.describe(), len(cands), best.details)
    return best


def _polish(lum: np.ndarray, logl: np.ndarray, best: BallCircle, shape: _Shape, intr) -> BallCircle:
    """The fine fit again from starts 2 % of r around the chosen outline; the one whose outline has
    the most edge support wins. The fine passes only see a few pixels around the outline, so a coarse
    start pulled by a bright reflection inside the rim can settle a pixel or two off."""
    d = POLISH_STEP * shape.r
    starts = [(0.0, 0.0, 0.0), (d, 0, 0), (-d, 0, 0), (0, d, 0), (0, -d, 0), (0, 0, d), (0, 0, -d)]
    for dx, dy, dr in starts[1:]:
        start = _Shape(shape.x + dx, shape.y + dy, shape.a + dr, shape.b + dr, shape.phi)
        new, edges, res = _refine(lum, logl, start, (0.04, 0.03), intr)
        score, details = score_circle(lum, new, edges, res, logl=logl)
        if score > best.score + 1e-6:
            best = _circle(new, score, best.how, edges, res, details)
    return best


def _score_given(lum: np.ndarray, x: float, y: float, r: float) -> tuple[float, dict, float]:
    logl = _log_luminance(lum)
    shape = _Shape(float(x), float(y), float(r), float(r))
    edges = _ray_edges(lum, logl, shape, max(2.5, 0.04 * r), _n_rays(r), half_level=True)
    res = shape.residuals(edges.points)
    score, details = score_circle(lum, shape, edges, res, logl=logl)
    loose = _on_outline(shape, edges, res, tol_fraction=0.03)
    outline = float(np.count_nonzero(loose)) / max(int(np.count_nonzero(edges.inside)), 1)
    return score, details, outline


def given_ball(image: np.ndarray, x: float, y: float, r: float) -> BallCircle:
    """A user-given circle as a BallCircle, scored (not moved) so a misplaced one can be warned about."""
    score, details, _ = _score_given(luminance(image), x, y, r)
    return BallCircle(float(x), float(y), float(r), score, "given", None, details)


def outline_score(image: np.ndarray, x: float, y: float, r: float) -> float:
    """Fraction (0-1) of the circle (x, y, r) with a silhouette edge on it (1 = a closed edge)."""
    return _score_given(luminance(image), x, y, r)[2]


class BallTracker:
    """The ball's circle frame after frame: refine the last one, search the frame when it is lost.

    ``given``: (x, y, r) from --ball X,Y,R (used as is every frame), or None to find it.
    """

    def __init__(self, given: tuple[float, float, float] | None = None, *, min_score: float = MIN_SCORE) -> None:
        self.given = given
        self.min_score = float(min_score)
        self.last: BallCircle | None = None
        self.searches = 0

    def locate(self, image: np.ndarray, intrinsics=None) -> BallCircle:
        """The ball's circle in this frame (BallNotFound when none convincing); ``intrinsics`` as find_ball."""
        if self.given is not None:
            if self.last is None:
                self.last = given_ball(image, *self.given)
            return self.last
        if self.last is not None:
            lum = luminance(image)
            logl = _log_luminance(lum)
            shape, edges, res = refine_circle(lum, self.last.x, self.last.y, self.last.r, logl=logl,
                                              bands=(0.15, 0.06, 0.04, 0.03), intrinsics=intrinsics)
            score, details = score_circle(lum, shape, edges, res, logl=logl)
            if score >= TRACK_MIN_SCORE and shape.r >= MIN_RADIUS_PX:
                self.last = _circle(shape, score, "tracked", edges, res, details)
                return self.last
            log.info("ball: lost the tracked circle (score %.2f); searching the frame", score)
        self.searches += 1
        self.last = None
        self.last = find_ball(image, intrinsics=intrinsics, min_score=self.min_score)
        return self.last


def check_target_outline(frame, pose, target, intr) -> float | None:
    """Edge support (0-1) of a sphere target's projected outline in ``frame``, or None (not a sphere,
    no pose, or the outline leaves the frame). A marker target whose sphere has no silhouette edge
    where it projects is probably misplaced (the node warns once below OUTLINE_MIN_SCORE)."""
    obj = target.obj
    if not pose.ok or not isinstance(obj, SphereObject):
        return None
    rot = cv2.Rodrigues(np.asarray(pose.rvec, dtype=np.float64))[0]
    centre = rot @ obj.centre_m + np.asarray(pose.tvec, dtype=np.float64)
    dist = float(np.linalg.norm(centre))
    if dist <= obj.radius_m or centre[2] <= 0:
        return None
    pts = cone_outline(centre / dist, math.asin(obj.radius_m / dist), intr, n=90)
    h, w = frame.image.shape[:2]
    if pts[:, 0].min() < 0 or pts[:, 1].min() < 0 or pts[:, 0].max() > w - 1 or pts[:, 1].max() > h - 1:
        return None
    cx, cy = pts.mean(axis=0)
    r = float(np.mean(np.hypot(pts[:, 0] - cx, pts[:, 1] - cy)))
    if r < 6:
        return None
    return outline_score(frame.image, float(cx), float(cy), r)

