"""Where a chrome ball may be in a photo: a small pyramid level, circle proposals, and the evidence.

The search runs on one small level of the photo (``level_of``: luminance at most
``SEARCH_LONG_SIDE_PX`` on its long side, area-averaged), so its cost hardly grows with the photo;
``gleam_node.pose.ballfinder`` decides and refines the winner at full resolution near its rim only.

**Proposals** (``propose``): a radial-symmetry vote (after Loy & Zelinsky, *Fast radial symmetry
for detecting points of interest*, 2003). Every edge pixel (Canny on log luminance) votes for the
points one radius away along its gradient, both ways (a mirror ball's rim is brighter inside on
one side and darker on another). Votes of a radius are binned at a resolution proportional to it,
blurred, and divided by the circumference, so a peak is the fraction of a circle's rim whose edges
point at its centre, whatever its size or contrast; votes cast by one orientation only (parallel
lines) do not count. The best of every octave of radius are kept, then the rest by support.

**Evidence** (``judge``), on a crop of the photo where the candidate's radius is
``EVIDENCE_RADIUS_PX`` (``crop_around``; an 8-bit photo's large boxes are cut from octaves of its
grey, ``LuminanceSource``), so that every size is judged alike. Along rays from the centre, the
rim's edge is the outermost strong radial step of log luminance near the circle (``rim_edges``);
the outline is refitted to those edges band by band from a few starting radii, each time from the
outline most rays agree on (``_consensus``: three rays a third of the rim apart make a circle, or
with the camera's lens the sphere's cone of rays; a reflected arc inside a rim that shows no step
there, dark on dark, cannot pull the fit), and fitted as a conic (``fit_conic``: a sphere off the
optical axis is an ellipse). Clipped pixels (8-bit code >= ``CLIPPED_CODE``) carry no evidence: a
rim ray clipped on both sides is blind (left out of the closure), and detail is measured where the
photo is not clipped. Then, as a mirror sphere looks:

- ``closure``: the fraction of the rim (inside the frame) whose ray has a silhouette step on the
  outline - a derivative peak above the ray's pixel noise and its level along the ray, continued
  on a neighbouring ray - so a closed outline has one all round, an arc, a texture or a slope has
  gaps (``rim_closure``). A disc cut by the frame counts only in a crop of a ball;
- specificity (``closure_around``): the same test on circles a little outside; texture, clutter or
  a lamp's glow closes those too, a silhouette is one contour;
- the reflected world: fine detail (gradients of what a blur at r / 16 leaves out; in a photo of
  low contrast, an over-exposed one, against that contrast) and the disc's span of log luminance
  against the photo's: a mirror shows a sharp, full-range world, a lamp, a plate or a matte ball is
  smooth or flat, a printed or textured disc has a fraction of the detail (weighed squared);
- ``minification``: the disc holds a hemisphere and more of what the photo shows around it,
  shrunk, so it has more edges per pixel than its surroundings (unseen surroundings, a crop: no
  evidence either way);
- ``compression``: near its rim a mirror ball squeezes the world radially (a pixel at normalised
  radius 0.85 spans three times more angle radially than tangentially), so there the radial
  gradients dominate; a printed or textured disc shows no preference (weighed as far as the disc
  has gradients at all).

The score multiplies them (closure squared; the others with floors, ``CLOSURE_POWER`` and the
``*_FLOOR`` constants). All of it is physics of a mirror sphere, none of it tuned to one photo.
Coordinates are pixels of the level or crop, the centre of pixel (0, 0) at (0, 0), x right, y down.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

SEARCH_LONG_SIDE_PX = 640
RADIUS_STEP = 1.12  # ratio between the proposal radii
MIN_SEARCH_RADIUS_PX = 8.0  # smaller circles of the search level carry too little evidence
MAX_EDGE_PIXELS = 40000
CANNY_HIGH_PERCENTILE = 85.0
VOTE_SPREAD = 0.1  # votes for a centre spread over this fraction of the radius
MAX_PROPOSALS = 16
MIN_SUPPORT = 0.12  # a peak whose rim support is below this is no proposal
PEAKS_PER_RADIUS = 12
NMS_BLOCK_ROWS = 64


@dataclass(frozen=True, eq=False)
class SearchLevel:
    """Linear luminance ``lum`` (h, w) float32 of a photo at ``scale`` (level px per photo px), its
    natural log ``logl`` (floored), and the photo's size."""

    lum: np.ndarray
    logl: np.ndarray
    scale: float
    photo_size: tuple[int, int]  # (width, height)

    def to_photo(self, x: float, y: float, r: float) -> tuple[float, float, float]:
        s = self.scale
        return (x + 0.5) / s - 0.5, (y + 0.5) / s - 0.5, r / s


def log_luminance(lum: np.ndarray) -> np.ndarray:
    """ln(lum + floor) (same shape, float32); the floor is 1e-3 of the median (noise in the dark
    must not become steps of several units)."""
    sub = lum[:: max(1, lum.shape[0] // 128), :: max(1, lum.shape[1] // 128)]
    floor = max(float(np.median(sub)) * 1e-3, float(sub.max()) * 1e-6, 1e-9)
    return np.log(lum + np.float32(floor)).astype(np.float32)


# --- proposals ------------------------------------------------------------------------------------


def _edge_pixels(logl: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(x, y, unit gradient x, unit gradient y) of the level's edge pixels (Canny on log luminance,
    thresholds from the gradient distribution), at most MAX_EDGE_PIXELS (the strongest)."""
    lo, hi = np.percentile(logl, [0.5, 99.5])
    scaled = logl - lo  # in place from here: the same values as clip((logl - lo) * k, 0, 255)
    scaled *= 255.0 / max(float(hi - lo), 1e-6)
    grey = np.clip(scaled, 0, 255, out=scaled).astype(np.uint8)
    del scaled
    grey = cv2.GaussianBlur(grey, (0, 0), 1.0)
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3)
    mag = cv2.magnitude(gx, gy)
    high = max(float(np.percentile(mag, CANNY_HIGH_PERCENTILE)), 8.0)
    edges = cv2.Canny(grey, 0.4 * high, high, L2gradient=True)
    ys, xs = np.nonzero(edges)
    m = mag[ys, xs]
    if m.size > MAX_EDGE_PIXELS:
        keep = np.argpartition(-m, MAX_EDGE_PIXELS)[:MAX_EDGE_PIXELS]
        ys, xs, m = ys[keep], xs[keep], m[keep]
    m = np.maximum(m, 1e-6)
    return xs.astype(np.float32), ys.astype(np.float32), gx[ys, xs] / m, gy[ys, xs] / m


def proposal_radii(r_min: float, r_max: float) -> np.ndarray:
    n = max(1, int(math.floor(math.log(max(r_max, r_min) / r_min) / math.log(RADIUS_STEP))) + 1)
    return r_min * RADIUS_STEP ** np.arange(n)


def propose(
    level: SearchLevel, r_min: float, r_max: float, max_proposals: int = MAX_PROPOSALS
) -> list[tuple[float, float, float, float]]:
    """Circles (x, y, r, support) on the level, best supported first: support is the fraction of
    the circumference whose edge pixels point at the centre (module docstring)."""
    h, w = level.logl.shape
    xs, ys, ux, uy = _edge_pixels(level.logl)
    cos2, sin2 = ux * ux - uy * uy, 2.0 * ux * uy
    cos2_2, sin2_2 = np.concatenate([cos2, cos2]), np.concatenate([sin2, sin2])
    found: list[np.ndarray] = []
    if xs.size == 0:
        return []
    for r in proposal_radii(max(r_min, 2.0), r_max):
        sigma_px = VOTE_SPREAD * r + 0.5
        b = max(1.0, 0.5 * sigma_px)
        bw, bh = int(math.ceil(w / b)), int(math.ceil(h / b))
        # Votes and their orientations (doubled angle): parallel lines vote along a ridge between them,
        # all with one orientation; a rim's voters point every way. Support counts the isotropic part.
        # Both ways along the gradient at once (a mirror ball's rim is brighter inside on one side
        # and darker on another): one vote array, three weighted counts.
        vx = np.concatenate([xs + r * ux, xs - r * ux]) * np.float32(1.0 / b)
        vy = np.concatenate([ys + r * uy, ys - r * uy]) * np.float32(1.0 / b)
        ok = (vx >= 0) & (vy >= 0) & (vx < bw) & (vy < bh)
        idx = vy[ok].astype(np.int32) * bw + vx[ok].astype(np.int32)
        # A rim at radius r' votes |r - r'| from the centre (the radii are RADIUS_STEP apart), and a
        # gradient's direction is a few degrees off on a real rim: a blur of VOTE_SPREAD r gathers them.
        sigma = sigma_px / b
        # One count at a time (a float64 bin array each, level-sized at the small radii).
        count, c2, s2 = (
            cv2.GaussianBlur(
                np.bincount(idx, weights=weights, minlength=bw * bh).reshape(bh, bw).astype(np.float32), (0, 0), sigma
            )
            for weights in (None, cos2_2[ok], sin2_2[ok])
        )
        # A peak of the blur holds 1 / (2 pi sigma^2) of the votes near it; a full rim casts 2 pi r.
        # (In place: the same float32 operations as count - magnitude, times the factor.)
        support = cv2.magnitude(c2, s2)
        del c2, s2
        np.subtract(count, support, out=support)
        del count
        support *= np.float32(sigma * sigma / r)
        peaks = (support >= cv2.dilate(support, np.ones((3, 3), np.uint8))) & (support > MIN_SUPPORT)
        py, px = np.nonzero(peaks)
        if px.size > PEAKS_PER_RADIUS:
            keep = np.argpartition(-support[py, px], PEAKS_PER_RADIUS)[:PEAKS_PER_RADIUS]
            py, px = py[keep], px[keep]
        found.append(
            np.stack(
                [(px + 0.5) * b - 0.5, (py + 0.5) * b - 0.5, np.full(px.size, r), support[py, px].astype(np.float64)],
                axis=1,
            )
        )
        del support, peaks  # not alongside the next radius' counts
    cands = np.concatenate(found) if found else np.zeros((0, 4))
    cands = cands[np.argsort(-cands[:, 3], kind="stable")]
    # Non-maximum suppression over centre and radius (vectorised: a few hundred peaks).
    n = cands.shape[0]
    keep = np.ones(n, bool)
    near = np.empty((n, n), bool)
    for i0 in range(0, n, NMS_BLOCK_ROWS):  # blocks of rows: the (n, n) float64 temporaries a block at a time
        a = cands[i0 : i0 + NMS_BLOCK_ROWS]
        dist = np.hypot(a[:, None, 0] - cands[None, :, 0], a[:, None, 1] - cands[None, :, 1])
        rmax = np.maximum(a[:, None, 2], cands[None, :, 2])
        near[i0 : i0 + NMS_BLOCK_ROWS] = (dist < 0.35 * rmax) & (
            np.abs(np.log(a[:, None, 2] / cands[None, :, 2])) < math.log(1.35)
        )
    for i in range(n):
        if keep[i]:
            keep[i + 1 :] &= ~near[i, i + 1 :]
    distinct = cands[keep]
    # The best of every octave of radius first (a small ball's rim has fewer pixels than the texture
    # of a large area: one ranking would drown it), then the rest by support.
    octave = np.floor(np.log2(distinct[:, 2] / max(r_min, 2.0))).astype(int)
    per_octave = max(2, max_proposals // (2 * (int(octave.max(initial=0)) + 1)))
    rank_in_octave = np.array([np.count_nonzero(octave[: k + 1] == octave[k]) for k in range(len(octave))], int)
    first = rank_in_octave <= per_octave
    order = np.concatenate([np.flatnonzero(first), np.flatnonzero(~first)])[:max_proposals]
    chosen = distinct[np.sort(order)]
    return [(float(x), float(y), float(r), float(sup)) for x, y, r, sup in chosen]


# --- evidence -------------------------------------------------------------------------------------


@dataclass
class Evidence:
    """A circle on the level (refitted) and how much it looks like a mirror ball's outline."""

    x: float
    y: float
    r: float
    score: float
    parts: dict = field(default_factory=dict)
    edge_points: np.ndarray | None = None  # (K, 2) crop px; NaN where no edge


def row_median(a: np.ndarray) -> np.ndarray:
    """np.median(a, axis=1) of a 2-D array, without its overhead (a partition of each row)."""
    n = a.shape[1]
    k = n // 2
    if n % 2:
        return np.partition(a, k, axis=1)[:, k]
    part = np.partition(a, (k - 1, k), axis=1)
    return 0.5 * (part[:, k - 1] + part[:, k])


def _polar(img: np.ndarray, x: float, y: float, r: float, angles: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """(len(angles), len(rho)) bilinear samples of img on rays from (x, y) at radii rho * r."""
    mx = (x + r * np.cos(angles)[:, None] * rho[None, :]).astype(np.float32)
    my = (y + r * np.sin(angles)[:, None] * rho[None, :]).astype(np.float32)
    return cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _inside_frame(x: float, y: float, r: float, angles: np.ndarray, rho: float, w: int, h: int) -> np.ndarray:
    px, py = x + rho * r * np.cos(angles), y + rho * r * np.sin(angles)
    return (px >= 0) & (py >= 0) & (px <= w - 1) & (py <= h - 1)


def _fit_circle(pts: np.ndarray, x: float, y: float, r: float, weights: np.ndarray) -> tuple[float, float, float]:
    """Geometric circle fit (Gauss-Newton, Tukey weights) from (x, y, r)."""
    p = np.array([x, y, r], np.float64)
    px, py = pts[:, 0].astype(np.float64), pts[:, 1].astype(np.float64)
    n = px.size
    jac = np.empty((3, n), np.float64)
    jac[2] = -1.0
    for _ in range(6):
        dx, dy = px - p[0], py - p[1]
        dist = np.maximum(np.hypot(dx, dy), 1e-9)
        res = dist - p[2]
        absres = np.abs(res)
        scale = max(0.3, 1.4826 * float(np.partition(absres, n // 2)[n // 2]))
        u = res / (4.685 * scale)
        wt = weights * np.maximum(1.0 - u * u, 0.0) ** 2
        if np.count_nonzero(wt) < 6:
            break
        # Normal equations of the Jacobian (-dx/d, -dy/d, -1): one 3 x n product a step.
        np.divide(-dx, dist, out=jac[0])
        np.divide(-dy, dist, out=jac[1])
        jw = jac * wt
        a = jw @ jac.T
        a.flat[::4] += 1e-9
        try:
            delta = np.linalg.solve(a, -(jw @ res))
        except np.linalg.LinAlgError:
            break
        p += delta
        if np.max(np.abs(delta)) < 1e-3:
            break
    return float(p[0]), float(p[1]), float(p[2])


CONSENSUS_TOLERANCE = 0.012  # of r: an edge point within this of a circle agrees with it
CIRCLE_CONSENSUS_TOLERANCE = (
    0.02  # ... of a circle, when the lens is unknown (inliers within 2x: an ellipse of axis ratio 1.06 is within 3 %)
)
CONSENSUS_TRIPLES = 96
OUTERMOST_VOTES = 0.9  # of the most agreed outline's votes: a larger outline with this many is the silhouette


@dataclass(frozen=True, eq=False)
class Lens:
    """Camera rays of a crop's pixels: ``rays(points (N, 2) crop px) -> unit vectors (N, 3)`` and the
    focal length in crop px. A sphere's outline is the cone of rays tangent to it (a circle on the
    sphere of directions; in the image an ellipse off the optical axis), three parameters like a
    circle's."""

    rays: object
    focal_px: float


def _consensus(pts: np.ndarray, x: float, y: float, r: float, lens: Lens | None = None) -> np.ndarray:
    """Inlier mask (N,) of the outline through three of the points (N, 2) that most points agree
    with, within CONSENSUS_TOLERANCE r (the larger of two about as agreed: the silhouette is the
    outermost contour). The outline is a circle, or with ``lens`` a sphere's cone of rays (the
    ellipse perspective gives, exact to the tolerance where a circle is not). Triples a third of
    the rim apart, so every outline is well conditioned."""
    n = pts.shape[0]
    # Without a lens a sphere off the optical axis is an ellipse a circle misses by up to ~3 % of r.
    tol = max(0.6, (CONSENSUS_TOLERANCE if lens is not None else CIRCLE_CONSENSUS_TOLERANCE) * r)
    if n < 12:
        return np.ones(n, bool)
    ang = np.arctan2(pts[:, 1] - y, pts[:, 0] - x)
    order = np.argsort(ang)
    k = np.arange(CONSENSUS_TRIPLES)
    # Deterministic spread-out triples: the first by a golden-ratio walk, the others a third around.
    i0 = (np.floor(k * 0.6180339887 * n) % n).astype(int)
    jit = (k * 7) % 5 - 2
    tri = order[np.stack([i0, (i0 + n // 3 + jit) % n, (i0 + 2 * n // 3 - jit) % n], axis=1)]
    if lens is not None:
        return _cone_consensus(pts, tri, x, y, r, tol, lens)
    a, b, c = pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]]
    d = 2.0 * (a[:, 0] * (b[:, 1] - c[:, 1]) + b[:, 0] * (c[:, 1] - a[:, 1]) + c[:, 0] * (a[:, 1] - b[:, 1]))
    ok = np.abs(d) > 1e-9
    d = np.where(ok, d, 1.0)
    sa, sb, sc = (a * a).sum(1), (b * b).sum(1), (c * c).sum(1)
    ux = (sa * (b[:, 1] - c[:, 1]) + sb * (c[:, 1] - a[:, 1]) + sc * (a[:, 1] - b[:, 1])) / d
    uy = (sa * (c[:, 0] - b[:, 0]) + sb * (a[:, 0] - c[:, 0]) + sc * (b[:, 0] - a[:, 0])) / d
    ur = np.hypot(a[:, 0] - ux, a[:, 1] - uy)
    ok &= (np.hypot(ux - x, uy - y) <= 0.3 * r) & (np.abs(ur - r) <= 0.3 * r)
    if not ok.any():
        return np.ones(n, bool)
    ux, uy, ur = ux[ok], uy[ok], ur[ok]
    dist = np.abs(np.hypot(pts[None, :, 0] - ux[:, None], pts[None, :, 1] - uy[:, None]) - ur[:, None])
    votes = (dist <= tol).sum(axis=1)
    near_best = votes >= OUTERMOST_VOTES * votes.max()
    best = int(np.argmax(np.where(near_best, ur, -np.inf)))
    return dist[best] <= 2.0 * tol


def _cone_consensus(
    pts: np.ndarray, tri: np.ndarray, x: float, y: float, r: float, tol: float, lens: Lens
) -> np.ndarray:
    """``_consensus`` for cones: a cone's axis a / cos(half angle) solves v_i . x = 1 for its three rays."""
    v = np.asarray(lens.rays(pts), np.float64)
    mats = v[tri]  # (K, 3, 3)
    ok = np.abs(np.linalg.det(mats)) > 1e-12
    if not ok.any():
        return np.ones(pts.shape[0], bool)
    sol = np.linalg.solve(mats[ok], np.ones((int(ok.sum()), 3, 1)))[..., 0]
    norm = np.linalg.norm(sol, axis=1)
    good = (norm > 1.0) & (sol[:, 2] > 0)
    if not good.any():
        return np.ones(pts.shape[0], bool)
    axis = sol[good] / norm[good, None]
    half = np.arccos(1.0 / norm[good])
    # Angle off each cone in image px; the half angle as a radius in px (for "the larger").
    dist = np.abs(np.arccos(np.clip(axis @ v.T, -1.0, 1.0)) - half[:, None]) * lens.focal_px
    size = np.tan(half) * lens.focal_px
    centre = np.asarray(lens.rays(np.array([[x, y]], np.float64)), np.float64)[0]
    off_px = np.arccos(np.clip(axis @ centre, -1.0, 1.0)) * lens.focal_px
    ok_size = (np.abs(size - r) <= 0.3 * r) & (off_px <= 0.3 * r)
    if not ok_size.any():
        return np.ones(pts.shape[0], bool)
    votes = np.where(ok_size, (dist <= tol).sum(axis=1), -1)
    near_best = votes >= OUTERMOST_VOTES * votes.max()
    best = int(np.argmax(np.where(near_best, size, -np.inf)))
    return dist[best] <= 2.0 * tol


def rim_edges(
    logl: np.ndarray, x: float, y: float, r: float, band: float, n_angles: int, *, steps_only: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(edge points (K, 2) px, NaN where none; log-luminance steps (K,); rays inside the frame (K,))
    of the outermost strong radial step within ``band`` (fraction of r) of the circle on each ray.

    A refit walks: where the steepest point is the band's end (the edge lies beyond), that end is
    taken. ``steps_only``: a maximum on the band's end is a slope running on past it (a smooth
    gradient), no step, and its ray has none (for measuring closure, not for walking)."""
    h, w = logl.shape
    angles = (np.arange(n_angles) + 0.5) * (2 * math.pi / n_angles)
    step_px = 0.5
    half = band * r + 3.0
    off = np.arange(-half, half + 1e-9, step_px)
    rho = 1.0 + off / r
    raw = _polar(logl, x, y, r, angles, rho).astype(np.float64)
    # The ray's pixel noise (robust: differences 1 px apart); a silhouette step stands above it.
    noise = 1.4826 * row_median(np.abs(raw[:, 2:] - raw[:, :-2])) / math.sqrt(2.0)
    prof = cv2.GaussianBlur(
        raw, (0, 0), sigmaX=PROFILE_SIGMA_PX / step_px, sigmaY=0.6
    )  # along the ray, a little across
    d = np.empty_like(prof)  # np.gradient along the ray, written out (cheaper)
    d[:, 1:-1] = 0.5 * (prof[:, 2:] - prof[:, :-2])
    d[:, 0], d[:, -1] = prof[:, 1] - prof[:, 0], prof[:, -1] - prof[:, -2]
    in_band = np.abs(off) <= band * r
    ad = np.where(in_band[None, :], np.abs(d), 0.0)
    peak = ad.max(axis=1, keepdims=True)
    # The outermost local maximum reaching half the ray's strongest: a mirror ball's reflected
    # edges crowd just inside its rim, the silhouette is the last step before the background.
    local = np.zeros_like(ad, bool)
    local[:, 1:-1] = (ad[:, 1:-1] >= ad[:, :-2]) & (ad[:, 1:-1] >= ad[:, 2:])
    if steps_only:
        local &= (np.abs(off) < band * r - 0.5 * step_px)[None, :]
    strong = local & (ad >= OUTERMOST_FRACTION * peak) & (ad > 1e-4)
    n = len(off)
    found = strong.any(axis=1)
    idx = np.where(found, n - 1 - np.argmax(strong[:, ::-1], axis=1), np.argmax(ad, axis=1))
    idx = np.clip(idx, 1, n - 2)
    rows = np.arange(n_angles)
    y0, y1, y2 = ad[rows, idx - 1], ad[rows, idx], ad[rows, idx + 1]
    den = y0 - 2 * y1 + y2
    frac = np.clip(
        np.where(np.abs(den) > 1e-12, 0.5 * (y0 - y2) / np.where(np.abs(den) > 1e-12, den, 1.0), 0.0), -0.5, 0.5
    )
    t = r + off[idx] + frac * step_px
    k = int(round(2.0 / step_px))
    i_in = np.clip(idx - k, 0, n - 1)
    i_out = np.clip(idx + k, 0, n - 1)
    steps = np.abs(prof[rows, i_in] - prof[rows, i_out])
    if steps_only:
        # A step, not a slope: the derivative peaks at the edge well above its level along the ray
        # (a smooth gradient, a blurred background, has no such peak, only noise on a plateau).
        level = row_median(np.abs(d))
        found &= ad[rows, idx] >= EDGE_PEAK_RATIO * np.maximum(level, 1e-9)
    steps = np.where((found | (not steps_only)) & (steps >= NOISE_STEPS * noise), steps, 0.0)
    inside = _inside_frame(x, y, r, angles, 1.0 + band, w, h) & _inside_frame(
        x, y, r, angles, max(0.0, 1.0 - band), w, h
    )
    pts = np.stack([x + t * np.cos(angles), y + t * np.sin(angles)], axis=1)
    pts[~inside] = np.nan
    return pts, np.where(inside, steps, 0.0), inside


MAX_AXIS_RATIO = 1.2
BACKGROUND_RINGS = (1.1, 1.2)  # the specificity test's circles (r times); a texture closes both
START_SPREAD = 1.07  # judge's extra refit starts: r times and over this (and its square)
OUTERMOST_CLOSURE = 0.85  # fits this closed (of the most closed) compete on size
OUTERMOST_FRACTION = 0.2  # of a ray's strongest step: weaker steps further out can be the silhouette
MIN_RIM_STEP = 0.04  # ln units (4 %): a silhouette step; JPEG noise on a flat wall stays below
NOISE_STEPS = 2.5  # ... and a step is this many times the ray's pixel noise
EDGE_PEAK_RATIO = 1.3  # a rim's derivative peak over the ray's median derivative
PROFILE_SIGMA_PX = 0.8  # the rim profiles' smoothing along the ray (JPEG noise, aliasing)


def refit(
    logl: np.ndarray, x: float, y: float, r: float, bands=(0.15, 0.06), n_angles: int = 96, lens: Lens | None = None
) -> tuple[float, float, float, np.ndarray, np.ndarray, np.ndarray]:
    """The circle refitted to its rim's edges, band by band: (x, y, r, points, steps, inside)."""
    pts = steps = inside = None
    trusted = np.ones(n_angles, bool)
    for band in bands:
        pts, steps, inside = rim_edges(logl, x, y, r, band, n_angles)
        ok = inside & (steps >= MIN_RIM_STEP) & np.isfinite(pts[:, 0])
        if np.count_nonzero(ok & trusted) >= 12:
            ok &= trusted
        if np.count_nonzero(ok) < 8:
            break
        # Unweighted: a strong reflected edge inside the rim must not outvote a faint silhouette; and
        # from the circle most rays agree on (a consensus), so that a reflected arc where the rim has
        # no step (dark on dark) cannot pull the fit inwards. Rays that disagreed in the widest band
        # stay out of the narrower ones (where that arc would be all they could see).
        rays = np.flatnonzero(ok)
        inliers = _consensus(pts[rays], x, y, r, lens)
        if band == bands[0]:
            trusted = np.zeros(n_angles, bool)
            trusted[rays[inliers]] = True
        nx, ny, nr = _fit_circle(pts[rays[inliers]], x, y, r, np.ones(int(np.count_nonzero(inliers))))
        if not (math.isfinite(nx) and nr > 1.0) or math.hypot(nx - x, ny - y) > 0.5 * r or abs(nr - r) > 0.4 * r:
            break
        x, y, r = nx, ny, nr
    return x, y, r, pts, steps, inside


def fit_conic(pts: np.ndarray, x: float, y: float, r: float) -> tuple[float, float, float, float, float]:
    """(x, y, a, b, phi) of the ellipse best fitting the points near circle (x, y, r) (within 6 %), or
    the circle itself: a sphere off the optical axis projects to an ellipse (long axis towards the
    image centre, up to MAX_AXIS_RATIO for the lenses people use)."""
    ok = np.isfinite(pts[:, 0])
    near = ok & (np.abs(np.hypot(pts[:, 0] - x, pts[:, 1] - y) - r) <= 0.06 * r)
    if np.count_nonzero(near) >= 12:
        (cx, cy), (d1, d2), ang = cv2.fitEllipseDirect(pts[near].astype(np.float32))
        a, b = 0.5 * max(d1, d2), 0.5 * min(d1, d2)
        if (
            np.isfinite(a)
            and b > 0
            and a / b <= MAX_AXIS_RATIO
            and math.hypot(cx - x, cy - y) <= 0.05 * r
            and abs(0.5 * (a + b) - r) <= 0.05 * r
        ):
            phi = math.radians(ang) + (0.0 if d1 >= d2 else 0.5 * math.pi)
            return float(cx), float(cy), float(a), float(b), phi
    return x, y, r, r, 0.0


def conic_residuals(pts: np.ndarray, conic: tuple[float, float, float, float, float]) -> np.ndarray:
    """Approximate signed distances (N,) of points (N, 2) from the ellipse (outside > 0; NaN kept)."""
    x, y, a, b, phi = conic
    dx, dy = pts[:, 0] - x, pts[:, 1] - y
    ang = np.arctan2(dy, dx) - phi
    return np.hypot(dx, dy) - 1.0 / np.sqrt((np.cos(ang) / a) ** 2 + (np.sin(ang) / b) ** 2)


def rim_closure(
    conic: tuple[float, float, float, float, float],
    pts: np.ndarray,
    steps: np.ndarray,
    inside: np.ndarray,
    *,
    crop_photo: bool,
    blind: np.ndarray | None = None,
) -> tuple[float, float]:
    """(closure, fraction of the rim inside the frame): the fraction of the rim's rays (inside the
    frame, and not ``blind``: clipped on both sides, where no step can show) with a silhouette step on
    the outline that continues on a neighbouring ray."""
    r = 0.5 * (conic[2] + conic[3])
    n_in = int(np.count_nonzero(inside))
    inside_fraction = n_in / max(len(inside), 1)
    if blind is not None and blind.any():
        seen = inside & ~blind
        # At most half the rim may be unseen: less than that is no outline (a glare, a window).
        n_in = max(int(np.count_nonzero(seen)), n_in // 2)
    res = np.nan_to_num(conic_residuals(pts, conic), nan=1e9)
    on = inside & (np.abs(res) <= max(0.6, 0.02 * r)) & (steps >= MIN_RIM_STEP)
    # A silhouette is a continuous contour: neighbouring rays' edges agree to a fraction of a pixel;
    # edges of a texture that happen to lie within the tolerance scatter.
    smooth = np.zeros_like(on)
    for k in (1, -1):
        smooth |= on & np.roll(on, k) & (np.abs(res - np.roll(res, k)) <= CONTINUITY_PX)
    closure = float(np.count_nonzero(smooth)) / max(n_in, 1)
    # A disc cut by the frame is a ball only in a crop of one; elsewhere its unseen rim is no rim.
    if inside_fraction < 0.97 and not crop_photo:
        closure *= inside_fraction
    if inside_fraction < 0.55:
        closure *= inside_fraction / 0.55
    return closure, inside_fraction


# --- sources and normalised crops -----------------------------------------------------------------


CLIPPED_CODE = 250  # an 8-bit code at or above this is taken as clipped


class LuminanceSource:
    """Linear luminance of a photo, made on demand for pixel boxes and small levels.

    From linear RGB (H, W, 3) float, a linear luminance (H, W) float, or display-referred 8-bit grey
    (H, W) uint8 (an sRGB frame's ``gray``: its luminance is looked up, never made for the whole
    photo at float precision)."""

    def __init__(self, image: np.ndarray | None = None, *, gray8: np.ndarray | None = None) -> None:
        self._octaves: dict = {}
        if gray8 is not None:
            self._gray8 = np.ascontiguousarray(gray8)
            self._image = None
            h, w = self._gray8.shape
        else:
            img = np.asarray(image)
            self._gray8 = None
            self._image = img
            h, w = img.shape[:2]
        self.width, self.height = int(w), int(h)

    @property
    def is_gray8(self) -> bool:
        return self._gray8 is not None

    def box(self, x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
        """Luminance (y1 - y0, x1 - x0) float32 of a box (clipped to the photo by the caller)."""
        if self._gray8 is not None:
            return _SRGB8_LUM[self._gray8[y0:y1, x0:x1]]
        img = self._image[y0:y1, x0:x1]
        if img.ndim == 2:
            return np.ascontiguousarray(img, dtype=np.float32)
        img = img.astype(np.float32, copy=False)
        return np.ascontiguousarray(
            img[..., 0] * np.float32(0.2126) + img[..., 1] * np.float32(0.7152) + img[..., 2] * np.float32(0.0722)
        )

    def _octave(self, k: int, clipped: bool = False) -> np.ndarray:
        """The 8-bit grey (or its clipped mask, 0 / 255) area-averaged by k (a power of 2), made once:
        a large box is then cut from a small level instead of averaged from the photo (OpenCV's area
        resize by a fractional factor is its slow path; by 2 it is fast)."""
        key = (k, clipped)
        if k == 1:
            # (Not kept: a box of the photo's own mask is thresholded where it is needed.)
            return cv2.threshold(self._gray8, CLIPPED_CODE - 1, 255, cv2.THRESH_BINARY)[1] if clipped else self._gray8
        if key not in self._octaves:
            prev = self._octave(k // 2, clipped)
            h2, w2 = max(1, prev.shape[0] // 2), max(1, prev.shape[1] // 2)
            # Exactly 2:1 (an odd last row or column is left out): pixel i of octave k is photo pixels k i to k i + k - 1.
            self._octaves[key] = cv2.resize(prev[: 2 * h2, : 2 * w2], (w2, h2), interpolation=cv2.INTER_AREA)
        return self._octaves[key]

    def _octave_box(self, x0: int, y0: int, x1: int, y1: int, scale: float) -> tuple[int, int, int, int, int]:
        """(k, box in octave k's px) for a box of the photo wanted at ``scale``: the coarsest octave
        at least twice as fine as the wanted scale (its own averaging then still area-averages)."""
        k = 1
        while k * 4 * scale <= 1.0 and k < 64:
            k *= 2
        return k, x0 // k, y0 // k, -(-x1 // k), -(-y1 // k)

    def clipped(self, x0: int, y0: int, x1: int, y1: int, size: tuple[int, int]) -> np.ndarray | None:
        """Fraction (size[1], size[0]) float32 of each output pixel's photo pixels that are clipped
        (8-bit code >= CLIPPED_CODE: no information; JPEG ringing keeps a clipped area a few codes
        below 255), or None for linear images (no clip level known)."""
        if self._gray8 is None:
            return None
        # 0 / 255 in uint8 and area-averaged as such (a float mask of a large box costs more than its crop).
        k, bx0, by0, bx1, by1 = self._octave_box(x0, y0, x1, y1, size[0] / max(x1 - x0, 1))
        if k == 1:
            hit = cv2.threshold(self._gray8[y0:y1, x0:x1], CLIPPED_CODE - 1, 255, cv2.THRESH_BINARY)[1]
        else:
            hit = self._octave(k, clipped=True)[by0:by1, bx0:bx1]
        if hit.shape[1] != size[0] or hit.shape[0] != size[1]:
            hit = cv2.resize(hit, size, interpolation=cv2.INTER_AREA)
        return hit.astype(np.float32) * np.float32(1.0 / 255.0)

    def resized(self, x0: int, y0: int, x1: int, y1: int, scale: float) -> np.ndarray:
        """The box area-averaged by ``scale`` (<= 1): for uint8 grey the averaging is of the display
        values, then linearised (cheaper, and only the search sees it)."""
        if scale >= 1.0:
            return self.box(x0, y0, x1, y1)
        size = (max(1, round((x1 - x0) * scale)), max(1, round((y1 - y0) * scale)))
        if self._gray8 is not None:
            k, bx0, by0, bx1, by1 = self._octave_box(x0, y0, x1, y1, scale)
            small = cv2.resize(self._octave(k)[by0:by1, bx0:bx1], size, interpolation=cv2.INTER_AREA)
            return _SRGB8_LUM[small]
        img = self._image[y0:y1, x0:x1]
        small = cv2.resize(np.ascontiguousarray(img, dtype=np.float32), size, interpolation=cv2.INTER_AREA)
        if small.ndim == 2:
            return small
        return np.ascontiguousarray(
            small[..., 0] * np.float32(0.2126) + small[..., 1] * np.float32(0.7152) + small[..., 2] * np.float32(0.0722)
        )


def _srgb8_luminance_lut() -> np.ndarray:
    x = np.arange(256, dtype=np.float64) / 255.0
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


_SRGB8_LUM = _srgb8_luminance_lut()


def level_of(source: LuminanceSource, long_side_px: int = SEARCH_LONG_SIDE_PX) -> SearchLevel:
    """The search level of a whole photo."""
    w, h = source.width, source.height
    scale = min(1.0, long_side_px / max(h, w))
    lum = source.resized(0, 0, w, h, scale)
    return SearchLevel(lum, log_luminance(lum), lum.shape[1] / w, (w, h))


@dataclass(frozen=True, eq=False)
class Crop:
    """A box of the photo at its own scale: level px = (photo px - (x0, y0) + 0.5) * scale - 0.5."""

    logl: np.ndarray
    x0: int
    y0: int
    scale: float
    clipped: np.ndarray | None = None  # fraction of each pixel clipped in the photo (None: unknown)

    def from_photo(self, x, y, r):
        s = self.scale
        return (x - self.x0 + 0.5) * s - 0.5, (y - self.y0 + 0.5) * s - 0.5, r * s

    def to_photo(self, x, y, r):
        s = self.scale
        return (x + 0.5) / s - 0.5 + self.x0, (y + 0.5) / s - 0.5 + self.y0, r / s


def crop_around(
    source: LuminanceSource,
    x: float,
    y: float,
    r: float,
    *,
    radius_px: float,
    margin: float = 1.6,
    log_floor_from: np.ndarray | None = None,
) -> Crop:
    """The photo around circle (x, y, r) (photo px), +- margin r, scaled so that r is ``radius_px``
    (never enlarged), as log luminance."""
    x0, y0 = max(0, int(math.floor(x - margin * r))), max(0, int(math.floor(y - margin * r)))
    x1, y1 = (
        min(source.width, int(math.ceil(x + margin * r)) + 1),
        min(source.height, int(math.ceil(y + margin * r)) + 1),
    )
    scale = min(1.0, radius_px / max(r, 1e-9))
    if source.is_gray8 and scale < 1.0:
        # Whole pixels of the octave the box is cut from (crop px stay exactly photo px x scale).
        k = source._octave_box(x0, y0, x1, y1, scale)[0]
        x0, y0 = x0 // k * k, y0 // k * k
        x1, y1 = min(source.width, -(-x1 // k) * k), min(source.height, -(-y1 // k) * k)
    lum = source.resized(x0, y0, x1, y1, scale)
    sx = lum.shape[1] / max(x1 - x0, 1)
    clipped = source.clipped(x0, y0, x1, y1, (lum.shape[1], lum.shape[0]))
    if clipped is not None and not clipped.any():
        clipped = None
    return Crop(_log_with_floor(lum, log_floor_from), x0, y0, sx, clipped)


def _log_with_floor(lum: np.ndarray, reference: np.ndarray | None) -> np.ndarray:
    if reference is None:
        return log_luminance(lum)
    sub = reference[:: max(1, reference.shape[0] // 128), :: max(1, reference.shape[1] // 128)]
    floor = max(float(np.median(sub)) * 1e-3, float(sub.max()) * 1e-6, 1e-9)
    return np.log(lum + np.float32(floor)).astype(np.float32)


# --- evidence on normalised crops ----------------------------------------------------------------

CONTINUITY_PX = 0.4  # crop px: two neighbouring rays' silhouette points differ by less
EVIDENCE_RADIUS_PX = 48.0  # every candidate is judged on a crop where its radius is this (or less)
RIM_LENGTH_PX = 25.0  # closure counts fully from rims of a few times this radius (more samples)
DETAIL_BLUR_FRACTION = 16.0  # fine detail is what a blur at r / this leaves out
DETAIL_PERCENTILE = 75.0  # of |grad ln L| in the disc: its reflected edges, not its smooth gradients
DETAIL_FULL = 12.0  # that percentile x r, of a disc that reflects a world, in a photo of ...
DETAIL_SPAN_REFERENCE = 3.0  # ... this 2-98 % span of log luminance or more (a photo of normal contrast)
RICHNESS_FULL = 0.7  # the disc's 5-95 % log-luminance span / the photo's 2-98 % span
DETAIL_POWER = 2.0  # a disc with half a world's detail is a quarter as much a mirror (printed, textured discs)
MINIFY_FULL = 2.5  # disc detail / surroundings' detail of a ball in a full frame
MINIFY_NEUTRAL = 1.0  # the same, unknown (a crop: no surroundings): no evidence against
# How the evidence combines (each factor in [0, 1]): closure to this power, and the floors below
# which the world, compression and minification factors do not take the score.
CLOSURE_POWER = 2.0
WORLD_FLOOR = 0.05
SQUEEZE_FLOOR = 0.1
MINIFY_FLOOR = 0.5
BLIND_OFFSET = 0.04  # a rim ray is blind when clipped at this fraction of r inside and outside
MIN_UNCLIPPED = 0.25  # of a disc's samples, to measure its detail on the unclipped ones only


def judge(
    crop: Crop,
    x: float,
    y: float,
    r: float,
    *,
    photo_span: float,
    radius_photo_px: float,
    crop_photo: bool,
    fixed: bool = False,
    quick: bool = False,
    lens: Lens | None = None,
) -> Evidence:
    """Refit (x, y, r) (crop px) to its rim (``fixed``: as it is, a given circle) and weigh the evidence
    that it is a mirror ball's outline (module docstring). ``quick``: one start, two bands, closure
    and the reflected world only (a first look that chooses whom to judge in full)."""
    logl = crop.logl
    n_ang = int(np.clip(2 * math.pi * r / 2.0, 48 if quick else 64, 96 if quick else 192))
    closure, inside_fraction, conic, pts = _outline(
        logl, x, y, r, n_ang, crop_photo=crop_photo, fixed=fixed, quick=quick, clipped=crop.clipped, lens=lens
    )
    x, y, r = conic[0], conic[1], 0.5 * (conic[2] + conic[3])  # the outline's centre and mean radius
    detail, detail_out, richness = _reflected_world(logl, x, y, r, photo_span, around=not quick, clipped=crop.clipped)
    length = 1.0 - math.exp(-radius_photo_px / RIM_LENGTH_PX)
    # The ball reflects the photo's own world: in a photo of low contrast (over-exposed: its log range
    # a fifth of a normal one's) its detail is low as well, and is weighed against that contrast.
    contrast = max(1.0, DETAIL_SPAN_REFERENCE / max(photo_span, 1e-6))
    world = min(1.0, detail * contrast / DETAIL_FULL) ** DETAIL_POWER * min(1.0, richness / RICHNESS_FULL)
    score = closure**CLOSURE_POWER * length * (WORLD_FLOOR + (1.0 - WORLD_FLOOR) * world)
    parts = {
        "closure": closure,
        "rim_length": length,
        "detail": detail,
        "richness": richness,
        "rim_inside_frame": inside_fraction,
        "axis_ratio": conic[2] / conic[3],
    }
    if not quick:
        background = _closure_around(logl, x, y, r, n_ang, crop_photo=crop_photo)
        compression, ring_detail = _compression(logl, x, y, r)
        minify = (
            MINIFY_NEUTRAL
            if not math.isfinite(detail_out)
            else float(np.clip(detail / max(detail_out, 1e-6) / MINIFY_FULL, 0.0, 1.0))
        )
        squeeze = float(np.clip((compression - 0.5) / 0.3, 0.0, 1.0))
        # Gradient directions say something only where the ring they are measured in has gradients
        # (in log units as measured: directions stand out of the pixel noise, whatever the contrast):
        # a textured disc's blocks are strong there and unsqueezed; a washed-out or smooth
        # reflection's rim ring is neither compressed nor not (the world factor judges its flatness).
        informative = min(1.0, ring_detail / DETAIL_FULL)
        score *= (
            math.sqrt(1.0 - background)
            * (1.0 - informative * (1.0 - SQUEEZE_FLOOR) * (1.0 - squeeze))
            * (MINIFY_FLOOR + (1.0 - MINIFY_FLOOR) * minify)
        )
        parts.update(
            {
                "closure_around": background,
                "detail_out": detail_out,
                "minification": minify,
                "compression": compression,
                "ring_detail": ring_detail,
            }
        )
    return Evidence(x, y, r, float(score), parts, pts)


def _blind_rays(clipped: np.ndarray | None, conic, n_ang: int) -> np.ndarray | None:
    """Rays (n_ang,) of the rim clipped just inside and just outside it (None: nothing clipped)."""
    if clipped is None:
        return None
    x, y, a, b, _ = conic
    r = 0.5 * (a + b)
    angles = (np.arange(n_ang) + 0.5) * (2 * math.pi / n_ang)
    both = _polar(clipped, x, y, r, angles, np.array([1.0 - BLIND_OFFSET, 1.0 + BLIND_OFFSET], np.float64))
    return (both >= 0.5).all(axis=1)


def _outline(logl, x, y, r, n_ang, *, crop_photo, fixed, quick, clipped=None, lens=None):
    """(closure, rim inside the frame, conic, edge points) of the outline fitted from (x, y, r)."""
    # Proposal radii are RADIUS_STEP apart and a reflected edge inside the rim can hold a refit: start
    # from the proposal and a little outside and inside it.
    starts = (r,) if fixed or quick else (r / START_SPREAD, r, START_SPREAD * r, START_SPREAD**2 * r)
    bands = (0.1, 0.04) if quick else (0.1, 0.05, 0.03, 0.02)
    fits = []
    for start_r in starts:
        if fixed:
            pts, steps, inside = rim_edges(logl, x, y, r, 0.03, n_ang, steps_only=True)
            conic = (x, y, r, r, 0.0)
        else:
            fx, fy, fr, pts, steps, inside = refit(logl, x, y, start_r, bands=bands, n_angles=n_ang, lens=lens)
            pts, steps, inside = rim_edges(logl, fx, fy, fr, bands[-1], n_ang, steps_only=True)
            conic = fit_conic(pts, fx, fy, fr)
        blind = _blind_rays(clipped, conic, n_ang)
        closure, inside_fraction = rim_closure(conic, pts, steps, inside, crop_photo=crop_photo, blind=blind)
        fits.append((closure, inside_fraction, conic, pts))
    # The silhouette is the outermost contour (reflections lie inside it): of fits about as closed
    # as the most closed one, the largest.
    top = max(f[0] for f in fits)
    return max((f for f in fits if f[0] >= OUTERMOST_CLOSURE * top), key=lambda f: f[2][2] + f[2][3])


def _closure_around(logl, x, y, r, n_ang, *, crop_photo) -> float:
    """Specificity: the closure test on circles a little outside. A texture, clutter or a lamp's glow
    that happens to hold a circle holds its neighbours too (a chance edge closes one of them at
    most); a silhouette is one contour."""
    background = 1.0
    for k in BACKGROUND_RINGS:
        pts, steps, inside = rim_edges(logl, x, y, k * r, 0.03, n_ang, steps_only=True)
        background = min(
            background, rim_closure((x, y, k * r, k * r, 0.0), pts, steps, inside, crop_photo=crop_photo)[0]
        )
    return background


def _reflected_world(logl, x, y, r, photo_span, *, around: bool, clipped=None) -> tuple[float, float, float]:
    """(detail, detail around, richness) of the disc: DETAIL_PERCENTILE of |grad ln L| x r inside
    (rho < 0.9) and, with ``around``, in 1.15 < rho < 1.5 (NaN where too little of it is in the
    frame); the disc's 5-95 % span of ln L over the photo's."""
    ang = np.arange(128) * (2 * math.pi / 128)
    rho = np.linspace(0.05, 0.9, 18)
    disc = _polar(logl, x, y, r, ang, rho)
    dlo, dhi = np.percentile(disc, [5, 95])
    richness = float(dhi - dlo) / max(photo_span, 1e-6)
    # Fine detail: the gradients of what a blur at r / 16 leaves out. The reflected world is sharp;
    # a matte ball's shading, a lamp's falloff or a vignette is smooth.
    fine = logl - cv2.GaussianBlur(logl, (0, 0), max(1.0, r / DETAIL_BLUR_FRACTION))
    gmag = cv2.magnitude(cv2.Sobel(fine, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(fine, cv2.CV_32F, 0, 1, ksize=3))
    # Clipped pixels carry no detail, seen or not: detail is measured where the photo has some.
    disc_g = _polar(gmag, x, y, r, ang, rho)
    if clipped is not None:
        disc_g = _unclipped(disc_g, _polar(clipped, x, y, r, ang, rho))
    detail = float(np.percentile(disc_g, DETAIL_PERCENTILE)) / 8.0 * r
    detail_out = float("nan")
    if around:
        # Minification: the disc holds a hemisphere and more of the world the photo shows around
        # it, shrunk, so it has more edges per pixel than its surroundings (a crop has none).
        rho_out = np.linspace(1.15, 1.5, 8)
        ring = _polar(gmag, x, y, r, ang, rho_out)
        seen = np.broadcast_to(_inside_frame(x, y, r, ang, 1.5, logl.shape[1], logl.shape[0])[:, None], ring.shape)
        if clipped is not None and np.count_nonzero(seen & (_polar(clipped, x, y, r, ang, rho_out) < 0.5)) >= 64:
            seen = seen & (_polar(clipped, x, y, r, ang, rho_out) < 0.5)
        if np.count_nonzero(seen) >= 64:
            detail_out = float(np.percentile(ring[seen], DETAIL_PERCENTILE)) / 8.0 * r
    return detail, detail_out, richness


def _unclipped(values: np.ndarray, clipped: np.ndarray) -> np.ndarray:
    """The values whose pixels are mostly unclipped, when at least MIN_UNCLIPPED of them are (a
    fully clipped disc, a lamp, has no detail to measure: all its values stand)."""
    keep = clipped < 0.5
    return values[keep] if np.count_nonzero(keep) >= MIN_UNCLIPPED * keep.size else values.ravel()


def _compression(logl, x, y, r) -> tuple[float, float]:
    """(share of the radial in the log-luminance gradient energy in 0.75 < rho < 0.97 (0.5:
    isotropic), the ring's detail: the 75th percentile of its gradient magnitude x r, as ``detail``)."""
    rho_c = np.linspace(0.75, 0.97, 12)
    n_c = 256
    ring = _polar(logl, x, y, r, np.arange(n_c) * (2 * math.pi / n_c), rho_c).astype(np.float64)
    d_rad = np.diff(ring, axis=1) / ((rho_c[1] - rho_c[0]) * r)
    d_tan = (np.roll(ring, -1, axis=0) - ring)[:, :-1] / ((2 * math.pi / n_c) * rho_c[None, :-1] * r)
    er, et = float(np.sum(d_rad**2)), float(np.sum(d_tan**2))
    ring_detail = float(np.percentile(np.hypot(d_rad, d_tan[:, : d_rad.shape[1]]), DETAIL_PERCENTILE)) * r
    return er / max(er + et, 1e-12), ring_detail
