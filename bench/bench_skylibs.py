"""Benchmark: one mirror-ball photo -> 64² cube faces, gleam vs skylibs, side by side.

The same orthographic mirror-ball crops of a real HDR probe (bench/mirror_ball_crops.py; 256, 512
and 1024 px) go through
  - skylibs (``envmap.EnvironmentMap(img, 'sphere').convertTo('cube', 4 R)``: a 3R x 4R cross,
    faces R² = 64², bilinear point samples),
  - gleam's library path (``sample_frame`` with every pixel, no cap, then ``compose_cubemap`` at
    64², radius 0: the general path, any target),
  - the same map in one pass (``mapping.photo_map.sphere_frame_cubemap``: sphere targets, the
    samples never stored; bit-identical to the two steps), and
  - the whole ``gleam-node run --once`` CLI on the crop saved as float32 PFM (wall time of the
    process; it samples with the default 80° grazing limit).
Each result is compared with the probe's own 64² cube map (texel means of its native 256² faces):
log-luminance correlation (``gleam_node.photo.mirror_ball.log_luminance_correlation``: solid-angle weighted),
SH9 irradiance error (RMS over normals / RMS truth) and time (median of --repeats, single thread).

skylibs' 'sphere' world has the ball's centre at -z, x right, y up; the probe frame here (gleam's
target frame) has the centre at +z, so skylibs direction (x, y, z) is probe direction (x, y, -z).
Its cross cells' texel centres coincide with gleam's, so its faces are read out exactly.

    python3 bench/bench_skylibs.py [--sizes 256,512,1024] [--repeats 7] [--probe FILE ...] [--no-cli]

skylibs is a bench-only extra: ``pip install -e ".[bench]"``.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

for _var in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one core for every method, set before numpy loads

import numpy as np  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import mirror_ball_crops as crops  # noqa: E402
from gleam_node.capture.frame import Frame  # noqa: E402
from gleam_node.capture.intrinsics import load_intrinsics  # noqa: E402
from gleam_node.mapping import compose, cubemap  # noqa: E402
from gleam_node.mapping.photo_map import sphere_frame_cubemap  # noqa: E402
from gleam_node.outputs import metrics  # noqa: E402
from gleam_node.pose.target import load_target  # noqa: E402
from gleam_node.pose.tracking import Pose  # noqa: E402
from gleam_node.sampling.frame import sample_frame  # noqa: E402
from gleam_node.photo.mirror_ball import log_luminance_correlation  # noqa: E402

FACE_SIZE = 64
PROBES = ("probes/grace_cross.hdr", "probes/stpeters_cross.hdr")


def scores(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    return log_luminance_correlation(estimate, truth), metrics.sh9_irradiance_relative_error(estimate, truth)


def race(converters: dict, repeats: int) -> dict:
    """{name: (result of the last call, median ms)}: the converters run in turn, round after round,
    so load from the rest of the machine falls on all of them alike; one untimed round first."""
    out = {name: fn() for name, fn in converters.items()}
    times: dict[str, list[float]] = {name: [] for name in converters}
    for _ in range(repeats):
        for name, fn in converters.items():
            t0 = time.perf_counter()
            out[name] = fn()
            times[name].append(1e3 * (time.perf_counter() - t0))
    return {name: (out[name], statistics.median(times[name])) for name in converters}


# --------------------------------------------------------------------------------- skylibs


def skylibs_to_faces(cross: np.ndarray, face_size: int) -> np.ndarray:
    """gleam faces (6, R, R, 3), probe frame, read exactly from skylibs' cube cross (4R, 3R, 3)."""
    from envmap.projections import world2cube

    d = cubemap.face_texel_directions(face_size).reshape(-1, 3).astype(np.float64)
    u, v = world2cube(d[:, 0], d[:, 1], -d[:, 2])
    col, row = u * cross.shape[1] - 0.5, v * cross.shape[0] - 0.5
    ci, ri = np.rint(col).astype(np.intp), np.rint(row).astype(np.intp)
    off = max(float(np.abs(col - ci).max()), float(np.abs(row - ri).max()))
    if off > 1e-3:  # texel centres must coincide (to float32 rounding), or this would resample
        raise RuntimeError(f"skylibs cube texels are {off:.3g} px off gleam's texel centres")
    return cross[ri, ci].reshape(6, face_size, face_size, 3).astype(np.float32)


def skylibs_converter(image: np.ndarray, face_size: int):
    from envmap import EnvironmentMap

    return lambda: EnvironmentMap(image, "sphere").convertTo("cube", 4 * face_size).data


# ----------------------------------------------------------------------------------- gleam


def _solid_angles(samples) -> dict:
    # Texel-mean composition weighs each sample by its pixel's solid angle where sampling gives it.
    solid = getattr(samples, "solid_angle_sr", None)
    return {} if solid is None else {"solid_angle_sr": solid}


def _load_case(image: np.ndarray, paths: dict):
    """(target, intrinsics, pose, frame) of a crop written by mirror_ball_crops.write_case."""
    target = load_target(paths["target"])
    rvec, tvec = target.static_pose
    pose = Pose(np.asarray(rvec, np.float64), np.asarray(tvec, np.float64), True, "static", 0.0)
    return (
        target,
        load_intrinsics(paths["intrinsics"]),
        pose,
        Frame(image=image, capture_time_s=0.0, index=0, is_hdr=True),
    )


def gleam_converter(image: np.ndarray, paths: dict, face_size: int, grazing_limit_deg: float, stages: dict):
    """sample_frame (every pixel, no cap) + compose_cubemap (radius 0); stage times go to `stages`."""
    target, intr, pose, frame = _load_case(image, paths)

    def convert():
        t0 = time.perf_counter()
        samples = sample_frame(frame, pose, target, intr, skip_pixels=0, grazing_limit_deg=grazing_limit_deg)
        t1 = time.perf_counter()
        res = compose.compose_cubemap(
            samples.directions, samples.radiance, face_size=face_size, radius_texels=0, **_solid_angles(samples)
        )
        stages.setdefault("sampling", []).append(1e3 * (t1 - t0))
        stages.setdefault("composition", []).append(1e3 * (time.perf_counter() - t1))
        stages["samples"] = int(samples.directions.shape[0])
        return res.faces

    return convert


def fused_converter(image: np.ndarray, paths: dict, face_size: int, grazing_limit_deg: float, stages: dict):
    """sphere_frame_cubemap (every pixel, radius 0): the two steps above in one pass."""
    target, intr, pose, frame = _load_case(image, paths)

    def convert():
        res, _ = sphere_frame_cubemap(
            frame, pose, target, intr, face_size=face_size, radius_texels=0, grazing_limit_deg=grazing_limit_deg
        )
        stages["samples"] = res.sample_count
        return res.faces

    return convert


def run_gleam_cli(paths: dict, repeats: int):
    """(faces, median wall ms, stats.json of the last run) of `gleam-node run --once`."""
    out = pathlib.Path(paths["image"]).parent / "out"
    cmd = crops.once_command(sys.executable, paths, out)
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    times = []
    for i in range(repeats + 1):
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, timeout=300)
        if proc.returncode != 0:
            raise RuntimeError(f"gleam-node exited {proc.returncode}: {proc.stderr.strip()[-400:]}")
        if i:  # the first run may compile or fill caches
            times.append(time.perf_counter() - t0)
    with np.load(out / "cubemap.npz") as data:
        faces = np.asarray(data["faces"], dtype=np.float32)
    stats = json.loads((out / "stats.json").read_text())
    return faces, 1e3 * statistics.median(times), stats


# ------------------------------------------------------------------------------------ main


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="256,512,1024")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--cli-repeats", type=int, default=3)
    parser.add_argument(
        "--probe",
        type=pathlib.Path,
        action="append",
        help=f"an HDR probe (repeatable; default: shared data {', '.join(PROBES)})",
    )
    parser.add_argument("--no-cli", action="store_true", help="skip the gleam-node --once runs")
    args = parser.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]
    probes = args.probe
    if not probes:
        data = crops.find_shared_data()
        if data is None:
            print("bench_skylibs: no shared data folder (../shared/data); pass --probe FILE", file=sys.stderr)
            return 2
        probes = [data / name for name in PROBES]
    try:
        import envmap  # noqa: F401
    except ImportError:
        print('bench_skylibs: skylibs is not installed (pip install -e ".[bench]")', file=sys.stderr)
        return 2
    compose.warm_up()
    _warm_fused()
    print(
        f"Orthographic mirror-ball crops rendered with {crops.SUPERSAMPLE}x{crops.SUPERSAMPLE} supersampling; "
        "truth = the probe's 64² texel means; one thread; library times are medians of "
        f"{args.repeats} interleaved rounds, CLI times of {args.cli_repeats} warm process runs. "
        "Grazing limit 90° = every pixel on the ball, as skylibs reads them; 80° is gleam's default, "
        "which leaves the 20° cone straight behind the ball to the hole filling.\n"
    )
    verdicts = []
    for probe in probes:
        verdicts.append(_bench_probe(probe, sizes, args))
    print(
        f"gleam's library path (fused, every pixel) at least as fast as skylibs with correlation >= skylibs' at every size: "
        f"{'yes' if all(verdicts) else 'no'}"
    )
    return 0


def _warm_fused() -> None:
    """Load (or compile) the fused kernel on a small ball, so the timed rounds are warm."""
    with tempfile.TemporaryDirectory(prefix="gleam-bench-warm-") as tmp:
        image = np.ones((32, 32, 3), np.float32)
        fused_converter(image, crops.write_case(pathlib.Path(tmp), image, face_size=FACE_SIZE), FACE_SIZE, 90.0, {})()


def _bench_probe(probe: pathlib.Path, sizes: list[int], args) -> bool:
    """Print one probe's table; True when gleam's fused path (every pixel) is as fast and as correlated as
    skylibs at every size."""
    native = crops.load_probe(probe)
    truth = crops.load_probe(probe, FACE_SIZE)
    every, default = "gleam library, every ball pixel (grazing limit 90°)", "gleam library, default grazing limit (80°)"
    fused = "gleam library, fused (sphere_frame_cubemap, 90°)"
    rows: dict[str, dict] = {"skylibs": {}, every: {}, default: {}, fused: {}, "gleam-node --once (80°)": {}}
    notes = []
    with tempfile.TemporaryDirectory(prefix="gleam-bench-skylibs-") as tmp:
        for n in sizes:
            image = crops.render_ball(native, n)
            paths = crops.write_case(pathlib.Path(tmp) / str(n), image, face_size=FACE_SIZE)
            stages: dict = {}
            fused_stages: dict = {}
            results = race(
                {
                    "skylibs": skylibs_converter(image, FACE_SIZE),
                    every: gleam_converter(image, paths, FACE_SIZE, 90.0, stages),
                    default: gleam_converter(image, paths, FACE_SIZE, 80.0, {}),
                    fused: fused_converter(image, paths, FACE_SIZE, 90.0, fused_stages),
                },
                args.repeats,
            )
            same = np.array_equal(results[every][0], results[fused][0])
            for name, (out, ms) in results.items():
                faces = skylibs_to_faces(out, FACE_SIZE) if name == "skylibs" else out
                rows[name][n] = (*scores(faces, truth), ms)
            notes.append(
                f"{n} px, every pixel: {stages['samples']} samples, sampling "
                f"{statistics.median(stages['sampling']):.1f} ms + composition "
                f"{statistics.median(stages['composition']):.1f} ms; fused: {fused_stages['samples']} samples "
                f"in one pass, {results[fused][1]:.1f} ms, map {'bit-identical to' if same else 'DIFFERENT from'} "
                "the two steps'"
            )
            if not args.no_cli:
                faces, ms, stats = run_gleam_cli(paths, args.cli_repeats)
                rows["gleam-node --once (80°)"][n] = (*scores(faces, truth), ms)
                notes.append(
                    f"{n} px: gleam-node --once {ms:.0f} ms wall, {crops.work_ms(stats):.0f} ms of it capture+"
                    f"pose+sampling+composition+outputs, {stats.get('cubemap', {}).get('sample_count')} samples composed"
                )
    sz = " / ".join(str(n) for n in sizes)
    print(f"Probe `{probe.name}`:\n")
    print(f"| method, 64² faces | log-lum. corr ({sz}) | SH9 irradiance err ({sz}) | time ms ({sz}) |")
    print("|---|---|---|---|")
    for name, by_size in rows.items():
        if not by_size:
            continue
        corr = " / ".join(f"{by_size[n][0]:.4f}" for n in sizes)
        sh = " / ".join(f"{by_size[n][1]:.3f}" for n in sizes)
        ms = " / ".join(f"{by_size[n][2]:.1f}" for n in sizes)
        print(f"| {name} | {corr} | {sh} | {ms} |")
    print()
    for line in notes:
        print(f"- {line}")
    print()
    return all(rows[fused][n][2] <= rows["skylibs"][n][2] and rows[fused][n][0] >= rows["skylibs"][n][0] for n in sizes)


if __name__ == "__main__":
    sys.exit(main())
