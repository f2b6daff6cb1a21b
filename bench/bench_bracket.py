"""Benchmark: merging an exposure bracket (gleam_node.capture.bracket) vs frame size and shots.

Compares the numba merge with the plain-numpy reference in the same run, next to the cost of one
8-bit synthetic frame (render + sRGB encode/decode), which bounds what a bracket may add to a
node's capture step. Single thread.

    python3 bench/bench_bracket.py [--repeats 15]

Prints a markdown table of medians in ms.
"""

from __future__ import annotations

import argparse
import os
import sys

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from gleam_node.capture import bracket  # noqa: E402
from gleam_node.synthetic import SyntheticCamera, SyntheticConfig  # noqa: E402
from timing import median_ms  # noqa: E402 - bench/timing.py

SIZES = ((640, 480), (1280, 720))
SHOTS = (3, 5)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=15)
    args = p.parse_args(argv)
    bracket.warm_up()
    print("| frame | shots | one 8-bit frame ms | merge numba ms | merge numpy ms | speed-up |")
    print("|---|---:|---:|---:|---:|---:|")
    for w, h in SIZES:
        for n in SHOTS:
            exposures = tuple(2.0 ** (-4 * k) for k in range(n))
            cam = SyntheticCamera(SyntheticConfig(fps=0, ldr=True, width=w, height=h, exposures=exposures))
            frames = [cam.frame_at(0.0, index=k) for k in range(n)]
            render = median_ms(lambda: cam.frame_at(0.0), max(3, args.repeats // 3))
            fast = median_ms(lambda: bracket.merge_bracket(frames), args.repeats)
            slow = median_ms(lambda: bracket._merge_numpy(frames), max(3, args.repeats // 3))
            print(f"| {w}x{h} | {n} | {render:.1f} | {fast:.1f} | {slow:.1f} | {slow / fast:.1f}x |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
