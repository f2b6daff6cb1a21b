"""``GET /metrics`` of ``gleam-node run --serve``: the node in the Prometheus text format.

Two sources. Times are histograms, observed from each update's `UpdateRecord` (a map listener on
the event loop: a few dict look-ups per update): the per-stage times, the whole update's and the
interval between updates' starts. Everything else is read from the runtime at each scrape — the
same numbers stats.json holds, taken on the event loop (``snapshot``) and turned into families in
the scrape's worker thread (gleam_common.metrics) — so nothing is counted twice: the map (coverage,
samples, lists, nodes, sample ages), the link (peers, bytes and lists up and down, drops), pose
failures by reason and the rejected object pixels. Base units (seconds, bytes, ratios in [0, 1]),
``_total`` on counters; docs/metrics.md lists every metric.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from prometheus_client import Histogram
from prometheus_client.core import CounterMetricFamily, InfoMetricFamily, Metric

from gleam_common.metrics import counter as _counter
from gleam_common.metrics import counter_by_reason as _by_reason
from gleam_common.metrics import gauge as _gauge
from gleam_common.metrics import metrics_registry

__all__ = ["NodeMetrics", "STAGES"]

# The stages an update's times_ms names (gleam_node.runtime); update_total is its own histogram.
STAGES = ("capture", "pose", "sampling", "network", "receive", "composition")
# 0.5 ms .. 10 s: a numpy pose on a big photo, a first numba compile, a 5 ms freshness-6 update.
_TIME_BUCKETS_S = (0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 10.0)
_INTERVAL_BUCKETS_S = (0.01, 0.025, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5, 0.75, 1.0, 2.0, 5.0)
# LinkStats drop counters by the reason label they get.
_LINK_DROPS = (
    ("bandwidth", "dropped_for_bandwidth"),
    ("away", "dropped_while_away"),
    ("stale", "dropped_stale"),
    ("receive_overflow", "dropped_received_overflow"),
)


class NodeMetrics:
    """The node's registry: `registry` for the handler, `on_map` for ``runtime.map_listeners``."""

    def __init__(self, runtime: Any) -> None:
        self.runtime = runtime
        self.collector = _NodeCollector(runtime)
        self.registry = metrics_registry([self.collector])
        self._stage = Histogram(
            "gleam_node_stage_duration_seconds",
            "Time of one pipeline stage in an update "
            "(receive and composition also in recompositions for peers' lists).",
            ["stage"],
            buckets=_TIME_BUCKETS_S,
            registry=self.registry,
        )
        for stage in STAGES:
            self._stage.labels(stage)  # every series from the start, so rate() sees the first one
        self._update = Histogram(
            "gleam_node_update_duration_seconds",
            "Time of one whole own update (capture to composed map).",
            buckets=_TIME_BUCKETS_S,
            registry=self.registry,
        )
        self._interval = Histogram(
            "gleam_node_update_interval_seconds",
            "Time between the starts of two own "
            "updates (the policy asks for gleam_node_update_interval_target_seconds).",
            buckets=_INTERVAL_BUCKETS_S,
            registry=self.registry,
        )
        self._last_own_start_s: float | None = None

    def on_map(self, record: Any) -> None:
        """Map listener (event loop): observe one update's times."""
        for stage, ms in record.times_ms.items():
            if stage in STAGES:
                self._stage.labels(stage).observe(ms / 1e3)
        if record.trigger != "own":
            return
        total_ms = record.times_ms.get("update_total")
        if total_ms is not None:
            self._update.observe(total_ms / 1e3)
        if self._last_own_start_s is not None:
            self._interval.observe(max(0.0, record.started_s - self._last_own_start_s))
        self._last_own_start_s = record.started_s


class _NodeCollector:
    """Reads the runtime's counters at each scrape (see the module docstring)."""

    def __init__(self, runtime: Any) -> None:
        self._runtime = runtime
        self._taken: tuple[dict, Any, str] | None = None  # (stats, the map's result, target id)

    def snapshot(self) -> None:
        """On the event loop: the stats document and the current map (an immutable result)."""
        rt = self._runtime
        self._taken = (rt.stats(), rt.result, "" if rt.target is None else rt.target.target_id)

    def describe(self) -> list[Metric]:
        return []  # families depend on the run (link or not); registering must not collect

    def collect(self) -> Iterator[Metric]:
        if self._taken is None:
            return
        stats, result, target_id = self._taken
        rt = self._runtime
        cfg = rt.config
        info = InfoMetricFamily("gleam_node", "The node: its id, target, policy and camera.")
        info.add_metric(
            [], {"node": cfg.node_id, "target": target_id, "policy": rt.policy.name, "camera": str(cfg.camera)}
        )
        yield info
        yield _gauge(
            "gleam_node_update_interval_target_seconds",
            "The update interval the policy asks for.",
            rt.policy.update_interval_ms / 1e3,
        )
        updates = CounterMetricFamily(
            "gleam_node_updates",
            "Maps composed: own updates, and recompositions for peers' lists between them.",
            labels=["trigger"],
        )
        updates.add_metric(["own"], stats["updates"])
        updates.add_metric(["peer"], stats["peer_composes"])
        yield updates
        yield _counter("gleam_node_sampled_frames", "Frames that gave samples.", stats["frames_sampled"])
        yield _counter(
            "gleam_node_skipped_update_slots",
            "Update slots skipped because an update overran.",
            stats["skipped_update_slots"],
        )
        yield _by_reason(
            "gleam_node_pose_failures", "Frames whose target pose failed, by reason.", stats["pose_failures"]
        )
        yield _by_reason(
            "gleam_node_rejected_pixels",
            "Object pixels rejected as samples, by reason.",
            stats["samples"]["rejected_pixels"]["total"],
        )
        samples = stats["samples"]
        yield _counter("gleam_node_sent_samples", "Samples sent in own lists.", samples["sent"])
        yield _counter("gleam_node_received_samples", "Samples received in peers' lists.", samples["received"])

        cube = stats["cubemap"]
        yield _gauge("gleam_node_map_samples", "Samples in the current map (own and peers').", cube["sample_count"])
        yield _gauge("gleam_node_map_lists", "Sample lists in the current map.", cube["list_count"])
        yield _gauge("gleam_node_map_nodes", "Nodes whose samples are in the current map.", len(cube["nodes"]))
        if result is not None:
            from gleam_node.viewer.stream import measured_fraction

            yield _gauge(
                "gleam_node_map_coverage_ratio",
                "Solid-angle fraction of the sphere that samples reached in the current map (the rest is filled).",
                measured_fraction(result.idw_mask),
            )
        for end in ("newest", "oldest"):
            age_ms = cube[f"{end}_sample_age_ms"]
            if age_ms is not None:
                yield _gauge(
                    f"gleam_node_map_{end}_sample_age_seconds",
                    f"Age of the map's {end} sample at the map's time.",
                    age_ms / 1e3,
                )

        link = stats["link"]
        if not link.get("connected"):
            return
        t = link["transport"]
        yield _gauge("gleam_node_host_joined", "1 while joined to the host, else 0.", 1 if link["joined"] else 0)
        yield _gauge("gleam_node_peers", "Other nodes joined on the target.", len(link["peers"]))
        yield _counter(
            "gleam_node_sent_bytes",
            "Bytes sent to the host (lists and control messages).",
            t["bytes_sent"] + t["control_bytes_sent"],
        )
        yield _counter(
            "gleam_node_received_bytes", "Bytes of peers' lists received from the host.", t["bytes_received"]
        )
        yield _counter("gleam_node_sent_lists", "Own lists sent to the host.", t["lists_sent"])
        yield _counter("gleam_node_received_lists", "Peers' lists received.", t["lists_received"])
        yield _gauge("gleam_node_send_queue_lists", "Own lists waiting for the uplink.", link["send_queue_lists"])
        drops = CounterMetricFamily(
            "gleam_node_dropped_lists",
            "Own lists not sent (bandwidth: the uplink could "
            "not keep up; away: no host; stale: older than their max age) and peers' "
            "lists dropped from a full receive queue (receive_overflow), by reason.",
            labels=["reason"],
        )
        for reason, field in _LINK_DROPS:
            drops.add_metric([reason], t[field])
        yield drops
        yield _counter(
            "gleam_node_host_dropped_lists",
            "Own lists the host dropped over this node's budget (from its heartbeats).",
            t["host_dropped_lists_from_us"],
        )
        yield _counter("gleam_node_host_joins", "Joins to a host (the first and every re-join).", t["joins"])
        yield _by_reason(
            "gleam_node_rejected_messages", "Messages from the host dropped as garbage, by reason.", t["rejected"]
        )
