"""Wire framing: ``[topic, body]`` multipart frames, body = msgpack map. Pure, no sockets.

The encoder writes a canonical msgpack form -- map keys in schema order, every integer as
uint64 (0xcf), every float as float64 (0xcb), str/bin/array/map headers as small as their length
allows -- so a message's size depends only on its string lengths and counts (``list_wire_bytes``
is exact) and golden vectors are byte-stable. The decoder accepts any valid msgpack.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import MISSING, fields

import msgpack

from .errors import ProtocolError
from .list_fields import GAIN_REPORT_BYTES, SOLID_ANGLE_RUN_BYTES
from .messages import MESSAGE_TYPES, PACK_KIND, PROTOCOL_VERSION, Message, SampleList
from .samples import BYTES_PER_SAMPLE, SAMPLE_ENCODING

__all__ = [
    "MAX_MESSAGE_BYTES",
    "encode_message",
    "decode_message",
    "frames_wire_bytes",
    "list_wire_bytes",
]

MAX_MESSAGE_BYTES = 1 << 20  # 1 MiB: topic + body together; a full 65536-sample list is ~512 KiB

_U64 = struct.Struct(">Q")
_F64 = struct.Struct(">d")


# --- canonical msgpack writer -------------------------------------------------------------------


def _str_header(n: int) -> bytes:
    if n < 32:
        return bytes((0xA0 | n,))
    if n < 0x100:
        return bytes((0xD9, n))
    if n < 0x10000:
        return b"\xda" + n.to_bytes(2, "big")
    return b"\xdb" + n.to_bytes(4, "big")


def _bin_header(n: int) -> bytes:
    if n < 0x100:
        return bytes((0xC4, n))
    if n < 0x10000:
        return b"\xc5" + n.to_bytes(2, "big")
    return b"\xc6" + n.to_bytes(4, "big")


def _array_header(n: int) -> bytes:
    if n < 16:
        return bytes((0x90 | n,))
    if n < 0x10000:
        return b"\xdc" + n.to_bytes(2, "big")
    return b"\xdd" + n.to_bytes(4, "big")


def _map_header(n: int) -> bytes:
    if n < 16:
        return bytes((0x80 | n,))
    if n < 0x10000:
        return b"\xde" + n.to_bytes(2, "big")
    return b"\xdf" + n.to_bytes(4, "big")


def _pack_str(s: str) -> bytes:
    b = s.encode("utf-8")
    return _str_header(len(b)) + b


def _pack_value(kind: str, value) -> list[bytes]:
    if kind == "str":
        return [_pack_str(value)]
    if kind == "uint":
        return [b"\xcf", _U64.pack(value)]
    if kind == "float3":
        return [b"\x93"] + [b"\xcb" + _F64.pack(x) for x in value]
    if kind == "strs":
        return [_array_header(len(value))] + [_pack_str(s) for s in value]
    if kind == "bin":
        return [_bin_header(len(value)), value]
    raise AssertionError(kind)


def _encode_body(msg: Message) -> bytes:
    flds = fields(msg)
    parts = [_map_header(2 + len(flds)), b"\xa1v", b"\xcf", _U64.pack(PROTOCOL_VERSION)]
    parts += [b"\xa4type", _pack_str(msg.TYPE)]
    for f in flds:
        parts.append(_pack_str(f.name))
        parts += _pack_value(PACK_KIND[msg.KINDS[f.name]], getattr(msg, f.name))
    return b"".join(parts)


def encode_message(msg: Message) -> list[bytes]:
    """Message -> ``[topic, body]``: topic = target_id as UTF-8, body = canonical msgpack map."""
    if not isinstance(msg, Message) or type(msg) not in MESSAGE_TYPES.values():
        raise TypeError(f"encode_message: not a protocol message: {type(msg).__name__}")
    frames = [msg.target_id.encode("utf-8"), _encode_body(msg)]
    size = len(frames[0]) + len(frames[1])
    if size > MAX_MESSAGE_BYTES:
        raise ProtocolError("too_large", f"{type(msg).__name__} is {size} bytes, max {MAX_MESSAGE_BYTES}")
    return frames


# --- decoding ------------------------------------------------------------------------------------


def _ext_hook(code: int, data: bytes):
    raise ValueError(f"msgpack ext type {code} is not used by this protocol")


def _as_buffer(frame, index: int):
    if isinstance(frame, bytes):
        return frame
    try:
        return memoryview(frame)  # bytearray, memoryview, zmq.Frame: zero-copy
    except TypeError:
        raise ProtocolError("bad_framing", f"frame {index} is {type(frame).__name__}, not bytes-like") from None


def _nbytes(buf) -> int:
    return len(buf) if isinstance(buf, bytes) else buf.nbytes


def decode_message(frames: Sequence[bytes]) -> Message:
    """``[topic, body]`` -> validated message. Raises only ProtocolError (``.reason`` set).

    Checks, in order: 2 frames (bad_framing), total size (too_large), msgpack (bad_msgpack),
    body is a map (bad_framing), "v" (bad_version), "type" (unknown_type), every field
    (missing_field / bad_field / non_finite / too_large / count_mismatch / unknown_encoding),
    then topic == target_id (topic_mismatch). Unknown extra keys are ignored; absent fields that
    have a default take it (so older senders stay compatible).
    """
    if isinstance(frames, (bytes, bytearray, memoryview, str)) or not isinstance(frames, Sequence):
        raise ProtocolError("bad_framing", f"expected a sequence of 2 frames, got {type(frames).__name__}")
    if len(frames) != 2:
        raise ProtocolError("bad_framing", f"expected 2 frames [topic, body], got {len(frames)}")
    topic_buf = _as_buffer(frames[0], 0)
    body_buf = _as_buffer(frames[1], 1)
    size = _nbytes(topic_buf) + _nbytes(body_buf)
    if size > MAX_MESSAGE_BYTES:
        raise ProtocolError("too_large", f"message is {size} bytes, max {MAX_MESSAGE_BYTES}")
    try:
        topic = bytes(topic_buf).decode("utf-8")
    except UnicodeDecodeError:
        raise ProtocolError("bad_framing", "topic frame is not valid UTF-8") from None
    try:
        body = msgpack.unpackb(body_buf, raw=False, strict_map_key=True, ext_hook=_ext_hook)
    except Exception as exc:  # msgpack raises several unrelated types (ExtraData, ValueError, ...)
        raise ProtocolError("bad_msgpack", f"body is not one valid msgpack object ({type(exc).__name__})") from None
    if not isinstance(body, dict):
        raise ProtocolError("bad_framing", f"body must be a msgpack map, got {type(body).__name__}")
    if not all(type(k) is str for k in body):  # strict_map_key still lets bin keys through
        raise ProtocolError("bad_msgpack", "body map keys must all be strings")
    version = body.get("v")
    if type(version) is not int or version != PROTOCOL_VERSION:  # not bool, not 1.0
        raise ProtocolError("bad_version", f'"v" is {version!r:.40}, this peer speaks {PROTOCOL_VERSION}')
    type_name = body.get("type")
    cls = MESSAGE_TYPES.get(type_name) if isinstance(type_name, str) else None
    if cls is None:
        raise ProtocolError("unknown_type", f'"type" {type_name!r:.40} is not a known message type')
    kwargs = {}
    for f in fields(cls):
        if f.name in body:
            kwargs[f.name] = body[f.name]
        elif f.default is MISSING:
            raise ProtocolError("missing_field", f"{cls.__name__}.{f.name} is missing")
    try:
        msg = cls(**kwargs)
    except ProtocolError:
        raise
    except Exception as exc:  # defensive: a checker bug must still surface as a drop, not a crash
        raise ProtocolError("bad_field", f"{cls.__name__}: {type(exc).__name__}") from None
    if msg.target_id != topic:
        raise ProtocolError("topic_mismatch", f"topic {topic[:70]!r} != target_id {msg.target_id!r}")
    return msg


# --- sizes ---------------------------------------------------------------------------------------


def _zmtp_frame_header_bytes(n: int) -> int:
    # ZMTP 3 frame: 1 flags byte + 1-byte size (short frame, <= 255) or 8-byte size (long frame).
    return 2 if n <= 255 else 9


def frames_wire_bytes(frames: Sequence[bytes]) -> int:
    """Bytes a multipart message occupies in a ZMTP 3 stream (NULL mechanism): payload + headers.

    Excludes TCP/IP headers; CurveZMQ adds a MESSAGE command (+ ~33 bytes) per frame.
    """
    return sum(len(f) + _zmtp_frame_header_bytes(len(f)) for f in frames)


def _str_bytes(s: str) -> int:
    n = len(s.encode("utf-8"))
    return len(_str_header(n)) + n


def list_wire_bytes(
    count: int,
    *,
    node_id: str,
    target_id: str,
    solid_angle_runs: int = 0,
    gain_peers: Sequence[str] = (),
    encoding: str = SAMPLE_ENCODING,
    block_bytes: int | None = None,
) -> int:
    """Exact ZMTP bytes of a SampleList of ``count`` samples (see frames_wire_bytes), with
    ``solid_angle_runs`` runs and a gain report on ``gain_peers``: in ``oct16_rgb9e5`` (8 bytes a
    sample), or in ``encoding`` with a block of ``block_bytes`` (the dense encoding's size depends on
    the samples: the caller encodes, or estimates).

    Exact because the encoder is canonical: ints are always 9 bytes and floats 9 bytes, so only
    the id lengths, the block's size and the number of runs matter.
    """
    if isinstance(count, bool) or not isinstance(count, int) or count < 0:
        raise ValueError(f"list_wire_bytes: count must be an int >= 0, got {count!r}")
    if block_bytes is None:
        if encoding != SAMPLE_ENCODING:
            raise ValueError(f"list_wire_bytes: a {encoding} block's size depends on its samples: give block_bytes")
        block_bytes = count * BYTES_PER_SAMPLE
    block = int(block_bytes)
    runs = solid_angle_runs * SOLID_ANGLE_RUN_BYTES
    report = len(gain_peers) * GAIN_REPORT_BYTES
    body = len(_map_header(2 + len(fields(SampleList)))) + 2 + 9 + 5 + _str_bytes(SampleList.TYPE)
    values = {"node_id": _str_bytes(node_id), "target_id": _str_bytes(target_id),
              "encoding": _str_bytes(encoding), "viewpoint": 28, "view_direction": 28,
              "block": len(_bin_header(block)) + block, "solid_angle_runs": len(_bin_header(runs)) + runs,
              "gain_peers": len(_array_header(len(gain_peers))) + sum(_str_bytes(p) for p in gain_peers),
              "gain_report": len(_bin_header(report)) + report}  # fmt: skip
    for f in fields(SampleList):
        body += _str_bytes(f.name) + values.get(f.name, 9)  # 9 = uint64 fields
    topic = len(target_id.encode("utf-8"))
    return topic + _zmtp_frame_header_bytes(topic) + body + _zmtp_frame_header_bytes(body)
