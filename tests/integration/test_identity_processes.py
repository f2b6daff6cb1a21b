"""Who may speak as whom, against a real host process on a random loopback port.

An impostor (raw ZeroMQ sockets in the test process: a spoofed Hello, lists and heartbeats in a
victim's name, a reconnect storm with a fresh or a chosen routing id), a second honest node given
the same --node-id (a real gleam-node process), a node restarted after SIGKILL, and with CurveZMQ a
key authorised for another id and a stolen key of a live node. The victim keeps its connection
throughout; nothing relayed carries an id its sender does not own.
"""

from __future__ import annotations

import signal
import datetime
import time

import zmq

from protocol import Heartbeat, Hello, PeerLeft, SampleList, decode_message, encode_message, encode_samples

TARGET = "rig-1"
IMPOSTOR_SEQ = 10**9  # sequence numbers the impostor uses, never reached by an honest peer


def _received_from(rec: dict, sender: str) -> int:
    return rec["received"].get(sender, {}).get("count", 0)


def _impostor_messages(node_id: str, seq: int) -> list[list[bytes]]:
    import numpy as np

    d = np.tile([[0.0, 0.0, 1.0]], (16, 1))
    sl = SampleList(
        node_id=node_id,
        target_id=TARGET,
        sequence=IMPOSTOR_SEQ + seq,
        capture_time_ms=int(time.time() * 1000),
        max_age_ms=5000,
        viewpoint=(0.0, 0.0, 1.0),
        view_direction=(0.0, 0.0, -1.0),
        count=16,
        block=encode_samples(d, np.ones((16, 3))),
    )
    return [
        encode_message(Hello(node_id=node_id, target_id=TARGET, heartbeat_interval_ms=100)),
        encode_message(sl),
        encode_message(Heartbeat(node_id=node_id, target_id=TARGET, sent_time_ms=1)),
    ]


def _storm(endpoint: str, victim: str, seconds: float, period_s: float = 0.1) -> list:
    """Reconnect every `period_s` as `victim`; returns every message the impostor received."""
    ctx = zmq.Context()
    got = []
    try:
        deadline = time.monotonic() + seconds
        i = 0
        while time.monotonic() < deadline:
            s = ctx.socket(zmq.DEALER)
            s.setsockopt(zmq.LINGER, 0)
            if i % 2:  # old-style: the routing id the victim's id would be, hoping for a handover
                s.setsockopt(zmq.ROUTING_ID, victim.encode())
            s.connect(endpoint)
            for frames in _impostor_messages(victim, i):
                s.send_multipart(frames)
            end = time.monotonic() + period_s
            while (left := end - time.monotonic()) > 0:
                if s.poll(int(left * 1000) + 1):
                    got.append(decode_message(s.recv_multipart()))
            s.close()
            i += 1
    finally:
        ctx.term()
    return got


def test_spoofed_hellos_in_a_reconnect_storm_never_take_a_live_id(procs):
    host, endpoint = procs.host()
    a, a_out = procs.peer("a", endpoint, "--rate-lists-per-s", "10")
    b, b_out = procs.peer("b", endpoint, "--rate-lists-per-s", "10")
    procs.wait_peer(b_out, lambda r: _received_from(r, "a") >= 10, 20.0, "b to hear a", b)
    before = procs.read_json(b_out)
    t0 = time.time()
    got = _storm(endpoint, "a", seconds=3.0)
    rate_during = (_received_from(procs.read_json(b_out), "a") - _received_from(before, "a")) / (time.time() - t0)
    # The impostor learns only that the id is taken: no welcome, no list meant for a.
    assert got and all(isinstance(m, PeerLeft) and m.reason == "id_in_use" and m.node_id == "a" for m in got), got[:5]
    rec_b, rec_a = procs.read_json(b_out), procs.read_json(a_out)
    assert all(e[2] < IMPOSTOR_SEQ for e in rec_b["receive_log"] if e[1] == "a")  # nothing relayed as a from it
    assert rec_a["joined"] and rec_a["link"]["joins"] == 1 and rec_a["link"]["rejoins"] == 0
    assert rate_during >= 0.6 * 10, rate_during
    for p in (a, b):
        p.stop()
    host.stop()
    stats = host.last_json_line()
    assert stats["nodes"]["a"]["joins"] == 1 and stats["rejects"]["id_in_use"] >= 10
    assert "WARNING gleam_host.relay: refused a hello as 'a' (id_in_use)" in host.stderr_tail(200_000)


def test_a_second_honest_node_with_the_same_id_exits_2_and_the_first_keeps_it(procs, tmp_path):
    host, endpoint = procs.host()
    first, first_out = procs.peer("dup", endpoint)
    procs.wait_peer(first_out, lambda r: r["joined"], 15.0, "the first dup to join", first)
    second = procs.spawn(
        "node-dup",
        [
            "-m",
            "gleam_node.cli",
            "run",
            "--camera",
            "synthetic:width=160,height=120",
            "--node-id",
            "dup",
            "--host",
            endpoint,
            "--seconds",
            "60",
            "--no-quality",
            "--out",
            str(tmp_path / "out"),
        ],
    )
    procs.wait_for(lambda: not second.alive(), 30.0, "the second dup to give up")
    exited_unix_s = time.time()
    assert second.popen.returncode == 2
    last = second.stderr_tail().strip().splitlines()[-1]
    assert last.startswith("gleam-node: node id dup is in use on tcp://127.0.0.1:"), last
    # Issue 26: said once (it was a warning, an error and the last line), and at once (it was ~5 s later).
    assert second.stderr_tail(200_000).count("is in use on") == 1, second.stderr_tail()
    refused = next(ln for ln in host.stderr_tail(200_000).splitlines() if "refused a hello as 'dup'" in ln)
    refused_unix_s = datetime.datetime.strptime(refused[:23], "%Y-%m-%d %H:%M:%S,%f").timestamp()
    assert exited_unix_s - refused_unix_s < 2.0, (refused, exited_unix_s)
    rec = procs.read_json(first_out)
    assert rec["joined"] and rec["link"]["joins"] == 1 and rec["link"]["rejoins"] == 0
    first.stop()
    host.stop()


def test_a_node_killed_and_restarted_gets_its_id_back_before_any_timeout(procs):
    host, endpoint = procs.host("--heartbeat-timeout-ms", "20000")  # the timeout cannot be what frees it
    a, a_out = procs.peer("a", endpoint)
    procs.wait_peer(a_out, lambda r: r["joined"], 15.0, "a to join", a)
    a.kill()
    t0 = time.monotonic()
    a2_out = procs.dir / "peer-a2.json"
    a2, _ = procs.peer("a", endpoint, "--out", str(a2_out))
    procs.wait_peer(a2_out, lambda r: r["joined"], 15.0, "the restarted a to join", a2)
    assert time.monotonic() - t0 < 10.0
    a2.stop()
    host.stop()
    left = host.last_json_line()["peers_left"]
    assert left.get("disconnected", 0) + left.get("replaced", 0) == 1 and "timeout" not in left


def test_curve_a_key_for_b_cannot_join_as_a_and_a_stolen_key_cannot_take_a_live_id(procs, tmp_path):
    from gleam_host.cli import main as host_main

    keys, authorised = tmp_path / "keys", tmp_path / "authorised"
    authorised.mkdir()
    for name in ("host", "a", "b"):
        assert host_main(["keygen", str(keys), "--name", name]) == 0
        if name != "host":
            (authorised / f"{name}.key").write_bytes((keys / f"{name}.key").read_bytes())
    host, endpoint = procs.host("--curve-dir", str(authorised), "--curve-secret-key", str(keys / "host.key_secret"))

    def curve(name):
        return ["--curve-secret-key", str(keys / f"{name}.key_secret"), "--curve-server-key", str(keys / "host.key")]

    a, a_out = procs.peer("a", endpoint, *curve("a"))
    b, b_out = procs.peer("b", endpoint, *curve("b"))
    procs.wait_peer(b_out, lambda r: _received_from(r, "a") >= 5, 20.0, "b to hear a", b)
    wrong, _ = procs.peer("a", endpoint, *curve("b"), "--out", str(tmp_path / "wrong.json"))  # b's key, posing as a
    procs.wait_for(lambda: not wrong.alive(), 15.0, "b's key posing as a to give up")
    assert wrong.popen.returncode == 2 and "our CurveZMQ key is authorised for another id" in wrong.stderr_tail()
    stolen, _ = procs.peer("a", endpoint, *curve("a"), "--out", str(tmp_path / "stolen.json"))  # a's key, stolen
    procs.wait_for(lambda: not stolen.alive(), 15.0, "the stolen key to give up")
    assert stolen.popen.returncode == 2 and "node id a is in use" in stolen.stderr_tail()
    rec = procs.read_json(a_out)
    assert rec["joined"] and rec["link"]["joins"] == 1 and rec["link"]["rejoins"] == 0
    for p in (a, b):
        p.stop()
    host.stop(sig=signal.SIGINT)
    stats = host.last_json_line()
    assert stats["rejects"]["wrong_key"] >= 1 and stats["rejects"]["id_in_use"] >= 1
    assert stats["nodes"]["a"]["joins"] == 1 and set(stats["nodes"]) == {"a", "b"}


def test_oversize_frames_are_counted_and_logged_and_goodbyes_are_not(procs):
    host, endpoint = procs.host()
    a, a_out = procs.peer("a", endpoint)
    procs.wait_peer(a_out, lambda r: r["joined"], 15.0, "a to join", a)
    ctx = zmq.Context()
    try:
        for _ in range(3):  # ordinary connections that come and go: not counted
            s = ctx.socket(zmq.DEALER)
            s.connect(endpoint)
            s.send_multipart(_impostor_messages("polite", 0)[0])
            assert s.poll(5000)
            s.close(linger=0)
        big = ctx.socket(zmq.DEALER)
        big.connect(endpoint)
        big.send_multipart([TARGET.encode(), b"\0" * (100 * 1024 * 1024)])  # 100 MB, 100x the cap
        procs.wait_for(
            lambda: "sent a frame over the 1024 KiB limit" in host.stderr_tail(100_000),
            15.0,
            "the host's warning about the oversize frame",
        )
        big.close(linger=0)
    finally:
        ctx.term()
    assert procs.read_json(a_out)["joined"]
    a.stop()
    host.stop()
    stats = host.last_json_line()
    assert stats["connections_dropped"] == {"oversize_frame": 1}, stats["connections_dropped"]
