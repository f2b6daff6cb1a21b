"""bench/bench_relay.py gets the host's final stats (its internal latency column) from --stats-file."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_bench_relay_reads_the_hosts_final_stats(tmp_path):
    spec = importlib.util.spec_from_file_location("bench_relay", ROOT / "bench" / "bench_relay.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    relay = bench.RelayProcess("gleam", tmp_path)
    stats = relay.stop()
    assert stats["relay_latency_ms"]["count"] == 0 and stats["endpoint"] == relay.endpoints["router"]
