"""What a new user tries first, through the real NodeRuntime: a glob of photos that wraps, a mesh
target on the synthetic camera, and a run whose camera never sees its target."""

from __future__ import annotations

import asyncio
import json
import logging
import pathlib

import cv2
import pytest

from gleam_node.config import NodeConfig
from gleam_node.mapping import compose
from gleam_node.policy import Policy
from gleam_node.runtime import NodeRuntime, UpdateRecord
from gleam_node.synthetic import SyntheticCamera, SyntheticConfig

EXAMPLES = pathlib.Path(__file__).resolve().parents[2] / "gleam_node" / "examples"
POLICY = Policy("sources-test", "coverage", 400, 1, 500, 100, 16, 1)


@pytest.fixture(scope="module", autouse=True)
def _warm_kernels():
    compose.warm_up()


def _run(cfg: NodeConfig, *, timeout_s: float = 30.0) -> tuple[int, list[UpdateRecord], NodeRuntime]:
    records: list[UpdateRecord] = []
    runtime = NodeRuntime(cfg, on_update=records.append)

    async def main():
        return await asyncio.wait_for(runtime.run(), timeout_s)

    return asyncio.run(main()), records, runtime


def test_a_glob_of_photos_wraps_without_pausing_or_warning(tmp_path, caplog):
    cam = SyntheticCamera(SyntheticConfig(ldr=True, azimuth_deg=20, fps=0))
    for k in range(4):
        rgb = (cam.frame_at(0.1 * k).image ** (1 / 2.2) * 255).clip(0, 255).astype("uint8")  # an 8-bit photo
        cv2.imwrite(str(tmp_path / f"shot-{k}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    cfg = NodeConfig(
        camera=str(tmp_path / "shot-*.png"),
        node_id="photos",
        policy=POLICY,
        frames=11,
        target_path=EXAMPLES / "target-chrome-ball.toml",
        fov_deg=60.0,
        quality=False,
        out_dir=tmp_path / "out",
    )
    with caplog.at_level(logging.INFO):
        code, records, runtime = _run(cfg)
    assert code == 0
    # Every update sampled a frame: no slot idled at the wraps (4 photos, 11 frames = 2 wraps).
    assert [r.sampled > 0 for r in records] == [True] * 11
    feed = json.loads((tmp_path / "out" / "stats.json").read_text())["camera_feed"]
    assert feed["wraps"] == 2 and feed["errors"] == 0
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING], caplog.text


def test_synthetic_camera_renders_a_mesh_target_it_is_given(tmp_path):
    """`--camera synthetic --target target-figurine.toml`: the scene draws the figurine and its marker
    (DICT_4X4_50 id 1, not the built-in ball's id 0), so the node samples it."""
    cfg = NodeConfig(
        camera="synthetic:fps=0,width=640,height=480",
        node_id="figurine",
        policy=POLICY,
        frames=3,
        target_path=EXAMPLES / "target-figurine.toml",
        out_dir=tmp_path,
        quality=True,
    )
    code, records, runtime = _run(cfg)
    assert code == 0
    assert runtime.target.target_id == "figurine" and runtime.scene.mesh_object is not None
    assert all(r.sampled >= 300 for r in records)
    stats = json.loads((tmp_path / "stats.json").read_text())
    assert stats["frames_sampled"] == 3 and not stats["pose_failures"]


def test_a_run_that_samples_nothing_warns(tmp_path, caplog):
    """The built-in ball scene (marker id 0) with the figurine's target (marker id 1): no pose ever."""
    cfg = NodeConfig(
        camera="synthetic:fps=0",
        node_id="blind",
        policy=POLICY,
        seconds=1.0,
        quality=False,
        target_path=EXAMPLES / "target-figurine.toml",
        no_samples_warn_s=0.3,
    )
    opener_cfg = SyntheticConfig(fps=0)
    runtime = NodeRuntime(cfg, camera_opener=lambda: SyntheticCamera(opener_cfg))
    with caplog.at_level(logging.WARNING):
        assert asyncio.run(asyncio.wait_for(runtime.run(), 30.0)) == 0
    texts = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    dry = [t for t in texts if t.startswith("no samples for")]
    assert len(dry) == 1, texts  # once per dry spell, not every update
    assert "no_marker" in dry[0] and "DICT_4X4_50 id 1" in dry[0] and "'figurine'" in dry[0]
    assert any(t.startswith("this run sampled no frames") for t in texts)


# Issue 26: every way a finite source can end or fail ends the run (one line, an exit code), and a
# one-shot does not log like a live node.


def _photos(folder: pathlib.Path, n: int, *, corrupt: bool = False) -> str:
    cam = SyntheticCamera(SyntheticConfig(ldr=True, fps=0, width=160, height=120))
    for k in range(n):
        path = folder / f"shot-{k}.png"
        if corrupt:
            path.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 64)  # a PNG signature, then nothing decodable
        else:
            rgb = (cam.frame_at(0.1 * k).image ** (1 / 2.2) * 255).clip(0, 255).astype("uint8")
            cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))  # no EXIF: exposure unknown
    return str(folder / "shot-*.png")


@pytest.mark.parametrize("case", ["undecodable", "bracket_without_exposures"])
def test_a_finite_source_that_can_never_give_a_frame_ends_the_run(tmp_path, case):
    """Before: the feed reopened the source for ever (SIGKILL only); now a whole pass without a frame
    ends the run with exit 2 and a line naming the camera and the last error."""
    camera = _photos(tmp_path, 3, corrupt=case == "undecodable")
    cfg = NodeConfig(
        camera=camera,
        node_id="ends",
        policy=POLICY,
        seconds=60.0,
        quality=False,
        fov_deg=60.0,
        target_path=EXAMPLES / "target-chrome-ball.toml",
        out_dir=tmp_path / "out",
        bracket=3 if case == "bracket_without_exposures" else 1,
    )
    code, records, runtime = _run(cfg, timeout_s=20.0)
    failure = runtime.stats()["failure"]
    assert code == 2 and not any(r.sampled for r in records)
    assert failure.startswith(f"camera {camera}: a whole pass through it gave no frame: "), failure
    assert ("cannot decode" in failure) if case == "undecodable" else ("exposure" in failure), failure
    assert json.loads((tmp_path / "out" / "stats.json").read_text())["failure"] == failure


def test_a_source_whose_files_vanish_ends_the_run_instead_of_retrying(tmp_path):
    camera = _photos(tmp_path, 2)
    cfg = NodeConfig(
        camera=camera,
        node_id="vanish",
        policy=POLICY,
        seconds=60.0,
        quality=False,
        fov_deg=60.0,
        target_path=EXAMPLES / "target-chrome-ball.toml",
    )
    runtime = NodeRuntime(cfg, on_update=lambda r: r.index == 1 and [p.unlink() for p in tmp_path.glob("shot-*")])
    code = asyncio.run(asyncio.wait_for(runtime.run(), 20.0))
    assert code == 1 and "cannot start it again at its end" in runtime.stats()["failure"]


def test_a_one_shot_logs_what_it_made_not_rates_or_dry_spells(tmp_path, caplog):
    """A --once run logged "0.0 upd/s" and, when its one frame took longer than the dry-spell
    warning, "no samples for 42 s ... in the camera's view?"."""
    cfg = NodeConfig(
        camera="synthetic:fps=0,width=320,height=240",
        node_id="shot",
        policy=POLICY,
        once=True,
        out_dir=tmp_path,
        no_samples_warn_s=1e-3,
        quality=False,
    )
    with caplog.at_level(logging.INFO):
        code, records, runtime = _run(cfg)
    texts = [r.getMessage() for r in caplog.records if r.name == "gleam_node.runtime" or r.levelno >= logging.WARNING]
    assert code == 0 and records[0].sampled > 0
    assert not [t for t in texts if "upd/s" in t or "no samples for" in t or "every 100 ms" in t], texts
    assert [t for t in texts if t.startswith("node shot: one shot: ") and f"written to {tmp_path}" in t], texts


def test_a_synthetic_bracket_is_around_the_cameras_own_exposure(tmp_path):
    """Issue 26: by hand, `--camera synthetic:ldr=1,exposure=E --bracket 3 --bracket-stops 4`
    bracketed around exposure 1, not E (the sun clipped in every shot: 42 % SH9 error)."""
    cfg = NodeConfig(
        camera="synthetic:fps=0,ldr=1,exposure=0.03125,width=320,height=240",
        node_id="b",
        policy=POLICY,
        frames=2,
        bracket=3,
        bracket_stops=4.0,
        quality=False,
        out_dir=tmp_path,
    )
    code, records, runtime = _run(cfg)
    exposure = json.loads((tmp_path / "stats.json").read_text())["camera_feed"]["exposure"]
    assert code == 0 and exposure["brackets_merged"] >= 2
    assert exposure["min"] == pytest.approx(0.03125 / 16) and exposure["max"] == pytest.approx(0.03125 * 16)
