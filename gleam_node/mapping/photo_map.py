"""One photo of a mirror ball -> cube map in one pass, without the radiance samples in between.

``sphere_frame_cubemap`` is ``compose_cubemap(sample_frame(...))`` in "mean" mode for a sphere
target, every pixel of pitch ``skip_pixels + 1`` (no cap, image order): the same preparation
(``sampling.frame.frame_view``/``sphere_view``: pose, intrinsics, exposure x reflectance, pixel
box), the same per-pixel geometry and rounding to float32, the same texel binning in the same
blocks (``compose_kernels.bin_block``), then ``compose.finish_texel_sums``. So the map is the
two-step one, bit for bit, and costs about half as much: the ~40 bytes a sample of arrays that
``sample_frame`` writes and ``compose_cubemap`` reads back (30 MB for a 1024 px ball) are never made.

Meshes (and the numpy backend) take the two-step path.
"""

from __future__ import annotations

import math

import numpy as np

from gleam_node.capture.camera import Frame
from gleam_node.capture.intrinsics import Intrinsics
from gleam_node.mapping import compose
from gleam_node.pose.target import SphereObject, Target
from gleam_node.pose.tracking import Pose
from gleam_node.sampling.dense import rejected_counts, sphere_kernel_inputs
from gleam_node.sampling.frame import check_pitch_and_grazing, frame_view, sample_frame, sphere_view

__all__ = ["sphere_frame_cubemap"]


def _empty(face_size: int) -> compose.ComposeResult:
    r = int(face_size)
    return compose.ComposeResult(np.zeros((6, r, r, 3), np.float32), np.zeros((6, r, r), bool), 0)


def sphere_frame_cubemap(
    frame: Frame,
    pose: Pose,
    target: Target,
    intrinsics: Intrinsics,
    *,
    face_size: int = 64,
    radius_texels: int = 0,
    grazing_limit_deg: float = 80.0,
    skip_pixels: int = 0,
    backend: str = "numba",
) -> tuple[compose.ComposeResult, dict[str, int]]:
    """(cube map, rejection counts) of one frame: ``compose_cubemap`` ("mean" mode, ``face_size``,
    ``radius_texels``) of ``sample_frame(frame, pose, target, intrinsics, skip_pixels=...,
    grazing_limit_deg=...)``'s samples with their solid angles, and that call's ``Samples.rejected``.

    Sphere targets with the numba backend run the fused kernel; meshes and backend "numpy" run the
    two steps. Bad arguments raise ValueError (``compose.ComposeInputError`` for the map's), a
    non-finite pixel ComposeInputError, as the two steps do.
    """
    check_pitch_and_grazing(skip_pixels, grazing_limit_deg)
    compose._check_params(face_size, radius_texels, backend, "mean")
    obj = target.obj
    if not isinstance(obj, SphereObject) or backend != "numba":
        samples = sample_frame(
            frame,
            pose,
            target,
            intrinsics,
            skip_pixels=skip_pixels,
            grazing_limit_deg=grazing_limit_deg,
            backend=backend,
        )
        res = compose.compose_cubemap(
            samples.directions,
            samples.radiance,
            face_size=face_size,
            radius_texels=radius_texels,
            backend=backend,
            solid_angle_sr=samples.solid_angle_sr,
        )
        return res, dict(samples.rejected)
    if not pose.ok:
        return _empty(face_size), {"no_pose": 1}
    view = frame_view(frame, pose, target, intrinsics)
    centre_cam, box = sphere_view(view, obj)
    if box is None:
        return _empty(face_size), {"object_off_screen": 1}
    args = sphere_kernel_inputs(
        frame.image,
        frame.saturated,
        view.rot,
        centre_cam,
        obj.radius_m,
        view.intr,
        box,
        int(skip_pixels) + 1,
        math.cos(math.radians(grazing_limit_deg)),
        view.scale,
    )
    from gleam_node.mapping.photo_map_kernels import _sphere_texel_sums_kernel

    r = int(face_size)
    wsum = np.zeros((2, 6 * r * r))
    acc = np.zeros((2, 6 * r * r, 5))
    n, grazing, sat, bad = _sphere_texel_sums_kernel(
        *args, r, compose._texel_sr_flat(r), wsum, acc, int(radius_texels) > 0
    )
    if bad >= 0:
        raise compose.ComposeInputError(f"sphere_frame_cubemap: sample {bad} (in image order) is not finite")
    rejected = rejected_counts(grazing, sat)
    if n == 0:
        return _empty(face_size), rejected
    return compose.finish_texel_sums(wsum, acc, r, int(radius_texels), "numba", int(n)), rejected
