"""An in-process gleam-host for in-process node tests (imported like relay_peer: this folder is on sys.path)."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

from gleam_host.server import HostConfig, serve


async def start_host(tmp_path: Path, **config):
    """A gleam-host on a free loopback port in this event loop: (task, stop event, endpoint)."""
    stop = asyncio.Event()
    ready = tmp_path / "host-ready"
    task = asyncio.create_task(
        serve(
            HostConfig(bind="tcp://127.0.0.1:*", ready_file=ready, stats_interval_s=0, **config), shutdown_trigger=stop
        )
    )
    deadline = time.monotonic() + 10
    while not ready.exists():
        assert time.monotonic() < deadline, "host never became ready"
        assert not task.done(), task
        await asyncio.sleep(0.02)
    return task, stop, ready.read_text().strip()
