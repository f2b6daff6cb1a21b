"""Benchmark: start-up cost of gleam's programs, cold and warm, against bare-interpreter baselines.

Every row is a new process (wall time, median of --repeats). Baselines in the same run:
``python -c pass`` and a bare ``import cv2, numpy`` (and ``import numba``). Then the imports of
gleam-host, gleam-demo and gleam-node (whether each loads cv2/numba/trimesh/scipy), and
``gleam-node run --once`` on 256 px and 1024 px orthographic mirror-ball crops of a real probe
(bench/mirror_ball_crops.py), with the default kernels (``--kernels auto``: numpy for a one-shot,
numba never imported) and with ``--kernels numba`` (the old path) side by side: *cold* = a fresh
numba cache (NUMBA_CACHE_DIR = an empty folder, so every kernel compiles, as on the first run after
installing), *warm* = the same cache afterwards. Overhead = wall time - the work the node reports
in stats.json (capture, pose, sampling, composition, outputs). Children write .pyc files (as an
installed program does), whatever PYTHONDONTWRITEBYTECODE says here.

    python3 bench/bench_startup.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import resource
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

HEAVY = ("cv2", "numba", "trimesh", "scipy", "zmq", "PIL")
CROP_PX = (256, 1024)
KERNELS = (("default kernels (auto = numpy)", []), ("`--kernels numba`", ["--kernels", "numba"]))
OVERHEAD_LIMIT_MS = 300.0

_PROBE_MODULES = "import sys; import {mod}; print(','.join(m for m in {heavy!r} if m in sys.modules))"


def _env(extra: dict | None = None, root: pathlib.Path = ROOT) -> dict:
    env = dict(os.environ, PYTHONPATH=str(root) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    # Warm means compiled .pyc files too: without them every run compiles gleam's sources (~50 ms).
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    env.update(extra or {})
    return env


def _run(cmd: list[str], env: dict) -> tuple[float, float, str]:
    """(wall ms, CPU ms = user + sys of the child, stdout) of one process."""
    # cwd = the code's root: `python -m` and `-c` put the working directory first on sys.path
    cwd = env["PYTHONPATH"].split(os.pathsep)[0]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, cwd=cwd, capture_output=True, text=True, timeout=600)
    wall = 1e3 * (time.perf_counter() - t0)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = 1e3 * (after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[:4])}... exited {proc.returncode}: {proc.stderr.strip()[-300:]}")
    return wall, cpu, proc.stdout.strip()


def _median(cmd: list[str], env: dict, repeats: int) -> tuple[float, float, str]:
    _run(cmd, env)  # page cache, .pyc files
    runs = [_run(cmd, env) for _ in range(repeats)]
    return statistics.median(r[0] for r in runs), statistics.median(r[1] for r in runs), runs[-1][2]


def _work_ms(out: pathlib.Path) -> float:
    import mirror_ball_crops as crops

    return crops.work_ms(json.loads((out / "stats.json").read_text()))


def _once_rows(
    label: str, cmd: list[str], out: pathlib.Path, root: pathlib.Path, cache: pathlib.Path, repeats: int
) -> tuple[list[tuple[str, float, float, str]], float]:
    """Rows for a cold run (empty numba cache) and warm runs of `cmd` with code from `root`."""
    cache.mkdir()
    run_env = _env({"NUMBA_CACHE_DIR": str(cache)}, root)
    wall, cpu, _ = _run(cmd, run_env)
    work = _work_ms(out)
    rows = [(f"{label}, cold (empty numba cache)", wall, cpu, f"work {work:.0f} ms, overhead {wall - work:.0f} ms")]
    runs = []
    for _ in range(repeats):
        wall, cpu, _ = _run(cmd, run_env)
        runs.append((wall, cpu, _work_ms(out)))
    overhead = statistics.median(w - k for w, _, k in runs)
    rows.append(
        (
            f"{label}, warm",
            statistics.median(r[0] for r in runs),
            statistics.median(r[1] for r in runs),
            f"work {statistics.median(r[2] for r in runs):.0f} ms, overhead {overhead:.0f} ms",
        )
    )
    return rows, overhead


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument(
        "--baseline-code",
        type=pathlib.Path,
        default=None,
        help="another checkout (e.g. `git archive main`) timed the same way, as a before/after",
    )
    args = parser.parse_args(argv)
    py = sys.executable
    rows: list[tuple[str, float, float, str]] = []
    env = _env()
    for label, code in (
        ("`python -c pass`", "pass"),
        ("`import cv2, numpy`", "import cv2, numpy"),
        ("`import numpy, numba`", "import numpy, numba"),
    ):
        rows.append((label + " (baseline)", *_median([py, "-c", code], env, args.repeats)[:2], ""))
    kernels = (
        "from gleam_node import fast_start; fast_start.skip_numba_blas_probe(); "
        "from gleam_node.mapping import compose; compose.warm_up(); fast_start.freeze_for_exit()"
    )
    rows.append(
        (
            "numba + gleam's cached compose kernels",
            *_median([py, "-c", kernels], env, args.repeats)[:2],
            "the JIT's floor: what any process that runs a kernel pays",
        )
    )
    for label, mod in (
        ("import gleam_host (cli + server)", "gleam_host.cli, gleam_host.server"),
        ("import gleam_demo", "gleam_demo.demo"),
        ("import gleam_node.cli", "gleam_node.cli"),
    ):
        wall, cpu, loaded = _median([py, "-c", _PROBE_MODULES.format(mod=mod, heavy=HEAVY)], env, args.repeats)
        rows.append((label, wall, cpu, f"loads {loaded or 'none'} of {', '.join(HEAVY)}"))

    import mirror_ball_crops as crops

    data = crops.find_shared_data()
    if data is None:
        print("bench_startup: no shared data folder (../shared/data)", file=sys.stderr)
        return 2
    native = crops.load_probe(data / crops.DEFAULT_PROBE)
    verdicts = []
    with tempfile.TemporaryDirectory(prefix="gleam-bench-startup-") as tmp:
        for px in CROP_PX:
            paths = crops.write_case(pathlib.Path(tmp) / f"case-{px}", crops.render_ball(native, px))
            out = pathlib.Path(tmp) / f"out-{px}"
            base = crops.once_command(py, paths, out)
            for k, (kernels, flags) in enumerate(KERNELS):
                label = f"`gleam-node run --once`, {px} px crop, {kernels}"
                cmd = base + flags
                if args.baseline_code is not None and k == 0:
                    before, _ = _once_rows(
                        f"{label} ({args.baseline_code.name}, before)",
                        cmd,
                        out,
                        args.baseline_code.resolve(),
                        pathlib.Path(tmp) / f"numba-cache-before-{px}",
                        args.repeats,
                    )
                    rows += before
                now, overhead = _once_rows(
                    label, cmd, out, ROOT, pathlib.Path(tmp) / f"numba-cache-{px}-{k}", args.repeats
                )
                rows += now
                if k == 0:
                    verdicts.append((px, overhead))
    print(
        f"New process per row, wall and CPU (user + sys) time, medians of {args.repeats}; "
        "overhead = wall − the work in stats.json (capture, pose, sampling, composition, outputs).\n"
    )
    print("| process | wall ms | CPU ms | notes |")
    print("|---|---:|---:|---|")
    for label, wall, cpu, note in rows:
        print(f"| {label} | {wall:.0f} | {cpu:.0f} | {note} |")
    print()
    for px, overhead in verdicts:
        print(
            f"Warm one-shot overhead ≤ {OVERHEAD_LIMIT_MS:.0f} ms ({px} px crop, default kernels): "
            f"{'yes' if overhead <= OVERHEAD_LIMIT_MS else 'no'} ({overhead:.0f} ms)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
