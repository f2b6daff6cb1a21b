"""Camera response: recovered from a synthetic bracket with a known non-sRGB curve, saved, loaded, applied."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from gleam_node import cli
from gleam_node.capture.camera import open_camera
from gleam_node.capture.exif import exif_bytes
from gleam_node.capture.response import (
    Response,
    ResponseError,
    load_response,
    recover_response,
    relative_error_over,
    save_response,
    srgb_response,
)

EXPOSURES = (1.0, 0.5, 0.25, 0.125, 0.0625, 0.03125)
WELL_EXPOSED = (32, 224)


def camera_curve(x: np.ndarray) -> np.ndarray:
    """A made-up camera: gamma 1/1.6 with an S-shaped contrast boost (not sRGB), linear -> [0, 1]."""
    y = np.clip(x, 0.0, 1.0) ** (1 / 1.6)
    return 0.6 * y + 0.4 * (3 * y * y - 2 * y**3)


def inverse_curve() -> np.ndarray:
    """Linear value of each code value 0..255 under camera_curve (numeric inverse)."""
    x = np.linspace(0.0, 1.0, 200001)
    return np.interp(np.arange(256) / 255.0, camera_curve(x), x)


def bracket_images(seed: int = 0) -> list[np.ndarray]:
    # A scene spanning 8 stops (log-uniform radiance in 4x4 blocks), each shot a stop darker.
    rng = np.random.default_rng(seed)
    base = rng.uniform(np.log(2.0**-8), np.log(1.0), size=(60, 80, 3))
    scene = np.exp(np.kron(base, np.ones((4, 4, 1))))
    return [np.clip(np.round(camera_curve(scene * t) * 255.0), 0, 255).astype(np.uint8) for t in EXPOSURES]


def test_recovered_response_matches_the_known_curve_over_the_well_exposed_range():
    truth = inverse_curve()
    response = recover_response(bracket_images(), EXPOSURES)
    assert relative_error_over(response, truth[:, None], WELL_EXPOSED) <= 0.05
    # sRGB, the default, is far from this camera: the recovery is what makes it right.
    assert relative_error_over(srgb_response(), truth[:, None], WELL_EXPOSED) > 0.2
    # Scaled to sRGB around mid-grey, per channel, and never decreasing.
    assert np.all(np.diff(response.linear, axis=0) >= 0)
    srgb = srgb_response().linear
    assert np.allclose(response.linear[128] / srgb[128], 1.0, atol=0.15)


def test_robertson_recovers_it_too():
    response = recover_response(bracket_images(1), EXPOSURES, method="robertson")
    assert relative_error_over(response, inverse_curve()[:, None], WELL_EXPOSED) <= 0.05


def test_save_load_round_trip_and_bad_files(tmp_path):
    response = recover_response(bracket_images(), EXPOSURES)
    path = save_response(tmp_path / "r.json", response)
    again = load_response(path)
    assert np.allclose(again.linear, response.linear, rtol=1e-6) and again.method == "debevec"
    (tmp_path / "bad.json").write_text(
        json.dumps({"format": "gleam-camera-response", "version": 1, "linear": [[0, 0, 0]] * 10})
    )
    with pytest.raises(ResponseError, match="bad.json.*256 rows"):
        load_response(tmp_path / "bad.json")
    (tmp_path / "other.json").write_text("{}")
    with pytest.raises(ResponseError, match="not a gleam-camera-response"):
        load_response(tmp_path / "other.json")
    with pytest.raises(ResponseError, match="two different exposures"):
        recover_response(bracket_images()[:2], (1.0, 1.0))


def test_response_command_and_run_flag_linearise_photos(tmp_path, capsys):
    for k, (img, t) in enumerate(zip(bracket_images(), EXPOSURES)):
        Image.fromarray(img).save(tmp_path / f"b{k}.png", exif=exif_bytes(exposure_time_s=t))
    assert (
        cli.main(
            [
                "response",
                "--camera",
                str(tmp_path / "b*.png"),
                "--out",
                str(tmp_path / "resp.json"),
                "--log-level",
                "WARNING",
            ]
        )
        == 0
    )
    assert "resp.json" in capsys.readouterr().out
    response = load_response(tmp_path / "resp.json")
    assert relative_error_over(response, inverse_curve()[:, None], WELL_EXPOSED) <= 0.05
    # Applied to a frame: two shots a stop apart now read as 2x apart on well-exposed pixels.
    with open_camera(str(tmp_path / "b*.png")) as src:
        f0, f1 = response.apply(src.read()), response.apply(src.read())
    ok = (f0.levels > 40) & (f0.levels < 215) & (f1.levels > 40) & (f1.levels < 215)
    ratio = np.median((f0.image[ok] / f0.exposure) / (f1.image[ok] / f1.exposure))
    assert ratio == pytest.approx(1.0, abs=0.05)
    assert cli.main(["response", "--camera", str(tmp_path / "b0.png"), "--out", str(tmp_path / "x.json")]) == 2
    assert "need >= 2 images" in capsys.readouterr().err


def test_response_rejects_wrong_shapes():
    with pytest.raises(ResponseError, match="256 rows"):
        Response(np.zeros((10, 3)))
