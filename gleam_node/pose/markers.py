"""Printable ArUco markers and ChArUco boards (PNG) for real rigs (`gleam-node marker`)."""

from __future__ import annotations

import logging
import os
import pathlib

import cv2
import numpy as np

from gleam_node.pose.target import BoardSpec, aruco_dictionary, dictionary_size

log = logging.getLogger(__name__)


class MarkerError(ValueError):
    """Bad marker parameters (one-line message)."""


def marker_image(dictionary_name: str, marker_id: int, size_px: int, border_bits: int = 1,
                 quiet_zone_px: int | None = None) -> np.ndarray:
    """Grey uint8 (S, S) image: the marker (size_px wide, black border included) in a white margin.

    quiet_zone_px defaults to one bit cell; ArUco needs some white around the black border.
    """
    try:
        dictionary = aruco_dictionary(dictionary_name)
    except ValueError as exc:
        raise MarkerError(str(exc)) from None
    n = dictionary_size(dictionary_name)
    if not 0 <= int(marker_id) < n:
        raise MarkerError(f"marker id {marker_id} is not in {dictionary_name} (ids 0..{n - 1})")
    cells = int(dictionary.markerSize) + 2 * int(border_bits)
    if border_bits < 1:
        raise MarkerError(f"border_bits must be >= 1, not {border_bits}")
    if size_px < cells * 4:
        raise MarkerError(f"size_px {size_px} too small for {cells} cells (at least {cells * 4} px)")
    # A whole number of pixels per cell keeps every bit edge sharp when printed.
    cell = int(size_px) // cells
    side = cell * cells
    if side != size_px:
        log.info("marker side rounded from %d to %d px (%d px per cell)", size_px, side, cell)
    marker = cv2.aruco.generateImageMarker(dictionary, int(marker_id), side, borderBits=int(border_bits))
    q = cell if quiet_zone_px is None else int(quiet_zone_px)
    return cv2.copyMakeBorder(marker, q, q, q, q, cv2.BORDER_CONSTANT, value=255)


def _write_png(path: pathlib.Path, image: np.ndarray) -> None:
    ok, data = cv2.imencode(".png", image)
    if not ok:
        raise MarkerError(f"{path}: PNG encoding failed")
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_bytes(data.tobytes())
        os.replace(tmp, path)
    except OSError as exc:
        raise MarkerError(f"{path}: cannot write ({exc.strerror})") from None


def write_marker_png(path: str | os.PathLike, dictionary_name: str, marker_id: int, size_px: int = 800,
                     border_bits: int = 1, quiet_zone_px: int | None = None) -> pathlib.Path:
    """Write a printable marker PNG; returns the path. Print it so the black square has the
    target's side_m (the white margin is not part of side_m)."""
    path = pathlib.Path(path)
    _write_png(path, marker_image(dictionary_name, marker_id, size_px, border_bits, quiet_zone_px))
    return path


def board_image(board: BoardSpec, width_px: int, margin_px: int | None = None) -> np.ndarray:
    """Grey uint8 image of a ChArUco board, width_px wide plus a white margin."""
    if width_px < 50 * board.squares_x // 5:
        raise MarkerError(f"width_px {width_px} too small for a {board.squares_x}x{board.squares_y} board")
    square = int(width_px) // board.squares_x
    margin = square // 2 if margin_px is None else int(margin_px)
    size = (square * board.squares_x + 2 * margin, square * board.squares_y + 2 * margin)
    return board.cv_board().generateImage(size, marginSize=margin, borderBits=1)


def write_board_png(path: str | os.PathLike, board: BoardSpec, width_px: int = 1200) -> pathlib.Path:
    """Write a printable ChArUco board PNG (for `gleam-node calibrate` or a board target)."""
    path = pathlib.Path(path)
    _write_png(path, board_image(board, width_px))
    return path
