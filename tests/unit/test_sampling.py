"""Sampling geometry: reflection law, sphere vs mesh paths, kernels vs numpy, ordering, rejections,
and end to end against the synthetic scene's ground truth."""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from gleam_node.sampling import mesh as meshcast
from gleam_node.sampling import raycast
from gleam_node.capture.camera import Frame
from gleam_node.sampling.frame import Samples, reflect, sample_frame
from gleam_node.synthetic import SyntheticCamera, SyntheticConfig
from gleam_node.pose.target import MeshObject, synthetic_target
from gleam_node.pose.tracking import Pose, estimate_pose

unit3 = st.tuples(*(st.floats(-1, 1, allow_nan=False) for _ in range(3))).filter(lambda v: 0.1 < np.linalg.norm(v))


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


@settings(max_examples=200, deadline=None)
@given(unit3, unit3)
def test_reflection_law(d, n):
    d, n = _unit(d), _unit(n)
    r = reflect(d[None], n[None])[0]
    assert np.isclose(np.linalg.norm(r), 1.0, atol=1e-12)
    # angle of incidence == angle of reflection, on the other side of the normal
    assert np.isclose(np.dot(-d, n), np.dot(r, n), atol=1e-12)
    # d, n and r are coplanar; reflecting twice gives d back
    assert abs(np.dot(np.cross(d, n), r)) < 1e-12
    assert np.allclose(reflect(r[None], n[None])[0], d, atol=1e-12)


@pytest.fixture(scope="module")
def scene_frame():
    # Centre rays only: each pixel is then exactly the truth along its direction.
    cam = SyntheticCamera(SyntheticConfig(ldr=False, pixel_area=False))
    frame = cam.frame_at(0.0)
    pose = Pose(frame.truth["rvec"], frame.truth["tvec"], True)
    return cam, frame, pose


def _match_by_pixel(a: Samples, b: Samples):
    index = {tuple(p): i for i, p in enumerate(a.pixels)}
    pairs = np.array([(index[tuple(p)], j) for j, p in enumerate(b.pixels) if tuple(p) in index])
    return pairs[:, 0], pairs[:, 1]


def _angles_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=1), -1.0, 1.0)))


def test_sphere_path_matches_ground_truth_with_true_pose(scene_frame):
    cam, frame, pose = scene_frame
    s = sample_frame(frame, pose, synthetic_target(), cam.intrinsics)
    assert s.count > 4000
    assert s.directions.dtype == np.float32 and s.radiance.dtype == np.float32
    assert np.allclose(np.linalg.norm(s.directions, axis=1), 1.0, atol=1e-6)
    gt = cam.scene.ground_truth_radiance(s.directions, 0.0)
    # Same rays as the renderer: only float32 rounding of the direction separates them.
    rel = np.abs(s.radiance - gt).max(axis=1) / np.maximum(gt.max(axis=1), 1e-3)
    assert np.mean(rel < 1e-3) > 0.995
    assert np.allclose(s.viewpoint, frame.truth["camera_position_m"], atol=1e-9)


def test_mesh_path_agrees_with_sphere_within_0_1_deg(scene_frame):
    cam, frame, pose = scene_frame
    target = synthetic_target()
    ref = sample_frame(frame, pose, target, cam.intrinsics)
    # Subdivision 6 (82k faces) with barycentric vertex normals: every sample within 0.1 degree.
    # (Subdivision 5 gets 99 % within 0.15 deg, worst 0.26 deg at 80 deg incidence: flat facets sit
    # up to 1e-4 r inside the sphere, which shifts grazing hits.)
    for sub, p99_deg, max_deg in ((6, 0.07, 0.1), (5, 0.15, 0.3)):
        mesh = trimesh.creation.icosphere(subdivisions=sub, radius=target.obj.radius_m)
        mesh.apply_translation(target.obj.centre_m)
        mt = replace(target, obj=MeshObject(mesh))
        for backend in meshcast.BACKENDS:
            rot = cv2.Rodrigues(pose.rvec)[0]
            to_cam = -rot.T @ pose.tvec - target.obj.centre_m
            res = meshcast.cast_mesh(
                mt.obj,
                rot,
                pose.tvec,
                cam.intrinsics,
                step=1,
                cos_limit=math.cos(math.radians(80)),
                saturated=None,
                to_camera=to_cam / np.linalg.norm(to_cam),
                max_samples=None,
                backend=backend,
            )
            pixels = np.stack([res.xs, res.ys], 1)
            got = Samples(res.directions, np.zeros_like(res.directions), 0.0, np.zeros(3), np.zeros(3), {}, pixels)
            ia, ib = _match_by_pixel(ref, got)
            assert ia.size > 0.99 * ref.count
            ang = _angles_deg(ref.directions[ia], got.directions[ib])
            assert np.percentile(ang, 99) < p99_deg, (sub, backend)
            assert ang.max() < max_deg, (sub, backend)


def test_mesh_solid_angles_agree_with_the_spheres(scene_frame):
    """Each mesh sample's solid angle (the reflected direction's Jacobian over its pixel) against the
    analytic sphere's (Coddington): an icosphere of the ball gives them per pixel within a few %,
    in sum within 0.1 %."""
    cam, frame, pose = scene_frame
    target = synthetic_target()
    ref = sample_frame(frame, pose, target, cam.intrinsics)
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=target.obj.radius_m)
    mesh.apply_translation(target.obj.centre_m)
    got = sample_frame(frame, pose, replace(target, obj=MeshObject(mesh)), cam.intrinsics)
    ia, ib = _match_by_pixel(ref, got)
    ratio = got.solid_angle_sr[ib] / ref.solid_angle_sr[ia]
    assert abs(np.median(ratio) - 1) < 0.002 and np.percentile(np.abs(ratio - 1), 98) < 0.06
    assert abs(got.solid_angle_sr[ib].sum() / ref.solid_angle_sr[ia].sum() - 1) < 0.001
    # Faceted (flat normals): a plane mirror keeps the beam's solid angle, ~100x smaller here.
    flat = sample_frame(frame, pose, replace(target, obj=MeshObject(mesh, smooth_normals=False)), cam.intrinsics)
    k = cam.intrinsics.camera_matrix
    rays = cam.intrinsics.pixel_rays(flat.pixels[:, 0], flat.pixels[:, 1], np.float64)
    np.testing.assert_allclose(flat.solid_angle_sr, rays[:, 2] ** 3 / (k[0, 0] * k[1, 1]), rtol=1e-4)


def test_solid_angle_kernel_matches_numpy_reference():
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    mesh.apply_translation([0.1, -0.2, 5.0])
    v = np.asarray(mesh.vertices)
    ids = np.arange(len(mesh.faces))
    rays = v[mesh.faces].mean(axis=1) + 0.01
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    area = np.full(len(ids), 1e-6)
    for vn in (np.asarray(mesh.vertex_normals), np.zeros((0, 3))):
        a = meshcast.reflected_solid_angles(rays, ids, v, mesh.faces, np.asarray(mesh.face_normals), vn, area)
        b = meshcast.reflected_solid_angles_reference(rays, ids, v, mesh.faces, np.asarray(mesh.face_normals), vn, area)
        front = np.einsum("ij,ij->i", np.asarray(mesh.face_normals), rays) < 0
        np.testing.assert_allclose(a[front], b[front], rtol=1e-6)
        assert np.all(a[front] > 0)


def test_raster_kernel_matches_numpy_reference():
    rng = np.random.default_rng(1)
    tri_px = rng.uniform(0, 40, size=(60, 3, 2))
    tri_invz = rng.uniform(0.5, 2.0, size=(60, 3))
    for step in (1, 3):
        a = meshcast.raster_triangle_ids(tri_px, tri_invz, (2, 3, 37, 41), step)
        b = meshcast.raster_triangle_ids_reference(tri_px, tri_invz, (2, 3, 37, 41), step)
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)
        assert np.count_nonzero(a[2] >= 0) > 0.5 * a[2].size


def test_shade_kernel_matches_numpy_reference():
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    mesh.apply_translation([0.1, -0.2, 5.0])
    v = np.asarray(mesh.vertices)
    ids = np.arange(len(mesh.faces))
    centroids = v[mesh.faces].mean(axis=1) + 0.01
    rays = centroids / np.linalg.norm(centroids, axis=1, keepdims=True)
    for vn in (np.asarray(mesh.vertex_normals), np.zeros((0, 3))):
        a = meshcast.shade_hits(rays, ids, v, mesh.faces, np.asarray(mesh.face_normals), vn, 0.2)
        b = meshcast.shade_hits_reference(rays, ids, v, mesh.faces, np.asarray(mesh.face_normals), vn, 0.2)
        np.testing.assert_array_equal(a[2], b[2])
        assert 0 < np.count_nonzero(a[2]) < len(ids)  # front faces kept, back faces rejected
        np.testing.assert_allclose(a[0][a[2]], b[0][b[2]], atol=1e-12)
        np.testing.assert_allclose(a[1][a[2]], b[1][b[2]], atol=1e-12)


def test_centre_first_prefix_equals_full_computation(scene_frame):
    cam, frame, pose = scene_frame
    target = synthetic_target()
    for skip in (0, 1, 2):
        full = sample_frame(frame, pose, target, cam.intrinsics, skip_pixels=skip, order="centre")
        for m in (100, 1000):
            fast = sample_frame(frame, pose, target, cam.intrinsics, skip_pixels=skip, max_samples=m)
            assert fast.count == min(m, full.count)
            np.testing.assert_array_equal(fast.pixels, full.pixels[:m])
            np.testing.assert_array_equal(fast.directions, full.directions[:m])


def test_order_is_centre_outward_and_skip_widens_coverage(scene_frame):
    cam, frame, pose = scene_frame
    target = synthetic_target()
    s = sample_frame(frame, pose, target, cam.intrinsics, order="centre")
    to_cam = s.viewpoint - target.obj.centre_m
    to_cam /= np.linalg.norm(to_cam)
    dev = np.degrees(np.arccos(np.clip(s.directions @ to_cam, -1, 1)))
    assert np.all(np.diff(dev) >= -1e-2)  # float32 rounding of the renormalised directions only
    assert dev[0] < 2.0 and dev[-1] > 150.0
    spread = []
    for skip in (0, 1, 2):
        p = sample_frame(frame, pose, target, cam.intrinsics, skip_pixels=skip, max_samples=800)
        assert p.count == 800
        spread.append(np.degrees(np.arccos(np.clip(p.directions @ to_cam, -1, 1))).max())
    assert spread[0] < spread[1] < spread[2]


def test_grazing_limit_and_saturation_are_counted(scene_frame):
    cam, frame, pose = scene_frame
    target = synthetic_target()
    wide = sample_frame(frame, pose, target, cam.intrinsics, grazing_limit_deg=89.0)
    narrow = sample_frame(frame, pose, target, cam.intrinsics, grazing_limit_deg=60.0)
    assert narrow.count < wide.count
    assert narrow.rejected["grazing"] - wide.rejected.get("grazing", 0) == wide.count - narrow.count
    sat = np.zeros(frame.image.shape[:2], bool)
    sat[::2] = True
    masked = sample_frame(replace(frame, saturated=sat), pose, target, cam.intrinsics, grazing_limit_deg=89.0)
    assert masked.rejected["saturated"] > 0
    assert masked.count + masked.rejected["saturated"] == wide.count
    assert not np.any(masked.pixels[:, 1] % 2 == 0)


@pytest.mark.parametrize("order", ["image", "centre", "spread"])
def test_clipped_pixels_can_be_kept_as_marked_lower_bounds(scene_frame, order):
    cam, frame, pose = scene_frame
    target = synthetic_target()
    sat = np.zeros(frame.image.shape[:2], bool)
    sat[::2] = True
    sat_frame = replace(frame, saturated=sat)
    cap = None if order == "image" else 900
    every = sample_frame(
        frame, pose, target, cam.intrinsics, grazing_limit_deg=89.0, order=order, max_samples=cap, seed=3
    )
    kept = sample_frame(
        sat_frame,
        pose,
        target,
        cam.intrinsics,
        grazing_limit_deg=89.0,
        order=order,
        max_samples=cap,
        seed=3,
        keep_clipped=True,
    )
    assert kept.rejected["saturated"] > 0 and kept.clipped is not None and kept.clipped.any()
    # The same samples as with no mask at all (the same pixels, values, order for centre), the
    # saturated ones marked: exactly the even rows.
    np.testing.assert_array_equal(kept.clipped, kept.pixels[:, 1] % 2 == 0)
    if order == "centre":
        np.testing.assert_array_equal(kept.pixels, every.pixels)
    elif order == "image":  # the clipped ones after the rest: the same pixels in another order

        def by_pixel(p):
            return p[np.lexsort((p[:, 0], p[:, 1]))]

        np.testing.assert_array_equal(by_pixel(kept.pixels), by_pixel(every.pixels))
    assert kept.count == every.count
    last = kept.clipped_last()
    n = kept.clipped_count
    assert last.clipped[last.count - n :].all() and not last.clipped[: last.count - n].any()
    # A mesh keeps them too (one cast, split by the mask).
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=target.obj.radius_m)
    mesh.apply_translation(target.obj.centre_m)
    mt = replace(target, obj=MeshObject(mesh))
    m = sample_frame(sat_frame, pose, mt, cam.intrinsics, grazing_limit_deg=89.0, keep_clipped=True)
    np.testing.assert_array_equal(m.clipped, m.pixels[:, 1] % 2 == 0)


def test_no_pose_gives_no_samples(scene_frame):
    cam, frame, _ = scene_frame
    s = sample_frame(frame, Pose.failed("no_marker"), synthetic_target(), cam.intrinsics)
    assert s.count == 0 and s.rejected == {"no_pose": 1}


def test_object_off_screen_is_reported(scene_frame):
    cam, frame, pose = scene_frame
    away = Pose(pose.rvec, pose.tvec + np.array([5.0, 0.0, 0.0]), True)
    for target in (
        synthetic_target(),
        replace(synthetic_target(), obj=MeshObject(trimesh.creation.icosphere(2, 0.04))),
    ):
        s = sample_frame(frame, away, target, cam.intrinsics)
        assert s.count == 0 and s.rejected == {"object_off_screen": 1}


def test_reflectance_is_divided_out(scene_frame):
    cam, frame, pose = scene_frame
    target = synthetic_target()
    a = sample_frame(frame, pose, target, cam.intrinsics, max_samples=500)
    b = sample_frame(
        frame,
        pose,
        replace(target, reflectance=np.array([0.5, 0.25, 1.0], np.float32)),
        cam.intrinsics,
        max_samples=500,
    )
    np.testing.assert_allclose(b.radiance, a.radiance * target.reflectance / np.array([0.5, 0.25, 1.0]), rtol=1e-5)


def _two_ball_frame(occluder: bool):
    """A mirror ball touching a second ball: some reflections hit the other ball (a concavity)."""
    a = trimesh.creation.icosphere(subdivisions=4, radius=0.04)
    b = trimesh.creation.icosphere(subdivisions=4, radius=0.03)
    a.apply_translation([0, 0, 0.1])
    b.apply_translation([0.065, 0, 0.1])
    if occluder:
        obj = MeshObject(a, occluder=b)
    else:
        obj = MeshObject(trimesh.util.concatenate([a, b]))
    target = replace(synthetic_target(), obj=obj)
    cam = SyntheticCamera(SyntheticConfig(ldr=False, azimuth_deg=-70, elevation_deg=10))
    frame = cam.frame_at(0.0)
    return cam, frame, Pose(frame.truth["rvec"], frame.truth["tvec"], True), target, b


@pytest.mark.parametrize("rays", ["auto", "bvh"])
@pytest.mark.parametrize("occluder", [False, True])
def test_mesh_rejects_self_reflections_and_blocked_rays(occluder, rays, monkeypatch):
    monkeypatch.setenv(raycast.ENV_VAR, rays)  # "bvh": the path of platforms without embreex
    cam, frame, pose, target, small = _two_ball_frame(occluder)
    s = sample_frame(frame, pose, target, cam.intrinsics)
    assert s.rejected.get("reflection_hits_object", 0) > 20
    if occluder:
        assert s.rejected.get("camera_ray_blocked", 0) > 100
    # The pixels next to those (their value mixes the object's own image in) are rejected too:
    # without that rule the same cast keeps exactly those more.
    assert s.rejected.get("mixed_edge", 0) > 10
    rot = cv2.Rodrigues(pose.rvec)[0]
    args = dict(
        step=1,
        cos_limit=math.cos(math.radians(80)),
        saturated=None,
        to_camera=np.array([0.0, 0.0, 1.0]),
        max_samples=None,
    )
    strict = meshcast.cast_mesh(target.obj, rot, pose.tvec, cam.intrinsics, **args)
    loose = meshcast.cast_mesh(target.obj, rot, pose.tvec, cam.intrinsics, mixed_edges=False, **args)
    kept = set(zip(strict.xs.tolist(), strict.ys.tolist()))
    assert kept < set(zip(loose.xs.tolist(), loose.ys.tolist()))
    assert len(loose.xs) - len(strict.xs) == strict.rejected["mixed_edge"] > 10
    # No kept sample looks into the other ball: its reflected ray from the hit point misses it
    # (checked by brute force, every ray against every triangle, on a random 300 of them).
    pick = np.random.default_rng(0).choice(s.count, size=min(300, s.count), replace=False)
    rot = cv2.Rodrigues(pose.rvec)[0]
    rays_t = cam.intrinsics.pixel_rays(s.pixels[pick, 0], s.pixels[pick, 1]).astype(np.float64) @ rot
    mesh = target.obj.mesh
    first, t = raycast.ray_triangle_reference(s.viewpoint, rays_t, mesh.vertices, mesh.faces)
    assert np.all(first >= 0)
    origin = s.viewpoint + rays_t * t[:, None] + 1e-6 * s.directions[pick]
    again, _ = raycast.ray_triangle_reference(origin, s.directions[pick], small.vertices, small.faces)
    assert not np.any(again >= 0)


def test_end_to_end_estimated_pose_8bit_matches_ground_truth():
    """>= 95 % of samples match the environment along their direction.

    Tolerance, and why: the radiance must lie within the ground truth's range over a 3-degree cone
    around the sample's direction, widened by 3 % + 0.004 for 8-bit sRGB quantisation. The cone is
    the pose error made visible: one 10 cm marker (~180 px wide at 1280x720) gives ~0.1 deg of
    rotation and ~1 mm of translation error, and the ball 16 cm above it turns that into 1-2.5 deg
    of reflected-direction error (measured; the reflection doubles normal errors). Saturated pixels
    (the sun) are rejected by the sampler, so they never count as matches or misses.
    """
    target = synthetic_target()
    fractions = []
    for az, el in ((30, 35), (130, 25), (250, 45)):
        cam = SyntheticCamera(
            SyntheticConfig(width=1280, height=720, azimuth_deg=az, elevation_deg=el, jitter_deg=1.0, seed=az, ldr=True)
        )
        frame = cam.frame_at(0.7)
        pose = estimate_pose(frame, target, cam.intrinsics)
        assert pose.ok, pose.reason
        s = sample_frame(frame, pose, target, cam.intrinsics, max_samples=4000)
        assert s.count == 4000
        lo, hi = cam.scene.ground_truth_range(s.directions, 3.0, 0.7)
        tol = 0.03 * hi + 0.004
        ok = np.all((s.radiance >= lo - tol) & (s.radiance <= hi + tol), axis=1)
        fractions.append(ok.mean())
    assert min(fractions) >= 0.95, fractions


def test_sample_frame_rejects_bad_arguments(scene_frame):
    cam, frame, pose = scene_frame
    with pytest.raises(ValueError, match="skip_pixels"):
        sample_frame(frame, pose, synthetic_target(), cam.intrinsics, skip_pixels=-1)
    with pytest.raises(ValueError, match="grazing_limit_deg"):
        sample_frame(frame, pose, synthetic_target(), cam.intrinsics, grazing_limit_deg=0)


def test_frame_of_other_size_uses_scaled_intrinsics(scene_frame):
    cam, frame, pose = scene_frame
    half = Frame(
        image=cv2.resize(frame.image, (320, 240), interpolation=cv2.INTER_AREA),
        capture_time_s=0.0,
        index=0,
        is_hdr=True,
    )
    s = sample_frame(half, pose, synthetic_target(), cam.intrinsics)
    assert 0.2 * 7000 < s.count < 0.3 * 7500


def test_lens_distortion_is_honoured():
    """A ball near the corner of a distorted lens: samples match only when the distortion is modelled."""
    from gleam_node.capture.intrinsics import Intrinsics, intrinsics_from_fov
    from gleam_node.synthetic import SyntheticScene, look_at_pose, orbit_position

    scene = SyntheticScene()
    pin = intrinsics_from_fov(60.0, 640, 480)
    lens = Intrinsics(pin.camera_matrix, np.array([-0.25, 0.08, 0.0, 0.0, 0.0]), 640, 480)
    target = synthetic_target()
    pos = orbit_position(30.0, 30.0, 0.45)
    rvec, tvec = look_at_pose(pos, target.obj.centre_m + np.array([0.1, -0.08, -0.06]))
    image = scene.render((rvec, tvec), pin, 0.0)
    u, v = lens._undistortion_table()
    k = pin.camera_matrix
    distorted = cv2.remap(
        image, (u * k[0, 0] + k[0, 2]).astype(np.float32), (v * k[1, 1] + k[1, 2]).astype(np.float32), cv2.INTER_LINEAR
    )
    frame = Frame(image=distorted, capture_time_s=0.0, index=0, is_hdr=True)
    pose = Pose(rvec, tvec, True)
    fractions = {}
    for name, intr in (("lens", lens), ("pinhole", pin)):
        s = sample_frame(frame, pose, target, intr, grazing_limit_deg=70.0)
        assert s.count > 1000
        lo, hi = scene.ground_truth_range(s.directions, 1.0)
        tol = 0.03 * hi + 0.004
        fractions[name] = np.all((s.radiance >= lo - tol) & (s.radiance <= hi + tol), axis=1).mean()
    assert fractions["lens"] > 0.95 and fractions["pinhole"] < 0.8, fractions


def test_centre_outward_order_is_the_lexsort_of_angle_row_column():
    from gleam_node.sampling.samples import order_centre_outward

    rng = np.random.default_rng(5)
    n = 4000
    pix = rng.permutation(300 * 200)[:n]
    ys, xs = np.divmod(pix, 300)
    d = rng.normal(size=(n, 3)).astype(np.float32)
    d[::5] = d[1::5][: len(d[::5])]  # equal keys: ties break by row, then column
    d[::13, :] = np.float32([1.0, 0.0, 0.0])  # keys of +-0.0 against (0, 0, 1)
    d[1::13, :] = np.float32([-1.0, 0.0, 0.0])
    to_camera = np.array([0.0, 0.0, 1.0])
    for dirs, cam in ((d, to_camera), (d, np.array([0.3, -0.2, 0.9]))):
        key = -(dirs @ cam.astype(np.float32))
        full = np.lexsort((xs, ys, key))
        np.testing.assert_array_equal(order_centre_outward(dirs, cam, xs, ys, None), full)
        np.testing.assert_array_equal(order_centre_outward(dirs, cam, xs, ys, 777), full[:777])
    wide = xs + 70000  # pixel coordinates that do not pack into 16 bits: lexsort itself
    key = -(d @ to_camera.astype(np.float32))
    np.testing.assert_array_equal(order_centre_outward(d, to_camera, wide, ys, None), np.lexsort((wide, ys, key)))
