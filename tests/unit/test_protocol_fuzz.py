"""Fuzz decode_message / decode_samples: whatever arrives, the only exception is ProtocolError."""

import dataclasses
import math

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol import (
    DENSE_ENCODING,
    SAMPLE_ENCODINGS,
    Hello,
    HostHeartbeat,
    Heartbeat,
    Leave,
    PeerJoined,
    PeerLeft,
    ProtocolError,
    SampleList,
    Welcome,
    decode_block,
    decode_message,
    decode_samples,
    encode_block,
    encode_message,
    encode_samples,
    encode_solid_angle_runs,
)
from protocol.messages import Message, MESSAGE_TYPES

REASONS = {"bad_framing", "too_large", "bad_msgpack", "bad_version", "unknown_type", "missing_field",
           "bad_field", "non_finite", "count_mismatch", "unknown_encoding", "topic_mismatch"}  # fmt: skip

_rng = np.random.default_rng(3)
SEEDS = [
    Hello("node-a", "t1", downlink_bytes_per_s=64000),
    Welcome("t1", "node-a", "ep", 1, ("b", "c"), 1000, 3000),
    SampleList(node_id="node-a", target_id="t1", sequence=9, capture_time_ms=1765530000000, max_age_ms=500,
               viewpoint=(0.1, 0.2, 0.3), view_direction=(0.0, 0.6, 0.8), count=5,
               block=encode_samples(_rng.normal(size=(5, 3)), _rng.random((5, 3)))),
    SampleList(node_id="node-a", target_id="t1", sequence=10, capture_time_ms=1765530000000, max_age_ms=500,
               viewpoint=(0.1, 0.2, 0.3), view_direction=(0.0, 0.6, 0.8), encoding=DENSE_ENCODING, count=40,
               block=encode_block(_rng.normal(size=(40, 3)), _rng.random((40, 3)), encoding=DENSE_ENCODING)[0],
               solid_angle_runs=encode_solid_angle_runs([30, 10], [1e-4, 2e-4], [1.0, 3.0])),
    Welcome("t1", "node-a", "ep", 1, ("b", "c"), 1000, 3000, SAMPLE_ENCODINGS, "select"),
    Heartbeat("node-a", "t1", 123),
    HostHeartbeat("t1", "node-a", "ep", 5, ("b",), 1, 2),
    Leave("node-a", "t1"),
    PeerJoined("t1", "b", "ep"),
    PeerLeft("t1", "b", "ep", "timeout"),
]  # fmt: skip
SEED_FRAMES = [encode_message(m) for m in SEEDS]

FUZZ = settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def decode_or_reason(frames):
    """Decode; a failure must be a ProtocolError with a known reason (anything else propagates)."""
    try:
        msg = decode_message(frames)
    except ProtocolError as exc:
        assert exc.reason in REASONS, exc.reason
        assert "\n" not in str(exc)
        return exc.reason
    assert isinstance(msg, Message)
    if isinstance(msg, SampleList):  # a message that decodes is fully usable
        d, c = decode_block(msg.block, msg.count, msg.encoding)
        assert np.isfinite(d).all() and np.isfinite(c).all()
    return msg


@FUZZ
@given(st.sampled_from(SEED_FRAMES), st.data())
def test_mutated_bytes_of_valid_messages(frames, data):
    body = bytearray(frames[1])
    for _ in range(data.draw(st.integers(1, 6))):
        op = data.draw(st.sampled_from(["flip", "set", "insert", "delete", "truncate"]))
        i = data.draw(st.integers(0, max(len(body) - 1, 0)))
        if op == "flip" and body:
            body[i] ^= 1 << data.draw(st.integers(0, 7))
        elif op == "set" and body:
            body[i] = data.draw(st.integers(0, 255))
        elif op == "insert":
            body[i:i] = data.draw(st.binary(min_size=1, max_size=9))
        elif op == "delete" and body:
            del body[i : i + data.draw(st.integers(1, 9))]
        elif op == "truncate":
            del body[i:]
    topic = frames[0] if data.draw(st.booleans()) else data.draw(st.binary(max_size=70))
    decode_or_reason([topic, bytes(body)])


@FUZZ
@given(st.lists(st.one_of(st.binary(max_size=300), st.none(), st.integers(), st.text(max_size=5)), max_size=4))
def test_random_frames(frames):
    decode_or_reason(frames)


@FUZZ
@given(st.one_of(st.none(), st.integers(), st.binary(max_size=10), st.text(max_size=10), st.floats(),
                 st.dictionaries(st.text(max_size=3), st.integers(), max_size=3)))  # fmt: skip
def test_non_sequence_frames(frames):
    decode_or_reason(frames)


msgpack_values = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-(2**63), 2**64 - 1), st.floats(), st.text(max_size=70),
              st.binary(max_size=40)),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8), inner, max_size=5),
    max_leaves=8,
)  # fmt: skip


@settings(FUZZ, max_examples=150)
@given(st.sampled_from(SEEDS), st.data())
def test_valid_bodies_with_fields_of_wrong_type(seed, data):
    body = msgpack.unpackb(encode_message(seed)[1], raw=False)
    keys = list(body)
    for _ in range(data.draw(st.integers(1, 3))):
        key = data.draw(st.sampled_from(keys) | st.text(max_size=8))
        if data.draw(st.integers(0, 5)) == 0:
            body.pop(key, None)
        else:
            body[key] = data.draw(msgpack_values)
    decode_or_reason([seed.target_id.encode(), msgpack.packb(body, use_bin_type=True)])


@settings(FUZZ, max_examples=120)
@given(st.sampled_from(sorted(MESSAGE_TYPES)), st.data())
def test_random_maps(type_name, data):
    """Maps of the right type whose keys are mostly real field names, with arbitrary values."""
    names = [f.name for f in dataclasses.fields(MESSAGE_TYPES[type_name])]
    keys = st.sampled_from(names + ["v", "type"]) | st.text(max_size=6)
    fields = data.draw(st.dictionaries(keys, msgpack_values, max_size=len(names) + 2))
    body = {"v": 1, "type": type_name} | fields
    decode_or_reason([b"t1", msgpack.packb(body, use_bin_type=True)])


@FUZZ
@given(st.binary(max_size=400))
def test_random_body_bytes(body):
    decode_or_reason([b"t1", body])


@pytest.mark.parametrize(
    "value",
    [math.nan, math.inf, -math.inf, 1e308 * 10, 2**64 - 1, -(2**63), 2**63, True, None, [], {}, b"\x00", "x" * 100],
)
@pytest.mark.parametrize("field", ["viewpoint", "view_direction", "sequence", "count", "max_age_ms", "block"])
def test_special_values_in_sample_list(field, value):
    body = msgpack.unpackb(SEED_FRAMES[2][1], raw=False)
    body[field] = value
    assert isinstance(decode_or_reason([b"t1", msgpack.packb(body, use_bin_type=True)]), str)
    if field in ("viewpoint", "view_direction"):  # one bad component among finite ones
        body[field] = [0.0, value, 1.0]
        assert isinstance(decode_or_reason([b"t1", msgpack.packb(body, use_bin_type=True)]), str)


@pytest.mark.parametrize("count", [0, 4, 6, 65536, 65537, 2**32, 2**64 - 1])
def test_huge_counts_and_truncated_blocks(count):
    body = msgpack.unpackb(SEED_FRAMES[2][1], raw=False)
    body["count"] = count
    reason = decode_or_reason([b"t1", msgpack.packb(body, use_bin_type=True)])
    assert reason == ("count_mismatch" if count <= 65536 else "too_large")
    body["count"] = 5
    body["block"] = body["block"][:-3]
    assert decode_or_reason([b"t1", msgpack.packb(body, use_bin_type=True)]) == "count_mismatch"


@pytest.mark.parametrize(
    "body, reason",
    [
        (b"\x91" * 100_000, "bad_msgpack"),  # nesting deeper than msgpack's stack
        (b"\xdd\xff\xff\xff\xff", "bad_msgpack"),  # array claiming 4 G entries
        (b"\xc6\xff\xff\xff\xff", "bad_msgpack"),  # bin claiming 4 GiB
        (b"\xd6\xff\x00\x00\x00\x00", "bad_framing"),  # a msgpack timestamp, not a map
        (b"\xc7\x01\x05a", "bad_msgpack"),  # ext type
        (b"\x80", "bad_version"),  # empty map
        (b"\x81\xa1v\xc7\x01\x05a", "bad_msgpack"),  # ext inside the map
        (b"\x82\xa1v\x01\x01\x02", "bad_msgpack"),  # int map key (strict_map_key)
        (b"\x82\xa1v\x01\xc4\x01k\x02", "bad_msgpack"),  # bin map key
        (b"\x81\xa1v\x01\xc0", "bad_msgpack"),  # trailing data
        (msgpack.packb({"v": 1, "type": "leave", "node_id": "n", "target_id": "t1", "node_id\x00": 1}), "ok"),
        (b"\x82\xa1v\x01\xa4type\xa5hel\xfflo", "bad_msgpack"),  # invalid UTF-8 in a str
    ],
)
def test_hostile_bodies(body, reason):
    got = decode_or_reason([b"t1", body])
    assert (got == reason) if reason != "ok" else isinstance(got, Leave)


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=200), st.integers(-3, 40) | st.sampled_from([2**40, 2**64]))
def test_decode_samples_random(block, count):
    try:
        d, c = decode_samples(block, count)
    except ProtocolError as exc:
        assert exc.reason in ("count_mismatch", "bad_field")
        return
    assert d.shape == c.shape == (count, 3)
    assert np.isfinite(d).all() and np.isfinite(c).all() and (c >= 0).all()


@pytest.mark.parametrize("count", [0, 39, 41, 65536, 65537])
def test_dense_lists_with_wrong_counts_and_truncated_blocks(count):
    body = msgpack.unpackb(SEED_FRAMES[3][1], raw=False)
    body["count"], body["solid_angle_runs"] = count, b""
    reason = decode_or_reason([b"t1", msgpack.packb(body, use_bin_type=True)])
    assert reason == ("count_mismatch" if count <= 65536 else "too_large")
    body["count"] = 40
    for cut in (1, 9, len(body["block"]) - 1):
        short = dict(body, block=body["block"][:-cut])
        assert decode_or_reason([b"t1", msgpack.packb(short, use_bin_type=True)]) == "count_mismatch"
