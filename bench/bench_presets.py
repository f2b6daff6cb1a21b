"""The thesis's Table 6.2 for the six presets of Table 6.1, next to the thesis's Shield K1 numbers.

    python3 bench/bench_presets.py [--updates 100] [--quick] [--presets NAME,...] [--bandwidth 64kB/s]
                                   [--mode both|thesis|gleam]

``--mode thesis`` runs each preset with the thesis's pipeline (``Policy.thesis()``: centre-out lists,
own map from the sent lists, IDW + nearest-neighbour fill), which is what Table 6.2 measured;
``gleam`` runs gleam's default pipeline (whole-frame own map, spread lists, solid-angle texel
means), which does more work per update; ``both`` (the default) prints a row of each.

For each preset a real gleam-host and a peer gleam-node (separate processes, the same preset,
synthetic camera at azimuth 180°) run on loopback at the thesis's 64 kB/s; the measured node runs
in this process (synthetic camera at azimuth 0°, 960x540, writing its outputs like a deployed node)
and times ``--updates`` consecutive updates after it has joined and received from its peer:

- radiance sampling: ``sample_frame`` (ray-sphere reflection per pixel; pose estimation is a
  separate column, as Vuforia's tracking is not part of the thesis's table),
- network transfer: the node's own cost on its update path — encode the block, build the list,
  hand it to the HostLink (the thesis: "handled on a separate non-blocking thread"); the time the
  list then spends on the 64 kB/s wire is given too (wire bytes / cap),
- cubemap composition: IDW + nearest-neighbour fill of all samples within the policy's age,
- the achieved update interval (start to start) against the policy's target, and how many updates
  came later than 10 % past their slot.

Prints one markdown table. Baseline: the thesis's Table 6.2 (Nvidia Shield K1 tablet).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import pathlib
import signal
import statistics
import subprocess
import sys
import tempfile
import time

for _name in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from gleam_node.mapping import compose  # noqa: E402
from gleam_node.config import NodeConfig  # noqa: E402
from gleam_node.policy import PRESETS, get_policy  # noqa: E402
from gleam_node.runtime import NodeRuntime, UpdateRecord  # noqa: E402
from protocol.bandwidth import parse_rate  # noqa: E402

# Thesis Table 6.2 (Nvidia Shield K1): sampling, network transfer, composition; mean and sd in ms.
THESIS_6_2 = {
    "resolution-1": ((28.71, 2.86), (1.31, 0.91), (127.86, 36.66)),
    "resolution-2": ((17.05, 2.37), (1.29, 0.82), (115.2, 18.64)),
    "coverage-3": ((28.6, 2.49), (1.26, 0.84), (52.22, 4.86)),
    "coverage-4": ((7.04, 1.46), (0.77, 0.83), (40.12, 8.07)),
    "freshness-5": ((7.03, 1.48), (0.66, 0.59), (23.29, 1.70)),
    "freshness-6": ((3.99, 1.39), (0.58, 0.69), (13.77, 1.65)),
}
CAMERA = "synthetic:azimuth={az},elevation=30,distance_m=0.3,width=960,height=540,fps=0"
WARMUP_UPDATES = 3
LATE_FRACTION = 0.10


def _wait_file(path: pathlib.Path, timeout_s: float, proc: subprocess.Popen) -> str:
    deadline = time.monotonic() + timeout_s
    while True:
        if path.exists() and path.read_text().strip():
            return path.read_text().strip()
        if proc.poll() is not None:
            raise RuntimeError(f"process exited ({proc.returncode}) before writing {path}")
        if time.monotonic() > deadline:
            raise RuntimeError(f"{path} not written within {timeout_s:.0f} s")
        time.sleep(0.05)


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=5)


def _ms(values: list[float]) -> str:
    if not values:
        return "–"
    sd = statistics.stdev(values) if len(values) > 1 else 0.0
    return f"{statistics.fmean(values):.2f} ± {sd:.2f}"


def measure(
    preset: str,
    *,
    endpoint: str,
    bandwidth_bytes_per_s: float,
    bandwidth_text: str,
    updates: int,
    workdir: pathlib.Path,
    thesis: bool = False,
) -> dict:
    policy = get_policy(preset).thesis() if thesis else get_policy(preset)
    peer_log = (workdir / f"peer-{preset}.err").open("w")
    peer = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "gleam_node.cli",
            "--camera",
            CAMERA.format(az=180),
            "--node-id",
            f"peer-{policy.name}",
            "--host",
            endpoint,
            "--policy",
            preset,
            "--bandwidth",
            bandwidth_text,
            "--seconds",
            "900",
            "--no-quality",
            "--log-level",
            "WARNING",
        ],
        stderr=peer_log,
        cwd=ROOT,
    )
    peer_log.close()
    records: list[UpdateRecord] = []
    skipped: list[int] = []  # skipped update slots before the timed updates, then at the end
    runtime: NodeRuntime | None = None

    def on_update(rec: UpdateRecord) -> None:
        if rec.trigger != "own":
            return  # recomposed on a peer's list between slots: not an update of the table
        link = runtime.link
        if not records and (
            rec.index <= WARMUP_UPDATES
            or not link.joined
            or not link.peers
            or runtime.stats()["samples"]["lists_received"] == 0
        ):
            return  # warm-up: until joined, a peer known and one of its lists received
        if not records:
            skipped.append(runtime.stats()["skipped_update_slots"])
        records.append(rec)
        if len(records) > updates:  # one extra: N intervals need N + 1 starts
            runtime.request_stop("bench done")

    config = NodeConfig(
        camera=CAMERA.format(az=0),
        node_id=f"bench-{policy.name}",
        policy=policy,
        host=endpoint,
        bandwidth_bytes_per_s=bandwidth_bytes_per_s,
        out_dir=workdir / preset,
        seconds=updates * policy.update_interval_s + 60.0,
        quality=False,
        status_interval_s=3600.0,
    )
    runtime = NodeRuntime(config, on_update=on_update)
    lag_ms: list[float] = []

    async def run_with_lag_probe() -> int:
        # The machine's own scheduling noise: how late a 5 ms timer fires on the node's loop.
        loop = asyncio.get_running_loop()

        async def probe() -> None:
            while True:
                t = loop.time()
                await asyncio.sleep(0.005)
                if records:
                    lag_ms.append((loop.time() - t - 0.005) * 1e3)

        task = asyncio.create_task(probe())
        try:
            return await runtime.run()
        finally:
            task.cancel()

    try:
        code = asyncio.run(run_with_lag_probe())
    finally:
        _stop(peer)
    if code != 0 or len(records) <= updates:
        raise RuntimeError(f"{preset}: run ended early (exit {code}, {len(records)} updates)")
    recs = records[: updates + 1]
    intervals = [(b.started_s - a.started_s) * 1e3 for a, b in zip(recs, recs[1:])]
    timed = recs[:updates]
    stats = runtime.stats()
    skipped.append(stats["skipped_update_slots"])
    sent = [r.sent for r in timed if r.sent]
    list_bytes = stats["scheduler"]["list_bytes"]
    return {
        "preset": preset,
        "sampling": [r.times_ms["sampling"] for r in timed if "sampling" in r.times_ms],
        "pose": [r.times_ms["pose"] for r in timed if "pose" in r.times_ms],
        "network": [r.times_ms["network"] for r in timed if "network" in r.times_ms],
        "composition": [r.times_ms["composition"] for r in timed if "composition" in r.times_ms],
        "composed": [r.composed_samples for r in timed],
        "intervals": intervals,
        "late": sum(1 for iv in intervals if iv > (1 + LATE_FRACTION) * policy.update_interval_ms),
        "skipped": skipped[-1] - skipped[0],
        "update_total": [r.times_ms["update_total"] for r in timed],
        "lag_ms": sorted(lag_ms),
        "sent_per_list": statistics.fmean(sent) if sent else 0.0,
        "wire_ms": list_bytes / bandwidth_bytes_per_s * 1e3 if bandwidth_bytes_per_s else 0.0,
        "uplink_bytes_per_s": stats["link"]["uplink_bytes_per_s"],
        "dropped": stats["link"]["transport"]["dropped_for_bandwidth"],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--updates", type=int, default=100, help="timed updates per preset (default 100)")
    ap.add_argument("--quick", action="store_true", help="20 updates per preset (a smoke run)")
    ap.add_argument("--presets", default=",".join(PRESETS), help="comma-separated preset names")
    ap.add_argument("--bandwidth", default="64kB/s", help="link cap of every node and of the host's downlinks")
    ap.add_argument(
        "--mode",
        choices=("both", "thesis", "gleam"),
        default="both",
        help="the thesis's pipeline, gleam's default one, or a row of each (default)",
    )
    args = ap.parse_args(argv)
    modes = {"both": (True, False), "thesis": (True,), "gleam": (False,)}[args.mode]
    updates = 20 if args.quick else args.updates
    presets = [p.strip() for p in args.presets.split(",") if p.strip()]
    for p in presets:
        get_policy(p)
    cap = parse_rate(args.bandwidth)
    compose.warm_up()
    results = []
    with tempfile.TemporaryDirectory(prefix="gleam-bench-presets-") as tmp:
        workdir = pathlib.Path(tmp)
        ready = workdir / "host.ready"
        host_log = (workdir / "host.err").open("w")
        host = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "gleam_host",
                "--bind",
                "tcp://127.0.0.1:*",
                "--ready-file",
                str(ready),
                "--downlink-bandwidth",
                args.bandwidth,
                "--stats-interval-s",
                "0",
                "--log-level",
                "WARNING",
                "--stats-file",
                str(workdir / "host-stats.json"),
            ],
            stdout=subprocess.DEVNULL,
            stderr=host_log,
            cwd=ROOT,
            text=True,
        )
        host_log.close()
        try:
            endpoint = _wait_file(ready, 20, host)
            for p in presets:
                for thesis in modes:
                    print(
                        f"bench_presets: {p}{' (thesis pipeline)' if thesis else ''} ({updates} updates)...",
                        file=sys.stderr,
                        flush=True,
                    )
                    result = measure(
                        p,
                        endpoint=endpoint,
                        bandwidth_bytes_per_s=cap,
                        bandwidth_text=args.bandwidth,
                        updates=updates,
                        workdir=workdir,
                        thesis=thesis,
                    )
                    result["thesis"] = thesis
                    results.append(result)
        finally:
            _stop(host)
            try:
                host_stats = (workdir / "host-stats.json").read_text()
            except OSError:
                host_stats = ""
    try:
        relay = json.loads(host_stats)
        host_drops = sum(n.get("dropped_lists_for_node", 0) for n in relay.get("nodes", {}).values())
    except (ValueError, IndexError):
        host_drops = None

    print(
        f"Table 6.2 per preset, {updates} updates each, one peer, {args.bandwidth} on loopback "
        f"(mean ± sd, ms; thesis = Nvidia Shield K1). Sampling at 960x540 (synthetic), one core per process.\n"
    )
    print(
        "| policy | samples sent / list | radiance sampling | thesis | network transfer | thesis "
        "| on the wire | cubemap composition (samples) | thesis | pose | whole update | update interval (target) | max | late / skipped "
        "| loop lag max |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    all_met = True
    for r in results:
        pol = get_policy(r["preset"])
        th = THESIS_6_2[r["preset"]]
        mean_iv = statistics.fmean(r["intervals"])
        # Met: the achieved interval is the target on average (within 2 %) and at most 1 % of the
        # slots were missed; single late starts (machine stalls, see the loop lag) are counted apart.
        met = mean_iv <= 1.02 * pol.update_interval_ms and r["skipped"] <= 0.01 * len(r["intervals"])
        all_met &= met
        label = f"{r['preset']} (thesis pipeline)" if r.get("thesis") else r["preset"]
        print(
            f"| {label} | {r['sent_per_list']:.0f} / {pol.samples_per_list} | {_ms(r['sampling'])} "
            f"| {th[0][0]} ± {th[0][1]} | {_ms(r['network'])} | {th[1][0]} ± {th[1][1]} | {r['wire_ms']:.0f} "
            f"| {_ms(r['composition'])} ({statistics.fmean(r['composed']):.0f}) | {th[2][0]} ± {th[2][1]} "
            f"| {_ms(r['pose'])} | {_ms(r['update_total'])} "
            f"| {_ms(r['intervals'])} ({pol.update_interval_ms}) {'✓' if met else '✗'} "
            f"| {max(r['intervals']):.0f} | {r['late']} / {r['skipped']} "
            f"| {r['lag_ms'][-1] if r['lag_ms'] else float('nan'):.0f} |"
        )
    print()
    print(
        f"Uplink per node (bytes/s, cap {cap:.0f}): "
        + ", ".join(f"{r['preset']} {r['uplink_bytes_per_s']:.0f}" for r in results)
        + f". Lists dropped for bandwidth: {sum(r['dropped'] for r in results)} at the nodes, "
        f"{host_drops if host_drops is not None else '?'} at the host. "
        f"'late' = intervals more than {LATE_FRACTION:.0%} over target (the next update catches up); "
        f"'skipped' = update slots missed; 'loop lag max' = the latest a 5 ms timer fired on the node's "
        f"event loop during the run (scheduling noise of this machine, which late starts follow); "
        f"'whole update' = capture + pose + sampling + network + composition. "
        f"Every preset meets its update interval: {'yes' if all_met else 'NO'}."
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
