"""Relay benchmark: the GLEAM host (`gleam-host`, a real process) against a bare `zmq.proxy`
XSUB/XPUB relay (a C loop, also its own process), measured in the same run on loopback TCP.

For 2, 8 and 32 nodes sending 4,000-sample lists it measures
  * throughput: closed loop, each node keeps at most --window lists in flight (sent and not yet
    received by every other node), so neither relay drops; reports lists/s in and deliveries/s;
  * latency at a fixed rate (default 10 lists/s per node): send → receive time, one clock (all
    nodes live in this process), p50/p99. "Δ vs proxy" (added latency) = GLEAM minus bare proxy at
    the same percentile; the host's own receive → send time (from its stats) is shown as well;
and the bytes per sample on the wire, including ZMTP framing (and TCP/IPv4 at a 1500-byte MTU),
against the 16 bytes of GLEAM's Unity implementation.

    python3 bench/bench_relay.py [--duration-s 3] [--nodes 2 8 32] [--rate-lists-per-s 10]

Prints a markdown table. The bare proxy gets one topic per sender and each node subscribes to all
topics but its own, so it too delivers N-1 copies of every list (the same frames otherwise).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zmq

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from protocol import (  # noqa: E402
    Heartbeat,
    Hello,
    SampleList,
    decode_message,
    encode_message,
    encode_samples,
    frames_wire_bytes,
    list_wire_bytes,
)

TARGET = "rig-1"
GLEAM_UNITY_BYTES_PER_SAMPLE = 16
_SEQ_KEY = b"\xa8sequence\xcf"  # canonical msgpack: fixstr "sequence" then a uint64


# --- relays in their own processes ----------------------------------------------------------------


def _serve_proxy(ready_file: str) -> int:
    """Child mode: a bare XSUB (nodes publish) / XPUB (nodes subscribe) zmq.proxy."""
    ctx = zmq.Context()
    xsub = ctx.socket(zmq.XSUB)
    xpub = ctx.socket(zmq.XPUB)
    for s in (xsub, xpub):
        s.setsockopt(zmq.LINGER, 0)
    xsub_port = xsub.bind_to_random_port("tcp://127.0.0.1")
    xpub_port = xpub.bind_to_random_port("tcp://127.0.0.1")
    tmp = ready_file + ".tmp"
    Path(tmp).write_text(json.dumps({"xsub": f"tcp://127.0.0.1:{xsub_port}", "xpub": f"tcp://127.0.0.1:{xpub_port}"}))
    os.replace(tmp, ready_file)
    # zmq.proxy blocks in C and a signal may land on a ZMQ I/O thread, so the proxy runs in a
    # daemon thread and the main thread only waits for SIGTERM, then exits the process.
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    threading.Thread(target=zmq.proxy, args=(xsub, xpub), daemon=True).start()
    while not stop.wait(0.5):
        pass
    sys.stdout.flush()
    os._exit(0)


def _wait_file(path: Path, proc: subprocess.Popen, timeout_s: float = 15.0) -> str:
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        if proc.poll() is not None:
            raise RuntimeError(f"relay process exited with {proc.returncode}")
        if time.monotonic() > deadline:
            raise RuntimeError(f"relay did not write {path} within {timeout_s} s")
        time.sleep(0.01)
    return path.read_text().strip()


class RelayProcess:
    def __init__(self, kind: str, tmp: Path) -> None:
        self.kind = kind
        stem = f"{kind}-{time.monotonic_ns()}"
        ready = tmp / f"{stem}.ready"
        # The host writes its final stats (with its own receive → send latency) here at exit.
        self.stats_file: Path | None = tmp / f"{stem}.stats.json" if kind == "gleam" else None
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        if kind == "gleam":
            argv = [sys.executable, "-m", "gleam_host", "--bind", "tcp://127.0.0.1:*", "--ready-file", str(ready),
                    "--stats-interval-s", "0", "--queue-max-lists", "64", "--log-level", "WARNING",
                    "--stats-file", str(self.stats_file),
                    "--node-bandwidth", "0"]  # raw relay throughput: no per-sender budget  # fmt: skip
        else:
            argv = [sys.executable, str(Path(__file__).resolve()), "--serve-proxy", str(ready)]
        self.proc = subprocess.Popen(argv, cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True)
        text = _wait_file(ready, self.proc)
        self.endpoints = json.loads(text) if kind == "proxy" else {"router": text}

    def stop(self) -> dict:
        self.proc.send_signal(signal.SIGTERM)
        try:
            out, _ = self.proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.communicate(timeout=10)
            raise RuntimeError(f"{self.kind} relay did not stop within 20 s of SIGTERM") from None
        if self.proc.returncode != 0:
            raise RuntimeError(f"{self.kind} relay exited with {self.proc.returncode}")
        if self.stats_file is None:
            return {}
        try:
            return json.loads(self.stats_file.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise RuntimeError(f"{self.kind} relay exited cleanly without writing {self.stats_file}") from None


# --- nodes (all in this process, so send and receive times share one clock) ---------------------


def _template_frames(node_id: str, samples: int) -> tuple[list[bytes], int]:
    rng = np.random.default_rng(abs(hash(node_id)) % 2**32)
    d = rng.normal(size=(samples, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    msg = SampleList(
        node_id=node_id, target_id=TARGET, sequence=0, capture_time_ms=int(time.time() * 1000), max_age_ms=60_000,
        viewpoint=(0.0, 0.2, 0.6), view_direction=(0.0, 0.0, -1.0), count=samples,
        block=encode_samples(d, rng.uniform(0.01, 4.0, size=(samples, 3))),
    )  # fmt: skip
    frames = encode_message(msg)
    offset = frames[1].find(_SEQ_KEY, 0, 400)
    assert offset >= 0
    return frames, offset + len(_SEQ_KEY)


def _sequence_of(body) -> int:
    view = memoryview(body)
    head = bytes(view[:400])
    i = head.find(_SEQ_KEY)
    if i < 0:
        return -1
    i += len(_SEQ_KEY)
    return int.from_bytes(head[i : i + 8], "big")


class Nodes:
    """N nodes on one relay; `send(i, seq)` publishes list `seq` from node i; `recv_ready()` yields
    (receiver index, sequence) for every sample list that arrived."""

    def __init__(self, kind: str, relay: RelayProcess, n: int, samples: int, ctx: zmq.Context) -> None:
        self.kind = kind
        self.n = n
        self.ids = [f"n{i:02d}" for i in range(n)]
        self.templates = [_template_frames(node, samples) for node in self.ids]
        self.wire_bytes = frames_wire_bytes(self.templates[0][0])
        self.poller = zmq.Poller()
        self.socks_in: list[zmq.Socket] = []
        self.socks_out: list[zmq.Socket] = []
        self.index_of: dict[zmq.Socket, int] = {}
        self._next_heartbeat_s = 0.0
        if kind == "gleam":
            for node in self.ids:
                s = ctx.socket(zmq.DEALER)
                s.setsockopt(zmq.LINGER, 0)
                s.setsockopt(zmq.ROUTING_ID, node.encode())
                s.setsockopt(zmq.RCVHWM, 100_000)
                s.connect(relay.endpoints["router"])
                self.socks_in.append(s)
                self.socks_out.append(s)
            for node, s in zip(self.ids, self.socks_in):
                s.send_multipart(encode_message(Hello(node_id=node, target_id=TARGET, max_age_ms=60_000)))
            self._expect_welcomes()
        else:
            # One topic per sender, and each SUB subscribes to every topic but its own, so the bare
            # proxy, like the host, delivers N-1 copies of each list (never the sender's own).
            self.topics = [f"{TARGET}|{node}".encode() for node in self.ids]
            for i in range(n):
                pub = ctx.socket(zmq.PUB)
                sub = ctx.socket(zmq.SUB)
                for s in (pub, sub):
                    s.setsockopt(zmq.LINGER, 0)
                sub.setsockopt(zmq.RCVHWM, 100_000)
                pub.connect(relay.endpoints["xsub"])
                sub.connect(relay.endpoints["xpub"])
                for j, topic in enumerate(self.topics):
                    if j != i:
                        sub.setsockopt(zmq.SUBSCRIBE, topic)
                self.socks_out.append(pub)
                self.socks_in.append(sub)
            self._await_subscriptions()
        for i, s in enumerate(self.socks_in):
            self.index_of[s] = i
            self.poller.register(s, zmq.POLLIN)

    def _expect_welcomes(self) -> None:
        pending = set(range(self.n))
        deadline = time.monotonic() + 10.0
        while pending and time.monotonic() < deadline:
            for i in list(pending):
                s = self.socks_in[i]
                while s.poll(0):
                    if decode_message(s.recv_multipart()).__class__.__name__ == "Welcome":
                        pending.discard(i)
            time.sleep(0.005)
        if pending:
            raise RuntimeError(f"{len(pending)} nodes got no Welcome")
        self.drain_control()

    def _await_subscriptions(self) -> None:
        # PUB/SUB's slow joiner: probe from every PUB until every SUB has heard every other node;
        # a list lost to a missing subscription would stall the closed-loop throughput run.
        deadline = time.monotonic() + 20.0
        heard = [set() for _ in range(self.n)]
        while any(len(h) < self.n - 1 for h in heard):
            if time.monotonic() > deadline:
                raise RuntimeError("proxy subscriptions did not propagate")
            for j, pub in enumerate(self.socks_out):
                pub.send_multipart([self.topics[j], b"probe"])
            time.sleep(0.02)
            for i, s in enumerate(self.socks_in):
                while s.poll(0):
                    topic, _ = s.recv_multipart()
                    heard[i].add(topic)
        time.sleep(0.05)
        self.drain_control()

    def drain_control(self) -> None:
        for s in self.socks_in:
            while s.poll(0):
                s.recv_multipart()

    def heartbeat(self, now_s: float) -> None:
        if self.kind != "gleam" or now_s < self._next_heartbeat_s:
            return
        self._next_heartbeat_s = now_s + 0.5
        for node, s in zip(self.ids, self.socks_out):
            s.send_multipart(
                encode_message(Heartbeat(node_id=node, target_id=TARGET, sent_time_ms=int(time.time() * 1000)))
            )

    def send(self, i: int, seq: int) -> None:
        frames, offset = self.templates[i]
        body = bytearray(frames[1])
        body[offset : offset + 8] = seq.to_bytes(8, "big")
        topic = frames[0] if self.kind == "gleam" else self.topics[i]
        self.socks_out[i].send_multipart([topic, body], copy=False)

    def receive(self, timeout_ms: float) -> list[tuple[int, int]]:
        got = []
        for s, _ in self.poller.poll(timeout_ms):
            i = self.index_of[s]
            for _ in range(256):
                try:
                    frames = s.recv_multipart(zmq.NOBLOCK, copy=False)
                except zmq.Again:
                    break
                if len(frames) == 2 and len(frames[1]) > 1000:  # a sample list, not control
                    got.append((i, _sequence_of(frames[1].buffer)))
        return got

    def close(self) -> None:
        for s in {*self.socks_in, *self.socks_out}:
            s.close(0)


# --- measurements -----------------------------------------------------------------------------------


def measure_throughput(nodes: Nodes, duration_s: float, window: int) -> dict:
    """Closed loop: each node keeps <= `window` lists in flight; returns lists/s and deliveries/s."""
    n = nodes.n
    remaining: dict[int, int] = {}  # seq -> receivers still to get it
    sender_of: dict[int, int] = {}
    in_flight = [0] * n
    seq = 1
    delivered = 0
    lists_done = 0
    start = time.perf_counter()
    end = start + duration_s
    while True:
        now = time.perf_counter()
        if now >= end:
            break
        nodes.heartbeat(now)
        for i in range(n):
            if in_flight[i] < window:
                nodes.send(i, seq)
                remaining[seq] = n - 1
                sender_of[seq] = i
                in_flight[i] += 1
                seq += 1
        for receiver, s in nodes.receive(5):
            sender = sender_of.get(s)
            if sender is None or sender == receiver:
                continue
            delivered += 1
            remaining[s] -= 1
            if remaining[s] == 0:
                del remaining[s]
                in_flight[sender] -= 1
                lists_done += 1
    elapsed = time.perf_counter() - start
    # Let the stragglers land so the next measurement starts clean.
    drain_end = time.perf_counter() + 1.0
    while remaining and time.perf_counter() < drain_end:
        for receiver, s in nodes.receive(20):
            if s in remaining and sender_of[s] != receiver:
                remaining[s] -= 1
                if remaining[s] == 0:
                    del remaining[s]
    return {"lists_per_s": lists_done / elapsed, "deliveries_per_s": delivered / elapsed}


def measure_latency(nodes: Nodes, duration_s: float, rate_lists_per_s: float) -> dict:
    """Every node sends `rate_lists_per_s`, evenly staggered; returns send → receive percentiles."""
    n = nodes.n
    period_s = 1.0 / rate_lists_per_s
    sent_at: dict[int, float] = {}
    sender_of: dict[int, int] = {}
    latencies: list[float] = []
    start = time.perf_counter()
    next_send = [start + period_s * (i / n) for i in range(n)]
    seq = 1
    end = start + duration_s
    lost_window_end = end + 1.0
    while True:
        now = time.perf_counter()
        if now >= lost_window_end:
            break
        nodes.heartbeat(now)
        if now < end:
            for i in range(n):
                if now >= next_send[i]:
                    sent_at[seq] = time.perf_counter()
                    nodes.send(i, seq)
                    sender_of[seq] = i
                    seq += 1
                    next_send[i] += period_s
        wait_ms = max(0.0, (min(next_send) - time.perf_counter()) * 1000.0) if now < end else 20.0
        for receiver, s in nodes.receive(wait_ms):
            t = time.perf_counter()
            if s in sent_at and sender_of[s] != receiver:
                latencies.append(t - sent_at[s])
    expected = (seq - 1) * (n - 1)
    lat = np.array(latencies) * 1000.0
    return {
        "p50_ms": float(np.percentile(lat, 50)) if lat.size else math.nan,
        "p99_ms": float(np.percentile(lat, 99)) if lat.size else math.nan,
        "delivered": int(lat.size),
        "expected": int(expected),
    }


def _with_relay(kind: str, n: int, args, tmp: Path, ctx: zmq.Context, measure) -> tuple[dict, dict, int]:
    relay = RelayProcess(kind, tmp)
    try:
        nodes = Nodes(kind, relay, n, args.samples, ctx)
        try:
            result = measure(nodes)
            wire = nodes.wire_bytes
        finally:
            nodes.close()
    finally:
        stats = relay.stop()
    return result, stats, wire


def run_case(kind: str, n: int, args, tmp: Path, ctx: zmq.Context) -> dict:
    # A fresh relay per measurement, so the host's own latency stats cover the fixed-rate run only.
    tput, _, wire = _with_relay(
        kind, n, args, tmp, ctx, lambda nodes: measure_throughput(nodes, args.duration_s, args.window)
    )
    lat, stats, _ = _with_relay(
        kind, n, args, tmp, ctx, lambda nodes: measure_latency(nodes, args.latency_duration_s, args.rate_lists_per_s)
    )
    host_lat = stats.get("relay_latency_ms", {}) if stats else {}
    return {"kind": kind, "nodes": n, **tput, **lat, "wire_bytes": wire, "host_latency": host_lat}


def _fmt(x: float, digits: int = 2) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="GLEAM relay vs bare zmq.proxy: throughput, latency, wire bytes.")
    p.add_argument("--nodes", type=int, nargs="+", default=[2, 8, 32])
    p.add_argument("--samples", type=int, default=4000, help="samples per list (default %(default)s)")
    p.add_argument("--duration-s", type=float, default=3.0, help="throughput run per case (default %(default)s)")
    p.add_argument(
        "--latency-duration-s", type=float, default=5.0, help="fixed-rate run per case (default %(default)s)"
    )
    p.add_argument("--rate-lists-per-s", type=float, default=10.0, help="per node, latency run (default %(default)s)")
    p.add_argument("--window", type=int, default=16, help="lists in flight per node, throughput run")
    p.add_argument("--json", type=Path, help="also write the raw results here")
    p.add_argument("--serve-proxy", metavar="READY_FILE", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.serve_proxy:
        return _serve_proxy(args.serve_proxy)

    ctx = zmq.Context()
    results = []
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="bench-relay-") as tmp:
        for n in args.nodes:
            for kind in ("proxy", "gleam"):
                res = run_case(kind, n, args, Path(tmp), ctx)
                results.append(res)
                print(
                    f"# {kind:5s} {n:2d} nodes: {res['lists_per_s']:.0f} lists/s, p99 {res['p99_ms']:.2f} ms",
                    file=sys.stderr,
                )
    ctx.term()
    load_after = os.getloadavg()[0]

    by = {(r["kind"], r["nodes"]): r for r in results}
    print(f"## Relay: GLEAM host vs bare zmq.proxy (XSUB/XPUB), {args.samples}-sample lists, loopback TCP\n")
    print(f"Throughput: closed loop, {args.window} lists in flight per node, {args.duration_s:g} s. "
          f"Latency: every node at {args.rate_lists_per_s:g} lists/s for {args.latency_duration_s:g} s, send → receive. "
          f"Machine: {os.cpu_count()} CPUs, 1-min load average {load_before:.2f} before / {load_after:.2f} after "
          "(tail latencies on a shared machine mostly measure the other load).\n")  # fmt: skip
    print(
        "| nodes | relay | lists/s in | deliveries/s | lists/s vs proxy | latency p50 ms | latency p99 ms | Δ p50 vs proxy ms | Δ p99 vs proxy ms | host-internal p50/p99 ms | delivered |"
    )
    print("|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for n in args.nodes:
        base = by[("proxy", n)]
        for kind in ("proxy", "gleam"):
            r = by[(kind, n)]
            ratio = r["lists_per_s"] / base["lists_per_s"] if base["lists_per_s"] else math.nan
            added50 = r["p50_ms"] - base["p50_ms"] if kind == "gleam" else None
            added99 = r["p99_ms"] - base["p99_ms"] if kind == "gleam" else None
            hl = r["host_latency"]
            host_lat = f"{_fmt(hl.get('p50'), 3)} / {_fmt(hl.get('p99'), 3)}" if kind == "gleam" else "–"
            print(
                f"| {n} | {'GLEAM host' if kind == 'gleam' else 'bare zmq.proxy'} | {r['lists_per_s']:.0f} | "
                f"{r['deliveries_per_s']:.0f} | {ratio * 100:.0f} % | {_fmt(r['p50_ms'])} | {_fmt(r['p99_ms'])} | "
                f"{_fmt(added50) if added50 is not None else '–'} | {_fmt(added99) if added99 is not None else '–'} | "
                f"{host_lat} | {r['delivered']}/{r['expected']} |"
            )
    zmtp = list_wire_bytes(args.samples, node_id="n00", target_id=TARGET)
    tcp_overhead = math.ceil(zmtp / 1448) * 52  # IPv4 20 + TCP 20 + timestamps 12 per 1448-byte segment
    print()
    print("| bytes per sample on the wire | bytes/sample | vs GLEAM Unity (16) |")
    print("|---|---:|---:|")
    print(f"| sample block only (oct16 + RGB9E5) | 8.000 | {8 / GLEAM_UNITY_BYTES_PER_SAMPLE * 100:.0f} % |")
    print(f"| whole list incl. msgpack header + ZMTP framing ({zmtp} B / {args.samples}) | {zmtp / args.samples:.3f} | "
          f"{zmtp / args.samples / GLEAM_UNITY_BYTES_PER_SAMPLE * 100:.0f} % |")  # fmt: skip
    print(f"| … plus TCP/IPv4 headers at 1500 MTU | {(zmtp + tcp_overhead) / args.samples:.3f} | "
          f"{(zmtp + tcp_overhead) / args.samples / GLEAM_UNITY_BYTES_PER_SAMPLE * 100:.0f} % |")  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
