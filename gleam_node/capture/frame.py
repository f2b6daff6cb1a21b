"""Frames and camera sources: what every source (files, webcams, the synthetic scene) hands to the pipeline.

Frames are linear RGB float32: 8-bit (and 16-bit) images are sRGB and are linearised through a lookup
table, with a mask of saturated pixels; Radiance .hdr and OpenEXR stay linear HDR.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from gleam_node.capture.colour import srgb_to_linear
from gleam_node.capture.intrinsics import Intrinsics

SATURATED_LEVEL_8BIT = 250  # JPEG ringing keeps clipped highlights a few levels below 255


class CameraError(Exception):
    """A source that cannot be opened or a frame that cannot be decoded (one-line message)."""


class CameraDisconnected(CameraError):
    """A live camera stopped delivering frames; it is being reopened, call read() again."""


@dataclass(frozen=True, eq=False)
class Frame:
    """One camera frame.

    image: (H, W, 3) float32 linear RGB. saturated: (H, W) bool for integer input (else None).
    gray: (H, W) uint8 display-referred grey for marker detection (8-bit input only, else None).
    truth: synthetic frames only: {"rvec", "tvec", "time_s", "exposure", "camera_position_m"}.
    exposure: relative exposure (time x gain, any fixed unit) the image was taken with, so that
    ``image / exposure`` is radiance on one scale for every frame of a source; None = unknown (the
    sampler then takes it as 1 and the runtime says so). levels: (H, W, 3) uint8 RGB code values of
    8-bit input (brackets weight pixels by them, a camera response re-linearises them), else None.
    """

    image: np.ndarray
    capture_time_s: float
    index: int
    is_hdr: bool
    saturated: np.ndarray | None = None
    truth: dict | None = None
    gray: np.ndarray | None = None
    exposure: float | None = None
    levels: np.ndarray | None = None


def _srgb_to_linear(levels: int) -> np.ndarray:
    x = np.arange(levels, dtype=np.float64) / (levels - 1)
    return srgb_to_linear(x).astype(np.float32)


_SRGB8_TO_LINEAR = _srgb_to_linear(256)


@functools.cache
def _srgb16_lut() -> np.ndarray:
    return _srgb_to_linear(65536)


def srgb8_to_linear(image_u8: np.ndarray) -> np.ndarray:
    """Linear float32 (same shape) of 8-bit sRGB values."""
    return cv2.LUT(np.ascontiguousarray(image_u8), _SRGB8_TO_LINEAR)


def _saturation_mask(image_u8: np.ndarray) -> np.ndarray:
    """(H, W) bool: a channel at SATURATED_LEVEL_8BIT or above. One pass (cv2.inRange marks the
    pixels whose channels are all below it, 255) and no copies of the channels; 2x faster."""
    below = cv2.inRange(image_u8, (0, 0, 0), (SATURATED_LEVEL_8BIT - 1,) * 3)
    return np.equal(below, 0, out=below.view(np.bool_))  # in place: 0/255 -> True/False


def frame_from_bgr8(
    bgr: np.ndarray,
    *,
    capture_time_s: float,
    index: int,
    truth: dict | None = None,
    exposure: float | None = None,
    linear: bool = True,
) -> Frame:
    """A Frame from an 8-bit BGR image (as OpenCV decodes it); ``linear`` as in frame_from_rgb8."""
    return frame_from_rgb8(
        cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB),
        capture_time_s=capture_time_s,
        index=index,
        truth=truth,
        exposure=exposure,
        linear=linear,
    )


def deferred_image(shape: tuple[int, ...]) -> np.ndarray:
    """The ``image`` of a frame linearised on demand (``frame_from_rgb8(linear=False)``): a read-only
    NaN of the frame's shape that takes no memory, so that any reader that should have called
    ``linear_region`` gets NaN (and composition refuses it) rather than a plausible picture."""
    return np.broadcast_to(_NAN32, tuple(shape))


_NAN32 = np.full((1, 1, 1), np.nan, np.float32)
_NAN32.setflags(write=False)


def is_deferred(frame: Frame) -> bool:
    """Whether ``frame.image`` is ``deferred_image``'s placeholder (read regions by ``linear_region``)."""
    return frame.levels is not None and frame.image.strides == (0, 0, 0) and frame.image.size > 1


def linear_region(frame: Frame, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
    """Linear float32 RGB of ``frame``'s rows y0:y1, columns x0:x1 (a new array): from its image,
    or for a frame linearised on demand from its 8-bit levels (the same values: one table)."""
    if is_deferred(frame):
        return srgb8_to_linear(frame.levels[y0:y1, x0:x1])
    return np.array(frame.image[y0:y1, x0:x1])


def frame_from_rgb8(
    rgb: np.ndarray,
    *,
    capture_time_s: float,
    index: int,
    truth: dict | None = None,
    exposure: float | None = None,
    linear: bool = True,
) -> Frame:
    """A Frame from an 8-bit RGB image. ``linear=False``: its image is linearised on demand
    (``linear_region``), not here: a still photo's one-shot reads only the ball's region of it, and
    the whole photo's float32 RGB is 12 bytes a pixel (216 MB and 0.1-0.5 s at 18 MP)."""
    rgb = np.ascontiguousarray(rgb)
    return Frame(
        image=srgb8_to_linear(rgb) if linear else deferred_image(rgb.shape),
        capture_time_s=capture_time_s,
        index=index,
        is_hdr=False,
        saturated=_saturation_mask(rgb),
        truth=truth,
        gray=cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY),
        exposure=exposure,
        levels=rgb,
    )


def frame_from_decoded(
    img: np.ndarray,
    *,
    capture_time_s: float,
    index: int,
    name: str,
    exposure: float | None = None,
    saturated: np.ndarray | None = None,
    owned: bool = False,
    linear: bool = True,
) -> Frame:
    """A Frame from whatever cv2.imread(IMREAD_UNCHANGED) returned (BGR order, any depth).

    exposure: the frame's relative exposure if known; float (HDR) images without one are radiance
    already (exposure 1). saturated: for float images that clipped (camera RAW), the clipped pixels.
    owned: ``img`` is the caller's to give away: 8-bit BGR becomes the frame's RGB levels in place
    (a photo file's decode: no second copy of it at the memory peak). linear: False linearises an
    8-bit image on demand (``frame_from_rgb8``); other depths are linear at once.
    """
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    elif img.shape[2] == 4:
        img = img[..., :3]
    elif img.shape[2] != 3:
        raise CameraError(f"{name}: unsupported channel count {img.shape[2]}")
    img = np.ascontiguousarray(img)
    if img.dtype == np.uint8:
        # In place, no second copy at the peak, where the float32 RGB is made now; a frame linearised on
        # demand peaks later and lower, and cv2 converts to a new array ~4x faster (75 ms at 18 MP).
        if owned and img.flags.writeable and linear:
            return frame_from_rgb8(
                cv2.cvtColor(img, cv2.COLOR_BGR2RGB, dst=img),
                capture_time_s=capture_time_s,
                index=index,
                exposure=exposure,
                linear=linear,
            )
        return frame_from_bgr8(img, capture_time_s=capture_time_s, index=index, exposure=exposure, linear=linear)
    if img.dtype == np.uint16:
        lut = _srgb16_lut()
        rgb = lut[img[..., ::-1]]
        sat = img.max(axis=2) >= int(65535 * SATURATED_LEVEL_8BIT / 255)
        return Frame(
            image=rgb, capture_time_s=capture_time_s, index=index, is_hdr=False, saturated=sat, exposure=exposure
        )
    if img.dtype in (np.float32, np.float64, np.float16):
        rgb = cv2.cvtColor(img.astype(np.float32), cv2.COLOR_BGR2RGB)
        if not np.all(np.isfinite(rgb)):
            rgb = np.nan_to_num(rgb, nan=0.0, posinf=0.0, neginf=0.0)
        return Frame(
            image=np.maximum(rgb, 0.0),
            capture_time_s=capture_time_s,
            index=index,
            is_hdr=True,
            exposure=1.0 if exposure is None else exposure,
            saturated=saturated,
        )
    raise CameraError(f"{name}: unsupported pixel type {img.dtype}")


class CameraSource:
    """Base class; see the module docstring."""

    is_live: bool = False
    name: str = ""

    def read(self) -> Frame | None:
        raise NotImplementedError

    def close(self) -> None:
        pass

    def default_intrinsics(self) -> Intrinsics | None:
        return None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
