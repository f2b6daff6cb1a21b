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
  "saturated"               8-bit pixel at the top of the range (the radiance is only a lower bound)
  "reflection_hits_object"  the reflected ray hits the object again (concavities, thesis 3.1)
  "camera_ray_blocked"      the camera ray hits an occluder (non-reflective geometry) first
  "no_pose"                 the frame had no confident pose (the whole frame)
  "object_off_screen"       the object's image misses the frame (or it is behind the camera)

Samples are ordered from the view centre outward (thesis 4.2.2): by the angle between the sample's
direction and the direction from the object to the camera, so that a prefix of the list is the
centre of the reflection and, for a fixed ``max_samples``, a larger skip widens coverage.
"""

from __future__ import annotations

import logging
import math

import cv2
import numpy as np

from gleam_node.capture.camera import Frame
from gleam_node.capture.intrinsics import Intrinsics
from gleam_node.pose.target import MeshObject, SphereObject, Target
from gleam_node.pose.tracking import Pose
from gleam_node.sampling import mesh as meshcast
from gleam_node.sampling.samples import REJECT_REASONS, Samples, empty_samples, reflect, sphere_bbox
from gleam_node.sampling.sphere import sphere_centre_first, sphere_samples

__all__ = ["REJECT_REASONS", "Samples", "reflect", "sample_frame"]

log = logging.getLogger(__name__)


def sample_frame(frame: Frame, pose: Pose, target: Target, intrinsics: Intrinsics, *, skip_pixels: int = 0,
                 max_samples: int | None = None, grazing_limit_deg: float = 80.0) -> Samples:
    """Radiance samples (ordered centre-outward) of ``frame`` given the target's ``pose``.

    skip_pixels: k >= 0 uses every (k+1)-th pixel in x and y. max_samples: keep the centre-most N.
    """
    if skip_pixels < 0:
        raise ValueError(f"skip_pixels must be >= 0, not {skip_pixels}")
    if max_samples is not None and max_samples < 0:
        raise ValueError(f"max_samples must be >= 0, not {max_samples}")
    if not 0.0 < grazing_limit_deg <= 90.0:
        raise ValueError(f"grazing_limit_deg must be in (0, 90], not {grazing_limit_deg}")
    capture = float(frame.capture_time_s)
    if not pose.ok:
        return empty_samples(capture, np.zeros(3), np.array([0.0, 0.0, 1.0]), {"no_pose": 1})
    h, w = frame.image.shape[:2]
    intr = intrinsics.for_size(w, h)
    rot = cv2.Rodrigues(np.asarray(pose.rvec, dtype=np.float64))[0]
    tvec = np.asarray(pose.tvec, dtype=np.float64).reshape(3)
    viewpoint = -rot.T @ tvec
    view_direction = rot[2].copy()  # R^T (0, 0, 1)
    obj = target.obj
    to_camera = viewpoint - np.asarray(obj.bounding_centre_m, dtype=np.float64)
    to_camera /= max(np.linalg.norm(to_camera), 1e-12)
    rejected: dict[str, int] = {}
    step = int(skip_pixels) + 1
    cos_limit = math.cos(math.radians(grazing_limit_deg))

    if isinstance(obj, SphereObject):
        centre_cam = rot @ obj.centre_m + tvec
        box = sphere_bbox(centre_cam, obj.radius_m, intr)
        if box is None:
            return empty_samples(capture, viewpoint, view_direction, {"object_off_screen": 1})
        result = None
        if max_samples is not None:
            result = sphere_centre_first(frame, rot, centre_cam, obj.radius_m, intr, box, step, cos_limit,
                                          to_camera, max_samples)
        if result is None:
            result = sphere_samples(frame, rot, centre_cam, obj.radius_m, intr, box, step, cos_limit, to_camera, max_samples)
        xs, ys, directions, rejected, _ = result
    elif isinstance(obj, MeshObject):
        result = meshcast.cast_mesh(obj, rot, tvec, intr, step=step, cos_limit=cos_limit,
                                    saturated=frame.saturated, to_camera=to_camera, max_samples=max_samples)
        if result.off_screen:
            return empty_samples(capture, viewpoint, view_direction, {"object_off_screen": 1})
        for key, value in result.rejected.items():
            if value:
                rejected[key] = value
        xs, ys, directions = result.xs, result.ys, result.directions
    else:  # pragma: no cover - Target validates the object type
        raise TypeError(f"unknown object type {type(obj).__name__}")

    radiance = frame.image[ys, xs]
    exposure = float(frame.exposure) if frame.exposure else 1.0
    inv_refl = (1.0 / (np.asarray(target.reflectance, dtype=np.float64) * exposure)).astype(np.float32)
    radiance = (radiance * inv_refl).astype(np.float32, copy=False)
    # Renormalise in float32 so decoders and composition can rely on unit length.
    directions = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    pixels = np.stack([xs, ys], axis=1).astype(np.int32)
    return Samples(directions.astype(np.float32, copy=False), radiance, capture, viewpoint, view_direction, rejected, pixels)
