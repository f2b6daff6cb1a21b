"""``gleam-host --serve``: a dashboard of the room — nodes, targets, per-node rates in and out, drops
and rejects by reason, link states — as a page (``GET /``) and JSON (``GET /api/state``), and the
same counters for Prometheus (``GET /metrics``, gleam_host.metrics).

Runs in the host's event loop: once a second a task takes the relay's stats snapshot (the callable
gleam_host.server.serve hands over) and turns counters into per-node rates; the page polls the JSON.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import pathlib
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from aiohttp import web

from gleam_common.http import start_app, url_of

log = logging.getLogger(__name__)

PAGE = pathlib.Path(__file__).with_name("static") / "dashboard.html"
SAMPLE_INTERVAL_S = 1.0
HISTORY = 120  # samples of the totals kept for the page's charts
_RATE_FIELDS = ("lists_in", "bytes_in", "lists_out", "bytes_out")


def node_rows(prev: dict | None, cur: dict, dt_s: float) -> list[dict[str, Any]]:
    """One row per node id the relay knows: counters, per-second rates since `prev`, link state."""
    joined = {n for members in cur.get("targets", {}).values() for n in members}
    rows = []
    for node_id, s in sorted(cur.get("nodes", {}).items()):
        p = (prev or {}).get("nodes", {}).get(node_id, {})
        row = {
            "node_id": node_id,
            **s,
            "state": "joined" if node_id in joined else f"left ({s.get('left_reason') or 'unknown'})",
        }
        for f in _RATE_FIELDS:
            delta = s.get(f, 0) - p.get(f, 0)
            row[f"{f}_per_s"] = round(delta / dt_s, 2) if prev is not None and dt_s > 0 and delta >= 0 else None
        rows.append(row)
    return rows


class HostDashboard:
    """The dashboard server; ``set_source`` receives the relay's stats callable once the host serves."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0) -> None:
        self.host = host
        self.port = port
        self._source: Callable[[], dict] | None = None
        self._runner: web.AppRunner | None = None
        self._sampler: asyncio.Task | None = None
        self._prev: tuple[float, dict] | None = None
        self._state: dict[str, Any] = {"serving": False}
        self._history: deque = deque(maxlen=HISTORY)

    @property
    def url(self) -> str:
        return url_of(self.host, self.port)

    def set_source(self, source: Callable[[], dict]) -> None:
        self._source = source
        self._sample()

    async def start(self) -> str:
        app = web.Application()
        app.router.add_get("/", self._page)
        app.router.add_get("/api/state", self._api_state)
        from gleam_common.metrics import metrics_handler, metrics_registry

        from .metrics import HostCollector

        collector = HostCollector(lambda: None if self._source is None else self._source())
        self.registry = metrics_registry([collector])
        app.router.add_get("/metrics", metrics_handler(self.registry, [collector]))
        self._runner, self.port = await start_app(app, self.host, self.port, "host dashboard")
        self._sampler = asyncio.get_running_loop().create_task(self._sample_loop(), name="gleam-host-dashboard")
        log.info("host dashboard on %s", self.url)
        return self.url

    async def stop(self) -> None:
        if self._sampler is not None:
            self._sampler.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._sampler
        if self._runner is not None:
            await self._runner.cleanup()
            self._runner = None

    async def _sample_loop(self) -> None:
        while True:
            await asyncio.sleep(SAMPLE_INTERVAL_S)
            self._sample()

    def _sample(self) -> None:
        if self._source is None:
            return
        now = time.time()
        cur = self._source()
        prev_t, prev = self._prev if self._prev is not None else (now, None)
        dt_s = now - prev_t
        totals = {f: cur.get(f, 0) for f in ("bytes_in", "bytes_out", "lists_in", "lists_out")}
        rates = {
            f"{f}_per_s": (round((v - prev.get(f, 0)) / dt_s, 2) if prev is not None and dt_s > 0 else None)
            for f, v in totals.items()
        }
        self._history.append({"t": round(now, 3), **rates, "nodes": cur.get("nodes_joined", 0)})
        self._state = {
            "serving": True,
            "time_s": round(now, 3),
            "stats": cur,
            "rates": rates,
            "nodes": node_rows(prev, cur, dt_s),
            "history": list(self._history),
        }
        self._prev = (now, cur)

    async def _page(self, request: web.Request) -> web.StreamResponse:
        return web.FileResponse(PAGE, headers={"Cache-Control": "no-cache"})

    async def _api_state(self, request: web.Request) -> web.StreamResponse:
        return web.json_response(self._state, dumps=lambda o: json.dumps(o, default=str))
