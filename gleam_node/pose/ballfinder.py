"""Find a chrome ball's image circle in a photo: a pyramid search, physical evidence, a sub-pixel rim.

1. **Search** (``gleam_node.pose.ballsearch``) on one small level of the photo (at most 640 px on
   its long side, so its cost does not grow with the photo): circle proposals by a radial-symmetry
   vote of the edges, then every proposal is judged on a crop of the photo where its radius is
   48 px, on what a mirror sphere looks like: a closed conic silhouette (the rim's steps continuous
   all round), a disc that reflects a world (detail and range of log luminance), minified (more
   detail than the photo around it), radially compressed towards the rim. A disc cut by the frame
   counts only in a crop of a ball, and a circle inside a better one is one of its reflections.
2. **Decision**: the best circle is taken only when the evidence is clear: its score at least
   ``MIN_SCORE`` and the runner-up's below ``AMBIGUOUS_RATIO`` of it. Otherwise ``BallNotFound``
   (or ``BallAmbiguous``) carries the best three circles (``choices``) for ``--ball X,Y,R``.
3. **Refinement** at full resolution, near the rim only: along rays from the centre the radial
   luminance profile is read (bilinear, quarter-pixel steps); the silhouette edge on each ray is the
   outermost strong step of log luminance near the circle, placed to sub-pixel at the half level of
   the *linear* profile; a robust (Tukey) circle fit, and with intrinsics the exact outline of a
   sphere in perspective (a cone of rays: an ellipse off the optical axis), band by band.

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

from gleam_node.pose import ballsearch
from gleam_node.pose.target import SphereObject

log = logging.getLogger(__name__)

MIN_RADIUS_PX = 8.0
MIN_SCORE = 0.02  # below: "no convincing ball" (the score multiplies closure twice, see ballsearch.judge)
AMBIGUOUS_RATIO = 0.7  # a runner-up scoring this much of the best: not clearly one ball
NEST_RATIO = 0.85  # a circle inside one scoring at least this much of it is taken as its reflection
NEST_MIN_CLOSURE = 0.6  # ... and whose own silhouette is clearly closed
NEST_SLACK = 1.1  # ... when it lies within this many radii of its centre (a fit to a reflection can overhang)
CROP_FILL_FRACTION = 0.6  # a circle this wide (of the short side) may be a crop of a ball, cut by the frame
OUTLINE_MIN_SCORE = 0.3  # a marker target whose projected outline has less edge support is warned about
TRACK_MIN_SCORE = 0.25  # a tracked circle is kept while it scores at least this
MAX_REFINE_RAYS = 360
FULL_BANDS = (0.02, 0.012)  # the full-resolution polish's bands (fractions of r) after the search
MAX_REFINE_SHIFT = 0.03  # of r: the search is good to ~1 %; a polish moving further locked onto another edge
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
        return {"x": round(self.x, 3), "y": round(self.y, 3), "r": round(self.r, 3), "score": round(self.score, 4),
                "how": self.how, **{k: (round(v, 4) if isinstance(v, float) else v) for k, v in self.details.items()}}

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
        pts, _ = cv2.projectPoints(rim.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), intr.camera_matrix, intr.dist_coeffs)
        return pts.reshape(-1, 2)
    p = rim @ intr.camera_matrix.T
    return p[:, :2] / p[:, 2:]



# --- search and decision --------------------------------------------------------------------------


class _Photo:
    """A photo's luminance source, its search level and the level's log-luminance span."""

    def __init__(self, image: np.ndarray | None, gray8: np.ndarray | None) -> None:
        self.source = ballsearch.LuminanceSource(image, gray8=gray8)
        self.level = ballsearch.level_of(self.source)
        lo, hi = np.percentile(self.level.logl, [2, 98])
        self.span = float(hi - lo)
        self.width, self.height = self.source.width, self.source.height

    def is_crop_of(self, r: float) -> bool:
        return 2.0 * r >= CROP_FILL_FRACTION * min(self.width, self.height)

    def judge(self, x: float, y: float, r: float, *, fixed: bool = False, quick: bool = False) -> ballsearch.Evidence:
        """Evidence (in photo px) for the circle (x, y, r) photo px."""
        crop = ballsearch.crop_around(self.source, x, y, r, radius_px=ballsearch.EVIDENCE_RADIUS_PX,
                                      log_floor_from=self.level.lum)
        cx, cy, cr = crop.from_photo(x, y, r)
        ev = ballsearch.judge(crop, cx, cy, cr, photo_span=self.span, radius_photo_px=r,
                              crop_photo=self.is_crop_of(r), fixed=fixed, quick=quick)
        ev.x, ev.y, ev.r = crop.to_photo(ev.x, ev.y, ev.r)
        return ev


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
    kept = [c for c in distinct if not any(
        d.r > c.r and math.hypot(c.x - d.x, c.y - d.y) + c.r <= NEST_SLACK * d.r and d.score >= NEST_RATIO * c.score
        and d.details["closure"] >= NEST_MIN_CLOSURE
        for d in distinct if d is not c)]
    return kept, len(props)


def _choices_text(choices: list[BallCircle]) -> str:
    return "; ".join(f"{c.ball_flag()} (score {c.score:.2f})" for c in choices)


def find_ball(image: np.ndarray | None = None, *, gray8: np.ndarray | None = None, intrinsics=None,
              min_radius_px: float = MIN_RADIUS_PX, min_score: float = MIN_SCORE) -> BallCircle:
    """The circle in a photo that is clearly a mirror ball, refined to sub-pixel at full resolution.

    image: linear RGB (H, W, 3) or luminance (H, W); or ``gray8``: the display-referred 8-bit grey
    of an sRGB photo (its luminance is looked up, cheaper). With ``intrinsics`` the outline is
    fitted as a sphere's in perspective (the reported circle then best fits that outline). Raises
    BallNotFound (best score below ``min_score``) or BallAmbiguous (a runner-up close), each with
    the best circles as ``choices``.
    """
    photo = _Photo(image, gray8)
    ranked, n_props = _ranked(photo, min_radius_px)
    choices = ranked[:CHOICES]
    if not ranked or ranked[0].score < min_score:
        what = "no circle" if not ranked else f"the best, {ranked[0].describe()}, scores below {min_score:g}"
        raise BallNotFound(f"no convincing chrome ball in the image ({what}); give its circle: "
                           f"{_choices_text(choices) or '--ball X,Y,R'}", choices)
    best = ranked[0]
    if len(ranked) > 1 and ranked[1].score >= AMBIGUOUS_RATIO * best.score:
        raise BallAmbiguous(f"no convincing chrome ball in the image (no single one: the best two circles score "
                            f"{best.score:.2f} and {ranked[1].score:.2f}); choose one: {_choices_text(choices)}",
                            choices)
    circle = _refine_full(photo, best, intrinsics, "auto")
    circle.details.update({"proposals": n_props, "runner_up_score": round(ranked[1].score, 4) if len(ranked) > 1 else None})
    log.debug("ball: %s from %d proposals (%s)", circle.describe(), n_props, circle.details)
    return circle


def _refine_full(photo: _Photo, circle: BallCircle, intrinsics, how: str) -> BallCircle:
    """``circle`` polished at full resolution near its rim (module docstring, step 3): the search
    judged it on a crop where its radius was EVIDENCE_RADIUS_PX, good to ~1 % of r."""
    x, y, r = circle.x, circle.y, circle.r
    pad = (1.0 + FULL_BANDS[0]) * r + 6.0
    x0, y0 = max(0, int(math.floor(x - pad))), max(0, int(math.floor(y - pad)))
    x1, y1 = min(photo.width, int(math.ceil(x + pad)) + 1), min(photo.height, int(math.ceil(y + pad)) + 1)
    logl = ballsearch._log_with_floor(photo.source.box(x0, y0, x1, y1), photo.level.lum)
    n_rays = int(np.clip(2 * math.pi * r / 2.0, 64, MAX_REFINE_RAYS))
    fx, fy, fr, pts, steps, inside = ballsearch.refit(logl, x - x0, y - y0, r, bands=FULL_BANDS, n_angles=n_rays)
    ok = inside & np.isfinite(pts[:, 0]) & (steps >= ballsearch.MIN_RIM_STEP)
    near = ok & (np.abs(np.hypot(pts[:, 0] - fx, pts[:, 1] - fy) - fr) <= max(1.0, 0.02 * fr))
    if np.count_nonzero(near) < 12 or math.hypot(fx + x0 - x, fy + y0 - y) > MAX_REFINE_SHIFT * r \
            or abs(fr - r) > MAX_REFINE_SHIFT * r:
        return dataclasses.replace(circle, how=how)  # the search's fit stands
    edge_pts = pts[near] + np.array([x0, y0], np.float64)
    cx, cy, a, b, phi = ballsearch.fit_conic(edge_pts, fx + x0, fy + y0, fr)
    if intrinsics is not None:  # the exact outline of a sphere in perspective
        cone = _robust_cone_fit(edge_pts, intrinsics.for_size(photo.width, photo.height), np.ones(len(edge_pts)))
        if cone is not None:
            outline = cone_outline(*cone, intrinsics.for_size(photo.width, photo.height)).astype(np.float32)
            (ex, ey), (d1, d2), ang = cv2.fitEllipseDirect(outline)
            if np.isfinite(d1) and np.isfinite(d2) and abs(0.25 * (d1 + d2) - fr) <= MAX_REFINE_SHIFT * r:
                cx, cy, a, b, phi = float(ex), float(ey), 0.5 * d1, 0.5 * d2, math.radians(float(ang))
    res = ballsearch.conic_residuals(edge_pts, (cx, cy, a, b, phi))
    details = dict(circle.details)
    details.update({"edge_residual_px": float(np.sqrt(np.mean(res ** 2))),
                    "ellipse_axes_px": [round(a, 3), round(b, 3)], "ellipse_angle_deg": round(math.degrees(phi), 2)})
    return BallCircle(cx, cy, 0.5 * (a + b), circle.score, how, edge_pts, details)


# --- given circles, outlines, tracking -------------------------------------------------------------


def given_ball(image: np.ndarray | None, x: float, y: float, r: float, *, gray8: np.ndarray | None = None) -> BallCircle:
    """A user-given circle as a BallCircle, scored (not moved) so a misplaced one can be warned about."""
    ev = _Photo(image, gray8).judge(float(x), float(y), float(r), fixed=True)
    return BallCircle(float(x), float(y), float(r), ev.score, "given", None, dict(ev.parts))


def outline_score(image: np.ndarray, x: float, y: float, r: float) -> float:
    """Fraction (0-1) of the circle (x, y, r) with a silhouette edge on it (1 = a closed edge)."""
    source = ballsearch.LuminanceSource(image)
    crop = ballsearch.crop_around(source, x, y, r, radius_px=max(r, 1.0), margin=1.2)
    cx, cy, cr = crop.from_photo(x, y, r)
    pts, steps, inside = ballsearch.rim_edges(crop.logl, cx, cy, cr, 0.05, int(np.clip(2 * math.pi * cr / 1.5, 48, MAX_REFINE_RAYS)))
    res = np.nan_to_num(np.hypot(pts[:, 0] - cx, pts[:, 1] - cy) - cr, nan=1e9)
    on = inside & (np.abs(res) <= max(0.8, 0.03 * cr)) & (steps >= 0.05)
    return float(np.count_nonzero(on)) / max(int(np.count_nonzero(inside)), 1)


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

