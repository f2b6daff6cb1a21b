"""Run every gleam benchmark and write one markdown report (bench/RESULTS.md by default).

    python3 bench/run_all.py [--quick] [--out FILE] [--nodes-seconds 6] [--only NAME,...]

``--quick`` is a smoke run (fewer repeats, two presets, a 1-2 node sweep of 3 s, no 18 MP photo;
about 5 minutes on the 2-core build machine) and writes bench/out/RESULTS-quick.md, never the
committed bench/RESULTS.md unless ``--out`` says so. A section whose optional part is missing
(skylibs without the ``bench`` extra, the shared data) is skipped with a line, not failed.

Sections (NAME for --only in brackets):

- [presets]  the thesis's Table 6.2 next to ours for the six presets of Table 6.1 (bench_presets.py)
- [figure41] Figure 4.1's three curves as a table: transfer time at 64 kB/s, sampling time and
             composition time against samples per list (measured here with the library)
- [bytes]    bytes per sample on the wire, all framing included, against GLEAM's 16
- [relay]    relay throughput and latency against a bare ZeroMQ proxy (bench_relay.py)
- [nodes]    coverage and error against the number of nodes (1-6) under the 64 kB/s cap, each a
             real gleam-demo run (host + N node processes on loopback) of --nodes-seconds
- [collab]   alone vs collaborating for the ball and the figurine, 1-4 nodes, with a blind node,
             equal and unequal gains; the mesh path's error by cause (bench_collab.py)
- [sampling] the sampling module's benchmark (bench_sampling.py)
- [compose]  the composition module's benchmark (bench_compose.py)
- [startup]  cold and warm start-up of the programs (bench_startup.py)
- [skylibs]  one mirror-ball photo to cube faces, gleam vs skylibs (bench_skylibs.py; the bench extra)
- [memory]   peak RSS of a node, a node with peers, the host with 32 nodes, one-shots (bench_memory.py)
- [forward]  the two list encodings' bytes per sample and map quality, the host's --forward all
             against select for 1-8 nodes, host CPU per list (bench_bytes.py)

The module benchmarks run as separate processes (their own tables are copied in verbatim); a
benchmark that is missing or fails is reported in its section and makes the exit code 1.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# One core per process, as on a phone's threads (and fair to the N node processes of the sweep, which
# inherit this); set before numpy/numba start their thread pools.
for _name in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

BENCH = ROOT / "bench"
SECTIONS = (
    "presets",
    "figure41",
    "bytes",
    "relay",
    "nodes",
    "collab",
    "sampling",
    "compose",
    "startup",
    "skylibs",
    "memory",
    "forward",
    "photos",
)
QUICK_MINUTES = "about 5 minutes"  # measured: `time python3 bench/run_all.py --quick` (314 s)
GLEAM_BYTES_PER_SAMPLE = 16  # Unity CubemapFace (4) + two float32 face coordinates (8) + Color32 (4)
THESIS_BANDWIDTH_BYTES_PER_S = 64_000.0
SCRIPT_TIMEOUT_S = 900.0
FULL_OUT = BENCH / "RESULTS.md"
QUICK_OUT = BENCH / "out" / "RESULTS-quick.md"  # bench/out/ is git-ignored


def resolve_defaults(args: argparse.Namespace) -> argparse.Namespace:
    """Fill the flags left unset: a --quick run is short and never overwrites the committed report."""
    if args.out is None:
        args.out = QUICK_OUT if args.quick else FULL_OUT
    if args.nodes_seconds is None:
        args.nodes_seconds = 3.0 if args.quick else 6.0
    if args.max_nodes is None:
        args.max_nodes = 2 if args.quick else 6
    return args


def skip_reason(section: str) -> str | None:
    """Why an optional section cannot run here (None: it can)."""
    import importlib.util

    if section == "skylibs":
        if importlib.util.find_spec("envmap") is None:
            return 'skylibs is not installed (`python3 -m pip install -e ".[bench]"`)'
        sys.path.insert(0, str(BENCH))
        import mirror_ball_crops

        if mirror_ball_crops.find_shared_data() is None:
            return "no shared data folder (../shared/data) with the light probes"
    if section == "photos":
        sys.path.insert(0, str(BENCH))
        import mirror_ball_crops

        data = mirror_ball_crops.find_shared_data()
        if data is None or not (data / "ball_photos" / "circles.json").is_file():
            return "no shared data folder (../shared/data) with ball_photos/"
    return None


def run_script(name: str, args: list[str]) -> tuple[bool, str]:
    """(ok, markdown) of bench/NAME run as a separate process."""
    path = BENCH / name
    if not path.is_file():
        return False, f"_{name} is not in bench/ (not run)._\n"
    t0 = time.perf_counter()
    try:
        done = subprocess.run(
            [sys.executable, str(path), *args], cwd=ROOT, capture_output=True, text=True, timeout=SCRIPT_TIMEOUT_S
        )
    except subprocess.TimeoutExpired:
        return False, f"_{name} did not finish within {SCRIPT_TIMEOUT_S:.0f} s._\n"
    took = time.perf_counter() - t0
    cmd = f"`python3 bench/{name}{' ' + ' '.join(args) if args else ''}` ({took:.0f} s)"
    if done.returncode != 0:
        tail = "\n".join(done.stderr.strip().splitlines()[-8:])
        return False, f"_{cmd} failed with exit code {done.returncode}:_\n\n```\n{tail}\n```\n"
    return True, f"{cmd}:\n\n{done.stdout.strip()}\n"


def _median_ms(fn, repeats: int) -> tuple[float, float]:
    fn()  # warm: first-call costs (caches, page faults) are not what the curve is about
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times), (statistics.stdev(times) if len(times) > 1 else 0.0)


def figure_4_1(quick: bool) -> str:
    """Transfer, sampling and composition time against samples per list (thesis Figure 4.1 a-c)."""
    import numpy as np

    from gleam_node.mapping import compose
    from gleam_node.outputs import metrics
    from gleam_node.sampling.frame import sample_frame
    from gleam_node.synthetic import SyntheticCamera, SyntheticConfig
    from gleam_node.pose.target import synthetic_target
    from gleam_node.pose.tracking import estimate_pose
    from protocol import list_wire_bytes

    compose.warm_up()
    camera = SyntheticCamera(SyntheticConfig.from_options("width=1280,height=720,ldr=0,azimuth=30"))
    frame = camera.frame_at(0.0)
    target = synthetic_target()
    intrinsics = camera.default_intrinsics()
    pose = estimate_pose(frame, target, intrinsics)
    if not pose.ok:
        return f"_pose estimation failed on the synthetic frame ({pose.reason}); no curves._\n"
    full = sample_frame(frame, pose, target, intrinsics, order="centre")
    counts = [100, 400, 800, 2000, 4000, 8000, 16000]
    counts = [n for n in counts if n <= full.directions.shape[0]]
    repeats = 5 if quick else 20
    lines = [
        f"1280×720 synthetic frame, chrome sphere, {full.directions.shape[0]} samples available at skip 0; "
        f"medians of {repeats} runs on one core. Transfer = exact wire bytes of one list at 64 kB/s "
        f"(what the bandwidth cap allows; the thesis measured 0.25 ms per sample, i.e. 16 B at 64 kB/s). "
        f"Composition at 64² per face, IDW radius 2.",
        "",
        "| samples per list | transfer @64 kB/s ms (gleam) | transfer @64 kB/s ms (GLEAM 16 B) | sampling ms | composition ms "
        "| coverage per list, centre-out (thesis) | coverage per list, spread |",
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for n in counts:
        wire = list_wire_bytes(n, node_id="node-0", target_id="synthetic-ball")
        sampling_ms, _ = _median_ms(lambda: sample_frame(frame, pose, target, intrinsics, max_samples=n), repeats)
        directions = np.ascontiguousarray(full.directions[:n])
        radiance = np.ascontiguousarray(full.radiance[:n])
        compose_ms, _ = _median_ms(
            lambda: compose.compose_cubemap(directions, radiance, face_size=64, radius_texels=2, mode="thesis"), repeats
        )
        # Coverage (sphere within 5° of a sample) of one list in either order (coverage-4's skip 2).
        centre = sample_frame(frame, pose, target, intrinsics, skip_pixels=2, max_samples=n, order="centre")
        spread = sample_frame(frame, pose, target, intrinsics, max_samples=n, order="spread", seed=1)
        lines.append(
            f"| {n} | {wire / THESIS_BANDWIDTH_BYTES_PER_S * 1e3:.1f} | "
            f"{n * GLEAM_BYTES_PER_SAMPLE / THESIS_BANDWIDTH_BYTES_PER_S * 1e3:.1f} | "
            f"{sampling_ms:.2f} | {compose_ms:.2f} | {metrics.coverage(centre.directions):.3f} | "
            f"{metrics.coverage(spread.directions):.3f} |"
        )
    camera.close()
    return "\n".join(lines) + "\n"


def bytes_per_sample() -> str:
    """Measured wire bytes of real encoded lists (all ZMTP framing) per sample, against GLEAM's 16."""
    import numpy as np

    from protocol import BYTES_PER_SAMPLE, SampleList, encode_message, encode_samples, list_wire_bytes

    rng = np.random.default_rng(0)
    lines = [
        f"Sample block: {BYTES_PER_SAMPLE} B/sample (oct16 direction + RGB9E5). Wire = topic and body "
        "frames plus ZMTP frame headers, node id `node-0`, target `synthetic-ball`.",
        "",
        "| samples per list | encoded frames B | wire B (exact) | B/sample | with solid-angle runs and a 2-peer "
        "gain report, B/sample | GLEAM B/sample | saving |",
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for n in (100, 400, 800, 2000, 4000):
        d = rng.normal(size=(n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        block = encode_samples(d.astype(np.float32), rng.uniform(0, 4, size=(n, 3)).astype(np.float32))
        msg = SampleList(
            node_id="node-0",
            target_id="synthetic-ball",
            sequence=1,
            capture_time_ms=1_700_000_000_000,
            max_age_ms=500,
            viewpoint=(0.1, 0.2, 0.3),
            view_direction=(0.0, 0.0, 1.0),
            count=n,
            block=block,
        )
        frames = sum(len(f) for f in encode_message(msg))
        wire = list_wire_bytes(n, node_id="node-0", target_id="synthetic-ball")
        full = list_wire_bytes(
            n, node_id="node-0", target_id="synthetic-ball", solid_angle_runs=16, gain_peers=("node-1", "node-2")
        )  # what a node sends (gleam_node.sample_lists)
        lines.append(
            f"| {n} | {frames} | {wire} | {wire / n:.2f} | {full / n:.2f} | {GLEAM_BYTES_PER_SAMPLE} | "
            f"{GLEAM_BYTES_PER_SAMPLE / (full / n):.2f}× |"
        )
    return "\n".join(lines) + "\n"


def nodes_sweep(seconds: float, max_nodes: int, policy: str) -> str:
    """Coverage and error against the number of collaborating nodes, each a real gleam-demo run."""
    from gleam_demo.demo import DemoConfig, DemoError, run_demo

    lines = [
        f"Each row is a `gleam-demo` run (a host and N `gleam-node` processes on loopback, synthetic cameras "
        f"360/N degrees apart, policy {policy}, 64 kB/s per node up and down) of {seconds:.0f} s once all "
        f"nodes are up; figures are means over the nodes (coverage min in brackets). This machine has "
        f"{os.cpu_count()} cores for all N processes, so achieved update intervals grow with N.",
        "",
        "| nodes | coverage | PSNR(log) dB | dominant light err ° | SH9 err | samples in map | update interval ms | uplink B/s |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    with tempfile.TemporaryDirectory(prefix="gleam-bench-nodes-") as tmp:
        for n in range(1, max_nodes + 1):
            config = DemoConfig(
                out_dir=Path(tmp) / f"n{n}",
                nodes=n,
                policy=policy,
                bandwidth="64kB/s",
                run_time_s=seconds,
                include_single=False,
                log_level="WARNING",
            )
            try:
                report = run_demo(config)
            except DemoError as exc:
                lines.append(f"| {n} | failed: {exc} | | | | | | |")
                continue
            entries = list(report["nodes"].values())

            def mean(key, entries=entries):
                values = [e[key] for e in entries if e.get(key) is not None]
                return statistics.fmean(values) if values else float("nan")

            intervals = [
                e["update_interval_ms"]["mean"]
                for e in entries
                if isinstance(e.get("update_interval_ms"), dict) and e["update_interval_ms"].get("mean")
            ]
            coverages = [e["coverage"] for e in entries if e.get("coverage") is not None]
            lines.append(
                f"| {n} | {100 * mean('coverage'):.1f}% ({100 * min(coverages, default=float('nan')):.1f}%) | "
                f"{mean('psnr_log_db'):.1f} | {mean('dominant_light_error_deg'):.1f} | {100 * mean('sh9_error'):.0f}% | "
                f"{mean('map_samples'):.0f} | {statistics.fmean(intervals) if intervals else float('nan'):.0f} | "
                f"{mean('uplink_bytes_per_s'):.0f} |"
            )
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help=f"report file (default {FULL_OUT.relative_to(ROOT)}; with --quick {QUICK_OUT.relative_to(ROOT)})",
    )
    parser.add_argument(
        "--quick", action="store_true", help=f"a smoke run of {QUICK_MINUTES} on 2 cores (fewer repeats and cases)"
    )
    parser.add_argument(
        "--nodes-seconds", type=float, default=None, help="run time per node count (default 6; quick 3)"
    )
    parser.add_argument(
        "--max-nodes", type=int, default=None, help="largest node count of the sweep (default 6; quick 2)"
    )
    parser.add_argument("--policy", default="coverage-4", help="policy of the node-count sweep")
    parser.add_argument("--only", default=",".join(SECTIONS), help=f"comma-separated subset of {','.join(SECTIONS)}")
    args = parser.parse_args(argv)
    resolve_defaults(args)
    wanted = [s.strip() for s in args.only.split(",") if s.strip()]
    unknown = sorted(set(wanted) - set(SECTIONS))
    if unknown:
        print(f"run_all: unknown section(s) {', '.join(unknown)}; known: {', '.join(SECTIONS)}", file=sys.stderr)
        return 2
    # Each script's own way of running shorter (they differ in flags).
    quick_args = {
        "bench_presets.py": ["--quick", "--presets", "coverage-4,freshness-6"],
        "bench_relay.py": ["--duration-s", "1", "--latency-duration-s", "1", "--nodes", "2", "8"],
        "bench_sampling.py": ["--frames", "5"],
        "bench_compose.py": ["--quick"],
        "bench_startup.py": ["--repeats", "2"],
        "bench_skylibs.py": ["--sizes", "256", "--repeats", "3", "--cli-repeats", "1"],
        "bench_collab.py": ["--quick"],
        "bench_memory.py": ["--quick"],
        "bench_bytes.py": ["--quick"],
        "bench_photos.py": ["--repeats", "1", "--only", "finder,merge"],
    }

    full_args = {"bench_memory.py": ["--no-search"]}  # the 18 MP photo's ball search alone takes minutes

    def script(name: str):
        return lambda: run_script(name, quick_args[name] if args.quick else full_args.get(name, []))

    import numba
    import numpy
    import zmq

    started = time.perf_counter()
    header = [
        "# gleam benchmark results",
        "",
        f"Written by `python3 bench/run_all.py{' --quick' if args.quick else ''}` on "
        f"{datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC: {platform.machine()}, "
        f"{os.cpu_count()} cores, Python {platform.python_version()}, numpy {numpy.__version__}, "
        f"numba {numba.__version__}, libzmq {zmq.zmq_version()}. The thesis's figures are from an Nvidia "
        f"Shield K1 tablet (Unity, C#); ours are from this machine, so compare shapes and ratios, not "
        f"absolute times.",
        "",
    ]
    titles = {
        "presets": "Table 6.2: execution time per preset, thesis vs gleam",
        "figure41": "Figure 4.1: time against samples per list",
        "bytes": "Bytes per sample on the wire",
        "relay": "Relay throughput: gleam-host vs a bare ZeroMQ proxy",
        "nodes": "Coverage and error against the number of nodes (64 kB/s cap)",
        "collab": "Collaboration only helps: alone vs collaborating, ball and figurine",
        "sampling": "Sampling module (marker detection + sampling per frame)",
        "compose": "Composition module",
        "startup": "Start-up: cold and warm",
        "skylibs": "One mirror-ball photo to 64² cube faces: gleam vs skylibs",
        "memory": "Memory: peak RSS against the imports alone",
        "forward": "More light per byte: list encodings and relay modes",
        "photos": "Real chrome-ball photos: the finder, the one-shot, the bracket merge",
    }
    runners = {
        "presets": script("bench_presets.py"),
        "figure41": lambda: (True, figure_4_1(args.quick)),
        "bytes": lambda: (True, bytes_per_sample()),
        "relay": script("bench_relay.py"),
        "nodes": lambda: (True, nodes_sweep(args.nodes_seconds, args.max_nodes, args.policy)),
        "collab": script("bench_collab.py"),
        "sampling": script("bench_sampling.py"),
        "compose": script("bench_compose.py"),
        "startup": script("bench_startup.py"),
        "skylibs": script("bench_skylibs.py"),
        "memory": script("bench_memory.py"),
        "forward": script("bench_bytes.py"),
        "photos": script("bench_photos.py"),
    }
    body: list[str] = []
    failures = []
    for name in SECTIONS:
        if name not in wanted:
            continue
        skipped = skip_reason(name)
        if skipped is not None:
            print(f"run_all: {name} skipped: {skipped}", file=sys.stderr, flush=True)
            body += [f"## {titles[name]}", "", f"_Skipped: {skipped}._", ""]
            continue
        print(f"run_all: {name} ...", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        try:
            ok, text = runners[name]()
        except Exception as exc:  # noqa: BLE001 - one broken section must not lose the others
            ok, text = False, f"_failed: {type(exc).__name__}: {exc}_\n"
        print(
            f"run_all: {name} {'done' if ok else 'FAILED'} in {time.perf_counter() - t0:.0f} s",
            file=sys.stderr,
            flush=True,
        )
        if not ok:
            failures.append(name)
        body += [f"## {titles[name]}", "", text.rstrip(), ""]
    footer = [f"_Total {time.perf_counter() - started:.0f} s._"]
    if failures:
        footer.insert(0, f"**Failed sections: {', '.join(failures)}.**")
    text = "\n".join(header + body + footer) + "\n"
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(args.out.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, args.out)
    print(text)
    print(f"run_all: wrote {args.out}", file=sys.stderr)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
