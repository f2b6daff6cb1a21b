"""Find a chrome ball's image circle in a photo: a pyramid search, physical evidence, a sub-pixel rim.

1. **Search** (``gleam_node.pose.ballsearch``) on one small level of the photo (at most 640 px on
   its long side; circles below 8 px there, 1/80 of the long side, are not searched for): circle
   proposals by a radial-symmetry vote of the edges, a quick look at each, then the most promising
   (``FULL_JUDGEMENTS``) judged on a crop of the photo where its radius is 48 px, on what a mirror
   sphere looks like: a closed conic silhouette (the rim's steps continuous all round, and not on
   the circles just outside), a disc that reflects a world (fine detail and range of log
   luminance), minified (more detail than the photo around it), radially compressed towards the
   rim. A disc cut by the frame counts only in a crop of a ball, and a circle inside one closed
   over half its rim or more, scoring about as well, is one of its reflections. With intrinsics the
   rim's consensus is the sphere's cone of rays (``ballsearch.Lens``).
2. **Decision**: the best circle is taken only when the evidence is clear: its score at least
   ``MIN_SCORE`` and the runner-up's below ``AMBIGUOUS_RATIO`` of it. Otherwise ``BallNotFound``
   (or ``BallAmbiguous``) carries the best three circles (``choices``) for ``--ball X,Y,R``.
3. **Refinement** near the rim, at full resolution or an exact octave of it where r is 160-320 px
   (``gleam_node.pose.ballrim``): every ray from the centre keeps its candidate steps within 9 % of
   r of the search's outline, and the outline most rays lie on is taken (a circle, with intrinsics
   the sphere's cone of rays, an ellipse off the optical axis; without, an ellipse when the points
   make one a lens could): a faint rim, dark on dark, with a strong reflected edge just inside it
   (the sky in the top of a dark ball) no longer bends the outline, since the rays where the rim
   shows fix it. Then a polish within 2.5 % of r of it: on each ray the outermost change coming in
   from the background, placed at the half level of the *linear* profile (a mirror's rim reflects
   what is right behind it), and a robust (Tukey) fit.

``BallTracker`` refines the last circle first in live runs and searches again only when the tracked
circle stops looking like a ball. ``check_target_outline`` scores the silhouette edge where a marker
target's sphere projects (a misplaced ``[object]`` has none).

Coordinates: pixels, the centre of pixel (0, 0) at (0, 0), x right, y down.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from gleam_node.pose import ballrim, ballsearch
from gleam_node.pose.target import SphereObject

log = logging.getLogger(__name__)

MIN_RADIUS_PX = 8.0
MIN_SCORE = 0.15  # below: "no convincing ball" (the score multiplies closure twice: ballsearch.judge)
AMBIGUOUS_RATIO = 0.7  # a runner-up scoring this much of the best: not clearly one ball
NEST_RATIO = 0.85  # a circle inside one scoring at least this much of it is taken as its reflection
NEST_MIN_CLOSURE = 0.5  # ... and whose own silhouette is closed over half its rim or more
NEST_SLACK = 1.1  # ... when it lies within this many radii of its centre (a fit to a reflection can overhang)
CROP_FILL_FRACTION = 0.6  # a circle this wide (of the short side) may be a crop of a ball, cut by the frame
OUTLINE_MIN_SCORE = 0.3  # a marker target whose projected outline has less edge support is warned about
TRACK_MIN_SCORE = 0.1  # a tracked circle is kept while it scores at least this (a little below MIN_SCORE)
MAX_REFINE_RAYS = 360
MAX_REFINE_SHIFT = 0.09  # of r: the search is good to ~1-5 %; a polish moving further locked onto another edge
RIM_RADIUS_PX = 160.0  # the rim's consensus and polish run where r is this to twice this, or at full resolution
CONSENSUS_BAND = 0.09  # of r: the band around the search's outline where the consensus looks for the rim
CONSENSUS_RAYS = 180
FINAL_BAND = 0.025  # of r: the polish's band around the agreed outline ...
POLISH_MIN_BAND_PX = 2.5  # ... at least this (px of the polish's crop)
POLISH_PASSES = 2  # walking on, a soft or glaring rim draws the outline outwards
HALF_LEVEL_MIN_STEP = 0.08  # log luminance change that counts as leaving the background
HALF_LEVEL_OUTSIDE_PX = (1.25, 2.75)  # the background reference, beyond the expected outline
OUTERMOST_FRACTION = 0.15  # of a ray's strongest step, in the polish's fine passes
COARSE_OUTERMOST_FRACTION = 1.0
CHOICES = 3
FULL_JUDGEMENTS = 5  # proposals judged in full after the quick look at all


class BallNotFound(Exception):
    """No circle in the image is clearly a mirror ball. ``choices``: the best circles (BallCircle,
    best first, at most CHOICES) for ``--ball X,Y,R``; the message lists them."""

    def __init__(self, message: str, choices: list | None = None) -> None:
        super().__init__(message)
        self.choices = list(choices or [])


class BallAmbiguous(BallNotFound):
    """Two or more circles look alike as much as a mirror ball (the runner-up close to the best)."""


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
        return {
            "x": round(self.x, 3),
            "y": round(self.y, 3),
            "r": round(self.r, 3),
            "score": round(self.score, 4),
            "how": self.how,
            **{k: (round(v, 4) if isinstance(v, float) else v) for k, v in self.details.items()},
        }

    def describe(self) -> str:
        return f"({self.x:.1f}, {self.y:.1f}) r {self.r:.1f} px, score {self.score:.2f}"

    def ball_flag(self) -> str:
        """The circle as ``--ball X,Y,R`` (one decimal)."""
        return f"--ball {self.x:.1f},{self.y:.1f},{self.r:.1f}"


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


def luminance(image: np.ndarray) -> np.ndarray:
    """Linear luminance (H, W) float32 of a linear RGB (H, W, 3) or grey (H, W) image."""
    img = np.asarray(image, dtype=np.float32)
    if img.ndim == 2:
        return np.ascontiguousarray(img)
    return np.ascontiguousarray(img[..., 0] * 0.2126 + img[..., 1] * 0.7152 + img[..., 2] * 0.0722, dtype=np.float32)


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


# --- full-resolution rim (rays from the centre, sub-pixel at the half level) ----------------------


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


def _half_level_edges(
    lin: np.ndarray, lg: np.ndarray, off: np.ndarray, tt: np.ndarray, band_px: float, fallback: np.ndarray
) -> np.ndarray:
    """Edges (K,) as the outermost crossing, coming in from the background, of the linear level half-way
    between the background (just outside the band) and the ball one pixel inside the first visible
    change. Unlike the steepest step, this does not jump to a reflected edge a pixel inside the rim
    when the rim itself is faint (a mirror's rim reflects what is right behind the ball)."""
    step = off[1] - off[0]
    n_rays, n_t = lin.shape
    outside = (off > HALF_LEVEL_OUTSIDE_PX[0]) & (off <= HALF_LEVEL_OUTSIDE_PX[1])
    l_out = ballsearch.row_median(lg[:, outside])
    b_out = ballsearch.row_median(lin[:, outside])
    seen = (np.abs(lg - l_out[:, None]) >= HALF_LEVEL_MIN_STEP) & (
        (off >= -band_px) & (off <= HALF_LEVEL_OUTSIDE_PX[0])
    )[None, :]
    has = seen.any(axis=1)
    i1 = n_t - 1 - np.argmax(seen[:, ::-1], axis=1)  # outermost visible change
    rows = np.arange(n_rays)
    i_in = np.clip(i1 - int(round(1.0 / step)), 0, n_t - 1)
    level = 0.5 * (b_out + lin[rows, i_in])
    sign = lin - level[:, None]
    cross = np.sign(sign[:, :-1]) != np.sign(sign[:, 1:])
    j = np.arange(n_t - 1)[None, :]
    cross &= (j >= i_in[:, None]) & (j <= np.minimum(i1 + int(round(0.5 / step)), n_t - 2)[:, None])
    has &= cross.any(axis=1)
    k = n_t - 2 - np.argmax(cross[:, ::-1], axis=1)
    s0, s1 = sign[rows, k], sign[rows, k + 1]
    frac = np.clip(s0 / np.where(s0 - s1 != 0, s0 - s1, 1.0), 0.0, 1.0)
    te = tt[rows, k] + frac * step
    return np.where(has, te, fallback)


def _ray_edges(
    lum: np.ndarray, logl: np.ndarray, shape: _Shape, band_px: float, n_rays: int, *, half_level: bool = False
) -> _Edges:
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
    return int(np.clip(2 * math.pi * r / 1.5, 48, MAX_REFINE_RAYS))


# --- perspective outline ---------------------------------------------------------------------------


def _tukey(res: np.ndarray, weights: np.ndarray) -> np.ndarray:
    scale = max(0.3, 1.4826 * float(np.median(np.abs(res))))
    u = res / (4.685 * scale)
    return weights * np.where(np.abs(u) < 1, (1 - u * u) ** 2, 0.0)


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
        pts, _ = cv2.projectPoints(
            rim.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), intr.camera_matrix, intr.dist_coeffs
        )
        return pts.reshape(-1, 2)
    p = rim @ intr.camera_matrix.T
    return p[:, :2] / p[:, 2:]


# --- search and decision --------------------------------------------------------------------------


class _Photo:
    """A photo's luminance source, its search level and the level's log-luminance span."""

    def __init__(self, image: np.ndarray | None, gray8: np.ndarray | None, intrinsics=None) -> None:
        self.source = ballsearch.LuminanceSource(image, gray8=gray8)
        self.intrinsics = None if intrinsics is None else intrinsics.for_size(self.source.width, self.source.height)
        self.level = ballsearch.level_of(self.source)
        lo, hi = np.percentile(self.level.logl, [2, 98])
        self.span = float(hi - lo)
        self.width, self.height = self.source.width, self.source.height
        self._crops: dict = {}

    def is_crop_of(self, r: float) -> bool:
        return 2.0 * r >= CROP_FILL_FRACTION * min(self.width, self.height)

    def judge(self, x: float, y: float, r: float, *, fixed: bool = False, quick: bool = False) -> ballsearch.Evidence:
        """Evidence (in photo px) for the circle (x, y, r) photo px."""
        key = (x, y, r)
        crop = self._crops.get(key)
        if crop is None:  # (a quick look and the full judgement of a proposal share its crop)
            crop = ballsearch.crop_around(
                self.source, x, y, r, radius_px=ballsearch.EVIDENCE_RADIUS_PX, log_floor_from=self.level.lum
            )
            self._crops[key] = crop
        cx, cy, cr = crop.from_photo(x, y, r)
        ev = ballsearch.judge(
            crop,
            cx,
            cy,
            cr,
            photo_span=self.span,
            radius_photo_px=r,
            crop_photo=self.is_crop_of(r),
            fixed=fixed,
            quick=quick,
            lens=self._lens(crop),
        )
        ev.x, ev.y, ev.r = crop.to_photo(ev.x, ev.y, ev.r)
        return ev

    def _lens(self, crop: ballsearch.Crop) -> ballsearch.Lens | None:
        """The camera rays of the crop's pixels (None without intrinsics: the outline is a circle)."""
        intr = self.intrinsics
        if intr is None:
            return None

        def rays(pts: np.ndarray) -> np.ndarray:
            s = crop.scale
            photo_px = np.stack([(pts[:, 0] + 0.5) / s - 0.5 + crop.x0, (pts[:, 1] + 0.5) / s - 0.5 + crop.y0], axis=1)
            return _unit_rays(photo_px, intr)

        return ballsearch.Lens(rays, float(intr.camera_matrix[0, 0]) * crop.scale)


def _ranked(photo: _Photo, min_radius_px: float) -> tuple[list[BallCircle], int]:
    """(distinct judged circles, best first, reflections inside better ones left out; proposals)."""
    lvl = photo.level
    h, w = lvl.logl.shape
    r_min = max(ballsearch.MIN_SEARCH_RADIUS_PX, min_radius_px * lvl.scale)
    props = ballsearch.propose(lvl, r_min, 0.62 * min(h, w))
    # A quick look at every proposal, then the full judgement of the most promising.
    first = []
    for px, py, pr, support in props:
        x, y, r = lvl.to_photo(px, py, pr)
        ev = photo.judge(x, y, r, quick=True)
        if math.isfinite(ev.x) and ev.r >= min_radius_px:
            first.append((ev.score, x, y, r, support))
    first.sort(key=lambda t: -t[0])
    judged: list[BallCircle] = []
    for _, x, y, r, support in first[:FULL_JUDGEMENTS]:
        ev = photo.judge(x, y, r)
        if not (math.isfinite(ev.x) and ev.r >= min_radius_px):
            continue
        judged.append(BallCircle(ev.x, ev.y, ev.r, ev.score, "auto", None, {**ev.parts, "support": support}))
    judged.sort(key=lambda c: -c.score)
    distinct: list[BallCircle] = []
    for c in judged:  # the same circle reached from several proposals
        if not any(math.hypot(c.x - d.x, c.y - d.y) < 0.1 * d.r and abs(c.r - d.r) < 0.1 * d.r for d in distinct):
            distinct.append(c)
    # A mirror ball shows the world inside its rim: a round thing seen in it is a reflection.
    kept = [
        c
        for c in distinct
        if not any(
            d.r > c.r
            and math.hypot(c.x - d.x, c.y - d.y) + c.r <= NEST_SLACK * d.r
            and d.score >= NEST_RATIO * c.score
            and d.details["closure"] >= NEST_MIN_CLOSURE
            for d in distinct
            if d is not c
        )
    ]
    return kept, len(props)


def _choices_text(choices: list[BallCircle]) -> str:
    return "; ".join(f"{c.ball_flag()} (score {c.score:.2f})" for c in choices)


def find_ball(
    image: np.ndarray | None = None,
    *,
    gray8: np.ndarray | None = None,
    intrinsics=None,
    min_radius_px: float = MIN_RADIUS_PX,
    min_score: float = MIN_SCORE,
) -> BallCircle:
    """The circle in a photo that is clearly a mirror ball, refined to sub-pixel at full resolution.

    image: linear RGB (H, W, 3) or luminance (H, W); or ``gray8``: the display-referred 8-bit grey
    of an sRGB photo (its luminance is looked up, cheaper). With ``intrinsics`` the outline is
    fitted as a sphere's in perspective (the reported circle then best fits that outline). Raises
    BallNotFound (best score below ``min_score``) or BallAmbiguous (a runner-up close), each with
    the best circles as ``choices``.
    """
    photo = _Photo(image, gray8, intrinsics)
    ranked, n_props = _ranked(photo, min_radius_px)
    choices = ranked[:CHOICES]
    if not ranked or ranked[0].score < min_score:
        what = "no circle" if not ranked else f"the best, {ranked[0].describe()}, scores below {min_score:g}"
        raise BallNotFound(
            f"no convincing chrome ball in the image ({what}); give its circle: "
            f"{_choices_text(choices) or '--ball X,Y,R'}",
            choices,
        )
    best = ranked[0]
    if len(ranked) > 1 and ranked[1].score >= AMBIGUOUS_RATIO * best.score:
        raise BallAmbiguous(
            f"no convincing chrome ball in the image (no single one: the best two circles score "
            f"{best.score:.2f} and {ranked[1].score:.2f}); choose one: {_choices_text(choices)}",
            choices,
        )
    circle = _refine_full(photo, best, intrinsics, "auto")
    circle.details.update(
        {"proposals": n_props, "runner_up_score": round(ranked[1].score, 4) if len(ranked) > 1 else None}
    )
    log.debug("ball: %s from %d proposals (%s)", circle.describe(), n_props, circle.details)
    return circle


def _refine_full(photo: _Photo, circle: BallCircle, intrinsics, how: str) -> BallCircle:
    """``circle`` polished near its rim (module docstring, step 3; ``ballrim``): the outline most rim
    rays agree with, within CONSENSUS_BAND of the search's, then once more within FINAL_BAND of that
    outline (a circle, or with intrinsics the sphere's cone of rays). When no outline is agreed, or it
    moved further than MAX_REFINE_SHIFT (it locked onto another edge), the search's circle stands."""
    # Full resolution, or an octave of it (a cut of the photo's 2:1 pyramid, cheap) where r is
    # RIM_RADIUS_PX to twice that: sub-pixel there is a fraction of a per cent of r.
    octave = 2 ** max(0, math.floor(math.log2(max(circle.r, 1.0) / RIM_RADIUS_PX)))
    crop = ballsearch.crop_around(
        photo.source,
        circle.x,
        circle.y,
        circle.r,
        radius_px=circle.r / octave,
        margin=1.0 + CONSENSUS_BAND + 0.06,
        log_floor_from=photo.level.lum,
    )
    intr = None if intrinsics is None else intrinsics.for_size(photo.width, photo.height)
    lens_rays, focal_px = None, 0.0
    if intr is not None:
        focal_px = float(intr.camera_matrix[0, 0]) * crop.scale

        def lens_rays(pts: np.ndarray) -> np.ndarray:
            return _unit_rays(_crop_to_photo(crop, pts), intr)

    cx, cy, cr = crop.from_photo(circle.x, circle.y, circle.r)
    shape = _Shape(cx, cy, cr, cr)
    lum = np.exp(crop.logl)  # (plus the log's floor, ~1e-3 of the median: a constant, no matter to a half level)
    cands = ballrim.rim_candidates(lum, crop.logl, cx, cy, shape.radius_at, CONSENSUS_BAND * cr, CONSENSUS_RAYS)
    out = ballrim.rim_consensus(cands, cx, cy, cr, max_shift=CONSENSUS_BAND, rays=lens_rays, focal_px=focal_px)
    agreed = None if out is None else _fit_outline(crop, out.inliers, shape, intr)
    if agreed is None:
        return dataclasses.replace(circle, how=how)
    ax, ay, _ = crop.to_photo(agreed.x, agreed.y, 0.0)
    agreed_photo = _Shape(ax, ay, agreed.a / crop.scale, agreed.b / crop.scale, agreed.phi)
    shape, pts = _polish(crop, lum, agreed_photo, intr)
    if not (
        math.hypot(shape.x - circle.x, shape.y - circle.y) <= MAX_REFINE_SHIFT * circle.r
        and abs(shape.r - circle.r) <= MAX_REFINE_SHIFT * circle.r
    ):
        return dataclasses.replace(circle, how=how)
    res = shape.residuals(pts)
    details = dict(circle.details)
    details.update(
        {
            "edge_residual_px": float(np.sqrt(np.mean(res**2))) if res.size else None,
            "rim_rays_agreeing": round(out.rays_agreeing, 4),
            "ellipse_axes_px": [round(shape.a, 3), round(shape.b, 3)],
            "ellipse_angle_deg": round(math.degrees(shape.phi), 2),
        }
    )
    return BallCircle(shape.x, shape.y, shape.r, circle.score, how, pts, details)


def _polish(crop: ballsearch.Crop, lum: np.ndarray, shape: _Shape, intr) -> tuple[_Shape, np.ndarray]:
    """The outline near ``shape`` (photo px) and the rim points (M, 2) photo px on it, on ``crop``
    (its linear luminance ``lum``): on each ray the outermost change from the background, at the
    half level of the linear profile (``_ray_edges``; a mirror's rim reflects what is right behind
    it, so coming in from the background the first change is the silhouette, and a reflected edge
    just inside is not), within FINAL_BAND of the agreed outline; a robust fit. ``shape`` itself
    when the fit strays further than the band."""
    logl = crop.logl
    sc = crop.scale
    cx, cy, _ = crop.from_photo(shape.x, shape.y, 0.0)
    start = _Shape(cx, cy, shape.a * sc, shape.b * sc, shape.phi)
    r = start.r
    band_px = max(POLISH_MIN_BAND_PX, FINAL_BAND * r)
    current = start
    for _ in range(POLISH_PASSES):
        edges = _ray_edges(lum, logl, current, band_px, _n_rays(r), half_level=True)
        ok = np.isfinite(edges.points[:, 0]) & (edges.steps > 0.02)
        if np.count_nonzero(ok) < 12:
            break
        wts = np.minimum(edges.steps[ok], 1.0)
        new = _robust_circle_fit(edges.points[ok], current, wts)
        if intr is not None:
            px, py, pr = crop.to_photo(new.x, new.y, new.r)
            cone = _cone_shape(_crop_to_photo(crop, edges.points[ok]), intr, _Shape(px, py, pr, pr), wts)
            x, y, _ = crop.from_photo(cone.x, cone.y, 0.0)
            new = _Shape(x, y, cone.a * sc, cone.b * sc, cone.phi)
        else:  # an unknown lens: the ellipse through the points when it is one a lens makes
            new = _Shape(*ballsearch.fit_conic(edges.points[ok], new.x, new.y, new.r))
        if not (
            math.isfinite(new.x)
            and math.hypot(new.x - start.x, new.y - start.y) <= band_px
            and abs(new.r - start.r) <= band_px
        ):
            break
        moved = max(math.hypot(new.x - current.x, new.y - current.y), abs(new.a - current.a), abs(new.b - current.b))
        current = new
        if moved < 0.05:
            break
    edges = _ray_edges(lum, logl, current, band_px, _n_rays(r), half_level=True)
    res = current.residuals(edges.points)
    good = edges.inside & (np.abs(np.nan_to_num(res, nan=1e9)) <= max(0.8, 0.015 * r)) & (edges.steps >= 0.05)
    x, y, _ = crop.to_photo(current.x, current.y, 0.0)
    return _Shape(x, y, current.a / sc, current.b / sc, current.phi), _crop_to_photo(crop, edges.points[good])


def _crop_to_photo(crop: ballsearch.Crop, pts: np.ndarray) -> np.ndarray:
    """Points (N, 2) of a crop in photo px."""
    x, y, _ = crop.to_photo(pts[:, 0], pts[:, 1], 0.0)
    return np.stack([x, y], axis=1)


def _fit_outline(crop: ballsearch.Crop, pts: np.ndarray, shape: _Shape, intr) -> _Shape | None:
    """The outline (crop px) fitted to agreeing rim points (M, 2) crop px: a circle (Tukey), and
    with intrinsics the sphere's cone of rays as the ellipse it projects to."""
    if pts.shape[0] < 12:
        return None
    fitted = _robust_circle_fit(pts, shape, np.ones(pts.shape[0]))
    if not (math.isfinite(fitted.x) and fitted.r > 2.0):
        return None
    if intr is None:
        # A sphere off the optical axis of an unknown lens: the ellipse through the points, when
        # it is one a lens makes (``ballsearch.fit_conic``), else the circle.
        return _Shape(*ballsearch.fit_conic(pts, fitted.x, fitted.y, fitted.r))
    px, py, pr = crop.to_photo(fitted.x, fitted.y, fitted.r)
    cone = _cone_shape(_crop_to_photo(crop, pts), intr, _Shape(px, py, pr, pr), np.ones(pts.shape[0]))
    x, y, _ = crop.from_photo(cone.x, cone.y, 0.0)
    return _Shape(x, y, cone.a * crop.scale, cone.b * crop.scale, cone.phi)


# --- given circles, outlines, tracking -------------------------------------------------------------


def given_ball(
    image: np.ndarray | None, x: float, y: float, r: float, *, gray8: np.ndarray | None = None
) -> BallCircle:
    """A user-given circle as a BallCircle, scored (not moved) so a misplaced one can be warned about."""
    ev = _Photo(image, gray8).judge(float(x), float(y), float(r), fixed=True)
    return BallCircle(float(x), float(y), float(r), ev.score, "given", None, dict(ev.parts))


def outline_score(image: np.ndarray, x: float, y: float, r: float) -> float:
    """Fraction (0-1) of the circle (x, y, r) with a silhouette edge on it (1 = a closed edge)."""
    source = ballsearch.LuminanceSource(image)
    pad = 1.1 * r + 8.0
    x0, y0 = max(0, int(math.floor(x - pad))), max(0, int(math.floor(y - pad)))
    x1, y1 = min(source.width, int(math.ceil(x + pad)) + 1), min(source.height, int(math.ceil(y + pad)) + 1)
    lum = source.box(x0, y0, x1, y1)
    shape = _Shape(x - x0, y - y0, r, r)
    edges = _ray_edges(lum, ballsearch.log_luminance(lum), shape, max(2.5, 0.04 * r), _n_rays(r), half_level=True)
    res = shape.residuals(edges.points)
    on = edges.inside & (np.abs(np.nan_to_num(res, nan=1e9)) <= max(0.8, 0.03 * r)) & (edges.steps >= 0.05)
    return float(np.count_nonzero(on)) / max(int(np.count_nonzero(edges.inside)), 1)


class BallTracker:
    """The ball's circle frame after frame: refine the last one, search the frame when it is lost.

    ``given``: (x, y, r) from --ball X,Y,R (used as is every frame), or None to find it.
    """

    def __init__(self, given: tuple[float, float, float] | None = None, *, min_score: float = MIN_SCORE) -> None:
        self.given = given
        self.min_score = float(min_score)
        self.last: BallCircle | None = None
        self.searches = 0

    def locate(self, image: np.ndarray | None, intrinsics=None, *, gray8: np.ndarray | None = None) -> BallCircle:
        """The ball's circle in this frame (BallNotFound when none convincing); ``intrinsics`` as find_ball."""
        if self.given is not None:
            if self.last is None:
                self.last = given_ball(image, *self.given, gray8=gray8)
            return self.last
        if self.last is not None:
            photo = _Photo(image, gray8)
            ev = photo.judge(self.last.x, self.last.y, self.last.r)
            if ev.score >= TRACK_MIN_SCORE and ev.r >= MIN_RADIUS_PX:
                tracked = BallCircle(ev.x, ev.y, ev.r, ev.score, "tracked", None, dict(ev.parts))
                self.last = _refine_full(photo, tracked, intrinsics, "tracked")
                return self.last
            log.info("ball: lost the tracked circle (score %.2f); searching the frame", ev.score)
        self.searches += 1
        self.last = None
        self.last = find_ball(image, gray8=gray8, intrinsics=intrinsics, min_score=self.min_score)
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
