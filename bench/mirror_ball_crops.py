"""Orthographic mirror-ball crops of a real HDR probe, and the files that let gleam-node read them.

Shared by bench_skylibs.py and bench_startup.py. A crop is N x N pixels holding exactly the ball
(diameter N), rendered from the probe's native cube map with k x k supersampling per pixel (black
outside the ball, partly covered rim pixels darkened by their coverage, as a photo's would be).

Frames: the probe frame of /work/shared/data (x = image right, y = image up, z = the probe's
front) is gleam's target frame here. The camera sits on +z looking along -z, so the ball's centre
reflects +z and its rim -z: a ball pixel at normalised (x, y) (x right, y up, r <= 1) has normal
(x, y, sqrt(1 - r^2)) and reflects d = (0, 0, -1) + 2 n_z n.

For gleam the orthographic view is a pinhole camera DISTANCE_M away with a focal length that makes
the ball exactly N px wide (rays within 0.003 degrees of parallel): a static-pose target TOML,
an intrinsics YAML, a policy TOML (every pixel, radius 0) and the crop as float32 PFM.
"""

from __future__ import annotations

import math
import pathlib

import cv2
import numpy as np

from gleam_node.mapping import cubemap
from gleam_node.mapping.envmaps import load_environment

DISTANCE_M = 1000.0
RADIUS_M = 0.05
SUPERSAMPLE = 3
DEFAULT_PROBE = "probes/grace_cross.hdr"


def find_shared_data() -> pathlib.Path | None:
    """/work/shared/data (or ../shared/data beside the project), None if absent."""
    here = pathlib.Path(__file__).resolve().parent.parent
    for cand in (
        here.parent / "shared" / "data",
        here.parent.parent / "shared" / "data",
        pathlib.Path("/work/shared/data"),
    ):
        if (cand / "README.md").is_file():
            return cand
    return None


def ball_directions(n: int, sub_x: float, sub_y: float) -> tuple[np.ndarray, np.ndarray]:
    """Directions (N, N, 3) float64 reflected at sub-pixel offset (sub_x, sub_y) in [0, 1) of each
    pixel of an orthographic ball crop, and the (N, N) mask of points on the ball."""
    half = n / 2.0
    x = (np.arange(n) + sub_x) / half - 1.0
    y = 1.0 - (np.arange(n) + sub_y) / half
    xx, yy = np.meshgrid(x, y)
    rr = xx * xx + yy * yy
    inside = rr < 1.0
    nz = np.sqrt(np.maximum(1.0 - rr, 0.0))
    d = np.stack([2.0 * nz * xx, 2.0 * nz * yy, 2.0 * nz * nz - 1.0], axis=-1)
    return d, inside


def render_ball(faces: np.ndarray, n: int, supersample: int = SUPERSAMPLE) -> np.ndarray:
    """(N, N, 3) float32 linear RGB: the orthographic mirror ball of probe-frame faces."""
    acc = np.zeros((n, n, 3), np.float64)
    for a in range(supersample):
        for b in range(supersample):
            d, inside = ball_directions(n, (a + 0.5) / supersample, (b + 0.5) / supersample)
            acc[inside] += cubemap.sample_cubemap(faces, d[inside], bilinear=True)
    return (acc / supersample**2).astype(np.float32)


def load_probe(path: pathlib.Path, face_size: int | None = None) -> np.ndarray:
    """Probe-frame faces (6, R, R, 3) float32 (native size when face_size is None)."""
    return load_environment(path, face_size, frame="file")


def focal_px(n: int) -> float:
    # A sphere of radius r at distance D spans r / sqrt(D^2 - r^2) in tan(angle) from its centre.
    return (n / 2.0) * math.sqrt(DISTANCE_M**2 - RADIUS_M**2) / RADIUS_M


def write_case(
    folder: pathlib.Path, image: np.ndarray, *, face_size: int = 64, samples_per_list: int = 200_000
) -> dict[str, pathlib.Path]:
    """Write crop.pfm, target.toml, intrinsics.yaml, policy.toml for gleam-node; returns the paths."""
    folder.mkdir(parents=True, exist_ok=True)
    n = image.shape[0]
    paths = {
        k: folder / name
        for k, name in (
            ("image", "crop.pfm"),
            ("target", "target.toml"),
            ("intrinsics", "intrinsics.yaml"),
            ("policy", "policy.toml"),
        )
    }
    cv2.imwrite(str(paths["image"]), np.ascontiguousarray(image[..., ::-1], dtype=np.float32))
    # rvec (pi, 0, 0): camera x = target x, camera y (down) = -target y, camera z = -target z.
    paths["target"].write_text(
        'target_id = "mirror-ball-bench"\nreflectance = [1.0, 1.0, 1.0]\n\n[static_pose]\n'
        f"rvec = [{math.pi!r}, 0.0, 0.0]\ntvec = [0.0, 0.0, {DISTANCE_M!r}]\n\n"
        f'[object]\ntype = "sphere"\nradius_m = {RADIUS_M!r}\ncentre_m = [0.0, 0.0, 0.0]\n'
    )
    f = focal_px(n)
    c = (n - 1) / 2.0  # OpenCV pixel centres are integers: the crop's centre is at (n - 1) / 2
    paths["intrinsics"].write_text(
        f"%YAML:1.0\n---\nimage_width: {n}\nimage_height: {n}\ncamera_matrix: !!opencv-matrix\n"
        f"   rows: 3\n   cols: 3\n   dt: d\n   data: [ {f!r}, 0., {c!r}, 0., {f!r}, {c!r}, 0., 0., 1. ]\n"
        "distortion_coefficients: !!opencv-matrix\n   rows: 5\n   cols: 1\n   dt: d\n"
        "   data: [ 0., 0., 0., 0., 0. ]\n"
    )
    paths["policy"].write_text(
        '[policy]\nbase = "resolution-1"\nname = "every-pixel"\n'
        f"samples_per_list = {samples_per_list}\nskip_pixels = 0\nface_size = {face_size}\nradius_texels = 0\n"
        "max_age_ms = 3600000\n"
    )
    return paths


WORK_KEYS = ("capture", "pose", "sampling", "composition", "outputs")


def once_command(python: str, paths: dict[str, pathlib.Path], out: pathlib.Path) -> list[str]:
    """`gleam-node run --once` on a written case (standalone, quiet, no ground-truth comparison)."""
    return [
        python,
        "-m",
        "gleam_node.cli",
        "run",
        "--camera",
        str(paths["image"]),
        "--target",
        str(paths["target"]),
        "--intrinsics",
        str(paths["intrinsics"]),
        "--policy-file",
        str(paths["policy"]),
        "--once",
        "--out",
        str(out),
        "--log-level",
        "WARNING",
        "--no-quality",
    ]


def work_ms(stats: dict) -> float:
    """The node's own work in a stats.json document: capture + pose + sampling + composition +
    outputs, each mean x count (a module that ran twice did twice the work)."""
    t = stats.get("times_ms", {})
    return sum(((t.get(k) or {}).get("mean") or 0.0) * ((t.get(k) or {}).get("n") or 0) for k in WORK_KEYS)
