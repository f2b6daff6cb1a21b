"""Camera sources: files, folders, globs, video, a 'stream' that disconnects, synthetic; errors."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from gleam_node.capture.camera import CameraDisconnected, CameraError, LiveSource, open_camera


def _srgb_to_linear(v):
    v = np.asarray(v, dtype=np.float64) / 255.0
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


def _one_line(exc, *needles):
    msg = str(exc)
    assert "\n" not in msg, msg
    for n in needles:
        assert n in msg, msg


def test_8bit_png_is_linearised_rgb_with_saturation_mask(tmp_path):
    rgb = np.zeros((4, 6, 3), np.uint8)
    rgb[0, 0] = (255, 0, 0)
    rgb[1, 1] = (10, 128, 200)
    rgb[2, 2] = (255, 255, 255)
    cv2.imwrite(str(tmp_path / "a.png"), rgb[..., ::-1])
    src = open_camera(str(tmp_path / "a.png"))
    frame = src.read()
    assert src.read() is None
    assert frame.image.dtype == np.float32 and frame.image.shape == (4, 6, 3) and not frame.is_hdr
    np.testing.assert_allclose(frame.image[1, 1], _srgb_to_linear([10, 128, 200]), rtol=1e-5)
    assert frame.image[0, 0, 0] == pytest.approx(1.0) and frame.image[0, 0, 2] == 0.0  # RGB order
    assert frame.saturated[0, 0] and frame.saturated[2, 2] and not frame.saturated[1, 1]
    assert frame.gray.dtype == np.uint8


def test_16bit_png(tmp_path):
    img = np.full((3, 3, 3), 32768, np.uint16)
    cv2.imwrite(str(tmp_path / "a.png"), img)
    frame = open_camera(str(tmp_path / "a.png")).read()
    assert not frame.is_hdr
    assert frame.image[0, 0, 0] == pytest.approx(_srgb_to_linear(32768 / 65535 * 255), rel=1e-4)


def test_hdr_stays_linear(tmp_path):
    img = np.zeros((8, 8, 3), np.float32)
    img[..., 0] = 37.5  # far above 8-bit white
    img[..., 2] = 0.25
    cv2.imwrite(str(tmp_path / "a.hdr"), img)
    frame = open_camera(str(tmp_path / "a.hdr")).read()
    assert frame.is_hdr and frame.saturated is None
    np.testing.assert_allclose(frame.image[0, 0], [0.25, 0.0, 37.5], rtol=0.01)  # BGR on disk -> RGB


def test_exr_stays_linear_hdr(tmp_path):
    from gleam_node.capture.exr import write_exr

    rgb = np.zeros((6, 8, 3), np.float32)
    rgb[0, 0] = [0.25, 0.0, 37.5]
    write_exr(tmp_path / "a.exr", rgb)
    frame = open_camera(str(tmp_path / "a.exr")).read()
    assert frame.is_hdr and frame.saturated is None
    np.testing.assert_allclose(frame.image[0, 0], [0.25, 0.0, 37.5])


def test_corrupt_exr_is_refused_clearly(tmp_path):
    path = tmp_path / "a.exr"
    path.write_bytes(b"\x76\x2f\x31\x01" + b"\x00" * 64)
    with pytest.raises(CameraError) as info:
        open_camera(str(path))
    _one_line(info.value, "a.exr")


def test_folder_and_glob(tmp_path):
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"shot{i}.jpg"), np.full((10, 12, 3), 40 * i, np.uint8))
    (tmp_path / "notes.txt").write_text("not an image")
    for spec in (str(tmp_path), str(tmp_path / "shot*.jpg")):
        src = open_camera(spec)
        frames = [src.read() for _ in range(3)]
        assert src.read() is None
        assert [f.index for f in frames] == [0, 1, 2]
        assert frames[2].image.mean() > frames[1].image.mean() > frames[0].image.mean()


def test_resize_on_open(tmp_path):
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((40, 60, 3), np.uint8))
    assert open_camera(str(tmp_path / "a.png"), size=(30, 20)).read().image.shape == (20, 30, 3)


def _write_video(path, n=5, size=(64, 48)):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, size)
    assert writer.isOpened()
    for i in range(n):
        writer.write(np.full((size[1], size[0], 3), 20 * i, np.uint8))
    writer.release()


def test_video_file(tmp_path):
    _write_video(tmp_path / "clip.avi")
    src = open_camera(str(tmp_path / "clip.avi"))
    assert not src.is_live
    frames = []
    while (f := src.read()) is not None:
        frames.append(f)
    src.close()
    assert len(frames) == 5 and frames[0].image.shape == (48, 64, 3)


def test_live_source_reports_disconnect_and_reconnects(tmp_path):
    # A video file opened as a live stream runs dry after 5 frames, like a camera unplugged; the
    # grabber then reopens it (the "camera" comes back).
    _write_video(tmp_path / "clip.avi")
    src = LiveSource(str(tmp_path / "clip.avi"), frame_timeout_s=0.3)
    try:
        deadline = time.monotonic() + 5.0
        while src._grabbed < 5 and time.monotonic() < deadline:
            time.sleep(0.005)  # polling the grabber's counter; there is no event for it
        newest = src.read()
        # newest frame wins: the four frames grabbed before it were dropped, not queued
        assert newest.image.shape == (48, 64, 3) and newest.index == 4 and src.dropped_frames == 4
        saw_disconnect = False
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and not (saw_disconnect and src.reconnects >= 1):
            try:
                src.read()
            except CameraDisconnected as exc:
                _one_line(exc, "clip.avi")
                saw_disconnect = True
        assert saw_disconnect and src.reconnects >= 1
        # Frames flow again after the reconnect. The loop above may already have taken the newest
        # one, and the short clip then runs dry again, so wait for the next reopen's frames.
        frame = None
        deadline = time.monotonic() + 10.0
        while frame is None and time.monotonic() < deadline:
            try:
                frame = src.read()
            except CameraDisconnected:
                pass
        assert frame is not None and frame.image.shape == (48, 64, 3)
    finally:
        src.close()


@pytest.mark.parametrize(
    "spec, needle",
    [
        ("/nonexistent/clip.mp4", "clip.mp4"),
        ("/nonexistent/*.jpg", "no files match"),
        ("synthetic:azimuth=abc", "azimuth_deg"),
        ("synthetic:colour=red", "unknown synthetic option"),
        ("synthetic:width=5", "out of range"),
        ("synthetic:env=/nonexistent/sky.hdr", "sky.hdr"),
        ("", "empty"),
        ("http://127.0.0.1:9/feed.mjpg", "127.0.0.1:9/feed.mjpg"),  # nothing listens on the discard port
    ],
)
def test_bad_sources_raise_one_line(spec, needle):
    with pytest.raises(CameraError) as info:
        open_camera(spec)
    _one_line(info.value, needle)


def test_corrupt_image_and_empty_folder(tmp_path):
    (tmp_path / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg")
    with pytest.raises(CameraError) as info:
        open_camera(str(tmp_path / "broken.jpg"))
    _one_line(info.value, "broken.jpg", "damaged")
    # in a folder, the bad file fails at its own frame, naming it
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((4, 4, 3), np.uint8))
    src = open_camera(str(tmp_path))
    assert src.read() is not None
    with pytest.raises(CameraError, match="broken.jpg"):
        src.read()
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(CameraError, match="no images"):
        open_camera(str(empty))
    (tmp_path / "clip.mp4").write_bytes(b"\x00" * 100)
    with pytest.raises(CameraError) as info:
        open_camera(str(tmp_path / "clip.mp4"))
    _one_line(info.value, "clip.mp4")


def test_synthetic_source():
    src = open_camera("synthetic:azimuth=10,elevation=30,width=320,height=240,fps=0,seed=3,ldr=1")
    frame = src.read()
    assert frame.image.shape == (240, 320, 3) and not frame.is_hdr and frame.saturated is not None
    assert set(frame.truth) >= {"rvec", "tvec", "time_s"}
    assert src.default_intrinsics().width == 320
    assert src.read().index == 1
    src.close()
    with pytest.raises(CameraError):
        src.read()
    hdr = open_camera("synthetic:ldr=0,fps=0,width=160,height=120").read()
    assert hdr.is_hdr and hdr.image.max() > 1.0  # the sun's reflection keeps its HDR value


def test_synthetic_fps_paces_reads():
    # Frame k is due k periods after opening; a late frame may be followed at once by the next
    # (the camera catches up), but reads never run ahead of the frame rate.
    opened_s = time.monotonic()
    src = open_camera("synthetic:fps=40,width=64,height=48")
    for _ in range(8):
        src.read()
    elapsed_s = time.monotonic() - opened_s
    src.close()
    assert elapsed_s >= 7 / 40
    src = open_camera("synthetic:fps=0,width=64,height=48")
    unpaced_s = time.monotonic()
    for _ in range(8):
        src.read()
    assert time.monotonic() - unpaced_s < 7 / 40  # fps=0: as fast as it renders (~1 ms a frame)
    src.close()


def test_an_8bit_frame_linearised_on_demand_reads_the_same_values_and_holds_none():
    from gleam_node.capture.frame import frame_from_rgb8, is_deferred, linear_region

    rng = np.random.default_rng(6)
    levels = rng.integers(0, 256, (60, 80, 3), dtype=np.uint8)
    now = frame_from_rgb8(levels, capture_time_s=1.0, index=0)
    later = frame_from_rgb8(levels, capture_time_s=1.0, index=0, linear=False)
    assert not is_deferred(now) and is_deferred(later)
    assert later.image.shape == now.image.shape and later.image.strides == (0, 0, 0)  # no memory
    assert np.isnan(later.image).all() and not later.image.flags.writeable  # a reader that should not: NaN
    np.testing.assert_array_equal(linear_region(later, 5, 40, 10, 70), now.image[5:40, 10:70])
    np.testing.assert_array_equal(linear_region(now, 5, 40, 10, 70), now.image[5:40, 10:70])
    np.testing.assert_array_equal(later.saturated, now.saturated)
    np.testing.assert_array_equal(later.gray, now.gray)
