"""EXIF of still photos: exposure (for HDR merging) and focal length (for intrinsics without a file).

``read_exif(path)`` returns an ``ExifInfo`` whose fields are None when the file does not say; it
never raises for a missing or unreadable EXIF block (many PNGs and screenshots have none), only for
a file that cannot be opened at all.
"""

from __future__ import annotations

import functools
import logging
import math
import os
import pathlib
import warnings
from dataclasses import dataclass

log = logging.getLogger(__name__)

# EXIF tag numbers (CIPA DC-008). The Exif sub-IFD holds the exposure and lens tags.
_EXIF_IFD = 0x8769
_MAKE, _MODEL, _ORIENTATION = 0x010F, 0x0110, 0x0112
_EXPOSURE_TIME, _F_NUMBER, _ISO = 0x829A, 0x829D, 0x8827
_FOCAL_LENGTH, _FOCAL_35MM = 0x920A, 0xA405
_FOCAL_PLANE_X_RES, _FOCAL_PLANE_Y_RES, _FOCAL_PLANE_UNIT = 0xA20E, 0xA20F, 0xA210
_PIXEL_X, _PIXEL_Y = 0xA002, 0xA003
_MM_PER_UNIT = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}  # inch, cm, mm, um (1 = none: taken as inch)
FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)

# Sensor widths (mm) of cameras that write FocalLength without a 35 mm equivalent or a focal-plane
# resolution, by (Make, Model) as their EXIF spells them, lower case. From openMVG's
# CameraSensorSizeDatabase (sensor_database.csv, MIT licence), the phones it lists.
SENSOR_WIDTHS_MM = {
    ("apple", "iphone 4"): 4.54,
    ("apple", "iphone 4s"): 4.54,
    ("apple", "iphone 5"): 4.54,
    ("apple", "iphone 5s"): 4.89,
    ("apple", "iphone 6"): 4.89,
    ("apple", "iphone 6 plus"): 4.89,
}

# The exposure scale every source shares (frames' ``exposure``): 1 is EV100 = REFERENCE_EV100, e.g.
# 1/64 s at f/4 and ISO 100 (a bright room, an overcast shade), so typical shots land between
# ~1/32 (sunlit, EV 15) and ~16 (dim room, EV 6) and a 1/4000 s f/16 bracket shot at ~1e-3: the
# radiance pixel / exposure of anything an 8-bit bracket can measure stays far inside the wire
# format's rgb9e5 range (max 65408; seconds x ISO/100 / N^2 unscaled gave ~1e-6 and radiance ~1e6).
REFERENCE_EV100 = 10.0
_REFERENCE_SCALE = 2.0**REFERENCE_EV100


def relative_exposure(exposure_time_s: float, iso: float | None = None, f_number: float | None = None) -> float:
    """Exposure on the shared scale: t x ISO/100 / N^2 x 2^REFERENCE_EV100 = 2^(10 - EV100).

    A missing ISO counts as 100 and a missing f-number as 1, equal between shots of one bracket
    (they usually are); a node's gain against its peers absorbs the rest.
    """
    gain = (iso / 100.0) if iso else 1.0
    aperture = (1.0 / (f_number * f_number)) if f_number else 1.0
    return exposure_time_s * gain * aperture * _REFERENCE_SCALE


class ExifError(Exception):
    """A photo whose file cannot be opened to read its EXIF."""


@dataclass(frozen=True)
class ExifInfo:
    """What a photo's EXIF says; every field None where it says nothing (or nonsense)."""

    exposure_time_s: float | None = None
    f_number: float | None = None
    iso: float | None = None
    focal_length_mm: float | None = None
    focal_length_35mm_mm: float | None = None
    # Sensor pixels per millimetre on the focal plane (x, y), when the camera writes them.
    focal_plane_px_per_mm: tuple[float, float] | None = None
    # The image size the focal-plane resolution refers to (the sensor readout), when written.
    exif_image_size: tuple[int, int] | None = None
    make: str | None = None
    model: str | None = None
    orientation: int | None = None

    @property
    def relative_exposure(self) -> float | None:
        """The shot's exposure on the shared scale (module ``relative_exposure``: 1 = EV100 10), or
        None if the EXIF has no exposure time."""
        if self.exposure_time_s is None:
            return None
        return relative_exposure(self.exposure_time_s, self.iso, self.f_number)

    def focal_length_px(self, width: int, height: int) -> tuple[float, str] | None:
        """(focal length in pixels of a width x height image, how it was found) or None.

        From FocalLengthIn35mmFilm (defined on the 36x24 mm diagonal) when present, else FocalLength
        with the focal-plane resolution (the sensor's pixel pitch).
        """
        diag_px = math.hypot(width, height)
        if self.focal_length_35mm_mm:
            how = f"EXIF FocalLengthIn35mmFilm {self.focal_length_35mm_mm:g} mm"
            if self._cropped_from(width, height):
                # A crop (its shape differs from the sensor's readout): the equivalent refers to the
                # whole frame, and cropping keeps the pixel pitch.
                ew, eh = self.exif_image_size
                return self.focal_length_35mm_mm * math.hypot(ew, eh) / FULL_FRAME_DIAGONAL_MM, (
                    f"{how} of the {ew}x{eh} frame this was cropped from"
                )
            return self.focal_length_35mm_mm * diag_px / FULL_FRAME_DIAGONAL_MM, how
        if self.focal_length_mm and self.focal_plane_px_per_mm:
            px_per_mm = self.focal_plane_px_per_mm[0]
            scale = 1.0
            if self.exif_image_size and self.exif_image_size[0] > 0:
                scale = width / self.exif_image_size[0]  # the file may be a resized copy
            return self.focal_length_mm * px_per_mm * scale, (
                f"EXIF FocalLength {self.focal_length_mm:g} mm at {px_per_mm:g} px/mm on the focal plane"
            )
        sensor_mm = self.sensor_width_mm
        if self.focal_length_mm and sensor_mm:
            # The table's width is the whole sensor; a crop keeps the pitch, a resize scales it.
            full_w = self.exif_image_size[0] if self._cropped_from(width, height) else max(width, height)
            return self.focal_length_mm * full_w / sensor_mm, (
                f"EXIF FocalLength {self.focal_length_mm:g} mm on the {sensor_mm:g} mm wide sensor of a "
                f"{self.make} {self.model}"
            )
        return None

    @property
    def sensor_width_mm(self) -> float | None:
        """The sensor's width from SENSOR_WIDTHS_MM (make and model), or None."""
        if not (self.make and self.model):
            return None
        make, model = self.make.lower().strip(), self.model.lower().strip()
        if model.startswith(make + " "):
            model = model[len(make) + 1 :]
        return SENSOR_WIDTHS_MM.get((make, model))

    def _cropped_from(self, width: int, height: int) -> bool:
        """Whether a width x height image is a crop of the EXIF image size (another shape, smaller)."""
        if not self.exif_image_size:
            return False
        ew, eh = self.exif_image_size
        if ew < width or eh < height or (ew, eh) == (width, height):
            return False
        return abs(ew / eh - width / height) > 0.01 * (ew / eh)

    def focal_length_missing(self) -> str:
        """What the EXIF lacks for a focal length in pixels, in words (for an error message)."""
        if self.focal_length_mm is None:
            return "no EXIF focal length"
        camera = " ".join(v for v in (self.make, self.model) if v) or "this camera"
        return (
            f"EXIF FocalLength {self.focal_length_mm:g} mm but no FocalLengthIn35mmFilm, no focal-plane "
            f"resolution, and the sensor width of {camera} is not in gleam's table"
        )


def _number(value) -> float | None:
    if isinstance(value, (tuple, list)) and len(value) == 1:  # a TIFF directory's one-value array
        value = value[0]
    try:
        v = float(value)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return v if math.isfinite(v) and v > 0 else None


def _int(value) -> int | None:
    """An integer tag, or None for anything else (tuples, bytes, strings: malformed EXIF is missing)."""
    if isinstance(value, (tuple, list)) and len(value) == 1:
        value = value[0]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    try:
        return int(value)
    except (TypeError, ValueError, OverflowError):  # NaN, inf
        return None


def _text(value) -> str | None:
    if value is None:
        return None
    if isinstance(value, bytes):
        value = value.decode("latin-1")
    s = str(value).strip("\x00 ").strip()
    return s or None


def read_exif(path: str | os.PathLike) -> ExifInfo:
    """The EXIF of an image file (JPEG, TIFF, PNG, WebP, HEIF where Pillow reads it).

    Malformed tags (a tuple or bytes where a number belongs) count as missing; Pillow's warnings
    about them are silenced here, the result says what could be read. A file read again unchanged
    (a photo's exposure, then its focal length at start-up) is answered from a small cache.
    """
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise ExifError(f"{pathlib.Path(path)}: no such file") from None
    except OSError:  # (no permission): _read_exif says what it can
        return _read_exif_quietly(path)
    return _read_exif_cached(os.path.realpath(path), st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=16)
def _read_exif_cached(real_path: str, mtime_ns: int, size: int) -> ExifInfo:
    return _read_exif_quietly(real_path)  # mtime and size: the key, so a rewritten file is read again


def _read_exif_quietly(path) -> ExifInfo:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return _read_exif(path)


def _no_exif_format(head: bytes) -> bool:
    """Whether a file's first bytes say a format without EXIF: Radiance .hdr, OpenEXR, PFM and
    PBM/PGM/PPM. Known without Pillow, whose import and format probing cost ~40 ms a one-shot run."""
    if head.startswith((b"#?", b"v/1\x01")):
        return True
    return len(head) >= 3 and head[:1] == b"P" and head[1:2] in b"Ff1234567" and head[2:3].isspace()


def _read_exif(path: str | os.PathLike) -> ExifInfo:
    path = pathlib.Path(path)
    try:
        with open(path, "rb") as fh:
            if _no_exif_format(fh.read(16)):
                return ExifInfo()
    except FileNotFoundError:
        raise ExifError(f"{path}: no such file") from None
    except OSError:
        pass  # (a folder, no permission): Pillow says what it can

    from PIL import Image, UnidentifiedImageError

    suffix = path.suffix.lower()
    if suffix in _RAW_SUFFIXES:
        exif, sub = _raw_tags(path)
        info = _info(exif, sub)
        return _with_libraw_shot(path, info)
    if suffix in _HEIF_SUFFIXES:
        try:
            import pillow_heif

            pillow_heif.register_heif_opener()  # Pillow opens HEIC and reads its EXIF from then on
        except ImportError:
            log.debug("%s: pillow-heif not installed; no EXIF read", path)
            return ExifInfo()
    try:
        with Image.open(path) as img:
            if img.format == "PNG":
                exif = _png_exif(img, path)
            else:
                exif = img.getexif()
    except FileNotFoundError:
        raise ExifError(f"{path}: no such file") from None
    except (UnidentifiedImageError, OSError) as exc:
        # Formats Pillow cannot open (.hdr, .exr) carry no EXIF we could read.
        log.debug("%s: no EXIF read (%s)", path, exc)
        return ExifInfo()
    if not exif:
        return ExifInfo()
    try:
        sub = exif.get_ifd(_EXIF_IFD) or {}
    except Exception as exc:  # noqa: BLE001 - Pillow raises many kinds on a corrupt sub-IFD
        log.debug("%s: unreadable Exif sub-IFD (%s)", path, exc)
        sub = {}
    return _info(exif, sub)


def _png_exif(img, path: pathlib.Path):
    """A PNG's EXIF without decoding its pixels: Pillow's ``getexif`` decodes the whole image when
    the eXIf chunk is not before the image data (70 ms at 1.5 MP, more than the photo's own decode);
    the chunks after the image data are walked here by their lengths instead."""
    from PIL import Image

    if "exif" not in img.info:
        data = _png_chunk_after_idat(path, b"eXIf")
        if data is not None:
            img.info["exif"] = b"Exif\x00\x00" + data
    return Image.Image.getexif(img)  # the base method: reads img.info, never decodes


def _png_chunk_after_idat(path: pathlib.Path, kind: bytes) -> bytes | None:
    """The first chunk of type ``kind`` in a PNG file after its image data, or None."""
    with open(path, "rb") as fh:
        fh.seek(8)  # the signature
        seen_idat = False
        while True:
            head = fh.read(8)
            if len(head) < 8:
                return None
            length, chunk = int.from_bytes(head[:4], "big"), head[4:]
            if chunk == b"IDAT":
                seen_idat = True
            elif seen_idat and chunk == kind:
                return fh.read(length)
            elif chunk == b"IEND":
                return None
            fh.seek(length + 4, os.SEEK_CUR)  # the data and its CRC


# Camera RAW files: most are TIFF inside (DNG, CR2, NEF, ARW, PEF, SRW, ORF; RW2 with its own magic),
# so their IFDs are read as TIFF directories; CR3 and RAF are not, and LibRaw reads their shot.
_RAW_SUFFIXES = frozenset({".dng", ".cr2", ".cr3", ".nef", ".arw", ".raf", ".orf", ".rw2", ".pef", ".srw"})
_HEIF_SUFFIXES = frozenset({".heic", ".heif", ".hif"})


def _raw_tags(path: pathlib.Path) -> tuple[dict, dict]:
    """(IFD0 tags, Exif sub-IFD tags) of a TIFF-based RAW file; empty where it is not one."""
    from PIL import TiffImagePlugin

    try:
        with open(path, "rb") as fh:
            head = fh.read(8)
            if head[:4] in (b"IIU\x00", b"IIRO"):  # Panasonic RW2, Olympus ORF: TIFF with another magic
                head = b"II*\x00" + head[4:]
            if head[:4] not in (b"II*\x00", b"MM\x00*"):
                return {}, {}
            ifd0 = TiffImagePlugin.ImageFileDirectory_v2(head)
            fh.seek(ifd0.next)
            ifd0.load(fh)
            tags0 = dict(ifd0)
            sub = {}
            offset = tags0.get(_EXIF_IFD)
            if isinstance(offset, int) and offset > 0:
                sub_ifd = TiffImagePlugin.ImageFileDirectory_v2(head)
                fh.seek(offset)
                sub_ifd.load(fh)
                sub = dict(sub_ifd)
            return tags0, sub
    except Exception as exc:  # noqa: BLE001 - a malformed directory: as if none
        log.debug("%s: RAW TIFF directories unreadable (%s)", path, exc)
        return {}, {}


def _with_libraw_shot(path: pathlib.Path, info: ExifInfo) -> ExifInfo:
    """``info`` with what LibRaw (rawpy) reads of the shot where the TIFF tags said nothing."""
    if info.exposure_time_s is not None and info.focal_length_mm is not None:
        return info
    try:
        import rawpy

        with rawpy.imread(str(path)) as raw:
            other = raw.other
    except Exception as exc:  # noqa: BLE001 - no rawpy, or a file LibRaw cannot open: what the tags said
        log.debug("%s: no LibRaw shot data (%s)", path, exc)
        return info
    import dataclasses

    return dataclasses.replace(
        info,
        exposure_time_s=info.exposure_time_s or _number(other.shutter_speed),
        f_number=info.f_number or _number(other.aperture),
        iso=info.iso or _number(other.iso_speed),
        focal_length_mm=info.focal_length_mm or _number(other.focal_length),
    )


def _info(exif, sub) -> ExifInfo:
    """ExifInfo of IFD0 tags ``exif`` and Exif sub-IFD tags ``sub`` (mappings: tag number -> value)."""

    def tag(number):
        return sub.get(number, exif.get(number))

    iso = tag(_ISO)
    if isinstance(iso, (tuple, list)):
        iso = iso[0] if iso else None
    plane = None
    xres, yres = _number(tag(_FOCAL_PLANE_X_RES)), _number(tag(_FOCAL_PLANE_Y_RES))
    if xres:
        unit_mm = _MM_PER_UNIT.get(_int(tag(_FOCAL_PLANE_UNIT)) or 2, 25.4)
        plane = (xres / unit_mm, (yres or xres) / unit_mm)
    size = None
    px, py = _int(tag(_PIXEL_X)), _int(tag(_PIXEL_Y))
    if px and py and px > 0 and py > 0:
        size = (px, py)
    orientation = _int(exif.get(_ORIENTATION))
    return ExifInfo(
        exposure_time_s=_number(tag(_EXPOSURE_TIME)),
        f_number=_number(tag(_F_NUMBER)),
        iso=_number(iso),
        focal_length_mm=_number(tag(_FOCAL_LENGTH)),
        focal_length_35mm_mm=_number(tag(_FOCAL_35MM)),
        focal_plane_px_per_mm=plane,
        exif_image_size=size,
        make=_text(exif.get(_MAKE)),
        model=_text(exif.get(_MODEL)),
        orientation=orientation,
    )


def exif_bytes(
    *,
    exposure_time_s: float | None = None,
    iso: float | None = None,
    f_number: float | None = None,
    focal_length_mm: float | None = None,
    focal_length_35mm_mm: float | None = None,
    make: str | None = None,
    model: str | None = None,
) -> bytes:
    """An EXIF block with the given tags, for writing test photos (``PIL.Image.save(..., exif=...)``)."""
    from fractions import Fraction

    from PIL import Image
    from PIL.TiffImagePlugin import IFDRational

    def rational(value: float) -> IFDRational:
        f = Fraction(value).limit_denominator(1_000_000)
        return IFDRational(f.numerator, f.denominator)

    exif = Image.Exif()
    if make:
        exif[_MAKE] = make
    if model:
        exif[_MODEL] = model
    sub = {}
    if exposure_time_s is not None:
        sub[_EXPOSURE_TIME] = rational(exposure_time_s)
    if f_number is not None:
        sub[_F_NUMBER] = rational(f_number)
    if iso is not None:
        sub[_ISO] = int(iso)
    if focal_length_mm is not None:
        sub[_FOCAL_LENGTH] = rational(focal_length_mm)
    if focal_length_35mm_mm is not None:
        sub[_FOCAL_35MM] = int(round(focal_length_35mm_mm))
    if sub:
        ifd = exif.get_ifd(_EXIF_IFD)
        ifd.update(sub)
    return exif.tobytes()
