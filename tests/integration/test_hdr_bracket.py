"""A real HDR probe seen as a mirror ball through 8-bit JPEGs a few stops apart: `gleam-node run
--bracket N --once` gets the light back, one JPEG alone does not."""

from __future__ import annotations

import pathlib

import numpy as np
import pytest
from PIL import Image

from gleam_node import cli
from gleam_node.capture.exif import exif_bytes
from gleam_node.outputs import metrics
from gleam_node.synthetic import SyntheticCamera, SyntheticConfig, linear_to_srgb8

EXPOSURES = (1.0, 1 / 16, 1 / 256, 1 / 4096)  # four shots four stops apart, on the shared scale
# Exposure 1 is EV100 10 (gleam_node.capture.exif): 1 s at f/32, ISO 100, so EXIF seconds = exposure.
F_NUMBER = 32.0


@pytest.fixture(scope="module")
def grace_bracket(shared_data, tmp_path_factory):
    """Grace Cathedral (bright windows, max ~2400) on a chrome ball, as sRGB JPEGs with EXIF."""
    out = tmp_path_factory.mktemp("grace")
    cam = SyntheticCamera(
        SyntheticConfig(
            env=str(shared_data / "probes" / "grace_cross.hdr"),
            width=960,
            height=720,
            distance_m=0.35,
            elevation_deg=20,
            fps=0,
        )
    )
    linear = cam.frame_at(0.0).image
    for k, e in enumerate(EXPOSURES):
        Image.fromarray(linear_to_srgb8(linear * e)).save(
            out / f"shot{k}.jpg", quality=95, exif=exif_bytes(exposure_time_s=e, iso=100, f_number=F_NUMBER)
        )
    rvec, tvec = cam.pose_at(0.0)
    (out / "target.toml").write_text(
        'target_id = "grace"\nreflectance = [0.85, 0.85, 0.85]\n'
        f"[static_pose]\nrvec = {[float(v) for v in rvec]}\ntvec = {[float(v) for v in tvec]}\n"
        '[object]\ntype = "sphere"\nradius_m = 0.04\ncentre_m = [0.0, 0.0, 0.16]\n',
        encoding="utf-8",
    )
    return out, cam.scene.ground_truth_cubemap(64)


# A still photo: take every pixel of the ball (not a live node's 800-sample list): docs/hdr.md's example file.
STILL_POLICY = pathlib.Path(__file__).resolve().parents[2] / "gleam_node" / "examples" / "policy-still.toml"


def _run(out, camera: str, name: str, *extra: str) -> np.ndarray:
    code = cli.main(
        [
            "run",
            "--camera",
            camera,
            "--target",
            str(out / "target.toml"),
            "--fov-deg",
            "60",
            "--policy-file",
            str(STILL_POLICY),
            "--out",
            str(out / name),
            "--once",
            "--log-level",
            "WARNING",
            *extra,
        ]
    )
    assert code == 0
    return np.load(out / name / "cubemap.npz")["faces"]


def test_bracket_recovers_irradiance_and_the_bright_sources(grace_bracket):
    out, truth = grace_bracket
    merged = _run(out, str(out / "shot*.jpg"), "bracket", "--bracket", str(len(EXPOSURES)))
    truth_share = metrics.bright_energy_share(truth)
    assert metrics.sh9_irradiance_relative_error(merged, truth) <= 0.06
    assert abs(metrics.bright_energy_share(merged) / truth_share - 1.0) <= 0.25
    # The JPEG a camera's auto-exposure would take (mid-tones well exposed: the 1 s shot) alone:
    # its windows clip and are rejected, so both numbers are far off.
    single = _run(out, str(out / "shot0.jpg"), "single")
    assert metrics.sh9_irradiance_relative_error(single, truth) > 0.06
    assert abs(metrics.bright_energy_share(single) / truth_share - 1.0) > 0.25
    # Frames of a bracket without EXIF exposure are refused, not averaged.
    for k in range(2):
        Image.open(out / f"shot{k}.jpg").save(out / f"noexif{k}.jpg", quality=95)
    code = cli.main(
        [
            "run",
            "--camera",
            str(out / "noexif*.jpg"),
            "--target",
            str(out / "target.toml"),
            "--fov-deg",
            "60",
            "--out",
            str(out / "noexif"),
            "--once",
            "--bracket",
            "2",
            "--log-level",
            "WARNING",
        ]
    )
    assert code == 1
    stats = __import__("json").loads((out / "noexif" / "stats.json").read_text())
    assert stats["camera_feed"]["exposure"]["unknown_frames"] >= 1
    assert "no known exposure" in stats["camera_feed"]["last_error"]
