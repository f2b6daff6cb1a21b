"""EXIF reading: what a photo says about its exposure and focal length, and silence where it says nothing."""

from __future__ import annotations

import math
import warnings

import cv2
import numpy as np
import pytest
from PIL import Image

from gleam_node.capture import exif
from gleam_node.capture.exif import FULL_FRAME_DIAGONAL_MM, ExifError, ExifInfo, exif_bytes, read_exif


def test_round_trip_of_exposure_and_focal_tags(tmp_path):
    path = tmp_path / "shot.jpg"
    Image.fromarray(np.zeros((100, 150, 3), np.uint8)).save(
        path, exif=exif_bytes(exposure_time_s=1 / 40, iso=200, f_number=2.8, focal_length_35mm_mm=26, make="Acme")
    )
    info = read_exif(path)
    assert info.exposure_time_s == pytest.approx(1 / 40)
    assert info.iso == 200 and info.f_number == pytest.approx(2.8) and info.make == "Acme"
    assert info.relative_exposure == pytest.approx((1 / 40) * 2.0 / 2.8**2 * 1024)  # 1 = EV100 10
    f_px, how = info.focal_length_px(150, 100)
    assert f_px == pytest.approx(26 * math.hypot(150, 100) / FULL_FRAME_DIAGONAL_MM)
    assert "35" in how


def test_files_without_exif_say_nothing(tmp_path):
    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(tmp_path / "plain.png")
    cv2.imwrite(str(tmp_path / "probe.hdr"), np.ones((4, 4, 3), np.float32))
    for name in ("plain.png", "probe.hdr"):
        info = read_exif(tmp_path / name)
        assert info.exposure_time_s is None and info.relative_exposure is None
        assert info.focal_length_px(8, 8) is None


def test_missing_file_is_an_error(tmp_path):
    with pytest.raises(ExifError, match="no such file"):
        read_exif(tmp_path / "nope.jpg")


def test_short_bracket_shot_of_a_sun_survives_the_wire_format(tmp_path):
    # 1/4000 s at f/16, ISO 100 (EV100 ~20): a clipped sun's radiance pixel / (exposure x
    # reflectance) must stay inside rgb9e5 (max 65408) so peers get it, not a clipped value.
    from gleam_node.capture.camera import open_camera
    from protocol.samples import RGB9E5_MAX, decode_samples, encode_samples

    img = np.full((32, 32, 3), 40, np.uint8)
    img[12:20, 12:20] = 255
    Image.fromarray(img).save(
        tmp_path / "short.jpg", quality=95, exif=exif_bytes(exposure_time_s=1 / 4000, f_number=16, iso=100)
    )
    frame = open_camera(str(tmp_path / "short.jpg")).read()
    assert frame.exposure == pytest.approx(1024 / 4000 / 256)
    radiance = (frame.image.reshape(-1, 3) / (frame.exposure * 0.5)).astype(np.float32)  # a 50 % mirror
    assert radiance.max() < RGB9E5_MAX
    d = np.tile(np.array([[0.0, 0.0, 1.0]], np.float32), (len(radiance), 1))
    _, back = decode_samples(encode_samples(d, radiance), len(radiance))
    np.testing.assert_allclose(back, radiance, rtol=1 / 256, atol=1e-3)


def test_malformed_tags_count_as_missing(tmp_path):
    # Tuples and bytes where numbers belong (seen from odd firmware) must not raise.
    exif = Image.Exif()
    exif[0x0112] = (1, 3)  # Orientation: two SHORTs
    ifd = exif.get_ifd(0x8769)
    ifd.update({0xA20E: 3000.0, 0xA210: (2, 3), 0xA002: b"4000", 0xA003: (3000, 1), 0x8827: b"\x00d"})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Pillow warns writing what it then reads back as tuples
        block = exif.tobytes()
    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(tmp_path / "odd.jpg", exif=block)
    info = read_exif(tmp_path / "odd.jpg")
    assert info.exif_image_size is None and info.iso is None
    assert info.focal_plane_px_per_mm == pytest.approx((3000 / 25.4, 3000 / 25.4))  # unit unreadable: inch


def test_float_and_pnm_images_are_known_to_have_no_exif_without_pillow(tmp_path):
    image = np.full((4, 6, 3), 0.5, np.float32)
    for name in ("a.pfm", "a.hdr", "a.ppm"):
        path = tmp_path / name
        assert cv2.imwrite(str(path), image if name != "a.ppm" else (image * 255).astype(np.uint8))
        assert exif._no_exif_format(path.read_bytes()[:16]), name
        assert read_exif(path) == ExifInfo()
    assert not exif._no_exif_format(b"\xff\xd8\xff\xe1")  # a JPEG: Pillow reads it
    assert not exif._no_exif_format(b"\x89PNG\r\n\x1a\n")


def test_an_unchanged_file_is_read_once_and_a_rewritten_one_again(tmp_path, monkeypatch):
    path = tmp_path / "shot.jpg"
    image = Image.fromarray(np.zeros((8, 8, 3), np.uint8))
    image.save(path, exif=exif_bytes(exposure_time_s=1 / 40, iso=100, f_number=2.0))
    reads = []
    real = exif._read_exif
    monkeypatch.setattr(exif, "_read_exif", lambda p: reads.append(p) or real(p))
    exif._read_exif_cached.cache_clear()
    assert read_exif(path).exposure_time_s == read_exif(path).exposure_time_s == pytest.approx(1 / 40)
    assert len(reads) == 1
    image.save(path, exif=exif_bytes(exposure_time_s=1 / 1000, iso=100, f_number=2.0))
    assert read_exif(path).exposure_time_s == pytest.approx(1 / 1000)
    assert len(reads) == 2


def test_a_crop_takes_its_35mm_equivalent_from_the_frame_it_was_cut_from():
    # A 1200x1200 crop of a 6000x4000 frame (another shape): cropping keeps the pixel pitch.
    crop = ExifInfo(focal_length_35mm_mm=60.0, exif_image_size=(6000, 4000))
    f_px, how = crop.focal_length_px(1200, 1200)
    assert f_px == pytest.approx(60.0 * math.hypot(6000, 4000) / FULL_FRAME_DIAGONAL_MM)
    assert "cropped from" in how
    # The same frame resized (same shape): the equivalent holds for the file's own diagonal.
    resized = ExifInfo(focal_length_35mm_mm=60.0, exif_image_size=(6000, 4000))
    assert resized.focal_length_px(1500, 1000)[0] == pytest.approx(
        60.0 * math.hypot(1500, 1000) / FULL_FRAME_DIAGONAL_MM
    )


def test_a_phone_focal_length_uses_the_sensor_width_or_says_what_is_missing():
    known = ExifInfo(focal_length_mm=4.15, make="Apple", model="iPhone 5s")
    f_px, how = known.focal_length_px(3264, 2448)
    assert f_px == pytest.approx(4.15 * 3264 / exif.SENSOR_WIDTHS_MM[("apple", "iphone 5s")])
    assert "4.89 mm wide sensor" in how
    moto = ExifInfo(focal_length_mm=3.59, make="motorola", model="Moto G (5S) Plus")
    assert moto.focal_length_px(4160, 3120) is None
    assert moto.focal_length_missing() == (
        "EXIF FocalLength 3.59 mm but no FocalLengthIn35mmFilm, no focal-plane "
        "resolution, and the sensor width of motorola Moto G (5S) Plus is not in "
        "gleam's table"
    )
    assert ExifInfo().focal_length_missing() == "no EXIF focal length"


def test_a_png_whose_exif_follows_its_image_data_is_read_without_decoding_it(tmp_path, monkeypatch):
    from PIL import PngImagePlugin

    src = tmp_path / "src.png"
    Image.fromarray(np.zeros((48, 64, 3), np.uint8)).save(src, exif=exif_bytes(focal_length_mm=4.15, make="Apple"))
    data = src.read_bytes()
    chunks, pos = [], 8
    while pos < len(data):  # (length, type, data, CRC) each
        end = pos + 12 + int.from_bytes(data[pos : pos + 4], "big")
        chunks.append(data[pos:end])
        pos = end
    kinds = [c[4:8] for c in chunks]
    assert kinds.index(b"eXIf") < kinds.index(b"IDAT")  # Pillow writes it first: move it behind
    exif_chunk = chunks.pop(kinds.index(b"eXIf"))
    chunks.insert(len(chunks) - 1, exif_chunk)
    moved = tmp_path / "after.png"
    moved.write_bytes(data[:8] + b"".join(chunks))
    monkeypatch.setattr(
        PngImagePlugin.PngImageFile, "load", lambda self: pytest.fail("the PNG's pixels were decoded for its EXIF")
    )
    for path in (src, moved):
        info = read_exif(path)
        assert info.focal_length_mm == pytest.approx(4.15) and info.make == "Apple"
