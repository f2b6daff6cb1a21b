"""EXIF reading: what a photo says about its exposure and focal length, and silence where it says nothing."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from PIL import Image

from gleam_node.capture.exif import FULL_FRAME_DIAGONAL_MM, ExifError, exif_bytes, read_exif


def test_round_trip_of_exposure_and_focal_tags(tmp_path):
    path = tmp_path / "shot.jpg"
    Image.fromarray(np.zeros((100, 150, 3), np.uint8)).save(
        path, exif=exif_bytes(exposure_time_s=1 / 40, iso=200, f_number=2.8, focal_length_35mm_mm=26, make="Acme"))
    info = read_exif(path)
    assert info.exposure_time_s == pytest.approx(1 / 40)
    assert info.iso == 200 and info.f_number == pytest.approx(2.8) and info.make == "Acme"
    assert info.relative_exposure == pytest.approx((1 / 40) * 2.0 / 2.8**2)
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
