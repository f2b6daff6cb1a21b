"""The photo formats people have, through `gleam-node run --ball auto --once`: camera RAW (a DNG written
with pidng), HEIC (pillow-heif), each with its EXIF, alone and in a bracket; and the photos that
cannot work, each a one-line error with exit 2 (a damaged JPEG, a photo whose ball is not clearly
one circle: its choices and candidates.png) or that says what is missing (a bracket without EXIF)."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest
from PIL import Image

from gleam_node.capture.exif import FULL_FRAME_DIAGONAL_MM, exif_bytes
from gleam_node.capture.intrinsics import Intrinsics, intrinsics_from_fov
from gleam_node.cli import main
from gleam_node.mapping.envmaps import load_environment
from gleam_node.photo import ballphoto

W, H, F35 = 800, 600, 50.0
CIRCLE = (420.0, 290.0, 150.0)
REFLECTANCE = 0.8
WHITE_14BIT = 16383


@pytest.fixture(scope="module")
def scene(shared_data):
    """(camera-frame faces, linear image, ball centre, true circle) of a ball in St. Peter's."""
    f = F35 * math.hypot(W, H) / FULL_FRAME_DIAGONAL_MM
    intr = Intrinsics(np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]]), np.zeros(5), W, H)
    faces = ballphoto.camera_faces(load_environment(shared_data / "probes" / "stpeters_cross.hdr", 128))
    image, centre, truth = ballphoto.ball_photo(faces, intr, CIRCLE, reflectance=REFLECTANCE, clutter_seed=None)
    return faces, image, centre, truth


def _write_dng(path, linear: np.ndarray, *, exposure_time_s: float, f_number: float = 4.0, iso: int = 100) -> None:
    """A 14-bit RGGB DNG of a linear RGB image (1 = white), camera = linear sRGB, with its EXIF."""
    pidng_core = pytest.importorskip("pidng.core", reason="pidng (test extra) writes the test DNGs")
    from pidng.defs import CalibrationIlluminant, CFAPattern, DNGVersion, Orientation, PhotometricInterpretation

    h, w = linear.shape[:2]
    bayer = np.empty((h, w))
    bayer[0::2, 0::2] = linear[0::2, 0::2, 0]
    bayer[0::2, 1::2] = linear[0::2, 1::2, 1]
    bayer[1::2, 0::2] = linear[1::2, 0::2, 1]
    bayer[1::2, 1::2] = linear[1::2, 1::2, 2]
    raw = np.clip(np.round(bayer * WHITE_14BIT), 0, WHITE_14BIT).astype(np.uint16)
    tags = pidng_core.DNGTags()
    t = pidng_core.Tag
    for tag, value in (
        (t.ImageWidth, w),
        (t.ImageLength, h),
        (t.TileWidth, w),
        (t.TileLength, h),
        (t.Orientation, Orientation.Horizontal),
        (t.PhotometricInterpretation, PhotometricInterpretation.Color_Filter_Array),
        (t.SamplesPerPixel, 1),
        (t.BitsPerSample, 16),
        (t.CFARepeatPatternDim, [2, 2]),
        (t.CFAPattern, CFAPattern.RGGB),
        (t.BlackLevel, 0),
        (t.WhiteLevel, WHITE_14BIT),
        (t.CalibrationIlluminant1, CalibrationIlluminant.D65),
        (t.AsShotNeutral, [[1, 1]] * 3),
        (t.BaselineExposure, [[0, 100]]),
        (t.Make, "gleam"),
        (t.Model, "test raw"),
        (t.UniqueCameraModel, "gleam test raw"),
        (t.DNGVersion, DNGVersion.V1_4),
        (t.DNGBackwardVersion, DNGVersion.V1_2),
        (t.ExposureTime, [[1, round(1 / exposure_time_s)]]),
        (t.FNumber, [[round(f_number * 10), 10]]),
        (t.PhotographicSensitivity, [iso]),
        (t.FocalLength, [[50, 1]]),
        (t.FocalLengthIn35mmFilm, [round(F35)]),
    ):
        tags.set(tag, value)
    # XYZ -> linear sRGB (IEC 61966-2-1): the camera's colour is then linear sRGB.
    xyz_to_srgb = np.array([[3.2406, -1.5372, -0.4986], [-0.9689, 1.8758, 0.0415], [0.0557, -0.2040, 1.0570]])
    tags.set(t.ColorMatrix1, [[int(round(v * 10000)), 10000] for v in xyz_to_srgb.ravel()])
    writer = pidng_core.RAW2DNG()
    writer.options(tags, path=str(path.parent), compress=False)
    writer.convert(raw, filename=path.stem)


def _run(camera: str, out, *extra: str) -> tuple[int, dict | None]:
    code = main(
        ["run", "--camera", camera, "--ball", "auto", "--once", "--out", str(out), "--log-level", "WARNING", *extra]
    )
    stats = out / "stats.json"
    return code, json.loads(stats.read_text()) if stats.is_file() else None


def _check_map(out, scene, white: float | None) -> None:
    faces, _, centre, truth = scene
    stats = json.loads((out / "stats.json").read_text())
    c = stats["ball"]["circle"]
    assert math.hypot(c["x"] - truth[0], c["y"] - truth[1]) <= 0.015 * truth[2] and abs(c["r"] / truth[2] - 1) <= 0.015
    assert stats["camera_feed"]["exposure"]["unknown_frames"] == 0
    data = np.load(out / "cubemap.npz")
    corr, n = ballphoto.map_agreement(data["faces"], data["idw_mask"], faces, -centre, white=white)
    assert corr >= 0.9 and n > 300, corr


def test_a_raw_photo_with_its_exif(scene, tmp_path, caplog):
    pytest.importorskip("rawpy", reason="rawpy (the raw extra) reads camera RAW")
    _, image, _, _ = scene
    exposure = 0.18 / float(np.median(image))  # the median at 18 % of white, as a camera meters
    _write_dng(tmp_path / "shot.dng", image * exposure, exposure_time_s=1 / 60)
    caplog.set_level("INFO")
    code, _ = _run(str(tmp_path / "shot.dng"), tmp_path / "out")
    assert code == 0
    assert "intrinsics from shot.dng: EXIF FocalLengthIn35mmFilm 50 mm" in caplog.text
    # 14 linear bits: up to white / (exposure x reflectance) in scene radiance, unclipped below.
    _check_map(tmp_path / "out", scene, white=1.0 / (exposure * REFLECTANCE))


def test_a_raw_bracket_merges_with_the_exposures_of_its_exif(scene, tmp_path):
    pytest.importorskip("rawpy", reason="rawpy (the raw extra) reads camera RAW")
    _, image, _, _ = scene
    exposure = 0.18 / float(np.median(image))
    for k, stops in enumerate((0, -3)):
        _write_dng(tmp_path / f"b{k}.dng", image * exposure * 2.0**stops, exposure_time_s=2.0**stops / 60)
    code, stats = _run(str(tmp_path / "b*.dng"), tmp_path / "out", "--bracket", "2")
    assert code == 0 and stats["ball"]["still_photo"]
    _check_map(tmp_path / "out", scene, white=8.0 / (exposure * REFLECTANCE))


def test_a_heic_photo_with_its_exif(scene, tmp_path, caplog):
    pillow_heif = pytest.importorskip("pillow_heif", reason="pillow-heif (the heif extra) reads HEIC")
    pillow_heif.register_heif_opener()
    _, image, _, _ = scene
    exposure = 0.18 / float(np.median(image))
    Image.fromarray(ballphoto.to_srgb8(image, exposure)).save(
        tmp_path / "shot.heic",
        format="HEIF",
        quality=95,
        exif=exif_bytes(
            exposure_time_s=1 / 60, iso=100, f_number=4.0, focal_length_35mm_mm=F35, make="Apple", model="iPhone 12"
        ),
    )
    caplog.set_level("INFO")
    code, _ = _run(str(tmp_path / "shot.heic"), tmp_path / "out")
    assert code == 0
    assert "intrinsics from shot.heic: EXIF FocalLengthIn35mmFilm 50 mm" in caplog.text
    _check_map(tmp_path / "out", scene, white=1.0 / (exposure * REFLECTANCE))


def test_a_damaged_jpeg_says_so(scene, tmp_path, capsys):
    _, image, _, _ = scene
    path = tmp_path / "shot.jpg"
    Image.fromarray(ballphoto.to_srgb8(image, 0.18 / float(np.median(image)))).save(path, quality=90)
    data = bytearray(path.read_bytes())
    rng = np.random.default_rng(3)
    for i in rng.integers(2000, len(data) - 16, 40):
        data[i] ^= 0x5A
    path.write_bytes(bytes(data))
    assert main(["run", "--camera", str(path), "--ball", "auto", "--once", "--log-level", "ERROR"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and re.search(rf"{re.escape(str(path))}: the file is damaged \(libjpeg: ", err[0]), err


def test_a_photo_without_a_clear_ball_lists_three_choices_and_draws_them(shared_data, tmp_path, capsys):
    intr = intrinsics_from_fov(60.0, W, H)
    faces = ballphoto.camera_faces(load_environment(shared_data / "probes" / "grace_cross.hdr", 128))
    # No ball, only clutter. (With clutter seeds 4 and 5 the finder takes a matte ball or a disc for a
    # chrome ball with a confident score: see docs/limits.md.)
    image = ballphoto.add_clutter(ballphoto.background(faces, intr), (400, 250, 45), seed=6)
    path = tmp_path / "room.jpg"
    Image.fromarray(ballphoto.to_srgb8(image, 0.18 / float(np.median(image)))).save(
        path, quality=92, exif=exif_bytes(focal_length_35mm_mm=30.0)
    )
    out = tmp_path / "out"
    assert (
        main(["run", "--camera", str(path), "--ball", "auto", "--once", "--out", str(out), "--log-level", "ERROR"]) == 2
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("gleam-node: no convincing chrome ball in the image"), err
    assert len(re.findall(r"--ball \d+\.\d,\d+\.\d,\d+\.\d \(score", err[0])) == 3
    assert err[0].endswith(f"see {out / 'candidates.png'}")
    with Image.open(out / "candidates.png") as img:
        assert img.size == (W, H)


def test_a_photo_bracket_without_exif_says_so(scene, tmp_path, capsys):
    _, image, _, _ = scene
    for k, e in enumerate((1.0, 0.25)):
        Image.fromarray(ballphoto.to_srgb8(image, e * 0.18 / float(np.median(image)))).save(tmp_path / f"b{k}.png")
    assert (
        main(
            [
                "run",
                "--camera",
                str(tmp_path / "b*.png"),
                "--bracket",
                "2",
                "--ball",
                "auto",
                "--once",
                "--log-level",
                "ERROR",
            ]
        )
        == 1
    )
    err = capsys.readouterr().err
    assert "has no known exposure (photos: EXIF ExposureTime" in err and "no frame from the camera" not in err
