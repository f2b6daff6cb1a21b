"""Flood benchmark: what one joined client sending the largest legal lists as fast as it can does to
honest nodes — their relayed rate and memory — with the real host and node programs.

A `gleam-host` (its default --node-bandwidth), two relay peers sending 800-sample lists at 5/s and
a real `gleam-node` (synthetic camera, coverage-4) share the target; after a quiet baseline window
the flooder (tests/integration/flooder.py) sends 65,536-sample lists for --flood-s seconds. The
table gives each honest sender's relayed lists/s before (the baseline, same run), during and after
the flood, and each process's RSS before, at the end of the flood, and --settle-s after.

    python3 bench/bench_flood.py [--flood-s 6] [--root PATH]

--root runs the host, peers and node from another checkout (e.g. an older main, to compare);
the flooder is always this tree's.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def _wait(predicate, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while not (value := predicate()):
        if time.monotonic() > deadline:
            raise SystemExit(f"bench_flood: timed out waiting for {what}")
        time.sleep(0.05)
    return value


def _read(path: Path):
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--flood-s", type=float, default=6.0)
    p.add_argument("--baseline-s", type=float, default=4.0)
    p.add_argument("--settle-s", type=float, default=3.0)
    p.add_argument("--root", type=Path, default=HERE, help="checkout whose host, peers and node run")
    args = p.parse_args(argv)
    root = args.root.resolve()
    env = dict(os.environ, PYTHONPATH=str(root))
    # The synthetic camera's built-in target (which the peers must share) as that checkout names it.
    target = subprocess.run(
        [sys.executable, "-c", "from gleam_node.pose.target import SYNTHETIC_TARGET_ID as t; print(t)"],
        env=env,
        cwd=root,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    procs: list[subprocess.Popen] = []
    with tempfile.TemporaryDirectory(prefix="gleam-bench-flood-") as tmp:
        tmp = Path(tmp)

        def spawn(name, argv, cwd=root, extra_env=None):
            with open(tmp / f"{name}.err", "wb") as err:
                proc = subprocess.Popen(
                    [sys.executable, *argv],
                    cwd=cwd,
                    env=extra_env or env,
                    stdout=subprocess.PIPE,
                    stderr=err,
                    text=True,
                )
            procs.append(proc)
            return proc

        try:
            ready = tmp / "host.ready"
            host = spawn(
                "host",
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
            )
            endpoint = _wait(lambda: ready.exists() and ready.read_text().strip(), 20, "the host")
            peer_script = root / "tests" / "integration" / "relay_peer.py"
            outs = {}
            for name in ("a", "b"):
                outs[name] = tmp / f"{name}.json"
                spawn(
                    name,
                    [
                        str(peer_script),
                        "--endpoint",
                        endpoint,
                        "--node-id",
                        name,
                        "--out",
                        str(outs[name]),
                        "--target",
                        target,
                        "--rate-lists-per-s",
                        "5",
                        "--samples",
                        "800",
                        "--max-age-ms",
                        "2000",
                    ],
                )
            node = spawn(
                "n1",
                [
                    "-m",
                    "gleam_node.cli",
                    "run",
                    "--camera",
                    "synthetic:width=320,height=240",
                    "--node-id",
                    "n1",
                    "--host",
                    endpoint,
                    "--no-quality",
                    "--log-level",
                    "WARNING",
                    "--out",
                    str(tmp / "n1"),
                ],
            )
            pids = {"a": procs[1].pid, "b": procs[2].pid, "n1": node.pid, "host": host.pid}

            def count(rec, sender, t0, t1):
                return sum(1 for e in rec["receive_log"] if e[1] == sender and t0 < e[0] <= t1)

            _wait(
                lambda: all(
                    (r := _read(outs[k]))
                    and all(r["received"].get(s, {}).get("count", 0) >= 5 for s in ("a", "b", "n1") if s != k)
                    for k in outs
                ),
                60,
                "every honest node to hear the others",
            )
            t0 = time.time()
            time.sleep(args.baseline_s)
            rss = {"before": {k: rss_mb(v) for k, v in pids.items()}}
            t1 = time.time()
            flood = spawn(
                "flood",
                [
                    str(HERE / "tests" / "integration" / "flooder.py"),
                    "--endpoint",
                    endpoint,
                    "--target",
                    target,
                    "--duration-s",
                    str(args.flood_s),
                ],
                cwd=HERE,
                extra_env=dict(os.environ, PYTHONPATH=str(HERE)),
            )
            peak = {k: 0.0 for k in pids}
            while flood.poll() is None:
                peak = {k: max(peak[k], rss_mb(v)) for k, v in pids.items()}
                time.sleep(0.2)
            t2 = time.time()
            report = json.loads(flood.stdout.read().strip().splitlines()[-1])
            rss["flood peak"] = peak
            time.sleep(args.settle_s)
            t3 = time.time()
            rss["after"] = {k: rss_mb(v) for k, v in pids.items()}
            recs = {k: _read(outs[k]) for k in outs}
        except SystemExit:
            for err in sorted(tmp.glob("*.err")):
                print(f"--- {err.name}:", *err.read_text(errors="replace").splitlines()[-5:], sep="\n", file=sys.stderr)
            raise
        finally:
            for proc in reversed(procs):
                if proc.poll() is None:
                    proc.terminate()
            for proc in procs:
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()
    print(
        f"# bench_flood: root {root}; flood {report.get('lists_sent', 0)} lists of 65,536 samples, "
        f"{report.get('bytes_sent', 0) / 1e6 / args.flood_s:.0f} MB/s for {args.flood_s:g} s\n"
    )
    print("| honest sender → receiver | lists/s before (baseline) | during flood | after | during / before |")
    print("|---|---:|---:|---:|---:|")
    # The first 0.5 s of the flood is the flooder's start-up (imports, encoding), not flood.
    for sender, receiver in (("a", "b"), ("b", "a"), ("n1", "b")):
        rec = recs[receiver]
        before = count(rec, sender, t0, t1) / (t1 - t0)
        during = count(rec, sender, t1 + 0.5, t2) / (t2 - t1 - 0.5)
        after = count(rec, sender, t2, t3) / (t3 - t2)
        print(f"| {sender} → {receiver} | {before:.2f} | {during:.2f} | {after:.2f} | {during / before:.0%} |")
    print("\n| process | RSS before MB | flood peak MB | after MB | after / before |")
    print("|---|---:|---:|---:|---:|")
    for k in pids:
        print(
            f"| {k} | {rss['before'][k]:.0f} | {rss['flood peak'][k]:.0f} | {rss['after'][k]:.0f} | "
            f"{rss['after'][k] / rss['before'][k]:.0%} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
