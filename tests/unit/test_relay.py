"""The host's sans-IO relay: membership, routing, replay, queues, caps and rejects, no sockets."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gleam_host.relay import Relay, RelayConfig, percentile
from protocol import (
    Heartbeat,
    Hello,
    HostHeartbeat,
    Leave,
    PeerJoined,
    PeerLeft,
    SampleList,
    Welcome,
    decode_message,
    encode_message,
    encode_samples,
)

T0 = 1_800_000_000.0  # unix seconds
TARGET = "rig-1"


def _block(count: int, seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(count, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return encode_samples(d, rng.uniform(0.01, 2.0, size=(count, 3)))


def hello(node, target=TARGET, **kw):
    return encode_message(Hello(node_id=node, target_id=target, **kw))


def sample_list(node, seq, now_s, *, count=4, max_age_ms=1000, target=TARGET):
    return encode_message(
        SampleList(
            node_id=node,
            target_id=target,
            sequence=seq,
            capture_time_ms=int(now_s * 1000),
            max_age_ms=max_age_ms,
            viewpoint=(0.1, 0.2, 0.5),
            view_direction=(0.0, 0.0, -1.0),
            count=count,
            block=_block(count, seq),
        )
    )


def heartbeat(node, now_s, target=TARGET):
    return encode_message(Heartbeat(node_id=node, target_id=target, sent_time_ms=int(now_s * 1000)))


def flush(relay, now_s):
    """Send everything, as a shell with an always-writable socket would; returns {node: [msgs]}."""
    out = {}
    for item in relay.pop_outgoing(now_s):
        relay.sent(item, now_s)
        out.setdefault(item.routing_id.decode(), []).append(decode_message(item.frames))
    return out


def of_type(msgs, cls):
    return [m for m in msgs if isinstance(m, cls)]


def joined_relay(*nodes, now_s=T0, config=None, **hello_kw):
    relay = Relay(config or RelayConfig(), host_epoch="epoch1", now_s=now_s)
    for n in nodes:
        relay.receive(n.encode(), hello(n, **hello_kw), now_s)
    flush(relay, now_s)
    return relay


def test_join_welcomes_and_announces():
    relay = Relay(RelayConfig(heartbeat_timeout_ms=3000), host_epoch="epoch1", now_s=T0)
    relay.receive(b"a", hello("a"), T0)
    out = flush(relay, T0)
    (welcome,) = out["a"]
    assert isinstance(welcome, Welcome)
    assert welcome.peers == () and welcome.host_epoch == "epoch1" and welcome.heartbeat_timeout_ms == 3000
    relay.receive(b"b", hello("b"), T0)
    out = flush(relay, T0)
    assert out["b"][0].peers == ("a",)
    assert of_type(out["a"], PeerJoined)[0].node_id == "b"
    assert relay.members(TARGET) == ("a", "b")


def test_list_reaches_every_other_node_never_the_sender():
    relay = joined_relay("a", "b", "c")
    frames = sample_list("a", 7, T0)
    relay.receive(b"a", frames, T0)
    out = flush(relay, T0)
    assert set(out) == {"b", "c"}
    for node in ("b", "c"):
        (msg,) = out[node]
        assert isinstance(msg, SampleList) and msg.node_id == "a" and msg.sequence == 7
    stats = relay.stats(T0)
    assert stats["nodes"]["a"]["lists_in"] == 1
    assert stats["nodes"]["b"]["lists_out"] == 1 and stats["nodes"]["a"]["lists_out"] == 0


def test_targets_are_isolated():
    relay = joined_relay("a", "b")
    relay.receive(b"x", hello("x", target="other"), T0)
    flush(relay, T0)
    relay.receive(b"x", sample_list("x", 1, T0, target="other"), T0)
    relay.receive(b"a", sample_list("a", 1, T0), T0)
    out = flush(relay, T0)
    assert set(out) == {"b"}


@pytest.mark.parametrize(
    ("routing_id", "frames", "reason"),
    [
        (b"a", hello("b"), "spoofed_id"),  # Hello claiming another id
        (b"z", heartbeat("z", T0), "not_joined"),
        (b"z", sample_list("z", 1, T0), "not_joined"),
        (b"a", sample_list("b", 1, T0), "spoofed_id"),  # a joined, sends as b
        (b"a", sample_list("a", 1, T0, target="elsewhere"), "wrong_target"),
        (
            b"a",
            encode_message(PeerLeft(target_id=TARGET, node_id="b", host_epoch="e", reason="leave")),
            "host_only_type",
        ),
        (b"a", [b"rig-1", b"\xc1"], "bad_msgpack"),
        (b"a", [b"only-one-frame"], "bad_framing"),
        (b"a", [b"other-topic", sample_list("a", 1, T0)[1]], "topic_mismatch"),
    ],
)
def test_bad_messages_are_rejected_by_reason_and_never_forwarded(routing_id, frames, reason):
    relay = joined_relay("a", "b")
    relay.receive(routing_id, frames, T0)
    out = flush(relay, T0)
    assert relay.rejects == {reason: 1}
    forwarded = [m for msgs in out.values() for m in msgs if isinstance(m, SampleList)]
    assert forwarded == []
    assert relay.members(TARGET) == ("a", "b")


def test_unjoined_node_gets_a_rate_limited_not_joined_hint():
    relay = joined_relay("a")
    relay.receive(b"n", heartbeat("n", T0), T0)
    relay.receive(b"n", heartbeat("n", T0), T0 + 0.01)
    out = flush(relay, T0 + 0.01)
    hints = out["n"]
    assert len(hints) == 1 and isinstance(hints[0], PeerLeft)
    assert (hints[0].node_id, hints[0].reason, hints[0].host_epoch) == ("n", "not_joined", "epoch1")
    # Routing ids are per connection, not node ids: any connection learns it is not joined...
    relay.receive(b"m", heartbeat("n", T0), T0 + 1)
    assert of_type(flush(relay, T0 + 1)["m"], PeerLeft)[0].node_id == "n"
    # ...except one claiming an id that another live connection holds: it gets nothing.
    relay.receive(b"m", heartbeat("a", T0), T0 + 2)
    assert "m" not in flush(relay, T0 + 2)


def test_silent_node_times_out_and_peers_are_told():
    relay = joined_relay("a", "b", "c", config=RelayConfig(heartbeat_timeout_ms=3000))
    for t in (1.0, 2.0, 3.0):
        relay.receive(b"a", heartbeat("a", T0 + t), T0 + t)
        relay.receive(b"b", heartbeat("b", T0 + t), T0 + t)
    relay.handle_timer(T0 + 3.05)
    out = flush(relay, T0 + 3.05)
    for node in ("a", "b"):
        (left,) = of_type(out[node], PeerLeft)
        assert left.node_id == "c" and left.reason == "timeout"
    assert relay.members(TARGET) == ("a", "b")
    assert relay.stats(T0)["peers_left"] == {"timeout": 1}
    assert relay.next_deadline_s() == pytest.approx(T0 + 4.05)  # next host heartbeat


def test_leave_announces_and_host_heartbeats_carry_peers():
    relay = joined_relay("a", "b")
    relay.handle_timer(T0 + 1.0)
    out = flush(relay, T0 + 1.0)
    (hb,) = of_type(out["a"], HostHeartbeat)
    assert hb.peers == ("b",) and hb.node_id == "a" and hb.sent_time_ms == int((T0 + 1.0) * 1000)
    relay.receive(b"b", encode_message(Leave(node_id="b", target_id=TARGET)), T0 + 1.1)
    out = flush(relay, T0 + 1.1)
    assert of_type(out["a"], PeerLeft)[0].reason == "leave"
    assert relay.members(TARGET) == ("a",)


@pytest.mark.parametrize("forward", ["all", "select"])
def test_late_joiner_gets_newest_fresh_list_of_each_peer(forward):
    relay = joined_relay("a", "b", config=RelayConfig(forward=forward))
    relay.receive(b"a", sample_list("a", 1, T0, max_age_ms=1000), T0)
    relay.receive(b"a", sample_list("a", 2, T0 + 0.1, max_age_ms=1000), T0 + 0.1)
    relay.receive(b"b", sample_list("b", 9, T0, max_age_ms=200), T0)
    flush(relay, T0 + 0.1)
    relay.receive(b"c", hello("c"), T0 + 0.5)
    out = flush(relay, T0 + 0.5)
    replayed = of_type(out["c"], SampleList)
    # b's list is older than 200 ms; "all" replays each peer's newest, "select" offers its window
    expected = [("a", 2)] if forward == "all" else [("a", 1), ("a", 2)]
    assert sorted((m.node_id, m.sequence) for m in replayed) == expected
    relay.receive(b"d", hello("d"), T0 + 1.2)
    assert of_type(flush(relay, T0 + 1.2).get("d", []), SampleList) == []


def test_ages_are_measured_from_receipt_so_sender_clock_skew_does_not_matter():
    relay = joined_relay("a", "b")
    # a's clock is an hour behind: its lists are still forwarded and replayed while fresh.
    relay.receive(b"a", heartbeat("a", T0 - 3600), T0)
    relay.receive(b"a", sample_list("a", 1, T0 - 3600, max_age_ms=1000), T0)
    assert of_type(flush(relay, T0).get("b", []), SampleList)
    relay.receive(b"c", hello("c"), T0 + 0.9)
    assert of_type(flush(relay, T0 + 0.9).get("c", []), SampleList)
    relay.receive(b"d", hello("d"), T0 + 1.0)
    assert of_type(flush(relay, T0 + 1.0).get("d", []), SampleList) == []


def test_slow_receiver_loses_oldest_lists_and_is_told():
    config = RelayConfig(queue_max_lists=4, downlink_bytes_per_s=1000.0, forward="all")
    relay = joined_relay("a", "b", config=config)
    for seq in range(10):
        relay.receive(b"a", sample_list("a", seq, T0, count=100), T0)
    out = flush(relay, T0)
    got = [m.sequence for m in of_type(out.get("b", []), SampleList)]
    # Only the 4 newest survive queueing; the full bucket (1500 bytes) lets the first of them go.
    assert got == [6]
    assert relay.queued_lists("b") == 3
    assert relay.stats(T0)["drops"]["queue_full"] == 6
    relay.handle_timer(T0 + 1.0)
    out = flush(relay, T0 + 1.0)
    (hb,) = of_type(out["b"], HostHeartbeat)
    assert hb.dropped_lists_for_you == 6 and hb.queued_lists_for_you >= 1


@pytest.mark.parametrize("forward", ["all", "select"])
def test_downlink_cap_holds_within_5_percent_on_a_simulated_clock(forward):
    rate = 64_000.0
    relay = joined_relay("a", "b", config=RelayConfig(downlink_bytes_per_s=rate, queue_max_lists=8, forward=forward))
    step_s = 0.005
    sent_bytes = 0
    seq = 0
    for i in range(int(10.0 / step_s)):
        now_s = T0 + i * step_s
        if i % 10 == 0:  # a offers 20 lists/s × ~4 kB = 2.5× the cap
            relay.receive(b"a", sample_list("a", seq, now_s, count=400, max_age_ms=5000), now_s)
            relay.receive(b"a", heartbeat("a", now_s), now_s)
            relay.receive(b"b", heartbeat("b", now_s), now_s)
            seq += 1
        relay.handle_timer(now_s)
        for item in relay.pop_outgoing(now_s):
            relay.sent(item, now_s)
            if item.routing_id == b"b":
                sent_bytes += item.nbytes
    achieved = sent_bytes / 10.0
    assert 0.95 * rate <= achieved <= 1.05 * rate


def test_blocked_sends_are_requeued_in_order_and_unreachable_counted():
    relay = joined_relay("a", "b", config=RelayConfig(forward="all"))
    for seq in range(3):
        relay.receive(b"a", sample_list("a", seq, T0), T0)
    items = relay.pop_outgoing(T0)
    assert [decode_message(i.frames).sequence for i in items] == [0, 1, 2]
    relay.sent(items[0], T0)
    relay.blocked(items[1:], T0)
    assert relay.pop_outgoing(T0 + 0.001) == []  # still backing off
    again = relay.pop_outgoing(T0 + 0.01)
    assert [decode_message(i.frames).sequence for i in again] == [1, 2]
    relay.failed(again[0], "unreachable")
    assert relay.stats(T0)["drops"] == {"unreachable": 1}


def test_stale_queued_lists_are_not_sent():
    relay = joined_relay("a", "b", config=RelayConfig(downlink_bytes_per_s=1000.0, forward="all"))
    relay.receive(b"a", sample_list("a", 0, T0, count=100, max_age_ms=500), T0)
    relay.receive(b"a", sample_list("a", 1, T0, count=100, max_age_ms=500), T0)
    flush(relay, T0)
    assert relay.queued_lists("b") == 1
    flush(relay, T0 + 0.6)
    assert relay.stats(T0)["drops"] == {"stale": 1}


def test_rejoin_rewelcomes_without_duplicate_join_announcement():
    relay = joined_relay("a", "b")
    relay.receive(b"a", sample_list("a", 3, T0), T0)
    flush(relay, T0)
    relay.receive(b"b", hello("b"), T0 + 0.1)
    out = flush(relay, T0 + 0.1)
    assert isinstance(out["b"][0], Welcome) and out["b"][0].peers == ("a",)
    assert [m.sequence for m in of_type(out["b"], SampleList)] == [3]  # replay on rejoin too
    assert "a" not in out  # no PeerJoined for a node that never left


def test_moving_to_another_target_leaves_the_first():
    relay = joined_relay("a", "b")
    relay.receive(b"b", hello("b", target="other"), T0)
    out = flush(relay, T0)
    assert of_type(out["a"], PeerLeft)[0].reason == "moved"
    assert relay.members(TARGET) == ("a",) and relay.members("other") == ("b",)


def test_host_full_is_rejected():
    relay = joined_relay("a", "b", config=RelayConfig(max_nodes=2))
    relay.receive(b"c", hello("c"), T0)
    assert relay.rejects == {"host_full": 1}
    assert relay.members(TARGET) == ("a", "b")


def test_stats_are_json_and_latency_percentiles():
    relay = joined_relay("a", "b")
    relay.receive(b"a", sample_list("a", 1, T0), T0)
    for item in relay.pop_outgoing(T0):
        relay.sent(item, T0 + 0.002)
    stats = json.loads(json.dumps(relay.stats(T0 + 1)))
    assert stats["relay_latency_ms"]["count"] == 1
    assert stats["relay_latency_ms"]["p50"] == pytest.approx(2.0, abs=1e-6)
    assert percentile([1.0, 2.0, 3.0, 4.0], 50) == 2.0 and percentile([1.0, 2.0, 3.0, 4.0], 99) == 4.0


def test_config_rejects_nonsense():
    with pytest.raises(ValueError, match="heartbeat_timeout_ms"):
        RelayConfig(heartbeat_timeout_ms=10)
    with pytest.raises(ValueError, match="downlink"):
        RelayConfig(downlink_bytes_per_s=-1.0)


@settings(max_examples=200, deadline=None)
@given(
    routing_id=st.binary(min_size=1, max_size=8),
    frames=st.lists(st.binary(max_size=64), min_size=0, max_size=4),
)
def test_random_frames_are_counted_never_raised_never_forwarded(routing_id, frames):
    relay = joined_relay("a", "b")
    before = relay.messages_in
    relay.receive(routing_id, frames, T0)
    out = flush(relay, T0)
    assert relay.messages_in == before + 1
    assert sum(relay.rejects.values()) == 1
    assert not any(isinstance(m, SampleList) for msgs in out.values() for m in msgs)


# --- the gleam-host command line (no serving: only the paths that end before or at bind) ----------


@pytest.mark.parametrize(
    ("endpoint", "loopback"),
    [
        ("tcp://127.0.0.1:5555", True),
        ("tcp://127.0.0.1:*", True),
        ("tcp://localhost:5555", True),
        ("tcp://[::1]:5555", True),
        ("ipc:///tmp/gleam.sock", True),
        ("inproc://relay", True),
        ("tcp://0.0.0.0:5555", False),
        ("tcp://192.168.1.20:5555", False),
        ("tcp://*:5555", False),
    ],
)
def test_is_loopback_endpoint(endpoint, loopback):
    from gleam_host.server import is_loopback_endpoint

    assert is_loopback_endpoint(endpoint) is loopback


def test_cli_rejects_bad_configuration_with_exit_2(capsys, tmp_path):
    from gleam_host.cli import main

    with pytest.raises(SystemExit) as info:
        main(["--downlink-bandwidth", "fast"])
    assert info.value.code == 2
    assert "'fast'" in capsys.readouterr().err
    assert main(["--curve-dir", str(tmp_path)]) == 2
    assert "--curve-secret-key" in capsys.readouterr().err
    assert main(["--heartbeat-timeout-ms", "5"]) == 2
    assert "heartbeat_timeout_ms" in capsys.readouterr().err


def test_cli_keygen_writes_a_pair_and_refuses_to_overwrite(capsys, tmp_path):
    import zmq.auth

    from gleam_host.cli import main

    assert main(["keygen", str(tmp_path / "keys"), "--name", "node-1"]) == 0
    public, secret = zmq.auth.load_certificate(tmp_path / "keys" / "node-1.key_secret")
    assert len(public) == 40 and len(secret) == 40
    assert zmq.auth.load_certificate(tmp_path / "keys" / "node-1.key")[0] == public
    assert oct((tmp_path / "keys" / "node-1.key_secret").stat().st_mode & 0o777) == "0o600"
    capsys.readouterr()
    assert main(["keygen", str(tmp_path / "keys"), "--name", "node-1"]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["keygen", str(tmp_path / "keys"), "--name", "../escape"]) == 2


def test_cli_warns_on_non_loopback_without_curve_and_reports_bind_failure(capsys, caplog):
    from gleam_host.cli import main

    # 192.0.2.1 (TEST-NET-1) is not an address of this machine, so the bind fails after the check:
    # bad input (issue 26: it was exit 1), one line naming --bind.
    assert main(["--bind", "tcp://192.0.2.1:5555", "--stats-interval-s", "0"]) == 2
    assert "not loopback" in caplog.text
    err = capsys.readouterr().err
    assert err.startswith("gleam-host: --bind tcp://192.0.2.1:5555: cannot bind: ") and len(err.splitlines()) == 1, err


def test_curve_without_secret_key_file_is_a_clear_error(tmp_path):
    from gleam_common.keys import KeyFileError, load_secret_key

    with pytest.raises(KeyFileError, match="missing.key_secret"):
        load_secret_key(tmp_path / "missing.key_secret")


# --- the node side, without a host: local misuse raises, publishing never blocks -------------------


def _link(**kw):
    from gleam_node.transport import HostLink

    args = dict(endpoint="tcp://127.0.0.1:9", node_id="n1", target_id=TARGET, max_age_ms=1000)
    args.update(kw)
    return HostLink(**args)


def test_hostlink_rejects_bad_arguments_locally():
    from protocol import ProtocolError

    with pytest.raises(ProtocolError, match="node_id"):
        _link(node_id="no spaces allowed")
    with pytest.raises(ValueError, match="heartbeat_timeout_ms"):
        _link(heartbeat_interval_ms=1000, heartbeat_timeout_ms=500)
    with pytest.raises(ValueError, match="uplink"):
        _link(uplink_bytes_per_s=-1.0)
    link = _link()
    with pytest.raises(ValueError, match="publish"):
        link.publish(SampleList(**_list_kwargs("someone-else", 1)))
    with pytest.raises(ValueError, match="uplink"):
        link.set_uplink_rate(float("nan"))


def _list_kwargs(node, seq):
    return dict(
        node_id=node, target_id=TARGET, sequence=seq, capture_time_ms=int(T0 * 1000), max_age_ms=1000,
        viewpoint=(0.0, 0.0, 1.0), view_direction=(0.0, 0.0, -1.0), count=4, block=_block(4, seq),
    )  # fmt: skip


def test_hostlink_publish_without_host_keeps_a_bounded_queue_of_the_newest():
    link = _link(send_queue_max_lists=3, uplink_bytes_per_s=64_000.0)
    for seq in range(10):
        link.publish(SampleList(**_list_kwargs("n1", seq)))
    assert link.send_queue_length == 3
    assert link.stats.lists_published == 10 and link.stats.dropped_while_away == 7
    assert link.drain_received() == [] and not link.joined and link.peers == frozenset()
    link.set_uplink_rate(8_000.0)
    assert link.uplink_bytes_per_s == 8_000.0


def test_hostlink_sums_the_hosts_over_budget_reports_across_rejoins():
    link = _link()
    welcome = Welcome(
        target_id=TARGET,
        node_id="n1",
        host_epoch="e1",
        protocol_version=1,
        peers=(),
        heartbeat_interval_ms=1000,
        heartbeat_timeout_ms=3000,
    )

    def beat(from_you):
        link._on_message(
            HostHeartbeat(
                target_id=TARGET,
                node_id="n1",
                host_epoch="e1",
                sent_time_ms=1,
                peers=(),
                dropped_lists_for_you=0,
                queued_lists_for_you=0,
                dropped_lists_from_you=from_you,
            ),
            None,
            T0,
        )

    link._on_message(welcome, None, T0)
    beat(3)
    beat(5)
    assert link.stats.host_dropped_lists_from_us == 5
    link._on_message(welcome, None, T0)  # a rejoin: the host counts from 0 again
    beat(2)
    assert link.stats.host_dropped_lists_from_us == 7


def test_gleam_host_imports_neither_aiohttp_nor_the_viewer_without_serve():
    import subprocess
    import sys

    code = (
        "import sys, gleam_host.cli; "
        "print(sorted(m for m in sys.modules if m.split('.')[0] == 'aiohttp' or m.startswith('gleam_node.viewer')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    assert out.stdout.strip() == "[]"
