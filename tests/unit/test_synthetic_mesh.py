"""The synthetic scene drawing a target file's marker and mesh, sampled back against the ground truth."""

from __future__ import annotations

import pathlib

import numpy as np
import pytest

from gleam_node.capture.camera import CameraError, open_camera
from gleam_node.pose.target import synthetic_target
from gleam_node.pose.tracking import Pose, estimate_pose
from gleam_node.sampling.frame import sample_frame

EXAMPLES = pathlib.Path(__file__).resolve().parents[2] / "gleam_node" / "examples"
FIGURINE = EXAMPLES / "target-figurine.toml"


@pytest.mark.parametrize("azimuth", [30, 200])
def test_figurine_frames_sample_back_to_the_environment(azimuth):
    cam = open_camera(f"synthetic:azimuth={azimuth},fps=0", target_path=FIGURINE)
    assert cam.target.target_id == "figurine"
    frame = cam.frame_at(0.4)
    # Its own marker (id 1) is drawn and found; the built-in rig's (id 0) is not there.
    pose = estimate_pose(frame, cam.target, cam.intrinsics)
    assert pose.ok, pose.reason
    assert not estimate_pose(frame, synthetic_target(), cam.intrinsics).ok
    truth = Pose(frame.truth["rvec"], frame.truth["tvec"], True)
    s = sample_frame(frame, truth, cam.target, cam.intrinsics, max_samples=3000)
    assert s.count == 3000
    assert s.rejected.get("reflection_hits_object", 0) > 0  # the neck sees the body
    # HDR frames at the true pose: the sampler's rasterised mesh against the scene's ray-cast one.
    want = cam.scene.ground_truth_radiance(s.directions, 0.4)
    rel = np.abs(s.radiance - want).max(axis=1) / (want.max(axis=1) + 0.01)
    assert np.mean(rel < 0.05) > 0.97, np.mean(rel < 0.05)


def test_target_option_and_errors(tmp_path):
    cam = open_camera(f"synthetic:target={FIGURINE}")
    assert cam.target.target_id == "figurine"
    assert open_camera("synthetic").target is None  # the built-in rig
    static = tmp_path / "static.toml"
    static.write_text(
        'target_id = "rig"\nreflectance = [0.8, 0.8, 0.8]\n[static_pose]\nrvec = [0, 0, 0]\n'
        'tvec = [0, 0, 0.5]\n[object]\ntype = "sphere"\nradius_m = 0.04\ncentre_m = [0, 0, 0]\n'
    )
    with pytest.raises(CameraError, match="marker targets only"):
        open_camera("synthetic", target_path=static)
    with pytest.raises(CameraError, match="nope.toml"):
        open_camera("synthetic:target=nope.toml")


def _sun_energy_ratio(pixel_area: bool, azimuth: int, solid: bool) -> float:
    """The sun's energy (within 12 degrees) in the own map of one HDR figurine frame, over the truth's."""
    from gleam_node.mapping import cubemap
    from gleam_node.mapping.compose import compose_cubemap

    cam = open_camera(f"synthetic:azimuth={azimuth},fps=0,pixel_area={int(pixel_area)}", target_path=FIGURINE)
    frame = cam.frame_at(0.4)
    s = sample_frame(frame, Pose(frame.truth["rvec"], frame.truth["tvec"], True), cam.target, cam.intrinsics)
    faces = compose_cubemap(
        s.directions, s.radiance, face_size=32, radius_texels=2, solid_angle_sr=s.solid_angle_sr if solid else None
    ).faces
    dirs = cubemap.face_texel_directions(32).reshape(-1, 3)
    near = dirs @ cam.scene.environment.sun_direction > np.cos(np.radians(12.0))
    weights = cubemap.texel_solid_angles(32).reshape(-1)[near]
    luma = np.array([0.2126, 0.7152, 0.0722])
    truth = cam.scene.ground_truth_cubemap(32, 0.4).reshape(-1, 3)[near] @ luma
    return float((faces.reshape(-1, 3)[near] @ luma) @ weights / (truth @ weights))


def test_mesh_pixels_average_over_their_area_and_samples_keep_the_suns_energy():
    """The figurine's pixels each reflect 3-7 degrees, about the sun's size: a camera's pixels
    average the light over that (the synthetic camera now does), and samples that know their solid
    angle put the sun's energy back where it was. Centre-ray frames sampled as points gave
    0.58-1.35x of it; these within 10 % at 0 and 60 degrees."""
    for azimuth in (0, 60):
        assert abs(_sun_energy_ratio(True, azimuth, True) - 1.0) < 0.10, azimuth
    assert max(abs(_sun_energy_ratio(False, a, False) - 1.0) for a in (0, 60)) > 0.25
