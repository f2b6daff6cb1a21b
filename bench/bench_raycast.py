"""Mesh ray casting: Embree (the `embree` extra) against gleam's numba BVH (its fallback), measured in
the same run on the example figurine.

    python3 bench/bench_raycast.py [--repeats 15]

Two tables: the ray casters alone (random secondary-like rays leaving the surface), and a whole mesh
sampling call (sample_frame on a synthetic 1280x720 frame at the true pose) with each caster doing
the secondary rays. Medians over --repeats after one warm-up call (numba compilation, BVH build).
Without embreex only the BVH rows are printed.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from gleam_node.pose.target import load_target  # noqa: E402
from gleam_node.pose.tracking import Pose  # noqa: E402
from gleam_node.sampling import mesh as meshcast  # noqa: E402
from gleam_node.sampling import raycast  # noqa: E402
from gleam_node.sampling.frame import sample_frame  # noqa: E402
from gleam_node.synthetic import SyntheticCamera, SyntheticConfig  # noqa: E402

FIGURINE = ROOT / "gleam_node" / "examples" / "target-figurine.toml"


def _median_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=15)
    args = ap.parse_args(argv)
    target = load_target(FIGURINE)
    mesh = target.obj.mesh
    backends = ["embree", "bvh"] if raycast.embree_available() else ["bvh"]
    rng = np.random.default_rng(0)
    print(f"figurine: {len(mesh.faces)} triangles; medians of {args.repeats}\n")
    print("| caster | rays | first call ms (build + trace) | intersects_any ms | µs per 1k rays |")
    print("|---|---:|---:|---:|---:|")
    for n in (2_000, 20_000):
        d = rng.normal(size=(n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        o = np.asarray(mesh.vertices)[rng.integers(0, len(mesh.vertices), n)] + 1e-6 * d
        for b in backends:
            raycast.ray_caster(mesh, b).intersects_any(o[:10], d[:10])  # numba compilation is not the build
            t0 = time.perf_counter()
            caster = raycast.ray_caster(mesh, b)  # Embree builds its scene lazily, at the first call
            caster.intersects_any(o, d)
            first_ms = (time.perf_counter() - t0) * 1e3
            ms = _median_ms(lambda c=caster: c.intersects_any(o, d), args.repeats)
            print(f"| {b} | {n} | {first_ms:.1f} | {ms:.2f} | {ms / n * 1e6:.0f} |")
    print(
        "\n| caster | sample_frame ms (4000 samples, skip 0) | sample_frame ms (all samples) | reflection_hits_object |"
    )
    print("|---|---:|---:|---:|")
    cam = SyntheticCamera(SyntheticConfig(width=1280, height=720, azimuth_deg=30, fps=0, target=str(FIGURINE)))
    frame = cam.frame_at(0.0)
    pose = Pose(frame.truth["rvec"], frame.truth["tvec"], True)
    for b in backends:
        os.environ[raycast.ENV_VAR] = b
        target.obj._cache.pop("prepared", None)  # a fresh ray caster of this kind
        meshcast.prepared(target.obj)
        part = _median_ms(lambda: sample_frame(frame, pose, target, cam.intrinsics, max_samples=4000), args.repeats)
        full = _median_ms(lambda: sample_frame(frame, pose, target, cam.intrinsics), args.repeats)
        rejected = sample_frame(frame, pose, target, cam.intrinsics).rejected.get("reflection_hits_object", 0)
        print(f"| {b} | {part:.2f} | {full:.2f} | {rejected} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
