"""Image files as cv2.IMREAD_UNCHANGED decodes them, with OpenEXR through the OpenEXR bindings.

The opencv-python wheels are built without OpenEXR, so cv2 cannot be relied on for ``.exr``.
"""

from __future__ import annotations

import os
import pathlib

import cv2
import numpy as np


class ExrError(ValueError):
    """An OpenEXR file that cannot be read or written; the message names it and why."""


def _openexr():
    try:
        import OpenEXR
    except ImportError as exc:  # pragma: no cover - a dependency of the package
        raise ExrError("reading .exr needs the OpenEXR package (python3 -m pip install OpenEXR)") from exc
    return OpenEXR


def read_exr(path: str | os.PathLike) -> np.ndarray:
    """Image (H, W, 3) float32 linear RGB of the first part of an OpenEXR file.

    Takes the ``RGB``/``RGBA`` channels (alpha dropped), or a single luminance channel ``Y``
    repeated into RGB.
    """
    openexr = _openexr()
    p = pathlib.Path(path)
    if not p.is_file():
        raise ExrError(f"{p}: no such file")
    try:
        with openexr.File(str(p)) as f:
            channels = f.channels()
            if "RGB" in channels:
                rgb = channels["RGB"].pixels
            elif "RGBA" in channels:
                rgb = channels["RGBA"].pixels[..., :3]
            elif "Y" in channels:
                rgb = np.repeat(channels["Y"].pixels[..., None], 3, axis=2)
            else:
                raise ExrError(f"{p}: no RGB, RGBA or Y channels (found {', '.join(sorted(channels)) or 'none'})")
            rgb = np.array(rgb, dtype=np.float32)
    except ExrError:
        raise
    except Exception as exc:  # the bindings raise plain RuntimeError/ValueError with a C++ message
        raise ExrError(
            f"{p}: cannot decode OpenEXR ({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})"
        ) from exc
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ExrError(f"{p}: unexpected pixel layout {rgb.shape}")
    return rgb


def write_exr(path: str | os.PathLike, rgb: np.ndarray) -> None:
    """Write an image (H, W, 3) linear RGB as a ZIP-compressed float32 OpenEXR file."""
    openexr = _openexr()
    rgb = np.ascontiguousarray(rgb, dtype=np.float32)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ExrError(f"{path}: image must be (H, W, 3), got {rgb.shape}")
    header = {"compression": openexr.ZIP_COMPRESSION, "type": openexr.scanlineimage}
    with openexr.File(header, {"RGB": rgb}) as f:
        f.write(str(path))


def imread_unchanged(path: str | os.PathLike) -> np.ndarray | None:
    """An image file decoded as cv2.IMREAD_UNCHANGED does (BGR order, any depth), or None.

    ``.exr`` goes through OpenEXR (float32; ExrError if it cannot be read), everything else
    through cv2 (None if it cannot decode it).
    """
    p = pathlib.Path(path)
    if p.suffix.lower() == ".exr":
        return np.ascontiguousarray(read_exr(p)[:, :, ::-1])
    data = np.fromfile(str(p), dtype=np.uint8)  # imdecode, unlike imread, takes any path
    return cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
