"""Light fidelity: dense sampling and its solid angles, coverage-first lists, energy-preserving
composition, all checked against real probes rendered as a mirror ball (gleam_node.photo.mirror_ball)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from gleam_node.capture.frame import Frame
from gleam_node.capture.intrinsics import Intrinsics
from gleam_node.mapping import compose, cubemap, envmaps, lighting
from gleam_node.mapping.store import SampleStore
from gleam_node.outputs import metrics
from gleam_node.policy import get_policy
from gleam_node.sampling import dense, order
from gleam_node.sampling.frame import frame_seed, sample_frame, select_list
from gleam_node.photo.mirror_ball import log_luminance_correlation, render_mirror_ball
from gleam_node.sampling.samples import sphere_bbox
from protocol import decode_samples, encode_samples


@pytest.fixture(scope="module")
def stpeters(shared_data):
    return envmaps.load_environment(shared_data / "probes" / "stpeters_cross.hdr")


@pytest.fixture(scope="module")
def stpeters_shot(stpeters):
    return render_mirror_ball(stpeters)  # 1024 x 1024 pinhole, ball radius 175 px, HDR


def _dense_args(shot, step=1, sat=None):
    rot = cv2.Rodrigues(shot.pose.rvec)[0]
    centre = rot @ shot.target.obj.centre_m + shot.pose.tvec
    box = sphere_bbox(centre, shot.target.obj.radius_m, shot.intrinsics)
    return (
        shot.frame.image,
        sat,
        rot,
        centre,
        shot.target.obj.radius_m,
        shot.intrinsics,
        box,
        step,
        math.cos(math.radians(80)),
        shot.target.reflectance,
    )


def _sun_env(sun_dir, radius_deg, sun=2000.0, sky=0.2):
    cos_r = math.cos(math.radians(radius_deg))

    def radiance(d):
        out = np.full((d.shape[0], 3), sky, np.float32)
        out[d @ sun_dir >= cos_r] = sun
        return out

    return radiance, 2 * math.pi * (1 - cos_r)


def test_dense_kernel_matches_numpy_reference_with_saturation_and_distortion():
    env, _ = _sun_env(np.array([0.0, 0.0, 1.0]), 20.0, sun=5.0)
    shot = render_mirror_ball(env, size_px=200, ball_radius_px=60)
    rng = np.random.default_rng(0)
    sat = rng.random(shot.frame.image.shape[:2]) < 0.1
    for step in (1, 3):
        a = dense.sphere_dense(*_dense_args(shot, step, sat))
        b = dense.sphere_dense_reference(*_dense_args(shot, step, sat))
        assert a[4] == b[4] and a[4]["saturated"] > 0 and a[4]["grazing"] > 0
        for x, y in zip(a[:4], b[:4]):  # the same float32 operations in the same order: the same values
            np.testing.assert_array_equal(x, y)
    k = shot.intrinsics
    warped = Intrinsics(k.camera_matrix, np.array([0.05, -0.01, 0.0, 0.0, 0.0]), k.width, k.height)
    args = list(_dense_args(shot))
    args[5] = warped
    a, b = dense.sphere_dense(*args), dense.sphere_dense_reference(*args)
    for x, y in zip(a[:4], b[:4]):
        np.testing.assert_array_equal(x, y)


def _float64_reflections(px, k, rot, centre, radius):
    """Reference geometry in float64, straight from the rays (the textbook way): each pixel's
    reflected direction (target frame), cos(incidence) and solid angle (dense's module docstring)."""
    u = (px[:, 0] - k[0, 2]) / k[0, 0]
    v = (px[:, 1] - k[1, 2]) / k[1, 1]
    ray = np.stack([u, v, np.ones_like(u)], 1)
    inv = 1.0 / np.linalg.norm(ray, axis=1)
    ray *= inv[:, None]
    b = ray @ centre
    t = b - np.sqrt(np.maximum(b * b - (centre @ centre - radius * radius), 0.0))
    n = (ray * t[:, None] - centre) / radius
    cos_i = -(ray * n).sum(1)
    q = 2.0 * t / radius
    solid = inv**3 / (k[0, 0] * k[1, 1]) * (1.0 + q / cos_i) * (1.0 + q * cos_i)
    return (ray + 2.0 * cos_i[:, None] * n) @ rot, cos_i, solid


@pytest.mark.parametrize("distance_radii", [4.0, 20000.0], ids=["near", "orthographic"])
def test_float32_geometry_keeps_float64_accuracy_near_and_far(distance_radii):
    """The kernel's float32 geometry works on each ray's offset from the ray through the centre: a
    ball 20000 radii away (a telephoto shot, the bench's orthographic crops) spans 1e-4 rad, near
    float32's resolution of a ray itself, yet its reflections match float64 to ~2e-7 rad."""
    radius = 0.05
    centre = np.array([0.3, -0.2, 1.0]) * (distance_radii * radius / math.sqrt(1.13))
    f = 120.0 * distance_radii  # the ball ~120 px in radius, off the axis
    k = np.array([[f, 0.0, 300.0], [0.0, f, 300.0], [0.0, 0.0, 1.0]])
    centre_px = k @ (centre / centre[2])
    k[:2, 2] += 300.0 - centre_px[:2]  # its image in the middle of a 600 px frame
    intr = Intrinsics(k, np.zeros(5), 600, 600)
    rot = cv2.Rodrigues(np.array([0.3, -0.5, 0.2]))[0]
    box = sphere_bbox(centre, radius, intr)
    image = np.ones((600, 600, 3), np.float32)
    px, d, _, solid, _ = dense.sphere_dense(image, None, rot, centre, radius, intr, box, 1, 0.0, np.ones(3))
    ref, cos_i, ref_solid = _float64_reflections(px.astype(np.float64), k, rot, centre, radius)
    assert len(px) > 40000
    err = np.linalg.norm(d.astype(np.float64) - ref, axis=1)
    assert np.median(err) < 5e-7  # float32 rounding of a unit vector alone: ~3e-8
    assert np.max(err[cos_i > 0.2]) < 5e-6
    # Towards the rim cos(incidence), a float32 square root of r^2 - |w|^2, carries more of the
    # rounding: the error grows as 1 / cos(incidence) (~5e-5 rad in the last ring, 2e-3 of a texel).
    assert np.max(err * cos_i) < 2e-6
    inner = cos_i > 0.05
    np.testing.assert_allclose(solid[inner], ref_solid[inner], rtol=2e-4)


@pytest.mark.parametrize(
    "coeffs", [(-0.3, 0.08, 0.0, 0.0, 0.0), (0.2, 0.0, 0.0, 0.0, 0.0)], ids=["barrel", "pincushion"]
)
def test_solid_angles_under_lens_distortion_sum_to_what_the_ball_shows(coeffs):
    """A strongly distorted wide lens squeezes (or stretches) the ball's image off-axis; the pixels'
    solid angles (through the undistortion's Jacobian) still sum to what a pinhole sees of the same
    ball, so texel weights and the coverage fraction do not depend on where the ball is in view."""
    from gleam_node.capture.intrinsics import intrinsics_from_fov

    pin = intrinsics_from_fov(100.0, 800, 600)
    lens = Intrinsics(pin.camera_matrix, np.array(coeffs), 800, 600)
    image = np.zeros((600, 800, 3), np.float32)
    radius, cos_limit = 0.05, math.cos(math.radians(60))
    for off_axis_deg in (0.0, 35.0):
        centre = np.array([0.5 * math.tan(math.radians(off_axis_deg)), 0.1, 0.5])
        counts, sums = {}, {}
        for name, intr in (("pinhole", pin), ("lens", lens)):
            box = sphere_bbox(centre, radius, intr)
            px, _, _, solid, _ = dense.sphere_dense(
                image, None, np.eye(3), centre, radius, intr, box, 1, cos_limit, (1.0, 1.0, 1.0)
            )
            counts[name], sums[name] = len(px), solid.astype(np.float64).sum()
        assert sums["lens"] == pytest.approx(sums["pinhole"], rel=0.02), (off_axis_deg, counts, sums)
    # Off-axis the lens changes the ball's pixel count a lot, so the plain 1 / (fx fy) would be far off.
    assert abs(counts["lens"] / counts["pinhole"] - 1.0) > 0.3, counts


def test_pixel_solid_angles_match_finite_differences_and_sum_to_the_sphere_seen():
    env, _ = _sun_env(np.array([0.0, 0.0, 1.0]), 20.0, sun=5.0)
    shot = render_mirror_ball(env, size_px=400, ball_radius_px=150)
    px, d, _, solid, _ = dense.sphere_dense(*_dense_args(shot))
    grid = {(int(x), int(y)): i for i, (x, y) in enumerate(px)}
    ratios = []
    for i in range(0, len(px), 97):
        x, y = px[i]
        jx, jy = grid.get((x + 1, y)), grid.get((x, y + 1))
        if jx is None or jy is None:
            continue
        fd = np.linalg.norm(np.cross(d[jx].astype(np.float64) - d[i], d[jy].astype(np.float64) - d[i]))
        ratios.append(solid[i] / fd)
    assert len(ratios) > 500
    assert np.median(ratios) == pytest.approx(1.0, abs=0.02)
    assert np.percentile(ratios, 10) > 0.9
    # Within the 80 deg grazing limit the ball shows all directions but a cone of ~20 deg behind it.
    seen = 2 * math.pi * (1 - math.cos(math.radians(160)))
    assert solid.astype(np.float64).sum() == pytest.approx(seen, rel=0.03)


def test_spread_order_matches_reference_and_prefixes_cover_evenly(stpeters_shot):
    s = stpeters_shot
    full = sample_frame(s.frame, s.pose, s.target, s.intrinsics)
    for m in (1, 50, 800):
        np.testing.assert_array_equal(
            order.spread_order(full.directions, m, 7), order.spread_order_reference(full.directions, m, 7)
        )
        np.testing.assert_array_equal(  # the numpy backend (a numpy-first node) orders the same
            order.spread_order(full.directions, m, 7, backend="numpy"), order.spread_order(full.directions, m, 7)
        )
    spread = sample_frame(s.frame, s.pose, s.target, s.intrinsics, max_samples=800, order="spread", seed=1)
    centre = sample_frame(s.frame, s.pose, s.target, s.intrinsics, max_samples=800, skip_pixels=2)
    cov_spread, cov_centre = metrics.coverage(spread.directions), metrics.coverage(centre.directions)
    assert cov_spread > 0.85 > 0.3 > cov_centre
    # A prefix (a list cut short) stays spread: 200 caps of 5 deg can cover at most 0.38.
    assert metrics.coverage(spread.directions[:200]) > 0.3
    other = sample_frame(s.frame, s.pose, s.target, s.intrinsics, max_samples=800, order="spread", seed=2)
    same = len(set(map(tuple, spread.pixels)) & set(map(tuple, other.pixels)))
    assert same < 80  # successive lists choose different directions


def test_one_frame_default_policy_own_map_is_faithful(stpeters_shot):
    """Issue 9: coverage >= 0.85, log-lum correlation >= 0.97, SH9 irradiance error <= 5 %."""
    s = stpeters_shot
    pol = get_policy("coverage-4")
    own = sample_frame(
        s.frame, s.pose, s.target, s.intrinsics, order="image", max_dense_samples=pol.max_own_frame_samples
    )
    res = compose.compose_cubemap(
        own.directions,
        own.radiance,
        face_size=pol.face_size,
        radius_texels=pol.radius_texels,
        mode=pol.composition,
        solid_angle_sr=own.solid_angle_sr,
    )
    truth = s.truth_faces(pol.face_size)
    assert res.idw_mask.mean() >= 0.85
    assert log_luminance_correlation(res.faces, truth) >= 0.97
    assert metrics.sh9_irradiance_relative_error(res.faces, truth) <= 0.05
    # SH9 straight from the samples' solid angles agrees with the truth where the ball sees.
    sh_samples = lighting.sh9_from_samples(own.directions, own.radiance, own.solid_angle_sr)
    sh_truth = lighting.sh9_coefficients(truth)
    assert sh_samples[0] == pytest.approx(sh_truth[0], rel=0.05)
    # The thesis's way (its 800-sample centre-out list, IDW + NN fill) covers a tenth of that.
    t = pol.thesis()
    lst = sample_frame(
        s.frame,
        s.pose,
        s.target,
        s.intrinsics,
        skip_pixels=t.skip_pixels,
        max_samples=t.samples_per_list,
        order=t.list_order,
    )
    old = compose.compose_cubemap(
        lst.directions, lst.radiance, face_size=t.face_size, radius_texels=t.radius_texels, mode=t.composition
    )
    assert old.idw_mask.mean() < 0.2


def test_peer_map_from_one_nodes_lists_covers_what_its_ball_shows(stpeters_shot):
    """Node B sees no object; its map is built only from node A's 800-sample lists (through the
    wire encoding and B's store, at the policy's age and cadence) and must cover >= 70 % of A's."""
    s = stpeters_shot
    pol = get_policy("coverage-4")
    store_b = SampleStore()
    a_map = None
    for k in range(3):  # three updates, 200 ms apart: all within B's 500 ms age
        t = 0.2 * k
        frame = Frame(s.frame.image, t, k, True)
        own = sample_frame(frame, s.pose, s.target, s.intrinsics, order="image")
        lst = select_list(
            own,
            max_samples=pol.samples_per_list,
            order=pol.list_order,
            skip_pixels=pol.skip_pixels,
            seed=frame_seed(frame),
        )
        idx = pol.thin_indices(lst.count, pol.samples_per_list)
        d, rad = decode_samples(encode_samples(lst.directions[idx], lst.radiance[idx]), len(idx))
        store_b.add("node-a", k + 1, t, own.viewpoint, d, rad)
        a_map = compose.compose_cubemap(
            own.directions,
            own.radiance,
            face_size=pol.face_size,
            radius_texels=pol.radius_texels,
            solid_angle_sr=own.solid_angle_sr,
        )
        sel = store_b.select(t, store_b.max_total_samples, pol.max_age_ms)
        b_map = compose.compose_cubemap(
            sel.directions, sel.radiance, face_size=pol.face_size, radius_texels=pol.radius_texels
        )
        shown = a_map.idw_mask
        share = (b_map.idw_mask & shown).sum() / shown.sum()
        assert share >= 0.70, (k, share)
    # With the thesis's centre-out lists the peer gets a sliver.
    t = pol.thesis()
    lst = sample_frame(
        s.frame, s.pose, s.target, s.intrinsics, skip_pixels=t.skip_pixels, max_samples=t.samples_per_list
    )
    thesis_map = compose.compose_cubemap(
        lst.directions, lst.radiance, face_size=t.face_size, radius_texels=t.radius_texels, mode="thesis"
    )
    assert (thesis_map.idw_mask & a_map.idw_mask).sum() / a_map.idw_mask.sum() < 0.2


def test_small_sun_keeps_its_energy_and_size_at_32_texels():
    """A 3 deg sun (0.0086 sr, about two 32² texels) seen in the ball: integral within 5 %,
    apparent solid angle within 1.5x of the truth."""
    view = np.array([1.0, 0.3, 0.4]) / np.linalg.norm([1.0, 0.3, 0.4])
    sun_dir = np.array([0.2, -0.5, 0.8]) / np.linalg.norm([0.2, -0.5, 0.8])
    assert math.degrees(math.acos(sun_dir @ view)) < 120  # well inside what the ball shows
    sky, sun = 0.2, 2000.0
    env, omega = _sun_env(sun_dir, 3.0, sun, sky)
    shot = render_mirror_ball(env)
    own = sample_frame(shot.frame, shot.pose, shot.target, shot.intrinsics)
    res = compose.compose_cubemap(
        own.directions, own.radiance, face_size=32, radius_texels=2, solid_angle_sr=own.solid_angle_sr
    )
    dirs, w = cubemap.texel_geometry(32)
    near = dirs @ sun_dir >= math.cos(math.radians(12))
    lum = lighting.luminance(res.faces.reshape(-1, 3))
    integral = float(((lum - sky) * w)[near].sum())
    assert integral == pytest.approx((sun - sky) * omega, rel=0.05)
    light = lighting.dominant_light(res.faces)
    assert omega / 1.5 <= light.solid_angle_sr <= 1.5 * omega
    assert math.degrees(math.acos(np.clip(light.direction @ sun_dir, -1, 1))) < 1.0


def test_mean_mode_preserves_energy_and_fills_holes_smoothly_across_seams():
    rng = np.random.default_rng(5)
    d = rng.normal(size=(200_000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    rad = (1.0 + d[:, :1] + 0.5 * d[:, 2:]).repeat(3, axis=1).astype(np.float32)
    solid = np.full(len(d), 4 * np.pi / len(d), np.float32)
    res = compose.compose_cubemap(d, rad, face_size=32, solid_angle_sr=solid)
    w = cubemap.texel_solid_angles(32)
    assert float((res.faces[..., 0] * w).sum()) == pytest.approx(4 * np.pi, rel=0.005)
    # A hole: keep one hemisphere (z > 0) only. The fill is smooth (between the known values,
    # no plateaus of one copied texel) and continuous across the seams it crosses.
    keep = d[:, 2] > 0.1
    res = compose.compose_cubemap(d[keep], rad[keep], face_size=32, radius_texels=0, solid_angle_sr=solid[keep])
    filled = res.faces[~res.idw_mask][:, 0]
    known = res.faces[res.idw_mask][:, 0]
    assert filled.min() >= known.min() - 1e-4 and filled.max() <= known.max() + 1e-4
    back = res.faces[5, :, :, 0]  # -Z face: all hole
    assert not res.idw_mask[5].any()
    assert np.abs(np.diff(back, axis=0)).max() < 0.2 and np.abs(np.diff(back, axis=1)).max() < 0.2
    assert len(np.unique(np.round(back, 5))) > 100
