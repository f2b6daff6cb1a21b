"""`gleam-node run --once` on a sphere photo through the real command line: the default kernels
(numpy for a one-shot) never import numba, zmq or Pillow, and give the map `--kernels numba` gives."""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from gleam_node.synthetic import SyntheticCamera, SyntheticConfig
from static_shot import write_static_shot  # tests/integration is on sys.path

ROOT = pathlib.Path(__file__).resolve().parents[2]
HEAVY = ("numba", "llvmlite", "zmq", "PIL", "scipy", "trimesh")
# Runs the CLI as `python -m gleam_node.cli` does and writes, at interpreter exit, which of HEAVY
# were ever imported (sys.modules keeps every module imported).
_PROBE = (
    "import atexit, json, runpy, sys\n"
    "out, sys.argv = sys.argv[1], ['gleam-node'] + sys.argv[2:]\n"
    f"atexit.register(lambda: open(out, 'w').write(json.dumps([m for m in {HEAVY!r} if m in sys.modules])))\n"
    "runpy.run_module('gleam_node.cli', run_name='__main__')\n"
)


@pytest.fixture(scope="module")
def shot(tmp_path_factory):
    """An HDR photo (.hdr, 320x240) of the synthetic scene's chrome ball and its static-pose target."""
    folder = tmp_path_factory.mktemp("once-kernels")
    cam = SyntheticCamera(SyntheticConfig(azimuth_deg=30, elevation_deg=35, ldr=False, fps=0, width=320, height=240))
    image, target, _ = write_static_shot(folder, cam, target_id="ball")
    return {"image": image, "target": target, "fov_deg": cam.config.fov_deg}


def _once(shot, out: pathlib.Path, *flags: str) -> list[str]:
    """Run the one-shot; returns the HEAVY modules the process imported."""
    loaded = out.parent / f"{out.name}-modules.json"
    cmd = [
        sys.executable,
        "-c",
        _PROBE,
        str(loaded),
        "run",
        "--camera",
        str(shot["image"]),
        "--target",
        str(shot["target"]),
        "--fov-deg",
        str(shot["fov_deg"]),
        "--policy",
        "resolution-2",
        "--once",
        "--out",
        str(out),
        "--log-level",
        "WARNING",
        "--no-quality",
        *flags,
    ]
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env, cwd=out.parent)
    assert proc.returncode == 0, proc.stderr
    return json.loads(loaded.read_text())


def test_default_once_imports_no_numba_and_matches_the_numba_kernels(shot, tmp_path):
    default, numba = tmp_path / "default", tmp_path / "numba"
    assert _once(shot, default) == []  # no numba/llvmlite, no zmq without a host, no Pillow for an .hdr
    assert "numba" in _once(shot, numba, "--kernels", "numba")  # (the probe does see an import)
    a, b = np.load(default / "cubemap.npz"), np.load(numba / "cubemap.npz")
    assert a["faces"].shape == b["faces"].shape and np.array_equal(a["idw_mask"], b["idw_mask"])
    np.testing.assert_allclose(a["faces"], b["faces"], rtol=1e-4, atol=1e-6)
    sa = json.loads((default / "stats.json").read_text())
    sb = json.loads((numba / "stats.json").read_text())
    assert sa["cubemap"]["sample_count"] == sb["cubemap"]["sample_count"] > 1000
