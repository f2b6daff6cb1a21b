"""Sample block codecs: ``oct16_rgb9e5`` (8 bytes per sample, here) and ``hpx_lc_rice`` (protocol.dense),
behind one interface (``encode_block`` / ``decode_block`` / ``check_block`` by encoding name).

``oct16_rgb9e5``: 8 bytes per (direction, linear RGB radiance) sample.

Per sample, little endian:

- bytes 0-1: ``u`` uint16, bytes 2-3: ``v`` uint16 -- octahedral direction, offset signed-normalised:
  ``p = clamp((u - 32767) / 32767, -1, 1)`` (so 0 and +-1 are exact, 65535 decodes like 65534);
- bytes 4-7: uint32 RGB9E5 (OpenGL EXT_texture_shared_exponent): red bits 0-8, green 9-17,
  blue 18-26, exponent 27-31, value = mantissa * 2^(exponent - 15 - 9).

The encoder uses the "precise" octahedral variant (tries the 4 neighbouring quantised points and
keeps the one whose decoded direction is closest), which bounds the direction error to ~0.0017 deg;
RGB9E5 keeps every channel within 0.2 % of the sample's largest channel while that channel is in
[2^-16, 65408]. See PROTOCOL.md for the measured bounds.
"""

from __future__ import annotations

import numpy as np

from .dense import DEFAULT_ORDER, DENSE_ENCODING, decode_dense, encode_dense, parse_dense
from .errors import ProtocolError

__all__ = [
    "SAMPLE_ENCODING",
    "DENSE_ENCODING",
    "SAMPLE_ENCODINGS",
    "BYTES_PER_SAMPLE",
    "RGB9E5_MAX",
    "encode_samples",
    "decode_samples",
    "encode_block",
    "decode_block",
    "check_block",
]

SAMPLE_ENCODING = "oct16_rgb9e5"  # the encoding every node decodes (the protocol's first)
SAMPLE_ENCODINGS = (DENSE_ENCODING, SAMPLE_ENCODING)  # what this implementation encodes and decodes, best first
BYTES_PER_SAMPLE = 8

_OCT_OFFSET = 32767
_OCT_SCALE = 32767.0
_OCT_QMAX = 65534  # 65535 decodes like 65534 (clamped); the encoder never writes it

_RGB9E5_MANTISSA_BITS = 9
_RGB9E5_EXP_BIAS = 15
_RGB9E5_MAX_EXP = 31
RGB9E5_MAX = (511.0 / 512.0) * 2.0**16  # 65408.0, the largest encodable channel value

_BLOCK_DTYPE = np.dtype([("u", "<u2"), ("v", "<u2"), ("rgb", "<u4")])
assert _BLOCK_DTYPE.itemsize == BYTES_PER_SAMPLE


def _oct_decode(u: np.ndarray, v: np.ndarray, dtype) -> np.ndarray:
    """(N,) uint16 pair -> (N, 3) unit directions of ``dtype``."""
    inv = dtype(1.0 / _OCT_SCALE)
    px = np.clip((u.astype(dtype) - dtype(_OCT_OFFSET)) * inv, dtype(-1), dtype(1))
    py = np.clip((v.astype(dtype) - dtype(_OCT_OFFSET)) * inv, dtype(-1), dtype(1))
    pz = dtype(1) - np.abs(px) - np.abs(py)
    # Lower hemisphere: fold the corner triangles back (x += x >= 0 ? -t : t).
    t = np.maximum(-pz, dtype(0))
    px = np.where(px >= 0, px - t, px + t)
    py = np.where(py >= 0, py - t, py + t)
    d = np.stack([px, py, pz], axis=-1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)  # never 0: |x|+|y|+|z| == 1 before folding
    return d


def _oct_encode(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) float64 unit directions -> (u, v) uint16, nearest of the 4 neighbouring grid points."""
    l1 = np.abs(d).sum(axis=1)
    px = d[:, 0] / l1
    py = d[:, 1] / l1
    lower = d[:, 2] < 0
    sx = np.where(px >= 0, 1.0, -1.0)
    sy = np.where(py >= 0, 1.0, -1.0)
    fx = np.where(lower, (1.0 - np.abs(py)) * sx, px)
    fy = np.where(lower, (1.0 - np.abs(px)) * sy, py)
    ax = np.clip(fx * _OCT_SCALE + _OCT_OFFSET, 0, _OCT_QMAX)
    ay = np.clip(fy * _OCT_SCALE + _OCT_OFFSET, 0, _OCT_QMAX)
    bx = np.floor(ax)
    by = np.floor(ay)
    best_u = bx.astype(np.uint16)
    best_v = by.astype(np.uint16)
    best_cos = np.full(len(d), -np.inf)
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    for ox in (0.0, 1.0):
        cu = np.minimum(bx + ox, _OCT_QMAX)
        qx = np.maximum((cu - _OCT_OFFSET) / _OCT_SCALE, -1.0)
        for oy in (0.0, 1.0):
            cv = np.minimum(by + oy, _OCT_QMAX)
            qy = np.maximum((cv - _OCT_OFFSET) / _OCT_SCALE, -1.0)
            # Same arithmetic as _oct_decode, inlined: cosine between candidate and d.
            z = 1.0 - np.abs(qx) - np.abs(qy)
            t = np.maximum(-z, 0.0)
            x = qx - np.copysign(t, qx)
            y = qy - np.copysign(t, qy)
            cos = (x * dx + y * dy + z * dz) / np.sqrt(x * x + y * y + z * z)
            better = cos > best_cos
            best_u[better] = cu[better]
            best_v[better] = cv[better]
            best_cos = np.maximum(cos, best_cos)
    return best_u, best_v


def _rgb9e5_encode(rgb: np.ndarray) -> np.ndarray:
    """(N, 3) float64 finite radiance -> (N,) uint32, per EXT_texture_shared_exponent with rounding.

    Channels are clamped to [0, RGB9E5_MAX] first (negatives -> 0).
    """
    rgb = np.clip(rgb, 0.0, RGB9E5_MAX)
    max_c = rgb.max(axis=1)
    _, e = np.frexp(max_c)  # max_c = m * 2^e, m in [0.5, 1): floor(log2(max_c)) = e - 1, exactly
    floor_log2 = np.where(max_c > 0, e - 1, -_RGB9E5_EXP_BIAS - 1)
    exp_shared = np.maximum(-_RGB9E5_EXP_BIAS - 1, floor_log2) + 1 + _RGB9E5_EXP_BIAS
    scale = np.ldexp(1.0, exp_shared - _RGB9E5_EXP_BIAS - _RGB9E5_MANTISSA_BITS)
    max_s = np.floor(max_c / scale + 0.5)
    bump = max_s >= (1 << _RGB9E5_MANTISSA_BITS)  # rounding overflowed the mantissa
    exp_shared = exp_shared + bump
    scale = np.where(bump, scale * 2.0, scale)
    mant = np.minimum(np.floor(rgb / scale[:, None] + 0.5), 511).astype(np.uint32)
    return mant[:, 0] | (mant[:, 1] << 9) | (mant[:, 2] << 18) | (exp_shared.astype(np.uint32) << 27)


def _rgb9e5_decode(packed: np.ndarray) -> np.ndarray:
    """(N,) uint32 -> (N, 3) float32; always finite and >= 0 (every bit pattern is valid)."""
    exp = (packed >> 27).astype(np.int32) - (_RGB9E5_EXP_BIAS + _RGB9E5_MANTISSA_BITS)
    scale = np.ldexp(np.float32(1.0), exp).astype(np.float32)
    out = np.empty((len(packed), 3), np.float32)
    out[:, 0] = (packed & 511).astype(np.float32) * scale
    out[:, 1] = ((packed >> 9) & 511).astype(np.float32) * scale
    out[:, 2] = ((packed >> 18) & 511).astype(np.float32) * scale
    return out


def encode_samples(directions: np.ndarray, radiance: np.ndarray) -> bytes:
    """Pack samples into an ``oct16_rgb9e5`` block of ``8 * N`` bytes.

    directions: (N, 3) float, any non-zero length (normalised here), target frame, object -> light.
    radiance: (N, 3) float linear RGB; negatives -> 0, channels above 65408 clamped.
    Raises ValueError (a ProtocolError with reason ``bad_field`` / ``non_finite``) on wrong shapes,
    non-finite values or zero-length directions -- that is local misuse, not remote garbage.
    """
    d = np.asarray(directions, dtype=np.float64)
    c = np.asarray(radiance, dtype=np.float64)
    if d.ndim != 2 or d.shape[1] != 3 or c.shape != d.shape:
        raise ProtocolError(
            "bad_field",
            f"encode_samples: directions {d.shape} and radiance {c.shape} must both be (N, 3)",
        )
    if not (np.isfinite(d).all() and np.isfinite(c).all()):
        raise ProtocolError("non_finite", "encode_samples: directions and radiance must be finite")
    norm = np.linalg.norm(d, axis=1)
    if len(d) and not (norm > 0).all():
        raise ProtocolError("bad_field", f"encode_samples: zero-length direction at index {int(np.argmin(norm))}")
    block = np.empty(len(d), _BLOCK_DTYPE)
    if len(d):
        block["u"], block["v"] = _oct_encode(d / norm[:, None])
        block["rgb"] = _rgb9e5_encode(c)
    return block.tobytes()


def decode_samples(block, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Unpack an ``oct16_rgb9e5`` block (zero-copy view of the bytes, vectorised).

    Returns directions (N, 3) float32 unit vectors and radiance (N, 3) float32, N == count.
    Raises ProtocolError("count_mismatch") when ``len(block) != 8 * count``.
    """
    try:
        view = memoryview(block)
    except TypeError:
        raise ProtocolError("bad_field", f"sample block must be bytes-like, got {type(block).__name__}") from None
    if not view.c_contiguous:
        raise ProtocolError("bad_field", "sample block must be a contiguous buffer")
    n_bytes = view.nbytes
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 0:
        raise ProtocolError("bad_field", f"decode_samples: count must be an int >= 0, got {count!r}")
    if n_bytes != count * BYTES_PER_SAMPLE:
        raise ProtocolError(
            "count_mismatch",
            f"sample block has {n_bytes} bytes, count {count} needs {count * BYTES_PER_SAMPLE}",
        )
    rec = np.frombuffer(view.cast("B") if view.ndim != 1 or view.itemsize != 1 else view, dtype=_BLOCK_DTYPE)
    return _oct_decode(rec["u"], rec["v"], np.float32), _rgb9e5_decode(rec["rgb"])


def encode_block(
    directions: np.ndarray,
    radiance: np.ndarray,
    *,
    encoding: str = SAMPLE_ENCODING,
    segments=None,
    order: int = DEFAULT_ORDER,
) -> tuple[bytes, np.ndarray]:
    """(block, order (N,) intp) of the samples in ``encoding``: ``block`` sample i is input sample
    ``order[i]``. ``oct16_rgb9e5`` keeps the input order; ``hpx_lc_rice`` sorts by direction within
    each of ``segments`` (counts adding up to N; None = one) at HEALPix ``order``. Raises
    ProtocolError on local misuse (shapes, non-finite values, an unknown encoding)."""
    if encoding == DENSE_ENCODING:
        return encode_dense(directions, radiance, order=order, segments=segments)
    if encoding == SAMPLE_ENCODING:
        block = encode_samples(directions, radiance)
        return block, np.arange(len(block) // BYTES_PER_SAMPLE)
    raise ProtocolError("unknown_encoding", f"encode_block: encoding {encoding!r} is not known")


def decode_block(block, count: int, encoding: str = SAMPLE_ENCODING) -> tuple[np.ndarray, np.ndarray]:
    """(directions (N, 3), radiance (N, 3)) float32 of a block in ``encoding``, in block order.
    Raises ProtocolError (count_mismatch, bad_field, unknown_encoding)."""
    if encoding == DENSE_ENCODING:
        return decode_dense(block, count)
    if encoding == SAMPLE_ENCODING:
        return decode_samples(block, count)
    raise ProtocolError("unknown_encoding", f"decode_block: encoding {encoding!r} is not known")


def check_block(block, count: int, encoding: str) -> None:
    """Raise ProtocolError unless ``block`` holds exactly ``count`` samples in ``encoding`` (what a
    receiver checks before it accepts a list: the length, or the dense block's streams)."""
    if encoding == SAMPLE_ENCODING:
        if len(block) != count * BYTES_PER_SAMPLE:
            raise ProtocolError(
                "count_mismatch", f"sample block has {len(block)} bytes, count {count} needs {count * BYTES_PER_SAMPLE}"
            )
    elif encoding == DENSE_ENCODING:
        parse_dense(block, count)
    else:
        raise ProtocolError("unknown_encoding", f"encoding {encoding!r} is not known")
