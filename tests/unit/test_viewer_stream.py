"""The viewer's map stream messages, serve addresses and the host dashboard's rates (pure functions)."""

from __future__ import annotations

import json
import socket

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gleam_host.dashboard import node_rows
from gleam_node import cli
from gleam_node.mapping import cubemap, lighting
from gleam_common.http import is_loopback_host, parse_serve_address
from gleam_node.viewer.stream import (
    FLOAT16_MAX,
    faces_float16_bytes,
    faces_from_payload,
    map_frame,
    pack_mask,
    unpack_mask,
)


def _faces(r: int = 8, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.gamma(1.0, 1.0, size=(6, r, r, 3)).astype(np.float32)


def test_payload_is_little_endian_float16_in_face_row_col_channel_order():
    faces = _faces()
    payload = faces_float16_bytes(faces)
    assert len(payload) == 6 * 8 * 8 * 3 * 2
    raw = np.frombuffer(payload, dtype="<f2")
    # Element (face 2, row 3, col 5, channel 1) sits at its C-order offset.
    assert raw[((2 * 8 + 3) * 8 + 5) * 3 + 1] == np.float16(faces[2, 3, 5, 1])
    np.testing.assert_allclose(faces_from_payload(payload, 8), faces, rtol=2**-10)


def test_values_beyond_float16_are_clipped_not_inf():
    faces = _faces()
    faces[0, 0, 0] = 1e6
    out = faces_from_payload(faces_float16_bytes(faces), 8)
    assert np.all(np.isfinite(out)) and out[0, 0, 0, 0] == FLOAT16_MAX


def test_payload_of_the_wrong_size_is_refused():
    with pytest.raises(ValueError, match="expected 9216"):
        faces_from_payload(b"\0" * 10, 16)


@settings(max_examples=30, deadline=None)
@given(st.integers(1, 12), st.integers(0, 2**32 - 1))
def test_mask_round_trips(r, seed):
    mask = np.random.default_rng(seed).random((6, r, r)) < 0.4
    assert np.array_equal(unpack_mask(pack_mask(mask), r), mask)


def test_header_carries_sh9_light_and_coverage_of_the_faces():
    faces = _faces(16)
    mask = np.zeros((6, 16, 16), bool)
    mask[4] = True  # only +Z measured: one sixth of the sphere
    frame = map_frame(faces, mask, time_s=12.5, extra={"node_id": "n"})
    h = json.loads(json.dumps(frame.header, allow_nan=False))
    assert h["type"] == "map" and h["time_s"] == 12.5 and h["face_size"] == 16 and h["node_id"] == "n"
    assert h["byte_length"] == len(frame.payload) == 6 * 16 * 16 * 3 * 2
    np.testing.assert_allclose(h["sh9"], lighting.sh9_coefficients(faces), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(h["light"]["direction"], lighting.dominant_light(faces).direction, atol=1e-5)
    assert h["coverage"]["measured_fraction"] == pytest.approx(1 / 6, abs=1e-4)


def test_y_up_frame_rotates_faces_like_the_output_files():
    faces = _faces(8)
    frame = map_frame(faces, np.ones((6, 8, 8), bool), time_s=0.0, frame="y_up")
    expected = cubemap.rotate_cubemap(faces, cubemap.TARGET_TO_Y_UP)
    np.testing.assert_allclose(faces_from_payload(frame.payload, 8), expected, rtol=2**-10)
    assert frame.header["frame"] == "y_up"
    with pytest.raises(ValueError, match="frame"):
        map_frame(faces, np.ones((6, 8, 8), bool), time_s=0.0, frame="z-down")


@pytest.mark.parametrize(
    "text, expected",
    [
        ("8080", ("127.0.0.1", 8080)),
        ("0", ("127.0.0.1", 0)),
        ("0.0.0.0:80", ("0.0.0.0", 80)),
        ("localhost:9000", ("localhost", 9000)),
        ("[::1]:8080", ("::1", 8080)),
    ],
)
def test_serve_addresses(text, expected):
    assert parse_serve_address(text) == expected


@pytest.mark.parametrize("text", ["", "host:", "80:80:80", "99999", "http://x:80", "8080x"])
def test_bad_serve_addresses_name_the_flag(text):
    with pytest.raises(ValueError, match="--serve"):
        parse_serve_address(text)


def test_loopback_hosts():
    assert is_loopback_host("127.0.0.1") and is_loopback_host("::1") and is_loopback_host("localhost")
    assert (
        not is_loopback_host("0.0.0.0") and not is_loopback_host("192.168.1.2") and not is_loopback_host("example.org")
    )


def test_node_cli_bad_serve_flag_is_exit_2(capsys):
    assert cli.main(["run", "--camera", "synthetic", "--serve", "nope", "--once"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--serve 'nope'" in err[0]


def test_node_cli_serve_port_in_use_is_exit_2(capsys):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        assert cli.main(["run", "--camera", "synthetic", "--serve", str(port), "--once"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"--serve 127.0.0.1:{port}" in err[0]


def test_dashboard_rows_give_rates_and_link_states():
    prev = {
        "targets": {"t": ["a", "b"]},
        "nodes": {
            "a": {
                "target_id": "t",
                "lists_in": 10,
                "bytes_in": 1000,
                "lists_out": 5,
                "bytes_out": 500,
                "left_reason": None,
            },
            "b": {"target_id": "t", "lists_in": 0, "bytes_in": 0, "lists_out": 0, "bytes_out": 0, "left_reason": None},
        },
    }
    cur = {
        "targets": {"t": ["a"]},
        "nodes": {
            "a": {
                "target_id": "t",
                "lists_in": 15,
                "bytes_in": 3000,
                "lists_out": 9,
                "bytes_out": 900,
                "left_reason": None,
            },
            "b": {
                "target_id": "t",
                "lists_in": 0,
                "bytes_in": 0,
                "lists_out": 0,
                "bytes_out": 0,
                "left_reason": "timeout",
            },
        },
    }
    rows = {r["node_id"]: r for r in node_rows(prev, cur, 2.0)}
    assert rows["a"]["state"] == "joined" and rows["b"]["state"] == "left (timeout)"
    assert rows["a"]["bytes_in_per_s"] == 1000.0 and rows["a"]["lists_out_per_s"] == 2.0
    assert node_rows(None, cur, 0.0)[0]["bytes_in_per_s"] is None  # no rate before a second snapshot
