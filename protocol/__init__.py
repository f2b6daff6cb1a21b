"""gleam wire protocol: message types, [topic, msgpack] framing, and the sample block codecs.

Pure: no sockets, event loops or clocks (times are passed in by the caller). The specification
for other implementations is PROTOCOL.md next to this file.
"""

from .errors import ProtocolError
from .list_fields import (
    MAX_SOLID_ANGLE_RUNS,
    decode_gain_report,
    decode_solid_angle_runs,
    encode_gain_report,
    encode_solid_angle_runs,
    solid_angles_from_runs,
)
from .messages import (
    MAX_SAMPLES_PER_LIST,
    PROTOCOL_VERSION,
    Hello,
    HostHeartbeat,
    Heartbeat,
    Leave,
    Message,
    PeerJoined,
    PeerLeft,
    SampleList,
    Welcome,
)
from .dense import DENSE_ENCODING
from .samples import (
    BYTES_PER_SAMPLE,
    SAMPLE_ENCODING,
    SAMPLE_ENCODINGS,
    check_block,
    decode_block,
    decode_samples,
    encode_block,
    encode_samples,
)
from .wire import MAX_MESSAGE_BYTES, decode_message, encode_message, frames_wire_bytes, list_wire_bytes

__all__ = [
    "PROTOCOL_VERSION",
    "ProtocolError",
    "Message",
    "Hello",
    "Welcome",
    "SampleList",
    "Heartbeat",
    "HostHeartbeat",
    "Leave",
    "PeerJoined",
    "PeerLeft",
    "encode_message",
    "decode_message",
    "encode_samples",
    "decode_samples",
    "SAMPLE_ENCODING",
    "DENSE_ENCODING",
    "SAMPLE_ENCODINGS",
    "encode_block",
    "decode_block",
    "check_block",
    "BYTES_PER_SAMPLE",
    "MAX_MESSAGE_BYTES",
    "MAX_SAMPLES_PER_LIST",
    "list_wire_bytes",
    "frames_wire_bytes",
    "MAX_SOLID_ANGLE_RUNS",
    "encode_solid_angle_runs",
    "decode_solid_angle_runs",
    "solid_angles_from_runs",
    "encode_gain_report",
    "decode_gain_report",
]
