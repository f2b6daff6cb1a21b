"""Renderer-ready outputs of a composed cube map, each file written atomically.

``write_outputs(out_dir, result, ...)`` writes into out_dir (all in one frame, see below):

- ``cubemap.npz``: ``faces`` (6, R, R, 3) float32 linear RGB, ``idw_mask`` (6, R, R) bool (texels
  IDW reached; the rest were hole-filled), ``clipped_mask`` (6, R, R) bool (texels whose value
  is clipped samples': a lower bound), ``metadata`` a 0-d unicode array holding a JSON
  object (face order, frame, time_s, sample_count, nodes, face_size, clipped_texels,
  clipped_solid_angle_fraction, clipped_energy_fraction, ...). Load with
  ``np.load(path)`` (no pickle needed) and ``json.loads(str(data["metadata"]))``.
- ``px.png nx.png py.png ny.png pz.png nz.png``: 8-bit sRGB faces in the OpenGL table's
  orientation (rows down, columns right), exposure-scaled.
- ``cross.png``: horizontal cross (4R x 3R): row 0 +Y at column 1; row 1 -X, +Z, +X, -Z; row 2 -Y
  at column 1; unused cells black. With the OpenGL face orientation this layout is seamless.
- ``equirect.hdr``: Radiance RGBE (2R x 4R), linear, the equirect layout of ``gleam_node.mapping.cubemap``
  (``up="z"`` in the target frame, ``up="y"`` -- three.js equirectUv -- in the y-up frame).
- ``sh9.json``: SH9 radiance coefficients (Ramamoorthi & Hanrahan 2001 order and normalisation).
- ``light.json``: ARCore-Environmental-HDR-like summary: main light direction (pointing to the
  light), colour, intensity, angular size, ``lower_bound`` (the light was clipped in every
  exposure), ambient colour and the ambient SH9.

Frames: ``frame="target"`` (default) keeps gleam's target frame (marker: x right, y up the marker,
z out of it). ``frame="y_up"`` (or ``"y-up"``) rotates everything -- faces, mask, SH, light
direction -- into a renderer's y-up frame with ``cubemap.TARGET_TO_Y_UP`` (x' = x, y' = z,
z' = -y) and says so in every file's metadata.

Exposure: PNGs show ``radiance * exposure``; with ``exposure=None`` it is chosen so that the
solid-angle weighted 99th-percentile luminance maps to 1.0 (the value used is in the metadata).

Atomicity: each file goes to a temporary file in the same folder (fsynced) and is moved over the
target with ``os.replace``, so readers see the old file or the new one, never part of one.
"""

from __future__ import annotations

import io
import json
import logging
import os
import pathlib
import tempfile
from collections.abc import Callable

import cv2
import numpy as np

from gleam_node.mapping import cubemap, lighting
from gleam_node.capture.colour import linear_to_srgb8
from gleam_node.mapping.compose import ComposeResult

log = logging.getLogger(__name__)

EXPOSURE_PERCENTILE = 99.0
FRAMES = ("target", "y_up", "camera")
FRAME_DESCRIPTIONS = {
    "target": "gleam target frame (marker): x right, y up the marker, z out of the marker",
    "y_up": "renderer y-up frame: x' = x, y' = z, z' = -y of the gleam target frame (cubemap.TARGET_TO_Y_UP)",
    "camera": "camera frame (OpenCV): x right, y down, z forward (a ball without a marker, gleam-node --ball)",
}
CROSS_CELLS = {0: (2, 1), 1: (0, 1), 2: (1, 0), 3: (1, 2), 4: (1, 1), 5: (3, 1)}  # face -> (col, row)


class OutputError(ValueError):
    """Bad arguments to write_outputs (the message says which and why)."""


# mkstemp makes 0600 files; outputs are for renderers that may run as another user, so they get
# the mode a plain open() would give. Read once at import, while nothing else runs.
_UMASK = os.umask(0)
os.umask(_UMASK)


def _write_atomic(path: str | os.PathLike, write: Callable[[io.BufferedWriter], None]) -> pathlib.Path:
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


def check_output_dir(path: str | os.PathLike, flag: str = "--out") -> pathlib.Path:
    """Create `path` if needed and prove a file can be written in it (start-up check of ``--out``).

    Raises OutputError, one line naming the flag and the path: a file where a folder should be, a
    folder that cannot be created, or one that cannot be written to.
    """
    path = pathlib.Path(path)
    if path.exists() and not path.is_dir():
        raise OutputError(f"{flag} {path}: is a file, not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{flag} {path}: cannot create the folder ({exc.strerror or exc})") from None
    try:
        fd, probe = tempfile.mkstemp(dir=path, prefix=".gleam-write-check.", suffix=".tmp")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise OutputError(f"{flag} {path}: cannot write there ({exc.strerror or exc})") from None
    return path


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> pathlib.Path:
    """Write data to path atomically (temporary file in the same folder + os.replace)."""
    return _write_atomic(path, lambda f: f.write(data))


def write_json_atomic(path: str | os.PathLike, obj) -> pathlib.Path:
    """Write obj as indented JSON (no NaN/inf) to path atomically."""
    text = json.dumps(obj, indent=2, allow_nan=False) + "\n"
    return write_bytes_atomic(path, text.encode("utf-8"))


def _normalise_frame(frame: str) -> str:
    f = frame.replace("-", "_")
    if f not in FRAMES:
        raise OutputError(f"write_outputs: frame must be 'target', 'y_up' or 'camera', not {frame!r}")
    return f


def auto_exposure(faces: np.ndarray) -> float:
    """Exposure that maps the solid-angle weighted 99th-percentile luminance of faces to 1.0."""
    lum = lighting.luminance(np.asarray(faces, dtype=np.float64)).reshape(-1)
    w = cubemap.texel_geometry(faces.shape[1])[1]  # cached: the viewer calls this for every map
    order = np.argsort(lum)
    cw = np.cumsum(w[order])
    level = lum[order][min(np.searchsorted(cw, EXPOSURE_PERCENTILE / 100.0 * cw[-1]), lum.size - 1)]
    return float(1.0 / level) if level > 0 else 1.0


def to_srgb8(linear_rgb: np.ndarray, exposure: float) -> np.ndarray:
    """8-bit sRGB (..., 3) uint8 of linear RGB x exposure, clipped to [0, 1]."""
    v = np.clip(np.asarray(linear_rgb, dtype=np.float32) * np.float32(exposure), 0.0, 1.0)
    return linear_to_srgb8(v)


def horizontal_cross(faces: np.ndarray) -> np.ndarray:
    """Horizontal cross (3R, 4R, C) of faces (6, R, R, C); unused cells are zero."""
    r = faces.shape[1]
    out = np.zeros((3 * r, 4 * r, faces.shape[3]), dtype=faces.dtype)
    for face, (col, row) in CROSS_CELLS.items():
        out[row * r : (row + 1) * r, col * r : (col + 1) * r] = faces[face]
    return out


def _png_bytes(rgb8: np.ndarray, name: str) -> bytes:
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb8[:, :, ::-1]))
    if not ok:
        raise OutputError(f"write_outputs: OpenCV could not encode {name}")
    return buf.tobytes()


def remap_cubemap(faces: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Bilinear values (H, W, C) float32 of faces (6, R, R, C) along directions (H, W, 3), H and W
    below 32767: ``cubemap.sample_cubemap``'s values (its clamp at face edges: each face gets a
    border of its edge texels) within float32 rounding, through ``cv2.remap`` on the six faces
    stacked, ~7x faster than its four gathers in float64 (the equirects and preview spheres)."""
    flat = directions.reshape(-1, 3)
    return _remap_blocks(faces, directions.shape[:2], _REMAP_BLOCK, lambda p0, p1: flat[p0:p1])


def remap_equirect(faces: np.ndarray, height: int, up: str = "z", rotation: np.ndarray | None = None) -> np.ndarray:
    """``remap_cubemap(faces, cubemap.equirect_directions(height, up=up) @ rotation)`` (rotation
    None: the directions as they are), the directions made a block of rows at a time (the same
    values, without the image's (H, 2H, 3) float64 directions and their rotated copy)."""
    height = int(height)
    rows_per_block = max(1, _REMAP_BLOCK // (2 * height))

    def directions_of(p0: int, p1: int) -> np.ndarray:
        r0 = p0 // (2 * height)
        d = cubemap.equirect_directions(height, up=up, rows=slice(r0, r0 + rows_per_block)).reshape(-1, 3)
        return d if rotation is None else d @ rotation

    return _remap_blocks(faces, (height, 2 * height), rows_per_block * 2 * height, directions_of)


def _remap_blocks(faces: np.ndarray, shape: tuple[int, int], block: int, directions_of) -> np.ndarray:
    """``remap_cubemap`` of the directions ``directions_of(p0, p1)`` gives for the pixels p0:p1 (in
    row-major order, blocks of ``block`` pixels): ~1 MB of float64 temporaries a block."""
    r, c = faces.shape[1], faces.shape[3]
    atlas = np.empty((6, r + 2, r + 2, c), np.float32)
    for f in range(6):
        atlas[f] = cv2.copyMakeBorder(np.asarray(faces[f], np.float32), 1, 1, 1, 1, cv2.BORDER_REPLICATE).reshape(
            r + 2, r + 2, c
        )
    n = shape[0] * shape[1]
    map_x = np.empty(n, np.float32)
    map_y = np.empty(n, np.float32)
    for p0 in range(0, n, block):
        p1 = min(p0 + block, n)
        face, s, t = cubemap.directions_to_face_st(directions_of(p0, p1))
        row, col = cubemap.st_to_texel_coords(s, t, r)  # in [-0.5, R - 0.5]: the border gives the clamp
        map_x[p0:p1] = col + 1.0
        map_y[p0:p1] = row + 1.0 + face * (r + 2.0)
    out = cv2.remap(atlas.reshape(6 * (r + 2), r + 2, c), map_x.reshape(shape), map_y.reshape(shape), cv2.INTER_LINEAR)
    return out.reshape(*shape, c)


_REMAP_BLOCK = 1 << 14


def _hdr_bytes(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".hdr", np.ascontiguousarray(rgb[:, :, ::-1], dtype=np.float32))  # OpenCV is BGR
    if not ok:
        raise OutputError("write_outputs: OpenCV could not encode equirect.hdr")
    return buf.tobytes()


def _npz_bytes(faces: np.ndarray, mask: np.ndarray, metadata: dict, clipped: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.savez(
        buf,
        faces=faces.astype(np.float32),
        idw_mask=mask.astype(bool),
        clipped_mask=clipped.astype(bool),
        metadata=np.array(json.dumps(metadata)),
    )
    return buf.getvalue()


def clipped_summary(faces: np.ndarray, clipped: np.ndarray | None) -> dict:
    """How much of a map is clipped (texels whose value is a lower bound): texels, their
    share of the sphere's solid angle and of the map's energy (luminance x solid angle)."""
    r = faces.shape[1]
    w = cubemap.texel_solid_angles(r)
    c = np.zeros(faces.shape[:3], bool) if clipped is None else np.asarray(clipped, bool)
    energy = lighting.luminance(np.maximum(faces, 0)) * w
    total = float(energy.sum())
    return {
        "clipped_texels": int(np.count_nonzero(c)),
        "clipped_solid_angle_fraction": float(w[c].sum() / (4.0 * np.pi)),
        "clipped_energy_fraction": float(energy[c].sum() / total) if total > 0 else 0.0,
    }


def _floats(a) -> list:
    return [float(x) for x in np.asarray(a, dtype=np.float64).reshape(-1)]


def write_outputs(
    out_dir: str | os.PathLike,
    result: ComposeResult,
    *,
    time_s: float,
    sample_count: int,
    nodes,
    frame: str = "target",
    exposure: float | None = None,
    extra_metadata: dict | None = None,
) -> dict[str, pathlib.Path]:
    """Write all outputs (module docstring) into out_dir; returns {file name: path}."""
    frame = _normalise_frame(frame)
    faces = cubemap.check_faces(result.faces, "write_outputs", OutputError, np.float32)
    mask = np.asarray(result.idw_mask, dtype=bool)
    if mask.shape != faces.shape[:3]:
        raise OutputError(f"write_outputs: idw_mask {mask.shape} does not match faces {faces.shape}")
    if exposure is not None and not (np.isfinite(exposure) and exposure > 0):
        raise OutputError(f"write_outputs: exposure must be a positive number, got {exposure!r}")
    clipped = np.zeros(mask.shape, bool) if result.clipped_mask is None else np.asarray(result.clipped_mask, bool)
    if frame == "y_up":
        faces = cubemap.rotate_cubemap(faces, cubemap.TARGET_TO_Y_UP)
        mask = cubemap.rotate_cubemap(mask[..., None].astype(np.float32), cubemap.TARGET_TO_Y_UP)[..., 0] > 0.5
        clipped = cubemap.rotate_cubemap(clipped[..., None].astype(np.float32), cubemap.TARGET_TO_Y_UP)[..., 0] > 0.5
    r = faces.shape[1]
    used_exposure = float(exposure) if exposure is not None else auto_exposure(faces)
    common = {
        "frame": frame,
        "frame_description": FRAME_DESCRIPTIONS[frame],
        "time_s": float(time_s),
        "sample_count": int(sample_count),
        "nodes": sorted(str(n) for n in nodes),
    }
    metadata = {
        **common,
        "face_order": list(cubemap.FACE_NAMES),
        "face_files": list(cubemap.FACE_FILE_NAMES),
        "face_layout": "OpenGL cube-map table; rows go down, columns right",
        "face_size": r,
        "units": "linear RGB radiance",
        "png_exposure": used_exposure,
        **clipped_summary(faces, clipped),
        **(extra_metadata or {}),
    }
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written: dict[str, pathlib.Path] = {}

    def put(name: str, data: bytes) -> None:
        written[name] = write_bytes_atomic(out_dir / name, data)

    put("cubemap.npz", _npz_bytes(faces, mask, metadata, clipped))
    faces8 = to_srgb8(faces, used_exposure)
    for face, name in enumerate(cubemap.FACE_FILE_NAMES):
        put(f"{name}.png", _png_bytes(faces8[face], f"{name}.png"))
    put("cross.png", _png_bytes(horizontal_cross(faces8), "cross.png"))
    equirect = remap_equirect(faces, 2 * r, "y" if frame == "y_up" else "z")
    put("equirect.hdr", _hdr_bytes(equirect))
    sh = lighting.sh9_coefficients(faces)
    sh_json = {
        **common,
        "order": list(lighting.SH9_ORDER),
        "normalisation": "Ramamoorthi & Hanrahan 2001: L_lm = integral of radiance x real Y_lm over the sphere",
        "coefficients": [_floats(c) for c in sh],
    }
    written["sh9.json"] = write_json_atomic(out_dir / "sh9.json", sh_json)
    light = lighting.dominant_light(faces, clipped)
    light_json = {
        **common,
        "main_light": {
            "direction": _floats(light.direction),
            "direction_meaning": "unit vector from the scene towards the light",
            "colour": _floats(light.colour),
            "intensity": float(light.intensity),
            "intensity_meaning": "integrated luminance of the light region (illuminance it gives a surface facing it)",
            "integrated_rgb": _floats(light.integrated_rgb),
            "integrated_rgb_meaning": "the light's radiance integrated over its solid angle, per channel "
            "(sum of radiance x solid angle; W/m^2-like): the irradiance it gives a "
            "surface facing it; not colour x intensity (colour is max-normalised, "
            "intensity is this one's luminance)",
            "angular_size_deg": float(light.angular_size_deg),
            "solid_angle_sr": float(light.solid_angle_sr),
            "lower_bound": bool(light.lower_bound),
            "lower_bound_meaning": "true: the light was clipped in every exposure (texels in cubemap.npz clipped_mask); "
            "its intensity and integrated_rgb are lower bounds",
        },
        "ambient": {
            "colour": _floats(light.ambient),
            "colour_meaning": "mean radiance of the environment outside the main light",
            "spherical_harmonics_order": list(lighting.SH9_ORDER),
            "spherical_harmonics": [_floats(c) for c in sh],
            "spherical_harmonics_meaning": "SH9 of the radiance (as sh9.json); irradiance via Ramamoorthi & Hanrahan eq. 13",
        },
    }
    written["light.json"] = write_json_atomic(out_dir / "light.json", light_json)
    log.debug("wrote %d outputs to %s", len(written), out_dir)
    return written
