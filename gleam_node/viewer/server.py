"""``gleam-node run --serve``: the node's viewer page and map stream, in the node's event loop (aiohttp).

Routes: ``GET /`` the viewer page (static/, three.js shipped in the package: no internet needed),
``GET /ws`` the map stream (gleam_node.viewer.stream: per map one JSON header then the float16
faces), ``GET /api/state`` the latest map header and the node's stats.json document, ``GET /metrics``
the node's metrics for Prometheus (gleam_node.viewer.metrics).

Cost on the node's update loop: the runtime calls :meth:`ViewerServer.on_map` after every composed
map; it only keeps a reference to the (immutable) map and some counters. While a client is
connected, a single encoder task turns the newest map into a header and float16 bytes in a worker
thread (SH9, main light, exposure) and hands it to every client's sender task; a map that arrives
while the encoder is busy replaces the waiting one, and a slow client skips maps instead of
queueing them. Without clients nothing is encoded (``/api/state`` encodes the newest map on request).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import pathlib
import time
from dataclasses import dataclass
from typing import Any

from aiohttp import WSMsgType, web

from gleam_common.http import start_app, url_of
from gleam_common.metrics import metrics_handler
from gleam_node.viewer.stream import PROTOCOL_VERSION, MapFrame, map_frame

log = logging.getLogger(__name__)

STATIC_DIR = pathlib.Path(__file__).with_name("static")
WS_HEARTBEAT_S = 10.0


@dataclass(frozen=True)
class _Pending:
    result: Any
    map_time_s: float
    extra: dict[str, Any]


class _Client:
    """One WebSocket client: the newest map waiting for it and the task that sends it."""

    def __init__(self, ws: web.WebSocketResponse, server: ViewerServer) -> None:
        self.ws = ws
        self._server = server
        self.waiting: tuple[str, bytes] | None = None
        self.ready = asyncio.Event()
        self.sent = 0
        self.skipped = 0

    def offer(self, text: str, payload: bytes) -> None:
        if self.waiting is not None:
            self.skipped += 1
        self.waiting = (text, payload)
        self.ready.set()

    async def send_loop(self) -> None:
        while not self.ws.closed:
            await self.ready.wait()
            self.ready.clear()
            item, self.waiting = self.waiting, None
            if item is None:
                continue
            t0 = time.perf_counter()
            await self.ws.send_str(item[0])
            await self.ws.send_bytes(item[1])
            # An upper bound of the loop's share: includes any wait for the socket to drain.
            self._server.loop_ms_total += (time.perf_counter() - t0) * 1e3
            self.sent += 1


class ViewerServer:
    """HTTP + WebSocket server of one NodeRuntime. ``await start()``, then ``await stop()``."""

    def __init__(self, runtime: Any, host: str = "127.0.0.1", port: int = 0) -> None:
        self.runtime = runtime
        self.host = host
        self.port = port
        self._runner: web.AppRunner | None = None
        self._clients: set[_Client] = set()
        self._pending: _Pending | None = None
        self._encoder: asyncio.Task | None = None
        self._latest: MapFrame | None = None
        self._latest_text: str | None = None
        self._sequence = 0
        self._last_own_start_s: float | None = None
        self._last_interval_ms: float | None = None
        self.maps_seen = 0
        self.maps_encoded = 0
        self.encode_ms_total = 0.0
        self.loop_ms_total = 0.0  # time on the event loop: on_map and the clients' sends
        self.metrics: Any = None  # gleam_node.viewer.metrics.NodeMetrics, made in start()

    @property
    def url(self) -> str:
        return url_of(self.host, self.port)

    def _app(self) -> web.Application:
        app = web.Application()
        app.router.add_get("/", self._index)
        app.router.add_get("/ws", self._ws)
        app.router.add_get("/api/state", self._state)
        app.router.add_get("/metrics", metrics_handler(self.metrics.registry, [self.metrics.collector]))
        app.router.add_static("/static/", STATIC_DIR, show_index=False)
        return app

    async def start(self) -> str:
        """Bind and serve; returns the page's URL (port 0 picks a free port). OSError if the address
        is in use."""
        from gleam_node.viewer.metrics import NodeMetrics

        self.metrics = NodeMetrics(self.runtime)
        self._runner, self.port = await start_app(self._app(), self.host, self.port, "viewer")
        self.runtime.map_listeners.append(self.on_map)
        self.runtime.map_listeners.append(self.metrics.on_map)
        log.info("viewer on %s (map stream %sws)", self.url, self.url.replace("http", "ws", 1))
        return self.url

    async def stop(self) -> None:
        for listener in (self.on_map, None if self.metrics is None else self.metrics.on_map):
            with contextlib.suppress(ValueError):
                self.runtime.map_listeners.remove(listener)
        if self._encoder is not None:
            self._encoder.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._encoder
        for client in list(self._clients):
            with contextlib.suppress(Exception):
                await client.ws.close(code=1001, message=b"node stopping")  # 1001 going away: the page reconnects
        if self._runner is not None:
            await self._runner.cleanup()
            self._runner = None

    # -------------------------------------------------------------------------------- the hook

    def on_map(self, record: Any) -> None:
        """Runtime listener (on the event loop): note the new map, never block."""
        t0 = time.perf_counter()
        try:
            self._on_map(record)
        finally:
            self.loop_ms_total += (time.perf_counter() - t0) * 1e3

    def _on_map(self, record: Any) -> None:
        if record.trigger == "own":
            if self._last_own_start_s is not None:
                self._last_interval_ms = (record.started_s - self._last_own_start_s) * 1e3
            self._last_own_start_s = record.started_s
        result = self.runtime.result
        if result is None:
            return
        self.maps_seen += 1
        self._pending = _Pending(result, record.map_time_s, self._key_stats(record))
        if self._clients:  # without clients a map is encoded only if /api/state asks for it
            self._start_encoder()

    def _start_encoder(self) -> None:
        if self._pending is not None and (self._encoder is None or self._encoder.done()):
            self._encoder = asyncio.get_running_loop().create_task(self._encode_loop(), name="gleam-viewer-encode")

    def _key_stats(self, record: Any) -> dict[str, Any]:
        rt = self.runtime
        cfg = rt.config
        sel = rt.selection
        link = rt.link
        peers: list[str] = []
        bytes_sent = bytes_received = 0
        if link is not None:
            peers = sorted(link.peers - {cfg.node_id})
            bytes_sent = int(link.stats.bytes_sent + link.stats.control_bytes_sent)
            bytes_received = int(link.stats.bytes_received)
        has = sel is not None and sel.directions.shape[0] > 0
        q = rt.quality or {}
        return {
            "node_id": cfg.node_id,
            "policy": rt.policy.name,
            "scene_time_s": record.scene_time_s,
            "trigger": record.trigger,
            # Synthetic cameras: the latest score against the truth (the page's error line), else None.
            "quality": {
                k: q.get(k)
                for k in (
                    "psnr_log_db",
                    "dominant_light_error_deg",
                    "sh9_irradiance_relative_error",
                    "sh9_band_power_max_error",
                    "bright_energy_share_ratio",
                )
            }
            if q
            else None,
            "stats": {
                "update": record.index,
                "wall_time_s": round(time.time(), 3),
                "update_interval_ms": None if self._last_interval_ms is None else round(self._last_interval_ms, 2),
                "update_interval_target_ms": rt.policy.update_interval_ms,
                "sampled": record.sampled,
                "sent": record.sent,
                "received_lists": record.received_lists,
                "samples_in_map": record.composed_samples,
                "nodes_in_map": [] if sel is None else sorted(set(sel.node_ids)),
                "newest_sample_age_ms": round(sel.newest_age_s * 1e3, 1) if has else None,
                "oldest_sample_age_ms": round(sel.oldest_age_s * 1e3, 1) if has else None,
                "peers": peers,
                "bytes_sent": bytes_sent,
                "bytes_received": bytes_received,
                "pose_ok": record.pose_ok,
                "times_ms": {k: round(v, 3) for k, v in record.times_ms.items() if math.isfinite(v)},
            },
        }

    async def _encode_loop(self) -> None:
        frame_name = self.runtime.config.output_frame
        while self._pending is not None:
            p, self._pending = self._pending, None
            t0 = time.perf_counter()
            try:
                frame, text = await asyncio.to_thread(self._encode, p, frame_name)
            except Exception:  # noqa: BLE001 - a bad map must not end the stream
                log.exception("viewer: encoding a map failed")
                continue
            self.encode_ms_total += (time.perf_counter() - t0) * 1e3
            self.maps_encoded += 1
            self._latest, self._latest_text = frame, text
            for client in self._clients:
                client.offer(text, frame.payload)

    def _encode(self, p: _Pending, frame_name: str) -> tuple[MapFrame, str]:
        self._sequence += 1
        frame = map_frame(
            p.result.faces,
            p.result.idw_mask,
            time_s=p.map_time_s,
            frame=frame_name,
            extra={"sequence": self._sequence, "sample_count": int(p.result.sample_count), **p.extra},
            clipped_mask=getattr(p.result, "clipped_mask", None),
        )
        return frame, json.dumps(frame.header, allow_nan=False, separators=(",", ":"))

    # ------------------------------------------------------------------------------- handlers

    async def _index(self, request: web.Request) -> web.StreamResponse:
        return web.FileResponse(STATIC_DIR / "index.html", headers={"Cache-Control": "no-cache"})

    def _hello(self) -> dict[str, Any]:
        rt = self.runtime
        return {
            "type": "hello",
            "version": PROTOCOL_VERSION,
            "node_id": rt.config.node_id,
            "policy": rt.policy.name,
            "update_interval_ms": rt.policy.update_interval_ms,
            "face_size": rt.policy.face_size,
            "frame": rt.config.output_frame,
            "started_unix_s": rt.stats()["started_unix_s"],
        }

    async def _ws(self, request: web.Request) -> web.StreamResponse:
        ws = web.WebSocketResponse(heartbeat=WS_HEARTBEAT_S, max_msg_size=64 * 1024)
        await ws.prepare(request)
        client = _Client(ws, self)
        await ws.send_str(json.dumps(self._hello()))
        if self._latest is not None:
            client.offer(self._latest_text, self._latest.payload)
        self._clients.add(client)
        self._start_encoder()  # a map that came while nobody watched
        sender = asyncio.get_running_loop().create_task(client.send_loop(), name="gleam-viewer-send")
        try:
            async for msg in ws:  # clients have nothing to say; read to see pings and the close
                if msg.type == WSMsgType.ERROR:
                    break
        finally:
            self._clients.discard(client)
            sender.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await sender
        return ws

    async def _state(self, request: web.Request) -> web.StreamResponse:
        self._start_encoder()
        if self._encoder is not None and not self._encoder.done():
            await asyncio.shield(self._encoder)
        doc = {
            "node_id": self.runtime.config.node_id,
            "map": None if self._latest is None else self._latest.header,
            "clients": len(self._clients),
            "maps_encoded": self.maps_encoded,
            "stats": self.runtime.stats(),
        }
        return web.json_response(doc, dumps=lambda o: json.dumps(o, default=str))


@contextlib.asynccontextmanager
async def serving(runtime: Any, host: str, port: int):
    """Serve runtime's viewer for the duration of the block (yields the ViewerServer)."""
    server = ViewerServer(runtime, host, port)
    await server.start()
    try:
        yield server
    finally:
        await server.stop()
