"""gleam-node's command line: flags → NodeConfig, and bad input → one line on stderr, exit 2."""

from __future__ import annotations

import pathlib

import pytest

from gleam_node import cli
from gleam_node.policy import get_policy


def _config(*argv):
    return cli.build_config(cli._run_parser().parse_args(list(argv)))


def test_flags_build_the_config(tmp_path):
    policy_file = tmp_path / "p.toml"
    policy_file.write_text('base = "freshness-6"\nname = "quick"\n')
    cfg = _config(
        "--camera",
        "synthetic:azimuth=120",
        "--host",
        "tcp://127.0.0.1:5999",
        "--node-id",
        "n-1",
        "--policy-file",
        str(policy_file),
        "--bandwidth",
        "64kB/s",
        "--out",
        str(tmp_path),
        "--seconds",
        "2.5",
        "--frame",
        "y-up",
        "--camera-size",
        "320x240",
    )
    assert cfg.node_id == "n-1" and cfg.host == "tcp://127.0.0.1:5999"
    assert cfg.policy.name == "quick" and cfg.policy.update_interval_ms == 100
    assert cfg.bandwidth_bytes_per_s == 64_000 and cfg.effective_downlink_bytes_per_s == 64_000
    assert cfg.seconds == 2.5 and cfg.output_frame == "y_up" and cfg.camera_size == (320, 240)


def test_defaults():
    cfg = _config("--camera", "synthetic")
    assert cfg.policy == get_policy("coverage-4")
    assert cfg.host is None and cfg.bandwidth_bytes_per_s == 0.0
    assert cfg.node_id and len(cfg.node_id) <= 64


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["--camera", "synthetic", "--policy", "fastest"], "unknown policy 'fastest'"),
        (["--camera", "synthetic", "--bandwidth", "lots"], "--bandwidth"),
        (["--camera", "synthetic", "--host", "tcp://127.0.0.1"], "expected tcp://HOST:PORT"),
        (["--camera", "synthetic", "--node-id", "bad id!"], "--node-id"),
        (["--camera", "synthetic", "--seconds", "1", "--once"], "not allowed with argument"),
        (["--camera", "synthetic", "--camera-size", "big"], "--camera-size"),
        (["--camera", "synthetic", "--intrinsics", "/nonexistent/cam.yaml"], "--intrinsics /nonexistent/cam.yaml"),
        (["--camera", "synthetic", "--curve-secret-key", __file__], "must be given together"),
        (["--camera", "synthetic", "--seconds", "-1"], "--seconds must be > 0"),
        (["--policy", "coverage-4"], "--camera"),
        (["--camera", "/nonexistent/video.mp4", "--once"], "/nonexistent/video.mp4"),
        (["--camera", "synthetic:azimuth=oops", "--once"], "azimuth"),
        (["--camera", "synthetic", "--once", "--log-level", "LOUD"], "--log-level"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(argv, fragment, capsys):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert fragment in err


def test_bad_target_file_names_the_file(tmp_path, capsys):
    target = tmp_path / "target.toml"
    target.write_text("[marker]\ndictionary = 12\n")
    assert cli.main(["--camera", "synthetic", "--target", str(target), "--once"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(target) in err


def test_policies_lists_all_presets(capsys):
    assert cli.main(["policies"]) == 0
    out = capsys.readouterr().out
    for name in ("resolution-1", "resolution-2", "coverage-3", "coverage-4", "freshness-5", "freshness-6"):
        assert name in out
    assert "(default)" in out


def test_help_exits_0(capsys):
    assert cli.main(["--help"]) == 0
    assert "gleam-node marker" in capsys.readouterr().out
    assert cli.main(["run", "--help"]) == 0


def test_examples_exist():
    examples = pathlib.Path(cli.__file__).parent / "examples"
    assert (examples / "policy-coverage-4.toml").is_file()


def test_marker_subcommand_writes_a_detectable_marker(tmp_path, capsys):
    import cv2

    out = tmp_path / "m.png"
    assert cli.main(["marker", "--dictionary", "DICT_4X4_50", "--id", "7", "--out", str(out), "--size-px", "400"]) == 0
    gray = cv2.imread(str(out), cv2.IMREAD_GRAYSCALE)
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    _, ids, _ = det.detectMarkers(gray)
    assert ids is not None and ids.ravel().tolist() == [7]
    assert cli.main(["marker", "--dictionary", "DICT_4X4_50", "--id", "99", "--out", str(out)]) == 2
    assert "99" in capsys.readouterr().err


def _board_views(folder: pathlib.Path, n: int = 8) -> None:
    import cv2
    import numpy as np

    from gleam_node.pose.markers import board_image
    from gleam_node.pose.target import BoardSpec

    board = board_image(BoardSpec(), 500)
    h, w = board.shape
    src = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
    rng = np.random.default_rng(1)
    for i in range(n):
        # A tilted view: the far side shrinks, as with a real camera looking obliquely.
        cx, cy, s = 320 + rng.uniform(-40, 40), 240 + rng.uniform(-30, 30), rng.uniform(0.5, 0.65)
        tilt = rng.uniform(0.08, 0.2) * (1 if i % 2 else -1)
        half_w, half_h = s * w / 2, s * h / 2
        dst = np.float32(
            [
                [cx - half_w * (1 - tilt), cy - half_h],
                [cx + half_w * (1 - tilt), cy - half_h],
                [cx + half_w * (1 + tilt), cy + half_h],
                [cx - half_w * (1 + tilt), cy + half_h],
            ]
        )
        if i % 4 >= 2:  # tilt about the other axis
            dst = np.float32(
                [
                    [cx - half_w, cy - half_h * (1 - tilt)],
                    [cx + half_w, cy - half_h * (1 + tilt)],
                    [cx + half_w, cy + half_h * (1 + tilt)],
                    [cx - half_w, cy + half_h * (1 - tilt)],
                ]
            )
        view = cv2.warpPerspective(board, cv2.getPerspectiveTransform(src, dst), (640, 480), borderValue=255)
        cv2.imwrite(str(folder / f"view{i:02d}.png"), view)


def test_calibrate_subcommand_writes_intrinsics(tmp_path, capsys):
    from gleam_node.capture.intrinsics import load_intrinsics

    views = tmp_path / "views"
    views.mkdir()
    _board_views(views)
    out = tmp_path / "cam.yaml"
    code = cli.main(["calibrate", "--camera", str(views), "--out", str(out), "--log-level", "WARNING"])
    assert code == 0, capsys.readouterr().err
    intr = load_intrinsics(out)
    assert (intr.width, intr.height) == (640, 480)
    assert intr.camera_matrix[0, 0] > 0


def test_calibrate_without_a_board_is_exit_2(tmp_path, capsys):
    import cv2
    import numpy as np

    views = tmp_path / "blank"
    views.mkdir()
    for i in range(3):
        cv2.imwrite(str(views / f"{i}.png"), np.full((120, 160), 255, np.uint8))
    assert cli.main(["calibrate", "--camera", str(views), "--out", str(tmp_path / "c.yaml")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "board" in err
