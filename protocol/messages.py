"""Protocol message types: frozen, slotted dataclasses that validate themselves on construction.

Every message is checked in ``__post_init__`` (the same code path for messages we build and
messages we decode), so an instance that exists is valid. Light coercion happens there: sequences
become tuples, numpy scalars become ``int``/``float``, bytes-like blocks become ``bytes``.
Times are integer milliseconds on the sender's clock (unix epoch ms), supplied by the caller.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field, fields
from typing import ClassVar

import numpy as np

from .errors import ProtocolError
from .list_fields import decode_gain_report, decode_solid_angle_runs
from .samples import SAMPLE_ENCODING, SAMPLE_ENCODINGS, check_block

__all__ = [
    "PROTOCOL_VERSION",
    "MAX_SAMPLES_PER_LIST",
    "MAX_PEERS",
    "MAX_DECODES",
    "KNOWN_ENCODINGS",
    "FORWARD_MODES",
    "Message",
    "Hello",
    "Welcome",
    "SampleList",
    "Heartbeat",
    "HostHeartbeat",
    "Leave",
    "PeerJoined",
    "PeerLeft",
    "MESSAGE_TYPES",
]

PROTOCOL_VERSION = 1  # major version, sent as "v" in every body
MAX_SAMPLES_PER_LIST = 65536  # 512 KiB of oct16_rgb9e5 block
MAX_PEERS = 1024  # length cap of peer lists in Welcome/HostHeartbeat
MAX_DECODES = 16  # length cap of Hello.decodes
KNOWN_ENCODINGS = frozenset(SAMPLE_ENCODINGS)
FORWARD_MODES = ("select", "all")  # how a host relays lists (Welcome.forward)

_UINT63_MAX = 2**63 - 1  # ints fit a signed 64-bit integer in every language
_UINT31_MAX = 2**31 - 1
_UNIT_TOLERANCE = 1e-3  # |‖view_direction‖ - 1| allowed
MAX_VIEWPOINT_M = 1e6  # |viewpoint component| cap: keeps float32 consumers finite, flags garbage
_ID_RE = re.compile(r"[A-Za-z0-9_.\-]{1,64}")


# --- field checkers: (class name, field name, value) -> coerced value, or ProtocolError ---------


def _where(msg: str, name: str) -> str:
    return f"{msg}.{name}"


def _check_id(msg: str, name: str, value) -> str:
    if not isinstance(value, str):
        raise ProtocolError("bad_field", f"{_where(msg, name)} must be a string, got {type(value).__name__}")
    if not _ID_RE.fullmatch(value):
        raise ProtocolError(
            "bad_field", f"{_where(msg, name)} must be 1-64 chars of [A-Za-z0-9_.-], got {value[:80]!r}"
        )
    return value


def _check_uint(msg: str, name: str, value, lo: int = 0, hi: int = _UINT63_MAX) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ProtocolError("bad_field", f"{_where(msg, name)} must be an integer, got {type(value).__name__}")
    value = int(value)
    if not lo <= value <= hi:
        reason = "too_large" if name == "count" and value > hi else "bad_field"
        raise ProtocolError(reason, f"{_where(msg, name)} = {value} is outside [{lo}, {hi}]")
    return value


def _check_rate(msg: str, name: str, value) -> int:
    """Bytes per second: an int on the wire; finite non-negative floats are rounded (parse_rate)."""
    if isinstance(value, (float, np.floating)) and not isinstance(value, bool):
        if not math.isfinite(value):
            raise ProtocolError("non_finite", f"{_where(msg, name)} must be finite, got {value}")
        if value < 0 or value > _UINT63_MAX:
            raise ProtocolError("bad_field", f"{_where(msg, name)} = {value} is outside [0, 2^63-1]")
        return int(round(float(value)))
    return _check_uint(msg, name, value)


def _check_vec3(msg: str, name: str, value) -> tuple[float, float, float]:
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise ProtocolError("bad_field", f"{_where(msg, name)} must be a sequence of 3 numbers")
    out = []
    for x in value:
        if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, float, np.integer, np.floating)):
            raise ProtocolError("bad_field", f"{_where(msg, name)} must hold numbers, got {type(x).__name__}")
        x = float(x)
        if not math.isfinite(x):
            raise ProtocolError("non_finite", f"{_where(msg, name)} must be finite, got {x}")
        out.append(x)
    return (out[0], out[1], out[2])


def _check_position(msg: str, name: str, value) -> tuple[float, float, float]:
    v = _check_vec3(msg, name, value)
    if max(abs(x) for x in v) > MAX_VIEWPOINT_M:
        raise ProtocolError("bad_field", f"{_where(msg, name)} {v} is beyond {MAX_VIEWPOINT_M:g} m")
    return v


def _check_unit3(msg: str, name: str, value) -> tuple[float, float, float]:
    v = _check_vec3(msg, name, value)
    norm = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if abs(norm - 1.0) > _UNIT_TOLERANCE:
        raise ProtocolError("bad_field", f"{_where(msg, name)} must be a unit vector, has length {norm:.6g}")
    return v


def _check_ids(msg: str, name: str, value, max_len: int = MAX_PEERS) -> tuple[str, ...]:
    if isinstance(value, (frozenset, set)):
        value = sorted(value)
    if not isinstance(value, (list, tuple)):
        raise ProtocolError("bad_field", f"{_where(msg, name)} must be a list of ids, got {type(value).__name__}")
    if len(value) > max_len:
        raise ProtocolError("too_large", f"{_where(msg, name)} has {len(value)} entries, max {max_len}")
    return tuple(_check_id(msg, f"{name}[{i}]", x) for i, x in enumerate(value))


def _check_block(msg: str, name: str, value) -> bytes:
    if isinstance(value, bytes):
        return value
    if isinstance(value, (bytearray, memoryview)):
        return bytes(value)
    raise ProtocolError("bad_field", f"{_where(msg, name)} must be bytes, got {type(value).__name__}")


# Wire kinds: how a field is packed (see wire.py) and checked. "uint" fields are packed as uint64.
_CHECKS = {
    "id": _check_id,
    "uint": _check_uint,
    "version": lambda m, n, v: _check_uint(m, n, v, 1, 65535),
    "ms": lambda m, n, v: _check_uint(m, n, v, 1, _UINT31_MAX),
    "count": lambda m, n, v: _check_uint(m, n, v, 0, MAX_SAMPLES_PER_LIST),
    "rate": _check_rate,
    "position": _check_position,
    "unit3": _check_unit3,
    "ids": _check_ids,
    "decodes": lambda m, n, v: _check_ids(m, n, v, MAX_DECODES),
    "bin": _check_block,
}
# How each kind is written: "str", "uint", "float3", "strs", "bin".
PACK_KIND = {
    "id": "str", "uint": "uint", "version": "uint", "ms": "uint", "count": "uint", "rate": "uint",
    "position": "float3", "unit3": "float3", "ids": "strs", "decodes": "strs", "bin": "bin",
}  # fmt: skip


class Message:
    """Base of all messages. Subclasses set ``TYPE`` (wire name) and ``KINDS`` (field -> kind)."""

    __slots__ = ()
    TYPE: ClassVar[str]
    KINDS: ClassVar[dict[str, str]]

    def __post_init__(self) -> None:
        name = type(self).__name__
        for f in fields(self):
            checked = _CHECKS[self.KINDS[f.name]](name, f.name, getattr(self, f.name))
            object.__setattr__(self, f.name, checked)
        self._check_message()

    def _check_message(self) -> None:
        """Cross-field checks (overridden where needed)."""


@dataclass(frozen=True, slots=True)
class Hello(Message):
    """Node -> host: join ``target_id`` (and re-join after a host restart)."""

    node_id: str
    target_id: str
    protocol_version: int = PROTOCOL_VERSION
    decodes: tuple[str, ...] = (SAMPLE_ENCODING,)
    max_age_ms: int = 1000
    heartbeat_interval_ms: int = 1000
    downlink_bytes_per_s: int = 0  # 0 = uncapped

    TYPE: ClassVar[str] = "hello"
    KINDS: ClassVar[dict[str, str]] = {
        "node_id": "id", "target_id": "id", "protocol_version": "version", "decodes": "decodes",
        "max_age_ms": "ms", "heartbeat_interval_ms": "ms", "downlink_bytes_per_s": "rate",
    }  # fmt: skip


@dataclass(frozen=True, slots=True)
class Welcome(Message):
    """Host -> node: joined; ``peers`` are the other live nodes on the target; ``decodes``: the sample
    encodings the host takes in lists (a node sends one of them); ``forward``: "select" when the host
    chooses what each downlink carries (a node then sends at its full uplink), else "all"."""

    target_id: str
    node_id: str
    host_epoch: str
    protocol_version: int
    peers: tuple[str, ...]
    heartbeat_interval_ms: int
    heartbeat_timeout_ms: int
    decodes: tuple[str, ...] = (SAMPLE_ENCODING,)  # the list encodings the host relays (older hosts: oct16 only)
    forward: str = "all"  # how the host relays lists: "all", or "select" (it fills each downlink itself)

    TYPE: ClassVar[str] = "welcome"
    KINDS: ClassVar[dict[str, str]] = {
        "target_id": "id", "node_id": "id", "host_epoch": "id", "protocol_version": "version",
        "peers": "ids", "heartbeat_interval_ms": "ms", "heartbeat_timeout_ms": "ms", "decodes": "decodes",
        "forward": "id",
    }  # fmt: skip


@dataclass(frozen=True, slots=True, kw_only=True)
class SampleList(Message):
    """Node -> host -> other nodes: one list of radiance samples.

    viewpoint: camera centre in the target frame (m); view_direction: unit optical axis in the
    target frame; block: ``count`` samples in ``encoding`` (see protocol.samples).
    solid_angle_runs: the samples' solid angles as runs (protocol.list_fields; empty = unknown);
    gain_peers, gain_report: the sender's gain estimate of each of these peers (list_fields);
    clipped_count: the last so many samples are clipped (saturated pixels: lower bounds).
    """

    node_id: str
    target_id: str
    sequence: int
    capture_time_ms: int
    max_age_ms: int
    viewpoint: tuple[float, float, float]
    view_direction: tuple[float, float, float]
    encoding: str = SAMPLE_ENCODING
    count: int
    block: bytes = field(repr=False)  # kept out of repr: log lines stay short
    solid_angle_runs: bytes = field(default=b"", repr=False)
    gain_peers: tuple[str, ...] = ()
    gain_report: bytes = field(default=b"", repr=False)
    clipped_count: int = 0  # the last so many samples are lower bounds; absent (older senders): 0

    TYPE: ClassVar[str] = "sample_list"
    KINDS: ClassVar[dict[str, str]] = {
        "node_id": "id", "target_id": "id", "sequence": "uint", "capture_time_ms": "uint",
        "max_age_ms": "ms", "viewpoint": "position", "view_direction": "unit3", "encoding": "id",
        "count": "count", "block": "bin", "solid_angle_runs": "bin", "gain_peers": "ids", "gain_report": "bin",
        "clipped_count": "count",
    }  # fmt: skip

    @classmethod
    def unchecked(cls, **values) -> SampleList:
        """A SampleList built without its checks, for a part of a list that was checked when it
        arrived (the host's forwarded parts: the same header, a block just packed from its samples,
        runs recounted): checking would parse the block again, most of the host's CPU per part.
        Every field must be given."""
        msg = object.__new__(cls)
        for f in fields(cls):
            object.__setattr__(msg, f.name, values[f.name])
        return msg

    def _check_message(self) -> None:
        if self.encoding not in KNOWN_ENCODINGS:
            raise ProtocolError("unknown_encoding", f"SampleList.encoding {self.encoding!r} is not known")
        if self.clipped_count > self.count:
            raise ProtocolError(
                "bad_field", f"SampleList.clipped_count {self.clipped_count} is more than count {self.count}"
            )
        try:
            check_block(self.block, self.count, self.encoding)
        except ProtocolError as exc:
            raise ProtocolError(exc.reason, f"SampleList.block: {exc.detail}") from None
        decode_solid_angle_runs(self.solid_angle_runs, self.count, "SampleList.solid_angle_runs")
        if len(set(self.gain_peers)) != len(self.gain_peers) or self.node_id in self.gain_peers:
            raise ProtocolError("bad_field", "SampleList.gain_peers must be distinct peers, not the sender")
        decode_gain_report(self.gain_report, len(self.gain_peers), "SampleList.gain_report")


@dataclass(frozen=True, slots=True)
class Heartbeat(Message):
    """Node -> host, every heartbeat interval."""

    node_id: str
    target_id: str
    sent_time_ms: int

    TYPE: ClassVar[str] = "heartbeat"
    KINDS: ClassVar[dict[str, str]] = {"node_id": "id", "target_id": "id", "sent_time_ms": "uint"}


@dataclass(frozen=True, slots=True)
class HostHeartbeat(Message):
    """Host -> one node (``node_id`` is the recipient), every heartbeat interval."""

    target_id: str
    node_id: str
    host_epoch: str
    sent_time_ms: int
    peers: tuple[str, ...]
    dropped_lists_for_you: int
    queued_lists_for_you: int
    dropped_lists_from_you: int = 0  # the recipient's own lists over its ingress budget, since join

    TYPE: ClassVar[str] = "host_heartbeat"
    KINDS: ClassVar[dict[str, str]] = {
        "target_id": "id", "node_id": "id", "host_epoch": "id", "sent_time_ms": "uint",
        "peers": "ids", "dropped_lists_for_you": "uint", "queued_lists_for_you": "uint",
        "dropped_lists_from_you": "uint",
    }  # fmt: skip


@dataclass(frozen=True, slots=True)
class Leave(Message):
    """Node -> host: leaving the target now."""

    node_id: str
    target_id: str

    TYPE: ClassVar[str] = "leave"
    KINDS: ClassVar[dict[str, str]] = {"node_id": "id", "target_id": "id"}


@dataclass(frozen=True, slots=True)
class PeerJoined(Message):
    """Host -> the other nodes of the target: ``node_id`` joined."""

    target_id: str
    node_id: str
    host_epoch: str

    TYPE: ClassVar[str] = "peer_joined"
    KINDS: ClassVar[dict[str, str]] = {"target_id": "id", "node_id": "id", "host_epoch": "id"}


@dataclass(frozen=True, slots=True)
class PeerLeft(Message):
    """Host -> the other nodes of the target: ``node_id`` left (reason e.g. "leave", "timeout")."""

    target_id: str
    node_id: str
    host_epoch: str
    reason: str

    TYPE: ClassVar[str] = "peer_left"
    KINDS: ClassVar[dict[str, str]] = {
        "target_id": "id", "node_id": "id", "host_epoch": "id", "reason": "id",
    }  # fmt: skip


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.TYPE: cls for cls in (Hello, Welcome, SampleList, Heartbeat, HostHeartbeat, Leave, PeerJoined, PeerLeft)
}
for _cls in MESSAGE_TYPES.values():  # the schema must describe exactly the dataclass fields
    assert list(_cls.KINDS) == [f.name for f in fields(_cls)], _cls
