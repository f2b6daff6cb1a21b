"""The dense sample encoding ``hpx_lc_rice`` (protocol.dense) and HEALPix (protocol.healpix)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import ProtocolError, decode_block, encode_block
from protocol import dense
from protocol.dense import (
    CHROMA_STEPS,
    DENSE_ENCODING,
    HEADER_BYTES,
    LOG_STEPS_PER_STOP,
    DenseBlock,
    decode_dense,
    encode_dense,
    pack_dense,
    parse_dense,
    quantise_dense,
)
from protocol.healpix import MAX_ORDER, directions_to_pixels, pixel_count, pixels_to_directions

VECTORS = np.array(
    [
        (0, 0, 1),
        (0, 0, -1),
        (1, 0, 0),
        (0, 1, 0),
        (-1, -1, 0.2),
        (0.3, -0.2, 0.93),
        (0.5, 0.5, -0.7),
        (-0.9, 0.1, -0.43),
    ],
    float,
)
# healpy 1.20.1: healpy.vec2pix(2**order, x, y, z, nest=True) of VECTORS, and pix2vec of three pixels
HEALPY_PIXELS = {
    0: [0, 8, 4, 5, 2, 3, 8, 6],
    4: [255, 2048, 1130, 1386, 515, 987, 2111, 1547],
    10: [1048575, 8388608, 4631210, 5679786, 2112719, 4043695, 8649740, 6340348],
}
HEALPY_CENTRES = [
    (4, 1234, (0.957766037388293, 0.1420711709866822, 0.25)),
    (10, 5_000_000, (0.9882485817995932, 0.078997243912063, 0.130859375)),
    (13, 700_000_123, (-0.46568933597322276, -0.6577392174551685, -0.592041015625)),
]


def _unit(rng, n):
    d = rng.normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _angle_deg(a, b):
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), (a * b).sum(axis=1)))


# --- HEALPix ------------------------------------------------------------------------------------


@pytest.mark.parametrize("order", sorted(HEALPY_PIXELS))
def test_healpix_pixels_are_the_reference_librarys(order):
    assert directions_to_pixels(VECTORS, order).tolist() == HEALPY_PIXELS[order]


def test_healpix_centres_are_the_reference_librarys():
    for order, pix, centre in HEALPY_CENTRES:
        np.testing.assert_allclose(pixels_to_directions(np.array([pix]), order)[0], centre, atol=1e-12)


@pytest.mark.parametrize("order", [0, 2, 5])
def test_every_pixel_centre_lies_in_its_pixel_and_pixels_have_equal_area(order):
    p = np.arange(pixel_count(order))
    assert np.array_equal(directions_to_pixels(pixels_to_directions(p, order), order), p)
    counts = np.bincount(directions_to_pixels(_unit(np.random.default_rng(order), 400_000), order), minlength=p.size)
    expected = 400_000 / p.size
    assert abs(counts.mean() - expected) < 1e-9 and counts.std() < 4 * math.sqrt(expected)


def test_healpix_near_the_poles_and_the_order_limits():
    d = np.array([[1e-12, 0.0, 1.0], [0.0, -1e-13, -1.0], [1.0, -1e-17, 0.0]])
    for order in (0, 8, MAX_ORDER):
        back = pixels_to_directions(directions_to_pixels(d, order), order)
        assert np.all(_angle_deg(back, d / np.linalg.norm(d, axis=1, keepdims=True)) < 60.0 / 2**order)
    with pytest.raises(ValueError):
        directions_to_pixels(d, MAX_ORDER + 1)


# --- the codec ----------------------------------------------------------------------------------


def test_round_trip_bounds_of_direction_intensity_and_colour():
    rng = np.random.default_rng(0)
    n = 20_000
    d = _unit(rng, n)
    rad = np.exp(rng.uniform(-12, 12, size=(n, 3)))
    block, order = encode_dense(d, rad, order=10)
    got_d, got_rad = decode_dense(block, n)
    assert _angle_deg(got_d.astype(np.float64), d[order]).max() < 0.065  # order 10: pixels of 0.057 deg
    s, got_s = rad[order].sum(axis=1), got_rad.astype(np.float64).sum(axis=1)
    assert np.abs(np.log2(got_s / s)).max() <= 0.5 / LOG_STEPS_PER_STOP + 1e-6  # within 1.1 %
    share = rad[order] / s[:, None]
    got_share = got_rad / got_s[:, None]
    assert np.abs(got_share - share).max() <= 1.0 / CHROMA_STEPS + 1e-6  # rounding of two shares reaches blue
    assert len(block) / n < 4.6  # random colours: the worst case for the colour deltas


def test_black_huge_tiny_and_negative_radiance_decode_finite():
    d = _unit(np.random.default_rng(1), 6)
    rad = np.array([[0, 0, 0], [1e30, 1e30, 1], [1e-30, 0, 0], [-1, -2, 3], [5, 0, 0], [0, 0, 7]], float)
    got_d, got_rad = decode_dense(encode_dense(d, rad)[0], 6)
    assert np.all(np.isfinite(got_rad)) and np.all(got_rad >= 0)
    by_input = dict(zip(encode_dense(d, rad)[1].tolist(), got_rad))
    np.testing.assert_array_equal(by_input[0], 0.0)
    np.testing.assert_array_equal(by_input[2], 0.0)  # below 2^-64: black
    assert by_input[1].sum() == pytest.approx(2 ** (2047 / 32), rel=0.02)  # clamped to the range's top
    np.testing.assert_allclose(by_input[3], [0, 0, 3], rtol=0.012)  # negatives count as 0
    np.testing.assert_allclose(by_input[4], [5, 0, 0], rtol=0.012)


@settings(max_examples=80, deadline=None)
@given(st.integers(1, 400), st.integers(0, 13), st.integers(0, 2**32 - 1), st.integers(1, 5))
def test_integers_survive_packing_exactly_in_any_order(n, order, seed, segments):
    rng = np.random.default_rng(seed)
    npix = pixel_count(order)
    block = DenseBlock(
        order, rng.integers(0, npix, n), rng.integers(0, 4096, n), rng.integers(0, 256, n), rng.integers(0, 256, n)
    )
    if seed % 3 == 0:  # smooth values: small deltas, the common case
        block = DenseBlock(
            order, np.sort(block.pixel), np.cumsum(rng.integers(-3, 4, n)) % 4096, np.full(n, 85), np.full(n, 85)
        )
    got = parse_dense(pack_dense(block), n)
    for name in ("pixel", "lum", "red", "green"):
        np.testing.assert_array_equal(getattr(got, name), getattr(block, name))
    assert got.order == order


def test_samples_stay_in_their_segment_sorted_by_direction_within_it():
    rng = np.random.default_rng(2)
    d, rad = _unit(rng, 300), rng.uniform(0.1, 1, size=(300, 3))
    segments = [100, 1, 150, 49]
    block, order = encode_block(d, rad, encoding=DENSE_ENCODING, segments=segments)
    starts = np.r_[0, np.cumsum(segments)]
    pixels = directions_to_pixels(decode_block(block, 300, DENSE_ENCODING)[0], 10)
    for a, b in zip(starts[:-1], starts[1:]):
        assert set(order[a:b].tolist()) == set(range(a, b))
        assert np.all(np.diff(pixels[a:b]) >= 0)
    with pytest.raises(ProtocolError):
        encode_dense(d, rad, segments=[100, 100])


def test_lists_of_the_same_samples_in_any_order_are_the_same_block():
    rng = np.random.default_rng(3)
    d, rad = _unit(rng, 500), rng.uniform(0.1, 1, size=(500, 3))
    shuffle = rng.permutation(500)
    assert encode_dense(d, rad)[0] == encode_dense(d[shuffle], rad[shuffle])[0]


def test_an_empty_list_is_an_empty_block():
    assert encode_dense(np.zeros((0, 3)), np.zeros((0, 3)))[0] == b""
    d, rad = decode_dense(b"", 0)
    assert d.shape == (0, 3) and rad.shape == (0, 3)
    with pytest.raises(ProtocolError) as err:
        parse_dense(b"\x00", 0)
    assert err.value.reason == "count_mismatch"


def _valid_block(n=64, seed=4):
    rng = np.random.default_rng(seed)
    return encode_dense(_unit(rng, n), rng.uniform(0.01, 5, size=(n, 3)))[0]


def test_structural_errors_have_their_reasons():
    block = bytearray(_valid_block())
    cases = {
        "count_mismatch": [bytes(block[:-1]), bytes(block) + b"\x00", bytes(block[: HEADER_BYTES - 1])],
        "bad_field": [bytes([14]) + bytes(block[1:]), bytes(block[:1]) + bytes([30]) + bytes(block[2:])],
    }
    for reason, blocks in cases.items():
        for b in blocks:
            with pytest.raises(ProtocolError) as err:
                parse_dense(b, 64)
            assert err.value.reason == reason
    with pytest.raises(ProtocolError) as err:
        parse_dense(bytes(block), 65)
    assert err.value.reason == "count_mismatch"
    # a unary code longer than the escape: 32 ones at the stream's start
    u = int.from_bytes(block[5:9], "little")
    bad = bytes(block[:HEADER_BYTES]) + b"\xff" * 4 + bytes(block[HEADER_BYTES + 4 :])
    with pytest.raises(ProtocolError) as err:
        parse_dense(bad, 64)
    assert err.value.reason in ("bad_field", "count_mismatch") and u >= 4


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=0, max_size=400), st.integers(0, 80))
def test_garbage_blocks_raise_protocol_errors_only(data, count):
    try:
        d, rad = decode_dense(data, count)
    except ProtocolError as exc:
        assert exc.reason in ("count_mismatch", "bad_field")
        return
    assert d.shape == (count, 3) and np.all(np.isfinite(d)) and np.all(np.isfinite(rad)) and np.all(rad >= 0)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-5)


@settings(max_examples=150, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 300))
def test_flipped_bits_of_a_valid_block_raise_or_decode_finite(seed, n):
    rng = np.random.default_rng(seed)
    block = bytearray(_valid_block(n, seed))
    for _ in range(rng.integers(1, 4)):
        i = int(rng.integers(0, len(block)))
        block[i] ^= 1 << int(rng.integers(0, 8))
    try:
        d, rad = decode_dense(bytes(block), n)
    except ProtocolError as exc:
        assert exc.reason in ("count_mismatch", "bad_field")
    else:
        assert np.all(np.isfinite(d)) and np.all(np.isfinite(rad)) and np.all(rad >= 0)


def test_quantise_without_sorting_keeps_the_input_order():
    rng = np.random.default_rng(5)
    d, rad = _unit(rng, 50), rng.uniform(0.1, 1, size=(50, 3))
    block, order = quantise_dense(d, rad, sort=False)
    np.testing.assert_array_equal(order, np.arange(50))
    np.testing.assert_array_equal(block.pixel, directions_to_pixels(d, 10))


def _rice_k_reference(values: np.ndarray, width: int) -> int:
    """The Rice parameter by a plain loop over every k in 0..width (the fewest bits, smallest k of equals)."""
    best = None
    for k in range(width + 1):
        q = values >> k
        bits = int(np.minimum(q, dense.ESCAPE_Q).sum()) + values.size * (k + 1)
        bits += int(np.count_nonzero(q >= dense.ESCAPE_Q)) * width
        if best is None or bits < best[1]:
            best = (k, bits)
    return best[0]


@settings(max_examples=80, deadline=None)
@given(st.integers(1, 400), st.integers(0, 2**31 - 1), st.sampled_from([0.0, 1.0, 30.0, 3000.0, 1e6]))
def test_rice_parameters_are_the_best_of_every_k(n, seed, scale):
    rng = np.random.default_rng(seed)
    widths = (20, 12, 8, 8)
    values = np.stack([np.minimum(rng.geometric(1.0 / (1.0 + scale), n) - 1, 2**w - 1) for w in widths]).astype(
        np.int64
    )
    assert dense._rice_params(values, widths) == [_rice_k_reference(v, w) for v, w in zip(values, widths)]
