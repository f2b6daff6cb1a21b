"""Flags a new user trips over: marker print size (DPI), the calibration board's dictionary, log levels
in any case, and the host's final statistics file."""

from __future__ import annotations

import json
import logging
import signal
import threading

import cv2
import pytest
from PIL import Image

from gleam_node import cli
from gleam_node.pose.markers import board_image
from gleam_node.pose.target import BoardSpec, aruco_dictionary


def test_marker_with_side_m_carries_the_dpi_that_prints_it_that_wide(tmp_path, capsys):
    out = tmp_path / "m.png"
    assert cli.main(["marker", "--id", "3", "--out", str(out), "--size-px", "600", "--side-m", "0.08"]) == 0
    text = capsys.readouterr().out
    with Image.open(out) as img:
        dpi_x, dpi_y = img.info["dpi"]
        width_px = img.size[0]
    assert dpi_x == pytest.approx(dpi_y)
    side_px = 600  # 6 cells of 100 px: the black square
    assert side_px / dpi_x * 0.0254 == pytest.approx(0.08, rel=1e-3)  # the black square prints 8 cm wide
    assert "8 cm" in text and f"{0.08 * width_px / side_px * 100:.2f} cm wide" in text
    gray = cv2.imread(str(out), cv2.IMREAD_GRAYSCALE)
    _, ids, _ = cv2.aruco.ArucoDetector(aruco_dictionary("DICT_4X4_50")).detectMarkers(gray)
    assert ids is not None and ids.ravel().tolist() == [3]
    # Without --side-m: no DPI, but the printed size is still told (in units of side_m).
    assert cli.main(["marker", "--id", "3", "--out", str(out), "--size-px", "600"]) == 0
    assert f"{width_px / side_px:.3f} x side_m" in capsys.readouterr().out
    assert cli.main(["marker", "--out", str(out), "--side-m", "0"]) == 2


def test_calibration_board_markers_are_not_target_markers(caplog):
    board = board_image(BoardSpec(), 600)
    _, ids, _ = cv2.aruco.ArucoDetector(aruco_dictionary("DICT_4X4_50")).detectMarkers(board)
    assert ids is None or len(ids) == 0  # a board in view is never a target's marker
    _, ids, _ = cv2.aruco.ArucoDetector(aruco_dictionary(BoardSpec().dictionary)).detectMarkers(board)
    assert ids is not None and len(ids) == 17
    # Asking for the targets' dictionary works, with a warning.
    with caplog.at_level(logging.WARNING):
        code = cli.main(
            ["calibrate", "--camera", "no-such-dir/*.png", "--out", "x.yaml", "--dictionary", "DICT_4X4_50"]
        )
    assert code == 2 and "also target markers" in caplog.text


@pytest.mark.parametrize("level", ["debug", "Info", "WARNING"])
def test_log_level_in_any_case(level):
    from gleam_host.cli import _run_parser

    assert _run_parser().parse_args(["--log-level", level]).log_level == level.upper()
    cli._setup_logging(level)  # the node's; raises on a bad level
    with pytest.raises(ValueError, match="--log-level"):
        cli._setup_logging("loud")


def test_host_writes_its_final_stats_to_the_stats_file(tmp_path, capsys):
    from gleam_host.cli import main

    ready, stats = tmp_path / "ready", tmp_path / "host-stats.json"

    def stop_when_ready():
        for _ in range(500):
            if ready.exists():
                break
            threading.Event().wait(0.01)
        signal.raise_signal(signal.SIGTERM)

    t = threading.Thread(target=stop_when_ready)
    t.start()
    code = main(
        [
            "--bind",
            "tcp://127.0.0.1:*",
            "--ready-file",
            str(ready),
            "--stats-interval-s",
            "0",
            "--stats-file",
            str(stats),
        ]
    )
    t.join()
    assert code == 0
    assert capsys.readouterr().out == ""  # nothing undocumented on stdout
    data = json.loads(stats.read_text())
    assert data["nodes"] == {} and "rejects" in data
