"""Sample block codec ``hpx_lc_rice``: about 3-4.5 bytes per (direction, linear RGB) sample.

A sample is four small integers: its direction's HEALPix pixel (nested order, protocol.healpix;
the order, so the resolution, is the sender's choice per block), its radiance's intensity
``S = r + g + b`` on a log scale (1/32 stop steps: within 1.1 %) and its chromaticity
``(r/S, g/S)`` (1/255 steps: each channel within 0.2 % of S).
Within each *segment* of the block (a run of the list's solid-angle table, or any span the sender
must keep together) the samples are sorted by pixel, so consecutive samples are neighbours on the
sphere; each field is then coded as its difference from the previous sample's (directions modulo
the pixel count, the others wrapping zig-zag), and every difference with a Rice code (unary
quotient + ``k`` low bits, ``k`` per field and block; rare large values escape to a fixed width).
The unary parts, the low bits and the escapes travel as three separate bit streams, so both
directions of the codec are a few vectorised numpy passes. PROTOCOL.md §5.6 is the specification.

Block layout (little endian; bit streams LSB first within each byte)::

    byte 0        order (HEALPix order, nside = 2**order, 0..13)
    bytes 1-4     k_dir, k_lum, k_red, k_green (Rice parameters, each <= the field's bit width)
    bytes 5-8     uint32 U: the unary stream's length in bytes
    U bytes       unary stream: per value q ones then a zero (q = value >> k, or ESCAPE_Q)
    R bytes       low bits: k bits per value            (R = ceil(count * sum(k) / 8))
    E bytes       escapes: per escaped value value >> k in the field's bit width
                  (E = ceil(sum over escapes of width / 8))

Values are field-major in every stream: all direction values, then all intensities, then the red
and the green chromaticities. An empty list has an empty block.
"""

from __future__ import annotations

import numpy as np

from .errors import ProtocolError
from .healpix import MAX_ORDER, directions_to_pixels, pixel_count, pixels_to_directions

__all__ = [
    "DENSE_ENCODING",
    "DEFAULT_ORDER",
    "HEADER_BYTES",
    "LOG_STEPS_PER_STOP",
    "CHROMA_STEPS",
    "DenseBlock",
    "encode_dense",
    "decode_dense",
    "parse_dense",
    "pack_dense",
    "quantise_dense",
    "dense_values",
]

DENSE_ENCODING = "hpx_lc_rice"
DEFAULT_ORDER = 10  # nside 1024: 12.6 M pixels of 0.057 deg, 12x finer than a 128^2 face's texels
HEADER_BYTES = 9
ESCAPE_Q = 31  # a unary quotient of this many ones means "the quotient is in the escape stream"
LOG_STEPS_PER_STOP = 32  # intensity steps of 2^(1/32): within +-1.1 %
LOG_ZERO_CODE = 2048  # code of S = 1; code 0 = black; S = 2^((code - 2048) / 32), 2^-64 .. 2^64
LUM_BITS = 12
CHROMA_STEPS = 255  # r/S and g/S in 1/255 steps
CHROMA_BITS = 8
_START = (0, LOG_ZERO_CODE, 85, 85)  # what the first sample's fields are coded against (grey, S = 1)


class DenseBlock:
    """A block's samples as integers, in block order: pixel (N,) int64, lum, red, green (N,) int64."""

    __slots__ = ("order", "pixel", "lum", "red", "green")

    def __init__(self, order: int, pixel: np.ndarray, lum: np.ndarray, red: np.ndarray, green: np.ndarray) -> None:
        self.order = int(order)
        self.pixel, self.lum, self.red, self.green = pixel, lum, red, green

    @property
    def count(self) -> int:
        return int(self.pixel.shape[0])

    def take(self, idx: np.ndarray) -> DenseBlock:
        """These samples at ``idx`` (in that order): for a relay that forwards part of a list."""
        return DenseBlock(self.order, self.pixel[idx], self.lum[idx], self.red[idx], self.green[idx])

    def samples(self, dtype=np.float32) -> tuple[np.ndarray, np.ndarray]:
        """(directions (N, 3), radiance (N, 3)) of ``dtype``."""
        return pixels_to_directions(self.pixel, self.order, dtype), _radiance(self.lum, self.red, self.green, dtype)


def _field_bits(order: int) -> tuple[int, int, int, int]:
    """Bit width of each field's values: the pixel count's, 12, 8, 8."""
    return (int(pixel_count(order) - 1).bit_length(), LUM_BITS, CHROMA_BITS, CHROMA_BITS)


# --- colour ------------------------------------------------------------------------------------


def _colour_codes(radiance: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 3) float64 radiance (finite) -> (lum, red, green) int64 codes; negatives count as 0."""
    c = np.maximum(radiance, 0.0)
    s = c.sum(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        lum = np.rint(LOG_STEPS_PER_STOP * np.log2(s)) + LOG_ZERO_CODE
        red = np.rint(CHROMA_STEPS * c[:, 0] / s)
        green = np.rint(CHROMA_STEPS * c[:, 1] / s)
    black = ~(s >= 2.0 ** ((1 - LOG_ZERO_CODE) / LOG_STEPS_PER_STOP - 0.5 / LOG_STEPS_PER_STOP))
    lum = np.where(black, 0, np.clip(lum, 1, (1 << LUM_BITS) - 1)).astype(np.int64)
    # Rounding may make r + g exceed 255 (b would be negative): take it from the larger one.
    red = np.where(black, 0, red).astype(np.int64)
    green = np.where(black, 0, green).astype(np.int64)
    over = np.maximum(red + green - CHROMA_STEPS, 0)
    red_larger = red >= green
    red = red - np.where(red_larger, over, 0)
    green = green - np.where(red_larger, 0, over)
    return lum, red, green


def _radiance(lum: np.ndarray, red: np.ndarray, green: np.ndarray, dtype) -> np.ndarray:
    """Codes -> (N, 3) radiance, finite and >= 0 for every code."""
    s = np.where(lum > 0, np.exp2((lum.astype(np.float64) - LOG_ZERO_CODE) / LOG_STEPS_PER_STOP), 0.0)
    unit = s / CHROMA_STEPS
    out = np.empty((lum.shape[0], 3), dtype)
    out[:, 0] = unit * red
    out[:, 1] = unit * green
    out[:, 2] = unit * np.maximum(CHROMA_STEPS - red - green, 0)
    return out


# --- values: differences of consecutive samples ------------------------------------------------


def _zigzag_wrap(delta: np.ndarray, bits: int) -> np.ndarray:
    half = 1 << (bits - 1)
    d = np.mod(delta + half, 1 << bits) - half  # in [-half, half)
    return np.where(d >= 0, 2 * d, -2 * d - 1)


def _unzigzag(u: np.ndarray) -> np.ndarray:
    return (u >> 1) ^ -(u & 1)


def dense_values(block: DenseBlock) -> np.ndarray:
    """(4, N) int64: the coded value of every field of every sample (differences, see module)."""
    order = block.order
    out = np.empty((4, block.count), np.int64)
    fields = (block.pixel, block.lum, block.red, block.green)
    _, lum_bits, c_bits, _ = _field_bits(order)
    for f, (x, start) in enumerate(zip(fields, _START)):
        prev = np.concatenate([[start], x[:-1]])
        if f == 0:
            out[f] = np.mod(x - prev, pixel_count(order))
        else:
            out[f] = _zigzag_wrap(x - prev, lum_bits if f == 1 else c_bits)
    return out


def _undo_values(values: np.ndarray, order: int) -> DenseBlock:
    npix = pixel_count(order)
    pixel = np.mod(np.cumsum(values[0]), npix)
    rest = []
    for f, bits in ((1, LUM_BITS), (2, CHROMA_BITS), (3, CHROMA_BITS)):
        rest.append(np.mod(_START[f] + np.cumsum(_unzigzag(values[f])), 1 << bits))
    return DenseBlock(order, pixel, *rest)


# --- Rice streams --------------------------------------------------------------------------------


def _rice_params(values: np.ndarray, widths) -> list[int]:
    """The Rice parameter of each field (row of ``values`` (F, N) int64, ``widths`` (F,)): the k in
    0..width that codes the row in the fewest bits (the smallest of equals). The cost is unimodal in
    k; only the k around the optima for the row's mean and median are tried (a geometric
    distribution's best k is about log2 of its mean), every row and k at once."""
    n = values.shape[1]
    width = np.asarray(widths, np.int64)
    half = n // 2
    middle = np.partition(values, [half - 1, half] if n % 2 == 0 else [half], axis=1)
    median = middle[:, half] if n % 2 else 0.5 * (middle[:, half - 1] + middle[:, half])  # (np.median's)
    guesses = np.stack([values.mean(axis=1), median]) * 0.69 + 1.0
    guesses = np.log2(guesses).astype(np.int64)  # (int() of the log: both are >= 0)
    lo = np.maximum(0, guesses.min(axis=0) - 2)
    hi = np.minimum(width, guesses.max(axis=0) + 2)
    ks = np.minimum(lo[:, None] + np.arange(int((hi - lo).max()) + 1), hi[:, None])  # (F, K), repeats at hi
    q = values[:, None, :] >> ks[:, :, None]
    bits = np.minimum(q, ESCAPE_Q).sum(axis=2) + n * (ks + 1) + np.count_nonzero(q >= ESCAPE_Q, axis=2) * width[:, None]
    return ks[np.arange(len(ks)), np.argmin(bits, axis=1)].tolist()


def _field_bit_array(values: np.ndarray, width: int) -> np.ndarray:
    """(N * width,) uint8: each value's low ``width`` bits, LSB first, value after value."""
    if width == 0 or not values.size:
        return np.zeros(0, np.uint8)
    return ((values[:, None] >> np.arange(width)) & 1).astype(np.uint8).ravel()


def _read_fixed(buf: np.ndarray, bit_offset: int, count: int, width: int) -> np.ndarray:
    """(count,) int64 values of ``width`` (<= 32) bits each, LSB first, from bit ``bit_offset`` of
    ``buf`` (uint8, padded with 5 zero bytes beyond what the values use)."""
    if width == 0 or count == 0:
        return np.zeros(count, np.int64)
    pos = bit_offset + width * np.arange(count, dtype=np.int64)
    byte = pos >> 3
    window = np.zeros(count, np.int64)
    for j in range(5):  # the 40 bits from the first byte hold (pos & 7) + width <= 39 bits
        window |= buf[byte + j].astype(np.int64) << (8 * j)
    return (window >> (pos & 7)) & ((1 << width) - 1)


def pack_dense(block: DenseBlock) -> bytes:
    """A DenseBlock -> the block's bytes (the Rice parameters chosen per field for the fewest bits)."""
    n = block.count
    if n == 0:
        return b""
    widths = _field_bits(block.order)
    values = dense_values(block)
    ks = _rice_params(values, widths)
    quotients, low, esc = [], [], []
    for f in range(4):
        q = values[f] >> ks[f]
        is_esc = q >= ESCAPE_Q
        quotients.append(np.where(is_esc, ESCAPE_Q, q))
        low.append(_field_bit_array(values[f], ks[f]))
        esc.append(_field_bit_array(q[is_esc], widths[f]))
    q_all = np.concatenate(quotients)
    zeros = np.cumsum(q_all + 1) - 1  # position of each code's terminating zero
    unary_bits = np.ones(int(zeros[-1]) + 1, np.uint8)
    unary_bits[zeros] = 0
    unary = np.packbits(unary_bits, bitorder="little").tobytes()
    header = bytes([block.order, *ks]) + len(unary).to_bytes(4, "little")
    streams = [np.packbits(np.concatenate(x), bitorder="little").tobytes() for x in (low, esc)]
    return header + unary + streams[0] + streams[1]


def parse_dense(block, count: int) -> DenseBlock:
    """A block's bytes -> DenseBlock (integers, no floats yet). Raises ProtocolError: count_mismatch
    (the streams do not hold ``count`` samples exactly), bad_field (order or a Rice parameter out
    of range, a unary code longer than the escape)."""
    try:
        buf = np.frombuffer(block, np.uint8)
    except (TypeError, ValueError):
        raise ProtocolError("bad_field", f"sample block must be bytes-like, got {type(block).__name__}") from None
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 0:
        raise ProtocolError("bad_field", f"parse_dense: count must be an int >= 0, got {count!r}")
    count = int(count)
    if count == 0:
        if buf.size:
            raise ProtocolError("count_mismatch", f"{DENSE_ENCODING} block of an empty list has {buf.size} bytes")
        return DenseBlock(DEFAULT_ORDER, *(np.zeros(0, np.int64) for _ in range(4)))
    if buf.size < HEADER_BYTES:
        raise ProtocolError("count_mismatch", f"{DENSE_ENCODING} block has {buf.size} bytes, less than its header")
    order = int(buf[0])
    if order > MAX_ORDER:
        raise ProtocolError("bad_field", f"{DENSE_ENCODING} block: HEALPix order {order} > {MAX_ORDER}")
    widths = _field_bits(order)
    ks = [int(x) for x in buf[1:5]]
    if any(k > w for k, w in zip(ks, widths)):
        raise ProtocolError("bad_field", f"{DENSE_ENCODING} block: Rice parameters {ks} exceed the widths {widths}")
    n_unary = int.from_bytes(buf[5:9].tobytes(), "little")
    codes = 4 * count
    # The shortest stream of `codes` codes is `codes` zeros; the longest, every code an escape.
    if not -(-codes // 8) <= n_unary <= min(buf.size - HEADER_BYTES, -(-codes * (ESCAPE_Q + 1) // 8)):
        raise ProtocolError(
            "count_mismatch",
            f"{DENSE_ENCODING} block: a unary stream of {n_unary} bytes cannot "
            f"hold {codes} codes in a block of {buf.size} bytes",
        )
    unary = np.unpackbits(buf[HEADER_BYTES : HEADER_BYTES + n_unary], bitorder="little")
    zeros = np.flatnonzero(unary == 0)
    if zeros.size < codes or int(zeros[codes - 1]) < 8 * (n_unary - 1):
        raise ProtocolError(
            "count_mismatch",
            f"{DENSE_ENCODING} block: the unary stream does not hold exactly {codes} codes in {n_unary} bytes",
        )
    q = np.diff(zeros[:codes], prepend=-1) - 1
    if int(q.max()) > ESCAPE_Q:
        raise ProtocolError("bad_field", f"{DENSE_ENCODING} block: a unary code longer than {ESCAPE_Q}")
    q = q.reshape(4, count)
    is_esc = q == ESCAPE_Q
    n_esc = is_esc.sum(axis=1)
    low_bits = count * sum(ks)
    esc_bits = int((n_esc * np.asarray(widths)).sum())
    start = HEADER_BYTES + n_unary
    need = start + -(-low_bits // 8) + -(-esc_bits // 8)
    if buf.size != need:
        raise ProtocolError("count_mismatch", f"{DENSE_ENCODING} block has {buf.size} bytes, its streams need {need}")
    padded = np.concatenate([buf[start:], np.zeros(5, np.uint8)])
    esc_start = 8 * -(-low_bits // 8)
    values = np.empty((4, count), np.int64)
    offset = esc_offset = 0
    for f in range(4):
        qf = q[f]
        if n_esc[f]:
            qf = qf.copy()
            qf[is_esc[f]] = _read_fixed(padded, esc_start + esc_offset, int(n_esc[f]), widths[f])
            esc_offset += int(n_esc[f]) * widths[f]
        values[f] = (qf << ks[f]) | _read_fixed(padded, offset, count, ks[f])
        offset += count * ks[f]
    return _undo_values(values, order)


def quantise_dense(
    directions: np.ndarray, radiance: np.ndarray, *, order: int = DEFAULT_ORDER, segments=None, sort: bool = True
) -> tuple[DenseBlock, np.ndarray]:
    """Samples -> (DenseBlock, order (N,) intp): the samples as integers, sorted by pixel within
    each segment (``segments``: counts adding up to N; None = one; ``sort=False``: as given), and
    where each came from (``block`` sample i is input sample ``order[i]``). Raises ProtocolError
    on local misuse."""
    d = np.asarray(directions, dtype=np.float64)
    c = np.asarray(radiance, dtype=np.float64)
    if d.ndim != 2 or d.shape[1] != 3 or c.shape != d.shape:
        raise ProtocolError(
            "bad_field", f"encode_dense: directions {d.shape} and radiance {c.shape} must both be (N, 3)"
        )
    if not (np.isfinite(d).all() and np.isfinite(c).all()):
        raise ProtocolError("non_finite", "encode_dense: directions and radiance must be finite")
    n = d.shape[0]
    norm = np.linalg.norm(d, axis=1)
    if n and not (norm > 0).all():
        raise ProtocolError("bad_field", f"encode_dense: zero-length direction at index {int(np.argmin(norm))}")
    seg = np.array([n] if segments is None else segments, np.int64).reshape(-1)
    if n and (seg.size == 0 or seg.min() < 0 or int(seg.sum()) != n):
        raise ProtocolError("bad_field", f"encode_dense: segments {seg.tolist()} must be counts adding up to {n}")
    pixel = directions_to_pixels(d, order)
    segment_of = np.repeat(np.arange(seg.size), seg)
    perm = np.lexsort((pixel, segment_of)) if n and sort else np.arange(n)
    lum, red, green = _colour_codes(c[perm])
    return DenseBlock(order, pixel[perm], lum, red, green), perm


def encode_dense(
    directions: np.ndarray, radiance: np.ndarray, *, order: int = DEFAULT_ORDER, segments=None
) -> tuple[bytes, np.ndarray]:
    """Pack samples into an ``hpx_lc_rice`` block: (bytes, order (N,) intp) -- the block holds the
    samples sorted by pixel within each segment, ``order[i]`` the input index of its sample i."""
    block, perm = quantise_dense(directions, radiance, order=order, segments=segments)
    return pack_dense(block), perm


def decode_dense(block, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Unpack an ``hpx_lc_rice`` block: directions (N, 3) float32 unit pixel centres and radiance
    (N, 3) float32 (finite, >= 0), N == count, in block order. Raises ProtocolError (parse_dense)."""
    return parse_dense(block, count).samples(np.float32)
