"""Nodes on a photo of a mirror ball reflecting a real probe (St Peter's), default policy: one
frame's own map is faithful, and a node that sees no object gets most of its peer's view."""

from __future__ import annotations

import asyncio
import json
import math
import pathlib
import time

import cv2
import numpy as np

from gleam_node import cli
from gleam_node.capture.frame import CameraSource, Frame
from gleam_node.config import NodeConfig
from gleam_node.mapping import envmaps
from gleam_node.policy import get_policy
from gleam_node.runtime import NodeRuntime, UpdateRecord
from inproc_host import start_host  # tests/integration is on sys.path
from gleam_node.outputs import metrics
from gleam_node.photo.mirror_ball import log_luminance_correlation, render_mirror_ball


def test_once_on_a_mirror_ball_photo_of_a_real_probe_gives_a_faithful_map(shared_data, tmp_path, capsys):
    env = envmaps.load_environment(shared_data / "probes" / "stpeters_cross.hdr")
    shot = render_mirror_ball(env)  # 1024 x 1024 pinhole, ball radius 175 px
    image = tmp_path / "ball.hdr"
    assert cv2.imwrite(str(image), np.ascontiguousarray(shot.frame.image[..., ::-1]))  # RGB -> BGR
    rvec, tvec = shot.pose.rvec, shot.pose.tvec
    target = tmp_path / "rig.toml"
    target.write_text(
        'target_id = "probe-rig"\nreflectance = [0.9, 0.9, 0.9]\n'
        f"[static_pose]\nrvec = {list(map(float, rvec))}\ntvec = {list(map(float, tvec))}\n"
        '[object]\ntype = "sphere"\nradius_m = 0.05\ncentre_m = [0.0, 0.0, 0.0]\n'
    )
    fx = float(shot.intrinsics.camera_matrix[0, 0])
    fov = math.degrees(2 * math.atan(shot.intrinsics.width / (2 * fx)))
    out = tmp_path / "out"
    code = cli.main(
        [
            "--camera",
            str(image),
            "--target",
            str(target),
            "--fov-deg",
            repr(fov),
            "--once",
            "--out",
            str(out),
            "--log-level",
            "WARNING",
        ]
    )
    assert code == 0, capsys.readouterr().err
    with np.load(out / "cubemap.npz") as npz:
        faces, mask = npz["faces"], npz["idw_mask"]
    truth = shot.truth_faces(faces.shape[1])
    assert mask.mean() >= 0.85
    assert log_luminance_correlation(faces, truth) >= 0.97
    assert metrics.sh9_irradiance_relative_error(faces, truth) <= 0.05
    assert metrics.dominant_light_error_deg(faces, truth) <= 2.0
    stats = json.loads((out / "stats.json").read_text())
    rejected = stats["samples"]["rejected_pixels"]
    assert rejected["last_update"]["grazing"] > 0 and rejected["total"] == rejected["last_update"]
    assert stats["samples"]["own_frame_samples"] > 80_000 and stats["policy"]["own_map"] == "frame"


class _RigCamera(CameraSource):
    """The rendered photo as a live camera: the same image, a fresh capture time per read."""

    is_live = True

    def __init__(self, image: np.ndarray, intrinsics) -> None:
        self.image, self.intrinsics, self.index = image, intrinsics, 0

    def read(self) -> Frame:
        self.index += 1
        return Frame(self.image, time.time(), self.index, True)

    def default_intrinsics(self):
        return self.intrinsics


def _rig_toml(path, rvec, tvec) -> pathlib.Path:
    path.write_text(
        'target_id = "probe-rig"\nreflectance = [0.9, 0.9, 0.9]\n'
        f"[static_pose]\nrvec = {list(map(float, rvec))}\ntvec = {list(map(float, tvec))}\n"
        '[object]\ntype = "sphere"\nradius_m = 0.05\ncentre_m = [0.0, 0.0, 0.0]\n'
    )
    return path


def test_a_node_that_sees_no_object_gets_most_of_its_peers_view(shared_data, tmp_path):
    """Two nodes through a real host: "sees" has the ball in view, "blind" has it 2 m to the side of
    its view (object_off_screen every frame). blind's map, built only from sees' 800-sample lists, covers
    >= 70 % of what sees' own map (its whole frame) covers."""
    env = envmaps.load_environment(shared_data / "probes" / "stpeters_cross.hdr")
    shot = render_mirror_ball(env)
    policy = get_policy("coverage-4")
    rvec, tvec = shot.pose.rvec, shot.pose.tvec
    sees_target = _rig_toml(tmp_path / "sees.toml", rvec, tvec)
    blind_target = _rig_toml(tmp_path / "blind.toml", rvec, np.asarray(tvec) + [2.0, 0.0, 0.0])  # out of view

    async def scenario():
        host, stop_host, endpoint = await start_host(tmp_path)
        nodes: dict[str, NodeRuntime] = {}
        done = asyncio.Event()

        def on_blind(rec: UpdateRecord) -> None:
            # Three of the peer's lists received and composed: stop both.
            if nodes["blind"].stats()["samples"]["lists_received"] >= 3 and nodes["blind"].result is not None:
                done.set()

        for name, target, cb in (("sees", sees_target, None), ("blind", blind_target, on_blind)):
            cfg = NodeConfig(
                camera=f"rig:{name}",
                node_id=name,
                policy=policy,
                host=endpoint,
                seconds=30.0,
                quality=False,
                target_path=target,
            )
            nodes[name] = NodeRuntime(
                cfg, on_update=cb, camera_opener=lambda: _RigCamera(shot.frame.image, shot.intrinsics)
            )
        tasks = [asyncio.create_task(n.run()) for n in nodes.values()]
        await asyncio.wait_for(done.wait(), 25)
        for n in nodes.values():
            n.request_stop("test done")
        codes = await asyncio.wait_for(asyncio.gather(*tasks), 10)
        stop_host.set()
        await asyncio.wait_for(host, 5)
        return codes, nodes

    codes, nodes = asyncio.run(scenario())
    assert codes == [0, 0]
    blind, sees = nodes["blind"], nodes["sees"]
    stats = blind.stats()
    assert stats["frames_sampled"] == 0 and stats["samples"]["rejected_pixels"]["total"]["object_off_screen"] > 0
    assert blind._selection.node_ids == ("sees",)
    shown = sees.result.idw_mask
    share = (blind.result.idw_mask & shown).sum() / shown.sum()
    assert shown.mean() >= 0.85 and share >= 0.70, (shown.mean(), share)
