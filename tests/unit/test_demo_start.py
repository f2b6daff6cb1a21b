"""A first run without the wait (issue 25): gleam-demo's nodes start on the numpy kernels and switch
to numba once the demo's one compile is done; the start-up wait depends on progress, not a clock."""

from __future__ import annotations

import threading
import time

import pytest

from gleam_demo import demo
from gleam_node.cli import _run_parser, build_config


def test_the_demos_nodes_start_on_numpy_and_wait_for_the_ready_file(tmp_path):
    config = demo.DemoConfig(out_dir=tmp_path, serve=False)
    argv = demo._node_argv("node-0", "synthetic:azimuth=0", tmp_path / "nodes" / "node-0", config, None)
    cfg = build_config(_run_parser().parse_args(argv[argv.index("run") + 1 :]))
    assert cfg.kernels == "numpy-first" and cfg.kernel_backend == "numpy"
    assert cfg.kernels_ready_file == demo.kernels_ready_file(tmp_path / "logs")
    cold = demo.DemoConfig(out_dir=tmp_path, serve=False, warm_kernels=False)
    argv = demo._node_argv("node-0", "synthetic:azimuth=0", tmp_path, cold, None)
    assert (
        "numpy-first" not in argv
        and build_config(_run_parser().parse_args(argv[argv.index("run") + 1 :])).kernel_backend == "numba"
    )


def test_the_start_up_wait_restarts_its_clock_on_progress():
    done_at = time.monotonic() + 0.6
    ticks = iter(range(10**6))
    # Progress every poll: a 0.2 s timeout does not end a 0.6 s wait.
    assert demo._wait_for(
        lambda: time.monotonic() > done_at,
        timeout_s=0.2,
        stop_event=threading.Event(),
        children=[],
        what="x",
        poll_s=0.01,
        progress=lambda: next(ticks),
    )
    # No progress: the same wait ends after its timeout, and says why.
    with pytest.raises(demo.DemoError, match="no progress"):
        demo._wait_for(
            lambda: False,
            timeout_s=0.2,
            stop_event=threading.Event(),
            children=[],
            what="x",
            poll_s=0.01,
            progress=lambda: 0,
        )


def test_a_numpy_first_node_switches_to_numba_once_the_ready_file_exists(tmp_path):
    from gleam_node.runtime import NodeRuntime

    ready = tmp_path / "kernels.ready"
    argv = ["--camera", "synthetic", "--kernels", "numpy-first", "--kernels-ready-file", str(ready)]
    rt = NodeRuntime(build_config(_run_parser().parse_args(argv)))
    rt._setup_blocking()
    try:
        assert rt.kernels == "numpy"
        assert not rt._numba_loaded.wait(0.3)  # waits for the file
        ready.write_text("compiled\n")
        assert rt._numba_loaded.wait(120.0)  # (loaded from the cache the test run has filled)
    finally:
        rt.request_stop("test")
        rt.feed.close()


def test_a_stopped_node_stops_waiting_for_the_ready_file(tmp_path):
    from gleam_node.runtime import NodeRuntime

    argv = ["--camera", "synthetic", "--kernels", "numpy-first", "--kernels-ready-file", str(tmp_path / "never")]
    rt = NodeRuntime(build_config(_run_parser().parse_args(argv)))
    rt._setup_blocking()
    loader = next(t for t in threading.enumerate() if t.name == "gleam-kernels")
    rt.request_stop("test")
    loader.join(2.0)
    rt.feed.close()
    assert not loader.is_alive() and not rt._numba_loaded.is_set()
