"""Printable ArUco markers and ChArUco boards (PNG) for real rigs (`gleam-node marker`)."""

from __future__ import annotations

import logging
import os
import pathlib
from dataclasses import dataclass

import cv2
import numpy as np

from gleam_node.pose.target import BoardSpec, aruco_dictionary, dictionary_size

log = logging.getLogger(__name__)


class MarkerError(ValueError):
    """Bad marker parameters (one-line message)."""


def marker_image(
    dictionary_name: str, marker_id: int, size_px: int, border_bits: int = 1, quiet_zone_px: int | None = None
) -> np.ndarray:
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


def _write_png(path: pathlib.Path, image: np.ndarray, dpi: float | None = None) -> None:
    if dpi is None:
        ok, buf = cv2.imencode(".png", image)
        if not ok:
            raise MarkerError(f"{path}: PNG encoding failed")
        data = buf.tobytes()
    else:  # OpenCV writes no pHYs chunk; Pillow does (as pixels per metre)
        import io

        from PIL import Image

        out = io.BytesIO()
        Image.fromarray(image).save(out, format="PNG", dpi=(dpi, dpi))
        data = out.getvalue()
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    except OSError as exc:
        raise MarkerError(f"{path}: cannot write ({exc.strerror})") from None


@dataclass(frozen=True)
class MarkerPrint:
    """What was written and how to print it: the black square is side_px of the file's width_px."""

    path: pathlib.Path
    width_px: int
    side_px: int
    dpi: float | None  # in the PNG (pHYs) when a side_m was asked for

    def instructions(self, side_m: float | None = None) -> str:
        ratio = self.width_px / self.side_px
        if side_m is None:
            return (
                f"{self.path}: the black square is {self.side_px} of {self.width_px} px; print it so the "
                f"square is your target's side_m, i.e. the whole image {ratio:.3f} x side_m wide"
            )
        return (
            f"{self.path}: {self.dpi:.1f} dpi; print at 100 % (no fit to page): the black square is "
            f"{side_m * 100:g} cm, the whole image {side_m * ratio * 100:.2f} cm wide"
        )


def write_marker_png(
    path: str | os.PathLike,
    dictionary_name: str,
    marker_id: int,
    size_px: int = 800,
    border_bits: int = 1,
    quiet_zone_px: int | None = None,
    side_m: float | None = None,
) -> MarkerPrint:
    """Write a printable marker PNG. With side_m (the target's black-square edge, metres) the PNG
    carries the DPI at which the black square prints exactly that wide; the white margin is not part
    of side_m either way."""
    path = pathlib.Path(path)
    if side_m is not None and not 0.001 <= side_m <= 10.0:
        raise MarkerError(f"side_m {side_m} out of range (0.001..10 m)")
    image = marker_image(dictionary_name, marker_id, size_px, border_bits, quiet_zone_px)
    cells = int(aruco_dictionary(dictionary_name).markerSize) + 2 * int(border_bits)
    side_px = (int(size_px) // cells) * cells
    dpi = None if side_m is None else side_px / (side_m / 0.0254)
    _write_png(path, image, dpi)
    return MarkerPrint(path, int(image.shape[1]), side_px, dpi)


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
