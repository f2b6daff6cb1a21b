"""Rate parsing and the token bucket, on a simulated clock."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.bandwidth import TokenBucket, format_rate, parse_rate


@pytest.mark.parametrize(
    ("text", "bytes_per_s"),
    [
        ("64kB/s", 64_000.0),
        ("512kbit/s", 64_000.0),
        ("1MB/s", 1_000_000.0),
        ("8Mbit/s", 1_000_000.0),
        ("64KiB/s", 65_536.0),
        ("2MiB/s", 2 * 1024.0**2),
        ("0", 0.0),
        ("unlimited", 0.0),
        ("1500B/s", 1500.0),
        ("0kB/s", 0.0),
        ("1.5kB/s", 1500.0),
        (" 64 kB/s ", 64_000.0),
        ("100kbps", 12_500.0),
    ],
)
def test_parse_rate(text, bytes_per_s):
    assert parse_rate(text) == pytest.approx(bytes_per_s)


@pytest.mark.parametrize("text", ["", "fast", "64kB/h", "-5kB/s", "64 kilobytes", "k", "1e999MB/s"])
def test_parse_rate_rejects_with_the_text(text):
    with pytest.raises(ValueError) as info:
        parse_rate(text)
    assert repr(text) in str(info.value)


@pytest.mark.parametrize("text", ["64", "1500", "64/s", "2.5e3"])
def test_a_number_without_a_unit_is_refused_and_the_units_are_listed(text):
    """Issue 26: "--bandwidth 64" meant 64 B/s and the node sent nothing; bytes or kilobytes is not
    a guess to make."""
    with pytest.raises(ValueError) as info:
        parse_rate(text)
    assert "has no unit" in str(info.value) and "kB/s" in str(info.value) and "kbit/s" in str(info.value)


def test_a_rate_beyond_the_wire_range_is_refused_here_not_by_the_host():
    """Issue 26: 1e30kB/s passed the node's flags and then failed the host's hello (bad_field)."""
    from protocol import Hello, decode_message, encode_message

    for text in ("1e30kB/s", "1e19B/s", "9.3e15kB/s"):
        with pytest.raises(ValueError, match="largest rate"):
            parse_rate(text)
    hello = Hello(node_id="n", target_id="t", downlink_bytes_per_s=parse_rate("9e15kB/s"))  # as the node sends it
    assert decode_message(encode_message(hello)).downlink_bytes_per_s == 9 * 10**18
    with pytest.raises(ValueError, match="negative"):
        parse_rate("-5kB/s")


def test_format_rate_round_trips_roughly():
    assert format_rate(0.0) == "unlimited"
    assert parse_rate(format_rate(64_000.0)) == pytest.approx(64_000.0)
    assert parse_rate(format_rate(2_500_000.0)) == pytest.approx(2_500_000.0)


def test_bucket_rejects_bad_configuration():
    with pytest.raises(ValueError, match="rate"):
        TokenBucket(-1.0, 100.0)
    with pytest.raises(ValueError, match="burst"):
        TokenBucket(100.0, 0.0)
    with pytest.raises(ValueError, match="negative"):
        TokenBucket(100.0, 10.0).consume(-1, 0.0)


def test_unlimited_bucket_always_allows():
    bucket = TokenBucket(0.0, 1.0)
    assert all(bucket.consume(10**9, 0.0) for _ in range(10))
    assert bucket.wait_time_s(10**9, 0.0) == 0.0
    assert math.isinf(bucket.available(0.0))


def _simulate(rate_bytes_per_s, burst_bytes, message_bytes, duration_s, step_s):
    """Offer messages back to back, as fast as the bucket allows, on a simulated clock."""
    bucket = TokenBucket(rate_bytes_per_s, burst_bytes, now_s=0.0)
    sent_bytes = 0
    now_s = 0.0
    while now_s < duration_s:
        if bucket.consume(message_bytes, now_s):
            sent_bytes += message_bytes
            continue
        # Sleep as a real sender would: until the bucket says so, never less than one tick.
        now_s += max(step_s, bucket.wait_time_s(message_bytes, now_s))
    return sent_bytes


@pytest.mark.parametrize("message_bytes", [200, 4_000, 32_030])
def test_bucket_holds_64kBps_within_5_percent_over_10_s(message_bytes):
    rate = 64_000.0
    sent = _simulate(rate, burst_bytes=6_400.0, message_bytes=message_bytes, duration_s=10.0, step_s=0.001)
    achieved = sent / 10.0
    assert 0.95 * rate <= achieved <= 1.05 * rate, achieved


@settings(max_examples=60, deadline=None)
@given(
    rate=st.floats(1_000.0, 1e7),
    burst=st.floats(1.0, 1e5),
    sizes=st.lists(st.integers(0, 200_000), min_size=1, max_size=80),
    gaps=st.lists(st.floats(0.0, 0.5), min_size=1, max_size=80),
)
def test_bucket_never_exceeds_burst_plus_rate_times_t(rate, burst, sizes, gaps):
    """Over any run the bytes let through are <= burst + rate*T + one (oversized) message."""
    bucket = TokenBucket(rate, burst, now_s=0.0)
    now_s = 0.0
    sent = 0
    for i, size in enumerate(sizes):
        now_s += gaps[i % len(gaps)]
        if bucket.consume(size, now_s):
            sent += size
        assert sent <= burst + rate * now_s + max(sizes) + 1e-6


def test_wait_time_is_exact():
    bucket = TokenBucket(1_000.0, 500.0, now_s=0.0)
    assert bucket.consume(500, 0.0)
    assert not bucket.consume(100, 0.0)
    assert bucket.wait_time_s(100, 0.0) == pytest.approx(0.1)
    assert not bucket.consume(100, 0.099)
    assert bucket.consume(100, 0.1)


def test_oversized_message_waits_for_a_full_bucket_then_pays_back():
    bucket = TokenBucket(1_000.0, 100.0, now_s=0.0)
    assert bucket.consume(1_000, 0.0)  # full bucket: lets it go, 900 bytes of debt
    assert bucket.available(0.0) == pytest.approx(-900.0)
    assert bucket.wait_time_s(1_000, 0.0) == pytest.approx(1.0)
    assert not bucket.consume(1, 0.5)
    assert bucket.consume(1_000, 1.0)


def test_clock_going_back_mints_nothing():
    bucket = TokenBucket(1_000.0, 1_000.0, now_s=10.0)
    assert bucket.consume(1_000, 10.0)
    assert bucket.available(5.0) == pytest.approx(0.0)
    assert bucket.available(10.5) == pytest.approx(500.0)


def test_set_rate_and_force():
    bucket = TokenBucket(1_000.0, 1_000.0, now_s=0.0)
    bucket.force(3_000, 0.0)
    assert bucket.available(0.0) == pytest.approx(-2_000.0)
    bucket.set_rate(4_000.0, 0.0)
    assert bucket.wait_time_s(1_000, 0.0) == pytest.approx(0.75)
    bucket.set_rate(0.0, 1.0)
    assert bucket.consume(10**9, 1.0)
    bucket.set_rate(1_000.0, 2.0, burst_bytes=50.0)
    assert bucket.available(2.0) == pytest.approx(50.0)
    assert bucket.rate_bytes_per_s == 1_000.0 and bucket.burst_bytes == 50.0
