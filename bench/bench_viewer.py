"""What serving the viewer costs the node's update loop (gleam-node run --serve), coverage-4 preset.

    python3 bench/bench_viewer.py [--updates 150] [--trials 2] [--preset coverage-4]

A standalone node runs in this process (synthetic camera 640x480 rendered on demand, writing its
outputs every second like a deployed node) for ``--updates`` updates, in turn without the viewer
server, with the server and no client, and with the server and one /ws client (a separate process
reading every map, like a renderer or the page), ``--trials`` rounds (each run in a fresh process,
the order of the three rotated every round) so that load from other processes and the order hit
all alike. Per run:

- update ms: the update's own time (capture → compose, UpdateRecord.times_ms["update_total"]),
  mean ± sd and median,
- interval ms: start-to-start interval achieved against the policy's target, and late updates
  (> 10 % past the slot),
- loop lag p99 ms: how late a 10 ms ticker on the node's event loop wakes (what the HostLink's
  heartbeats and socket I/O would wait),
- CPU ms per update: the process's CPU time (all threads, the map encoding included) per update,
- maps streamed: maps the client received; encode ms / map: the worker thread's wall time per map;
  on the loop µs / map: the server's own time on the event loop per map (the runtime's listener
  call and the two WebSocket sends, including any wait for the socket to drain).

Baseline in the same run: the node without serving. Prints one markdown table and the costs
(medians over the trials, robust to a trial disturbed by other load on the machine).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

for _name in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from gleam_node.config import NodeConfig  # noqa: E402
from gleam_node.policy import get_policy  # noqa: E402
from gleam_node.runtime import NodeRuntime  # noqa: E402
from gleam_node.viewer.server import ViewerServer  # noqa: E402

CAMERA = "synthetic:azimuth=30,fps=0"
WARMUP_UPDATES = 5
LATE_FRACTION = 0.10
TICK_S = 0.010

# A /ws reader in its own process: counts maps (header + payload pairs) until the server closes.
CLIENT = r"""
import asyncio, json, sys, aiohttp
async def main(url):
    maps = 0
    async with aiohttp.ClientSession() as http:
        async with http.ws_connect(url, max_msg_size=0) as ws:
            print("connected", flush=True)
            async for msg in ws:
                if msg.type == aiohttp.WSMsgType.BINARY:
                    maps += 1
    print(json.dumps({"maps": maps}), flush=True)
asyncio.run(main(sys.argv[1]))
"""


def _p(values: list[float], q: float) -> float:
    values = sorted(values)
    return values[min(len(values) - 1, int(q / 100.0 * len(values)))] if values else float("nan")


async def _ticker(lags_ms: list[float], stop: asyncio.Event) -> None:
    loop = asyncio.get_running_loop()
    while not stop.is_set():
        t0 = loop.time()
        await asyncio.sleep(TICK_S)
        lags_ms.append((loop.time() - t0 - TICK_S) * 1e3)


MODES = ("baseline (no server)", "server, no client", "server + 1 client")


async def _run(preset: str, updates: int, mode: int, out_dir: pathlib.Path) -> dict:
    policy = get_policy(preset)
    records = []  # (trigger, started_s, update_total ms): the records themselves hold the faces
    config = NodeConfig(
        camera=CAMERA,
        node_id="bench",
        policy=policy,
        out_dir=out_dir,
        frames=updates + WARMUP_UPDATES,
        quality=False,
        status_interval_s=3600,
    )
    runtime = NodeRuntime(
        config, on_update=lambda r: records.append((r.trigger, r.started_s, r.times_ms.get("update_total")))
    )
    server = client = None
    if mode >= 1:
        server = ViewerServer(runtime, "127.0.0.1", 0)
        await server.start()
    if mode == 2:
        client = subprocess.Popen(
            [sys.executable, "-c", CLIENT, server.url.replace("http", "ws", 1) + "ws"],
            stdout=subprocess.PIPE,
            text=True,
        )
        line = await asyncio.to_thread(client.stdout.readline)
        assert line.strip() == "connected", line
    lags: list[float] = []
    stop = asyncio.Event()
    ticker = asyncio.create_task(_ticker(lags, stop))
    cpu0 = wall0 = None

    def on_update(rec) -> None:
        nonlocal cpu0, wall0
        if len(records) == WARMUP_UPDATES:
            cpu0, wall0 = time.process_time(), time.perf_counter()
            lags.clear()

    runtime.map_listeners.insert(0, on_update)
    try:
        code = await runtime.run()
    finally:
        stop.set()
        await ticker
        cpu1 = time.process_time()
        if server is not None:
            await server.stop()
    assert code == 0, f"node exited {code}"
    maps = None
    if client is not None:
        out, _ = await asyncio.to_thread(client.communicate, timeout=30)
        maps = json.loads(out.strip().splitlines()[-1])["maps"]
    measured = [r for r in records[WARMUP_UPDATES:] if r[0] == "own"]
    totals = [r[2] for r in measured]
    starts = [r[1] for r in measured]
    intervals = [(b - a) * 1e3 for a, b in zip(starts, starts[1:])]
    target = policy.update_interval_ms
    return {
        "mode": mode,
        "update_ms": statistics.fmean(totals),
        "update_sd": statistics.stdev(totals),
        "update_median_ms": statistics.median(totals),
        "interval_ms": statistics.fmean(intervals),
        "interval_sd": statistics.stdev(intervals),
        "late": sum(1 for i in intervals if i > target * (1 + LATE_FRACTION)),
        "lag_p99_ms": _p(lags, 99),
        "cpu_ms_per_update": (cpu1 - cpu0) * 1e3 / max(1, len(measured)),
        "maps": maps,
        "updates": len(measured),
        "encode_ms": None
        if server is None or not server.maps_encoded
        else server.encode_ms_total / server.maps_encoded,
        "loop_us_per_map": None
        if server is None or not server.maps_seen
        else 1e3 * server.loop_ms_total / server.maps_seen,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--updates", type=int, default=150)
    ap.add_argument("--trials", type=int, default=2)
    ap.add_argument("--preset", default="coverage-4")
    ap.add_argument("--one", type=int, choices=range(len(MODES)), help=argparse.SUPPRESS)  # one run, JSON out
    ap.add_argument("--out", type=pathlib.Path, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one is not None:
        from gleam_node.mapping import compose

        compose.warm_up()
        print(json.dumps(asyncio.run(_run(args.preset, args.updates, args.one, args.out))), flush=True)
        return 0
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for trial in range(args.trials):
            for k in range(len(MODES)):
                mode = (k + trial) % len(MODES)
                out = subprocess.run(
                    [
                        sys.executable,
                        __file__,
                        "--one",
                        str(mode),
                        "--updates",
                        str(args.updates),
                        "--preset",
                        args.preset,
                        "--out",
                        str(pathlib.Path(tmp) / f"{trial}-{mode}"),
                    ],
                    check=True,
                    capture_output=True,
                    text=True,
                ).stdout
                r = json.loads(out.strip().splitlines()[-1])
                r["trial"] = trial + 1
                runs.append(r)
                print(
                    f"# trial {trial + 1} {MODES[mode]}: update {r['update_ms']:.2f} ms, "
                    f"cpu {r['cpu_ms_per_update']:.2f} ms/update",
                    file=sys.stderr,
                    flush=True,
                )

    def agg(mode: int, key: str) -> float:
        return statistics.median(r[key] for r in runs if r["mode"] == mode)

    print(f"\n{args.preset}, {args.updates} updates x {args.trials} trials each, standalone node, synthetic 640x480\n")
    print(
        "| run | update ms (mean ± sd) | update ms median | interval ms (target "
        f"{get_policy(args.preset).update_interval_ms}) | late | loop lag p99 ms | CPU ms / update | maps streamed | encode ms / map | on the loop µs / map |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in sorted(runs, key=lambda r: (r["mode"], r["trial"])):
        enc = "-" if r["encode_ms"] is None else f"{r['encode_ms']:.2f}"
        on_loop = "-" if r.get("loop_us_per_map") is None else f"{r['loop_us_per_map']:.0f}"
        name = f"{MODES[r['mode']]} #{r['trial']}"
        print(
            f"| {name} | {r['update_ms']:.2f} ± {r['update_sd']:.2f} | {r['update_median_ms']:.2f} "
            f"| {r['interval_ms']:.1f} ± {r['interval_sd']:.1f} "
            f"| {r['late']} | {r['lag_p99_ms']:.2f} | {r['cpu_ms_per_update']:.2f} | "
            f"{'-' if r['maps'] is None else r['maps']} | {enc} | {on_loop} |"
        )
    base, cpu_base = agg(0, "update_median_ms"), agg(0, "cpu_ms_per_update")
    print("\ncost against the baseline (medians over trials):")
    for mode in (1, 2):
        upd, cpu = agg(mode, "update_median_ms"), agg(mode, "cpu_ms_per_update")
        print(
            f"- {MODES[mode]}: update time {100 * (upd - base) / base:+.1f} % ({base:.2f} -> {upd:.2f} ms), "
            f"CPU per update {100 * (cpu - cpu_base) / cpu_base:+.1f} % ({cpu_base:.2f} -> {cpu:.2f} ms), "
            f"interval {agg(0, 'interval_ms'):.1f} -> {agg(mode, 'interval_ms'):.1f} ms, "
            f"loop lag p99 {agg(0, 'lag_p99_ms'):.2f} -> {agg(mode, 'lag_p99_ms'):.2f} ms"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
