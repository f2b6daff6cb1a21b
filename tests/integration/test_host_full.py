"""A full host is a passing state: the node that is refused keeps trying (warning now and then) and
joins once a place frees, instead of exiting as for a wrong key. In-process host, real sockets."""

from __future__ import annotations

import asyncio
import logging
import time

from gleam_host.relay import RelayConfig
from gleam_node import transport
from gleam_node.transport import HostLink
from inproc_host import start_host  # tests/integration is on sys.path

TARGET = "rig-1"


async def _until(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out after {timeout_s} s waiting for {what}"
        await asyncio.sleep(0.01)


def test_a_node_refused_by_a_full_host_retries_and_joins_when_a_place_frees(tmp_path, caplog, monkeypatch):
    monkeypatch.setattr(transport, "_NO_WELCOME_WARN_S", 0.3)
    caplog.set_level(logging.WARNING, logger="gleam_node.transport")

    async def main():
        task, stop, endpoint = await start_host(tmp_path, relay=RelayConfig(max_nodes=1))
        kw = dict(
            endpoint=endpoint, target_id=TARGET, max_age_ms=1000, heartbeat_interval_ms=100, heartbeat_timeout_ms=400
        )
        a, b = HostLink(node_id="a", **kw), HostLink(node_id="b", **kw)
        run_a = asyncio.create_task(a.run())
        await _until(lambda: a.joined, 10.0, "a to join")
        run_b = asyncio.create_task(b.run())
        # Warned every 0.3 s: the third warning is past the patience an id in use gets (timeout +
        # 2 intervals = 0.6 s), and b is still trying.
        await _until(
            lambda: (
                sum("no welcome" in r.getMessage() and "is full" in r.getMessage() for r in caplog.records) >= 3
                or run_b.done()
            ),
            10.0,
            "b's periodic 'host is full' warnings",
        )
        assert not run_b.done() and not b.joined
        await a.close()
        await run_a
        await _until(lambda: b.joined or run_b.done(), 10.0, "b to join once a left")
        assert b.joined, run_b
        await b.close()
        await run_b
        stop.set()
        return await task

    stats = asyncio.run(main())
    assert stats["rejects"]["host_full"] >= 1
    assert stats["nodes"]["b"]["joins"] == 1
