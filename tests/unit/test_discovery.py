"""Discovery, pure parts: the TXT record round trip, the node's choice of host, addresses."""

from __future__ import annotations

import ipaddress

import pytest
from hypothesis import given
from hypothesis import strategies as st

from gleam_host.advertise import advertised_addresses
from gleam_node.discovery import preferred_address
from protocol import PROTOCOL_VERSION, ProtocolError
from protocol.discovery import (
    ANY_TARGET,
    HostAdvert,
    choose_host,
    decode_txt,
    encode_txt,
    public_key_fingerprint,
)

KEY_A = "rq:rM>}U?@Lns47E1%kR.o@n%FcmmsL/@{H8]yf7"  # a Z85 public key (40 characters)
KEY_B = "Yne@$w-vo<fVvi]a<NY6T1ed:M$fCG*[IaLV{hID"
FP_A, FP_B = public_key_fingerprint(KEY_A), public_key_fingerprint(KEY_B)

ids = st.from_regex(r"[A-Za-z0-9_.\-]{1,20}", fullmatch=True)


@given(st.lists(ids, max_size=6), st.integers(1, 99), st.sampled_from([None, FP_A, FP_B]))
def test_txt_round_trips_through_bytes_as_zeroconf_gives_them(targets, proto, fingerprint):
    txt = encode_txt(targets, proto, fingerprint)
    wire = {k.encode(): v.encode() for k, v in txt.items()}  # zeroconf hands back bytes keys and values
    assert all(len(k) + 1 + len(v) <= 255 for k, v in wire.items())
    got_targets, got_proto, got_fp = decode_txt(wire)
    assert got_targets == (tuple(sorted(set(targets))) or (ANY_TARGET,))
    assert got_proto == proto and got_fp == fingerprint


def test_encode_refuses_what_a_txt_string_cannot_hold_or_a_bad_id():
    with pytest.raises(ValueError, match="do not fit"):
        encode_txt([f"target-{i:02d}-" + "x" * 40 for i in range(6)], 1)
    with pytest.raises(ValueError, match="target id 'a b'"):
        encode_txt(["a b"], 1)
    with pytest.raises(ValueError, match="fingerprint"):
        encode_txt([], 1, "not-hex")


@pytest.mark.parametrize(
    "txt, reason",
    [
        ({b"targets": b"a"}, "missing_field"),
        ({b"proto": b"1"}, "missing_field"),
        ({b"proto": b"one", b"targets": b"a"}, "bad_field"),
        ({b"proto": b"1", b"targets": b"a b"}, "bad_field"),
        ({b"proto": b"1", b"targets": b""}, "bad_field"),
        ({b"proto": b"1", b"targets": b"a", b"curve": b"abc"}, "bad_field"),
        ({b"proto": None, b"targets": b"a"}, "missing_field"),  # a key without '=' (RFC 6763 6.4)
    ],
)
def test_garbage_txt_is_a_protocol_error_with_a_reason(txt, reason):
    with pytest.raises(ProtocolError) as err:
        decode_txt(txt)
    assert err.value.reason == reason


def test_unknown_txt_keys_are_ignored_and_keys_are_case_insensitive():
    assert decode_txt({b"PROTO": b"1", b"Targets": b"a,b", b"future": b"x"}) == (("a", "b"), 1, None)


def test_fingerprint_names_the_key():
    assert FP_A != FP_B and len(FP_A) == 64 and FP_A == public_key_fingerprint(KEY_A.encode())
    with pytest.raises(ValueError):
        public_key_fingerprint("short")


def _host(name, targets=("rig",), fp=None, proto=PROTOCOL_VERSION, address="10.0.0.1", port=5555):
    return HostAdvert(
        name=name, addresses=(address,), port=port, targets=tuple(targets), protocol_version=proto, key_fingerprint=fp
    )


def test_one_host_for_the_target_is_chosen_and_others_are_set_aside():
    choice = choose_host([_host("room", ("rig",)), _host("lab", ("other",))], "rig", protocol_version=1)
    assert choice.chosen.name == "room" and choice.problem(2.0) is None
    assert [a.name for a in choice.others] == ["lab"]
    assert choice.chosen.endpoint() == "tcp://10.0.0.1:5555"


def test_two_hosts_for_the_target_is_one_line_naming_both():
    choice = choose_host([_host("room-b", address="10.0.0.2"), _host("room-a")], "rig", protocol_version=1)
    assert choice.chosen is None
    line = choice.problem(2.0)
    assert "\n" not in line and "2 gleam-hosts serve target 'rig'" in line
    assert "'room-a' at tcp://10.0.0.1:5555" in line and "'room-b' at tcp://10.0.0.2:5555" in line


def test_none_found_names_what_was_seen_and_why_not():
    choice = choose_host([_host("lab", ("other",)), _host("old", proto=9)], "rig", protocol_version=1)
    line = choice.problem(2.0)
    assert choice.chosen is None and "no gleam-host for target 'rig' found in 2 s" in line
    assert "'lab' at tcp://10.0.0.1:5555 (targets other)" in line and "protocol v9, this node v1" in line
    assert "none answered" in choose_host([], "rig", protocol_version=1).problem(1.5)


def test_a_host_naming_the_target_wins_over_one_for_any_target():
    hosts = [_host("any", (ANY_TARGET,)), _host("named", ("rig",))]
    assert choose_host(hosts, "rig", protocol_version=1).chosen.name == "named"
    assert choose_host(hosts[:1], "rig", protocol_version=1).chosen.name == "any"
    two_any = [_host("any-1", (ANY_TARGET,)), _host("any-2", (ANY_TARGET,))]
    assert choose_host(two_any, "rig", protocol_version=1).chosen is None


def test_the_server_key_refuses_an_impostor_for_the_same_target():
    real, impostor, plain = _host("room", fp=FP_A), _host("impostor", fp=FP_B), _host("plain")
    choice = choose_host([impostor, real, plain], "rig", protocol_version=1, server_key_fingerprint=FP_A)
    assert choice.chosen.name == "room"
    why = dict((a.name, w) for a, w in choice.refused)
    assert set(why) == {"impostor", "plain"}
    assert FP_B[:16] in why["impostor"] and FP_A[:16] in why["impostor"] and "impostor" in why["impostor"]
    assert "no CurveZMQ key" in why["plain"]
    # A node without a server key cannot join a CurveZMQ host: refused, and told what to give.
    keyless = choose_host([real], "rig", protocol_version=1)
    assert keyless.chosen is None and "--curve-server-key" in keyless.refused[0][1]


def test_advertised_addresses_follow_the_bound_endpoint():
    interfaces = ["127.0.0.1", "192.168.1.20", "10.0.0.5"]
    assert advertised_addresses("tcp://0.0.0.0:5555", interfaces) == ["10.0.0.5", "192.168.1.20"]
    assert advertised_addresses("tcp://192.168.1.20:5555", interfaces) == ["192.168.1.20"]
    for endpoint, why in (
        ("tcp://127.0.0.1:5555", "loopback"),
        ("tcp://[::1]:5555", "IPv4 only"),
        ("tcp://0.0.0.0:5555", "no non-loopback"),
    ):
        with pytest.raises(ValueError, match=why):
            advertised_addresses(endpoint, ["127.0.0.1"])


def test_preferred_address_is_on_a_network_of_ours():
    nets = [ipaddress.ip_network("10.1.0.0/24"), ipaddress.ip_network("127.0.0.0/8")]
    assert preferred_address(["192.168.5.5", "10.1.0.7"], nets) == "10.1.0.7"
    assert preferred_address(["192.168.5.5", "172.16.0.1"], nets) == "192.168.5.5"
    assert preferred_address([], nets) is None
