"""Benchmark: peer-gain correction per composition (gleam_node.mapping.gains) vs peers.

A node with 100 k own samples and P peers of 8 k samples each. Compares, in the same run: the old
way (every peer estimated every compose, our texel means recomputed per peer), every peer
re-estimated with our texel means computed once (each peer sent a new list), and no peer changed
(stored gains applied). Single thread.

    python3 bench/bench_gains.py [--repeats 15]

Prints a markdown table of medians in ms per ``correct()``.
"""

from __future__ import annotations

import argparse
import os
import sys

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402

from gleam_node.mapping.gains import PeerGains, estimate_gain  # noqa: E402
from gleam_node.mapping.store import SampleStore  # noqa: E402
from timing import median_ms  # noqa: E402 - bench/timing.py

OWN_SAMPLES = 100_000
PEER_SAMPLES = 8_000
PEERS = (1, 3, 8)


def _samples(rng, n, gain):
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d.astype(np.float32), ((0.2 + np.abs(d)) * gain).astype(np.float32)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=15)
    args = p.parse_args(argv)
    rng = np.random.default_rng(1)
    print(
        "| peers | old: every peer, own means per peer (ms) | every peer new, own means once (ms) | no peer changed (ms) |"
    )
    print("|---:|---:|---:|---:|")
    for n_peers in PEERS:
        store = SampleStore(max_total_samples=1_000_000)
        store.add("me", 1, 0.0, np.zeros(3), *_samples(rng, OWN_SAMPLES, 1.0))
        for k in range(n_peers):
            store.add(f"peer-{k}", 1, 0.0, np.zeros(3), *_samples(rng, PEER_SAMPLES, 0.5 + k))
        sel = store.select(0.0, 1_000_000, 1000)
        sl, start = {}, 0
        for node in sorted(sel.per_node_samples):
            sl[node] = slice(start, start + sel.per_node_samples[node])
            start += sel.per_node_samples[node]
        d, rad = sel.directions, sel.radiance

        def old():
            for node, s in sl.items():
                if node != "me":
                    estimate_gain(d[sl["me"]], rad[sl["me"]], d[s], rad[s])

        pg = PeerGains("me")
        present = set(sel.per_node_samples)
        counter = iter(range(10**9))

        def all_new():
            v = next(counter)
            pg.correct(sel, present=present, versions={n: (v, 0.0) for n in present})

        same = {n: (0, 0.0) for n in present}
        pg.correct(sel, present=present, versions=same)

        def unchanged():
            pg.correct(sel, present=present, versions=same)

        print(
            f"| {n_peers} | {median_ms(old, args.repeats):.1f} | {median_ms(all_new, args.repeats):.1f} "
            f"| {median_ms(unchanged, args.repeats):.1f} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
