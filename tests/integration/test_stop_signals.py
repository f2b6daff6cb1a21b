"""SIGINT and SIGTERM stop a real `gleam-node run` within 2 s even while a worker thread is inside a
long CPU-bound call, with its outputs complete or absent (issue 26: a run whose feed kept reopening
its source, or a long `--ball auto` search, ignored both signals).

The long call is a genuine one: the first numba compile of the node's kernels into an empty
NUMBA_CACHE_DIR (seconds of CPU), during which the node is told to stop.
"""

from __future__ import annotations

import json
import os
import pathlib
import queue
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]


def _lines(stream, out: queue.Queue) -> None:
    for line in stream:
        out.put(line)
    out.put(None)


@pytest.mark.parametrize(("sig", "once", "expect_rc"), [(signal.SIGINT, False, 0), (signal.SIGTERM, True, 1)])
def test_a_signal_stops_the_node_within_2_s_while_a_kernel_compiles(tmp_path, sig, once, expect_rc):
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(ROOT), NUMBA_CACHE_DIR=str(tmp_path / "cold-cache"), PYTHONUNBUFFERED="1")
    argv = [
        sys.executable,
        "-m",
        "gleam_node.cli",
        "run",
        "--camera",
        "synthetic:fps=0",
        "--kernels",
        "numba",
        "--out",
        str(out),
        "--log-level",
        "DEBUG",
        *(["--once"] if once else ["--seconds", "120"]),
    ]
    proc = subprocess.Popen(argv, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=env, cwd=tmp_path)
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=_lines, args=(proc.stderr, lines), daemon=True).start()
    seen: list[str] = []
    try:
        deadline = time.monotonic() + 60
        while not any("loading the numba kernels" in line for line in seen):  # the compile starts next
            line = lines.get(timeout=max(0.1, deadline - time.monotonic()))
            assert line is not None, "".join(seen)
            seen.append(line)
        t0 = time.monotonic()
        proc.send_signal(sig)
        rc = proc.wait(timeout=30)
        stop_s = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    while (line := lines.get(timeout=10)) is not None:
        seen.append(line)
    proc.stderr.close()
    log = "".join(seen)
    assert rc == expect_rc, log
    assert stop_s < 2.0, f"stopped {stop_s:.2f} s after {signal.Signals(sig).name}\n{log}"
    stats = json.loads((out / "stats.json").read_text())  # complete: written atomically at the stop
    assert stats["updates"] == 0 and stats["running"] is False, stats  # stopped inside the set-up's compile
    assert not (out / "cubemap.npz").exists()  # no map was made: absent, not half-written
    assert not [p.name for p in out.iterdir() if p.name != "stats.json"], list(out.iterdir())
    if once:
        assert log.strip().splitlines()[-1] == (
            f"gleam-node: stopped ({signal.Signals(sig).name}) before the one shot's map was made; nothing written"
        ), log


def test_a_signal_after_maps_were_written_leaves_every_output_whole(tmp_path):
    """The final outputs of a stopped live run are complete files (npz, JSON, PNG), and no temporary
    file of an atomic write is left behind."""
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "gleam_node.cli",
            "run",
            "--camera",
            "synthetic:fps=0",
            "--seconds",
            "120",
            "--out",
            str(out),
            "--log-level",
            "WARNING",
        ],
        stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        text=True,
        env=env,
        cwd=tmp_path,
    )
    try:
        deadline = time.monotonic() + 60
        while not (out / "cubemap.npz").exists():
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read() if proc.poll() else "no map"
            time.sleep(0.05)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=30)
        stop_s = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    err = proc.stderr.read()
    proc.stderr.close()
    assert rc == 0 and stop_s < 2.0, (stop_s, err)
    with np.load(out / "cubemap.npz") as data:
        assert data["faces"].shape[0] == 6 and json.loads(str(data["metadata"]))["sample_count"] > 0
    for name in ("stats.json", "sh9.json", "light.json"):
        json.loads((out / name).read_text())
    import cv2

    assert cv2.imread(str(out / "cross.png")) is not None
    assert not [p.name for p in out.iterdir() if ".tmp" in p.name or p.name.startswith(".")], list(out.iterdir())
