"""Thinning the whole-frame ("dense") sampling: the list keeps the thesis grid, meshes are capped too,
and the log says so once per change."""

from __future__ import annotations

import logging
import math
from dataclasses import replace

import cv2
import numpy as np
import pytest
import trimesh

from gleam_node.pose.target import MeshObject, synthetic_target
from gleam_node.pose.tracking import Pose
from gleam_node.sampling.frame import sample_frame, select_list
from gleam_node.sampling.samples import sphere_bbox
from gleam_node.synthetic import SyntheticCamera, SyntheticConfig


@pytest.fixture(scope="module")
def shot():
    cam = SyntheticCamera(SyntheticConfig(ldr=False))
    frame = cam.frame_at(0.0)
    return cam, frame, Pose(frame.truth["rvec"], frame.truth["tvec"], True)


def _max_dense_for_pitch(cam, frame, pose, target, pitch):
    """A max_dense_samples that makes the sphere path thin to exactly ``pitch``."""
    rot = cv2.Rodrigues(np.asarray(pose.rvec, np.float64))[0]
    box = sphere_bbox(
        rot @ target.obj.centre_m + np.asarray(pose.tvec).reshape(3),
        target.obj.radius_m,
        cam.intrinsics.for_size(frame.image.shape[1], frame.image.shape[0]),
    )
    area = (box[2] - box[0]) * (box[3] - box[1]) * math.pi / 4.0
    return int(area / (pitch - 0.5) ** 2)


@pytest.mark.parametrize("pitch, skip_pixels", [(3, 1), (2, 3), (3, 0)])
def test_centre_list_from_a_thinned_frame_is_the_thesis_grid(shot, pitch, skip_pixels):
    """Own frame thinned to pitch d, list of pitch skip+1: the list is what the thesis's own pass
    (every (skip+1)-th pixel, centre-out, max_samples) gives, whether or not d divides the pitch."""
    cam, frame, pose = shot
    target = synthetic_target()
    dense = sample_frame(
        frame,
        pose,
        target,
        cam.intrinsics,
        order="image",
        max_dense_samples=_max_dense_for_pitch(cam, frame, pose, target, pitch),
    )
    assert dense.pitch == pitch
    assert np.all(dense.pixels % pitch == 0)
    lst = select_list(
        dense,
        max_samples=400,
        order="centre",
        skip_pixels=skip_pixels,
        object_centre_m=target.obj.bounding_centre_m,
        bright_share=0.0,
    )
    thesis = sample_frame(frame, pose, target, cam.intrinsics, skip_pixels=skip_pixels, max_samples=400, order="centre")
    assert lst.count == thesis.count == 400
    np.testing.assert_array_equal(lst.pixels, thesis.pixels)
    np.testing.assert_array_equal(lst.directions, thesis.directions)


def test_thinned_frame_without_its_frame_falls_back_to_the_nearest_grid(shot):
    cam, frame, pose = shot
    target = synthetic_target()
    dense = sample_frame(
        frame,
        pose,
        target,
        cam.intrinsics,
        order="image",
        max_dense_samples=_max_dense_for_pitch(cam, frame, pose, target, 3),
    )
    detached = dense.subset(np.arange(dense.count))  # subsets drop the way back to the frame
    assert detached.resample is None and detached.pitch == 3
    lst = select_list(detached, max_samples=400, order="centre", skip_pixels=1)
    # Pitch 3 (the dense grid itself), not lcm(3, 2) = 6: 400 samples close around the centre.
    assert lst.count == 400 and not np.all(lst.pixels % 6 == 0)


def test_thinning_is_logged_once_per_change_of_pitch(shot, caplog):
    cam, frame, pose = shot
    target = synthetic_target()
    three = _max_dense_for_pitch(cam, frame, pose, target, 3)
    four = _max_dense_for_pitch(cam, frame, pose, target, 4)
    sample_frame(frame, pose, target, cam.intrinsics, order="image", max_dense_samples=three)
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="gleam_node.sampling.frame"):
        pitches = [
            sample_frame(frame, pose, target, cam.intrinsics, order="image", max_dense_samples=m).pitch
            for m in (three, three, three, four, four, three, None, 10**9, 10**9)
        ]
    assert pitches == [3, 3, 3, 4, 4, 3, 1, 1, 1]
    messages = [r.getMessage() for r in caplog.records]
    assert len(messages) == 3, messages  # 3 -> 4, 4 -> 3, 3 -> 1 (None does not thin and says nothing)
    assert "every 4-th" in messages[0] and "every 3-th" in messages[1] and "again" in messages[2]


def test_mesh_targets_are_thinned_to_max_dense_samples(shot):
    """A mesh in view costs at most max_dense_samples rays, spread evenly over what it shows."""
    cam, frame, pose = shot
    ball = synthetic_target()
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=ball.obj.radius_m)
    mesh.apply_translation(ball.obj.centre_m)
    target = replace(ball, obj=MeshObject(mesh))
    full = sample_frame(frame, pose, target, cam.intrinsics, order="image")
    assert full.pitch == 1 and full.count > 5000
    cap = full.count // 6
    thin = sample_frame(frame, pose, target, cam.intrinsics, order="image", max_dense_samples=cap)
    assert thin.pitch >= 2 and np.all(thin.pixels % thin.pitch == 0)
    assert cap / 2 < thin.count <= cap
    # Even thinning, not a cut to the centre: the directions reach as far from the camera as before.
    rot = cv2.Rodrigues(np.asarray(pose.rvec, np.float64))[0]
    to_camera = -rot.T @ np.asarray(pose.tvec).reshape(3) - target.obj.bounding_centre_m
    to_camera /= np.linalg.norm(to_camera)
    reach = {
        name: np.degrees(np.arccos(np.clip(s.directions @ to_camera, -1, 1))).max()
        for name, s in (("full", full), ("thin", thin))
    }
    assert reach["thin"] > reach["full"] - 5.0, reach
    # The centre-order list from the thinned mesh frame is the thesis's own pass, within the cap.
    lst = select_list(
        thin, max_samples=200, order="centre", skip_pixels=thin.pitch, object_centre_m=target.obj.bounding_centre_m
    )
    thesis = sample_frame(frame, pose, target, cam.intrinsics, skip_pixels=thin.pitch, max_samples=200, order="centre")
    assert lst.count == 200 and np.all(lst.pixels % (thin.pitch + 1) == 0)
    np.testing.assert_array_equal(lst.pixels, thesis.pixels)
