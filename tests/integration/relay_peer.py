"""A real test client of the host, run as its own process by the integration tests.

It joins through `gleam_node.transport.HostLink`, publishes synthetic sample lists at a given rate
(each list's content is a deterministic function of (node id, sequence), so receivers can check
it arrived intact), and records everything it receives and every membership event into a JSON file
(rewritten atomically every --write-interval-s and at exit), which the tests poll.

    python tests/integration/relay_peer.py --endpoint tcp://127.0.0.1:PORT --node-id a --out a.json

Stops on SIGTERM/SIGINT or after --duration-s: sends Leave, writes the JSON, exits 0. If the host
refuses it (id in use, CurveZMQ key refused), it writes the JSON, prints the reason and exits 2.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import signal
import sys
import time
import zlib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from gleam_node.transport import CurveClientKeys, HostLink, HostRefusedError  # noqa: E402
from protocol import PeerJoined, PeerLeft, SampleList, Welcome, encode_samples  # noqa: E402
from protocol.bandwidth import parse_rate  # noqa: E402

log = logging.getLogger("relay_peer")

_MAX_LOG = 20_000  # bound on the receive log kept in memory and in the JSON


def expected_block(node_id: str, sequence: int, count: int) -> bytes:
    """The sample block node `node_id` publishes as list `sequence` (deterministic)."""
    rng = np.random.default_rng(zlib.crc32(f"{node_id}:{sequence}".encode()))
    d = rng.normal(size=(count, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return encode_samples(d, rng.uniform(1e-3, 10.0, size=(count, 3)))


def _write_json_atomic(path: Path, obj) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj), encoding="utf-8")
    os.replace(tmp, path)


class Recorder:
    def __init__(self, args, link: HostLink) -> None:
        self.args = args
        self.link = link
        self.started_s = time.time()
        self.published = 0
        self.received: dict[str, dict] = {}
        self.receive_log: list = []  # [receive time s, sender, sequence, host epoch]
        self.events: list = []
        self.corrupt = 0
        self.own_lists = 0

    def on_list(self, msg: SampleList, now_s: float) -> None:
        if msg.node_id == self.args.node_id:
            self.own_lists += 1
        rec = self.received.setdefault(
            msg.node_id, {"count": 0, "first_seq": msg.sequence, "last_seq": msg.sequence, "bytes": 0}
        )
        rec["count"] += 1
        rec["last_seq"] = msg.sequence
        rec["bytes"] += len(msg.block)
        if self.args.verify and msg.block != expected_block(msg.node_id, msg.sequence, msg.count):
            self.corrupt += 1
        if len(self.receive_log) < _MAX_LOG:
            self.receive_log.append([round(now_s, 4), msg.node_id, msg.sequence, self.link.host_epoch])

    def on_event(self, msg, now_s: float) -> None:
        if isinstance(msg, Welcome):
            self.events.append({"t": now_s, "type": "welcome", "epoch": msg.host_epoch, "peers": list(msg.peers)})
        elif isinstance(msg, PeerJoined):
            self.events.append({"t": now_s, "type": "peer_joined", "node": msg.node_id, "epoch": msg.host_epoch})
        elif isinstance(msg, PeerLeft):
            self.events.append(
                {"t": now_s, "type": "peer_left", "node": msg.node_id, "reason": msg.reason, "epoch": msg.host_epoch}
            )

    def snapshot(self, final: bool = False) -> dict:
        link = self.link
        return {
            "node_id": self.args.node_id,
            "pid": os.getpid(),
            "final": final,
            "time_s": time.time(),
            "joined": link.joined,
            "host_epoch": link.host_epoch,
            "peers": sorted(link.peers),
            "published": self.published,
            "received": self.received,
            "received_total": sum(r["count"] for r in self.received.values()),
            "corrupt": self.corrupt,
            "own_lists": self.own_lists,
            "events": self.events,
            "receive_log": self.receive_log,
            "send_queue_length": link.send_queue_length,
            "link": link.stats.as_dict(),
        }


async def _publish(args, link: HostLink, rec: Recorder, stop: asyncio.Event) -> None:
    if args.rate_lists_per_s <= 0:
        return
    period_s = 1.0 / args.rate_lists_per_s
    next_s = time.monotonic()
    seq = 0
    while not stop.is_set() and (args.publish_count < 0 or seq < args.publish_count):
        now_ms = int(time.time() * 1000)
        link.publish(
            SampleList(
                node_id=args.node_id,
                target_id=args.target,
                sequence=seq,
                capture_time_ms=now_ms,
                max_age_ms=args.max_age_ms,
                viewpoint=(0.3, 0.1, 0.6),
                view_direction=(0.0, 0.0, -1.0),
                count=args.samples,
                block=expected_block(args.node_id, seq, args.samples),
            )
        )
        seq += 1
        rec.published = seq
        next_s += period_s
        delay_s = next_s - time.monotonic()
        if delay_s < -1.0:  # fell far behind (e.g. a stalled machine): do not burst to catch up
            next_s = time.monotonic()
        try:
            await asyncio.wait_for(stop.wait(), max(0.0, delay_s))
        except TimeoutError:
            pass


async def _receive(link: HostLink, rec: Recorder, stop: asyncio.Event) -> None:
    while not stop.is_set():
        await link.wait_received(0.05)
        now_s = time.time()
        for msg in link.drain_received():
            rec.on_list(msg, now_s)
        for ev in link.drain_events():
            rec.on_event(ev, now_s)


async def _write(args, rec: Recorder, stop: asyncio.Event) -> None:
    out = Path(args.out)
    while not stop.is_set():
        _write_json_atomic(out, rec.snapshot())
        try:
            await asyncio.wait_for(stop.wait(), args.write_interval_s)
        except TimeoutError:
            pass


async def amain(args) -> int:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    link = HostLink(
        endpoint=args.endpoint,
        node_id=args.node_id,
        target_id=args.target,
        max_age_ms=args.max_age_ms,
        uplink_bytes_per_s=parse_rate(args.uplink_bandwidth),
        downlink_bytes_per_s=parse_rate(args.downlink_bandwidth),
        heartbeat_interval_ms=args.heartbeat_interval_ms,
        heartbeat_timeout_ms=args.heartbeat_timeout_ms,
        send_queue_max_lists=args.send_queue_max_lists,
        receive_queue_max_lists=1000,
        curve=CurveClientKeys.from_files(args.curve_secret_key, args.curve_server_key)
        if args.curve_secret_key
        else None,
    )
    rec = Recorder(args, link)
    run_task = asyncio.create_task(link.run())
    run_task.add_done_callback(lambda _t: stop.set())  # the link only ends by itself when refused
    tasks = [
        asyncio.create_task(_publish(args, link, rec, stop)),
        asyncio.create_task(_receive(link, rec, stop)),
        asyncio.create_task(_write(args, rec, stop)),
    ]
    if args.duration_s > 0:
        loop.call_later(args.duration_s, stop.set)
    await stop.wait()
    await asyncio.gather(*tasks)
    # Pick up anything that arrived just before the stop.
    now_s = time.time()
    for msg in link.drain_received():
        rec.on_list(msg, now_s)
    for ev in link.drain_events():
        rec.on_event(ev, now_s)
    await link.close()
    try:
        await run_task
    except HostRefusedError as exc:
        _write_json_atomic(Path(args.out), dict(rec.snapshot(final=True), refused=str(exc)))
        print(f"relay_peer: {exc}", file=sys.stderr)
        return 2
    _write_json_atomic(Path(args.out), rec.snapshot(final=True))
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--endpoint", required=True)
    p.add_argument("--node-id", required=True)
    p.add_argument("--target", default="rig-1")
    p.add_argument("--out", required=True, help="JSON record, rewritten atomically")
    p.add_argument("--rate-lists-per-s", type=float, default=10.0)
    p.add_argument("--publish-count", type=int, default=-1, help="stop publishing after N lists (-1 = never)")
    p.add_argument("--samples", type=int, default=256)
    p.add_argument("--max-age-ms", type=int, default=2000)
    p.add_argument("--uplink-bandwidth", default="0")
    p.add_argument("--downlink-bandwidth", default="0")
    p.add_argument("--heartbeat-interval-ms", type=int, default=1000)
    p.add_argument("--heartbeat-timeout-ms", type=int, default=3000)
    p.add_argument("--send-queue-max-lists", type=int, default=4)
    p.add_argument("--duration-s", type=float, default=0.0)
    p.add_argument("--write-interval-s", type=float, default=0.1)
    p.add_argument("--no-verify", dest="verify", action="store_false")
    p.add_argument("--curve-secret-key", help="this node's *.key_secret (turns CurveZMQ on)")
    p.add_argument("--curve-server-key", help="the host's public *.key")
    p.add_argument("--log-level", default="WARNING")
    args = p.parse_args(argv)
    logging.basicConfig(level=args.log_level, format=f"%(asctime)s {args.node_id} %(levelname)s %(name)s: %(message)s")
    return asyncio.run(amain(args))


if __name__ == "__main__":
    raise SystemExit(main())
