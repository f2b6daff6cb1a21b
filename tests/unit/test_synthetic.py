"""The synthetic scene: ground truth, the lamp, sensor effects, and real probes rendered and sampled back."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from gleam_node.mapping import cubemap
from gleam_node.capture.frame import frame_from_rgb8
from gleam_node.mapping.envmaps import load_environment
from gleam_node.capture.intrinsics import Intrinsics
from gleam_node.sampling.frame import sample_frame
from gleam_node.synthetic import ProceduralEnvironment, SyntheticCamera, SyntheticConfig, SyntheticScene
from gleam_node.pose.target import SphereObject, Target, synthetic_target
from gleam_node.pose.tracking import Pose, estimate_pose


def test_ground_truth_cubemap_and_dominant_sun():
    scene = SyntheticScene()
    faces = scene.ground_truth_cubemap(32)
    assert faces.shape == (6, 32, 32, 3) and faces.dtype == np.float32
    dirs = cubemap.face_texel_directions(32).reshape(-1, 3)
    lum = (faces.reshape(-1, 3) * [0.2126, 0.7152, 0.0722]).sum(1) * cubemap.texel_solid_angles(32).ravel()
    brightest = dirs[np.argmax(lum)]
    sun = scene.environment.sun_direction
    assert math.degrees(math.acos(np.clip(brightest @ sun, -1, 1))) < 4.0
    # the sun alone carries a large part of the light (a clear dominant direction)
    near_sun = np.degrees(np.arccos(np.clip(dirs @ sun, -1, 1))) < 6.0
    assert lum[near_sun].sum() > 0.25 * lum.sum()
    # without supersampling the cubemap is exactly the function at texel centres
    np.testing.assert_allclose(
        scene.ground_truth_cubemap(8, supersample=1).reshape(-1, 3),
        scene.ground_truth_radiance(cubemap.face_texel_directions(8).reshape(-1, 3)),
        rtol=1e-6,
    )


def test_lamp_switches_off():
    env = ProceduralEnvironment(lamp_off_s=5.0)
    d = env.lamp_direction[None]
    on, off = env.radiance(d, 4.9), env.radiance(d, 5.1)
    assert on[0, 0] > off[0, 0] + 1.0
    # elsewhere nothing changes
    other = -env.lamp_direction[None]
    np.testing.assert_array_equal(env.radiance(other, 4.9), env.radiance(other, 5.1))
    cam = SyntheticCamera(SyntheticConfig(lamp_off_s=5.0, ldr=False, azimuth_deg=35.0))
    assert np.abs(cam.frame_at(4.9).image - cam.frame_at(5.1).image).max() > 0.5


def test_a_camera_without_its_marker_and_the_rooms_true_gains():
    """``marker=0``: blank paper, so the pose fails (a node that samples nothing); ``room_gains``:
    the true gains a map on the room's reference is scored against (their geometric mean)."""
    cam = SyntheticCamera(
        SyntheticConfig.from_options("ldr=0,marker=0,room_gains=node-0@1:1:1/node-1@0.5:2:1/node-2@2")
    )
    assert not estimate_pose(cam.frame_at(0.0), synthetic_target(), cam.intrinsics).ok
    seen = SyntheticCamera(SyntheticConfig(ldr=False))
    assert estimate_pose(seen.frame_at(0.0), synthetic_target(), seen.intrinsics).ok
    np.testing.assert_allclose(cam.room_reference_gain(["node-0", "node-1"]), [0.5**0.5, 2**0.5, 1.0], rtol=1e-6)
    np.testing.assert_allclose(cam.room_reference_gain(["node-2"]), [2.0, 2.0, 2.0])
    assert cam.room_reference_gain(["node-0", "node-9"]) is None
    with pytest.raises(ValueError, match="room_gains"):
        SyntheticConfig.from_options("room_gains=node-0@1:2")


def test_exposure_and_noise():
    target = synthetic_target()
    base = SyntheticCamera(SyntheticConfig(ldr=False))
    dim = SyntheticCamera(SyntheticConfig(ldr=False, exposure=0.25))
    noisy = SyntheticCamera(SyntheticConfig(ldr=False, noise=0.01, seed=4))
    f0, f1, f2 = base.frame_at(0.0), dim.frame_at(0.0), noisy.frame_at(0.0)
    pose = Pose(f0.truth["rvec"], f0.truth["tvec"], True)
    s0, s1 = sample_frame(f0, pose, target, base.intrinsics), sample_frame(f1, pose, target, dim.intrinsics)
    np.testing.assert_allclose(f1.image, 0.25 * f0.image, rtol=1e-5)  # the sensor sees less light
    np.testing.assert_allclose(s1.radiance, s0.radiance, rtol=1e-5)  # samples divide the exposure out
    assert f1.truth["exposure"] == f1.exposure == 0.25
    diff = f2.image - f0.image
    assert 0.008 < diff[f0.image > 0.05].std() < 0.012


def test_render_is_deterministic_and_ldr_quantised():
    cam = SyntheticCamera(SyntheticConfig(jitter_deg=1.5, seed=9, ldr=True))
    a, b = cam.frame_at(1.25), cam.frame_at(1.25)
    np.testing.assert_array_equal(a.image, b.image)
    levels = np.unique(a.image)
    assert levels.size <= 256  # 8-bit sRGB, linearised
    assert a.saturated.any()  # the sun's highlight clips in 8 bit


def _probe_target(radius_m):
    return Target(
        "probe", None, None, (np.zeros(3), np.zeros(3)), SphereObject(radius_m, np.zeros(3)), np.ones(3, np.float32)
    )


@pytest.mark.realdata
def test_render_stpeters_cross_and_sample_it_back(shared_data):
    """A mirror ball inside the real St. Peter's probe (HDR), sampled back with the true and the estimated pose."""
    pytest.importorskip("gleam_node.mapping.envmaps")
    path = shared_data / "probes" / "stpeters_cross.hdr"
    target = synthetic_target()
    # Centre rays only (pixel_area=False): each pixel is then exactly the probe along its direction.
    cam = SyntheticCamera(
        SyntheticConfig(env=str(path), ldr=False, width=1280, height=720, azimuth_deg=60, pixel_area=False)
    )
    frame = cam.frame_at(0.0)
    truth = Pose(frame.truth["rvec"], frame.truth["tvec"], True)
    s = sample_frame(frame, truth, target, cam.intrinsics)
    assert s.count > 10000
    gt = cam.scene.ground_truth_radiance(s.directions)
    rel = np.abs(s.radiance - gt).max(1) / np.maximum(gt.max(1), 1e-3)
    assert np.mean(rel < 1e-3) > 0.99
    assert s.radiance.max() > 100.0  # the windows keep their HDR values end to end
    # the probe's +y (up in Debevec's frame) is the scene's up (+z)
    probe_frame = load_environment(path, face_size=64, frame="file")
    np.testing.assert_allclose(
        cubemap.sample_cubemap(probe_frame, np.array([[0.0, 1.0, 0.0]])),
        cam.scene.ground_truth_radiance(np.array([[0.0, 0.0, 1.0]])),
        rtol=0.05,
    )
    # with the pose estimated from the marker, compare in log space within a 3-degree cone
    est = estimate_pose(frame, target, cam.intrinsics)
    assert est.ok
    e = sample_frame(frame, est, target, cam.intrinsics, max_samples=4000)
    lo, hi = cam.scene.ground_truth_range(e.directions, 2.0)
    ok = np.all((e.radiance >= lo * 0.97 - 1e-3) & (e.radiance <= hi * 1.03 + 1e-3), axis=1)
    assert ok.mean() > 0.95


@pytest.mark.realdata
def test_ldr_angular_probe_as_a_mirror_ball_photo(shared_data):
    """stpeters_probe.jpg re-projected into a (near-orthographic) photo of a mirror ball, then sampled.

    A mirror ball seen orthographically maps normalised radius r_b to the angular map's
    r_a = (2/pi) asin(r_b) (shared/data/README). The sampler, given a camera 1000 radii away, must
    find in each ball pixel the same 8-bit value as the angular map holds along the sample's direction.
    """
    probe = cv2.imread(str(shared_data / "probes" / "stpeters_probe.jpg"), cv2.IMREAD_COLOR)[..., ::-1]
    n = probe.shape[0]
    size, ball_px = 801, 380.0
    c = (size - 1) / 2
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float64)
    xb, yb = (xx - c) / ball_px, (c - yy) / ball_px
    rb = np.sqrt(xb * xb + yb * yb)
    inside = rb < 1.0
    ra = (2 / np.pi) * np.arcsin(np.clip(rb, 0, 1))
    scale = np.where(rb > 0, ra / np.maximum(rb, 1e-12), 2 / np.pi)
    map_x = (xb * scale * (n / 2) + n / 2 - 0.5).astype(np.float32)
    map_y = (n / 2 - yb * scale * (n / 2) - 0.5).astype(np.float32)
    photo = cv2.remap(np.ascontiguousarray(probe), map_x, map_y, cv2.INTER_LINEAR)
    photo[~inside] = 0
    # Camera on the probe's +z axis (the angular map's centre), 1000 ball radii away, looking at -z.
    radius, dist = 0.05, 50.0
    f = ball_px * dist / radius
    intr = Intrinsics(np.array([[f, 0, c], [0, f, c], [0, 0, 1.0]]), np.zeros(5), size, size)
    target = _probe_target(radius)
    pose = Pose(np.array([math.pi, 0.0, 0.0]), np.array([0.0, 0.0, dist]), True, "static")
    frame = frame_from_rgb8(np.ascontiguousarray(photo), capture_time_s=0.0, index=0)
    s = sample_frame(frame, pose, target, intr, grazing_limit_deg=75.0)
    assert s.count > 0.8 * math.pi * ball_px**2 * (math.sin(math.radians(75)) ** 2)
    d = s.directions.astype(np.float64)
    theta = np.arccos(np.clip(d[:, 2], -1, 1))
    phi = np.arctan2(d[:, 1], d[:, 0])
    r = theta / np.pi
    u, v = r * np.cos(phi), r * np.sin(phi)
    px = (u * (n / 2) + n / 2 - 0.5).astype(np.float32)
    py = (n / 2 - v * (n / 2) - 0.5).astype(np.float32)
    pad = (-px.size) % 1024  # remap maps must stay under 32767 rows
    grid_x = np.concatenate([px, np.zeros(pad, np.float32)]).reshape(-1, 1024)
    grid_y = np.concatenate([py, np.zeros(pad, np.float32)]).reshape(-1, 1024)
    expect8 = cv2.remap(np.ascontiguousarray(probe), grid_x, grid_y, cv2.INTER_LINEAR).reshape(-1, 3)[: px.size]
    x = expect8 / 255.0
    expect_lin = np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)
    err = np.abs(s.radiance - expect_lin).max(1)
    # The photo was made by resampling the same map: differences are interpolation and JPEG detail.
    assert np.mean(err < 0.03) > 0.95
    # ...and the check has teeth: mirrored directions (a y flip) would not match
    flipped = cv2.remap(np.ascontiguousarray(probe), grid_x, (n - 1 - grid_y).astype(np.float32), cv2.INTER_LINEAR)
    xf = flipped.reshape(-1, 3)[: px.size] / 255.0
    flip_lin = np.where(xf <= 0.04045, xf / 12.92, ((xf + 0.055) / 1.055) ** 2.4)
    assert np.mean(np.abs(s.radiance - flip_lin).max(1) < 0.03) < 0.7


@pytest.mark.realdata
def test_the_truth_keeps_a_half_degree_sun(shared_data, tmp_path):
    """A real HDRI with a physically sized sun (0.5 degrees, half of the energy) as a demo scene: the
    ground-truth map keeps its integral within 1 % at every face size the demo scores, and the
    reference light is the sun's direction (the centre-sampled truth that came before lost most of it)."""
    from gleam_node.mapping.envmaps import read_image_rgb
    from gleam_node.mapping import lighting
    from gleam_node.outputs import metrics
    from gleam_node.synthetic.sun import add_sun

    sky = read_image_rgb(shared_data / "equirect" / "venice_sunset_1k.hdr")
    el, az = math.radians(40.0), math.radians(30.0)
    sun_y_up = np.array([math.cos(el) * math.cos(az), math.sin(el), math.cos(el) * math.sin(az)])
    image, _ = add_sun(sky, sun_y_up, diameter_deg=0.5, energy_share=0.5)
    path = tmp_path / "venice_with_sun.hdr"
    assert cv2.imwrite(str(path), image[:, :, ::-1])
    image = read_image_rgb(path)  # as stored (RGBE rounding)
    row_sr = cubemap.equirect_pixel_solid_angles(image.shape[0])
    integral = (image * row_sr[:, None, None]).sum(axis=(0, 1))
    scene = SyntheticCamera(SyntheticConfig(env=str(path))).scene
    for size in (16, 32, 64):
        truth = scene.ground_truth_cubemap(size)
        kept = (truth * cubemap.texel_solid_angles(size)[..., None]).sum(axis=(0, 1, 2))
        np.testing.assert_allclose(kept, integral, rtol=0.01, err_msg=f"face size {size}")
    old = scene.ground_truth_cubemap(32, supersample=2)  # the mean of texel-centre points
    old_kept = (old * cubemap.texel_solid_angles(32)[..., None]).sum(axis=(0, 1, 2))
    assert abs(old_kept[0] / integral[0] - 1) > 0.05
    sun_target = cubemap.TARGET_TO_Y_UP.T @ sun_y_up
    ref = metrics.truth_reference(scene.environment_faces())
    assert metrics.angle_between_deg(ref.light_direction, sun_target) < 0.5
    assert ref.bright_share > 0.5
    np.testing.assert_allclose(
        ref.sh9, lighting.sh9_coefficients(scene.ground_truth_cubemap(32)), rtol=0.02, atol=0.01 * abs(ref.sh9[0]).max()
    )
