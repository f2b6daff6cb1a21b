"""gleam_node.worker: stage calls run in order on one thread, and a stop stops the waiting at once
while the call goes on (the events below stand in for a long call's start and end)."""

from __future__ import annotations

import asyncio
import threading

import pytest

from gleam_node.worker import StageWorker, Stopped, work_running


def test_calls_run_in_order_on_one_thread_and_results_and_errors_come_back():
    worker = StageWorker("test-stage")

    async def main():
        stop = asyncio.Event()
        names = [await worker.run(stop, lambda: threading.current_thread().name) for _ in range(3)]
        with pytest.raises(ZeroDivisionError):
            await worker.run(stop, lambda: 1 / 0)
        return names, await worker.submit(sum, [1, 2, 3])

    names, total = asyncio.run(main())
    worker.close()
    assert names == ["test-stage"] * 3 and total == 6


def test_a_stop_ends_the_wait_for_a_running_call_which_finishes_on_its_own():
    worker = StageWorker("test-stop")
    started, release, finished = threading.Event(), threading.Event(), threading.Event()

    def long_call():
        started.set()
        release.wait(10)
        finished.set()
        return "late"

    async def main():
        stop = asyncio.Event()
        call = asyncio.ensure_future(worker.run(stop, long_call))
        await asyncio.to_thread(started.wait, 10)
        stop.set()
        with pytest.raises(Stopped):
            await asyncio.wait_for(call, 2.0)
        return work_running()

    assert asyncio.run(main()) is True  # the program's main would not wait for it
    assert worker.abandoned == 1 and not finished.is_set()
    closed = threading.Event()
    worker.post(closed.set)  # runs after the abandoned call, on the same thread
    release.set()
    assert closed.wait(10) and finished.is_set()
    worker.close()
    assert not worker.busy
