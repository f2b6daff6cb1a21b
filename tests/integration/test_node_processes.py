"""Separate processes: gleam-host and four gleam-node processes (three sharing, one alone) on loopback.

Three synthetic cameras 120° apart share samples through the host at the thesis's 64 kB/s. Each
node's uplink (from its stats.json) stays within the cap, the host relays without dropping, and each
networked node's cubemap covers much more of the sphere than its own samples do — and than a
standalone node at the same viewpoint does.

Stated margin: one viewpoint of this rig (640x480, 0.3 m, coverage-4) covers about 0.29 of the
sphere within 5° of a sample; three viewpoints about 0.80. The test asks for at least +0.25.
"""

from __future__ import annotations

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import pytest

CAP_BYTES_PER_S = 64_000
COVERAGE_MARGIN = 0.25
COVERAGE_SHARED = 0.99
AZIMUTHS_DEG = (0, 120, 240)


def _camera(azimuth_deg: int) -> str:
    return f"synthetic:azimuth={azimuth_deg},elevation=30,distance_m=0.3,fps=0"


def _read_json(path: pathlib.Path):
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def _stop(proc: subprocess.Popen, timeout_s: float = 15.0, *, signal_it: bool = True) -> int:
    if signal_it and proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=5)
        raise


@pytest.fixture
def procs():
    started: list[subprocess.Popen] = []
    yield started
    for p in started:  # anything still running after a failure
        if p.poll() is None:
            p.kill()
            p.wait(timeout=5)
        for stream in (p.stdout, p.stderr):
            if stream is not None:
                stream.close()


def _spawn(argv: list[str], tmp_path: pathlib.Path, name: str, **kwargs) -> subprocess.Popen:
    """Start a process with stderr to ``name.err`` (the child keeps its copy; ours closes now)."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with (tmp_path / f"{name}.err").open("w") as err:
        return subprocess.Popen([sys.executable, *argv], stderr=err, env=env, **kwargs)


def test_host_and_three_nodes_share_within_the_cap(tmp_path, procs):
    ready = tmp_path / "host.ready"
    host = _spawn(
        [
            "-m",
            "gleam_host",
            "--bind",
            "tcp://127.0.0.1:*",
            "--ready-file",
            str(ready),
            "--downlink-bandwidth",
            "64kB/s",
            "--stats-interval-s",
            "0",
            "--log-level",
            "WARNING",
            "--stats-file",
            str(tmp_path / "host-stats.json"),
        ],
        tmp_path,
        "host",
        stdout=subprocess.DEVNULL,
    )
    procs.append(host)
    common = [
        "--bandwidth",
        "64kB/s",
        "--policy",
        "coverage-4",
        "--seconds",
        "40",
        "--stats-interval-s",
        "0.5",
        "--quality-interval-s",
        "1",
        "--write-interval-s",
        "10",
        "--log-level",
        "WARNING",
    ]
    nodes: dict[str, subprocess.Popen] = {}
    for az in AZIMUTHS_DEG:
        name = f"n{az}"
        nodes[name] = _spawn(
            [
                "-m",
                "gleam_node.cli",
                "run",
                "--camera",
                _camera(az),
                "--node-id",
                name,
                "--host-ready-file",
                str(ready),
                "--out",
                str(tmp_path / name),
                *common,
            ],
            tmp_path,
            name,
        )
        procs.append(nodes[name])
    alone = _spawn(
        [
            "-m",
            "gleam_node.cli",
            "--camera",
            _camera(0),
            "--node-id",
            "alone",
            "--out",
            str(tmp_path / "alone"),
            *common,
        ],
        tmp_path,
        "alone",
    )
    procs.append(alone)

    # Wait (polling the stats files with a deadline) until every sharing node has composed a map from
    # all three viewpoints, has been sending for 3 s, and its peers have closed its map's coverage.
    deadline = time.monotonic() + 60
    snapshot: dict[str, dict] = {}
    while True:
        for name in [*nodes, "alone"]:
            s = _read_json(tmp_path / name / "stats.json")
            if s is None or not s.get("quality"):
                continue
            if name == "alone":
                if s["frames_sampled"] >= 10:
                    snapshot[name] = s
            elif (
                len(s["cubemap"]["nodes"]) == 3
                and (s["link"].get("sending_s") or 0) >= 3.0
                and s["quality"]["coverage"] >= min(s["quality"]["coverage_own"] + COVERAGE_MARGIN, COVERAGE_SHARED)
            ):
                # (the first such map may still be filling in: wait for the coverage sharing
                # promises, with the deadline as the failure)
                snapshot[name] = s
        if len(snapshot) == 4:
            break
        for name, p in [*nodes.items(), ("alone", alone), ("host", host)]:
            assert p.poll() is None, (
                f"{name} exited early ({p.returncode}): " + ((tmp_path / f"{name}.err").read_text()[-2000:])
            )
        assert time.monotonic() < deadline, f"nodes never shared three viewpoints: {sorted(snapshot)}"
        time.sleep(0.2)

    everyone = [*nodes.items(), ("alone", alone)]
    for _, p in everyone:  # all at once, so no node outlives its peers for long
        p.send_signal(signal.SIGTERM)
    codes = {name: _stop(p, signal_it=False) for name, p in everyone}
    assert codes == {name: 0 for name in codes}, codes
    assert _stop(host) == 0
    host_stats = json.loads((tmp_path / "host-stats.json").read_text())

    alone_cov = snapshot["alone"]["quality"]["coverage"]
    for name in nodes:
        snap = snapshot[name]
        final = _read_json(tmp_path / name / "stats.json")
        assert final["running"] is False and final["stop_reason"] == "SIGTERM"
        link = final["link"]
        assert link["lists_sent"] >= 10 and link["lists_received"] >= 10
        # The uplink stays within the cap (with the 5 % tolerance of the issue), the downlink too.
        assert 0 < link["uplink_bytes_per_s"] <= 1.05 * CAP_BYTES_PER_S, link
        assert link["bytes_received"] / final["elapsed_s"] <= 1.05 * CAP_BYTES_PER_S, link
        assert link["transport"]["dropped_for_bandwidth"] == 0, link
        # The host selects (--forward select, its default): the node sends the policy's whole lists
        # at its own uplink (no room kept for the fan-out) and the host fills each downlink within
        # the cap (asserted above) with what that node lacks.
        sched = snap["scheduler"]
        assert sched["limited_by"] == "policy" and sched["samples_per_list"] == 800, sched
        assert sched["list_bytes"] / 0.2 <= 0.9 * CAP_BYTES_PER_S
        q = snap["quality"]
        # A node's own map uses its whole frame (~96 % of the sphere); peers close the cone behind
        # its ball, so the shared map gains up to the margin and nearly covers the sphere.
        assert q["coverage"] >= min(q["coverage_own"] + COVERAGE_MARGIN, COVERAGE_SHARED), (name, q)
        assert q["coverage"] >= min(alone_cov + COVERAGE_MARGIN, COVERAGE_SHARED), (name, q, alone_cov)
        assert host_stats["nodes"][name]["dropped_lists_for_node"] == 0, host_stats["nodes"][name]
    # The standalone node at azimuth 0 covers what n0's own samples cover in its shared map.
    assert abs(alone_cov - snapshot["n0"]["quality"]["coverage_own"]) < 0.05
    assert snapshot["alone"]["link"] == {"connected": False}
