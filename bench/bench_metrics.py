"""What a Prometheus scrape of /metrics costs the host and the node, on and off the event loop.

    python3 bench/bench_metrics.py [--repeats 200]

A scrape (gleam_common.metrics.metrics_handler) takes the collectors' snapshots on the event loop
("on the loop": what the relay or the node's link waits) and collects and formats the text in a
worker thread ("worker"). Host: a sans-IO Relay with 2, 16 and 128 joined nodes that have relayed
lists (every per-node series filled); node: a standalone synthetic node after 30 updates in this
process. Baselines in the same run: the whole scrape on the loop (as a plain handler would do it),
and ``GET /api/state``'s JSON of the same stats (which runs on the loop). Median ms over
--repeats calls each; one markdown table. Then what the node's update loop pays per update for
the histograms (NodeMetrics.on_map on one of the run's own UpdateRecords), in µs.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import pathlib
import sys

for _name in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from prometheus_client import generate_latest  # noqa: E402
from timing import median_ms  # noqa: E402

from gleam_common.metrics import metrics_registry  # noqa: E402
from gleam_host.metrics import HostCollector  # noqa: E402
from gleam_host.relay import Relay, RelayConfig  # noqa: E402
from protocol import Hello, SampleList, encode_message, encode_samples  # noqa: E402

T0 = 1_800_000_000.0


def _relay(n_nodes: int) -> Relay:
    import numpy as np

    relay = Relay(RelayConfig(), host_epoch="bench", now_s=T0)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(64, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    block = encode_samples(d, rng.uniform(0.1, 1.0, size=(64, 3)))
    for i in range(n_nodes):
        node, target = f"node-{i:03d}", f"target-{i % 4}"
        relay.receive(node.encode(), encode_message(Hello(node_id=node, target_id=target, max_age_ms=1000)), T0)
        relay.receive(
            node.encode(),
            encode_message(
                SampleList(
                    node_id=node,
                    target_id=target,
                    sequence=1,
                    capture_time_ms=int(T0 * 1000),
                    max_age_ms=1000,
                    viewpoint=(0.0, 0.0, 1.0),
                    view_direction=(0.0, 0.0, -1.0),
                    count=64,
                    block=block,
                )
            ),
            T0,
        )
    for item in relay.pop_outgoing(T0):
        relay.sent(item, T0)
    return relay


def _node_runtime():
    from gleam_node.config import NodeConfig
    from gleam_node.runtime import NodeRuntime

    records = []
    runtime = NodeRuntime(
        NodeConfig(camera="synthetic:azimuth=30,fps=0", node_id="bench", frames=30, quality=False),
        on_update=records.append,
    )
    asyncio.run(runtime.run())
    return runtime, records[-1]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=200)
    args = p.parse_args(argv)
    cases = []
    for n in (2, 16, 128):
        relay = _relay(n)
        stats = lambda r=relay: r.stats(T0)  # noqa: E731
        collector = HostCollector(stats)
        cases.append((f"host, {n} nodes", metrics_registry([collector]), collector, stats))
    from gleam_node.viewer.metrics import NodeMetrics

    runtime, record = _node_runtime()
    metrics = NodeMetrics(runtime)
    cases.append(("node, standalone, coverage-4", metrics.registry, metrics.collector, runtime.stats))
    print(
        "| program | on the loop ms | worker ms | whole scrape on the loop ms (baseline) | "
        "/api/state JSON ms (baseline) | /metrics bytes |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    for name, registry, collector, stats in cases:
        collector.snapshot()
        loop = median_ms(collector.snapshot, args.repeats)
        worker = median_ms(lambda: generate_latest(registry), args.repeats)
        whole = median_ms(lambda: (collector.snapshot(), generate_latest(registry)), args.repeats)
        as_json = median_ms(lambda: json.dumps(stats(), default=str), args.repeats)
        print(
            f"| {name} | {loop:.3f} | {worker:.3f} | {whole:.3f} | {as_json:.3f} | {len(generate_latest(registry))} |"
        )
    per_update_us = 1e3 * median_ms(lambda: metrics.on_map(record), args.repeats)
    print(
        f"\nper update on the node's loop: {per_update_us:.1f} µs of histogram observations "
        f"({len(record.times_ms)} stage times of one own update)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
