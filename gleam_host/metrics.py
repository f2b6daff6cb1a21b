"""``GET /metrics`` of ``gleam-host --serve``: the relay's counters in the Prometheus text format.

A prometheus_client collector over the stats snapshot `gleam_host.server.serve` hands over (the
same numbers as the log's stats lines and ``--stats-file``), taken on the event loop at every
scrape (`snapshot`) and turned into metric families off it (`collect`, gleam_common.metrics), so
nothing is counted twice and the relay itself knows nothing of Prometheus. Names follow Prometheus
conventions: base units (bytes, seconds), ``_total`` for counters, and ``node``/``target``/``reason``
labels; a node that left keeps its counters (they never go back), and its queue gauge disappears.
docs/metrics.md lists every metric.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, InfoMetricFamily, Metric

from gleam_common.metrics import counter, gauge
from gleam_common.metrics import counter_by_reason as _by_reason
from protocol import PROTOCOL_VERSION

__all__ = ["HostCollector"]

# NodeStats counters exported per node: (metric name without the prefix, stats field, help text).
_PER_NODE_COUNTERS = (
    ("received_lists", "lists_in", "Sample lists received from the node."),
    ("received_bytes", "bytes_in", "Bytes of sample lists received from the node."),
    ("sent_lists", "lists_out", "Sample lists relayed to the node."),
    ("sent_bytes", "bytes_out", "Bytes of sample lists relayed to the node."),
    ("joins", "joins", "Times the node joined (a re-join after a restart counts again)."),
)
# Lists meant for a node that it never got, by reason (its queue was full, they were too old, or
# its connection was gone).
_FOR_NODE_DROPS = (
    ("queue_full", "dropped_lists_for_node"),
    ("stale", "stale_lists_for_node"),
    ("unsendable", "unsendable_lists_for_node"),
)


class HostCollector:
    """Collector of the host's metrics; `source` returns the relay stats dict (None: not serving yet).

    ``snapshot()`` calls `source` (on the event loop: it reads the relay and the shell's socket
    monitor); ``collect()`` builds the families from the last snapshot (in any thread).
    """

    def __init__(self, source: Callable[[], dict | None]) -> None:
        self._source = source
        self._stats: dict | None = None

    def snapshot(self) -> None:
        self._stats = self._source()

    def describe(self) -> list[Metric]:
        return []  # the families depend on the snapshot; registering must not call source()

    def collect(self) -> Iterator[Metric]:
        stats = self._stats
        if not stats:
            return
        info = InfoMetricFamily("gleam_host", "The host's run: its epoch and wire protocol version.")
        info.add_metric(
            [],
            {
                "epoch": str(stats.get("host_epoch", "")),
                "protocol": str(PROTOCOL_VERSION),
                "endpoint": str(stats.get("endpoint", "")),
            },
        )
        yield info
        yield gauge("gleam_host_uptime_seconds", "Seconds since the relay started.", float(stats.get("uptime_s", 0.0)))

        joined = GaugeMetricFamily("gleam_host_joined_nodes", "Nodes joined now, per target.", labels=["target"])
        for target, members in sorted(stats.get("targets", {}).items()):
            joined.add_metric([target], len(members))
        yield joined

        nodes = stats.get("nodes", {})
        for name, field, text in _PER_NODE_COUNTERS:
            family = CounterMetricFamily(f"gleam_host_{name}", text, labels=["node", "target"])
            for node_id, n in sorted(nodes.items()):
                family.add_metric([node_id, n.get("target_id", "")], n.get(field, 0))
            yield family
        for_node = CounterMetricFamily(
            "gleam_host_dropped_lists_for_node",
            "Lists meant for the node that it never got, by reason.",
            labels=["node", "target", "reason"],
        )
        from_node = CounterMetricFamily(
            "gleam_host_dropped_lists_from_node",
            "The node's own lists the host dropped, by reason.",
            labels=["node", "target", "reason"],
        )
        for node_id, n in sorted(nodes.items()):
            target = n.get("target_id", "")
            for reason, field in _FOR_NODE_DROPS:
                for_node.add_metric([node_id, target, reason], n.get(field, 0))
            for reason, count in sorted(n.get("lists_dropped", {}).items()):
                from_node.add_metric([node_id, target, reason], count)
        yield for_node
        yield from_node

        queued = GaugeMetricFamily(
            "gleam_host_queued_lists", "Lists queued for a joined node now.", labels=["node", "target"]
        )
        control = GaugeMetricFamily(
            "gleam_host_queued_control_messages",
            "Control messages queued for a joined node now.",
            labels=["node", "target"],
        )
        for node_id, q in sorted(stats.get("queues", {}).items()):
            target = nodes.get(node_id, {}).get("target_id", "")
            queued.add_metric([node_id, target], q.get("lists", 0))
            control.add_metric([node_id, target], q.get("control", 0))
        yield queued
        yield control

        yield _by_reason(
            "gleam_host_dropped_lists", "Sample lists dropped, by reason (all nodes).", stats.get("drops", {})
        )
        yield _by_reason(
            "gleam_host_rejected_messages",
            "Remote messages rejected as garbage or refused, by reason.",
            stats.get("rejects", {}),
        )
        yield _by_reason(
            "gleam_host_dropped_connections",
            "Connections the host's socket dropped for breaking the protocol, by reason.",
            stats.get("connections_dropped", {}),
        )
        yield _by_reason("gleam_host_peers_left", "Nodes that left, by reason.", stats.get("peers_left", {}))
        for name, field, text in (
            ("gleam_host_received_messages", "messages_in", "Messages received (every type)."),
            ("gleam_host_received_message_bytes", "bytes_in", "Bytes of every message received."),
            ("gleam_host_send_blocked", "send_blocked", "Sends put back because a node's pipe was full."),
        ):
            yield counter(name, text, stats.get(field, 0))
        if "curve_refused" in stats:
            yield counter(
                "gleam_host_curve_refused_handshakes",
                "CurveZMQ handshakes refused (a key not in --curve-dir).",
                stats["curve_refused"],
            )
