"""Write the golden vectors in protocol/vectors/ (``python -m protocol.vectors_gen [DIR]``).

Each vector is two files:

- ``<name>.frames``: the ZeroMQ multipart message as a msgpack array of bin, one per frame;
- ``<name>.json``: ``{"name", "description", "valid", "canonical", "frames_hex",
  "message" | "reason", "samples"?}`` -- the decoded content (``message`` holds "type" and every
  field; ``block`` as hex), or for an invalid vector the expected ``ProtocolError.reason``.
  SampleList vectors add ``samples``: the encoder ``input``, ``block_order`` (the block's sample i
  is input sample ``block_order[i]``: hpx_lc_rice sorts within runs) and the ``decoded`` float32
  values in block order.

A ``canonical`` vector is byte-exactly what encode_message writes; a non-canonical valid vector
(msgpack from another encoder, minimal ints) must decode but is not what we would write.
Deterministic: no clock, no randomness.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import sys
from dataclasses import fields

import msgpack
import numpy as np

from . import (
    DENSE_ENCODING,
    PROTOCOL_VERSION,
    SAMPLE_ENCODING,
    SAMPLE_ENCODINGS,
    Hello,
    HostHeartbeat,
    Heartbeat,
    Leave,
    PeerJoined,
    PeerLeft,
    SampleList,
    Welcome,
    decode_block,
    decode_gain_report,
    encode_block,
    encode_gain_report,
    encode_message,
    encode_samples,
    encode_solid_angle_runs,
    solid_angles_from_runs,
)
from .list_fields import decode_solid_angle_runs
from .messages import MESSAGE_TYPES, Message

VECTORS_DIR = pathlib.Path(__file__).resolve().parent / "vectors"

# Inputs chosen to hit the codec's corners: axes (exact), lower hemisphere folds, the extremes of
# the radiance range, clamping above 65408, negatives -> 0, black, a rounding bump of the exponent.
SAMPLE_DIRECTIONS = [
    [0.0, 0.0, 1.0],
    [0.0, 0.0, -1.0],
    [1.0, 0.0, 0.0],
    [0.0, -1.0, 0.0],
    [1.0, 2.0, -2.0],
    [-0.3, 0.4, 0.5],
    [0.6, -0.7, -0.1],
    [-1.0, -1.0, 1.0],
]
SAMPLE_RADIANCE = [
    [1.0, 0.5, 0.25],
    [2.0**-14, 2.0**-14, 2.0**-14],
    [2.0**14, 1.0, 0.0],
    [100000.0, -1.0, 3.0],
    [0.0, 0.0, 0.0],
    [0.99999, 0.001, 0.2],
    [0.0031308, 12.5, 7.75],
    [511.9, 511.9, 0.5],
]


# The 8 samples' solid angles and weights in three runs (exact in float32), and a gain report on
# two peers.
SOLID_ANGLE_RUNS = ([3, 4, 1], [2.0**-14, 1.5 * 2.0**-13, 2.0**-10], [1.0, 4.5, 1.0])
GAIN_PEERS = ("node-b", "node_c.2")
GAIN_LOG = [[0.5, -0.25, 0.125], [-1.0, 0.0, 0.75]]
GAIN_SIGMA = [[0.0078125, 0.015625, 0.03125], [0.0625, 0.125, 0.25]]


def _sample_list(**kw) -> SampleList:
    d = np.array(SAMPLE_DIRECTIONS)
    c = np.array(SAMPLE_RADIANCE)
    base = dict(
        node_id="node-a",
        target_id="table.1",
        sequence=42,
        capture_time_ms=1765530000123,
        max_age_ms=1500,
        viewpoint=(0.25, -0.5, 0.4),
        view_direction=(-0.4242640687119285, 0.565685424949238, -0.7071067811865476),
        count=len(d),
        block=encode_samples(d, c),
        solid_angle_runs=encode_solid_angle_runs(*SOLID_ANGLE_RUNS),
        gain_peers=GAIN_PEERS,
        gain_report=encode_gain_report(GAIN_LOG, GAIN_SIGMA),
    )
    base.update(kw)
    return SampleList(**base)


def _dense_sample_list(**kw) -> SampleList:
    """The same 8 samples in ``hpx_lc_rice`` at HEALPix order 9, sorted within the same 3 runs."""
    block, _ = encode_block(
        np.array(SAMPLE_DIRECTIONS),
        np.array(SAMPLE_RADIANCE),
        encoding=DENSE_ENCODING,
        segments=SOLID_ANGLE_RUNS[0],
        order=DENSE_VECTOR_ORDER,
    )
    return _sample_list(encoding=DENSE_ENCODING, block=block, **kw)


DENSE_VECTOR_ORDER = 9


def message_to_json(msg: Message) -> dict:
    """Message -> JSON-able dict: {"type", field: value}; tuples -> lists, block -> hex."""
    out = {"type": msg.TYPE}
    for f in fields(msg):
        v = getattr(msg, f.name)
        if f.name in ("block", "solid_angle_runs", "gain_report"):
            out[f"{f.name}_hex"] = v.hex()
        else:
            out[f.name] = list(v) if isinstance(v, tuple) else v
    return out


def message_from_json(obj: dict) -> Message:
    """Inverse of message_to_json."""
    obj = dict(obj)
    cls = MESSAGE_TYPES[obj.pop("type")]
    for name in ("block", "solid_angle_runs", "gain_report"):
        if f"{name}_hex" in obj:
            obj[name] = bytes.fromhex(obj.pop(f"{name}_hex"))
    return cls(**obj)


def _body(msg: Message, **changes) -> dict:
    """The body as a plain dict (for hand-made variants), with ``changes`` applied."""
    body = msgpack.unpackb(encode_message(msg)[1], raw=False)
    for k, v in changes.items():
        if v is _DELETE:
            del body[k]
        else:
            body[k] = v
    return body


_DELETE = object()


def _frames_from(topic: str, body) -> list[bytes]:
    return [topic.encode(), msgpack.packb(body, use_bin_type=True)]


def build_vectors() -> list[dict]:
    """All vectors as dicts: name, description, frames, and message or reason."""
    hello = Hello(
        node_id="node-a",
        target_id="table.1",
        protocol_version=PROTOCOL_VERSION,
        decodes=SAMPLE_ENCODINGS,
        max_age_ms=1500,
        heartbeat_interval_ms=1000,
        downlink_bytes_per_s=64000,
    )
    sl = _sample_list()
    dense = _dense_sample_list()
    welcome = Welcome(
        target_id="table.1",
        node_id="node-a",
        host_epoch="3f9a2c1e7b5d4a60",
        protocol_version=PROTOCOL_VERSION,
        peers=("node-b", "node_c.2"),
        heartbeat_interval_ms=1000,
        heartbeat_timeout_ms=3000,
        decodes=SAMPLE_ENCODINGS,
        forward="select",
    )
    host_hb = HostHeartbeat(
        target_id="table.1",
        node_id="node-a",
        host_epoch="3f9a2c1e7b5d4a60",
        sent_time_ms=1765530001500,
        peers=("node-b",),
        dropped_lists_for_you=3,
        queued_lists_for_you=1,
        dropped_lists_from_you=2,
    )
    valid = [
        ("hello", "Hello with a 64 kB/s downlink cap", hello),
        (
            "welcome",
            "Welcome listing two peers, from a host that takes both encodings and selects what each downlink carries",
            welcome,
        ),
        (
            "sample_list",
            "SampleList of 8 samples covering the codec's corner cases, their solid angles in 3 "
            "runs, and a gain report on 2 peers",
            sl,
        ),
        (
            "sample_list_dense",
            "The same SampleList in hpx_lc_rice (HEALPix order 9): the samples sorted by "
            "direction within each of the 3 runs",
            dense,
        ),
        (
            "sample_list_empty",
            "SampleList with no samples",
            _sample_list(count=0, block=b"", sequence=0, solid_angle_runs=b""),
        ),
        (
            "sample_list_clipped",
            "SampleList whose last 3 samples are clipped (lower bounds)",
            _sample_list(clipped_count=3),
        ),
        (
            "sample_list_dense_clipped",
            "The dense SampleList whose last sample (its own run, so it stays last "
            "when the runs are sorted by direction) is clipped",
            _dense_sample_list(clipped_count=1),
        ),
        ("heartbeat", "Node heartbeat", Heartbeat(node_id="node-a", target_id="table.1", sent_time_ms=1765530001000)),
        (
            "host_heartbeat",
            "Host heartbeat to node-a reporting 3 lists dropped for its downlink and 2 of its own "
            "over its ingress budget",
            host_hb,
        ),
        ("leave", "Node leaving", Leave(node_id="node-a", target_id="table.1")),
        (
            "peer_joined",
            "node-b joined",
            PeerJoined(target_id="table.1", node_id="node-b", host_epoch="3f9a2c1e7b5d4a60"),
        ),
        (
            "peer_left",
            "node-b timed out",
            PeerLeft(target_id="table.1", node_id="node-b", host_epoch="3f9a2c1e7b5d4a60", reason="timeout"),
        ),
    ]
    vectors = []
    for name, desc, msg in valid:
        vectors.append({"name": name, "description": desc, "valid": True, "canonical": True,
                        "frames": encode_message(msg), "message": msg})  # fmt: skip

    # Valid but not canonical: minimal msgpack ints/floats, keys in another order, an unknown extra
    # key (ignored) and an omitted field that has a default (Hello.decodes).
    body = _body(hello, decodes=_DELETE, x_future_field=[1, 2, 3])
    body = dict(reversed(list(body.items())))
    vectors.append({
        "name": "hello_minimal_msgpack",
        "description": "Hello packed by a generic msgpack encoder: minimal ints, reordered keys, "
        "an unknown extra key (ignored), decodes omitted (defaults to [\"oct16_rgb9e5\"])",
        "valid": True, "canonical": False,
        "frames": _frames_from("table.1", body), "message": dataclasses.replace(hello, decodes=(SAMPLE_ENCODING,)),
    })  # fmt: skip
    # A host from before the dense encoding and --forward: decodes and forward absent (defaults).
    old_welcome = dataclasses.replace(welcome, decodes=(SAMPLE_ENCODING,), forward="all")
    vectors.append({
        "name": "welcome_without_relay_fields",
        "description": "Welcome of a host that predates decodes and forward (absent: it takes oct16_rgb9e5 "
        "only and relays every list)",
        "valid": True, "canonical": False,
        "frames": _frames_from("table.1", _body(old_welcome, decodes=_DELETE, forward=_DELETE)),
        "message": old_welcome,
    })  # fmt: skip
    # A host from before dropped_lists_from_you: the field is absent and defaults to 0.
    old_hb = dataclasses.replace(host_hb, dropped_lists_from_you=0)
    vectors.append({
        "name": "host_heartbeat_without_from_you",
        "description": "HostHeartbeat of a host that predates dropped_lists_from_you (absent: defaults to 0)",
        "valid": True, "canonical": False,
        "frames": _frames_from("table.1", _body(old_hb, dropped_lists_from_you=_DELETE)), "message": old_hb,
    })  # fmt: skip

    # A sender from before the solid-angle runs and gain reports (and clipped_count): the fields are
    # absent (defaults).
    old_sl = dataclasses.replace(sl, solid_angle_runs=b"", gain_peers=(), gain_report=b"")
    vectors.append({
        "name": "sample_list_without_list_fields",
        "description": "SampleList of a sender that predates solid_angle_runs, gain_peers, gain_report and "
        "clipped_count (absent: unknown solid angles, no report, none clipped)",
        "valid": True, "canonical": False,
        "frames": _frames_from("table.1", _body(old_sl, solid_angle_runs=_DELETE, gain_peers=_DELETE,
                                                gain_report=_DELETE, clipped_count=_DELETE)),
        "message": old_sl,
    })  # fmt: skip
    # A sender from before clipped_count only: the field is absent and defaults to 0.
    vectors.append({
        "name": "sample_list_without_clipped_count",
        "description": "SampleList of a sender that predates clipped_count (absent: defaults to 0)",
        "valid": True, "canonical": False,
        "frames": _frames_from("table.1", _body(sl, clipped_count=_DELETE)), "message": sl,
    })  # fmt: skip

    invalid = [
        ("bad_version", "v = 2", _frames_from("table.1", _body(hello, v=2)), "bad_version"),
        ("unknown_type", 'type = "gossip"', _frames_from("table.1", _body(hello, type="gossip")), "unknown_type"),
        ("missing_field", "Heartbeat without sent_time_ms",
         _frames_from("table.1", _body(Heartbeat("node-a", "table.1", 5), sent_time_ms=_DELETE)), "missing_field"),
        ("bad_field_id", "node_id with a space",
         _frames_from("table.1", _body(hello, node_id="node a")), "bad_field"),
        ("bad_field_type", "sequence as a string",
         _frames_from("table.1", _body(sl, sequence="42")), "bad_field"),
        ("non_finite", "viewpoint with NaN",
         _frames_from("table.1", _body(sl, viewpoint=[0.0, math.nan, 0.0])), "non_finite"),
        ("count_mismatch", "count 9 with an 8-sample block",
         _frames_from("table.1", _body(sl, count=9)), "count_mismatch"),
        ("too_many_samples", "count 65537 (over MAX_SAMPLES_PER_LIST)",
         _frames_from("table.1", _body(sl, count=65537)), "too_large"),
        ("clipped_over_count", "clipped_count 9 with count 8",
         _frames_from("table.1", _body(sl, clipped_count=9)), "bad_field"),
        ("unknown_encoding", 'encoding "png"',
         _frames_from("table.1", _body(sl, encoding="png")), "unknown_encoding"),
        ("runs_count_mismatch", "solid-angle runs covering 7 of the 8 samples",
         _frames_from("table.1", _body(sl, solid_angle_runs=encode_solid_angle_runs([3, 4], [1e-4, 2e-4]))),
         "count_mismatch"),
        ("runs_non_finite", "a solid-angle run of NaN sr",
         _frames_from("table.1", _body(sl, solid_angle_runs=bytes.fromhex("08000000") + np.float32(np.nan).tobytes()
                                       + np.float32(1.0).tobytes())), "non_finite"),
        ("runs_zero_weight", "a solid-angle run of weight 0",
         _frames_from("table.1", _body(sl, solid_angle_runs=bytes.fromhex("08000000") + np.float32(1e-4).tobytes()
                                       + np.float32(0.0).tobytes())), "bad_field"),
        ("dense_truncated", "an hpx_lc_rice block one byte short",
         _frames_from("table.1", _body(dense, block=dense.block[:-1])), "count_mismatch"),
        ("dense_order", "an hpx_lc_rice block at HEALPix order 14 (at most 13)",
         _frames_from("table.1", _body(dense, block=bytes([14]) + dense.block[1:])), "bad_field"),
        ("dense_long_code", "an hpx_lc_rice block of one sample whose first code is 32 ones (at most 31)",
         _frames_from("table.1", _body(dense, count=1, solid_angle_runs=b"", block=bytes(5) + (5).to_bytes(4, "little")
                                       + b"\xff\xff\xff\xff\x00")), "bad_field"),
        ("gain_report_length", "a gain report of 2 peers' bytes for 1 peer",
         _frames_from("table.1", _body(sl, gain_peers=["node-b"])), "bad_field"),
        ("topic_mismatch", "topic table.2, target_id table.1",
         [b"table.2", encode_message(hello)[1]], "topic_mismatch"),
        ("bad_msgpack", "body truncated by one byte", [b"table.1", encode_message(hello)[1][:-1]], "bad_msgpack"),
        ("bad_framing", "three frames", encode_message(hello) + [b""], "bad_framing"),
        ("body_not_map", "body is a msgpack array", [b"table.1", msgpack.packb([1, "hello"])], "bad_framing"),
    ]  # fmt: skip
    for name, desc, frames, reason in invalid:
        vectors.append({"name": f"invalid_{name}", "description": desc, "valid": False,
                        "frames": frames, "reason": reason})  # fmt: skip
    return vectors


def vector_json(v: dict) -> dict:
    out = {"name": v["name"], "description": v["description"], "valid": v["valid"]}
    if v["valid"]:
        out["canonical"] = v["canonical"]
    out["frames_hex"] = [f.hex() for f in v["frames"]]
    if not v["valid"]:
        out["reason"] = v["reason"]
        return out
    msg = v["message"]
    out["message"] = message_to_json(msg)
    if isinstance(msg, SampleList):
        d, c = decode_block(msg.block, msg.count, msg.encoding)
        n = msg.count
        runs = solid_angles_from_runs(msg.solid_angle_runs, n)
        # The block's sample i is input sample block_order[i] (hpx_lc_rice sorts within the runs).
        _, order = encode_block(
            np.array(SAMPLE_DIRECTIONS[:n]).reshape(-1, 3),
            np.array(SAMPLE_RADIANCE[:n]).reshape(-1, 3),
            encoding=msg.encoding,
            order=DENSE_VECTOR_ORDER,
            segments=None if runs is None else decode_solid_angle_runs(msg.solid_angle_runs, n)[0],
        )
        out["samples"] = {
            "input": {"directions": SAMPLE_DIRECTIONS[:n], "radiance": SAMPLE_RADIANCE[:n]},
            "block_order": [int(i) for i in order],
            "decoded": {
                "directions": d.astype(float).tolist(),
                "radiance": c.astype(float).tolist(),
                "solid_angle_sr": None if runs is None else runs[0].astype(float).tolist(),
                "weight": None if runs is None else runs[1].astype(float).tolist(),
            },
        }
        lg, sg = decode_gain_report(msg.gain_report, len(msg.gain_peers))
        out["gain_report"] = {
            "peers": list(msg.gain_peers),
            "log_gain": lg.astype(float).tolist(),
            "sigma_log": sg.astype(float).tolist(),
        }
    return out


def write_vectors(out_dir: pathlib.Path = VECTORS_DIR) -> list[pathlib.Path]:
    """(Re)write every vector into ``out_dir``; returns the written paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for v in build_vectors():
        frames_path = out_dir / f"{v['name']}.frames"
        frames_path.write_bytes(msgpack.packb(list(v["frames"]), use_bin_type=True))
        json_path = out_dir / f"{v['name']}.json"
        json_path.write_text(json.dumps(vector_json(v), indent=1) + "\n")
        written += [frames_path, json_path]
    return written


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    out_dir = pathlib.Path(argv[0]) if argv else VECTORS_DIR
    paths = write_vectors(out_dir)
    print(f"wrote {len(paths)} files to {out_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
