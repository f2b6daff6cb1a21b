"""The map stream's messages (no sockets here): one JSON header and one float16 payload per map.

A client of ``GET /ws`` receives, for every composed map, a text message (:func:`map_header`,
``"type": "map"``) followed by a binary message: the faces as little-endian IEEE float16, C order,
shape (6, R, R, 3), faces +X −X +Y −Y +Z −Z, rows down and columns right (the OpenGL cube-map
table, docs/outputs.md "Frames and the cube-map convention"), linear RGB radiance in the header's ``frame``.
Values above float16's largest finite value (65504) are clipped to it. On connecting a client first
gets a ``"type": "hello"`` text message; clients should ignore types they do not know.
"""

from __future__ import annotations

import base64
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from gleam_node.mapping import cubemap, lighting

FLOAT16_MAX = float(np.finfo(np.float16).max)
PROTOCOL_VERSION = 1


@dataclass(frozen=True)
class MapFrame:
    """One map as the stream sends it: the JSON-able header and the float16 faces' bytes."""

    header: dict[str, Any]
    payload: bytes


def faces_float16_bytes(faces: np.ndarray) -> bytes:
    """Little-endian float16 bytes of faces (6, R, R, 3), clipped to float16's finite range."""
    f = cubemap.check_faces(faces, "faces_float16_bytes", ValueError, np.float32)
    return np.clip(f, -FLOAT16_MAX, FLOAT16_MAX).astype("<f2").tobytes(order="C")


def faces_from_payload(payload: bytes, face_size: int) -> np.ndarray:
    """Inverse of :func:`faces_float16_bytes`: (6, R, R, 3) float32 (ValueError on a wrong size)."""
    expected = 6 * face_size * face_size * 3 * 2
    if len(payload) != expected:
        raise ValueError(f"map payload has {len(payload)} bytes, expected {expected} for face size {face_size}")
    return np.frombuffer(payload, dtype="<f2").reshape(6, face_size, face_size, 3).astype(np.float32)


def pack_mask(mask: np.ndarray) -> str:
    """Base64 of np.packbits of a (6, R, R) bool mask in C order (bit 7 of byte 0 = face 0, row 0, col 0)."""
    return base64.b64encode(np.packbits(np.asarray(mask, dtype=bool).reshape(-1)).tobytes()).decode("ascii")


def unpack_mask(text: str, face_size: int) -> np.ndarray:
    bits = np.unpackbits(np.frombuffer(base64.b64decode(text), dtype=np.uint8))
    return bits[: 6 * face_size * face_size].astype(bool).reshape(6, face_size, face_size)


def _floats(a: Any, digits: int = 6) -> list[float]:
    out = []
    for x in np.asarray(a, dtype=np.float64).reshape(-1):
        out.append(round(float(x), digits) if math.isfinite(x) else None)
    return out


def measured_fraction(idw_mask: np.ndarray) -> float:
    """Solid-angle weighted fraction in [0, 1] of the sphere that a sample's IDW neighbourhood
    reached, from a (6, R, R) bool mask (the rest of the map is filled)."""
    mask = np.asarray(idw_mask, dtype=bool)
    w = cubemap.texel_geometry(int(mask.shape[1]))[1].reshape(mask.shape)  # cached
    return float((w * mask).sum() / w.sum())


def map_frame(
    faces: np.ndarray,
    idw_mask: np.ndarray,
    *,
    time_s: float,
    frame: str = "target",
    extra: dict[str, Any] | None = None,
    clipped_mask: np.ndarray | None = None,
) -> MapFrame:
    """Header and payload of one map (blocking: SH9, main light and exposure of the faces; run it off
    the event loop). ``frame`` "target" or "y_up": faces are rotated like the node's output files.
    ``clipped_mask`` (6, R, R) bool: texels whose value is a lower bound (clipped samples)."""
    from gleam_node.outputs.files import auto_exposure

    f = cubemap.check_faces(faces, "map_frame", ValueError, np.float32)
    mask = np.asarray(idw_mask, dtype=bool)
    clipped = np.zeros(mask.shape, bool) if clipped_mask is None else np.asarray(clipped_mask, dtype=bool)
    if frame == "y_up":
        f = cubemap.rotate_cubemap(f, cubemap.TARGET_TO_Y_UP)
        mask = cubemap.rotate_cubemap(mask[..., None].astype(np.float32), cubemap.TARGET_TO_Y_UP)[..., 0] > 0.5
        clipped = cubemap.rotate_cubemap(clipped[..., None].astype(np.float32), cubemap.TARGET_TO_Y_UP)[..., 0] > 0.5
    elif frame != "target":
        raise ValueError(f"map_frame: frame must be 'target' or 'y_up', not {frame!r}")
    r = int(f.shape[1])
    sh = lighting.sh9_coefficients(f)
    light = lighting.dominant_light(f, clipped)
    header: dict[str, Any] = {
        "type": "map",
        "version": PROTOCOL_VERSION,
        "time_s": float(time_s),
        "frame": frame,
        "face_size": r,
        "face_order": list(cubemap.FACE_NAMES),
        "dtype": "float16",
        "byte_order": "little",
        "shape": [6, r, r, 3],
        "byte_length": 6 * r * r * 3 * 2,
        "sh9": [_floats(c) for c in sh],
        "sh9_order": list(lighting.SH9_ORDER),
        "light": {
            "direction": _floats(light.direction),
            "colour": _floats(light.colour),
            "intensity": round(float(light.intensity), 6),
            "angular_size_deg": round(float(light.angular_size_deg), 3),
            "ambient": _floats(light.ambient),
            "lower_bound": bool(light.lower_bound),
        },
        "exposure": round(auto_exposure(f), 6),
        "coverage": {
            "measured_fraction": round(measured_fraction(mask), 5),
            "mask": pack_mask(mask),
            "mask_encoding": "base64 of numpy.packbits((6, R, R) bool, C order); 1 = measured, 0 = filled",
        },
        "clipped": {
            # Texels whose value is clipped samples': their radiance is a lower bound.
            "texels": int(np.count_nonzero(clipped)),
            "mask": pack_mask(clipped),
            "mask_encoding": "base64 of numpy.packbits((6, R, R) bool, C order); 1 = clipped",
        },
    }
    if extra:
        header.update(extra)
    return MapFrame(header=header, payload=faces_float16_bytes(f))
