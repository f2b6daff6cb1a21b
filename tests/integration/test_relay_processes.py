"""Host and nodes as separate processes on random loopback ports.

Covers: full relay among 3 nodes (nobody gets its own lists), a killed node is announced to the
others within the heartbeat timeout, a killed and restarted host is re-joined without restarting
the nodes, and 1,000 garbage messages of every kind are counted and never disturb relaying.
"""

from __future__ import annotations

import json
import random
import signal
import time

import msgpack
import zmq

from protocol import Heartbeat, Hello, PeerLeft, SampleList, encode_message, encode_samples

TARGET = "rig-1"


def _received_from(rec: dict, sender: str) -> int:
    return rec["received"].get(sender, {}).get("count", 0)


def _lists_after(rec: dict, t_s: float, sender: str | None = None, epoch: str | None = None) -> list:
    return [
        e
        for e in rec["receive_log"]
        if e[0] > t_s and (sender is None or e[1] == sender) and (epoch is None or e[3] == epoch)
    ]


def test_three_nodes_relay_everything_and_a_killed_node_is_announced(procs):
    timeout_ms = 1000
    host, endpoint = procs.host("--heartbeat-timeout-ms", str(timeout_ms))
    nodes = ("a", "b", "c")
    peers = {
        n: procs.peer(
            n,
            endpoint,
            "--rate-lists-per-s",
            "20",
            "--heartbeat-interval-ms",
            "200",
            "--heartbeat-timeout-ms",
            str(timeout_ms),
        )
        for n in nodes
    }
    for n, (proc, out) in peers.items():
        others = [o for o in nodes if o != n]
        rec = procs.wait_peer(
            out,
            lambda r, others=others: all(_received_from(r, o) >= 10 for o in others),
            20.0,
            f"{n} to receive 10 lists from each of {others}",
            proc,
        )
        assert n not in rec["received"] and rec["own_lists"] == 0
        assert rec["corrupt"] == 0
        assert sorted(rec["peers"]) == others

    killed_s = time.time()
    peers["c"][0].kill()
    for n in ("a", "b"):
        proc, out = peers[n]
        rec = procs.wait_peer(
            out,
            lambda r: any(e["type"] == "peer_left" and e["node"] == "c" for e in r["events"]),
            10.0,
            f"{n} to be told that c left",
            proc,
        )
        (left,) = [e for e in rec["events"] if e["type"] == "peer_left" and e["node"] == "c"]
        assert left["reason"] == "timeout"
        # c's last message was at most one publish period (50 ms) before the kill; the host checks
        # its timers at least every 100 ms. The margin absorbs a loaded CI machine.
        assert left["t"] - killed_s <= timeout_ms / 1000.0 + 1.0, left["t"] - killed_s
        assert "c" not in rec["peers"] or left["t"] > rec["time_s"] - 0.2
    # a and b keep relaying to each other after c is gone.
    after_s = time.time()
    for n, other in (("a", "b"), ("b", "a")):
        procs.wait_peer(
            peers[n][1], lambda r, o=other: len(_lists_after(r, after_s, o)) >= 5, 10.0, f"{n} still receiving"
        )

    for n in ("a", "b"):
        peers[n][0].stop()
    host.stop()
    stats = host.last_json_line()
    assert stats["peers_left"] == {"leave": 2, "timeout": 1}
    assert stats["rejects_total"] == 0
    final = {n: procs_json(peers[n][1]) for n in ("a", "b")}
    for n in ("a", "b"):
        assert final[n]["final"] and final[n]["corrupt"] == 0
        # What the host sent to n, n received (nothing lost on loopback), except the few lists
        # still in flight when n sent Leave and closed its socket.
        host_sent = stats["nodes"][n]["lists_out"]
        assert host_sent - 5 <= final[n]["received_total"] <= host_sent
    # Each list in reached every other node that was joined: lists_out ≈ (joined receivers) × lists_in.
    assert stats["lists_out"] >= stats["nodes"]["a"]["lists_in"]


def test_a_stalled_node_that_the_host_timed_out_rejoins_on_its_own(procs):
    # A node frozen past the heartbeat timeout (a stall, not a crash) is dropped by the host; once it
    # runs again the host tells it that it is not joined, and it re-joins without a restart.
    timeout_ms = 1000
    host, endpoint = procs.host("--heartbeat-timeout-ms", str(timeout_ms))
    common = ("--rate-lists-per-s", "20", "--heartbeat-interval-ms", "200", "--heartbeat-timeout-ms", "5000")
    a, a_out = procs.peer("a", endpoint, *common)
    b, b_out = procs.peer("b", endpoint, *common)
    for proc, out, other in ((a, a_out, "b"), (b, b_out, "a")):
        procs.wait_peer(out, lambda r, o=other: _received_from(r, o) >= 5, 20.0, "relaying before the stall", proc)
    b.popen.send_signal(signal.SIGSTOP)
    try:
        procs.wait_peer(
            a_out,
            lambda r: any(
                e["type"] == "peer_left" and e["node"] == "b" and e["reason"] == "timeout" for e in r["events"]
            ),
            10.0,
            "a to be told that the stalled b timed out",
            a,
        )
    finally:
        b.popen.send_signal(signal.SIGCONT)
    resumed_s = time.time()
    # b's own host-silence timeout (5 s) is far longer than this wait: only the host's answer can
    # make it re-join this fast.
    rec = procs.wait_peer(
        b_out,
        lambda r: any(e["type"] == "welcome" and e["t"] > resumed_s for e in r["events"]),
        4.0,
        "b to be welcomed again",
        b,
    )
    assert rec["link"]["rejoins"] >= 1
    welcomed_s = max(e["t"] for e in rec["events"] if e["type"] == "welcome")
    # Lists that were already in b's socket buffer when it froze do not count: only newer ones.
    procs.wait_peer(b_out, lambda r: len(_lists_after(r, welcomed_s, "a")) >= 5, 4.0, "b receiving after re-joining", b)
    procs.wait_peer(a_out, lambda r: len(_lists_after(r, resumed_s, "b")) >= 5, 4.0, "a receiving b's lists again", a)
    for proc in (a, b):
        proc.stop()
    host.stop()
    assert host.last_json_line()["rejects"].get("not_joined", 0) >= 1


def test_a_listening_node_heartbeats_as_often_as_the_hosts_timeout_needs(procs):
    # The node's own interval (2 s) is longer than this host's timeout (1.5 s): it must follow the
    # welcome's numbers (a beat every 0.5 s) or a node that only listens is timed out again and again.
    host, endpoint = procs.host("--heartbeat-timeout-ms", "1500")
    rx, rx_out = procs.peer("rx", endpoint, "--rate-lists-per-s", "0", "--heartbeat-interval-ms", "2000")
    procs.wait_peer(rx_out, lambda r: r["joined"], 10.0, "rx to join", rx)
    joined_s = time.time()
    # No event marks "not timed out": watch a window of several host timeouts.
    procs.wait_peer(rx_out, lambda r: r["time_s"] > joined_s + 4.0, 12.0, "4 s of membership", rx)
    rx.stop()
    host.stop()
    stats = host.last_json_line()
    assert stats["peers_left"] == {"leave": 1}, stats["peers_left"]
    assert stats["rejects"].get("not_joined", 0) == 0


def procs_json(path):
    rec = json.loads(path.read_text(encoding="utf-8")) if path.exists() else None
    assert rec is not None, f"{path} was never written"
    return rec


def test_killed_host_restarted_on_the_same_port_is_rejoined_within_5_s(procs):
    host, endpoint = procs.host()
    a, a_out = procs.peer("a", endpoint, "--rate-lists-per-s", "20")
    b, b_out = procs.peer("b", endpoint, "--rate-lists-per-s", "20")
    for proc, out, other in ((a, a_out, "b"), (b, b_out, "a")):
        procs.wait_peer(out, lambda r, o=other: _received_from(r, o) >= 5, 20.0, "relaying before the restart", proc)
    first_epoch = procs_json(a_out)["host_epoch"]

    host.kill()
    host2, endpoint2 = procs.host(bind=endpoint)
    assert endpoint2 == endpoint
    restarted_s = time.time()
    for proc, out, other in ((a, a_out, "b"), (b, b_out, "a")):
        rec = procs.wait_peer(
            out,
            lambda r, o=other: any(e[3] != first_epoch for e in _lists_after(r, restarted_s, o)),
            8.0,
            f"{proc.name} to receive lists through the restarted host",
            proc,
        )
        resumed = [e for e in _lists_after(rec, restarted_s, other) if e[3] != first_epoch]
        assert resumed[0][0] - restarted_s <= 5.0
        assert rec["link"]["rejoins"] >= 1
        assert rec["host_epoch"] != first_epoch
    a.stop()
    b.stop()
    host2.stop()
    stats = host2.last_json_line()
    assert stats["host_epoch"] != first_epoch
    assert stats["nodes"]["a"]["lists_in"] > 0 and stats["nodes"]["b"]["lists_in"] > 0


def _valid_list(node_id: str, seq: int, target: str = TARGET) -> list[bytes]:
    import numpy as np

    d = np.tile([[0.0, 0.0, 1.0]], (4, 1))
    return encode_message(
        SampleList(
            node_id=node_id,
            target_id=target,
            sequence=seq,
            capture_time_ms=int(time.time() * 1000),
            max_age_ms=2000,
            viewpoint=(0.0, 0.0, 1.0),
            view_direction=(0.0, 0.0, -1.0),
            count=4,
            block=encode_samples(d, np.ones((4, 3))),
        )
    )


def _bad_typed_bodies(rng: random.Random) -> list[bytes]:
    """Well-formed msgpack maps that break the schema: wrong field types, versions, types."""
    good = msgpack.unpackb(_valid_list("x", 1)[1])
    bodies = []
    for key, bad in [
        ("sequence", "seven"),
        ("count", -1),
        ("count", 5),  # mismatches the block length
        ("viewpoint", [1.0, 2.0]),
        ("view_direction", [0.0, 0.0, 2.0]),
        ("viewpoint", [float("nan"), 0.0, 0.0]),
        ("block", "not-bytes"),
        ("node_id", 12),
        ("node_id", "bad id with spaces"),
        ("v", 99),
        ("type", "no_such_type"),
        ("encoding", "jpeg"),
        ("max_age_ms", 0),
    ]:
        body = dict(good)
        body[key] = bad
        bodies.append(msgpack.packb(body))
    bodies.append(msgpack.packb([1, 2, 3]))  # not a map
    bodies.append(msgpack.packb({k: v for k, v in good.items() if k != "block"}))  # missing field
    return bodies


def test_garbage_of_every_kind_is_counted_and_relaying_stays_correct(procs):
    host, endpoint = procs.host()
    a, a_out = procs.peer("a", endpoint, "--rate-lists-per-s", "20")
    b, b_out = procs.peer("b", endpoint, "--rate-lists-per-s", "20")
    for proc, out, other in ((a, a_out, "b"), (b, b_out, "a")):
        procs.wait_peer(out, lambda r, o=other: _received_from(r, o) >= 3, 20.0, "relaying before the garbage", proc)

    rng = random.Random(1234)
    ctx = zmq.Context()
    sent: dict[str, int] = {}
    socks = []

    def dealer(routing_id: bytes | None = None):
        s = ctx.socket(zmq.DEALER)
        s.setsockopt(zmq.LINGER, 0)
        s.setsockopt(zmq.SNDTIMEO, 5000)
        if routing_id is not None:
            s.setsockopt(zmq.ROUTING_ID, routing_id)
        s.connect(endpoint)
        socks.append(s)
        return s

    def send(sock, frames, kind: str):
        sock.send_multipart(frames)
        sent[kind] = sent.get(kind, 0) + 1

    try:
        anon = dealer()  # no routing id: ZMQ assigns a random one
        for _ in range(250):
            n_frames = rng.randint(1, 4)
            send(anon, [rng.randbytes(rng.randint(0, 200)) for _ in range(n_frames)], "random_bytes")
        for _ in range(150):
            send(anon, [TARGET.encode(), b"\xc1" + rng.randbytes(rng.randint(0, 50))], "bad_msgpack")
        bodies = _bad_typed_bodies(rng)
        for i in range(150):
            send(anon, [TARGET.encode(), bodies[i % len(bodies)]], "bad_types")
        # A node that joins properly, then lies about who it is and where it belongs.
        mallory = dealer(b"mallory")
        mallory.send_multipart(encode_message(Hello(node_id="mallory", target_id=TARGET)))
        for i in range(150):
            send(mallory, _valid_list("a", 10_000 + i), "spoofed_id")
        for i in range(50):
            send(mallory, _valid_list("mallory", i, target="other-rig"), "wrong_target")
        for _ in range(50):
            send(mallory, encode_message(Hello(node_id="b", target_id=TARGET)), "spoofed_hello")
        # Senders that never joined.
        ghost = dealer(b"ghost")
        for i in range(100):
            send(ghost, _valid_list("ghost", i), "not_joined")
        for _ in range(50):
            send(ghost, encode_message(Heartbeat(node_id="ghost", target_id=TARGET, sent_time_ms=1)), "not_joined")
        # Host-only messages from a node, and a wrong topic frame.
        for _ in range(50):
            fake = PeerLeft(target_id=TARGET, node_id="a", host_epoch="forged", reason="timeout")
            send(mallory, encode_message(fake), "host_only_type")
        for i in range(25):
            send(anon, [b"wrong-topic", _valid_list("a", i)[1]], "topic_mismatch")
        # A frame beyond MAXMSGSIZE: libzmq drops that connection; not a message the relay sees.
        big = dealer()
        big.send_multipart([TARGET.encode(), b"\0" * (2 << 20)])
    except BaseException:
        ctx.destroy(linger=0)
        raise
    n_garbage = sum(sent.values())
    assert n_garbage >= 1000

    # Relaying must still be correct afterwards; exact counts come from the shutdown JSON.
    after_s = time.time()
    for out, other in ((a_out, "b"), (b_out, "a")):
        rec = procs.wait_peer(
            out, lambda r, o=other: len(_lists_after(r, after_s, o)) >= 10, 10.0, "relaying after the garbage"
        )
        # The forged Hello/PeerLeft claiming to be a or b displaced nobody.
        assert other in rec["peers"] and rec["joined"]
    assert host.alive()
    for s in socks:
        s.close(linger=0)
    ctx.term()
    a.stop()
    b.stop()
    host.stop()
    stats = host.last_json_line()
    assert stats["rejects_total"] == n_garbage, (stats["rejects"], sent)
    rejects = stats["rejects"]
    assert rejects.get("spoofed_id", 0) == sent["spoofed_id"] + sent["spoofed_hello"]
    assert rejects.get("wrong_target", 0) == sent["wrong_target"]
    assert rejects.get("host_only_type", 0) == sent["host_only_type"]
    assert rejects.get("not_joined", 0) == sent["not_joined"]
    assert rejects.get("topic_mismatch", 0) >= sent["topic_mismatch"]
    assert rejects.get("bad_msgpack", 0) >= sent["bad_msgpack"]
    for out, _me, other in ((a_out, "a", "b"), (b_out, "b", "a")):
        rec = procs_json(out)
        # Only the real peer's lists ever arrived, intact; nothing from mallory, ghost or "a" spoofed.
        assert set(rec["received"]) == {other}, rec["received"].keys()
        assert rec["corrupt"] == 0 and rec["own_lists"] == 0
    assert stats["nodes"]["a"]["lists_in"] == procs_json(a_out)["link"]["lists_sent"]
    assert "ghost" not in stats["nodes"]


def test_curve_admits_only_nodes_whose_public_keys_are_in_the_curve_dir(procs, tmp_path):
    from gleam_host.cli import main as host_main

    keys = tmp_path / "keys"
    authorised = tmp_path / "authorised"
    authorised.mkdir()
    for name in ("host", "a", "b", "mallory"):
        assert host_main(["keygen", str(keys), "--name", name]) == 0
    assert host_main(["keygen", str(keys), "--name", "a"]) == 2  # never overwrites a key pair
    for name in ("a", "b"):
        (authorised / f"{name}.key").write_bytes((keys / f"{name}.key").read_bytes())
    host, endpoint = procs.host(
        "--curve-dir",
        str(authorised),
        "--curve-secret-key",
        str(keys / "host.key_secret"),
        "--heartbeat-timeout-ms",
        "1000",
    )

    def curve_args(name):
        return ["--curve-secret-key", str(keys / f"{name}.key_secret"), "--curve-server-key", str(keys / "host.key")]

    a, a_out = procs.peer("a", endpoint, *curve_args("a"))
    b, b_out = procs.peer("b", endpoint, *curve_args("b"))
    mallory, m_out = procs.peer("mallory", endpoint, *curve_args("mallory"))  # valid keys, not authorised
    eve, e_out = procs.peer("eve", endpoint)  # no CurveZMQ at all
    for proc, out, other in ((a, a_out, "b"), (b, b_out, "a")):
        procs.wait_peer(out, lambda r, o=other: _received_from(r, o) >= 5, 20.0, f"{proc.name} over CurveZMQ", proc)
    for out in (m_out, e_out):
        rec = procs.wait_peer(out, lambda r: r is not None, 5.0, "the intruders' records")
        assert not rec["joined"] and rec["received_total"] == 0 and rec["link"]["joins"] == 0
    # Both intruders are told, and give up with exit 2 and one line saying why.
    for proc, fragment in ((mallory, "refused our CurveZMQ key"), (eve, "disagree on CurveZMQ")):
        procs.wait_for(lambda p=proc: not p.alive(), 10.0, f"{proc.name} to give up")
        assert proc.popen.returncode == 2 and fragment in proc.stderr_tail(), proc.stderr_tail()
    for proc in (a, b):
        proc.stop()
    host.stop(sig=signal.SIGINT)  # Ctrl-C is a clean shutdown too
    stats = host.last_json_line()
    assert set(stats["nodes"]) == {"a", "b"}
    assert stats["rejects_total"] == 0  # the intruders never got a single message through
    assert stats["curve_refused"] >= 1  # mallory's handshake, counted (and logged at WARNING)
    assert "CurveZMQ refused a node" in host.stderr_tail(20000)
