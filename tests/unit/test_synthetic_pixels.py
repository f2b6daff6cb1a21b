"""Synthetic ball pixels average over their area, and a frame's sun keeps its energy into the map."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gleam_node.mapping import cubemap
from gleam_node.mapping.compose import compose_cubemap
from gleam_node.outputs import metrics
from gleam_node.pose.target import synthetic_target
from gleam_node.pose.tracking import Pose
from gleam_node.sampling.frame import sample_frame
from gleam_node.synthetic import SyntheticCamera, SyntheticConfig
from gleam_node.synthetic.pixels import area_sampled


def _sun_cone(cam):
    env = cam.scene.environment
    return env.sun_direction, math.cos(math.radians(env.sun_radius_deg + 5.0))


def _frame_samples(azimuth, pixel_area):
    cam = SyntheticCamera(SyntheticConfig.from_options(f"azimuth={azimuth},fps=0,ldr=0,pixel_area={int(pixel_area)}"))
    frame = cam.frame_at(0.0)
    truth = Pose(frame.truth["rvec"], frame.truth["tvec"], True)
    return cam, sample_frame(frame, truth, synthetic_target(), cam.intrinsics, order="image")


def test_area_sampled_pixel_is_the_mean_over_its_area():
    # A half-plane edge at x = 10.3 through pixel 10: the pixel's value is the covered fraction.
    def shade(px, py, area):
        return np.repeat((px >= 10.3).astype(np.float32)[:, None], 3, axis=1), np.ones(px.size, bool)

    values, drawn = area_sampled(shade, 8, 0, 13, 3)
    assert drawn.all()
    np.testing.assert_allclose(values[:, 2, 0], 0.25, atol=1e-6)  # 4 x 4 rays: one column of 4 past the edge
    np.testing.assert_allclose(values[:, [0, 1], 0], 0.0)
    np.testing.assert_allclose(values[:, [3, 4], 0], 1.0)
    point, _ = area_sampled(shade, 8, 0, 13, 3, edge_ratio=np.inf)
    np.testing.assert_allclose(point[:, 2, 0], 0.0)  # the centre ray at 10.0 misses


@pytest.mark.parametrize("azimuth", [0, 120, 240])
def test_sun_energy_in_a_frame_does_not_depend_on_where_pixel_centres_fall(azimuth):
    cam, s = _frame_samples(azimuth, pixel_area=True)
    sun, cos_cone = _sun_cone(cam)
    near = s.directions @ sun > cos_cone
    energy = float((s.radiance[near].mean(axis=1) * s.solid_angle_sr[near]).sum())
    dirs, w = cubemap.texel_geometry(64)
    truth_faces = cam.scene.ground_truth_cubemap(64, supersample=8)
    truth = float((truth_faces.reshape(-1, 3).mean(axis=1) * w.reshape(-1))[dirs.reshape(-1, 3) @ sun > cos_cone].sum())
    assert energy == pytest.approx(truth, rel=0.02)
    # ... and the map composed from that one frame keeps it (footprints spread over the texels they cover).
    res = compose_cubemap(s.directions, s.radiance, face_size=32, radius_texels=2, solid_angle_sr=s.solid_angle_sr)
    faces32 = cam.scene.ground_truth_cubemap(32, supersample=8)
    assert metrics.sh9_irradiance_relative_error(res.faces, faces32) < 0.05
    assert metrics.dominant_light_error_deg(res.faces, faces32) < 1.0


def test_centre_rays_alone_miss_part_of_a_small_sun():
    """Why the pixels average: at azimuth 240 the centre rays see about 0.8x of the sun."""
    cam, s = _frame_samples(240, pixel_area=False)
    _, area = _frame_samples(240, pixel_area=True)
    sun, cos_cone = _sun_cone(cam)

    def energy(x):
        near = x.directions @ sun > cos_cone
        return float((x.radiance[near].mean(axis=1) * x.solid_angle_sr[near]).sum())

    assert abs(energy(s) / energy(area) - 1.0) > 0.1
