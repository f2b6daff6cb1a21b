"""The relay's identity rules (an id belongs to the connection, and the key, that joined with it)
and its fairness (per-sender ingress budget, round-robin per-sender queues, fair drops)."""

from __future__ import annotations

from gleam_host.relay import Relay, RelayConfig
from protocol import HostHeartbeat, PeerLeft, SampleList, Welcome, decode_message

from test_relay import T0, TARGET, flush, heartbeat, hello, joined_relay, of_type, sample_list


def _claim(relay, rid, node, now_s):
    """A hello for `node` from connection `rid`; returns the probe the relay sends to the holder."""
    relay.receive(rid, hello(node), now_s)
    items = relay.pop_outgoing(now_s)
    probes = [i for i in items if i.probe]
    return probes, [i for i in items if not i.probe]


def test_a_hello_for_a_live_id_from_another_connection_is_refused_and_the_holder_keeps_it():
    relay = joined_relay("a", "b")
    (probe,), _ = _claim(relay, b"\x00mallory", "a", T0 + 0.1)
    assert probe.routing_id == b"a" and isinstance(decode_message(probe.frames), HostHeartbeat)
    relay.sent(probe, T0 + 0.1)  # the holder's connection is there: the claim is refused
    out = flush(relay, T0 + 0.1)
    (refusal,) = out["\x00mallory"]
    assert isinstance(refusal, PeerLeft) and (refusal.node_id, refusal.reason) == ("a", "id_in_use")
    assert relay.members(TARGET) == ("a", "b") and relay.rejects == {"id_in_use": 1}
    # The impostor's lists and heartbeats as "a" go nowhere; the real a's still do.
    relay.receive(b"\x00mallory", sample_list("a", 99, T0 + 0.2), T0 + 0.2)
    relay.receive(b"a", sample_list("a", 1, T0 + 0.2), T0 + 0.2)
    got = [m.sequence for m in of_type(flush(relay, T0 + 0.2).get("b", []), SampleList)]
    assert got == [1]
    assert relay.stats(T0)["nodes"]["a"]["joins"] == 1


def test_a_restarted_node_takes_its_id_back_at_once_when_the_old_connection_is_gone():
    relay = joined_relay("a", "b")
    (probe,), _ = _claim(relay, b"\x00new-a", "a", T0 + 0.1)
    relay.failed(probe, "unreachable", T0 + 0.1)  # EHOSTUNREACH: the old connection is closed
    out = flush(relay, T0 + 0.1)
    assert isinstance(out["\x00new-a"][0], Welcome)
    assert of_type(out["b"], PeerLeft)[0].reason == "disconnected"
    relay.receive(b"\x00new-a", sample_list("a", 5, T0 + 0.2), T0 + 0.2)
    assert [m.sequence for m in of_type(flush(relay, T0 + 0.2)["b"], SampleList)] == [5]
    relay.receive(b"a", sample_list("a", 6, T0 + 0.3), T0 + 0.3)  # the old routing id owns nothing now
    assert "b" not in flush(relay, T0 + 0.3)


def test_a_silent_holder_is_replaced_without_a_probe_and_a_blocked_probe_means_alive():
    relay = joined_relay("a", "b")  # heartbeat interval 1 s: silent > 2.1 s means gone
    relay.receive(b"b", heartbeat("b", T0 + 2.5), T0 + 2.5)
    probes, rest = _claim(relay, b"\x00new-a", "a", T0 + 2.5)
    assert probes == [] and any(isinstance(decode_message(i.frames), Welcome) for i in rest)
    relay = joined_relay("a", "b")
    (probe,), _ = _claim(relay, b"\x00x", "a", T0 + 0.5)
    relay.blocked([probe], T0 + 0.5)
    assert of_type(flush(relay, T0 + 0.5)["\x00x"], PeerLeft)[0].reason == "id_in_use"


def test_curve_keys_bind_ids_a_key_for_b_cannot_join_as_a():
    relay = Relay(RelayConfig(), host_epoch="e", now_s=T0)
    relay.receive(b"\x00k1", hello("a"), T0, frozenset({"b"}))
    (refusal,) = flush(relay, T0)["\x00k1"]
    assert (refusal.node_id, refusal.reason) == ("a", "wrong_key") and relay.members(TARGET) == ()
    relay.receive(b"\x00k2", hello("b"), T0, frozenset({"b"}))
    assert isinstance(flush(relay, T0)["\x00k2"][0], Welcome)


def test_a_flood_from_one_sender_cannot_push_out_an_honest_senders_lists():
    config = RelayConfig(queue_max_lists=8, downlink_bytes_per_s=20_000.0, forward="all")
    relay = joined_relay("a", "flood", "r", config=config)
    sent = []
    for step in range(100):  # 2 s: the flood offers 10 lists per 20 ms, a one per 200 ms
        now_s = T0 + step * 0.02
        for k in range(10):
            relay.receive(b"flood", sample_list("flood", step * 10 + k, now_s, count=200), now_s)
        if step % 10 == 0:
            relay.receive(b"a", sample_list("a", step, now_s, count=200), now_s)
        for item in relay.pop_outgoing(now_s):
            relay.sent(item, now_s)
            if item.routing_id == b"r" and item.is_list:
                sent.append(decode_message(item.frames).node_id)
    assert sent.count("a") == 10  # every honest list got through the 20 kB/s downlink
    assert sent.count("flood") >= 9  # and the flood had the rest of the link, taking turns
    nodes = relay.stats(T0)["nodes"]
    assert nodes["flood"]["lists_dropped"]["queue_full"] > 0 and nodes["a"]["lists_dropped"] == {}


def test_lists_beyond_a_senders_budget_are_dropped_on_arrival_and_counted_for_it():
    relay = joined_relay("a", "b", config=RelayConfig(node_bytes_per_s=10_000.0, node_burst_s=1.0, forward="all"))
    n_sent = 0
    size = sum(len(f) for f in sample_list("a", 0, T0, count=400))  # ~3.5 kB, beyond control size
    for i in range(100):  # 100 lists in 1 s = ~350 kB/s offered, 10 kB/s allowed
        now_s = T0 + i * 0.01
        relay.receive(b"a", sample_list("a", i, now_s, count=400), now_s)
        relay.receive(b"a", heartbeat("a", now_s), now_s)  # control messages are never held back
        n_sent += len(of_type(flush(relay, now_s).get("b", []), SampleList))
    stats = relay.stats(T0 + 1)
    over = stats["nodes"]["a"]["lists_dropped"]["over_budget"]
    assert over == stats["drops"]["over_budget"] and n_sent + over == 100
    assert 20_000 // size - 1 <= n_sent <= 20_000 // size + 1  # the burst (1 s) + 1 s of rate
    assert relay.members(TARGET) == ("a", "b")


def test_a_sender_is_told_in_its_host_heartbeat_how_many_of_its_lists_were_over_budget():
    config = RelayConfig(node_bytes_per_s=10_000.0, node_burst_s=1.0, heartbeat_timeout_ms=1000)
    relay = joined_relay("a", "b", config=config, heartbeat_interval_ms=100)
    for i in range(20):  # ~70 kB in 0.2 s against a 10 kB burst
        relay.receive(b"a", sample_list("a", i, T0, count=400), T0)
    over = relay.stats(T0)["nodes"]["a"]["lists_dropped"]["over_budget"]
    assert over >= 15
    relay.handle_timer(T0 + 0.5)
    out = flush(relay, T0 + 0.5)
    (hb_a,) = of_type(out["a"], HostHeartbeat)
    (hb_b,) = of_type(out["b"], HostHeartbeat)
    assert hb_a.dropped_lists_from_you == over and hb_a.dropped_lists_for_you == 0
    assert hb_b.dropped_lists_from_you == 0
    # Counted since the join, as dropped_lists_for_you is: a rejoin starts from 0.
    relay.receive(b"a", hello("a", heartbeat_interval_ms=100), T0 + 0.6)
    relay.handle_timer(T0 + 0.8)
    (hb_a,) = of_type(flush(relay, T0 + 0.8)["a"], HostHeartbeat)
    assert hb_a.dropped_lists_from_you == 0


def test_an_unjoined_connection_cannot_make_the_host_decode_big_messages():
    relay = joined_relay("a")
    # Garbage beyond the control size from an unjoined connection is refused as not joined,
    # undecoded (decoding would have called it bad_msgpack) and unanswered.
    relay.receive(b"x", [TARGET.encode(), b"\xc1" * 5000], T0)
    relay.receive(b"x", sample_list("x", 0, T0, count=400), T0)
    assert relay.rejects == {"not_joined": 2}
    assert "x" not in flush(relay, T0)
    # Small garbage is still decoded and counted by its reason; a heartbeat still gets the hint.
    relay.receive(b"x", [TARGET.encode(), b"\xc1" * 10], T0)
    relay.receive(b"x", heartbeat("x", T0), T0)
    assert relay.rejects == {"not_joined": 3, "bad_msgpack": 1}
    assert [m.reason for m in of_type(flush(relay, T0)["x"], PeerLeft)] == ["not_joined"]
    # A joined node's big lists are unaffected.
    relay.receive(b"x", hello("x"), T0)
    relay.receive(b"x", sample_list("x", 1, T0, count=400), T0)
    assert of_type(flush(relay, T0)["a"], SampleList)


def test_the_largest_possible_hello_is_a_control_message():
    from gleam_host import relay as relay_module
    from protocol import Hello, encode_message
    from protocol.messages import MAX_DECODES

    big = Hello(
        node_id="n" * 64,
        target_id="t" * 64,
        decodes=tuple(f"{i:02d}" + "e" * 62 for i in range(MAX_DECODES)),
        max_age_ms=2**31 - 1,
        heartbeat_interval_ms=2**31 - 1,
        downlink_bytes_per_s=2**63 - 1,
    )
    assert sum(len(f) for f in encode_message(big)) <= relay_module._CONTROL_BYTES
