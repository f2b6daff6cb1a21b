"""Marker corners from the four outer edges: sub-pixel edge points, straight lines, intersections.

``cv2.cornerSubPix`` (ArUco's CORNER_REFINE_SUBPIX) puts a corner where the image gradients around it
meet. Any blur (optics, the pixel's own area, defocus) rounds a convex corner, and the gradients of a
rounded corner meet at its centre of curvature, inside the square: measured on the synthetic rig
(110 px marker) every corner sat 0.13–0.23 px inward, which places the marker ~0.3 % too far away and
the ball 1.4 mm too deep. Edges do not have that bias: each point is located by the first moment of
the step across the edge (exact for any symmetric blur of a straight step, and for the box of a
pixel), many points along an edge are fitted with one line, and adjacent lines are intersected. The
same fit averages sensor noise over the whole edge instead of a 5 px window.

Works on a *linear* grey image (a pixel half covered by ink is then half as bright). With lens
distortion the edge points are undistorted before the fit (edges are straight only then). Samples whose
profile does not run from dark to light (the ball in front of the marker, glare) are dropped; a
corner that would move more than ``MAX_SHIFT_PX`` keeps its input position.
"""

from __future__ import annotations

import cv2
import numpy as np

MAX_SHIFT_PX = 1.5
MIN_CELL_PX = 3.0  # below this the black border is too thin for an edge profile: keep the input
_STEP_PX = 0.25  # profile sampling step across an edge


class _Lens:
    """Pixel <-> undistorted pixel for a crop at ``offset`` of a frame with these intrinsics."""

    def __init__(self, camera_matrix: np.ndarray, dist_coeffs: np.ndarray, offset: np.ndarray) -> None:
        self.k, self.dist, self.offset = camera_matrix, dist_coeffs, offset

    def undistort(self, pts: np.ndarray) -> np.ndarray:
        p = (pts + self.offset).reshape(-1, 1, 2).astype(np.float64)
        return cv2.undistortPoints(p, self.k, self.dist, P=self.k).reshape(-1, 2)

    def distort(self, pt: np.ndarray) -> np.ndarray:
        n = np.array([(pt[0] - self.k[0, 2]) / self.k[0, 0], (pt[1] - self.k[1, 2]) / self.k[1, 1], 1.0])
        img, _ = cv2.projectPoints(n.reshape(1, 1, 3), np.zeros(3), np.zeros(3), self.k, self.dist)
        return img.reshape(2) - self.offset


def _edge_line(
    img: np.ndarray, a: np.ndarray, b: np.ndarray, outward: np.ndarray, half_px: float, lens: _Lens | None = None
):
    """(point, unit direction) of the line fitted to edge a→b, or None when too few points agree."""
    length = float(np.linalg.norm(b - a))
    u = (b - a) / length
    # Stay away from the corners, where the profile would cross the neighbouring edge.
    margin = half_px + 1.5
    n_pts = int(length - 2 * margin)
    if n_pts < 6:
        return None
    t = np.linspace(margin, length - margin, n_pts)
    s = np.arange(-half_px, half_px + 1e-9, _STEP_PX)
    pts = a[None, None, :] + t[:, None, None] * u + s[None, :, None] * outward  # (T, S, 2)
    prof = cv2.remap(
        img,
        pts[..., 0].astype(np.float32),
        pts[..., 1].astype(np.float32),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )  # (T, S)
    ends = max(2, int(round(0.75 / _STEP_PX)))
    dark_each, light_each = prof[:, :ends].mean(axis=1), prof[:, -ends:].mean(axis=1)
    dark, light = float(np.median(dark_each)), float(np.median(light_each))
    contrast = light - dark
    if contrast <= 0:
        return None
    # A profile that is not this edge's dark-to-light step (occluded, glare) would pull the line.
    good = (np.abs(dark_each - dark) < 0.2 * contrast) & (np.abs(light_each - light) < 0.2 * contrast)
    if good.sum() < 6:
        return None
    q = (prof[good] - dark) / contrast  # 0 inside (ink) .. 1 outside (paper)
    # For a step at e (q = 0 below, 1 above): ∫(1 - q) ds over [-h, h] = e + h; blur moves no mass.
    offset = np.trapezoid(1.0 - q, dx=_STEP_PX, axis=1) - half_px
    edge_pts = a + t[good, None] * u + offset[:, None] * outward
    if lens is not None:  # the edge is straight only without the lens's distortion
        edge_pts = lens.undistort(edge_pts)
    # Line through the points (total least squares), once more without the outliers.
    keep = np.ones(len(edge_pts), bool)
    for _ in range(2):
        p0 = edge_pts[keep].mean(axis=0)
        _, _, vt = np.linalg.svd(edge_pts[keep] - p0, full_matrices=False)
        direction = vt[0]
        resid = (edge_pts - p0) @ np.array([-direction[1], direction[0]])
        mad = float(np.median(np.abs(resid[keep] - np.median(resid[keep])))) + 1e-3
        keep = np.abs(resid) < max(4.0 * 1.4826 * mad, 0.05)
        if keep.sum() < 6:
            return None
    return p0, direction


def _intersect(l1, l2) -> np.ndarray | None:
    (p1, d1), (p2, d2) = l1, l2
    m = np.array([d1, -d2]).T
    if abs(np.linalg.det(m)) < 1e-6:
        return None
    ts = np.linalg.solve(m, p2 - p1)
    return p1 + ts[0] * d1


def refine_corners_by_edges(
    image: np.ndarray,
    corners: np.ndarray,
    cells: int,
    *,
    camera_matrix: np.ndarray | None = None,
    dist_coeffs: np.ndarray | None = None,
    offset_px=(0.0, 0.0),
) -> np.ndarray:
    """Corners (4, 2) float32 refined on a linear grey image (float or uint8).

    ``corners`` are the marker's outer corners in order around the square (ArUco's TL, TR, BR, BL);
    ``cells`` is the marker's width in bit cells including the black border (6 for 4x4 markers).
    With lens distortion (``camera_matrix``, ``dist_coeffs``; ``image`` a crop whose pixel (0, 0) is
    frame pixel ``offset_px``) the edge points are undistorted before the lines are fitted and the
    intersections distorted back.
    """
    c = np.asarray(corners, dtype=np.float64).reshape(4, 2)
    side = float(np.min(np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1)))
    cell = side / cells
    if cell < MIN_CELL_PX:
        return np.asarray(corners, np.float32).reshape(4, 2)
    half_px = float(min(0.7 * cell, 8.0))
    img = np.asarray(image, dtype=np.float32)
    lens = None
    if dist_coeffs is not None and np.size(dist_coeffs) and np.any(np.asarray(dist_coeffs) != 0):
        lens = _Lens(
            np.asarray(camera_matrix, np.float64),
            np.asarray(dist_coeffs, np.float64),
            np.asarray(offset_px, np.float64),
        )
    centre = c.mean(axis=0)
    lines = []
    for k in range(4):
        a, b = c[k], c[(k + 1) % 4]
        u = (b - a) / np.linalg.norm(b - a)
        normal = np.array([-u[1], u[0]])
        if normal @ (0.5 * (a + b) - centre) < 0:
            normal = -normal
        lines.append(_edge_line(img, a, b, normal, half_px, lens))
    out = c.copy()
    for k in range(4):
        # Corner k is where edge k-1 (into it) meets edge k (out of it).
        l_in, l_out = lines[k - 1], lines[k]
        if l_in is None or l_out is None:
            continue
        p = _intersect(l_in, l_out)
        if p is not None and lens is not None:
            p = lens.distort(p)
        if p is not None and np.linalg.norm(p - c[k]) <= MAX_SHIFT_PX:
            out[k] = p
    return out.astype(np.float32)
