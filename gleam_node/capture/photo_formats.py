"""The photo formats people have beyond what OpenCV decodes: camera RAW and HEIC, and damaged JPEGs.

- **Camera RAW** (DNG, CR2, CR3, NEF, ARW, RAF, ORF, RW2, PEF, SRW) through ``rawpy`` (LibRaw),
  the ``raw`` extra: demosaiced, the camera's white balance, *linear* (gamma 1, no auto
  brightening, no tone curve), 16 bits, so one RAW shot keeps a range an 8-bit JPEG needs a
  bracket for. The image comes back as float32 BGR in [0, 1] (1 = the sensor's white level) with a
  mask of the pixels at it (clipped on the sensor); its exposure is read from the EXIF like a
  JPEG's (``gleam_node.capture.exif``).
- **HEIC/HEIF** (the iPhone default) through ``pillow-heif``, the ``heif`` extra: 8-bit sRGB (or
  16-bit for 10/12-bit files), BGR as OpenCV gives a JPEG.
- **JPEG**: libjpeg decodes a damaged file to a picture (grey where the data broke) and only says
  so on the process's stderr. ``imread_jpeg`` listens there while it decodes and turns those
  warnings into an error naming the file.

Each reader raises ``PhotoFormatError`` (one line naming the file, and the extra to install when the
package is missing); ``gleam_node.capture.camera.read_image`` turns it into a CameraError.
"""

from __future__ import annotations

import contextlib
import os
import pathlib
import tempfile
import threading

import cv2
import numpy as np

RAW_SUFFIXES = frozenset({".dng", ".cr2", ".cr3", ".nef", ".arw", ".raf", ".orf", ".rw2", ".pef", ".srw"})
HEIF_SUFFIXES = frozenset({".heic", ".heif", ".hif"})
JPEG_SUFFIXES = frozenset({".jpg", ".jpeg", ".jpe"})
RAW_SATURATED_FRACTION = 0.999  # of the white level: a RAW pixel this bright was clipped on the sensor
# What libjpeg says (on stderr) about data it could not decode (jerror.h's warning texts).
_JPEG_DAMAGE = (
    "Corrupt JPEG data",
    "Premature end of JPEG file",
    "Invalid JPEG file",
    "Bogus ",
    "Unsupported marker",
    "Huffman table",
    "JPEG datastream contains no image",
)


class PhotoFormatError(ValueError):
    """A photo that cannot be decoded (damaged, or its format's package missing); one line."""


def _need(module: str, extra: str, path: pathlib.Path):
    try:
        return __import__(module)
    except ImportError:
        raise PhotoFormatError(
            f"{path}: reading {path.suffix} files needs the '{module}' package "
            f"(python3 -m pip install 'gleam[{extra}]')"
        ) from None


def read_raw(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """(image (H, W, 3) float32 linear BGR in [0, 1], saturated (H, W) bool) of a camera RAW file."""
    path = pathlib.Path(path)
    rawpy = _need("rawpy", "raw", path)
    try:
        with rawpy.imread(str(path)) as raw:
            rgb = raw.postprocess(gamma=(1, 1), no_auto_bright=True, output_bps=16, use_camera_wb=True, user_flip=None)
    except (rawpy.LibRawError, OSError, ValueError) as exc:
        raise PhotoFormatError(f"{path}: cannot decode the RAW file ({type(exc).__name__}: {exc})") from None
    saturated = rgb.max(axis=2) >= int(RAW_SATURATED_FRACTION * 65535)
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR).astype(np.float32) * np.float32(1.0 / 65535.0)
    return bgr, saturated


def read_heif(path: str | os.PathLike) -> np.ndarray:
    """Image (H, W, 3) BGR, uint8 (or uint16 for 10/12-bit files) of a HEIC/HEIF file."""
    path = pathlib.Path(path)
    pillow_heif = _need("pillow_heif", "heif", path)
    try:
        heif = pillow_heif.open_heif(str(path), convert_hdr_to_8bit=False)
        img = np.asarray(heif)
    except (ValueError, OSError, RuntimeError) as exc:
        raise PhotoFormatError(f"{path}: cannot decode the HEIF file ({exc})") from None
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[..., :3]
    if img.dtype == np.uint16 and heif.bit_depth < 16:
        img = img << np.uint16(16 - heif.bit_depth)  # 10/12-bit values at the top of 16 bits
    return cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2BGR) if img.ndim == 3 else img


_STDERR_LOCK = threading.Lock()


@contextlib.contextmanager
def _captured_stderr():
    """What C code writes to file descriptor 2 meanwhile (the yielded list gets it on exit)."""
    lines: list[str] = []
    with _STDERR_LOCK, tempfile.TemporaryFile(mode="w+b") as sink:
        try:
            saved = os.dup(2)
        except OSError:  # no stderr at all: nothing to listen to
            yield lines
            return
        try:
            os.dup2(sink.fileno(), 2)
            yield lines
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            lines.extend(sink.read().decode("utf-8", "replace").splitlines())


def imread_jpeg(path: str | os.PathLike) -> np.ndarray | None:
    """cv2.imread(IMREAD_UNCHANGED) of a JPEG, PhotoFormatError when libjpeg reports damaged data."""
    path = pathlib.Path(path)
    with _captured_stderr() as said:
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    damage = [line for line in said if any(key in line for key in _JPEG_DAMAGE)]
    if damage:
        raise PhotoFormatError(f"{path}: the file is damaged (libjpeg: {damage[0].strip()})")
    for line in said:  # anything else OpenCV said is passed on, not swallowed
        os.write(2, (line + "\n").encode())
    return img
