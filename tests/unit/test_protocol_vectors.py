"""Golden vectors in protocol/vectors/, checked both ways (bytes -> content, content -> bytes)."""

import json
import pathlib

import msgpack
import numpy as np
import pytest

from protocol import (
    DENSE_ENCODING,
    ProtocolError,
    SampleList,
    decode_block,
    decode_message,
    encode_block,
    encode_message,
    solid_angles_from_runs,
)
from protocol.list_fields import decode_solid_angle_runs
from protocol.messages import MESSAGE_TYPES
from protocol.vectors_gen import VECTORS_DIR, build_vectors, message_from_json, vector_json

NAMES = sorted(p.stem for p in VECTORS_DIR.glob("*.json"))
VALID = [n for n in NAMES if not n.startswith("invalid_")]
INVALID = [n for n in NAMES if n.startswith("invalid_")]


def load(name):
    meta = json.loads((VECTORS_DIR / f"{name}.json").read_text())
    frames = msgpack.unpackb((VECTORS_DIR / f"{name}.frames").read_bytes())
    assert isinstance(frames, list) and all(isinstance(f, bytes) for f in frames)
    assert [f.hex() for f in frames] == meta["frames_hex"]
    return meta, frames


def test_there_is_a_vector_for_every_type_and_some_invalid_ones():
    types = {json.loads((VECTORS_DIR / f"{n}.json").read_text())["message"]["type"] for n in VALID}
    assert types == set(MESSAGE_TYPES)
    assert len(INVALID) >= 8


def test_files_are_what_the_generator_writes():
    """The checked-in vectors equal a fresh run of ``python -m protocol.vectors_gen``."""
    built = {v["name"]: v for v in build_vectors()}
    assert sorted(built) == NAMES
    for name, v in built.items():
        assert (VECTORS_DIR / f"{name}.frames").read_bytes() == msgpack.packb(list(v["frames"]), use_bin_type=True)
        assert json.loads((VECTORS_DIR / f"{name}.json").read_text()) == json.loads(json.dumps(vector_json(v)))


@pytest.mark.parametrize("name", VALID)
def test_valid_vector(name):
    meta, frames = load(name)
    expected = message_from_json(meta["message"])
    assert decode_message(frames) == expected
    if meta["canonical"]:
        assert encode_message(expected) == frames
    if isinstance(expected, SampleList):
        d, c = decode_block(expected.block, expected.count, expected.encoding)
        decoded = meta["samples"]["decoded"]
        np.testing.assert_array_equal(d, np.array(decoded["directions"], np.float32).reshape(-1, 3))
        np.testing.assert_array_equal(c, np.array(decoded["radiance"], np.float32).reshape(-1, 3))
        inp = meta["samples"]["input"]
        runs = solid_angles_from_runs(expected.solid_angle_runs, expected.count)
        segments = None if runs is None else decode_solid_angle_runs(expected.solid_angle_runs, expected.count)[0]
        block, order = encode_block(
            np.array(inp["directions"]).reshape(-1, 3),
            np.array(inp["radiance"]).reshape(-1, 3),
            encoding=expected.encoding,
            segments=segments,
            order=expected.block[0] if expected.encoding == DENSE_ENCODING and expected.count else 10,
        )
        assert block == expected.block and order.tolist() == meta["samples"]["block_order"]


@pytest.mark.parametrize("name", INVALID)
def test_invalid_vector(name):
    meta, frames = load(name)
    with pytest.raises(ProtocolError) as info:
        decode_message(frames)
    assert info.value.reason == meta["reason"]


def test_vectors_dir_is_the_package_one():
    assert VECTORS_DIR == pathlib.Path(__file__).resolve().parents[2] / "protocol" / "vectors"


def test_protocol_md_documents_every_type_and_field():
    """Guard against the spec drifting from the code: every type and field name appears in it."""
    import dataclasses

    from protocol import MAX_MESSAGE_BYTES, MAX_SAMPLES_PER_LIST

    spec = (VECTORS_DIR.parent / "PROTOCOL.md").read_text()
    for type_name, cls in MESSAGE_TYPES.items():
        assert f"`{type_name}`" in spec, type_name
        for f in dataclasses.fields(cls):
            assert f"| `{f.name}`" in spec, (type_name, f.name)
    assert f"{MAX_MESSAGE_BYTES:,}" in spec and f"{MAX_SAMPLES_PER_LIST}" in spec
