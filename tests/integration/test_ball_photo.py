"""`gleam-node run --camera photo.jpg --ball auto --once --out DIR` on a real JPEG with EXIF, and the
errors of photos that cannot work, through the real command line."""

from __future__ import annotations

import json
import math
import os
import pathlib
import re
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from gleam_node.photo import ballphoto
from gleam_node.capture.exif import FULL_FRAME_DIAGONAL_MM, exif_bytes
from gleam_node.capture.intrinsics import Intrinsics, intrinsics_from_fov
from gleam_node.cli import main
from gleam_node.mapping.envmaps import load_environment
from gleam_node.pose.ballfinder import AMBIGUOUS_RATIO, MIN_SCORE

ROOT = pathlib.Path(__file__).resolve().parents[2]
REFLECTANCE = 0.8


def _scene(env_path, w, h, f35, circle, seed):
    """(camera-frame faces, linear image, ball centre, true circle) of a photo by a lens of f35 mm (35 mm equivalent)."""
    f = f35 * math.hypot(w, h) / FULL_FRAME_DIAGONAL_MM
    intr = Intrinsics(np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]]), np.zeros(5), w, h)
    faces = ballphoto.camera_faces(load_environment(env_path, 128))
    image, centre, truth = ballphoto.ball_photo(faces, intr, circle, reflectance=REFLECTANCE, clutter_seed=seed)
    return faces, image, centre, truth


@pytest.fixture(scope="module")
def photo(shared_data, tmp_path_factory):
    """A 1200x800 JPEG (28 mm equivalent in its EXIF) of a chrome ball in a cluttered St. Peter's."""
    f35 = 28.0
    # Clutter seed 7 draws a ring over the bricks that the first pass took for the ball, confidently.
    faces, image, centre, truth = _scene(
        shared_data / "probes" / "stpeters_cross.hdr", 1200, 800, f35, (840.0, 300.0, 62.0), seed=7
    )
    exposure = 0.18 / float(np.median(image))
    path = tmp_path_factory.mktemp("photo") / "photo.jpg"
    Image.fromarray(ballphoto.to_srgb8(image, exposure)).save(
        path, quality=92, exif=exif_bytes(focal_length_35mm_mm=f35, make="gleam", model="ballphoto")
    )
    return {
        "path": path,
        "faces": faces,
        "centre": centre,
        "truth": truth,
        "white": 1.0 / (exposure * REFLECTANCE),
        "image": image,
    }


def test_a_jpeg_with_exif_and_no_other_file(photo, tmp_path):
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    x, y, r = photo["truth"]

    def one_shot(ball):
        return subprocess.run(
            [
                sys.executable,
                "-m",
                "gleam_node.cli",
                "run",
                "--camera",
                str(photo["path"]),
                "--ball",
                ball,
                "--once",
                "--out",
                str(out),
            ],
            capture_output=True,
            text=True,
            timeout=120,
            env=env,
            cwd=tmp_path,
        )

    proc = one_shot("auto")
    assert "intrinsics from photo.jpg: EXIF FocalLengthIn35mmFilm 28 mm" in proc.stderr
    if proc.returncode == 2:
        # The finder holds or refuses: a refusal offers the ball first (the user takes that choice).
        first = re.search(r"--ball (-?[\d.]+),(-?[\d.]+),([\d.]+)", proc.stderr)
        assert first and (out / "candidates.png").is_file(), proc.stderr
        fx, fy, fr = (float(v) for v in first.groups())
        assert math.hypot(fx - x, fy - y) <= 1.0 and abs(fr - r) <= 0.01 * r, (proc.stderr, photo["truth"])
        proc = one_shot(f"{fx},{fy},{fr}")
    assert proc.returncode == 0, proc.stderr
    stats = json.loads((out / "stats.json").read_text())
    circle = stats["ball"]["circle"]
    assert math.hypot(circle["x"] - x, circle["y"] - y) <= 1.0 and abs(circle["r"] - r) <= 0.01 * r, (
        circle,
        photo["truth"],
    )
    if circle["how"] == "auto":
        # A confident pick: a score above the floor and no runner-up close to it.
        assert circle["score"] >= MIN_SCORE and (circle["runner_up_score"] or 0.0) < AMBIGUOUS_RATIO * circle["score"]
    assert stats["ball"]["frame"] == "camera"
    data = np.load(out / "cubemap.npz")
    meta = json.loads(str(data["metadata"]))
    assert meta["frame"] == "camera" and meta["face_size"] == 48 and meta["ball"]["still_photo"]
    corr, n = ballphoto.map_agreement(
        data["faces"], data["idw_mask"], photo["faces"], -photo["centre"], white=photo["white"]
    )
    assert corr >= 0.95 and n > 500, corr
    for name in ("preview.png", "equirect.png", "equirect.hdr", "light.json"):
        assert (out / name).stat().st_size > 1000
    with Image.open(out / "equirect.png") as img:
        assert img.size == (512, 256)


def test_a_one_shot_frees_its_photo_before_the_outputs(photo, tmp_path, monkeypatch):
    """The photo's frame is linearised around the ball only (its float32 RGB is 12 of the 17 bytes a
    pixel of an 8-bit frame) and is not alive while the outputs are written: only preview.png's crop
    of it is, and one malloc arena serves every thread."""
    import gc

    from gleam_node import heap
    from gleam_node.capture.frame import Frame
    from gleam_node.outputs import files

    h, w = photo["image"].shape[:2]
    alive: list[int] = []
    write = files.write_outputs

    def counting_write(*args, **kwargs):
        alive.append(sum(1 for o in gc.get_objects() if isinstance(o, Frame) and o.image.shape[:2] == (h, w)))
        return write(*args, **kwargs)

    monkeypatch.setattr(files, "write_outputs", counting_write)
    from gleam_node.capture.frame import is_deferred
    from gleam_node.photo.ballmode import BallMode

    deferred: list[bool] = []
    sample = BallMode.sample

    def recording_sample(self, frame, *args, **kwargs):
        deferred.append(is_deferred(frame))  # the photo's float32 RGB is made around the ball only
        return sample(self, frame, *args, **kwargs)

    monkeypatch.setattr(BallMode, "sample", recording_sample)
    x, y, r = photo["truth"]
    out = tmp_path / "out"
    args = ["run", "--camera", str(photo["path"]), "--ball", f"{x:.1f},{y:.1f},{r:.1f}", "--once", "--out", str(out)]
    assert main([*args, "--log-level", "WARNING"]) == 0
    assert alive == [0] and deferred == [True] and (out / "preview.png").stat().st_size > 1000
    assert heap.one_arena() in (True, False)  # glibc or not: never an error
    heap.release_freed_heap()


def test_given_circle_and_the_errors_that_say_why(photo, tmp_path, capsys, shared_data):
    x, y, r = photo["truth"]
    out = tmp_path / "given"
    assert (
        main(
            [
                "run",
                "--camera",
                str(photo["path"]),
                "--ball",
                f"{x:.1f},{y:.1f},{r:.1f}",
                "--once",
                "--out",
                str(out),
                "--log-level",
                "WARNING",
            ]
        )
        == 0
    )
    assert json.loads((out / "stats.json").read_text())["ball"]["circle"]["how"] == "given"
    # A marker target on a photo without a marker: exit 1 naming the marker.
    target = ROOT / "gleam_node" / "examples" / "target-chrome-ball.toml"
    assert main(["run", "--camera", str(photo["path"]), "--target", str(target), "--once", "--log-level", "ERROR"]) == 1
    assert "no samples from the frame: no marker DICT_4X4_50 id 0 found in the frame" in capsys.readouterr().err
    # Both ways of knowing the object: a usage error.
    assert main(["run", "--camera", str(photo["path"]), "--target", str(target), "--ball", "auto"]) == 2
    assert "not allowed with argument" in capsys.readouterr().err
    # No EXIF, no intrinsics, a ball that does not fill the frame: missing input (exit 2), one line
    # naming the photo, what it lacks and what to give.
    png = tmp_path / "plain.png"
    phone = tmp_path / "phone.jpg"
    with Image.open(photo["path"]) as img:
        img.save(png)
        img.convert("RGB").save(
            phone, quality=90, exif=exif_bytes(focal_length_mm=3.59, make="motorola", model="Moto G (5S) Plus")
        )
    ball = ["--ball", f"{x:.1f},{y:.1f},{r:.1f}", "--once", "--log-level", "ERROR"]
    assert main(["run", "--camera", str(png), *ball]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"gleam-node: {png}: no intrinsics for the ") and "--fov-deg" in err[0]
    assert "no EXIF focal length" in err[0]
    # A phone's EXIF with a focal length but no 35 mm equivalent, of a camera whose sensor gleam does
    # not know: the line says exactly that.
    assert main(["run", "--camera", str(phone), *ball]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and (
        "EXIF FocalLength 3.59 mm but no FocalLengthIn35mmFilm, no focal-plane resolution, and the "
        "sensor width of motorola Moto G (5S) Plus is not in gleam's table" in err[0]
    )


def test_a_crop_of_a_ball_without_exif_is_taken_as_orthographic(shared_data, tmp_path):
    faces = ballphoto.camera_faces(load_environment(shared_data / "cubes" / "pisaHDR", 128))
    intr = intrinsics_from_fov(4.0, 280, 280)
    image, centre, _ = ballphoto.ball_photo(faces, intr, (139.5, 139.5, 126.0), clutter_seed=None)
    png = tmp_path / "crop.png"
    Image.fromarray(ballphoto.to_srgb8(image, 0.18 / float(np.median(image)))).save(png)
    out = tmp_path / "out"
    assert (
        main(["run", "--camera", str(png), "--ball", "auto", "--once", "--out", str(out), "--log-level", "WARNING"])
        == 0
    )
    stats = json.loads((out / "stats.json").read_text())
    assert stats["ball"]["orthographic"] is True
    data = np.load(out / "cubemap.npz")
    assert ballphoto.map_agreement(data["faces"], data["idw_mask"], faces, -centre, white=1.0)[0] >= 0.9


def test_a_bracket_of_photos_is_one_still_photo(shared_data, tmp_path):
    """--bracket 3 on three JPEGs (-2, 0, +2 stops in their EXIF) merges them into one HDR photo."""
    f35 = 28.0
    faces, image, centre, truth = _scene(
        shared_data / "probes" / "grace_cross.hdr", 960, 640, f35, (600.0, 280.0, 70.0), seed=11
    )
    base = 0.18 / float(np.median(image))
    for k, stops in enumerate((-2, 0, 2)):
        e = base * 2.0**stops
        Image.fromarray(ballphoto.to_srgb8(image, e)).save(
            tmp_path / f"b{k}.jpg",
            quality=92,
            exif=exif_bytes(focal_length_35mm_mm=f35, exposure_time_s=float(e / 100), iso=100, f_number=4.0),
        )
    out = tmp_path / "out"
    assert (
        main(
            [
                "run",
                "--camera",
                str(tmp_path / "b*.jpg"),
                "--bracket",
                "3",
                "--ball",
                "auto",
                "--once",
                "--out",
                str(out),
                "--log-level",
                "WARNING",
            ]
        )
        == 0
    )
    stats = json.loads((out / "stats.json").read_text())
    circle = stats["ball"]["circle"]
    assert stats["ball"]["still_photo"] and math.hypot(circle["x"] - truth[0], circle["y"] - truth[1]) <= 1.0
    assert abs(circle["r"] - truth[2]) <= 0.01 * truth[2]
    data = np.load(out / "cubemap.npz")
    # The darkest photo clips at four times the middle one's white.
    corr, _ = ballphoto.map_agreement(data["faces"], data["idw_mask"], faces, -centre, white=4.0 / (base * REFLECTANCE))
    assert corr >= 0.95, corr
    assert (out / "preview.png").is_file()
