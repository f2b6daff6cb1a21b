"""Benchmark: cube-map composition time vs samples, face size, IDW radius and mode.

Compares gleam's numba composition with the plain-numpy reference in the same run, for both modes
("mean": solid-angle texel means + IDW into empty texels + push-pull fill, the default; "thesis":
IDW + nearest-neighbour fill), next to the thesis's Table 6.2 (cubemap composition on an Nvidia
Shield K1, per policy of Table 6.1). Samples cover one hemisphere (one viewpoint of a mirror sphere
sees about half the sphere); the dense rows (a whole frame's object, 100 k and 800 k samples, the
own-map path) carry solid angles. Single thread.

    python3 bench/bench_compose.py [--repeats 15] [--quick]

Prints a markdown table. Times are medians; the numpy reference is timed with fewer repeats.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

# One core, as on a phone's composition thread; set before numpy/numba load their thread pools.
os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from gleam_node.mapping import compose  # noqa: E402

# Thesis Table 6.2, cubemap composition (ms, mean ± sd over 100 runs, Shield K1) per Table 6.1 policy.
THESIS_MS = {
    400: "13.77 ± 1.65 (policy 6)",
    800: "23.29 ± 1.70 (p5), 40.12 ± 8.07 (p4)",
    2000: "115.2 ± 18.64 (policy 2)",
    4000: "127.86 ± 36.66 (p1), 52.22 ± 4.86 (p3)",
    20000: "—",
    100_000: "—",
    800_000: "—",
}
SAMPLES = (400, 800, 2000, 4000, 20000)
DENSE = (100_000, 800_000)
CASES = ((64, 0), (64, 2), (128, 0), (128, 2), (128, 3))  # (face size, radius): policy radii 0..3


def _median_ms(fn, repeats: int) -> float:
    fn()  # warm (caches of geometry tables, page faults)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--quick", action="store_true", help="fewer cases (for a smoke run)")
    args = parser.parse_args(argv)
    compose.warm_up()
    rng = np.random.default_rng(0)
    cases = CASES[:3] if args.quick else CASES
    samples = SAMPLES[:4] if args.quick else SAMPLES
    print("| mode | samples | face | radius | numba ms | numpy ms | speed-up | numba µs/sample | thesis Shield K1 ms |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---|")
    rows = [(mode, face_size, radius, n) for mode in compose.MODES for face_size, radius in cases for n in samples]
    rows += [("mean", 64, 0, n) for n in (DENSE[:1] if args.quick else DENSE)]
    ratios = []
    for mode, face_size, radius, n in rows:
        d = rng.normal(size=(n, 3))
        d[:, 2] = np.abs(d[:, 2])  # one hemisphere
        d = d.astype(np.float32)
        rad = rng.random((n, 3)).astype(np.float32)
        solid = np.full(n, 2 * np.pi / n, np.float32) if n in DENSE else None
        kw = dict(face_size=face_size, radius_texels=radius, mode=mode, solid_angle_sr=solid)
        fast = _median_ms(lambda: compose.compose_cubemap(d, rad, **kw), args.repeats)
        ref = _median_ms(lambda: compose.compose_cubemap_reference(d, rad, **kw), max(3, args.repeats // 5))
        ratios.append(ref / fast)
        thesis = THESIS_MS[n] if (face_size, radius, mode) == (64, 2, "thesis") else ""
        print(
            f"| {mode} | {n} | {face_size}² | {radius} | {fast:.2f} | {ref:.1f} | {ref / fast:.0f}× | "
            f"{1e3 * fast / n:.3f} | {thesis} |"
        )
    print(
        f"\nnumba speed-up over the numpy reference: median {statistics.median(ratios):.1f}×, "
        f"smallest {min(ratios):.1f}× (single runs on a shared machine swing by 2×)"
    )
    # The fixed part: hole filling of (nearly) the whole cube, what one sample costs.
    for mode in compose.MODES:
        for face_size in (64, 128):
            one = _median_ms(
                lambda: compose.compose_cubemap(
                    np.array([[0.0, 0.0, 1.0]]), np.ones((1, 3), np.float32), face_size=face_size, mode=mode
                ),
                args.repeats,
            )
            print(f"Fixed cost, {mode} (1 sample, fill of all 6×{face_size}² texels): {one:.2f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
