"""Message types, wire framing and sizes: round trips, validation, canonical encoding."""

import dataclasses
import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import protocol
from protocol import (
    MAX_MESSAGE_BYTES,
    MAX_SAMPLES_PER_LIST,
    PROTOCOL_VERSION,
    SAMPLE_ENCODING,
    Hello,
    HostHeartbeat,
    Heartbeat,
    Leave,
    PeerJoined,
    PeerLeft,
    ProtocolError,
    SampleList,
    Welcome,
    decode_message,
    encode_gain_report,
    encode_message,
    encode_samples,
    encode_solid_angle_runs,
    frames_wire_bytes,
    list_wire_bytes,
)

ids = st.text(alphabet="abcXYZ019_.-", min_size=1, max_size=64)
uints = st.integers(0, 2**63 - 1)
ms = st.integers(1, 2**31 - 1)
finite = st.floats(-1e6, 1e6, allow_nan=False)
vec3 = st.tuples(finite, finite, finite)
unit3 = vec3.filter(lambda v: math.hypot(*v) > 1e-3).map(lambda v: tuple(x / math.hypot(*v) for x in v))
id_lists = st.lists(ids, max_size=20).map(tuple)


@st.composite
def sample_lists(draw):
    n = draw(st.integers(0, 40))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    block = encode_samples(rng.normal(size=(n, 3)) + 1e-3, rng.random((n, 3)) * 10)
    return SampleList(node_id=draw(ids), target_id=draw(ids), sequence=draw(uints),
                      capture_time_ms=draw(uints), max_age_ms=draw(ms), viewpoint=draw(vec3),
                      view_direction=draw(unit3), count=n, block=block)  # fmt: skip


messages = st.one_of(
    st.builds(Hello, ids, ids, st.integers(1, 65535), id_lists.filter(lambda t: len(t) <= 16), ms, ms, uints),
    st.builds(Welcome, ids, ids, ids, st.integers(1, 65535), id_lists, ms, ms),
    sample_lists(),
    st.builds(Heartbeat, ids, ids, uints),
    st.builds(HostHeartbeat, ids, ids, ids, uints, id_lists, uints, uints),
    st.builds(Leave, ids, ids),
    st.builds(PeerJoined, ids, ids, ids),
    st.builds(PeerLeft, ids, ids, ids, ids),
)


def make_list(count=3, **kw):
    args = dict(node_id="n1", target_id="t1", sequence=1, capture_time_ms=1765530000000, max_age_ms=1000,
                viewpoint=(0.0, 0.1, 0.5), view_direction=(0.0, 0.0, -1.0), count=count,
                block=encode_samples(np.tile([[0.0, 0.0, 1.0]], (count, 1)), np.ones((count, 3))))  # fmt: skip
    args.update(kw)
    return SampleList(**args)


@settings(max_examples=300, deadline=None)
@given(messages)
def test_round_trip_every_type(msg):
    frames = encode_message(msg)
    assert len(frames) == 2 and frames[0] == msg.target_id.encode()
    back = decode_message(frames)
    assert back == msg and type(back) is type(msg)
    assert encode_message(back) == frames  # canonical
    body = msgpack.unpackb(frames[1], raw=False)
    assert body["v"] == PROTOCOL_VERSION and body["type"] == msg.TYPE
    assert list(body)[2:] == [f.name for f in dataclasses.fields(msg)]


def test_public_api_matches_contract():
    expected = {"PROTOCOL_VERSION", "ProtocolError", "Hello", "Welcome", "SampleList", "Heartbeat",
                "HostHeartbeat", "Leave", "PeerJoined", "PeerLeft", "encode_message", "decode_message",
                "encode_samples", "decode_samples", "SAMPLE_ENCODING", "BYTES_PER_SAMPLE",
                "MAX_MESSAGE_BYTES", "MAX_SAMPLES_PER_LIST", "list_wire_bytes", "MAX_SOLID_ANGLE_RUNS",
                "encode_solid_angle_runs", "decode_solid_angle_runs", "solid_angles_from_runs",
                "encode_gain_report", "decode_gain_report"}  # fmt: skip
    assert expected <= set(protocol.__all__)
    assert all(hasattr(protocol, name) for name in protocol.__all__)
    assert SAMPLE_ENCODING == "oct16_rgb9e5" and protocol.BYTES_PER_SAMPLE == 8
    assert issubclass(ProtocolError, ValueError)


def test_defaults_match_contract():
    h = Hello("n1", "t1")
    assert (h.protocol_version, h.decodes, h.max_age_ms, h.heartbeat_interval_ms, h.downlink_bytes_per_s) == (
        PROTOCOL_VERSION, (SAMPLE_ENCODING,), 1000, 1000, 0)  # fmt: skip
    assert make_list().encoding == SAMPLE_ENCODING


def test_messages_are_frozen_and_slotted():
    h = Hello("n1", "t1")
    with pytest.raises(dataclasses.FrozenInstanceError):
        h.node_id = "other"
    assert not hasattr(h, "__dict__")
    assert hash(h) == hash(Hello("n1", "t1"))


def test_constructor_coerces_friendly_types():
    m = make_list(sequence=np.int64(7), viewpoint=np.array([1, 2, 3], np.float32),
                  view_direction=np.array([0.0, 1.0, 0.0]), block=bytearray(make_list().block))  # fmt: skip
    assert m.sequence == 7 and type(m.sequence) is int
    assert m.viewpoint == (1.0, 2.0, 3.0) and all(type(x) is float for x in m.viewpoint)
    assert type(m.block) is bytes
    w = Welcome("t1", "n1", "e1", 1, ["b", "a"], 1000, 3000)
    assert w.peers == ("b", "a")
    assert HostHeartbeat("t1", "n1", "e1", 5, frozenset({"b", "a"}), 0, 0).peers == ("a", "b")
    assert Hello("n1", "t1", downlink_bytes_per_s=64000.4).downlink_bytes_per_s == 64000


@pytest.mark.parametrize(
    "build, reason",
    [
        (lambda: Hello("", "t1"), "bad_field"),
        (lambda: Hello("n" * 65, "t1"), "bad_field"),
        (lambda: Hello("n 1", "t1"), "bad_field"),
        (lambda: Hello("nö", "t1"), "bad_field"),
        (lambda: Hello(b"n1", "t1"), "bad_field"),
        (lambda: Hello("n1", "t1", max_age_ms=0), "bad_field"),
        (lambda: Hello("n1", "t1", max_age_ms=True), "bad_field"),
        (lambda: Hello("n1", "t1", max_age_ms=1.0), "bad_field"),
        (lambda: Hello("n1", "t1", protocol_version=0), "bad_field"),
        (lambda: Hello("n1", "t1", decodes="oct16_rgb9e5"), "bad_field"),
        (lambda: Hello("n1", "t1", decodes=("x",) * 17), "too_large"),
        (lambda: Hello("n1", "t1", downlink_bytes_per_s=-1), "bad_field"),
        (lambda: Hello("n1", "t1", downlink_bytes_per_s=math.inf), "non_finite"),
        (lambda: Heartbeat("n1", "t1", -1), "bad_field"),
        (lambda: Heartbeat("n1", "t1", 2**63), "bad_field"),
        (lambda: Welcome("t1", "n1", "e1", 1, ("p",) * 1025, 1000, 3000), "too_large"),
        (lambda: Welcome("t1", "n1", "e1", 1, ("ok", "not ok"), 1000, 3000), "bad_field"),
        (lambda: PeerLeft("t1", "n1", "e1", ""), "bad_field"),
        (lambda: make_list(viewpoint=(0, math.nan, 0)), "non_finite"),
        (lambda: make_list(viewpoint=(0, 0)), "bad_field"),
        (lambda: make_list(viewpoint=(0, 2e6, 0)), "bad_field"),
        (lambda: make_list(viewpoint=b"abc"), "bad_field"),
        (lambda: make_list(viewpoint=(0, "1", 0)), "bad_field"),
        (lambda: make_list(view_direction=(0, 0, 2)), "bad_field"),
        (lambda: make_list(view_direction=(0, 0, math.inf)), "non_finite"),
        (lambda: make_list(count=4, block=make_list(3).block), "count_mismatch"),
        (lambda: make_list(count=MAX_SAMPLES_PER_LIST + 1, block=b""), "too_large"),
        (lambda: make_list(encoding="raw_f32"), "unknown_encoding"),
        (lambda: make_list(block="text"), "bad_field"),
    ],
)
def test_constructor_validation(build, reason):
    with pytest.raises(ProtocolError) as info:
        build()
    assert info.value.reason == reason
    assert "\n" not in str(info.value) and str(info.value).startswith(reason)


def test_decode_accepts_buffer_frames_and_ignores_unknown_fields():
    msg = make_list()
    topic, body = encode_message(msg)
    assert decode_message((bytearray(topic), memoryview(body))) == msg
    extended = msgpack.unpackb(body, raw=False) | {"future_field": {"x": [1, 2]}}
    assert decode_message([topic, msgpack.packb(extended)]) == msg


def test_decode_fills_defaults_for_absent_fields():
    body = msgpack.unpackb(encode_message(Hello("n1", "t1", max_age_ms=5))[1], raw=False)
    del body["decodes"], body["downlink_bytes_per_s"]
    assert decode_message([b"t1", msgpack.packb(body)]) == Hello("n1", "t1", max_age_ms=5)


@pytest.mark.parametrize("v", [True, 1.0, "1", None, 0, 2])
def test_version_must_be_integer_one(v):
    body = msgpack.unpackb(encode_message(Leave("n1", "t1"))[1], raw=False)
    if v is None:
        del body["v"]
    else:
        body["v"] = v
    with pytest.raises(ProtocolError) as info:
        decode_message([b"t1", msgpack.packb(body)])
    assert info.value.reason == "bad_version"


def test_size_cap():
    big = b"t1", b"\x00" * MAX_MESSAGE_BYTES
    with pytest.raises(ProtocolError) as info:
        decode_message(big)
    assert info.value.reason == "too_large"
    full = make_list(MAX_SAMPLES_PER_LIST)  # the biggest legal list fits
    assert sum(map(len, encode_message(full))) <= MAX_MESSAGE_BYTES
    assert decode_message(encode_message(full)) == full


def test_encode_rejects_non_messages():
    with pytest.raises(TypeError):
        encode_message({"type": "hello"})


@settings(max_examples=60, deadline=None)
@given(st.sampled_from([0, 1, 2, 31, 32, 33, 255, 8191, 8192, 4000, 65535, 65536]) | st.integers(0, 70000),
       ids, ids)  # fmt: skip
def test_list_wire_bytes_is_exact(count, node_id, target_id):
    count = min(count, MAX_SAMPLES_PER_LIST)
    msg = make_list(count, node_id=node_id, target_id=target_id, sequence=2**40, capture_time_ms=0)
    frames = encode_message(msg)
    assert list_wire_bytes(count, node_id=node_id, target_id=target_id) == frames_wire_bytes(frames)
    if count >= 3:  # with solid-angle runs and a gain report
        peers = tuple(f"{node_id[:60]}-{k}" for k in range(3))
        msg = dataclasses.replace(
            msg,
            solid_angle_runs=encode_solid_angle_runs([1, 1, count - 2], [1e-4, 2e-4, 3e-4]),
            gain_peers=peers,
            gain_report=encode_gain_report(np.zeros((3, 3)), np.ones((3, 3))),
        )
        assert list_wire_bytes(
            count, node_id=node_id, target_id=target_id, solid_angle_runs=3, gain_peers=peers
        ) == frames_wire_bytes(encode_message(msg))


def test_wire_bytes_include_zmtp_headers():
    frames = [b"t" * 255, b"x" * 256]
    assert frames_wire_bytes(frames) == 255 + 2 + 256 + 9
    per_sample = list_wire_bytes(4000, node_id="node-1", target_id="table") / 4000
    assert 8.0 < per_sample < 8.1  # GLEAM's Unity client: 16 bytes per sample
    # Solid angles in 16 runs and a gain report on two peers: within 1 % of that.
    full = list_wire_bytes(
        4000, node_id="node-1", target_id="table", solid_angle_runs=16, gain_peers=("node-2", "node-3")
    )
    assert full / 4000 < 1.01 * per_sample


@pytest.mark.parametrize("count", [-1, 1.5, True])
def test_list_wire_bytes_rejects_bad_count(count):
    with pytest.raises(ValueError):
        list_wire_bytes(count, node_id="n", target_id="t")


@pytest.mark.parametrize(
    "count, node_id, target_id, runs, peers",
    [
        (0, "a", "b", 0, ()),
        (4000, "node-1", "table", 0, ()),
        (4000, "node-1", "table", 16, ("node-2", "node-3")),
        (65536, "n" * 64, "t" * 40, 40, tuple(f"p{k}" * 20 for k in range(17))),
    ],
)
def test_protocol_md_size_formula(count, node_id, target_id, runs, peers):
    n, t = len(node_id), len(target_id)
    bin_header = lambda k: 2 if k < 2**8 else 3 if k < 2**16 else 5  # noqa: E731
    str_header = lambda k: 1 if k < 32 else 2  # noqa: E731
    zmtp = lambda k: 2 if k <= 255 else 9  # noqa: E731
    body = 8 * count + bin_header(8 * count) + 299 + str_header(n) + n + str_header(t) + t
    body += (
        12 * runs
        + bin_header(12 * runs)
        + (1 if len(peers) < 16 else 3)
        + sum(str_header(len(p)) + len(p) for p in peers)
    )
    body += 24 * len(peers) + bin_header(24 * len(peers))
    assert list_wire_bytes(
        count, node_id=node_id, target_id=target_id, solid_angle_runs=runs, gain_peers=peers
    ) == t + zmtp(t) + body + zmtp(body)


def test_protocol_package_is_pure():
    """Importing protocol pulls in no sockets, event loop or OpenCV (it is sans-IO)."""
    import subprocess
    import sys

    code = "import sys, protocol; print(sorted(m for m in ('zmq', 'asyncio', 'cv2', 'protocol.bandwidth') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "[]"


def test_list_fields_are_checked():
    runs = encode_solid_angle_runs([2, 1], [1e-4, 2e-4], [1.0, 3.0])
    report = encode_gain_report(np.zeros((1, 3)), np.full((1, 3), 0.01))
    ok = make_list(3, solid_angle_runs=runs, gain_peers=("n2",), gain_report=report)
    assert decode_message(encode_message(ok)) == ok
    for kw, reason in (
        (dict(solid_angle_runs=runs[:-1]), "bad_field"),
        (dict(solid_angle_runs=encode_solid_angle_runs([2], [1e-4])), "count_mismatch"),
        (dict(gain_peers=("n1",), gain_report=report), "bad_field"),  # the sender itself
        (dict(gain_peers=("n2", "n2"), gain_report=report + report), "bad_field"),
        (dict(gain_peers=("n2",), gain_report=report[:-4]), "bad_field"),
        (dict(gain_peers=("n2",), gain_report=np.full(6, np.nan, "<f4").tobytes()), "non_finite"),
    ):
        with pytest.raises(ProtocolError) as info:
            make_list(3, **kw)
        assert info.value.reason == reason, kw
