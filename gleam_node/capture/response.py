"""Camera response: the curve from 8-bit code values to linear exposure, recovered, saved and applied.

Camera JPEG curves are often not sRGB (a 4x exposure step can read as 6-9x after sRGB decoding),
and brackets and exposure normalisation are only as right as the linearisation under them.
``recover_response(frames)`` recovers the inverse response from a bracket of a static scene with
OpenCV's photo module (``CalibrateDebevec``, Debevec & Malik 1997, or ``CalibrateRobertson``);
``save_response``/``load_response`` write and read it as JSON; a source's frames are linearised with
it by ``Response.linearise`` (``gleam-node run --response FILE``). Without one, sRGB stays the
default.

A response is known only up to one scale per channel (a bracket shows ratios, never absolute
values), so a recovered curve is scaled per channel to agree with sRGB over the mid levels
(``MID_LEVELS``): maps made with it stay on the scale the sRGB default gives. It is made
non-decreasing (levels that too few pixels reached are noisy, and a camera's curve never falls).

File (JSON): ``{"format": "gleam-camera-response", "version": 1, "channels": "RGB", "method": ...,
"linear": [[r, g, b], ... 256 rows]}``, row i the linear value of code value i.
"""

from __future__ import annotations

import json
import logging
import math
import os
import pathlib
from collections.abc import Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np

from gleam_node.capture.colour import srgb_to_linear
from gleam_node.capture.frame import Frame

log = logging.getLogger(__name__)

FORMAT = "gleam-camera-response"
VERSION = 1
MID_LEVELS = (64, 192)  # code values over which a recovered curve is scaled to sRGB
METHODS = ("debevec", "robertson")


class ResponseError(ValueError):
    """A response file or bracket that cannot be used (one-line message naming it)."""


@dataclass(frozen=True, eq=False)
class Response:
    """Linear value (256, 3) float32 of each 8-bit code value per RGB channel."""

    linear: np.ndarray
    method: str = "srgb"

    def __post_init__(self) -> None:
        lut = np.asarray(self.linear, dtype=np.float32)
        if lut.shape != (256, 3):
            raise ResponseError(f"camera response: expected 256 rows of 3 values, got shape {lut.shape}")
        if not np.all(np.isfinite(lut)) or np.any(lut < 0):
            raise ResponseError("camera response: values must be finite and >= 0")
        object.__setattr__(self, "linear", lut)

    def linearise(self, levels_rgb: np.ndarray) -> np.ndarray:
        """Linear float32 (H, W, 3) of 8-bit RGB code values (H, W, 3)."""
        planes = [cv2.LUT(np.ascontiguousarray(levels_rgb[..., c]), self.linear[:, c]) for c in range(3)]
        return np.stack(planes, axis=-1)

    def apply(self, frame: Frame) -> Frame:
        """The frame re-linearised with this response (frames without 8-bit levels unchanged)."""
        if frame.levels is None:
            return frame
        return replace(frame, image=self.linearise(frame.levels))


def srgb_response() -> Response:
    x = np.arange(256, dtype=np.float64) / 255.0
    return Response(np.repeat(srgb_to_linear(x)[:, None], 3, axis=1), method="srgb")


def _normalise(curve: np.ndarray) -> np.ndarray:
    """Per channel: non-decreasing, zero at level 0 kept, scaled to sRGB over MID_LEVELS (log mean)."""
    curve = np.maximum.accumulate(np.maximum(np.asarray(curve, dtype=np.float64), 0.0), axis=0)
    lo, hi = MID_LEVELS
    srgb = srgb_to_linear(np.arange(256, dtype=np.float64) / 255.0)[lo:hi, None]
    mid = np.maximum(curve[lo:hi], 1e-12)
    scale = np.exp(np.mean(np.log(srgb) - np.log(mid), axis=0))
    return curve * scale[None, :]


def recover_response(
    images_rgb8: Sequence[np.ndarray],
    exposures: Sequence[float],
    *,
    method: str = "debevec",
    samples: int = 200,
    smoothness: float = 10.0,
) -> Response:
    """The camera response from 8-bit RGB images (H, W, 3) of one static view at known exposures."""
    if method not in METHODS:
        raise ResponseError(f"response method {method!r}: use one of {', '.join(METHODS)}")
    if len(images_rgb8) < 2 or len(images_rgb8) != len(exposures):
        raise ResponseError(
            f"response: need >= 2 images with one exposure each, got {len(images_rgb8)} images "
            f"and {len(exposures)} exposures"
        )
    shape = images_rgb8[0].shape
    for k, img in enumerate(images_rgb8):
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise ResponseError(f"response: image {k + 1} is not 8-bit RGB")
        if img.shape != shape:
            raise ResponseError(
                f"response: image {k + 1} is {img.shape[1]}x{img.shape[0]}, the first "
                f"{shape[1]}x{shape[0]} (a bracket is one view)"
            )
    times = np.asarray(exposures, dtype=np.float32)
    if not np.all(np.isfinite(times)) or np.any(times <= 0):
        raise ResponseError("response: every exposure must be a number > 0")
    if np.unique(np.round(np.log2(times), 2)).size < 2:
        raise ResponseError("response: the images must have at least two different exposures")
    imgs = [np.ascontiguousarray(i) for i in images_rgb8]
    if method == "debevec":
        calib = cv2.createCalibrateDebevec(samples=int(samples), lambda_=float(smoothness), random=False)
    else:
        calib = cv2.createCalibrateRobertson()
    curve = _fill_unseen(calib.process(imgs, times).reshape(256, 3).astype(np.float64))
    return Response(_normalise(curve).astype(np.float32), method=method)


def _fill_unseen(curve: np.ndarray) -> np.ndarray:
    """Levels no pixel of the bracket had come back non-finite (Robertson): interpolate them (in log)
    from their neighbours; too few seen mid levels means the bracket cannot define a curve."""
    out = curve.copy()
    levels = np.arange(256)
    lo, hi = MID_LEVELS
    for c in range(3):
        seen = np.isfinite(curve[:, c]) & (curve[:, c] > 0)
        if np.count_nonzero(seen[lo:hi]) < (hi - lo) // 2:
            raise ResponseError(
                "response: the bracket leaves most mid-tone levels unseen (use more varied scenes or more exposures)"
            )
        out[:, c] = np.exp(np.interp(levels, levels[seen], np.log(curve[seen, c])))
    return out


def recover_from_frames(frames: Sequence[Frame], **kwargs) -> Response:
    """recover_response on frames' 8-bit levels and exposures (ResponseError naming what is missing)."""
    for k, f in enumerate(frames):
        if f.levels is None:
            raise ResponseError(f"response: frame {k + 1} is not an 8-bit image (a response maps 8-bit code values)")
        if f.exposure is None:
            raise ResponseError(f"response: frame {k + 1} has no known exposure (EXIF ExposureTime)")
    return recover_response([f.levels for f in frames], [float(f.exposure) for f in frames], **kwargs)


def save_response(path: str | os.PathLike, response: Response) -> pathlib.Path:
    path = pathlib.Path(path)
    doc = {
        "format": FORMAT,
        "version": VERSION,
        "channels": "RGB",
        "method": response.method,
        "normalised": f"per channel to sRGB over code values {MID_LEVELS[0]}..{MID_LEVELS[1] - 1}",
        "linear": [[round(float(v), 8) for v in row] for row in response.linear],
    }
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return path


def load_response(path: str | os.PathLike) -> Response:
    """A response file written by save_response (ResponseError naming the file on anything else)."""
    path = pathlib.Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ResponseError(f"--response {path}: no such file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ResponseError(f"--response {path}: not a JSON response file ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ResponseError(f"--response {path}: not a {FORMAT} file (write one with gleam-node response)")
    if doc.get("version") != VERSION:
        raise ResponseError(f"--response {path}: version {doc.get('version')!r}, this gleam reads {VERSION}")
    try:
        lut = np.asarray(doc["linear"], dtype=np.float64)
    except (KeyError, TypeError, ValueError):
        raise ResponseError(f"--response {path}: 'linear' must be 256 rows of 3 numbers") from None
    try:
        return Response(lut, method=str(doc.get("method", "file")))
    except ResponseError as exc:
        raise ResponseError(f"--response {path}: {str(exc).removeprefix('camera response: ')}") from None


def relative_error_over(response: Response, reference: np.ndarray, levels: tuple[int, int]) -> float:
    """Max relative difference |r / ref - 1| over code values [lo, hi) after one best scale per channel
    (a response is known up to scale), for comparing a recovered curve with a known one."""
    lo, hi = levels
    r = response.linear[lo:hi].astype(np.float64)
    ref = np.asarray(reference, dtype=np.float64).reshape(256, -1)[lo:hi]
    ref = np.broadcast_to(ref, r.shape)
    scale = np.exp(np.mean(np.log(ref) - np.log(np.maximum(r, 1e-12)), axis=0))
    return float(np.max(np.abs(r * scale / ref - 1.0))) if math.isfinite(float(scale.sum())) else float("inf")
