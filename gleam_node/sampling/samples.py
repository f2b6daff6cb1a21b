"""What a frame's sampling yields (``Samples``) and the image geometry the sphere and mesh paths share.

Reject reasons, mirror reflection, the object's pixel footprint grid and bounding box, and the
thesis's centre-outward order (4.2.2).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np

from gleam_node.capture.intrinsics import Intrinsics

REJECT_REASONS = (
    "grazing",
    "saturated",
    "reflection_hits_object",
    "camera_ray_blocked",
    "mixed_edge",
    "no_pose",
    "object_off_screen",
)


@dataclass(frozen=True, eq=False)
class Samples:
    """Radiance samples of one frame (in the order the sampler was asked for; see sample_frame).

    directions: (N, 3) float32 unit vectors in the target frame, from the object towards the light.
    radiance: (N, 3) float32 linear RGB. pixels: (N, 2) int32 (x, y) image pixel of each sample.
    viewpoint: (3,) float64 camera centre in the target frame (m); view_direction: (3,) unit optical axis.
    solid_angle_sr: (N,) float32 solid angle each sample's pixel covers on the direction sphere, or
    None where the sampler does not know it (composition then weighs samples in a texel equally).
    In a list chosen from a frame (``select_list``): weight (N,) float32, how many times its solid
    angle each sample counts in a texel's mean (the share of the frame's view it stands for: 1 for
    itself), and bright (N,) bool, the samples taken for their energy (each stands for itself).
    rejected: object pixels rejected, by reason (``REJECT_REASONS``).
    pitch: the pixel grid's pitch (every pitch-th pixel in x and y, anchored at pixel 0), after any
    thinning. resample: for a frame sampled at pitch > 1, ``resample(skip_pixels, max_samples)``
    samples the same frame again on another grid in centre order (``select_list`` uses it when its
    grid is not a subset of this one); None otherwise and in subsets.
    clipped: (N,) bool, True for samples of saturated pixels (``sample_frame(keep_clipped=True)``):
    their radiance is only a lower bound (the shortest exposure's value); None = none clipped.
    """

    directions: np.ndarray
    radiance: np.ndarray
    capture_time_s: float
    viewpoint: np.ndarray
    view_direction: np.ndarray
    rejected: dict[str, int] = field(default_factory=dict)
    pixels: np.ndarray | None = None
    solid_angle_sr: np.ndarray | None = None
    pitch: int = 1
    resample: Callable[[int, int | None], Samples] | None = field(default=None, repr=False)
    weight: np.ndarray | None = None
    bright: np.ndarray | None = None
    clipped: np.ndarray | None = None

    def subset(self, idx: np.ndarray, weight: np.ndarray | None = None, bright: np.ndarray | None = None) -> Samples:
        """These samples at indices ``idx`` (in that order); the rejection counts stay the frame's.
        ``weight`` / ``bright`` (len(idx),): the subset's own, instead of the picked ones."""

        def pick(a):
            return None if a is None else a[idx]

        return Samples(
            self.directions[idx],
            self.radiance[idx],
            self.capture_time_s,
            self.viewpoint,
            self.view_direction,
            self.rejected,
            pick(self.pixels),
            pick(self.solid_angle_sr),
            self.pitch,
            weight=pick(self.weight) if weight is None else weight,
            bright=pick(self.bright) if bright is None else bright,
            clipped=pick(self.clipped),
        )

    @property
    def clipped_count(self) -> int:
        return 0 if self.clipped is None else int(np.count_nonzero(self.clipped))

    def clipped_last(self) -> Samples:
        """These samples with the clipped ones last (each part in its order): the layout of a sent
        list (``SampleList.clipped_count``: its last samples; ``sample_lists.list_message`` keeps a
        tail last through its runs)."""
        if not self.clipped_count:
            return self
        return self.subset(np.concatenate([np.flatnonzero(~self.clipped), np.flatnonzero(self.clipped)]))

    @property
    def count(self) -> int:
        return int(self.directions.shape[0])

    def __len__(self) -> int:
        return self.count


def reflect(directions: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Mirror reflection r = d - 2 (d.n) n of directions (N, 3) over unit normals (N, 3)."""
    d = np.asarray(directions)
    n = np.asarray(normals)
    return d - 2.0 * np.sum(d * n, axis=-1, keepdims=True) * n


def empty_samples(capture_time_s: float, viewpoint, view_direction, rejected: dict) -> Samples:
    return Samples(
        np.zeros((0, 3), np.float32),
        np.zeros((0, 3), np.float32),
        capture_time_s,
        np.asarray(viewpoint, dtype=np.float64),
        np.asarray(view_direction, dtype=np.float64),
        rejected,
        np.zeros((0, 2), np.int32),
    )


def footprint_grid(box: tuple[int, int, int, int], step: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (xs, ys) (N,) int32 of the grid of pitch ``step`` (anchored at 0) in a box."""
    x0, y0, x1, y1 = box
    gx = np.arange(-(-x0 // step) * step, x1, step, dtype=np.int32)
    gy = np.arange(-(-y0 // step) * step, y1, step, dtype=np.int32)
    ys, xs = np.meshgrid(gy, gx, indexing="ij")
    return xs.ravel(), ys.ravel()


# Rim directions of a sphere's silhouette cone, 32 around it (sphere_bbox).
_RIM_COS = np.cos(np.linspace(0, 2 * np.pi, 32, endpoint=False))
_RIM_SIN = np.sin(np.linspace(0, 2 * np.pi, 32, endpoint=False))


def sphere_bbox(centre_cam: np.ndarray, radius_m: float, intr: Intrinsics) -> tuple[int, int, int, int] | None:
    """Conservative pixel bbox (x0, y0, x1, y1), end-exclusive, of a camera-frame sphere; None if unseen."""
    cx, cy, cz = (float(a) for a in np.asarray(centre_cam, dtype=np.float64))
    dist = math.sqrt(cx * cx + cy * cy + cz * cz)
    if dist <= radius_m * 1.0001 or cz <= -radius_m:
        return None
    # Silhouette cone: half angle asin(r/|c|). Sample its rim in 3-D and project (handles distortion).
    half = math.asin(min(radius_m / dist, 1.0))
    ax, ay, az = cx / dist, cy / dist, cz / dist
    if half > math.radians(80) or math.acos(max(min(az, 1.0), -1.0)) + half > math.radians(89):
        return (0, 0, intr.width, intr.height)  # fills the view or near its edge: take the whole frame
    # u = axis x ref (ref the x or y axis, whichever is further from the axis), v = axis x u
    if abs(ax) < 0.9:
        ux, uy, uz = 0.0, az, -ay
    else:
        ux, uy, uz = -az, 0.0, ax
    norm = math.sqrt(ux * ux + uy * uy + uz * uz)
    ux, uy, uz = ux / norm, uy / norm, uz / norm
    vx, vy, vz = ay * uz - az * uy, az * ux - ax * uz, ax * uy - ay * ux
    # Rim directions at the cone's half angle, pushed out by 3 % for the polygon's chords.
    ch, sh = math.cos(half), math.sin(half) * 1.03
    rim = np.empty((32, 3))
    rim[:, 0] = ch * ax + sh * (_RIM_COS * ux + _RIM_SIN * vx)
    rim[:, 1] = ch * ay + sh * (_RIM_COS * uy + _RIM_SIN * vy)
    rim[:, 2] = ch * az + sh * (_RIM_COS * uz + _RIM_SIN * vz)
    if intr.has_distortion:
        pts, _ = cv2.projectPoints(
            rim.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), intr.camera_matrix, intr.dist_coeffs
        )
        pts = pts.reshape(-1, 2)
    else:
        p = rim @ intr.camera_matrix.T
        pts = p[:, :2] / p[:, 2:]
    x0 = max(int(math.floor(pts[:, 0].min())) - 1, 0)
    y0 = max(int(math.floor(pts[:, 1].min())) - 1, 0)
    x1 = min(int(math.ceil(pts[:, 0].max())) + 2, intr.width)
    y1 = min(int(math.ceil(pts[:, 1].max())) + 2, intr.height)
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1, y1


def order_centre_outward(
    directions: np.ndarray, to_camera: np.ndarray, xs: np.ndarray, ys: np.ndarray, max_samples: int | None
) -> np.ndarray:
    """Indices sorting samples by angle between direction and ``to_camera``, truncated to max_samples.

    Ties (mirror-symmetric pixels have bit-identical keys) break by pixel row, then column, so the
    order does not depend on how the candidates were gathered.
    """
    key = -(directions @ to_camera.astype(directions.dtype))
    n = key.shape[0]
    if max_samples is not None and max_samples < n:
        if max_samples == 0:
            return np.zeros(0, np.intp)
        kth = np.partition(key, max_samples - 1)[max_samples - 1]
        cand = np.flatnonzero(key <= kth)
        order = cand[_sort_key_row_col(key[cand], ys[cand], xs[cand])]
        return order[:max_samples]
    return _sort_key_row_col(key, ys, xs)


def _sort_key_row_col(key: np.ndarray, ys: np.ndarray, xs: np.ndarray) -> np.ndarray:
    """np.lexsort((xs, ys, key)) of distinct pixels; a float32 key and pixels below 2^16 are sorted
    as one uint64 (the key's bits made monotonic, then row, then column): ~10x faster."""
    ys, xs = np.asarray(ys), np.asarray(xs)
    if (
        key.dtype != np.float32
        or not key.size
        or min(ys.min(), xs.min()) < 0
        or max(ys.max(), xs.max()) >= 1 << 16
        or not np.isfinite(key).all()
    ):
        return np.lexsort((xs, ys, key))
    bits = (key + np.float32(0.0)).view(np.int32)  # + 0.0: -0.0 ties with 0.0, as in lexsort
    bits = bits ^ ((bits >> 31) & 0x7FFFFFFF)  # float order = signed integer order
    packed = (bits.astype(np.int64) + (1 << 31)).astype(np.uint64) << np.uint64(32)
    packed |= (ys.astype(np.uint64) << np.uint64(16)) | xs.astype(np.uint64)
    return np.argsort(packed)
