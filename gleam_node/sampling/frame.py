"""Radiance samples from one frame: camera ray -> hit on the reflective object -> reflected direction.

For every (skip+1)-th pixel in each image axis over the object's image footprint (the grid is
anchored at pixel (0, 0) so it does not crawl as the object moves), the camera ray is intersected
with the object (spheres analytically, meshes through gleam_node.sampling.mesh), reflected over the
surface normal (r = d - 2 (d.n) n) and turned into the target frame. The sample's radiance is the
pixel's linear value divided by the frame's exposure (``Frame.exposure``; unknown counts as 1) and
by the object's specular reflectance, so frames taken at different exposures agree.

Rejected, and counted in ``Samples.rejected`` by reason:
  "grazing"                 incidence angle above ``grazing_limit_deg`` (near the silhouette the
                            normal, and so the direction, is least certain) or a back-facing normal
  "saturated"               8-bit pixel at the top of the range (the radiance is only a lower bound;
                            ``keep_clipped=True`` returns them too, marked in ``Samples.clipped``)
  "reflection_hits_object"  the reflected ray hits the object again (concavities, thesis 3.1)
  "camera_ray_blocked"      the camera ray hits an occluder (non-reflective geometry) first
  "mixed_edge"              (meshes) a neighbouring pixel sees something other than the mirrored
                            room -- the background, an occluder, the object itself -- so this
                            pixel's value mixes it in (a pixel's area and the lens's blur)
  "no_pose"                 the frame had no confident pose (the whole frame)
  "object_off_screen"       the object's image misses the frame (or it is behind the camera)

Orders (``order=``): "centre" (thesis 4.2.2) sorts by the angle between the sample's direction and
the direction from the object to the camera, so a prefix of the list is the centre of the
reflection and, for a fixed ``max_samples``, a larger skip widens coverage; "spread" takes a
coverage-first subset (``gleam_node.sampling.order``): any prefix covers the directions the object
shows evenly; "image" keeps row-major pixel order (the whole object, no sort). Samples carry the
solid angle each pixel's reflection covers (spheres: ``gleam_node.sampling.dense``; meshes:
``gleam_node.sampling.mesh.reflected_solid_angles``).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import threading
from dataclasses import dataclass

import cv2
import numpy as np

from gleam_node.capture.camera import Frame
from gleam_node.capture.intrinsics import Intrinsics
from gleam_node.pose.target import MeshObject, SphereObject, Target
from gleam_node.pose.tracking import Pose
from gleam_node.sampling.samples import (
    REJECT_REASONS,
    Samples,
    empty_samples,
    order_centre_outward,
    reflect,
    sphere_bbox,
)
from gleam_node.sampling.sphere import sphere_centre_first, sphere_samples

__all__ = [
    "ORDERS",
    "REJECT_REASONS",
    "FrameView",
    "Samples",
    "check_pitch_and_grazing",
    "frame_seed",
    "frame_view",
    "reflect",
    "sample_frame",
    "select_list",
    "sphere_view",
]

log = logging.getLogger(__name__)


ORDERS = ("auto", "centre", "spread", "image")


def frame_seed(frame: Frame) -> int:
    """A per-frame seed, so successive lists of a node choose different directions."""
    return (int(frame.index) * 0x9E3779B1 + int(round(float(frame.capture_time_s) * 1000.0))) & 0xFFFFFFFF


def check_pitch_and_grazing(skip_pixels: int, grazing_limit_deg: float) -> None:
    """ValueError unless skip_pixels >= 0 and grazing_limit_deg in (0, 90]."""
    if skip_pixels < 0:
        raise ValueError(f"skip_pixels must be >= 0, not {skip_pixels}")
    if not 0.0 < grazing_limit_deg <= 90.0:
        raise ValueError(f"grazing_limit_deg must be in (0, 90], not {grazing_limit_deg}")


@dataclass(frozen=True)
class FrameView:
    """What sampling needs of a frame and the target's pose: the intrinsics at the frame's size, the
    rotation and translation (target -> camera), the camera's position and view direction in the
    target frame, and ``scale`` = reflectance x exposure (radiance = pixel / scale; an unknown
    exposure counts as 1)."""

    intr: Intrinsics
    rot: np.ndarray
    tvec: np.ndarray
    viewpoint: np.ndarray
    view_direction: np.ndarray
    scale: np.ndarray


def frame_view(frame: Frame, pose: Pose, target: Target, intrinsics: Intrinsics) -> FrameView:
    """The FrameView of a frame with a confident pose."""
    h, w = frame.image.shape[:2]
    rot = cv2.Rodrigues(np.asarray(pose.rvec, dtype=np.float64))[0]
    tvec = np.asarray(pose.tvec, dtype=np.float64).reshape(3)
    exposure = float(frame.exposure) if frame.exposure else 1.0
    return FrameView(
        intrinsics.for_size(w, h),
        rot,
        tvec,
        -rot.T @ tvec,
        rot[2].copy(),  # R^T (0, 0, 1)
        np.asarray(target.reflectance, dtype=np.float64) * exposure,
    )


def sphere_view(view: FrameView, obj: SphereObject):
    """(centre in camera coordinates, pixel box (x0, y0, x1, y1) or None when off screen) of a ball."""
    centre_cam = view.rot @ obj.centre_m + view.tvec
    return centre_cam, sphere_bbox(centre_cam, obj.radius_m, view.intr)


def sample_frame(
    frame: Frame,
    pose: Pose,
    target: Target,
    intrinsics: Intrinsics,
    *,
    skip_pixels: int = 0,
    max_samples: int | None = None,
    grazing_limit_deg: float = 80.0,
    order: str = "auto",
    seed: int | None = None,
    max_dense_samples: int | None = None,
    backend: str = "numba",
    keep_clipped: bool = False,
) -> Samples:
    """Radiance samples of ``frame`` given the target's ``pose``.

    skip_pixels: k >= 0 uses every (k+1)-th pixel in x and y. max_samples: keep the first N in
    ``order``: "centre" (thesis 4.2.2, centre-outward), "spread" (coverage-first over the directions
    the object shows, ``gleam_node.sampling.order``; ``seed`` picks which, by default from the
    frame), "image" (row-major pixels, no sort: the whole object at memory speed), "auto" = centre
    when max_samples is given, else image. max_dense_samples: most pixels to visit (spheres and
    meshes); when the object's image holds more, the pixel grid is thinned evenly (a larger skip;
    ``Samples.pitch`` says which, the log says so once per change), never cut to the centre.
    backend: "numba" (the kernels) or "numpy" (their references: no numba import, for single shots).
    keep_clipped: saturated pixels (still counted in ``rejected["saturated"]``) are also returned, as
    samples marked in ``Samples.clipped`` whose radiance is a lower bound, in the same order as the
    rest (they compete for ``max_samples`` like any other): a clipped sun is then marked, not lost.
    """
    check_pitch_and_grazing(skip_pixels, grazing_limit_deg)
    if max_samples is not None and max_samples < 0:
        raise ValueError(f"max_samples must be >= 0, not {max_samples}")
    if order not in ORDERS:
        raise ValueError(f"order must be one of {ORDERS}, not {order!r}")
    if max_dense_samples is not None and max_dense_samples < 1:
        raise ValueError(f"max_dense_samples must be >= 1, not {max_dense_samples}")
    if backend not in ("numba", "numpy"):
        raise ValueError(f"backend must be numba or numpy, not {backend!r}")
    if order == "auto":
        order = "centre" if max_samples is not None else "image"
    capture = float(frame.capture_time_s)
    if not pose.ok:
        return empty_samples(capture, np.zeros(3), np.array([0.0, 0.0, 1.0]), {"no_pose": 1})
    view = frame_view(frame, pose, target, intrinsics)
    intr, rot, tvec, viewpoint, view_direction, scale = (
        view.intr,
        view.rot,
        view.tvec,
        view.viewpoint,
        view.view_direction,
        view.scale,
    )
    obj = target.obj
    to_camera = viewpoint - np.asarray(obj.bounding_centre_m, dtype=np.float64)
    to_camera /= max(np.linalg.norm(to_camera), 1e-12)
    rejected: dict[str, int] = {}
    step = int(skip_pixels) + 1
    cos_limit = math.cos(math.radians(grazing_limit_deg))
    solid = None

    if isinstance(obj, SphereObject):
        centre_cam, box = sphere_view(view, obj)
        if box is None:
            return empty_samples(capture, viewpoint, view_direction, {"object_off_screen": 1})
        step = _dense_step(box, step, max_dense_samples, math.pi / 4.0)
        result = None
        if max_samples is not None and order == "centre":
            result = sphere_centre_first(
                frame, rot, centre_cam, obj.radius_m, intr, box, step, cos_limit, to_camera, max_samples, scale, backend
            )
        if result is None:
            result = sphere_samples(
                frame,
                rot,
                centre_cam,
                obj.radius_m,
                intr,
                box,
                step,
                cos_limit,
                to_camera,
                max_samples,
                scale,
                "centre" if order == "centre" else "image",
                backend,
            )
        xs, ys, directions, rejected, _, radiance, solid = result
        clipped = None
        if keep_clipped and rejected.get("saturated") and frame.saturated is not None:
            # The same pass with the mask inverted gives exactly the saturated pixels (as samples).
            inverted = dataclasses.replace(frame, saturated=~frame.saturated)
            c = sphere_samples(
                inverted,
                rot,
                centre_cam,
                obj.radius_m,
                intr,
                box,
                step,
                cos_limit,
                to_camera,
                None,
                scale,
                "image",
                backend,
            )
            xs, ys, directions, radiance, solid, clipped = _with_clipped(
                (xs, ys, directions, radiance, solid), (c[0], c[1], c[2], c[5], c[6]), to_camera, max_samples, order
            )
    elif isinstance(obj, MeshObject):
        from gleam_node.sampling import mesh as meshcast  # numba and trimesh: only for mesh targets

        box = meshcast.mesh_pixel_box(obj, rot, tvec, intr)
        if box is None:
            return empty_samples(capture, viewpoint, view_direction, {"object_off_screen": 1})
        # A mesh may fill its box (a plate seen face-on): count all of it, so the cost stays bounded.
        step = _dense_step(box, step, max_dense_samples, 1.0)
        # keep_clipped: one cast over every pixel (ray casts are what costs), split by the mask after.
        split = keep_clipped and frame.saturated is not None
        result = meshcast.cast_mesh(
            obj,
            rot,
            tvec,
            intr,
            step=step,
            cos_limit=cos_limit,
            saturated=None if split else frame.saturated,
            to_camera=to_camera,
            max_samples=max_samples if order == "centre" else None,
            box=box,
        )
        if result.off_screen:
            return empty_samples(capture, viewpoint, view_direction, {"object_off_screen": 1})
        for key, value in result.rejected.items():
            if value:
                rejected[key] = value
        xs, ys, directions, solid = result.xs, result.ys, result.directions, result.solid_angle_sr
        clipped = frame.saturated[ys, xs] if split else None
        if split and clipped.any():
            rejected["saturated"] = int(np.count_nonzero(clipped))
        elif split:
            clipped = None
        radiance = frame.image[ys, xs]
        radiance = (radiance * (1.0 / scale).astype(np.float32)).astype(np.float32, copy=False)
        # Renormalise in float32 so decoders and composition can rely on unit length.
        directions = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    else:  # pragma: no cover - Target validates the object type
        raise TypeError(f"unknown object type {type(obj).__name__}")

    pixels = np.stack([xs, ys], axis=1).astype(np.int32)
    resample = None
    if step > 1:
        # Spheres search the centre first, so a list off the full grid stays cheap; meshes keep the cap.
        resample = functools.partial(
            _resample,
            frame,
            pose,
            target,
            intrinsics,
            grazing_limit_deg,
            None if isinstance(obj, SphereObject) else max_dense_samples,
            backend,
            keep_clipped,
        )
    out = Samples(
        directions.astype(np.float32, copy=False),
        radiance,
        capture,
        viewpoint,
        view_direction,
        rejected,
        pixels,
        solid,
        step,
        resample,
        clipped=clipped,
    )
    if order == "spread":
        from gleam_node.sampling.order import spread_order

        seed = frame_seed(frame) if seed is None else int(seed)
        out = out.subset(spread_order(out.directions, max_samples, seed, backend=backend))
    elif order == "image" and max_samples is not None and max_samples < out.count:
        out = out.subset(np.arange(max_samples))
    return out


def _with_clipped(kept, clipped, to_camera, max_samples, order):
    """(xs, ys, directions, radiance, solid, clipped mask) of the unclipped samples ``kept`` and the
    clipped ones (tuples of the same five arrays, radiance and solid possibly None) in one order:
    centre-out (cut to max_samples) for "centre", else the clipped ones after the rest."""
    if not len(clipped[0]):
        return (*kept, None)
    parts = [None if a is None or b is None else np.concatenate([a, b]) for a, b in zip(kept, clipped)]
    mask = np.concatenate([np.zeros(len(kept[0]), bool), np.ones(len(clipped[0]), bool)])
    if order == "centre":
        idx = order_centre_outward(parts[2], to_camera, parts[0], parts[1], max_samples)
    elif order == "image" and max_samples is not None:
        idx = np.arange(min(max_samples, mask.size))
    else:
        return (*parts, mask)
    return (*(None if a is None else a[idx] for a in parts), mask[idx])


def _resample(
    frame,
    pose,
    target,
    intrinsics,
    grazing_limit_deg,
    max_dense_samples,
    backend,
    keep_clipped,
    skip_pixels,
    max_samples,
):
    return sample_frame(
        frame,
        pose,
        target,
        intrinsics,
        skip_pixels=skip_pixels,
        max_samples=max_samples,
        order="centre",
        grazing_limit_deg=grazing_limit_deg,
        max_dense_samples=max_dense_samples,
        backend=backend,
        keep_clipped=keep_clipped,
    )


# Requested pitch -> the pitch last logged for it, so thinning is logged once per change, not per frame.
_thinning_logged: dict[int, int] = {}
_thinning_lock = threading.Lock()


def _dense_step(box: tuple[int, int, int, int], step: int, max_dense: int | None, fill: float) -> int:
    """The pixel pitch that keeps the object's pixels (``fill`` of its box) within ``max_dense``."""
    if max_dense is None:
        return step
    area = (box[2] - box[0]) * (box[3] - box[1]) * fill
    new = step
    while area / (new * new) > max_dense:
        new += 1
    with _thinning_lock:
        changed = _thinning_logged.get(step, step) != new
        _thinning_logged[step] = new
    if changed and new != step:
        log.info(
            "object shows ~%d pixels, more than max_dense_samples=%d: sampling every %d-th pixel "
            "(evenly) instead of every %d-th",
            int(area / (step * step)),
            max_dense,
            new,
            step,
        )
    elif changed:
        log.info(
            "object shows ~%d pixels, within max_dense_samples=%d: sampling every %d-th pixel again",
            int(area / (step * step)),
            max_dense,
            step,
        )
    return new


# A list spends up to this share of its samples on the frame's brightest directions (by energy:
# luminance x solid angle), among samples at least BRIGHT_OF_MEDIAN x the frame's median luminance.
# On a mesh the sun is a few of thousands of pixels: an 800-sample spread list mostly missed it.
BRIGHT_SHARE = 0.25
BRIGHT_OF_MEDIAN = 4.0
_LUMA = np.array([0.2126, 0.7152, 0.0722], np.float32)


def select_list(
    dense: Samples,
    *,
    max_samples: int,
    order: str,
    skip_pixels: int,
    object_centre_m=(0.0, 0.0, 0.0),
    seed: int = 0,
    bright_share: float = BRIGHT_SHARE,
    backend: str = "numba",
) -> Samples:
    """The list to send, chosen from a frame's dense samples: the thesis's grid of pitch
    ``skip_pixels + 1`` in centre-out order, or the coverage-first spread over all of them — but
    for up to ``bright_share`` of ``max_samples`` (``brightest``), marked in ``Samples.bright``.

    Each sample gets the weight of what it stands for (``Samples.weight``, where the frame knows its
    solid angles): a bright one 1, itself; a spread one its pixel's share of the rest of the frame
    (one factor for all, so that the spread samples' solid angles times their weight add up to
    the solid angle of all the frame's samples but the bright ones, ``spread_weights``); a
    centre-order one its grid cell (pitch^2 pixels). So a receiver's texel means stay unbiased
    although the list took every bright pixel and only some of the others.

    When the dense samples were thinned to a pitch that does not divide the list's, their grid holds
    only every lcm-th pixel of the list's, so the list comes from sampling the frame again on its own
    grid (``Samples.resample``; no bright share then). ``backend``: the spread order's kernels
    ("numba", or "numpy": the same order without numba)."""
    if order not in ("spread", "centre"):
        raise ValueError(f"select_list: order must be 'centre' or 'spread', not {order!r}")
    bright = brightest(dense, math.ceil(bright_share * max_samples)) if bright_share > 0 else np.zeros(0, np.intp)
    solid = dense.solid_angle_sr
    if order == "spread":
        from gleam_node.sampling.order import spread_order

        idx = interleave(spread_order(dense.directions, max_samples, seed, backend=backend), bright, max_samples)
        is_bright = np.isin(idx, bright)
        if solid is None:
            return dense.subset(idx, bright=is_bright)
        pool = float(np.nansum(solid)) - float(np.nansum(solid[bright]))
        return dense.subset(idx, spread_weights(solid[idx], is_bright, pool), is_bright)
    step = int(skip_pixels) + 1
    if step % dense.pitch:
        if dense.resample is not None:
            return dense.resample(int(skip_pixels), max_samples)
        # No frame to go back to: the nearest grid of the dense one that is not sparser than asked.
        step = dense.pitch * -(-step // dense.pitch)
    sub = np.arange(dense.count)  # every pixel of the dense grid
    if step > 1:
        px = dense.pixels
        sub = np.flatnonzero((px[:, 0] % step == 0) & (px[:, 1] % step == 0))
    to_camera = dense.viewpoint - np.asarray(object_centre_m, np.float64)
    to_camera = to_camera / max(float(np.linalg.norm(to_camera)), 1e-12)
    keep = order_centre_outward(
        dense.directions[sub],
        np.asarray(to_camera, np.float64),
        dense.pixels[sub, 0],
        dense.pixels[sub, 1],
        max_samples,
    )
    idx = interleave(sub[keep], bright, max_samples)
    is_bright = np.isin(idx, bright)
    if solid is None:
        return dense.subset(idx, bright=is_bright)
    return dense.subset(idx, np.where(is_bright, 1.0, (step // dense.pitch) ** 2).astype(np.float32), is_bright)


def spread_weights(
    solid_angle_sr: np.ndarray, bright: np.ndarray, pool_sr: float, bright_pool_sr: float | None = None
) -> np.ndarray:
    """(N,) float32 weights: one factor for the samples that are not ``bright``, so that their solid
    angles times it add up to ``pool_sr`` (the solid angle they were chosen from), and one for the
    bright ones likewise to ``bright_pool_sr`` (None: 1, each stands for itself). Never below 1."""
    solid = np.asarray(solid_angle_sr, np.float64)

    def factor(mask, pool):
        have = float(np.nansum(solid[mask]))
        return max(pool / have, 1.0) if have > 0 and pool > 0 else 1.0

    bright_factor = 1.0 if bright_pool_sr is None else factor(bright, bright_pool_sr)
    return np.where(bright, bright_factor, factor(~bright, pool_sr)).astype(np.float32)


def brightest(dense: Samples, count: int) -> np.ndarray:
    """Indices (K,), K <= count, of the lights a frame's samples show, brightest first: samples at
    least BRIGHT_OF_MEDIAN x the median luminance, ranked by energy (luminance x solid angle, or
    luminance where unknown), each with the samples around it in the image (its 8 neighbours on the
    pixel grid, ranked with it). The ring matters as much as the light: where a light covers part
    of a texel, a receiver needs what the rest of the texel shows, and a sparse list rarely has a
    sample just there, so the light's value would stand for the whole texel."""
    if count <= 0 or dense.count == 0:
        return np.zeros(0, np.intp)
    lum = dense.radiance @ _LUMA
    cand = np.flatnonzero(lum > BRIGHT_OF_MEDIAN * np.median(lum))
    if cand.size == 0:
        return cand
    energy = lum[cand] if dense.solid_angle_sr is None else lum[cand] * np.nan_to_num(dense.solid_angle_sr[cand])
    key = energy.astype(np.float32)
    if dense.pixels is not None:
        # Every sample gets the energy of the brightest light within one grid step of it.
        cell = dense.pixels // dense.pitch
        lo = cell.min(axis=0)
        h, w = (cell.max(axis=0) - lo + 1)[::-1]
        grid = np.zeros((h + 2, w + 2), np.float32)
        grid[cell[cand, 1] - lo[1] + 1, cell[cand, 0] - lo[0] + 1] = key
        near = cv2.dilate(grid, np.ones((3, 3), np.uint8))[cell[:, 1] - lo[1] + 1, cell[:, 0] - lo[0] + 1]
        cand = np.flatnonzero(near > 0)
        key = near[cand]
    if cand.size > count:
        part = np.argpartition(-key, count - 1)[:count]
        cand, key = cand[part], key[part]
    return cand[np.argsort(-key, kind="stable")]


def interleave(base: np.ndarray, bright: np.ndarray, max_samples: int) -> np.ndarray:
    """``base`` (indices in the list's order) with ``bright`` (indices) taking evenly spaced slots,
    so that any prefix of the list (the scheduler's cut) keeps their share; duplicates of ``bright``
    leave ``base``, and the list keeps ``max_samples`` entries at most."""
    if bright.size == 0:
        return base[:max_samples]
    bright = bright[:max_samples]
    rest = base[~np.isin(base, bright)][: max(0, max_samples - bright.size)]
    n = rest.size + bright.size
    slots = np.zeros(n, bool)
    slots[(np.arange(bright.size) * n) // bright.size] = True
    out = np.empty(n, np.intp)
    out[slots] = bright
    out[~slots] = rest
    return out
