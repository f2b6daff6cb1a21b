"""`gleam-node --once` on a photo of a mirror ball reflecting a real probe (St Peter's), default
policy: the node's own map from one frame is faithful (issue 9's one-frame targets)."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np

from gleam_node import cli
from gleam_node.mapping import envmaps
from gleam_node.outputs import metrics
from gleam_node.mirror_ball import log_luminance_correlation, render_mirror_ball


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
        '[object]\ntype = "sphere"\nradius_m = 0.05\ncentre_m = [0.0, 0.0, 0.0]\n')
    fx = float(shot.intrinsics.camera_matrix[0, 0])
    fov = math.degrees(2 * math.atan(shot.intrinsics.width / (2 * fx)))
    out = tmp_path / "out"
    code = cli.main(["--camera", str(image), "--target", str(target), "--fov-deg", repr(fov), "--once",
                     "--out", str(out), "--log-level", "WARNING"])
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
