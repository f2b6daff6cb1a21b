"""Memory benchmark: the peak resident memory (RSS) of gleam's programs as a user runs them, next to
what their imports alone take, measured in the same run.

    python3 bench/bench_memory.py [--quick] [--no-search] [--seconds 12] [--root PATH]

Rows (each its own process; peak = the kernel's high-water mark of the process: ``ru_maxrss`` from
wait4 in a small launcher process, or ``VmHWM``):

- baselines: ``python -c "import numpy, cv2"``; a node's imports and kernels alone (the modules a
  standalone synthetic node run ends up with, imported fresh, its numba kernels loaded, no frame);
  a one-shot's imports alone (the same for a ``--once`` photo run: the numpy kernels, no numba);
- a standalone node at 1080p (``--camera synthetic:width=1920,height=1080``, coverage-4);
- the same node with three peers (a host and three 320x240 synthetic nodes at 90, 180, 270 deg);
- the host with 32 nodes (simulated in this process, as bench_relay.py does: coverage-4's 800-sample
  lists at 5 lists/s each, every list relayed to the 31 others);
- one-shots ``gleam-node run --camera PHOTO --ball auto --once`` of synthetic chrome-ball photos at
  1 and 2 MP (gleam_node.photo.ballphoto; JPEG with EXIF) and, unless --quick, of the real 18 MP photo
  ../shared/data/ball_photos/bgl_backyard_1-800s_full.jpg, with its hand-measured circle
  (``--ball X,Y,R``, circles.json) and with ``--ball auto`` (whether or not the search finds it).

The limits checked: a node adds at most 100 MB to its imports at 1080p; a one-shot stays under twice
the decoded photo (its float32 linear RGB frame, 12 bytes a pixel) plus its imports. Linux (reads
/proc and ru_maxrss in KiB). ``--root`` measures another checkout (e.g. an older main) the same way.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
REAL_18MP = "ball_photos/bgl_backyard_1-800s_full.jpg"
NODE_LIMIT_MB = 100.0


# Runs argv and prints its ru_maxrss (KiB) and exit code. Linux counts in a child's ru_maxrss the
# RSS of the process it was spawned from (the vfork'd parent's memory until exec), so the measured
# programs are spawned from this small launcher, never from the benchmark (hundreds of MB by then).
_LAUNCHER = (
    "import os, sys\n"
    "pid = os.posix_spawn(sys.argv[1], sys.argv[1:], os.environ,\n"
    "                     file_actions=[(os.POSIX_SPAWN_OPEN, 1, os.devnull, os.O_WRONLY, 0)])\n"
    "_, status, usage = os.wait4(pid, 0)\n"
    "print(usage.ru_maxrss, os.waitstatus_to_exitcode(status), flush=True)\n"
)


def _peak_of_wait(proc: subprocess.Popen) -> float:
    """Wait for a process started by ``Runner.spawn``; its peak RSS in MB (the launcher's report)."""
    out, _ = proc.communicate()
    maxrss_kib, code = out.split()
    proc.returncode = int(code)
    return int(maxrss_kib) / 1024.0


def _hwm_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    return math.nan


def _wait_file(path: Path, procs: list[subprocess.Popen], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        for p in procs:
            if p.poll() is not None:
                raise SystemExit(f"bench_memory: a process exited ({p.returncode}) while waiting for {what}")
        if time.monotonic() > deadline:
            raise SystemExit(f"bench_memory: timed out waiting for {what}")
        time.sleep(0.05)


class Runner:
    def __init__(self, root: Path, tmp: Path) -> None:
        self.root, self.tmp = root, tmp
        self.env = dict(os.environ, PYTHONPATH=str(root), PYTHONUNBUFFERED="1")
        self._n = 0

    def spawn(self, argv: list[str], name: str, *, measured: bool = True) -> subprocess.Popen:
        """``python ARGV`` (through the launcher when its peak is to be measured)."""
        self._n += 1
        launcher = [sys.executable, "-c", _LAUNCHER] if measured else []
        with open(self.tmp / f"{self._n:02d}-{name}.err", "wb") as err:
            return subprocess.Popen(
                [*launcher, sys.executable, *argv],
                cwd=self.root,
                env=self.env,
                stdout=subprocess.PIPE if measured else subprocess.DEVNULL,
                stderr=err,
                text=True,
            )

    def peak(self, argv: list[str], name: str, *, may_fail: bool = False) -> float | tuple[float, int]:
        """Peak RSS (MB) of ``python ARGV``; with ``may_fail``, (peak, exit code) whatever the code."""
        proc = self.spawn(argv, name)
        mb = _peak_of_wait(proc)
        if may_fail:
            return mb, proc.returncode
        if proc.returncode != 0:
            tail = (self.tmp / f"{self._n:02d}-{name}.err").read_text(errors="replace").strip().splitlines()[-3:]
            raise SystemExit(f"bench_memory: {name} exited {proc.returncode}: {' | '.join(tail)}")
        return mb

    def imports_of(self, argv: list[str], name: str) -> float:
        """Peak of a fresh process importing the modules that ``gleam-node ARGV`` ended with."""
        modules = self.tmp / f"{name}.modules.json"
        self.peak([str(Path(__file__).resolve()), "--child-modules", str(modules), *argv], f"{name}-run")
        return self.peak([str(Path(__file__).resolve()), "--child-import", str(modules)], f"{name}-imports")


def _child_modules(out: Path, argv: list[str]) -> int:
    """Child: run gleam-node ARGV in this process, then write the modules it imported."""
    from gleam_node.cli import main

    code = main(argv)
    out.write_text(json.dumps(sorted(sys.modules)), encoding="utf-8")
    return code


def _child_import(modules_file: Path) -> int:
    """Child: import those modules (and load the node's numba kernels if numba was among them)."""
    names = json.loads(modules_file.read_text(encoding="utf-8"))
    from gleam_node import fast_start

    if "numba" in names:
        fast_start.skip_numba_blas_probe()  # as the node's CLI does
    for name in names:
        if name == "__main__" or name.startswith("bench"):
            continue
        try:
            importlib.import_module(name)
        except Exception:  # noqa: BLE001 - e.g. a module only importable as __main__
            pass
    if "numba" in names:
        fast_start.warm_kernels()  # the kernels a run has loaded (a lazy dispatcher loads on first call)
    return 0


def _photo(path: Path, width: int, height: int, probe: Path | None) -> None:
    """A synthetic JPEG (EXIF: 28 mm equivalent) of a chrome ball in a cluttered St. Peter's (the
    procedural room without the shared data), as tests/integration/test_ball_photo.py makes them."""
    import numpy as np
    from PIL import Image

    from gleam_node.capture.exif import FULL_FRAME_DIAGONAL_MM, exif_bytes
    from gleam_node.capture.intrinsics import Intrinsics
    from gleam_node.photo import ballphoto

    if probe is not None:
        from gleam_node.mapping.envmaps import load_environment

        env = load_environment(probe, 128)
    else:
        from gleam_node.synthetic import SyntheticCamera, SyntheticConfig

        env = SyntheticCamera(SyntheticConfig(fps=0)).scene.ground_truth_cubemap(128)
    f = 28.0 * math.hypot(width, height) / FULL_FRAME_DIAGONAL_MM
    intr = Intrinsics(
        np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]]), np.zeros(5), width, height
    )
    scale = width / 1200.0  # the test's 1200x800 photo's ball (r 62 px at (840, 300)), scaled
    image, _, _ = ballphoto.ball_photo(
        ballphoto.camera_faces(env), intr, (840.0 * scale, 300.0 * scale, 62.0 * scale), reflectance=0.8, clutter_seed=7
    )
    exposure = 0.18 / float(np.median(image))
    Image.fromarray(ballphoto.to_srgb8(image, exposure)).save(
        path, quality=92, exif=exif_bytes(focal_length_35mm_mm=28.0)
    )


def _shared_data() -> Path | None:
    import mirror_ball_crops  # bench/: the shared data's usual places

    env = os.environ.get("GLEAM_SHARED_DATA")
    return Path(env) if env and Path(env).is_dir() else mirror_ball_crops.find_shared_data()


def measure(args) -> list[dict]:
    rows: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="gleam-bench-memory-") as tmp:
        tmp = Path(tmp)
        run = Runner(args.root, tmp)
        seconds = str(args.seconds)

        def row(what, mb, **extra):
            rows.append({"what": what, "peak_mb": mb, **extra})
            print(f"bench_memory: {what}: {mb:.0f} MB", file=sys.stderr, flush=True)

        row("python -c 'import numpy, cv2'", run.peak(["-c", "import numpy, cv2"], "numpy-cv2"))
        node_1080 = ["run", "--camera", "synthetic:width=1920,height=1080", "--log-level", "WARNING"]
        node_imports = run.imports_of([*node_1080, "--seconds", "4"], "node")
        row("a node's imports and kernels alone", node_imports, kind="baseline")
        out = tmp / "standalone"
        standalone = run.peak(
            ["-m", "gleam_node.cli", *node_1080, "--seconds", seconds, "--out", str(out)], "standalone"
        )
        updates = json.loads((out / "stats.json").read_text())["updates"]
        row(
            f"standalone node, 1080p synthetic, {seconds} s ({updates} updates)",
            standalone,
            over=standalone - node_imports,
            base=node_imports,
            limit=NODE_LIMIT_MB,
        )

        # The node with three peers: a host, three small peers, then the 1080p node.
        ready = tmp / "host.ready"
        host = run.spawn(
            [
                "-m",
                "gleam_host",
                "--bind",
                "tcp://127.0.0.1:*",
                "--ready-file",
                str(ready),
                "--stats-interval-s",
                "0",
                "--log-level",
                "WARNING",
            ],
            "host",
            measured=False,
        )
        procs = [host]
        try:
            _wait_file(ready, procs, 30, "the host")
            endpoint = ready.read_text().strip()
            for az in (90, 180, 270):
                procs.append(
                    run.spawn(
                        [
                            "-m",
                            "gleam_node.cli",
                            "run",
                            "--camera",
                            f"synthetic:azimuth={az},width=320,height=240",
                            "--host",
                            endpoint,
                            "--node-id",
                            f"peer-{az}",
                            "--bandwidth",
                            "64kB/s",
                            "--no-quality",
                            "--log-level",
                            "WARNING",
                            "--out",
                            str(tmp / f"peer-{az}"),
                        ],
                        f"peer-{az}",
                        measured=False,
                    )
                )
            for az in (90, 180, 270):  # the peers are up (and sending) before the node starts
                _wait_file(tmp / f"peer-{az}" / "stats.json", procs, 120, f"peer {az}")
            out = tmp / "shared"
            node = run.spawn(
                [
                    "-m",
                    "gleam_node.cli",
                    *node_1080,
                    "--seconds",
                    seconds,
                    "--host",
                    endpoint,
                    "--node-id",
                    "measured",
                    "--bandwidth",
                    "64kB/s",
                    "--out",
                    str(out),
                ],
                "shared",
            )
            shared = _peak_of_wait(node)
            stats = json.loads((out / "stats.json").read_text())
        finally:
            for p in reversed(procs):
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
            for p in procs:
                try:
                    p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    p.kill()
        row(
            f"node with three peers, 1080p ({stats['link']['lists_received']} peer lists received)",
            shared,
            over=shared - node_imports,
            base=node_imports,
            limit=NODE_LIMIT_MB,
        )

        sys.path.insert(0, str(args.root / "bench"))
        import bench_relay

        relay = bench_relay.RelayProcess("gleam", tmp)
        import zmq

        ctx = zmq.Context()
        try:
            nodes = bench_relay.Nodes("gleam", relay, 32, 800, ctx)
            try:
                lat = bench_relay.measure_latency(nodes, args.host_seconds, 5.0)
                host_peak = _hwm_mb(relay.proc.pid)
            finally:
                nodes.close()
        finally:
            relay.stop()
            ctx.term()
        row(f"gleam-host with 32 nodes (800-sample lists, 5/s each, {lat['delivered']} deliveries)", host_peak)

        data = _shared_data()
        probe = data / "probes" / "stpeters_cross.hdr" if data is not None else None
        photos = [("1 MP", 1224, 816), ("2 MP", 1734, 1156)]
        once = ["--ball", "auto", "--once", "--log-level", "WARNING"]
        first = None
        for label, w, h in photos:
            path = tmp / f"ball-{w}x{h}.jpg"
            _photo(path, w, h, probe if probe is not None and probe.is_file() else None)
            argv = ["run", "--camera", str(path), *once, "--out", str(tmp / f"once-{w}")]
            if first is None:
                first = run.imports_of(argv, "once")
                row("a one-shot's imports alone", first, kind="baseline")
            mb = run.peak(["-m", "gleam_node.cli", *argv], f"once-{w}")
            decoded = w * h * 12 / 2**20
            row(f"one-shot --ball auto, synthetic {label} photo ({w}x{h})", mb, base=first, decoded=decoded)
        if not args.quick:
            if data is None or not (data / REAL_18MP).is_file():
                print("bench_memory: no ../shared/data: the 18 MP real photo is left out", file=sys.stderr)
            else:
                from PIL import Image

                photo = data / REAL_18MP
                w, h = Image.open(photo).size
                c = json.loads((photo.parent / "circles.json").read_text())[photo.name]
                mp = f"real {w * h / 1e6:.0f} MP photo ({w}x{h})"
                balls = [(f"{c['cx']},{c['cy']},{c['r']}", "the measured circle")] + (
                    [] if args.no_search else [("auto", "auto")]
                )
                for ball, what in balls:
                    mb, code = run.peak(
                        [
                            "-m",
                            "gleam_node.cli",
                            "run",
                            "--camera",
                            str(photo),
                            "--ball",
                            ball,
                            "--once",
                            "--log-level",
                            "WARNING",
                            "--out",
                            str(tmp / "once-18"),
                        ],
                        "once-18",
                        may_fail=True,
                    )
                    note = "" if code == 0 else f"; exit {code}, no ball found"
                    row(f"one-shot --ball {what}, {mp}{note}", mb, base=first, decoded=w * h * 12 / 2**20)
    return rows


def table(rows: list[dict], root: Path) -> str:
    lines = [
        f'Peak RSS of each process (MB; root {root}). "Over imports" = peak minus the matching imports-alone '
        f"row; limits: a node ≤ its imports + {NODE_LIMIT_MB:.0f} MB, a one-shot < 2 × decoded photo "
        "(float32 linear RGB, 12 B/pixel) + its imports.",
        "",
        "| process | peak RSS MB | over imports MB | limit | within |",
        "|---|---:|---:|---|---|",
    ]
    for r in rows:
        over, limit, within = "", "", ""
        if "limit" in r:
            over = f"{r['over']:.0f}"
            limit = f"imports + {r['limit']:.0f}"
            within = "yes" if r["over"] <= r["limit"] else "**no**"
        elif "decoded" in r:
            over = f"{r['peak_mb'] - r['base']:.0f}"
            bound = 2 * r["decoded"] + r["base"]
            limit = f"< {bound:.0f} (decoded {r['decoded']:.0f})"
            within = "yes" if r["peak_mb"] < bound else "**no**"
        lines.append(f"| {r['what']} | {r['peak_mb']:.0f} | {over} | {limit} | {within} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--child-modules"]:
        return _child_modules(Path(argv[1]), argv[2:])
    if argv[:1] == ["--child-import"]:
        return _child_import(Path(argv[1]))
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="shorter runs, no 18 MP photo")
    p.add_argument("--seconds", type=float, default=None, help="node run time (default 12; quick 6)")
    p.add_argument("--host-seconds", type=float, default=None, help="the 32-node relay run (default 6; quick 3)")
    p.add_argument(
        "--no-search",
        action="store_true",
        help="the 18 MP photo with its measured circle only (its --ball auto search takes minutes)",
    )
    p.add_argument("--root", type=Path, default=HERE, help="checkout whose programs run")
    args = p.parse_args(argv)
    args.root = args.root.resolve()
    args.seconds = args.seconds or (6.0 if args.quick else 12.0)
    args.host_seconds = args.host_seconds or (3.0 if args.quick else 6.0)
    if not Path("/proc/self/status").exists():
        print("bench_memory: needs Linux (/proc, ru_maxrss in KiB)", file=sys.stderr)
        return 2
    rows = measure(args)
    print(table(rows, args.root))
    return 0


if __name__ == "__main__":
    sys.exit(main())
