"""Prometheus for the node and the host: a registry of their own, the ``GET /metrics`` aiohttp
handler, and the metric families their collectors build from the counters they already keep.

A scrape reads the program's state on the event loop (each `Snapshot` collector's ``snapshot()``:
a stats dict, well under a millisecond) and formats the text in a worker thread (prometheus-client's
formatting is ~20 µs a series: ~14 ms for a host with 128 nodes, which the loop must not wait for;
bench/bench_metrics.py). Imported only when serving (``--serve``).
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable, Iterable, Mapping
from typing import Any, Protocol

from aiohttp import web
from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    GCCollector,
    PlatformCollector,
    ProcessCollector,
    generate_latest,
)
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

__all__ = ["Snapshot", "metrics_registry", "metrics_handler", "gauge", "counter", "counter_by_reason"]


class Snapshot(Protocol):
    """A collector that reads its program's state in ``snapshot()`` (on the event loop) and builds
    its families from that copy in ``collect()`` (in a worker thread)."""

    def snapshot(self) -> None: ...

    def collect(self) -> Iterable[Any]: ...


def metrics_registry(collectors: Iterable[Any] = ()) -> CollectorRegistry:
    """A CollectorRegistry of its own (not prometheus_client's global one: tests run several servers
    in one process) with the process metrics (CPU seconds, resident memory bytes, open file
    descriptors, start time), Python's GC and platform info, plus `collectors`."""
    registry = CollectorRegistry()
    ProcessCollector(registry=registry)
    PlatformCollector(registry=registry)
    GCCollector(registry=registry)
    for collector in collectors:
        registry.register(collector)
    return registry


def metrics_handler(
    registry: CollectorRegistry, snapshots: Iterable[Snapshot] = ()
) -> Callable[[web.Request], Awaitable[web.StreamResponse]]:
    """An aiohttp handler for ``GET /metrics``: `registry` in the Prometheus text format.

    `snapshots` (collectors registered in `registry`) read the program's state on the loop first;
    then the whole registry is collected and formatted in a worker thread.
    """
    snapshots = tuple(snapshots)

    async def handle(request: web.Request) -> web.StreamResponse:
        for collector in snapshots:
            collector.snapshot()
        body = await asyncio.to_thread(generate_latest, registry)
        return web.Response(body=body, headers={"Content-Type": CONTENT_TYPE_LATEST, "Cache-Control": "no-cache"})

    return handle


def gauge(name: str, text: str, value: float) -> GaugeMetricFamily:
    """A gauge family of one unlabelled value."""
    family = GaugeMetricFamily(name, text)
    family.add_metric([], value)
    return family


def counter(name: str, text: str, value: float) -> CounterMetricFamily:
    """A counter family of one unlabelled value (`name` without ``_total``: the family adds it)."""
    family = CounterMetricFamily(name, text)
    family.add_metric([], value)
    return family


def counter_by_reason(name: str, text: str, counts: Mapping[str, float]) -> CounterMetricFamily:
    """A counter family with one ``reason`` label per key of `counts`."""
    family = CounterMetricFamily(name, text, labels=["reason"])
    for reason, count in sorted(counts.items()):
        family.add_metric([reason], count)
    return family
