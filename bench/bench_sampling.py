"""Benchmark: radiance sampling per frame (marker detection + sampling) vs resolution, object and policy.

Frames come from the synthetic scene (8-bit sRGB, like a webcam) at 1280x720 and 1920x1080. The
sphere is the synthetic rig's chrome ball; the mesh is a ~5.4k-face snowman (two icospheres, not
convex, so secondary rays run) placed where the ball is -- its pixels read the ball's image, which
does not matter for timing. Policies are the thesis's Table 6.1 (samples per list, skip factor);
the thesis column is Table 6.2's radiance-sampling time on an Nvidia Shield K1 for that policy.

Baselines measured in the same run:
  * "numpy, no shortcuts": full-resolution ArUco detection on every frame and every footprint pixel
    computed and sorted (no downscaled detection, no ROI, no centre-first prefix);
  * "embree": the mesh with trimesh's Embree ray intersector for primary rays instead of the
    numba rasteriser;
  * "per-pixel python": a plain Python loop over pixels (the obvious first implementation), timed on
    2,000 pixels and extrapolated to the footprint.

    python3 bench/bench_sampling.py [--frames 20]

Prints a markdown table (times in ms, median / 90th percentile over frames; single thread).
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from dataclasses import replace  # noqa: E402

from gleam_node.sampling import mesh as meshcast, frame as sampling  # noqa: E402
from gleam_node.sampling.samples import footprint_grid, sphere_bbox  # noqa: E402
from gleam_node.synthetic import SyntheticCamera, SyntheticConfig  # noqa: E402
from gleam_node.pose.target import MeshObject, synthetic_target  # noqa: E402
from gleam_node.pose.tracking import PoseTracker  # noqa: E402

cv2.setNumThreads(1)

# Table 6.1 policies (samples per list, skip) and Table 6.2 radiance sampling time (Shield K1).
POLICIES = {
    "1 resolution": (4000, 0, "28.71 ± 2.86"),
    "3 coverage": (4000, 1, "28.6 ± 2.49"),
    "4 coverage": (800, 2, "7.04 ± 1.46"),
    "6 freshness": (400, 1, "3.99 ± 1.39"),
}


def snowman_target():
    import trimesh

    base = synthetic_target()
    c = base.obj.centre_m
    body = trimesh.creation.icosphere(subdivisions=4, radius=0.034)
    body.apply_translation(c - [0, 0, 0.01])
    head = trimesh.creation.icosphere(subdivisions=2, radius=0.02)
    head.apply_translation(c + [0, 0, 0.035])
    return replace(base, obj=MeshObject(trimesh.util.concatenate([body, head])))


def _stats(values_s):
    """ "median / p90" in ms: other processes on a shared machine add rare spikes a mean would carry."""
    ms = sorted(v * 1e3 for v in values_s)
    p90 = ms[min(len(ms) - 1, int(round(0.9 * (len(ms) - 1))))]
    return f"{statistics.median(ms):.2f} / {p90:.2f}"


def _per_pixel_python_ms(frame, pose, target, intr, n_pixels):
    """A plain per-pixel loop (ray, sphere hit, reflect) over 2,000 pixels, extrapolated to n_pixels."""
    rot = cv2.Rodrigues(pose.rvec)[0]
    c = rot @ target.obj.centre_m + pose.tvec
    r = target.obj.radius_m
    k = intr.camera_matrix
    box = sphere_bbox(c, r, intr)
    xs, ys = footprint_grid(box, 1)
    idx = np.linspace(0, xs.size - 1, 2000).astype(int)
    t0 = time.perf_counter()
    out = []
    for x, y in zip(xs[idx].tolist(), ys[idx].tolist()):
        d = np.array([(x - k[0, 2]) / k[0, 0], (y - k[1, 2]) / k[1, 1], 1.0])
        d /= np.linalg.norm(d)
        b = d @ c
        disc = b * b - (c @ c - r * r)
        if disc <= 0:
            continue
        t = b - math.sqrt(disc)
        n = (d * t - c) / r
        refl = d - 2 * (d @ n) * n
        out.append((rot.T @ refl, frame.image[y, x] / target.reflectance))
    dt = time.perf_counter() - t0
    return dt / idx.size * n_pixels * 1e3


def _time_frames(frames, count, tracker, target, intr, **kw):
    """Detection and sampling times (s) of ``count`` frames, sample counts, and the totals."""
    det_t, samp_t, counts = [], [], []
    for i in range(count):
        frame = frames[i % len(frames)]
        t0 = time.perf_counter()
        pose = tracker.estimate(frame)
        t1 = time.perf_counter()
        s = sampling.sample_frame(frame, pose, target, intr, **kw)
        samp_t.append(time.perf_counter() - t1)
        det_t.append(t1 - t0)
        counts.append(s.count)
    return det_t, samp_t, counts, [a + b for a, b in zip(det_t, samp_t)]


def run(frames_per_case: int) -> list[str]:
    rows = []
    mesh_target = snowman_target()
    ball = synthetic_target()
    for width, height in ((1280, 720), (1920, 1080)):
        cam = SyntheticCamera(SyntheticConfig(width=width, height=height, ldr=True, jitter_deg=1.0, seed=1))
        frames = [cam.frame_at(i / 15.0) for i in range(5)]
        intr = cam.intrinsics
        for obj_name, target in (("sphere", ball), ("mesh 5.4k", mesh_target)):
            for pname, (max_samples, skip, thesis) in POLICIES.items():
                tracker = PoseTracker(ball, intr)
                # warm-up: builds the mesh's arrays, convexity and Embree scene once (cached per target)
                sampling.sample_frame(
                    frames[0], tracker.estimate(frames[0]), target, intr, skip_pixels=skip, max_samples=max_samples
                )
                det_t, samp_t, counts, total = _time_frames(
                    frames, frames_per_case, tracker, target, intr, skip_pixels=skip, max_samples=max_samples
                )
                base = "—"
                if obj_name == "sphere":
                    # no shortcuts: full-resolution detection, whole footprint computed and sorted
                    bt = []
                    for i in range(max(3, frames_per_case // 4)):
                        frame = frames[i % len(frames)]
                        t0 = time.perf_counter()
                        p = PoseTracker(ball, intr, detect_max_width_px=100000).estimate(frame)
                        s = sampling.sample_frame(
                            frame, p, target, intr, skip_pixels=skip, max_samples=None, order="centre"
                        )
                        _ = s.directions[:max_samples]
                        bt.append(time.perf_counter() - t0)
                    base = f"{_stats(bt)} (numpy, no shortcuts)"
                else:
                    orig = meshcast.cast_mesh
                    try:
                        meshcast.cast_mesh = lambda *a, **k: orig(*a, **{**k, "backend": "embree"})
                        bt = []
                        for i in range(max(3, frames_per_case // 4)):
                            frame = frames[i % len(frames)]
                            pose = tracker.estimate(frame)
                            t0 = time.perf_counter()
                            sampling.sample_frame(frame, pose, target, intr, skip_pixels=skip, max_samples=max_samples)
                            bt.append(time.perf_counter() - t0 + statistics.median(det_t))
                    finally:
                        meshcast.cast_mesh = orig
                    base = f"{_stats(bt)} (embree primary rays)"
                rows.append(
                    f"| {width}x{height} | {obj_name} | {pname} ({max_samples}, skip {skip}) | {_stats(det_t)} | "
                    f"{_stats(samp_t)} | **{_stats(total)}** | {int(statistics.mean(counts))} | {base} | {thesis} |"
                )
        # gleam's own-map path: every ball pixel in one numba pass, then the 800-sample spread list
        tracker = PoseTracker(ball, intr)
        for label, kw in (
            ("whole object, image order (own map)", dict(order="image")),
            ("800 spread (coverage-4's list)", dict(order="spread", max_samples=800)),
        ):
            det_t, samp_t, counts, total = _time_frames(frames, frames_per_case, tracker, ball, intr, **kw)
            rows.append(
                f"| {width}x{height} | sphere | {label} | {_stats(det_t)} | {_stats(samp_t)} | "
                f"**{_stats(total)}** | {int(statistics.mean(counts))} | — | — |"
            )
        # the naive per-pixel loop, once per resolution (policy 1: every footprint pixel)
        frame = frames[0]
        pose = PoseTracker(ball, intr).estimate(frame)
        full = sampling.sample_frame(frame, pose, ball, intr)
        n_pix = full.count + sum(full.rejected.values())
        ms = _per_pixel_python_ms(frame, pose, ball, intr, n_pix)
        rows.append(
            f"| {width}x{height} | sphere | per-pixel python loop, all {n_pix} footprint pixels | — | "
            f"{ms:.0f} (extrapolated from 2,000 px) | — | {full.count} | — | — |"
        )
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20, help="frames timed per case")
    args = parser.parse_args(argv)
    # compile numba kernels (cached on disk after the first run) outside the timings
    meshcast.raster_triangle_ids(np.zeros((1, 3, 2)), np.ones((1, 3)), (0, 0, 2, 2), 1)
    meshcast.shade_hits(
        np.array([[0, 0, 1.0]]),
        np.array([0]),
        np.array([[0, 0, 1.0], [1, 0, 1], [0, 1, 1]]),
        np.array([[0, 1, 2]]),
        np.array([[0, 0, -1.0]]),
        np.zeros((0, 3)),
        0.1,
    )
    t0 = time.perf_counter()
    rows = run(args.frames)
    print("## Radiance sampling per frame (ms, median / p90; marker detection + sampling; one core)")
    print()
    print(
        "| frame | object | policy (samples, skip) | detect | sample | total | samples | baseline total | thesis Table 6.2 (Shield K1, mean ± sd) |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for row in rows:
        print(row)
    print()
    print(
        f"Detection: ArUco on a <= 960 px wide copy, corners refined at full resolution, ROI around the last "
        f"marker. Bench ran {time.perf_counter() - t0:.0f} s."
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
