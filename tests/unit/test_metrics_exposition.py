"""/metrics, in process: the host's collector over a real sans-IO Relay, parsed back with
prometheus-client's own text parser; names follow Prometheus conventions."""

from __future__ import annotations

import re

from prometheus_client import generate_latest
from prometheus_client.parser import text_string_to_metric_families

from gleam_common.metrics import metrics_registry
from gleam_host.metrics import HostCollector
from gleam_host.relay import Relay, RelayConfig
from test_relay import T0, TARGET, flush, hello, sample_list  # tests/unit is on sys.path


def _samples(registry, collector) -> dict[tuple[str, tuple], float]:
    collector.snapshot()  # as the /metrics handler does on the loop before collecting
    text = generate_latest(registry).decode()
    out = {}
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def test_host_metrics_equal_the_relay_stats_and_move():
    # forward="all": the per-receiver queue (select mode keeps a window instead, and queues nothing)
    relay = Relay(RelayConfig(queue_max_lists=4, forward="all"), host_epoch="e1", now_s=T0)
    collector = HostCollector(lambda: {**relay.stats(T0), "endpoint": "tcp://x:1"})
    registry = metrics_registry([collector])
    for n in ("a", "b"):
        relay.receive(n.encode(), hello(n), T0)
    flush(relay, T0)
    before = _samples(registry, collector)
    for seq in range(3):
        relay.receive(b"a", sample_list("a", seq, T0), T0)
    out = flush(relay, T0)
    assert len(out["b"]) == 3
    relay.receive(b"zz", sample_list("zz", 0, T0), T0)  # not joined: rejected
    for seq in range(3, 10):
        relay.receive(b"a", sample_list("a", seq, T0), T0)  # b's queue takes 4: the oldest go
    after = _samples(registry, collector)
    stats = relay.stats(T0)
    a, b = (("node", "a"), ("target", TARGET)), (("node", "b"), ("target", TARGET))
    assert after[("gleam_host_received_lists_total", a)] == stats["nodes"]["a"]["lists_in"] == 10
    assert before[("gleam_host_received_lists_total", a)] == 0
    assert after[("gleam_host_sent_lists_total", b)] == 3
    assert after[("gleam_host_sent_bytes_total", b)] == stats["nodes"]["b"]["bytes_out"] > 0
    assert after[("gleam_host_joined_nodes", (("target", TARGET),))] == 2
    assert after[("gleam_host_queued_lists", b)] == 4
    assert after[("gleam_host_dropped_lists_total", (("reason", "queue_full"),))] == 3
    assert after[("gleam_host_dropped_lists_from_node_total", (*a[:1], ("reason", "queue_full"), a[1]))] == 3
    assert after[("gleam_host_rejected_messages_total", (("reason", "not_joined"),))] == 1
    assert after[("gleam_host_info", (("endpoint", "tcp://x:1"), ("epoch", "e1"), ("protocol", "1")))] == 1
    assert after[("process_resident_memory_bytes", ())] > 0


def test_metric_names_follow_prometheus_conventions():
    relay = Relay(RelayConfig(), host_epoch="e1", now_s=T0)
    relay.receive(b"a", hello("a"), T0)
    collector = HostCollector(lambda: relay.stats(T0))
    registry = metrics_registry([collector])
    collector.snapshot()
    text = generate_latest(registry).decode()
    families = list(text_string_to_metric_families(text))
    ours = [f for f in families if f.name.startswith("gleam_host")]
    assert len(ours) >= 15
    for f in ours:
        assert re.fullmatch(r"gleam_host(_[a-z]+)+", f.name), f.name
        assert f.documentation, f.name
        if f.type == "counter":
            assert all(s.name.endswith(("_total", "_created")) for s in f.samples), f.name
        assert not re.search(r"_(ms|kb|milliseconds|kilobytes)(_|$)", f.name), f"not a base unit: {f.name}"


def test_no_source_yet_exports_only_the_process():
    collector = HostCollector(lambda: None)
    names = {name for name, _ in _samples(metrics_registry([collector]), collector)}
    assert not any(n.startswith("gleam_") for n in names) and "process_cpu_seconds_total" in names
