"""sphere_frame_cubemap: the fused photo -> map pass equals sample_frame + compose_cubemap, bit for bit."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gleam_node.capture.intrinsics import Intrinsics
from gleam_node.mapping import compose
from gleam_node.mapping.envmaps import load_environment
from gleam_node.mapping.photo_map import sphere_frame_cubemap
from gleam_node.photo.mirror_ball import render_mirror_ball
from gleam_node.pose.tracking import Pose
from gleam_node.sampling.frame import sample_frame


def _two_step(
    shot, frame=None, intrinsics=None, *, face_size=64, radius_texels=0, grazing_limit_deg=80.0, skip_pixels=0
):
    s = sample_frame(
        frame or shot.frame,
        shot.pose,
        shot.target,
        intrinsics or shot.intrinsics,
        skip_pixels=skip_pixels,
        grazing_limit_deg=grazing_limit_deg,
    )
    res = compose.compose_cubemap(
        s.directions, s.radiance, face_size=face_size, radius_texels=radius_texels, solid_angle_sr=s.solid_angle_sr
    )
    return res, s.rejected


def _assert_fused_equals_two_step(shot, frame=None, intrinsics=None, **kw):
    res, rejected = sphere_frame_cubemap(
        frame or shot.frame, shot.pose, shot.target, intrinsics or shot.intrinsics, **kw
    )
    ref, ref_rejected = _two_step(shot, frame, intrinsics, **kw)
    assert res.sample_count == ref.sample_count > 0
    assert rejected == ref_rejected
    assert np.array_equal(res.idw_mask, ref.idw_mask)
    assert np.array_equal(res.faces, ref.faces)  # the same blocks of the same float32 samples
    return res, rejected


def _sky(d):
    """A smooth sky with a small sun far above 1 (saturates an 8-bit frame)."""
    sun = np.exp((d @ np.array([0.48, 0.6, 0.64]) - 1.0) * 400.0)[:, None] * np.array([40.0, 36.0, 30.0])
    return (0.2 + 0.15 * d[:, 2:3] + 0.05 * d[:, :1] * np.array([1.0, 0.5, 0.2]) + sun).astype(np.float32)


def test_fused_equals_two_step_on_a_real_probe(shared_data):
    env = load_environment(shared_data / "probes" / "stpeters_cross.hdr", 64)
    shot = render_mirror_ball(env, size_px=360, ball_radius_px=150.0)
    for kw in (
        dict(grazing_limit_deg=90.0),
        dict(grazing_limit_deg=80.0, radius_texels=2, face_size=64),
        dict(skip_pixels=1, face_size=16),
    ):
        _assert_fused_equals_two_step(shot, **kw)


def test_fused_equals_two_step_with_lens_distortion_saturation_and_exposure():
    shot = render_mirror_ball(_sky, size_px=240, ball_radius_px=90.0, view_direction=(0.2, -1.0, 0.5), ldr=True)
    assert shot.frame.saturated is not None and shot.frame.saturated.any()
    k = shot.intrinsics.camera_matrix
    lens = Intrinsics(k, np.array([-0.2, 0.05, 0.001, -0.002, 0.0]), 240, 240)
    frame = replace(shot.frame, exposure=2.5)
    for intr in (lens, shot.intrinsics):
        res, rejected = _assert_fused_equals_two_step(shot, frame, intr, grazing_limit_deg=75.0)
        assert rejected["saturated"] > 0 and rejected["grazing"] > 0
    _assert_fused_equals_two_step(shot, frame, lens, skip_pixels=2, face_size=16, radius_texels=1)


@settings(max_examples=12, deadline=None)
@given(
    view=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(0.2, 1)),
    radius_px=st.floats(8.0, 60.0),
    skip=st.integers(0, 2),
    grazing=st.floats(30.0, 90.0),
    face_size=st.sampled_from([16, 32]),
)
def test_fused_equals_two_step_property(view, radius_px, skip, grazing, face_size):
    shot = render_mirror_ball(_sky, size_px=128, ball_radius_px=radius_px, view_direction=view)
    _assert_fused_equals_two_step(shot, skip_pixels=skip, grazing_limit_deg=grazing, face_size=face_size)


def test_no_pose_off_screen_and_bad_input():
    shot = render_mirror_ball(_sky, size_px=96, ball_radius_px=30.0)
    lost = Pose(shot.pose.rvec, shot.pose.tvec, False)
    res, rejected = sphere_frame_cubemap(shot.frame, lost, shot.target, shot.intrinsics, face_size=16)
    assert rejected == {"no_pose": 1} and res.sample_count == 0 and not res.faces.any()
    behind = Pose(shot.pose.rvec, -shot.pose.tvec, True)
    res, rejected = sphere_frame_cubemap(shot.frame, behind, shot.target, shot.intrinsics, face_size=16)
    assert rejected == {"object_off_screen": 1} and res.sample_count == 0
    with pytest.raises(ValueError, match="grazing_limit_deg"):
        sphere_frame_cubemap(shot.frame, shot.pose, shot.target, shot.intrinsics, grazing_limit_deg=0.0)
    with pytest.raises(compose.ComposeInputError, match="face_size"):
        sphere_frame_cubemap(shot.frame, shot.pose, shot.target, shot.intrinsics, face_size=8)
    image = shot.frame.image.copy()
    image[48, 48, 1] = np.inf  # the ball's centre
    with pytest.raises(compose.ComposeInputError, match="not finite"):
        sphere_frame_cubemap(replace(shot.frame, image=image), shot.pose, shot.target, shot.intrinsics)
    with pytest.raises(compose.ComposeInputError, match="not finite"):
        _two_step(shot, replace(shot.frame, image=image))


def test_numpy_backend_takes_the_two_steps():
    shot = render_mirror_ball(_sky, size_px=96, ball_radius_px=30.0)
    res, rejected = sphere_frame_cubemap(
        shot.frame, shot.pose, shot.target, shot.intrinsics, face_size=16, backend="numpy"
    )
    ref, ref_rejected = _two_step(shot, face_size=16)
    assert rejected == ref_rejected
    np.testing.assert_allclose(res.faces, ref.faces, rtol=1e-6)
