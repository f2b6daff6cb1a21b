"""An HDR photo of the synthetic scene's chrome ball and a target file with its static pose, for
one-shot runs of `gleam-node run --camera shot.hdr --target static.toml --once`."""

from __future__ import annotations

import pathlib

import cv2
import numpy as np


def write_static_shot(
    folder: pathlib.Path, cam, target_id: str = "bench-ball"
) -> tuple[pathlib.Path, pathlib.Path, object]:
    """(shot.hdr, static.toml, the frame) of ``cam``'s (a SyntheticCamera, HDR) frame at t = 0."""
    frame = cam.frame_at(0.0)
    image = folder / "shot.hdr"
    assert cv2.imwrite(str(image), np.ascontiguousarray(frame.image[..., ::-1]))  # RGB -> BGR
    rvec, tvec = frame.truth["rvec"], frame.truth["tvec"]
    target = folder / "static.toml"
    target.write_text(
        f'target_id = "{target_id}"\nreflectance = [0.85, 0.85, 0.85]\n'
        f"[static_pose]\nrvec = {list(map(float, rvec))}\ntvec = {list(map(float, tvec))}\n"
        '[object]\ntype = "sphere"\nradius_m = 0.04\ncentre_m = [0.0, 0.0, 0.16]\n'
    )
    return image, target, frame
