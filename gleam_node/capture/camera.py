"""Camera sources: webcams, streams, video files, images, image folders/globs and the synthetic scene.

``open_camera(spec)`` picks the source from the spec; ``source.read()`` blocks until the next frame
(run it in a thread), returns None at the end of a finite source and raises CameraError for frames
that cannot be decoded. Live sources (webcams, URLs) run a grabber thread that keeps only the newest
frame, so when processing falls behind the newest frame wins; if a live camera disconnects, read()
raises CameraDisconnected (a CameraError) while the grabber reopens it, and a later read() goes on.

``synthetic[:k=v,...]`` renders gleam_node.synthetic's chrome-ball scene; options (units in the
names): azimuth_deg, elevation_deg (<= ~55 keeps the marker visible), distance_m, width, height,
fov_deg, fps (0 = unpaced), jitter_deg (hand-held shake), exposure, exposures (a cycle, "1:0.25:0.0625"
or "exposures=1,0.25,0.0625"), gain (per-channel colour gain "r:g:b"), noise, ldr (1 = 8-bit sRGB like
a webcam, 0 = linear HDR, the default), env=PATH (an environment file via gleam_node.mapping.envmaps,
its +y turned to the scene's up), lamp_off_s, seed, orbit_deg_per_s, epoch_s (unix time of scene
time 0, shared by the nodes of one demo), target=FILE (draw that target file's marker and sphere or
mesh; ``gleam-node run --target FILE`` passes its own). Its source has ``.scene`` (ground truth) and its frames
carry ``truth``.

Frames are linear RGB float32: 8-bit (and 16-bit) images are sRGB and are linearised through a lookup
table, with a mask of saturated pixels; Radiance .hdr and OpenEXR
stay linear HDR.

Exposure (``Frame.exposure``), on one scale for every source (1 = EV100 10, e.g. 1/64 s at f/4,
ISO 100; gleam_node.capture.exif.relative_exposure): image files from their EXIF (ExposureTime x
ISO/100 / FNumber^2 x 2^10); webcams only under manual exposure (``exposure=`` to open_camera, or
``set_exposure`` on the source: auto-exposure is switched off and the driver's value, as seconds at
f/2 ISO 100, is the frame's exposure); the synthetic camera's ``exposure`` is on this scale by
definition (pixel = scene radiance x exposure); video files and webcams on auto-exposure: unknown
(None).
"""

from __future__ import annotations

import importlib
import glob as globlib
import logging
import os
import pathlib
import threading
import time

import cv2
import numpy as np

from gleam_node.capture.exr import ExrError, imread_unchanged
from gleam_node.capture.photo_formats import (
    HEIF_SUFFIXES,
    JPEG_SUFFIXES,
    RAW_SUFFIXES,
    PhotoFormatError,
    imread_jpeg,
    read_heif,
    read_raw,
)
from gleam_node.capture.frame import CameraDisconnected, CameraError, CameraSource, Frame, frame_from_decoded

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (
    frozenset(
        {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".hdr", ".pic", ".exr", ".pfm", ".ppm", ".pgm"}
    )
    | RAW_SUFFIXES
    | HEIF_SUFFIXES
)
HDR_SUFFIXES = frozenset({".hdr", ".pic", ".exr", ".pfm"})
LIVE_FRAME_TIMEOUT_S = 5.0
RECONNECT_INTERVAL_S = 1.0

# Sources named by a scheme ("synthetic:k=v,...") and the function that opens each, imported only
# when used: a registry rather than an import of every special source into this general module.
SOURCE_OPENERS = {"synthetic": "gleam_node.synthetic.scene:open_synthetic"}


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Decode an image file (BGR, any depth) or raise CameraError naming it."""
    return decode_image(path)[0]


def decode_image(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None]:
    """(image BGR of any depth, saturated mask (H, W) bool or None) of an image file, or CameraError
    naming it. Camera RAW decodes linear (float32, 1 = the sensor's white level, with the pixels
    clipped on the sensor), HEIC like a JPEG; a damaged JPEG is an error, not a grey picture
    (gleam_node.capture.photo_formats)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise CameraError(f"{path}: no such file")
    suffix = path.suffix.lower()
    saturated = None
    try:
        if suffix in RAW_SUFFIXES:
            img, saturated = read_raw(path)
        elif suffix in HEIF_SUFFIXES:
            img = read_heif(path)
        elif suffix in JPEG_SUFFIXES:
            img = imread_jpeg(path)
        else:
            img = imread_unchanged(path)
    except (ExrError, PhotoFormatError) as exc:
        raise CameraError(str(exc)) from exc
    if img is None:
        raise CameraError(f"{path}: cannot decode image")
    return img, saturated


def _quiet_ffmpeg() -> None:
    # FFmpeg prints its own lines on stderr (e.g. "Connection refused") next to our one-line error;
    # keep them for --log-level DEBUG only. Read by OpenCV when a capture opens.
    if not log.isEnabledFor(logging.DEBUG):
        os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")


def _resize(img: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    if size is None or (img.shape[1], img.shape[0]) == tuple(size):
        return img
    return cv2.resize(img, tuple(int(v) for v in size), interpolation=cv2.INTER_AREA)


def _exif_exposure(path: pathlib.Path) -> float | None:
    from gleam_node.capture.exif import ExifError, read_exif

    try:
        return read_exif(path).relative_exposure
    except ExifError:
        return None


# Webcams say nothing of aperture or gain: taken as f/2 (typical of webcam lenses) at ISO 100.
WEBCAM_F_NUMBER = 2.0


def driver_exposure_to_relative(value: float) -> float:
    """A webcam driver's CAP_PROP_EXPOSURE value as an exposure on the photos' scale.

    V4L2 (Linux) reports exposure_time_absolute in 100 us units (> 0, linear); DirectShow and
    MSMF (Windows) report log2 of seconds (<= 0). Either is turned into seconds and then onto the
    scale of gleam_node.capture.exif.relative_exposure (1 = EV100 10) at WEBCAM_F_NUMBER, ISO 100,
    so webcams, photos and the synthetic camera agree.
    """
    from gleam_node.capture.exif import relative_exposure

    value = float(value)
    seconds = 2.0**value if value <= 0 else value * 1e-4
    return relative_exposure(seconds, None, WEBCAM_F_NUMBER)


class ImageFilesSource(CameraSource):
    """A list of image files, one frame each, then None."""

    def __init__(
        self,
        paths: list[pathlib.Path],
        name: str,
        size: tuple[int, int] | None = None,
        first_image: tuple[np.ndarray, np.ndarray | None] | None = None,
        linear: bool = True,
    ) -> None:
        self.paths, self.name, self.size = paths, name, size
        self.linear = linear  # False: 8-bit frames linearised on demand (frame.linear_region)
        self._next = 0
        self._first = first_image  # the first file, already decoded (open_camera checks it): not read twice

    def read(self) -> Frame | None:
        if self._next >= len(self.paths):
            return None
        path = self.paths[self._next]
        index = self._next
        self._next += 1
        decoded, self._first = self._first, None
        img, saturated = decoded if decoded is not None and index == 0 else decode_image(path)
        if self.size is not None and saturated is not None:
            saturated = _resize(saturated.astype(np.uint8), self.size) > 0
        img = _resize(img, self.size)
        del decoded  # the file's decode is the frame's from here on (converted in place)
        return frame_from_decoded(
            img,
            capture_time_s=time.time(),
            index=index,
            name=str(path),
            exposure=_exif_exposure(path),
            saturated=saturated,
            owned=True,
            linear=self.linear,
        )


class VideoFileSource(CameraSource):
    """A video file decoded in order (every frame; a file never drops frames), then None."""

    def __init__(self, path: str, size: tuple[int, int] | None = None) -> None:
        self.name, self.size = path, size
        _quiet_ffmpeg()
        self._cap = cv2.VideoCapture(path)
        if not self._cap.isOpened():
            raise CameraError(f"{path}: cannot open video")
        self._index = 0
        self._first = self._cap.read()
        if not self._first[0]:
            self._cap.release()
            raise CameraError(f"{path}: cannot decode the first video frame")

    def read(self) -> Frame | None:
        if self._first is not None:
            ok, img = self._first
            self._first = None
        else:
            ok, img = self._cap.read()
        if not ok:
            return None
        frame = frame_from_decoded(
            _resize(img, self.size), capture_time_s=time.time(), index=self._index, name=self.name
        )
        self._index += 1
        return frame

    def close(self) -> None:
        self._cap.release()


class LiveSource(CameraSource):
    """A webcam or stream URL with a grabber thread that keeps only the newest frame."""

    is_live = True

    def __init__(
        self,
        target: int | str,
        size: tuple[int, int] | None = None,
        fps: float | None = None,
        *,
        frame_timeout_s: float = LIVE_FRAME_TIMEOUT_S,
        exposure: float | None = None,
    ) -> None:
        self.target, self.size, self.fps = target, size, fps
        self._exposure_setting = exposure  # driver units; None = auto-exposure (unknown)
        self._pending_exposure: float | None = None
        self._exposure: float | None = None  # relative exposure of frames grabbed from now on
        self._settle_frames = 0
        self.name = f"camera {target}" if isinstance(target, int) else str(target)
        self.frame_timeout_s = frame_timeout_s
        self._cond = threading.Condition()
        self._latest: tuple[np.ndarray, float, int, float | None] | None = None
        self._grabbed = 0
        self._returned = -1
        self._connected = False
        self._stop = threading.Event()
        self.dropped_frames = 0
        self.reconnects = 0
        _quiet_ffmpeg()
        cap = self._open()
        if cap is None:
            raise CameraError(f"{self.name}: cannot open camera/stream")
        self._thread = threading.Thread(target=self._grab_loop, args=(cap,), name=f"grab-{self.name}", daemon=True)
        self._thread.start()

    def _open(self):
        cap = cv2.VideoCapture(self.target)
        if not cap.isOpened():
            cap.release()
            return None
        if self.size is not None:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, int(self.size[0]))
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, int(self.size[1]))
        if self.fps:
            cap.set(cv2.CAP_PROP_FPS, float(self.fps))
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # newest frame wins, also inside the driver if it can
        if self._exposure_setting is not None:
            self._apply_exposure(cap, self._exposure_setting)
        return cap

    def _apply_exposure(self, cap, value: float) -> None:
        # Manual exposure: V4L2 takes 1 for "manual" in CAP_PROP_AUTO_EXPOSURE, DirectShow 0.25.
        if not cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1) and not cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 0.25):
            log.warning("%s: the driver refused manual exposure; frames keep an unknown exposure", self.name)
            return
        cap.set(cv2.CAP_PROP_EXPOSURE, float(value))
        got = cap.get(cv2.CAP_PROP_EXPOSURE)
        with self._cond:
            self._exposure = driver_exposure_to_relative(got if got else value)
            self._settle_frames = 2  # frames already in flight were exposed with the old value

    def set_exposure(self, value: float) -> float:
        """Manual exposure in the driver's units for the next frames; returns the relative exposure."""
        # Applied by the grabber thread before its next read (a capture is not safe across threads).
        with self._cond:
            self._exposure_setting = self._pending_exposure = float(value)
        return driver_exposure_to_relative(value)

    def _grab_loop(self, cap) -> None:
        while not self._stop.is_set():
            if cap is None:
                if self._stop.wait(RECONNECT_INTERVAL_S):
                    break
                cap = self._open()
                if cap is not None:
                    self.reconnects += 1
                    log.info("%s: reopened", self.name)
                continue
            if self._pending_exposure is not None:
                with self._cond:
                    value, self._pending_exposure = self._pending_exposure, None
                self._apply_exposure(cap, value)
            ok, img = cap.read()
            if not ok or img is None:
                log.warning("%s: no frame (disconnected?); reopening", self.name)
                cap.release()
                cap = None
                with self._cond:
                    self._connected = False
                    self._cond.notify_all()
                continue
            with self._cond:
                if self._settle_frames > 0:
                    self._settle_frames -= 1
                    continue
                if self._latest is not None and self._latest[2] > self._returned:
                    self.dropped_frames += 1
                self._grabbed += 1
                self._latest = (img, time.time(), self._grabbed, self._exposure)
                self._connected = True
                self._cond.notify_all()
        if cap is not None:
            cap.release()

    def read(self) -> Frame | None:
        deadline = time.monotonic() + self.frame_timeout_s
        with self._cond:
            while not self._stop.is_set() and (self._latest is None or self._latest[2] <= self._returned):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise CameraDisconnected(f"{self.name}: no frame for {self.frame_timeout_s:.0f} s; reconnecting")
                self._cond.wait(remaining)
            if self._stop.is_set():
                raise CameraError(f"{self.name}: closed")
            img, stamp, seq, exposure = self._latest
            self._returned = seq
        return frame_from_decoded(
            _resize(img, self.size), capture_time_s=stamp, index=seq - 1, name=self.name, exposure=exposure
        )

    def close(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        # Bounded: a driver's read can block for long (a stream gone silent); the grabber is a daemon
        # thread that releases its capture when that read returns, and a stopping node must not wait.
        self._thread.join(timeout=1.0)


def _image_paths(folder: pathlib.Path) -> list[pathlib.Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())


def open_camera(
    spec: str,
    *,
    size: tuple[int, int] | None = None,
    fps: float | None = None,
    target_path: str | os.PathLike | None = None,
    exposure: float | None = None,
    linear_frames: bool = True,
) -> CameraSource:
    """Open a camera source from its spec (see module docstring); CameraError if it cannot be opened.

    spec: "0" (webcam index), "rtsp://..."/"http://..." (stream), a video file, an image file
    (.png/.jpg/.hdr/...), a folder of images, a glob ("shots/*.jpg"), or "synthetic[:k=v,...]".
    size: (width, height) to request (webcams) or resize to (files). fps: request (webcams/synthetic).
    target_path: the node's target file, for sources that draw their target (synthetic); others ignore it.
    exposure: webcams: manual exposure in the driver's units (auto-exposure off); synthetic: its
    exposure; ignored for files (their EXIF says). linear_frames: False gives a single image file's
    8-bit frame an image linearised on demand (``frame.linear_region``; a still photo's one-shot).
    """
    spec = str(spec).strip()
    if not spec:
        raise CameraError("--camera: empty source")
    scheme = spec.split(":", 1)[0]
    if scheme in SOURCE_OPENERS:
        module_name, func_name = SOURCE_OPENERS[scheme].split(":")
        opener = getattr(importlib.import_module(module_name), func_name)
        source = opener(spec, size=size, fps=fps, target_path=target_path)
        if exposure is not None and getattr(getattr(source, "config", None), "exposures", None):
            source.close()
            raise CameraError(
                f"{spec}: exposure {exposure:g} would override its exposures= cycle; give one or the other"
            )
        if exposure is not None and hasattr(source, "set_exposure"):
            source.set_exposure(exposure)
        return source
    if spec.isdigit():
        return LiveSource(int(spec), size, fps, exposure=exposure)
    if "://" in spec:
        return LiveSource(spec, size, fps, exposure=exposure)
    path = pathlib.Path(spec).expanduser()
    if path.is_dir():
        paths = _image_paths(path)
        if not paths:
            raise CameraError(f"{path}: folder contains no images ({', '.join(sorted(IMAGE_SUFFIXES))})")
        return ImageFilesSource(paths, str(path), size)
    if any(ch in spec for ch in "*?["):
        paths = sorted(pathlib.Path(p) for p in globlib.glob(os.path.expanduser(spec)) if pathlib.Path(p).is_file())
        if not paths:
            raise CameraError(f"{spec}: no files match")
        return ImageFilesSource(paths, spec, size)
    if not path.exists():
        raise CameraError(f"{path}: no such file, folder or camera")
    if path.suffix.lower() in IMAGE_SUFFIXES:
        first = decode_image(path)  # fail at open time, not at the first read
        return ImageFilesSource([path], str(path), size, first_image=first, linear=linear_frames)
    return VideoFileSource(str(path), size)
