"""The node's threads for blocking work, and awaiting them without being held by them.

A node's update runs its blocking stages one after another — set-up (target, camera, kernels),
capture, pose and sampling, composition — so they share one ``StageWorker`` thread; the outputs,
quality and stats.json that a background task writes meanwhile share another.

- One thread each, not the event loop's default pool: glibc gives every thread that allocates its
  own malloc arena, and a pool's threads take turns, so each arena came to hold a whole update's
  frame-sized temporaries (a 1080p synthetic node: 490 MB RSS with the pool, 320 MB with one thread).
- ``await worker.run(stop, fn, *args)`` returns fn's result, or raises ``Stopped`` as soon as the
  ``stop`` event is set, while fn still runs: a CPU-bound call (a ``--ball auto`` search of a large
  photo, a first numba compile, a camera that takes long to open) cannot hold a SIGINT or SIGTERM.
  Python cannot interrupt a thread, so the call is left to finish by itself on its daemon thread;
  ``work_running()`` tells the program's ``main`` that one is still running, and it then exits
  without waiting for it (gleam_node.cli). Such calls only compute. Files are written through
  ``submit`` and awaited to the end (each atomically), so a stop leaves them complete or absent.
"""

from __future__ import annotations

import asyncio
import logging
import queue
import threading
import weakref
from collections.abc import Callable
from typing import Any

log = logging.getLogger(__name__)

_WORKERS: weakref.WeakSet[StageWorker] = weakref.WeakSet()


class Stopped(Exception):
    """The run was asked to stop while a stage call was still running (it goes on in its thread)."""


def work_running() -> bool:
    """True while some StageWorker's thread is inside a call (one that a stop left running)."""
    return any(w.busy for w in list(_WORKERS))


def _settle(future: asyncio.Future, ok: bool, value: Any) -> None:
    if future.cancelled():
        return
    if ok:
        future.set_result(value)
    else:
        future.set_exception(value)


class StageWorker:
    """One daemon thread that runs submitted calls in order (see the module docstring)."""

    def __init__(self, name: str = "gleam-stage") -> None:
        self.name = name
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self.busy = False
        self.abandoned = 0  # calls a stop stopped waiting for
        _WORKERS.add(self)

    def submit(self, fn: Callable[..., Any], *args: Any) -> asyncio.Future:
        """Queue ``fn(*args)``; a future of the running loop that gets its result or exception."""
        loop = asyncio.get_running_loop()
        future = loop.create_future()
        with self._lock:
            if self._thread is None:
                self._thread = threading.Thread(target=self._serve, name=self.name, daemon=True)
                self._thread.start()
        self._jobs.put((fn, args, future, loop))
        return future

    def post(self, fn: Callable[..., Any], *args: Any) -> None:
        """Queue ``fn(*args)`` without waiting for it (e.g. closing the camera after a stopped read)."""
        with self._lock:
            if self._thread is None:
                fn(*args)
                return
        self._jobs.put((fn, args, None, None))

    async def run(self, stop: asyncio.Event, fn: Callable[..., Any], *args: Any) -> Any:
        """``fn(*args)`` on the thread; Stopped if ``stop`` is set before it returns."""
        future = self.submit(fn, *args)
        stop_wait = asyncio.ensure_future(stop.wait())
        try:
            await asyncio.wait({future, stop_wait}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            stop_wait.cancel()
        if future.done():
            return future.result()
        self.abandoned += 1
        # Whatever it returns or raises later is of no use; keep asyncio from reporting it.
        future.add_done_callback(lambda f: f.cancelled() or f.exception())
        raise Stopped(getattr(fn, "__name__", "a stage call"))

    def close(self) -> None:
        """Let the thread end after the calls queued so far (it never blocks the caller)."""
        self._jobs.put(None)

    def _serve(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            fn, args, future, loop = job
            self.busy = True
            try:
                value, ok = fn(*args), True
            except BaseException as exc:  # noqa: BLE001 - handed to the awaiting coroutine
                value, ok = exc, False
            finally:
                self.busy = False
            if future is None:
                if not ok:
                    log.debug("%s: %s failed after the run stopped: %s", self.name, getattr(fn, "__name__", fn), value)
                continue
            try:
                loop.call_soon_threadsafe(_settle, future, ok, value)
            except RuntimeError:  # the loop is closed: the run ended without this result
                pass
