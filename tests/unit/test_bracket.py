"""Brackets: exposure on frames, the merge, the exposure stage's accounting, and the synthetic options."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from gleam_node.capture.bracket import Bracketer, BracketError, bracket_setting, merge_bracket
from gleam_node.capture.exposure import ExposureStage
from gleam_node.capture.frame import frame_from_rgb8
from gleam_node.pose.target import synthetic_target
from gleam_node.pose.tracking import Pose
from gleam_node.sampling.frame import sample_frame
from gleam_node.synthetic import SyntheticCamera, SyntheticConfig

STOPS4 = (1.0, 1 / 16, 1 / 256)


def test_synthetic_exposure_options_parse_both_ways():
    a = SyntheticConfig.from_options("exposures=1,0.0625,0.00390625,ldr=1")
    b = SyntheticConfig.from_options("ldr=1,exposures=1:0.0625:0.00390625")
    assert a.exposures == b.exposures == (1.0, 0.0625, 0.00390625) and a.ldr
    assert SyntheticConfig.from_options("gain=1:0.5:2").gain == (1.0, 0.5, 2.0)
    assert SyntheticConfig.from_options("gain=0.5").gain == (0.5, 0.5, 0.5)
    with pytest.raises(ValueError, match="gain"):
        SyntheticConfig.from_options("gain=1:2")
    with pytest.raises(ValueError, match="exposures"):
        SyntheticConfig.from_options("exposures=1:-2")


def test_numpy_merge_equals_the_kernels_bit_for_bit():
    """A numpy-first node merges on numpy until it switches: the same image and mask as the kernels,
    with clipped frames (the sun), 8-bit levels, and float frames without levels or masks."""
    cam = SyntheticCamera(SyntheticConfig(fps=0, ldr=True, exposures=STOPS4))
    ldr = [cam.frame_at(0.0, index=k) for k in range(3)]
    assert ldr[0].saturated.any()
    hdr_cam = SyntheticCamera(SyntheticConfig(fps=0, exposures=STOPS4))
    floats = [hdr_cam.frame_at(0.0, index=k) for k in range(3)]
    for frames in (ldr, floats, ldr[:1], ldr[::-1]):
        fast, plain = merge_bracket(frames), merge_bracket(frames, backend="numpy")
        np.testing.assert_array_equal(plain.image, fast.image)
        assert (plain.saturated is None) == (fast.saturated is None)
        if fast.saturated is not None:
            np.testing.assert_array_equal(plain.saturated, fast.saturated)
    with pytest.raises(ValueError, match="backend"):
        merge_bracket(ldr, backend="cuda")


def test_merged_ldr_bracket_matches_the_hdr_frame_sun_included():
    hdr = SyntheticCamera(SyntheticConfig(fps=0)).frame_at(0.0)
    cam = SyntheticCamera(SyntheticConfig(fps=0, ldr=True, exposures=STOPS4))
    frames = [cam.frame_at(0.0, index=k) for k in range(3)]
    assert [f.exposure for f in frames] == list(STOPS4)
    assert frames[0].saturated.any()  # the sun clips at exposure 1
    merged = merge_bracket(frames)
    assert merged.exposure == 1.0 and merged.is_hdr and merged.gray is not None
    truth = hdr.image
    bright = truth.max(axis=2) > 20.0  # the sun disk, 8 stops above white
    assert bright.any() and (merged.saturated is None or not merged.saturated[bright].any())
    rel = np.abs(merged.image / np.maximum(truth, 1e-3) - 1.0)
    mid = truth.min(axis=2) > 0.02
    assert np.median(rel[mid]) < 0.02 and np.median(rel[bright]) < 0.05
    # One shot alone: the sun is clipped (rejected as samples) and reads 100x too dark.
    assert np.median(frames[0].image[bright]) < 0.02 * np.median(truth[bright])


def test_samples_are_divided_by_exposure():
    target = synthetic_target()
    radiances = []
    for exposure in (1.0, 0.25):
        cam = SyntheticCamera(SyntheticConfig(fps=0, exposure=exposure))
        f = cam.frame_at(0.0)
        rvec, tvec = cam.pose_at(0.0)
        s = sample_frame(f, Pose(rvec, tvec, True), target, cam.intrinsics, skip_pixels=3)
        radiances.append(s.radiance)
    np.testing.assert_allclose(radiances[0], radiances[1], rtol=1e-5)


def test_unknown_exposure_is_refused_in_a_bracket_and_said_once(caplog):
    img = np.full((8, 8, 3), 128, np.uint8)
    frames = [frame_from_rgb8(img, capture_time_s=0.0, index=k) for k in range(3)]
    with pytest.raises(BracketError, match="no known exposure"):
        merge_bracket(frames)
    stage = ExposureStage()
    it = iter(frames)
    with caplog.at_level(logging.INFO):
        for _ in range(3):
            stage.next_frame(lambda: next(it), lambda: None)
    assert sum("no known exposure" in r.message for r in caplog.records) == 1
    assert stage.to_dict()["unknown_frames"] == 3 and stage.to_dict()["unknown"]


def test_stage_drives_a_manual_exposure_over_the_bracket():
    cam = SyntheticCamera(SyntheticConfig(fps=0, ldr=True))
    stage = ExposureStage(Bracketer(3, stops=4.0, base_setting=1 / 16))
    merged = stage.next_frame(cam.read, lambda: cam)
    assert merged is not None and merged.exposure == 1.0
    d = stage.to_dict()
    assert d["brackets_merged"] == 1 and d["min"] == pytest.approx(1 / 256) and d["max"] == pytest.approx(1.0)
    # A live camera brackets rolling: from now on one new frame per merge, always a full cycle.
    assert d["bracket_rolling"] and cam._index == 3
    again = stage.next_frame(cam.read, lambda: cam)
    assert cam._index == 4 and again is not None and stage.to_dict()["brackets_merged"] == 2
    np.testing.assert_allclose(again.image, merged.image, rtol=0.05, atol=1e-3)
    assert bracket_setting(-5.0, 2.0) == -3.0  # DirectShow's log2-seconds settings add stops


def test_partial_bracket_at_the_end_of_a_source_is_dropped():
    cam = SyntheticCamera(SyntheticConfig(fps=0, ldr=True, exposures=STOPS4))
    frames = iter([cam.frame_at(0.0, index=0), None])
    stage = ExposureStage(Bracketer(3))
    assert stage.next_frame(lambda: next(frames), lambda: None) is None
    assert stage.to_dict()["dropped_partial_brackets"] == 1


def test_demo_cameras_are_8bit_bracketed_with_their_own_exposure_and_gain():
    from gleam_demo.cameras import node_camera
    from gleam_node.cli import _run_parser, build_config

    cams = [node_camera(k, "") for k in range(3)]
    assert all("ldr=1" in c.options for c in cams)
    assert len({c.gain for c in cams}) == 3 and len({c.argv for c in cams}) == 3
    for c in cams:  # every node's flags are valid gleam-node run flags
        cfg = build_config(_run_parser().parse_args(["--camera", "synthetic:" + ",".join(c.options), *c.argv]))
        assert cfg.bracket_auto and cfg.bracket_stops == 4.0 and cfg.exposure > 0
    fixed = node_camera(0, "", bracket=3)  # the fixed bracket of before
    cfg = build_config(_run_parser().parse_args(["--camera", "synthetic:" + ",".join(fixed.options), *fixed.argv]))
    assert cfg.bracket == 3 and not cfg.bracket_auto and cfg.bracket_stops == 4.0
    hdr = node_camera(1, "ldr=0")
    assert "--bracket" not in hdr.argv  # HDR cameras need no bracket
    same = node_camera(2, "", vary_exposure=False, vary_gain=False)
    assert same.gain == (1.0, 1.0, 1.0) and same.argv == node_camera(0, "", vary_gain=False).argv
    assert node_camera(1, "gain=2:2:2").gain == (2.0, 2.0, 2.0)


def test_photo_brackets_restart_with_the_source(tmp_path):
    from PIL import Image

    from gleam_node.capture.camera import open_camera
    from gleam_node.capture.exif import exif_bytes
    from gleam_node.runtime import FrameFeed
    from gleam_node.synthetic import linear_to_srgb8

    linear = SyntheticCamera(SyntheticConfig(fps=0, width=64, height=48)).frame_at(0.0).image
    for k, t in enumerate((1.0, 0.25, 0.0625, 1.0)):  # 4 photos, brackets of 3: the 4th is left over
        Image.fromarray(linear_to_srgb8(linear * t)).save(tmp_path / f"s{k}.png", exif=exif_bytes(exposure_time_s=t))
    feed = FrameFeed(
        lambda: open_camera(str(tmp_path / "s*.png")),
        retry_s=0.1,
        still_image=False,
        exposure=ExposureStage(Bracketer(3)),
    )
    feed.open()
    first, second = feed.next_frame(), feed.next_frame()
    d = feed.to_dict()
    assert first is not None and second is not None and d["wraps"] == 1
    assert d["exposure"]["dropped_partial_brackets"] == 1 and not d["exposure"]["bracket_rolling"]
    np.testing.assert_allclose(first.image, second.image)  # both brackets are files 0-2
    feed.close()


def test_sources_fill_the_exposure(tmp_path, caplog):
    import time

    import cv2
    from PIL import Image

    from gleam_node.capture.camera import LiveSource, driver_exposure_to_relative, open_camera
    from gleam_node.capture.exif import exif_bytes

    Image.fromarray(np.full((8, 8, 3), 100, np.uint8)).save(
        tmp_path / "p.jpg", exif=exif_bytes(exposure_time_s=1 / 40, iso=200)
    )
    Image.fromarray(np.full((8, 8, 3), 100, np.uint8)).save(tmp_path / "q.png")
    assert open_camera(str(tmp_path / "p.jpg")).read().exposure == pytest.approx(2 / 40 * 1024)
    assert open_camera(str(tmp_path / "q.png")).read().exposure is None  # no EXIF: unknown
    # Seconds at f/2 on the photos' scale (x 1024 / 4), whichever units the driver speaks.
    assert driver_exposure_to_relative(-6) == pytest.approx(256 / 64)  # DirectShow: log2 seconds
    assert driver_exposure_to_relative(156.25) == pytest.approx(256 / 64)  # V4L2: 100 us units
    # A stream whose backend refuses manual exposure says so, and its frames stay unknown.
    writer = cv2.VideoWriter(str(tmp_path / "v.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (32, 24))
    for _ in range(3):
        writer.write(np.full((24, 32, 3), 90, np.uint8))
    writer.release()
    with caplog.at_level(logging.WARNING):
        src = LiveSource(str(tmp_path / "v.avi"), exposure=100.0)
        try:
            deadline = time.monotonic() + 5.0
            while src._grabbed < 1 and time.monotonic() < deadline:
                time.sleep(0.005)
            assert src.read().exposure is None
        finally:
            src.close()
    assert any("refused manual exposure" in r.message for r in caplog.records)


def test_merge_kernels_equal_the_numpy_reference():
    from gleam_node.capture.bracket import _merge_numpy

    rng = np.random.default_rng(5)
    scene = np.exp(rng.uniform(np.log(1e-4), np.log(50.0), size=(30, 40, 3))).astype(np.float32)
    scene[0], scene[1] = 1e-4, 500.0  # a row black in every shot, a row clipped in every shot
    from gleam_node.synthetic import linear_to_srgb8

    frames = [
        frame_from_rgb8(linear_to_srgb8(scene * t), capture_time_s=float(k), index=k, exposure=t)
        for k, t in enumerate((1.0, 1 / 8, 1 / 64))
    ]
    merged = merge_bracket(frames)
    reference, clipped = _merge_numpy(frames)
    assert clipped.any() and (np.asarray([f.levels for f in frames]).max(axis=(0, 3)) < 8).any()  # both fallbacks
    np.testing.assert_allclose(merged.image, reference, rtol=1e-5, atol=1e-7)
    np.testing.assert_array_equal(merged.saturated, clipped)
    assert merged.capture_time_s == 2.0  # the newest frame's time


@pytest.mark.parametrize(
    "argv, says",
    [
        (["--camera", "synthetic:exposures=1,0.25,0.0625", "--exposure", "0.5"], "--exposure would override"),
        (
            ["--camera", "synthetic:exposures=1:0.25:0.0625", "--bracket", "3", "--bracket-stops", "2"],
            "--bracket-stops would override",
        ),
        (["--camera", "0", "--bracket", "3"], "--bracket 3 on a webcam or stream needs --bracket-stops"),
        (["--camera", "rtsp://cam.local/live", "--bracket", "2", "--exposure", "100"], "needs --bracket-stops"),
    ],
)
def test_exposure_flags_that_undo_each_other_are_refused_up_front(tmp_path, capsys, argv, says):
    from gleam_node import cli

    assert cli.main(["run", *argv, "--out", str(tmp_path / "out"), "--once"]) == 2
    err = capsys.readouterr().err.strip()
    assert says in err and len(err.splitlines()) == 1


def test_demo_refuses_an_exposure_cycle_it_would_override(tmp_path, capsys):
    from gleam_demo import demo
    from gleam_demo.cameras import node_camera

    assert demo.main(["--camera-options", "exposures=1,0.25", "--out", str(tmp_path / "d"), "--seconds", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert "exposures=" in err and "--bracket 1" in err and len(err.splitlines()) == 1
    assert "--bracket" not in node_camera(0, "exposures=1,0.25", bracket=1).argv  # the user's cycle, unbracketed
    # A user's exposure= keeps the demo's bracket, around that exposure.
    argv = node_camera(1, "exposure=0.125").argv
    assert argv[argv.index("--bracket") + 1] == "auto" and argv[argv.index("--exposure") + 1] == "0.125"


def test_open_camera_refuses_an_exposure_over_a_synthetic_cycle():
    from gleam_node.capture.camera import open_camera
    from gleam_node.capture.frame import CameraError

    with pytest.raises(CameraError, match="exposures= cycle"):
        open_camera("synthetic:exposures=1,0.25,width=64,height=48", exposure=0.5)


@pytest.mark.realdata
@pytest.mark.parametrize("subsampling", [2, 0], ids=["4:2:0", "4:4:4"])
def test_merge_is_no_worse_than_opencv_debevec_on_jpeg_brackets_of_a_sun(shared_data, subsampling):
    """The same JPEG bracket (Royal Esplanade's sun on a mirror ball, 4 shots 4 stops apart, quality 92)
    merged by gleam and by cv2.createMergeDebevec with the same (sRGB) response: gleam's map has no
    larger SH9 irradiance error (bench/bench_photos.py prints the numbers)."""
    import io

    import cv2
    from PIL import Image

    from gleam_node.capture.colour import linear_to_srgb, srgb_to_linear
    from gleam_node.capture.frame import Frame
    from gleam_node.mapping.compose import compose_cubemap
    from gleam_node.mapping.envmaps import load_environment
    from gleam_node.outputs import metrics
    from gleam_node.photo.mirror_ball import render_mirror_ball

    shot = render_mirror_ball(
        load_environment(shared_data / "equirect" / "royal_esplanade_1k.hdr", 64),
        size_px=320,
        ball_radius_px=130.0,
        reflectance=0.9,
    )
    linear = shot.frame.image
    base = 0.5 / float(np.median(linear[linear > 0]))
    exposures = [base * 2.0 ** (-4 * k) for k in range(4)]
    shots = []
    for e in exposures:
        buf = io.BytesIO()
        Image.fromarray(np.round(linear_to_srgb(np.clip(linear * e, 0, 1)) * 255).astype(np.uint8)).save(
            buf, format="JPEG", quality=92, subsampling=subsampling
        )
        with Image.open(io.BytesIO(buf.getvalue())) as img:
            shots.append(np.array(img.convert("RGB")))
    ours = merge_bracket(
        [frame_from_rgb8(s, capture_time_s=0.0, index=k, exposure=e) for k, (s, e) in enumerate(zip(shots, exposures))]
    ).image
    response = srgb_to_linear(np.arange(256) / 255.0).astype(np.float32)
    response[0] = response[1] / 2  # OpenCV takes its log
    theirs = cv2.createMergeDebevec().process(
        [cv2.cvtColor(s, cv2.COLOR_RGB2BGR) for s in shots],
        np.asarray(exposures, np.float32),
        np.repeat(response[:, None, None], 3, 2),
    )
    truth = shot.truth_faces(32)

    def sh9_error(rgb):
        frame = Frame(np.ascontiguousarray(rgb, dtype=np.float32), 0.0, 0, True, exposure=1.0)
        s = sample_frame(frame, shot.pose, shot.target, shot.intrinsics, backend="numpy")
        res = compose_cubemap(
            s.directions,
            s.radiance,
            face_size=32,
            radius_texels=1,
            backend="numpy",
            mode="mean",
            solid_angle_sr=s.solid_angle_sr,
        )
        return metrics.sh9_irradiance_relative_error(res.faces, truth)

    assert sh9_error(ours) <= sh9_error(cv2.cvtColor(theirs, cv2.COLOR_BGR2RGB))
