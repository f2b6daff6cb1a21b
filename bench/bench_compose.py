"""Benchmark: cube-map composition time vs samples, face size, IDW radius and mode.

Compares gleam's numba composition with the plain-numpy reference in the same run, for both modes
("mean": solid-angle texel means + IDW into empty texels + push-pull fill, the default; "thesis":
IDW + nearest-neighbour fill), next to the thesis's Table 6.2 (cubemap composition on an Nvidia
Shield K1, per policy of Table 6.1). Samples cover one hemisphere (one viewpoint of a mirror sphere
sees about half the sphere); the dense rows (a whole frame's object, 100 k and 800 k samples, the
own-map path) carry solid angles. Single thread.

    python3 bench/bench_compose.py [--repeats 15] [--quick]

Prints a markdown table. Times are medians; the numpy reference is timed with fewer repeats. Then
the target of issue 25 item 3 (4,000 samples, 128², radius 4, "mean" mode: <= 2 ms, >= 5x numpy):
numba and numpy interleaved in one loop (medians of wall and CPU time, a shared machine's load
moves both alike), and the numba time by stage.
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
CASES = ((64, 0), (64, 2), (128, 0), (128, 2), (128, 3), (128, 4))  # (face size, radius): policy radii 0..4
TARGET = (4000, 128, 4)  # issue 25 item 3: samples, face size, radius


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
    _target(rng, max(25, args.repeats))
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


def _hemisphere(rng, n):
    d = rng.normal(size=(n, 3))
    d[:, 2] = np.abs(d[:, 2])
    return d.astype(np.float32), rng.random((n, 3)).astype(np.float32)


def _target(rng, repeats: int) -> None:
    """The 4,000 / 128² / radius 4 row, numba and numpy interleaved, and numba's time by stage."""
    n, face_size, radius = TARGET
    d, rad = _hemisphere(rng, n)
    kw = dict(face_size=face_size, radius_texels=radius)
    runs = {
        "numba": lambda: compose.compose_cubemap(d, rad, **kw),
        "numpy": lambda: compose.compose_cubemap_reference(d, rad, **kw),
    }
    wall = {k: [] for k in runs}
    cpu = {k: [] for k in runs}
    for fn in runs.values():  # warm
        fn()
    for i in range(repeats):
        for k, fn in runs.items():
            if k == "numpy" and i % 5:  # (the reference: every fifth round)
                continue
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            wall[k].append(time.perf_counter() - t0)
            cpu[k].append(time.process_time() - c0)
    med = {k: 1e3 * statistics.median(v) for k, v in wall.items()}
    med_cpu = {k: 1e3 * statistics.median(v) for k, v in cpu.items()}
    print(
        f"\nTarget (issue 25 item 3), mean mode, {n} samples, {face_size}², radius {radius}, interleaved "
        f"({len(wall['numba'])} numba / {len(wall['numpy'])} numpy runs, load {os.getloadavg()[0]:.1f}):"
    )
    print("| backend | wall ms | CPU ms |\n|---|---:|---:|")
    for k in runs:
        print(f"| {k} | {med[k]:.2f} | {med_cpu[k]:.2f} |")
    print(f"speed-up {med['numpy'] / med['numba']:.1f}× (wall), {med_cpu['numpy'] / med_cpu['numba']:.1f}× (CPU)")
    print(
        "numba by stage (ms, medians): "
        + ", ".join(f"{k} {v:.2f}" for k, v in _stages(d, rad, face_size, radius, repeats).items())
    )


def _stages(d, rad, r, radius, repeats):
    """compose_cubemap's numba path stage by stage, as _compose_mean and compose._finish run it."""
    kernels = compose._kernels()
    ws = compose._workspace(r)
    n = 6 * r * r
    mask = np.empty(n, bool)
    state = {}

    def sums():
        compose._texel_sums(d, rad, None, r, radius, "numba", None, out=(ws.wsum2, ws.acc2))

    def blend():
        state["n_src"] = kernels._blend_sparse_kernel(
            ws.wsum2,
            ws.acc2,
            compose._texel_sr_flat(r),
            ws.values,
            mask,
            ws.src,
            ws.src_rc,
            True,
            False,  # (no solid angles: set 0 empty)
        )

    def idw():
        m = state["n_src"]
        kernels._idw_into_empty_kernel(
            ws.src[:m],
            ws.src_rc[:m],
            ws.values,
            mask,
            compose._diamond_offsets(radius),
            compose._extended_grid(r, max(radius, 1)),
            r,
            max(radius, 1),
            ws.idw_sums,
            ws.stamp,
            ws.stamp_base,
        )
        ws.stamp_base += m

    def push_pull():
        out = np.empty((n, 3), np.float32)
        kernels._push_pull_sparse_kernel(
            ws.values, mask, r, *compose._fine_level_1d(r), *compose._pyramid_flat(r), compose._adjacency(1), out
        )

    stages = {"texel sums": sums, "blend": blend, "IDW into empty texels": idw, "push-pull": push_pull}
    times = {k: [] for k in stages}
    for _ in range(repeats):
        for k, fn in stages.items():  # in order: each stage reads what the one before left
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    return {k: 1e3 * statistics.median(v) for k, v in times.items()}


if __name__ == "__main__":
    raise SystemExit(main())
