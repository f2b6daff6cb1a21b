"""Sample block codec oct16_rgb9e5: precision bounds, corner cases, and an EXT-spec reference."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from protocol import BYTES_PER_SAMPLE, ProtocolError, decode_samples, encode_samples
from protocol.samples import RGB9E5_MAX

DIRECTION_BOUND_DEG = 0.02  # requirement
DIRECTION_MEASURED_BOUND_DEG = 0.0026  # precise octahedral variant; catches a regression to plain rounding
CHANNEL_BOUND = 0.005  # requirement: |error| <= 0.5 % of the sample's largest channel
CHANNEL_MEASURED_BOUND = 0.5 / 255.5  # RGB9E5 with the largest channel's mantissa in [256, 511]


def angle_deg(a, b):
    """Angle between rows of (N,3) arrays, accurate near 0 (arccos of a dot is not)."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.einsum("ij,ij->i", a, b)))


def channel_error(decoded, radiance):
    """Per-sample worst channel error relative to the sample's largest channel."""
    return np.abs(decoded.astype(np.float64) - radiance).max(axis=1) / radiance.max(axis=1)


def rgb9e5_reference(r, g, b):
    """Straight transcription of EXT_texture_shared_exponent's encoding (with rounding)."""
    n, bias, emax = 9, 15, 31
    sharedexp_max = (2**n - 1) / 2**n * 2 ** (emax - bias)
    rc, gc, bc = (max(0.0, min(sharedexp_max, x)) for x in (r, g, b))
    maxrgb = max(rc, gc, bc)
    exp_shared_p = max(-bias - 1, math.floor(math.log2(maxrgb)) if maxrgb > 0 else -bias - 1) + 1 + bias
    max_s = math.floor(maxrgb / 2 ** (exp_shared_p - bias - n) + 0.5)
    exp_shared = exp_shared_p + 1 if max_s == 2**n else exp_shared_p
    scale = 2 ** (exp_shared - bias - n)
    rs, gs, bs = (math.floor(x / scale + 0.5) for x in (rc, gc, bc))
    return rs | (gs << 9) | (bs << 18) | (exp_shared << 27)


def random_directions(rng, n):
    d = rng.normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def test_block_size_and_dtypes():
    rng = np.random.default_rng(1)
    d, c = random_directions(rng, 100), rng.random((100, 3))
    block = encode_samples(d, c)
    assert isinstance(block, bytes) and len(block) == 100 * BYTES_PER_SAMPLE == 800
    dd, cc = decode_samples(block, 100)
    assert dd.shape == cc.shape == (100, 3) and dd.dtype == cc.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(dd, axis=1), 1.0, atol=1e-6)


def test_dense_worst_case_precision():
    """200k random directions and log-uniform radiance over 2^-14..2^14 per channel."""
    rng = np.random.default_rng(12345)
    n = 200_000
    d = random_directions(rng, n)
    c = np.exp2(rng.uniform(-14, 14, size=(n, 3)))
    dd, cc = decode_samples(encode_samples(d, c), n)
    worst_deg = angle_deg(dd, d).max()
    assert worst_deg <= DIRECTION_MEASURED_BOUND_DEG < DIRECTION_BOUND_DEG
    worst_rel = channel_error(cc, c).max()
    assert worst_rel <= CHANNEL_MEASURED_BOUND < CHANNEL_BOUND


def test_precision_at_the_ends_of_the_radiance_range():
    # Grey, single-channel and mixed samples with the largest channel at exactly 2^-14 and 2^14,
    # and just inside/outside each end, plus values whose rounding bumps the exponent.
    ends = [2.0**-14, 2.0**-14 * 1.0019, 2.0**-14 * 1.999, 2.0**14, 2.0**14 * 0.999, 1.999, 511.9 / 256]
    rows = []
    for m in ends:
        rows += [[m, m, m], [m, 0, 0], [0, m, m / 3], [m / 7, m * 0.999, m / 1000]]
    c = np.array(rows)
    d = np.tile([[0.0, 0.0, 1.0]], (len(c), 1))
    _, cc = decode_samples(encode_samples(d, c), len(c))
    assert channel_error(cc, c).max() <= CHANNEL_MEASURED_BOUND


@settings(max_examples=150, deadline=None)
@given(
    arrays(np.float64, (8, 3), elements=st.floats(-1, 1)).filter(lambda a: (np.linalg.norm(a, axis=1) > 1e-6).all()),
    arrays(np.float64, (8,), elements=st.floats(-14, 14)),
    arrays(np.float64, (8, 3), elements=st.floats(0, 1)),
)
def test_round_trip_property(directions, log2_max, ratios):
    ratios[np.arange(8), np.argmax(ratios, axis=1)] = 1.0  # largest channel == 2^log2_max
    radiance = ratios * np.exp2(log2_max)[:, None]
    block = encode_samples(directions, radiance)
    dd, cc = decode_samples(block, 8)
    assert angle_deg(dd, directions).max() <= DIRECTION_MEASURED_BOUND_DEG
    assert channel_error(cc, radiance).max() <= CHANNEL_MEASURED_BOUND
    # Decoded values are representable: re-encoding them changes nothing (RGB9E5 bit-exactly; an
    # octahedral code on a fold edge may switch to its twin, which decodes to the same direction).
    block2 = encode_samples(dd, cc)
    assert all(block2[i + 4 : i + 8] == block[i + 4 : i + 8] for i in range(0, len(block), 8))
    dd2, _ = decode_samples(block2, 8)
    assert angle_deg(dd2, dd).max() <= 1e-4


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-10.0, 1e6, allow_nan=False), min_size=3, max_size=3))
def test_rgb9e5_matches_ext_spec_reference(rgb):
    block = encode_samples(np.array([[0.0, 0.0, 1.0]]), np.array([rgb]))
    packed = int.from_bytes(block[4:8], "little")
    assert packed == rgb9e5_reference(*rgb)


def test_exact_values():
    d = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    c = np.array([[1, 0.5, 0.25], [0, 0, 0], [-5, 2, 3], [1e9, 1, 0], [RGB9E5_MAX, 0, 0], [2.0**-24, 0, 0]])
    dd, cc = decode_samples(encode_samples(d, c), 6)
    assert (dd == d).all()  # axes are exact
    expected = [[1, 0.5, 0.25], [0, 0, 0], [0, 2, 3], [RGB9E5_MAX, 0, 0], [RGB9E5_MAX, 0, 0], [2.0**-24, 0, 0]]
    np.testing.assert_array_equal(cc, np.array(expected, np.float32))  # negatives -> 0, clamp at 65408


def test_directions_need_not_be_normalised():
    d = np.array([[3.0, -4.0, 12.0], [1e-30, 0, -1e-30]])
    dd, _ = decode_samples(encode_samples(d, np.ones((2, 3))), 2)
    assert angle_deg(dd, d).max() <= DIRECTION_MEASURED_BOUND_DEG


@pytest.mark.parametrize(
    "directions, radiance, reason",
    [
        ([[np.nan, 0, 1]], [[1, 1, 1]], "non_finite"),
        ([[0, 0, 1]], [[np.inf, 1, 1]], "non_finite"),
        ([[0, 0, 1]], [[1, -np.inf, 1]], "non_finite"),
        ([[0, 0, 0]], [[1, 1, 1]], "bad_field"),
        ([[0, 0, 1]], [[1, 1]], "bad_field"),
        ([0, 0, 1], [1, 1, 1], "bad_field"),
        ([[0, 0, 1], [0, 1, 0]], [[1, 1, 1]], "bad_field"),
    ],
)
def test_encode_rejects_bad_input(directions, radiance, reason):
    with pytest.raises(ValueError) as info:
        encode_samples(np.array(directions, float), np.array(radiance, float))
    assert isinstance(info.value, ProtocolError) and info.value.reason == reason


def test_empty_block():
    assert encode_samples(np.zeros((0, 3)), np.zeros((0, 3))) == b""
    d, c = decode_samples(b"", 0)
    assert d.shape == c.shape == (0, 3)


@pytest.mark.parametrize("n_bytes, count", [(7, 1), (8, 0), (16, 1), (0, 1), (8, 2)])
def test_decode_count_mismatch(n_bytes, count):
    with pytest.raises(ProtocolError) as info:
        decode_samples(bytes(n_bytes), count)
    assert info.value.reason == "count_mismatch"


@pytest.mark.parametrize("count", [-1, 1.0, True, None])
def test_decode_bad_count(count):
    with pytest.raises(ProtocolError) as info:
        decode_samples(bytes(8), count)
    assert info.value.reason == "bad_field"


def test_every_bit_pattern_decodes_to_finite_unit_and_non_negative():
    rng = np.random.default_rng(7)
    raw = rng.integers(0, 256, size=8 * 50_000, dtype=np.uint8).tobytes()
    extremes = bytes.fromhex("ffffffffffffffff0000000000000000ffff0000ffffff070000ffff00000000")
    for block in (raw, extremes, bytearray(extremes), memoryview(extremes)):
        n = len(block) // 8
        d, c = decode_samples(block, n)
        assert np.isfinite(d).all() and np.isfinite(c).all() and (c >= 0).all()
        np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-6)
    _, c = decode_samples(bytes.fromhex("00000000ffffffff"), 1)
    assert (c == RGB9E5_MAX).all()


def test_block_layout_worked_example():
    """The example in PROTOCOL.md: +z with (1, 0.5, 0.25)."""
    block = encode_samples(np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.5, 0.25]]))
    assert block.hex() == "ff7fff7f00010181"


@pytest.mark.parametrize(
    "direction, radiance, block_hex",
    [
        ((1.0, 2.0, -2.0), (16384.0, 1.0, 0.0), "cbcc65e6000100f0"),
        ((-0.3, 0.4, 0.5), (0.99999, 0.001, 0.2), "ff5fa9aa0001cc80"),
    ],
)
def test_more_worked_examples_from_protocol_md(direction, radiance, block_hex):
    assert encode_samples(np.array([direction]), np.array([radiance])).hex() == block_hex


def test_decode_accepts_any_contiguous_buffer_and_rejects_non_buffers():
    block = encode_samples(np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0]]), np.ones((2, 3)))
    as_u16 = np.frombuffer(block, np.uint16)
    for buf in (block, bytearray(block), memoryview(block), as_u16, as_u16.reshape(2, 4)):
        d, _ = decode_samples(buf, 2)
        np.testing.assert_array_equal(d, [[0, 1, 0], [0, 0, -1]])
    for bad in ("x" * 8, 8, None, np.frombuffer(block * 2, np.uint8)[::2]):
        with pytest.raises(ProtocolError):
            decode_samples(bad, 1)
