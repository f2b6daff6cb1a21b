"""The silhouette of a found ball near full resolution: every step near the rim, and the outline most rays lie on.

The search judges a ball on a crop where its radius is 48 px, good to about 1 % of r, but a ball
whose rim is faint on one side can come out of it several per cent off: on a dark frame the top of
the rim is as dark as the post behind it (a mirror's rim reflects what is right behind the ball, so
inside and outside agree there: no step), and the sky reflected just inside it is the strongest
step on those rays. Taking one step per ray (the strongest, or the outermost strong one) then bends
the outline onto that reflection, and a least-squares fit follows it.

Here every ray keeps several candidate steps (``rim_candidates``: the local maxima of the radial
log-luminance derivative within a band of the search's outline, above the ray's noise), and the
outline is the one the most *rays* lie on (``rim_consensus``: outlines through three rays a third
of the rim apart, each ray with any of its candidates; a circle, or with the lens the sphere's cone
of rays, an ellipse off the optical axis; a ray's vote is its nearest candidate's biweight, 1 on
the outline and 0 a tolerance of ~1 px away). A real silhouette is one sharp contour all round,
so the rays where it shows (where the ball stands against the background) fix it to a pixel; a
reflected arc inside the rim, a stand or a shadow below it, or texture outside agree with an
outline only over their own sector, and an outline through them passes near the true rim's rays
without lying on them.

Pure numpy and OpenCV on arrays; pixels, the centre of pixel (0, 0) at (0, 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from gleam_node.pose.ballsearch import row_median

STEP_PX = 0.5  # sampling step along a ray
PROFILE_SIGMA_PX = 1.0  # smoothing along the ray before the derivative (JPEG noise, demosaicing)
STEP_SPAN_PX = 2.0  # a candidate's step: the smoothed profile this far inside minus outside
MIN_STEP_LOG = 0.03  # ln units: a step below this is noise on a flat wall
NOISE_STEPS = 2.5  # ... and it is this many times the ray's pixel noise
MAX_PER_RAY = 6  # candidates kept per ray (the strongest steps)
HYPOTHESES = 384
TOLERANCE_PX = 1.25  # a candidate within this of an outline (at least; or TOLERANCE_FRACTION of r) agrees
TOLERANCE_FRACTION = 0.004
NEAR_BEST_VOTES = 1.0  # outlines with this share of the best's votes compete on size (1: only a tie)
MIN_AGREEING_RAYS = 0.3  # of the rays in the frame: fewer is no consensus
CONE_SLACK = 2.0
VOTE_BLOCK_OUTLINES = 64


@dataclass(frozen=True)
class RimCandidates:
    """Per ray (n_rays,) the candidate edge points (n_rays, MAX_PER_RAY, 2) px (NaN where none),
    their log-luminance steps (same, 0 where none), and whether the ray's band lies in the image."""

    points: np.ndarray
    steps: np.ndarray
    inside: np.ndarray


def rim_candidates(
    lum: np.ndarray, logl: np.ndarray, x: float, y: float, radius_at, band_px: float, n_rays: int
) -> RimCandidates:
    """Candidate silhouette steps on ``n_rays`` rays from (x, y), within ``band_px`` of the outline
    whose radius along angle a is ``radius_at(a)`` (angles (n_rays,) radians -> px). Steps are found
    in log luminance (a faint rim against a dark background counts as much as a bright one) and
    placed at the half level of the *linear* profile STEP_SPAN_PX either side of them (blur is
    linear: for a symmetric blur of a step that is the edge; a log-derivative peak leans to the
    dark side, and a window about it keeps some of that lean when the blur is wide, ~0.4 px at a
    blur of 0.8 px: the consensus needs the outline to a pixel, the polish places it)."""
    h, w = logl.shape
    ang = (np.arange(n_rays) + 0.5) * (2 * math.pi / n_rays)
    expect = np.asarray(radius_at(ang), dtype=np.float64)
    pad = STEP_SPAN_PX + 3.0 * PROFILE_SIGMA_PX
    off = np.arange(-band_px - pad, band_px + pad + 1e-9, STEP_PX)
    tt = np.maximum(expect[:, None] + off[None, :], 0.5)
    cos, sin = np.cos(ang)[:, None], np.sin(ang)[:, None]
    mx = (x + tt * cos).astype(np.float32)
    my = (y + tt * sin).astype(np.float32)
    raw = cv2.remap(logl, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    lin = cv2.remap(lum, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    # The ray's pixel noise (robust: differences a pixel apart); a silhouette step stands above it.
    lag = int(round(1.0 / STEP_PX))
    noise = 1.4826 * row_median(np.abs(raw[:, lag:] - raw[:, :-lag])) / math.sqrt(2.0)
    ksize = 2 * int(math.ceil(3.0 * PROFILE_SIGMA_PX / STEP_PX)) + 1
    kern = cv2.getGaussianKernel(ksize, PROFILE_SIGMA_PX / STEP_PX, cv2.CV_32F)
    one = np.ones((1, 1), np.float32)
    prof = cv2.sepFilter2D(raw, cv2.CV_32F, kern, one, borderType=cv2.BORDER_REPLICATE)
    lin = cv2.sepFilter2D(lin, cv2.CV_32F, kern, one, borderType=cv2.BORDER_REPLICATE)
    n_t = off.size
    ad = np.zeros_like(prof)
    ad[:, 1:-1] = np.abs(prof[:, 2:] - prof[:, :-2])
    k = int(round(STEP_SPAN_PX / STEP_PX))
    step = np.zeros_like(prof)
    step[:, k:-k] = np.abs(prof[:, : n_t - 2 * k] - prof[:, 2 * k :])
    local = np.zeros(prof.shape, bool)
    local[:, 1:-1] = (ad[:, 1:-1] >= ad[:, :-2]) & (ad[:, 1:-1] > ad[:, 2:])
    local &= (np.abs(off) <= band_px)[None, :]
    local &= step >= np.maximum(MIN_STEP_LOG, NOISE_STEPS * noise)[:, None]
    score = np.where(local, step, 0.0)
    keep = min(MAX_PER_RAY, n_t)
    idx = np.argpartition(-score, keep - 1, axis=1)[:, :keep]
    rows = np.arange(n_rays)[:, None]
    sel = score[rows, idx]
    # Sub-pixel: where the linear profile crosses the level half-way between its values STEP_SPAN_PX
    # either side, nearest the log step's peak.
    i = np.clip(idx, k, n_t - 1 - k)
    win = i[:, :, None] + np.arange(-k, k + 1)[None, None, :]  # (n_rays, keep, 2k + 1)
    vals = lin[rows[:, :, None], win]
    level = 0.5 * (vals[:, :, :1] + vals[:, :, -1:])
    sign = vals - level
    cross = np.signbit(sign[:, :, :-1]) != np.signbit(sign[:, :, 1:])
    centre_dist = np.abs(np.arange(-k, k) + 0.5)[None, None, :]
    j = np.argmin(np.where(cross, centre_dist, np.inf), axis=2)
    s0 = np.take_along_axis(sign, j[..., None], axis=2)[..., 0]
    s1 = np.take_along_axis(sign, j[..., None] + 1, axis=2)[..., 0]
    denom = s0 - s1
    frac = np.clip(np.where(denom != 0, s0 / np.where(denom != 0, denom, 1.0), 0.5), 0.0, 1.0)
    t = tt[rows, i - k + j] + frac * STEP_PX
    pts = np.stack([x + t * cos, y + t * sin], axis=2)
    ok = (sel > 0) & cross.any(axis=2)
    lo_i, hi_i = int(np.searchsorted(off, -band_px)), min(int(np.searchsorted(off, band_px)), n_t - 1)
    inside = (mx[:, lo_i] >= 0) & (my[:, lo_i] >= 0) & (mx[:, lo_i] <= w - 1) & (my[:, lo_i] <= h - 1)
    inside &= (mx[:, hi_i] >= 0) & (my[:, hi_i] >= 0) & (mx[:, hi_i] <= w - 1) & (my[:, hi_i] <= h - 1)
    ok &= inside[:, None]
    pts[~ok] = np.nan
    return RimCandidates(pts, np.where(ok, sel, 0.0), inside)


@dataclass(frozen=True)
class Outline:
    """The agreed outline: a circle (x, y, r) px, or with the lens also its cone (unit axis, half
    angle); ``rays_agreeing``: its votes over the rays in the frame (1: a candidate exactly on it on
    every ray);
    ``inliers``: (M, 2) those candidates (the nearest on each agreeing ray)."""

    x: float
    y: float
    r: float
    rays_agreeing: float
    inliers: np.ndarray
    cone: tuple[np.ndarray, float] | None = None


def _circles_through(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Circumcircles (x, y, r), each (K,), of point triples (K, 2); NaN where collinear."""
    d = 2.0 * (a[:, 0] * (b[:, 1] - c[:, 1]) + b[:, 0] * (c[:, 1] - a[:, 1]) + c[:, 0] * (a[:, 1] - b[:, 1]))
    bad = np.abs(d) < 1e-9
    d = np.where(bad, 1.0, d)
    sa, sb, sc = (a * a).sum(1), (b * b).sum(1), (c * c).sum(1)
    ux = (sa * (b[:, 1] - c[:, 1]) + sb * (c[:, 1] - a[:, 1]) + sc * (a[:, 1] - b[:, 1])) / d
    uy = (sa * (c[:, 0] - b[:, 0]) + sb * (a[:, 0] - c[:, 0]) + sc * (b[:, 0] - a[:, 0])) / d
    ur = np.hypot(a[:, 0] - ux, a[:, 1] - uy)
    ux[bad] = np.nan
    return ux, uy, ur


def rim_consensus(
    cands: RimCandidates, x: float, y: float, r: float, *, max_shift: float, rays=None, focal_px: float = 0.0
) -> Outline | None:
    """The outline (module docstring) most rays agree with, within ``max_shift`` r of the circle
    (x, y, r) in centre and radius; None when fewer than MIN_AGREEING_RAYS agree. ``rays``: camera
    rays of pixels ((N, 2) -> unit (N, 3)) and ``focal_px``: the outline is then a sphere's cone."""
    n_rays, per = cands.steps.shape
    has = cands.steps > 0
    usable = np.flatnonzero(has.any(axis=1))
    n_in = int(np.count_nonzero(cands.inside))
    if usable.size < 12 or n_in == 0:
        return None
    rng = np.random.default_rng(0)  # deterministic: the same photo, the same outline
    # Triples of usable rays about a third of the rim apart, each with one of its candidates
    # (stronger steps more often: a silhouette is usually among the strong ones).
    k = HYPOTHESES
    pos = np.searchsorted(usable, rng.integers(0, n_rays, k))
    thirds = n_rays / 3.0
    jitter = rng.uniform(-0.15, 0.15, (k, 2)) * thirds
    want = np.stack(
        [
            usable[pos % usable.size],
            usable[pos % usable.size] + thirds + jitter[:, 0],
            usable[pos % usable.size] + 2 * thirds + jitter[:, 1],
        ],
        axis=1,
    )
    ray_of = usable[np.searchsorted(usable, np.mod(np.round(want), n_rays).astype(int)) % usable.size]
    w = np.where(has, cands.steps, 0.0)[ray_of]  # (k, 3, per)
    cum = np.cumsum(w, axis=2)
    pick = (cum < rng.uniform(0, 1, (k, 3, 1)) * cum[:, :, -1:]).sum(axis=2).clip(0, per - 1)
    tri = cands.points[ray_of, pick]  # (k, 3, 2)
    flat = cands.points.reshape(-1, 2)
    ok_pt = np.isfinite(flat[:, 0])
    tol = max(TOLERANCE_PX, TOLERANCE_FRACTION * r)
    if rays is None:
        hx, hy, hr = _circles_through(tri[:, 0], tri[:, 1], tri[:, 2])
        good = np.isfinite(hx) & (np.hypot(hx - x, hy - y) <= max_shift * r) & (np.abs(hr - r) <= max_shift * r)
        if not good.any():
            return None
        hx, hy, hr = hx[good], hy[good], hr[good]
        dist = np.hypot(flat[None, :, 0] - hx[:, None], flat[None, :, 1] - hy[:, None])
        dist -= hr[:, None]  # in place: |hypot - hr|, the same values without its (K, N) copies
        np.abs(dist, out=dist)
        size = hr
    else:
        v = np.zeros((flat.shape[0], 3))
        v[ok_pt] = rays(flat[ok_pt])
        mats = v.reshape(n_rays, per, 3)[ray_of, pick]  # (k, 3, 3)
        det_ok = np.abs(np.linalg.det(mats)) > 1e-15
        sol = np.full((k, 3), np.nan)
        sol[det_ok] = np.linalg.solve(mats[det_ok], np.ones((int(det_ok.sum()), 3, 1)))[..., 0]
        norm = np.linalg.norm(sol, axis=1)
        good = det_ok & (norm > 1.0) & (sol[:, 2] > 0)
        axis = sol / np.where(norm > 0, norm, 1.0)[:, None]
        half = np.arccos(np.clip(1.0 / np.where(good, norm, 2.0), -1.0, 1.0))
        size = np.tan(half) * focal_px
        centre = rays(np.array([[x, y]], np.float64))[0]
        off_px = np.arccos(np.clip(axis @ centre, -1.0, 1.0)) * focal_px
        # (A sphere off the optical axis projects to an ellipse larger than its cone's tan(half) f and
        # centred away from its axis' image, by a few per cent at the lenses people use: twice the slack.)
        good &= (np.abs(size - r) <= CONE_SLACK * max_shift * r) & (off_px <= CONE_SLACK * max_shift * r)
        if not good.any():
            return None
        axis, half, size = axis[good], half[good], size[good]
        dist = axis @ v.T  # in place from here: |arccos(clip) - half| * focal_px without (K, N) copies
        np.clip(dist, -1.0, 1.0, out=dist)
        np.arccos(dist, out=dist)
        dist -= half[:, None]
        np.abs(dist, out=dist)
        dist *= focal_px
    dist[:, ~ok_pt] = np.inf
    # A ray's vote: its nearest candidate's biweight (1 on the outline, 0 from ``tol`` away), so that
    # of two outlines within the tolerance of as many rays, the one the rays lie on wins.
    # (Blocks of outlines: each outline's votes are its own row's, the temporaries a block's.)
    votes = np.empty(dist.shape[0])
    for h0 in range(0, dist.shape[0], VOTE_BLOCK_OUTLINES):
        u = np.minimum(dist[h0 : h0 + VOTE_BLOCK_OUTLINES] * (1.0 / tol), 1.0)
        votes[h0 : h0 + VOTE_BLOCK_OUTLINES] = (
            np.square(1.0 - u * u).reshape(u.shape[0], n_rays, per).max(axis=2).sum(axis=1)
        )
    del u
    near_best = votes >= NEAR_BEST_VOTES * votes.max()
    best = int(np.argmax(np.where(near_best, size, -np.inf)))
    if votes[best] < MIN_AGREEING_RAYS * n_in:
        return None
    # The agreeing candidates: on each agreeing ray the nearest one (within twice the tolerance).
    d_best = dist[best].reshape(n_rays, per)
    j = np.argmin(d_best, axis=1)
    near = d_best[np.arange(n_rays), j] <= 2.0 * tol
    inliers = cands.points[np.flatnonzero(near), j[near]]
    share = float(votes[best]) / n_in
    if rays is None:
        return Outline(float(hx[best]), float(hy[best]), float(hr[best]), share, inliers)
    return Outline(math.nan, math.nan, float(size[best]), share, inliers, (axis[best], float(half[best])))
