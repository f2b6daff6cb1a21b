"""`gleam-demo` as a user runs it: a separate process that starts a host and nodes, then reports."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from gleam_node.mapping.cubemap import FACE_FILE_NAMES

ROOT = Path(__file__).resolve().parents[2]
NODE_FILES = (
    "cubemap.npz",
    "stats.json",
    "cross.png",
    "equirect.hdr",
    "sh9.json",
    "light.json",
    *(f"{name}.png" for name in FACE_FILE_NAMES),
)


def demo_argv(*args: str) -> list[str]:
    """The installed console script when there is one (what the README runs), else the same entry point."""
    # The script installed beside this interpreter, not whichever `gleam-demo` is first on PATH.
    script = Path(sys.executable).parent / "gleam-demo"
    if script.is_file():
        return [str(script), *args]
    return [sys.executable, "-c", "import sys; from gleam_demo.demo import main; sys.exit(main(sys.argv[1:]))", *args]


def start_demo(tmp_path: Path, *args: str) -> subprocess.Popen:
    log = open(tmp_path / "demo.log", "wb")
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    try:
        return subprocess.Popen(demo_argv(*args), stdout=log, stderr=subprocess.STDOUT, cwd=tmp_path, env=env)
    finally:
        log.close()


def finish(proc: subprocess.Popen, tmp_path: Path, timeout_s: float) -> tuple[int, str]:
    try:
        code = proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=10)
        raise AssertionError(
            f"gleam-demo did not finish within {timeout_s} s:\n" + (tmp_path / "demo.log").read_text()
        ) from None
    return code, (tmp_path / "demo.log").read_text(errors="replace")


def pid_gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


@pytest.mark.timeout(240)  # a cold numba cache on a slow machine adds a minute of start-up
def test_demo_runs_three_nodes_and_shows_collaboration_beats_a_lone_node(tmp_path):
    out = tmp_path / "results"
    proc = start_demo(tmp_path, "--nodes", "3", "--seconds", "10", "--out", str(out))
    code, log = finish(proc, tmp_path, timeout_s=220)
    assert code == 0, log

    report = json.loads((out / "report.json").read_text())
    for name in ("node-0", "node-1", "node-2"):
        for file in NODE_FILES:
            assert (out / "nodes" / name / file).is_file(), f"missing {name}/{file}"
    for file in NODE_FILES:
        assert (out / "single" / file).is_file(), f"missing single/{file}"
    with np.load(out / "ground_truth.npz") as data:
        assert data["faces"].shape[0] == 6 and np.isfinite(data["faces"]).all()

    assert sorted(report["nodes"]) == ["node-0", "node-1", "node-2"]
    single = report["single"]
    assert single["exit_code"] == 0 and report["host"]["exit_code"] == 0
    for name, entry in report["nodes"].items():
        assert entry["exit_code"] == 0 and not entry["killed"], (name, entry)
        for key in ("coverage", "psnr_linear_db", "dominant_light_error_deg", "sh9_error"):
            assert entry[key] is not None, (name, key)
        for module in ("sampling", "composition"):
            assert entry["module_times_ms"][module]["n"] > 0, (name, module)
        assert entry["peers_seen"] == sorted({"node-0", "node-1", "node-2"} - {name}), (name, entry)
        # During the run every map held every node's samples (the final map, written while the
        # peers shut down too, may have aged a peer out that stopped first).
        assert entry["map_nodes_seen"] == ["node-0", "node-1", "node-2"], (name, entry)
        assert name in entry["map_nodes"], (name, entry)
        assert entry["samples"]["received"] > 0, name
    assert single["coverage"] is not None and single["peers"] is None
    for name, entry in [*report["nodes"].items(), ("single", single)]:
        # The default 8-bit cameras bracket automatically; the scores are the issue-22 ones.
        assert entry["bracket_frames"] >= 1 and entry["bracket_range_stops"] is not None, name
        assert entry["quality"]["sh9_band_power_errors"]["P1/P0"] and entry["bright_share_ratio"] > 0, name
        assert entry["clipped_texels"] is not None, name
    # The point of gleam: peers' samples cover what one viewpoint cannot see.
    summary = report["summary"]
    assert summary["mean_coverage_collaborating"] > single["coverage"] + 0.02, summary
    assert max(e["coverage"] for e in report["nodes"].values()) > single["coverage"], summary

    image = cv2.imread(str(out / "comparison.png"))
    assert image is not None
    # Five rows (truth, single, three nodes) of at least 100 px each.
    assert image.shape[0] > 5 * 100 and image.shape[1] > 800
    assert "coverage" in log  # the final summary line (and the status table) went to stdout
    # Issue 26: the logs were empty (the console's WARNING went to the children): INFO in the files.
    for name in ("host", "node-0", "single"):
        text = (out / "logs" / f"{name}.log").read_text()
        assert " INFO gleam_" in text, (name, text[-2000:])
    assert " INFO " not in log  # the console stays quiet


@pytest.mark.timeout(240)
def test_ctrl_c_mid_run_stops_every_child_and_still_reports(tmp_path):
    out = tmp_path / "results"
    proc = start_demo(tmp_path, "--nodes", "2", "--seconds", "120", "--out", str(out), "--quiet")
    deadline = time.monotonic() + 120
    stats = [
        out / "nodes" / "node-0" / "stats.json",
        out / "nodes" / "node-1" / "stats.json",
        out / "single" / "stats.json",
    ]
    while not all(p.is_file() for p in stats):
        assert proc.poll() is None, (tmp_path / "demo.log").read_text()
        assert time.monotonic() < deadline, "nodes never came up"
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    code, log = finish(proc, tmp_path, timeout_s=60)
    assert code == 0, log
    report = json.loads((out / "report.json").read_text())
    assert report["config"]["run_time_s"] < 60  # stopped early, not by the clock
    pids = [report["host"]["pid"], report["single"]["pid"], *(e["pid"] for e in report["nodes"].values())]
    assert len(pids) == 4 and all(isinstance(p, int) for p in pids)
    assert all(pid_gone(p) for p in pids), "a child of gleam-demo outlived it"
    assert all(e["exit_code"] == 0 for e in report["nodes"].values()) and report["host"]["exit_code"] == 0
    assert (out / "comparison.png").is_file()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--nodes", "0"), "--nodes"),
        (("--policy", "fastest"), "unknown policy"),
        (("--bandwidth", "lots"), "--bandwidth"),
        (("--bandwidth", "64"), "has no unit"),  # issue 26: it meant 64 B/s
        (("--bandwidth", "-5kB/s"), "is negative"),  # was argparse's "expected one argument"
        (("--bandwidth", "1e30kB/s"), "largest rate"),  # was refused by the host after every process started
        (("--environment", "no/such/file.hdr"), "no such file"),
        (("--seconds", "-1"), "--seconds"),
    ],
)
def test_bad_options_fail_fast_with_one_line(tmp_path, args, message):
    done = subprocess.run(
        demo_argv(*args, "--out", str(tmp_path / "r")), capture_output=True, text=True, timeout=60, cwd=tmp_path
    )
    assert done.returncode == 2, done
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], done.stderr
    assert not (tmp_path / "r").exists()  # nothing started, nothing written


@pytest.mark.realdata
@pytest.mark.timeout(300)
def test_default_cameras_keep_the_sun(shared_data, tmp_path):
    """Issue 22's bar, as a user runs it: ``gleam-demo --environment royal_esplanade_1k.hdr`` (the
    shared HDRI with a sun) with the default 8-bit cameras: every node and the lone one within 15 %
    in SH9 band powers, 25 % in the bright-2 % share and 2 degrees in the main light (the fixed
    bracket of before: 50-70 % off in band powers). And one such camera alone on a physically sized
    sun (0.5 degrees, half of the energy, max ~1e5) added to another HDRI."""
    import math

    from gleam_node.mapping.envmaps import read_image_rgb
    from gleam_node.synthetic.sun import add_sun

    out = tmp_path / "results"
    proc = start_demo(
        tmp_path,
        "--nodes",
        "2",
        "--seconds",
        "8",
        "--no-serve",
        "--environment",
        str(shared_data / "equirect" / "royal_esplanade_1k.hdr"),
        "--out",
        str(out),
    )
    code, log = finish(proc, tmp_path, timeout_s=220)
    assert code == 0, log
    report = json.loads((out / "report.json").read_text())
    entries = [*report["nodes"].items(), ("single", report["single"])]
    sky = read_image_rgb(shared_data / "equirect" / "venice_sunset_1k.hdr")
    el, az = math.radians(40.0), math.radians(30.0)
    image, _ = add_sun(sky, np.array([math.cos(el) * math.cos(az), math.sin(el), math.cos(el) * math.sin(az)]))
    hdri = tmp_path / "sun.hdr"
    assert cv2.imwrite(str(hdri), image[:, :, ::-1])
    node = subprocess.run(
        [
            sys.executable,
            "-m",
            "gleam_node.cli",
            "run",
            "--camera",
            f"synthetic:ldr=1,env={hdri}",
            "--bracket",
            "auto",
            "--exposure",
            "0.03125",
            "--seconds",
            "6",
            "--out",
            str(tmp_path / "sun"),
            "--log-level",
            "WARNING",
        ],
        cwd=ROOT,
        timeout=120,
        capture_output=True,
        text=True,
    )
    assert node.returncode == 0, node.stderr
    stats = json.loads((tmp_path / "sun" / "stats.json").read_text())
    q = stats["quality"]
    entries.append(
        (
            "0.5-degree sun, alone",
            {
                "sh9_band_power_max_error": q["sh9_band_power_max_error"],
                "bright_share_ratio": q["bright_energy_share_ratio"],
                "dominant_light_error_deg": q["dominant_light_error_deg"],
                "bracket_frames": stats["camera_feed"]["exposure"]["bracket"],
                "bracket_range_stops": stats["camera_feed"]["exposure"]["bracket_range_stops"],
                "quality": q,
            },
        )
    )
    for name, e in entries:
        assert e["sh9_band_power_max_error"] <= 0.15, (name, e["quality"])
        assert abs(e["bright_share_ratio"] - 1.0) <= 0.25, (name, e["quality"])
        assert e["dominant_light_error_deg"] <= 2.0, (name, e["quality"])
        assert e["bracket_frames"] >= 3 and e["bracket_range_stops"] >= 8, (name, e["bracket_range_stops"])
