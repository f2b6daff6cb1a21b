"""A joined client that floods the host with the largest legal sample lists, as fast as the socket
takes them (a real process for the fairness tests and bench/bench_flood.py).

    python tests/integration/flooder.py --endpoint tcp://127.0.0.1:PORT --duration-s 4

Joins as --node-id (a plain DEALER, no HostLink pacing), heartbeats every 0.5 s, sends one
65,536-sample list over and over (NOBLOCK; a full pipe is retried after 1 ms), and prints one JSON
line at the end: lists and bytes handed to the socket.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import zmq

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from protocol import MAX_SAMPLES_PER_LIST, Heartbeat, Hello, SampleList, encode_message, encode_samples  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--endpoint", required=True)
    p.add_argument("--node-id", default="flood")
    p.add_argument("--target", default="rig-1")
    p.add_argument("--duration-s", type=float, default=4.0)
    args = p.parse_args(argv)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(MAX_SAMPLES_PER_LIST, 3))
    block = encode_samples(d / np.linalg.norm(d, axis=1, keepdims=True), rng.uniform(0, 1, (MAX_SAMPLES_PER_LIST, 3)))
    ctx = zmq.Context()
    s = ctx.socket(zmq.DEALER)
    s.setsockopt(zmq.LINGER, 0)
    s.setsockopt(zmq.SNDHWM, 16)
    s.setsockopt(zmq.ROUTING_ID, args.node_id.encode())  # what hosts before issue 12 required
    s.connect(args.endpoint)
    s.send_multipart(encode_message(Hello(node_id=args.node_id, target_id=args.target, max_age_ms=2000)))
    if not s.poll(10_000):
        print(json.dumps({"error": "no welcome"}))
        return 1
    s.recv_multipart()
    sent = nbytes = seq = 0
    next_beat = 0.0
    deadline = time.monotonic() + args.duration_s
    while (now := time.monotonic()) < deadline:
        if now >= next_beat:
            s.send_multipart(
                encode_message(
                    Heartbeat(node_id=args.node_id, target_id=args.target, sent_time_ms=int(time.time() * 1000))
                )
            )
            next_beat = now + 0.5
        while s.poll(0):
            s.recv_multipart()  # what the host relays to us: read and forget
        frames = encode_message(
            SampleList(
                node_id=args.node_id,
                target_id=args.target,
                sequence=seq,
                capture_time_ms=int(time.time() * 1000),
                max_age_ms=2000,
                viewpoint=(0.0, 0.0, 1.0),
                view_direction=(0.0, 0.0, -1.0),
                count=MAX_SAMPLES_PER_LIST,
                block=block,
            )
        )
        try:
            s.send_multipart(frames, zmq.NOBLOCK, copy=False)
        except zmq.Again:
            time.sleep(0.001)
            continue
        seq += 1
        sent += 1
        nbytes += len(frames[0]) + len(frames[1])
    s.close()
    ctx.term()
    print(json.dumps({"lists_sent": sent, "bytes_sent": nbytes, "duration_s": args.duration_s}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
