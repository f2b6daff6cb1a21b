"""``gleam-demo``: a host and N collaborating nodes on loopback, a lone node for comparison, and a picture.

Every participant is a separate process running the real CLIs (``gleam-host``, ``gleam-node run``)
on real sockets; the nodes' cameras are synthetic (``synthetic:azimuth=...``) so that the result can
be scored against the synthetic scene's ground truth. The demo

1. starts ``gleam-host --bind tcp://127.0.0.1:* --ready-file F`` and waits for F (the bound
   endpoint),
2. starts N nodes 360/N degrees apart around the chrome sphere, joined to the host, and one
   standalone node (no host) at node 0's azimuth, all at once on the numpy kernels
   (``--kernels numpy-first``: they import no numba until they switch),
3. waits until every node has written its first ``stats.json`` (as long as the nodes make
   progress: the wait ends with an error only after ``startup_timeout_s`` without any node's log or
   output growing), then compiles (or loads) the numba kernels once into the shared cache
   (``python -m gleam_node.fast_start``: after an install, N+1 nodes compiling them at once on 2
   cores took minutes; started only now so that it does not slow the nodes' start) while it runs
   for ``--seconds`` (or until Ctrl-C / SIGTERM), printing a status table every second; when the
   compile is done the demo writes ``logs/kernels.ready`` and each node loads the compiled kernels
   in the background and switches to them between two updates (the console says so when the
   compile takes long),
4. stops the nodes, then the host (SIGTERM, bounded wait, then SIGKILL; exit codes checked),
5. writes ``report.json`` and ``comparison.png`` into the results folder.

Results folder layout (``--out``, default ``./gleam-results``)::

    report.json          per node: coverage, PSNR, dominant-light and SH9 errors, module times;
                         the same for the standalone node; exit codes; the configuration
    comparison.png       rows: ground truth, the lone node, each collaborating node;
                         columns: equirect of the cubemap, mirror sphere, diffuse sphere
    ground_truth.npz     the synthetic scene's cubemap (faces (6, R, R, 3) float32, target frame)
    nodes/node-K/        each collaborating node's outputs (cubemap.npz, PNG faces, stats.json, ...)
    single/              the standalone node's outputs
    logs/                every process's stderr at INFO (DEBUG with --log-level DEBUG; the console
                         shows the demo's own --log-level, WARNING by default), the kernel warm-up's
                         (kernels.log), and the host's final stats (host-stats.json)

``run_demo(DemoConfig(...))`` is the same machinery as a function (``bench/run_all.py`` uses it).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gleam_common.cli_args import bracket_arg, join_flag_values

log = logging.getLogger(__name__)

DEFAULT_NODES = 3
DEFAULT_POLICY = "coverage-4"
DEFAULT_BANDWIDTH = "64kB/s"
DEFAULT_RUN_TIME_S = 20.0
DEFAULT_OUT = "gleam-results"
MAX_NODES = 16
SINGLE_NODE_ID = "single"


class DemoError(Exception):
    """The demo cannot run or a participant failed; the message says which and where to look."""


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    """What to run. ``run_time_s`` counts from the moment every node is up (first stats.json)."""

    out_dir: Path = Path(DEFAULT_OUT)
    nodes: int = DEFAULT_NODES
    policy: str = DEFAULT_POLICY
    bandwidth: str = DEFAULT_BANDWIDTH
    environment: Path | None = None
    run_time_s: float = DEFAULT_RUN_TIME_S
    include_single: bool = True
    camera_options: str = ""  # extra "k=v,..." options for every synthetic camera (e.g. "ldr=0,jitter=1")
    startup_timeout_s: float = 120.0
    stop_timeout_s: float = 15.0
    status_interval_s: float = 1.0
    log_level: str = "INFO"
    comparison_tile_px: int = 160
    serve: bool = True  # every node's viewer page and the host's dashboard on loopback ports
    # Cameras as people have them (gleam_demo.cameras): 8-bit, bracketed, own exposure and gain.
    bracket: int | str = "auto"  # or N frames bracket_stops apart (1: one 8-bit frame per update)
    bracket_stops: float = 4.0
    vary_exposure: bool = True
    vary_gain: bool = True
    # Compile (or load) the numba kernels once before the nodes start: after an install, N+1 nodes
    # compiling the same kernels at once on 2 cores took longer than the start-up timeout.
    warm_kernels: bool = True  # compile the kernels once the nodes are up on numpy (module docstring)

    def __post_init__(self) -> None:
        if not 1 <= self.nodes <= MAX_NODES:
            raise DemoError(f"--nodes must be between 1 and {MAX_NODES}, got {self.nodes}")
        auto = self.bracket == "auto"
        frames_ok = auto or (isinstance(self.bracket, int) and 1 <= self.bracket <= 16)
        stops = self.bracket_stops
        stops_ok = math.isfinite(stops) and (1 <= stops if auto else 0 < stops) and stops <= 8  # auto: the spacing
        if not (frames_ok and stops_ok):
            raise DemoError(
                f"--bracket must be auto or 1..16 and --bracket-stops in (0, 8] (auto: [1, 8]), got "
                f"{self.bracket}, {self.bracket_stops}"
            )
        if not (math.isfinite(self.run_time_s) and self.run_time_s > 0):
            raise DemoError(f"--seconds must be a positive number, got {self.run_time_s}")
        if self.environment is not None:
            env = Path(self.environment)
            if not env.exists():
                raise DemoError(f"--environment {env}: no such file or folder")
            if "," in str(env.resolve()):
                # The path travels inside the camera spec "synthetic:...,env=PATH", split on commas.
                raise DemoError(f"--environment {env}: the path must not contain a comma")
        if self.camera_options:
            from gleam_demo.cameras import check_camera_options
            from gleam_node.synthetic import SyntheticConfig

            reserved = {"azimuth", "azimuth_deg", "epoch_s", "env"}
            for part in self.camera_options.split(","):
                if part.split("=", 1)[0].strip() in reserved:
                    raise DemoError(f"--camera-options {self.camera_options!r}: {part.strip()} is set by the demo")
            try:
                SyntheticConfig.from_options(self.camera_options)
                check_camera_options(self.camera_options, self.bracket)
            except ValueError as exc:
                raise DemoError(f"--camera-options: {exc}") from None
        from gleam_node import policy as policy_mod
        from protocol.bandwidth import parse_rate

        try:
            policy_mod.get_policy(self.policy)
        except policy_mod.PolicyError as exc:
            raise DemoError(f"--policy: {exc}") from None
        try:
            parse_rate(self.bandwidth)
        except ValueError as exc:
            raise DemoError(f"--bandwidth: {exc}") from None


# ----------------------------------------------------------------------------- child processes


def _entry_command(module: str) -> list[str]:
    """argv running ``module.main(argv)`` with this interpreter (no reliance on PATH or console scripts)."""
    return [sys.executable, "-c", f"import sys; from {module} import main; sys.exit(main(sys.argv[1:]))"]


@dataclasses.dataclass
class _Child:
    name: str
    argv: list[str]
    log_path: Path
    out_dir: Path | None
    process: subprocess.Popen | None = None
    exit_code: int | None = None
    killed: bool = False
    peers_seen: set = dataclasses.field(default_factory=set)
    # Nodes whose samples were in this node's map at some status poll during the run.
    map_nodes_seen: set = dataclasses.field(default_factory=set)
    _files: list = dataclasses.field(default_factory=list)

    def start(self, stdout_path: Path | None = None) -> None:
        stderr = open(self.log_path, "wb")
        stdout = open(stdout_path, "wb") if stdout_path else subprocess.DEVNULL
        self._files = [f for f in (stderr, stdout) if f is not subprocess.DEVNULL]
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        # Own process group: a Ctrl-C in the terminal reaches only the demo, which then stops the
        # children in order (nodes before the host) instead of all of them racing.
        self.process = subprocess.Popen(
            self.argv, stdout=stdout, stderr=stderr, stdin=subprocess.DEVNULL, env=env, process_group=0
        )
        log.debug("started %s (pid %d): %s", self.name, self.process.pid, " ".join(self.argv))

    def poll(self) -> int | None:
        return None if self.process is None else self.process.poll()

    def terminate(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)

    def wait(self, timeout_s: float) -> int | None:
        if self.process is None:
            return None
        try:
            self.exit_code = self.process.wait(timeout=max(timeout_s, 0.0))
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop within %.0f s of SIGTERM; killing it", self.name, timeout_s)
            self.process.kill()
            self.killed = True
            self.exit_code = self.process.wait(timeout=10.0)
        for f in self._files:
            f.close()
        self._files = []
        return self.exit_code

    def log_tail(self, lines: int = 5) -> str:
        try:
            text = self.log_path.read_text(encoding="utf-8", errors="replace").strip().splitlines()
        except OSError:
            return ""
        return " | ".join(text[-lines:])


def _stop_all(children: Sequence[_Child], timeout_s: float) -> None:
    """SIGTERM everything still running, then wait (bounded) and kill what is left."""
    for child in children:
        child.terminate()
    deadline = time.monotonic() + timeout_s
    for child in children:
        if child.process is not None and child.exit_code is None:
            child.wait(deadline - time.monotonic())


def _wait_for(
    predicate: Callable[[], bool],
    *,
    timeout_s: float,
    stop_event: threading.Event,
    children: Sequence[_Child],
    what: str,
    poll_s: float = 0.05,
    progress: Callable[[], object] | None = None,
) -> bool:
    """Poll ``predicate`` until true; False if stopped by the user; DemoError on a dead child or
    after ``timeout_s`` without progress (``progress()``'s value changing restarts the clock; None:
    ``timeout_s`` from the start)."""
    deadline = time.monotonic() + timeout_s
    seen = None if progress is None else progress()
    while not predicate():
        for child in children:
            code = child.poll()
            if code is not None:
                raise DemoError(
                    f"{child.name} exited with code {code} while waiting for {what}; "
                    f"see {child.log_path}: {child.log_tail()}"
                )
        if progress is not None:
            now_seen = progress()
            if now_seen != seen:
                seen, deadline = now_seen, time.monotonic() + timeout_s
        if time.monotonic() > deadline:
            raise DemoError(
                f"timed out after {timeout_s:.0f} s waiting for {what}"
                + (" (no progress in that time)" if progress is not None else "")
            )
        if stop_event.wait(poll_s):
            return False
    return True


# ----------------------------------------------------------------------------- stats and status


def _read_json(path: Path) -> dict | None:
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _get(d: Any, *path: str, default: Any = None) -> Any:
    for key in path:
        if not isinstance(d, dict) or key not in d:
            return default
        d = d[key]
    return d


@dataclasses.dataclass
class NodeStatus:
    """One line of the live table, from a node's stats.json (None = not known yet)."""

    node_id: str
    update_interval_ms: float | None = None
    samples_per_s: float | None = None
    bytes_per_s: float | None = None
    peers: int | None = None
    map_samples: int | None = None
    coverage: float | None = None
    psnr_log_db: float | None = None
    light_error_deg: float | None = None


def status_from_stats(node_id: str, stats: dict | None, previous: dict | None, dt_s: float) -> NodeStatus:
    """The table line of ``node_id`` from its stats.json (see gleam_node.cli's docstring).

    ``samples_per_s`` and ``bytes_per_s`` are what the node sent to the host (samples and bytes
    including framing and control), as differences of the cumulative counters over ``dt_s``.
    """
    status = NodeStatus(node_id)
    if stats is None:
        return status
    status.update_interval_ms = _num(_get(stats, "update_interval_ms", "mean"))
    peers = _get(stats, "link", "peers")
    status.peers = len(peers) if isinstance(peers, list) else None
    status.map_samples = _num(_get(stats, "cubemap", "sample_count"))
    quality = _get(stats, "quality") or {}
    status.coverage = _num(quality.get("coverage"))
    status.psnr_log_db = _num(quality.get("psnr_log_db"))
    status.light_error_deg = _num(quality.get("dominant_light_error_deg"))
    if previous is not None and dt_s > 0:
        now_samples, before_samples = _num(_get(stats, "samples", "sent")), _num(_get(previous, "samples", "sent"))
        if now_samples is not None and before_samples is not None:
            status.samples_per_s = max(now_samples - before_samples, 0.0) / dt_s
        now_bytes, before_bytes = _link_bytes(stats), _link_bytes(previous)
        if now_bytes is not None and before_bytes is not None:
            status.bytes_per_s = max(now_bytes - before_bytes, 0.0) / dt_s
    return status


def _link_bytes(stats: dict) -> float | None:
    data, control = _num(_get(stats, "link", "bytes_sent")), _num(_get(stats, "link", "control_bytes_sent"))
    return None if data is None else data + (control or 0.0)


def _num(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return float(value) if math.isfinite(value) else None


def format_status_table(rows: Sequence[NodeStatus], elapsed_s: float, total_s: float) -> str:
    """The live table as text (one header line, one line per node)."""

    def f(value: float | None, fmt: str, scale: float = 1.0) -> str:
        if value is None:
            return "-".rjust(int(fmt.split(".")[0]))
        return format(value * scale, fmt)

    lines = [
        f"gleam-demo  {elapsed_s:5.1f} / {total_s:.0f} s",
        f"{'node':<10} {'update ms':>9} {'samples/s':>9} {'bytes/s':>8} {'peers':>5} {'map':>6} "
        f"{'coverage':>8} {'PSNR(log)':>9} {'light err':>9}",
    ]
    for r in rows:
        lines.append(
            f"{r.node_id:<10} {f(r.update_interval_ms, '9.0f')} {f(r.samples_per_s, '9.0f')} "
            f"{f(r.bytes_per_s, '8.0f')} {f(r.peers, '5.0f')} {f(r.map_samples, '6.0f')} "
            f"{f(r.coverage, '7.1f', 100.0)}% {f(r.psnr_log_db, '6.1f')} dB {f(r.light_error_deg, '8.1f')}°"
        )
    return "\n".join(lines)


# ----------------------------------------------------------------------------- the run


def _node_camera(index: int, config: DemoConfig):
    from gleam_demo.cameras import node_camera

    return node_camera(
        index,
        config.camera_options,
        bracket=config.bracket,
        bracket_stops=config.bracket_stops,
        vary_exposure=config.vary_exposure,
        vary_gain=config.vary_gain,
    )


def _room_gains_option(config: DemoConfig) -> str:
    """The collaborating cameras' true colour gains (scoring only: a node whose map is on the room's
    reference is scored on it, gleam_node.synthetic.SyntheticConfig.room_gains)."""
    return "room_gains=" + "/".join(
        f"node-{k}@" + ":".join(f"{g:g}" for g in _node_camera(k, config).gain) for k in range(config.nodes)
    )


def _camera_spec(azimuth_deg: float, config: DemoConfig, epoch_s: float, index: int = 0, room: bool = False) -> str:
    # One scene clock for every camera (epoch_s), so that a time-varying scene agrees between nodes.
    parts = [f"azimuth={azimuth_deg:g}", f"epoch_s={epoch_s:.3f}", *_node_camera(index, config).options]
    if room:
        parts.append(_room_gains_option(config))
    if config.camera_options:
        parts.append(config.camera_options)
    if config.environment is not None:
        parts.append(f"env={Path(config.environment).resolve()}")
    return "synthetic:" + ",".join(parts)


def _node_argv(
    node_id: str,
    camera: str,
    out_dir: Path,
    config: DemoConfig,
    host: str | None,
    index: int = 0,
    serve_port: int | None = None,
) -> list[str]:
    argv = _entry_command("gleam_node.cli") + [
        "run",
        "--camera",
        camera,
        "--node-id",
        node_id,
        "--policy",
        config.policy,
        "--bandwidth",
        config.bandwidth,
        "--out",
        str(out_dir),
        "--log-level",
        config.log_level,
        *_node_camera(index, config).argv,
    ]
    if config.warm_kernels:  # numpy until the demo's one compile is done (_KernelWarmer)
        argv += [
            "--kernels",
            "numpy-first",
            "--kernels-ready-file",
            str(kernels_ready_file(Path(config.out_dir) / "logs")),
        ]
    if host is not None:
        argv += ["--host", host]
    if serve_port is not None:
        argv += ["--serve", f"127.0.0.1:{serve_port}"]
    return argv


def _node_budget(bandwidth_bytes_per_s: float) -> str:
    """The host's --node-bandwidth for nodes capped at ``bandwidth_bytes_per_s``: room above it, within
    the wire's range (uncapped nodes: no budget)."""
    from protocol.bandwidth import MAX_RATE_BYTES_PER_S

    if bandwidth_bytes_per_s <= 0:
        return "0"
    return f"{min(max(128_000, 2 * bandwidth_bytes_per_s), MAX_RATE_BYTES_PER_S):.0f}B/s"


def _free_ports(n: int) -> list[int]:
    """n distinct free loopback TCP ports (held open together while picking, so they differ)."""
    import socket

    socks = []
    try:
        for _ in range(n):
            s = socket.socket()
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _prepare_out_dir(out: Path) -> dict[str, Path]:
    out.mkdir(parents=True, exist_ok=True)
    dirs = {"nodes": out / "nodes", "single": out / "single", "logs": out / "logs"}
    # These subfolders belong to the demo: a previous run's files must not pass for this run's.
    for path in dirs.values():
        if path.exists():
            shutil.rmtree(path)
        path.mkdir()
    for name in ("report.json", "comparison.png", "ground_truth.npz"):  # written at the end
        (out / name).unlink(missing_ok=True)
    return dirs


def run_demo(
    config: DemoConfig,
    *,
    stop_event: threading.Event | None = None,
    on_status: Callable[[str], None] | None = None,
    on_urls: Callable[[dict[str, str]], None] | None = None,
    on_note: Callable[[str], None] | None = None,
) -> dict:
    """Run the demo and write its results; returns the report (also in ``out_dir/report.json``).

    ``stop_event`` ends the run early (Ctrl-C); ``on_status`` receives the status table text every
    ``status_interval_s``; ``on_urls`` gets {name: page URL} once everyone is up (``config.serve``);
    ``on_note`` gets a line for the user when start-up takes long (the first compile of the kernels).
    Raises DemoError if a participant fails to start or dies.
    """
    from gleam_node import policy as policy_mod
    from protocol.bandwidth import parse_rate

    policy = policy_mod.get_policy(config.policy)  # both validated by DemoConfig
    bandwidth_bytes_per_s = parse_rate(config.bandwidth)

    stop_event = stop_event or threading.Event()
    out = Path(config.out_dir)
    dirs = _prepare_out_dir(out)
    ready_file = dirs["logs"] / "host.endpoint"
    node_ids = [f"node-{k}" for k in range(config.nodes)]
    ports = dict(zip(["host", *node_ids, SINGLE_NODE_ID], _free_ports(config.nodes + 2))) if config.serve else {}
    urls = {name: f"http://127.0.0.1:{port}/" for name, port in ports.items()}
    if not config.include_single:
        urls.pop(SINGLE_NODE_ID, None)
    host = _Child(
        "host",
        _entry_command("gleam_host.cli")
        + [
            "--bind",
            "tcp://127.0.0.1:*",
            "--ready-file",
            str(ready_file),
            "--log-level",
            config.log_level,
            "--stats-file",
            str(dirs["logs"] / "host-stats.json"),
            # Each node's budget at the host: room above its own cap (uncapped nodes: no budget).
            "--node-bandwidth",
            _node_budget(bandwidth_bytes_per_s),
        ]
        + (["--serve", f"127.0.0.1:{ports['host']}"] if config.serve else []),
        dirs["logs"] / "host.log",
        None,
    )
    azimuths = [360.0 * k / config.nodes for k in range(config.nodes)]
    nodes: list[_Child] = []
    warmer = None
    started_at = time.monotonic()
    epoch_s = time.time()
    try:
        host.start(stdout_path=dirs["logs"] / "host.stdout")
        if not _wait_for(
            ready_file.exists,
            timeout_s=config.startup_timeout_s,
            stop_event=stop_event,
            children=[host],
            what="the host's ready file",
        ):
            raise _Interrupted
        endpoint = ready_file.read_text(encoding="utf-8").strip()
        log.info("host is serving on %s", endpoint)
        for k, (node_id, azimuth) in enumerate(zip(node_ids, azimuths)):
            node_out = dirs["nodes"] / node_id
            nodes.append(
                _Child(
                    node_id,
                    _node_argv(
                        node_id,
                        _camera_spec(azimuth, config, epoch_s, k, room=True),
                        node_out,
                        config,
                        endpoint,
                        k,
                        serve_port=ports.get(node_id),
                    ),
                    dirs["logs"] / f"{node_id}.log",
                    node_out,
                )
            )
        if config.include_single:
            nodes.append(
                _Child(
                    SINGLE_NODE_ID,
                    _node_argv(
                        SINGLE_NODE_ID,
                        _camera_spec(azimuths[0], config, epoch_s),
                        dirs["single"],
                        config,
                        None,
                        serve_port=ports.get(SINGLE_NODE_ID),
                    ),
                    dirs["logs"] / f"{SINGLE_NODE_ID}.log",
                    dirs["single"],
                )
            )
        for node in nodes:
            node.start(stdout_path=dirs["logs"] / f"{node.name}.stdout")

        def all_up() -> bool:
            return all((n.out_dir / "stats.json").exists() for n in nodes)

        def progress() -> tuple:  # what the nodes have written so far (logs, outputs)
            return tuple(_size_or_0(n.log_path) + _size_or_0(n.out_dir / "stats.json") for n in nodes)

        if not _wait_for(
            all_up,
            timeout_s=config.startup_timeout_s,
            stop_event=stop_event,
            children=[host, *nodes],
            what="every node's first stats.json",
            progress=progress,
        ):
            raise _Interrupted
        run_started = time.monotonic()
        if config.warm_kernels:
            # Only now: the nodes start on numpy without numba, and a compile beside them would take
            # a core of two from their start (the first table came 5-8 s later with it running).
            warmer = _KernelWarmer(dirs["logs"], on_note)
            warmer.start()
        if urls and on_urls is not None:
            on_urls(urls)
        log.info(
            "all %d nodes are up after %.1f s; running for %.0f s",
            len(nodes),
            run_started - started_at,
            config.run_time_s,
        )
        previous: dict[str, tuple[float, dict | None]] = {}
        while True:
            elapsed = time.monotonic() - run_started
            rows = []
            now = time.monotonic()
            for node in nodes:
                stats = _read_json(node.out_dir / "stats.json")
                t_prev, s_prev = previous.get(node.name, (now, None))
                rows.append(status_from_stats(node.name, stats, s_prev, now - t_prev))
                if stats is not None:
                    previous[node.name] = (now, stats)
                    peers = _get(stats, "link", "peers")
                    if isinstance(peers, list):
                        # Final stats may list fewer: the peers leave at the same time on shutdown.
                        node.peers_seen.update(str(p) for p in peers)
                    map_nodes = _get(stats, "cubemap", "nodes")
                    if isinstance(map_nodes, list):
                        # Likewise the final map: a peer that stopped first has aged out of it.
                        node.map_nodes_seen.update(str(n) for n in map_nodes)
            if on_status is not None:
                on_status(format_status_table(rows, elapsed, config.run_time_s))
            for child in (host, *nodes):
                code = child.poll()
                if code is not None:
                    raise DemoError(
                        f"{child.name} exited with code {code} during the run; see {child.log_path}: {child.log_tail()}"
                    )
            remaining = config.run_time_s - elapsed
            if remaining <= 0:
                break
            if stop_event.wait(min(config.status_interval_s, remaining)):
                log.info("stopping early after %.1f s", time.monotonic() - run_started)
                break
        run_time_s = time.monotonic() - run_started
    except _Interrupted:
        run_time_s = 0.0
        log.info("stopped by the user before every node was up")
    finally:
        # Nodes first, so they leave the host cleanly; then the host.
        _stop_all(nodes, config.stop_timeout_s)
        _stop_all([host], config.stop_timeout_s)
        if warmer is not None:
            warmer.stop(config.stop_timeout_s)

    exit_codes = {c.name: c.exit_code for c in (host, *nodes)}
    failed = {name: code for name, code in exit_codes.items() if code != 0}
    report = build_report(config, policy, bandwidth_bytes_per_s, nodes, host, run_time_s, dirs)
    if urls:
        report["pages"] = urls
    from gleam_node.outputs.files import write_json_atomic

    write_json_atomic(out / "report.json", report)
    if failed:
        raise DemoError(
            "participants did not exit cleanly: "
            + ", ".join(f"{n} (code {c}, log {out / 'logs' / (n + '.log')})" for n, c in failed.items())
        )
    return report


class _Interrupted(Exception):
    pass


class _KernelWarmer:
    """``python -m gleam_node.fast_start`` beside the nodes, which start on the numpy kernels
    (``--kernels numpy-first --kernels-ready-file``); once it has compiled (or loaded) the numba
    kernels into the shared cache, ``kernels.ready`` tells the nodes to load and switch to them. A
    thread waits for it and tells the user when it takes long; if it fails, the nodes stay on
    numpy (slower updates, the same maps)."""

    def __init__(self, logs: Path, on_note: Callable[[str], None] | None, note_after_s: float = 8.0) -> None:
        self.child = _Child("kernels", [sys.executable, "-m", "gleam_node.fast_start"], logs / "kernels.log", None)
        self.ready_file = kernels_ready_file(logs)
        self._on_note = on_note or (lambda text: None)
        self._note_after_s = note_after_s
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self.ready_file.unlink(missing_ok=True)
        self.child.start()
        self._thread = threading.Thread(target=self._watch, name="gleam-demo-kernels", daemon=True)
        self._thread.start()

    def _watch(self) -> None:
        process = self.child.process
        started = time.monotonic()
        try:
            code = process.wait(timeout=self._note_after_s)
            noted = False
        except subprocess.TimeoutExpired:
            self._on_note(
                "the nodes run on the numpy kernels while the numba kernels compile (the first run "
                "after an install: about a minute on 2 cores); they switch once it is done"
            )
            noted = True
            code = process.wait()
        if code == 0:
            self.ready_file.write_text("compiled\n", encoding="utf-8")
            log.info("numba kernels ready after %.1f s", time.monotonic() - started)
            if noted:
                self._on_note(f"numba kernels compiled in {time.monotonic() - started:.0f} s: the nodes switch to them")
        elif code > 0:  # (negative: stopped by us at the end)
            self._on_note(
                f"compiling the numba kernels failed (code {code}; see {self.child.log_path}): the nodes "
                "stay on the numpy kernels"
            )

    def stop(self, timeout_s: float) -> None:
        _stop_all([self.child], timeout_s)
        if self._thread is not None:
            self._thread.join(timeout=1.0)


def kernels_ready_file(logs: Path) -> Path:
    """The file the demo writes once the numba kernels are compiled (the nodes' --kernels-ready-file)."""
    return logs / "kernels.ready"


def _size_or_0(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return 0


# ----------------------------------------------------------------------------- report and picture


def build_report(
    config: DemoConfig,
    policy,
    bandwidth_bytes_per_s: float,
    nodes: Sequence[_Child],
    host: _Child,
    run_time_s: float,
    dirs: dict[str, Path],
) -> dict:
    """report.json's content; also writes ground_truth.npz and comparison.png."""
    out = Path(config.out_dir)
    per_node: dict[str, dict] = {}
    estimates: dict[str, np.ndarray | None] = {}
    for node in nodes:
        stats = _read_json(node.out_dir / "stats.json") or {}
        entry = node_report(stats)
        entry["exit_code"] = node.exit_code
        entry["killed"] = node.killed
        entry["pid"] = None if node.process is None else node.process.pid
        if node.name != SINGLE_NODE_ID:
            entry["peers_seen"] = sorted(node.peers_seen)
            entry["map_nodes_seen"] = sorted(node.map_nodes_seen)
        entry["out_dir"] = str(node.out_dir)
        per_node[node.name] = entry
        faces = _load_faces(node.out_dir / "cubemap.npz")
        # Each map is on its own camera's colour scale, or on the room's reference when the node
        # samples nothing itself; the picture compares colours with the truth's.
        index = 0 if node.name == SINGLE_NODE_ID else int(node.name.rsplit("-", 1)[-1])
        gain = np.asarray(_node_camera(index, config).gain, dtype=np.float32)
        if _get(stats, "room_gains", "reference") == "room":
            cameras = [int(n.rsplit("-", 1)[-1]) for n in _get(stats, "room_gains", "log_gain", default={})]
            if cameras:
                gain = np.exp(np.mean(np.log([_node_camera(k, config).gain for k in cameras]), axis=0)).astype(
                    np.float32
                )
        estimates[node.name] = None if faces is None else faces / gain
    scene_times = [_num(_get(v, "quality", "scene_time_s")) for v in per_node.values()]
    scene_time_s = max((t for t in scene_times if t is not None), default=0.0)
    # The picture's truth at the estimates' own face size: a sharper truth would only show blur.
    truth = ground_truth_faces(config, policy.face_size, scene_time_s)
    np.savez_compressed(out / "ground_truth.npz", faces=truth)
    collaborating = {k: v for k, v in per_node.items() if k != SINGLE_NODE_ID}
    single = per_node.get(SINGLE_NODE_ID)
    collab_cov = [v["coverage"] for v in collaborating.values() if v.get("coverage") is not None]
    summary = {
        "mean_coverage_collaborating": float(np.mean(collab_cov)) if collab_cov else None,
        "coverage_single": single.get("coverage") if single else None,
    }
    if summary["mean_coverage_collaborating"] is not None and summary["coverage_single"] is not None:
        summary["collaboration_gain_coverage"] = summary["mean_coverage_collaborating"] - summary["coverage_single"]
    host_stats = _read_json(dirs["logs"] / "host-stats.json")
    report = {
        "config": {
            "nodes": config.nodes,
            "policy": policy.to_dict(),
            "bandwidth": config.bandwidth,
            "bandwidth_bytes_per_s": bandwidth_bytes_per_s,
            "environment": str(config.environment) if config.environment else None,
            "run_time_s": round(run_time_s, 3),
        },
        "summary": summary,
        "nodes": collaborating,
        "single": single,
        "host": {
            "exit_code": host.exit_code,
            "killed": host.killed,
            "pid": None if host.process is None else host.process.pid,
            "stats": host_stats,
        },
    }
    rows = _comparison_rows(truth, per_node, estimates)
    from gleam_node.outputs.preview import write_comparison_png

    title = f"gleam-demo: {config.nodes} nodes, {policy.name}, {config.bandwidth} per node, {run_time_s:.0f} s" + (
        f", {Path(config.environment).name}" if config.environment else ""
    )
    write_comparison_png(out / "comparison.png", rows, tile_px=config.comparison_tile_px, title=title)
    return report


def node_report(stats: dict) -> dict:
    """The per-node entry of report.json from a node's final stats.json."""
    quality = _get(stats, "quality") or {}
    times = _get(stats, "times_ms", default={}) or {}
    return {
        "coverage": _num(quality.get("coverage")),
        "coverage_own": _num(quality.get("coverage_own")),
        "psnr_linear_db": _num(quality.get("psnr_linear_db")),
        "psnr_log_db": _num(quality.get("psnr_log_db")),
        "dominant_light_error_deg": _num(quality.get("dominant_light_error_deg")),
        "sh9_error": _num(quality.get("sh9_irradiance_relative_error")),
        # Against the environment at full resolution: SH9 band powers (largest |error| of P1/P0,
        # P2/P0 over the channels) and the energy share of the brightest 2 % (estimate / truth).
        "sh9_band_power_max_error": _num(quality.get("sh9_band_power_max_error")),
        "bright_share_ratio": _num(quality.get("bright_energy_share_ratio")),
        "clipped_texels": _get(stats, "cubemap", "clipped_texels"),
        "bracket_range_stops": _get(stats, "camera_feed", "exposure", "bracket_range_stops"),
        "bracket_frames": _get(stats, "camera_feed", "exposure", "bracket"),
        "quality": quality,
        # Mean and sd per module, the thesis's Table 6.2 columns among them.
        "module_times_ms": {
            k: {"mean": v.get("mean"), "sd": v.get("sd"), "n": v.get("n")}
            for k, v in times.items()
            if isinstance(v, dict)
        },
        "update_interval_ms": _get(stats, "update_interval_ms"),
        "updates": _get(stats, "updates"),
        "samples": _get(stats, "samples"),
        "map_samples": _get(stats, "cubemap", "sample_count"),
        "map_nodes": _get(stats, "cubemap", "nodes"),
        "peers": _get(stats, "link", "peers"),
        "uplink_bytes_per_s": _get(stats, "link", "uplink_bytes_per_s"),
        "bytes_sent": _get(stats, "link", "bytes_sent"),
        "bytes_received": _get(stats, "link", "bytes_received"),
        "stop_reason": _get(stats, "stop_reason"),
    }


def _load_faces(path: Path) -> np.ndarray | None:
    try:
        with np.load(path) as data:
            faces = np.asarray(data["faces"], dtype=np.float32)
    except (OSError, KeyError, ValueError):
        return None
    return faces


def ground_truth_faces(config: DemoConfig, face_size: int, time_s: float = 0.0) -> np.ndarray:
    """The synthetic scene's cubemap (6, R, R, 3) float32 in the target frame at scene time ``time_s``.

    Built from the same camera spec the nodes got, so it is the scene they see (environment file,
    lamp switching off, ...).
    """
    from gleam_node import synthetic

    spec = _camera_spec(0.0, config, epoch_s=0.0)
    camera = synthetic.SyntheticCamera(synthetic.SyntheticConfig.from_options(spec.split(":", 1)[1]))
    try:
        return np.asarray(camera.scene.ground_truth_cubemap(face_size, time_s), dtype=np.float32)
    finally:
        camera.close()


def _comparison_rows(truth: np.ndarray, per_node: dict[str, dict], estimates: dict[str, np.ndarray | None]):
    from gleam_node.outputs.preview import PreviewRow

    def metrics_line(entry: dict) -> str:
        parts = []
        if entry.get("coverage") is not None:
            parts.append(f"coverage {100 * entry['coverage']:.0f}%")
        psnr_log = _num(_get(entry, "quality", "psnr_log_db"))
        if psnr_log is not None:
            parts.append(f"PSNR(log) {psnr_log:.1f} dB")
        return ", ".join(parts) or "no quality figures"

    def light_line(entry: dict) -> str:
        parts = []
        if entry.get("dominant_light_error_deg") is not None:
            parts.append(f"light err {entry['dominant_light_error_deg']:.1f} deg")
        if entry.get("sh9_error") is not None:
            parts.append(f"SH9 err {100 * entry['sh9_error']:.0f}%")
        return ", ".join(parts)

    def energy_line(entry: dict) -> str:
        parts = []
        if entry.get("sh9_band_power_max_error") is not None:
            parts.append(f"SH9 bands {100 * entry['sh9_band_power_max_error']:.0f}%")
        if entry.get("bright_share_ratio") is not None:
            parts.append(f"bright 2% x{entry['bright_share_ratio']:.2f}")
        if entry.get("clipped_texels"):
            parts.append(f"{entry['clipped_texels']} clipped")
        return ", ".join(parts)

    rows = [PreviewRow(("ground truth", "synthetic scene"), truth)]
    order = [SINGLE_NODE_ID] + sorted(k for k in per_node if k != SINGLE_NODE_ID)
    for name in order:
        if name not in per_node:
            continue
        entry = per_node[name]
        heading = "single node (alone)" if name == SINGLE_NODE_ID else f"{name} (collaborating)"
        sources = entry.get("map_nodes") or []
        provenance = f"{entry.get('map_samples') or 0} samples from {len(sources)} node(s)"
        rows.append(
            PreviewRow(
                (heading, metrics_line(entry), light_line(entry), energy_line(entry), provenance), estimates.get(name)
            )
        )
    return rows


def format_final_table(report: dict) -> str:
    """The final figures of every node (the lone node first) as a text table."""

    def f(value, fmt: str, scale: float = 1.0, suffix: str = "") -> str:
        width = int(fmt.split(".")[0])
        return "-".rjust(width + len(suffix)) if value is None else format(value * scale, fmt) + suffix

    lines = [
        f"{'node':<10} {'coverage':>9} {'PSNR(log)':>12} {'light err':>10} {'SH9 err':>8} {'SH9 bands':>9} "
        f"{'bright 2%':>9} {'bracket':>9} {'map samples':>11}"
    ]
    entries = ([(SINGLE_NODE_ID, report["single"])] if report.get("single") else []) + sorted(report["nodes"].items())
    for name, e in entries:
        frames, stops = e.get("bracket_frames"), _num(e.get("bracket_range_stops"))
        bracket = "-" if not frames else f"{frames}" + (f"/{stops:.0f}st" if stops is not None and frames > 1 else "")
        lines.append(
            f"{name:<10} {f(e.get('coverage'), '8.1f', 100.0, '%')} {f(e.get('psnr_log_db'), '9.1f', 1.0, ' dB')} "
            f"{f(e.get('dominant_light_error_deg'), '9.1f', 1.0, '°')} {f(e.get('sh9_error'), '7.0f', 100.0, '%')} "
            f"{f(e.get('sh9_band_power_max_error'), '8.0f', 100.0, '%')} "
            f"{f(e.get('bright_share_ratio'), '8.2f', 1.0, 'x')} {bracket:>9} {f(e.get('map_samples'), '11.0f')}"
        )
    return "\n".join(lines)


# ----------------------------------------------------------------------------- CLI


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2 (argparse's default prints the usage first)
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="gleam-demo",
        description="Run a gleam host, N collaborating nodes and one lone node on this machine with synthetic "
        "cameras, then write report.json and comparison.png.",
    )
    parser.add_argument("--nodes", type=int, default=DEFAULT_NODES, help="collaborating nodes (default 3)")
    parser.add_argument("--policy", default=DEFAULT_POLICY, help="policy preset for every node (default coverage-4)")
    parser.add_argument("--bandwidth", default=DEFAULT_BANDWIDTH, help="each node's uplink cap (default 64kB/s)")
    parser.add_argument(
        "--environment",
        type=Path,
        default=None,
        metavar="FILE",
        help="HDR environment for the synthetic scene (cross, angular map, equirect, face folder)",
    )
    parser.add_argument("--out", type=Path, default=Path(DEFAULT_OUT), help="results folder (default ./gleam-results)")
    parser.add_argument(
        "--seconds",
        type=float,
        default=DEFAULT_RUN_TIME_S,
        help="run time once every node is up (default 20); Ctrl-C stops earlier",
    )
    parser.add_argument(
        "--camera-options",
        default="",
        metavar="K=V,...",
        help='extra synthetic camera options for every node, e.g. "ldr=0" (HDR cameras), '
        '"jitter=1,noise=0.01", "orbit=10" (degrees per second)',
    )
    parser.add_argument(
        "--bracket",
        type=bracket_arg,
        default="auto",
        metavar="N|auto",
        help="exposure bracket of the 8-bit cameras: auto (default: as many exposures as the target "
        "needs), N frames --bracket-stops apart, 1 = no bracketing",
    )
    parser.add_argument(
        "--bracket-stops",
        type=float,
        default=4.0,
        metavar="S",
        help="stops between them (default 4; with auto: the most between two frames)",
    )
    parser.add_argument("--same-exposure", action="store_true", help="every node at the same exposure")
    parser.add_argument("--same-gain", action="store_true", help="every node's camera with the same colour gain")
    parser.add_argument(
        "--log-level",
        default="WARNING",
        help="the demo's own console log level (default WARNING); every process's log in logs/ "
        "is at INFO (DEBUG with --log-level DEBUG)",
    )
    parser.add_argument("--quiet", action="store_true", help="no live status table")
    parser.add_argument(
        "--serve",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="serve every node's viewer page and the host's dashboard on loopback and print "
        "their URLs (default on; --no-serve: none)",
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:

    args = build_parser().parse_args(join_flag_values(list(sys.argv[1:] if argv is None else argv), ("--bandwidth",)))
    level = getattr(logging, str(args.log_level).upper(), None)
    if not isinstance(level, int):
        print(f"gleam-demo: --log-level {args.log_level!r} is not a log level", file=sys.stderr)
        return 2
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        config = DemoConfig(
            out_dir=args.out,
            nodes=args.nodes,
            policy=args.policy,
            bandwidth=args.bandwidth,
            environment=args.environment,
            run_time_s=args.seconds,
            camera_options=args.camera_options,
            # The children's logs go to files: INFO there, whatever the console shows.
            log_level="DEBUG" if level <= logging.DEBUG else "INFO",
            bracket=args.bracket,
            bracket_stops=args.bracket_stops,
            vary_exposure=not args.same_exposure,
            vary_gain=not args.same_gain,
            serve=args.serve,
        )
    except DemoError as exc:
        print(f"gleam-demo: {exc}", file=sys.stderr)
        return 2

    stop_event = threading.Event()

    def on_signal(signum, _frame):
        stop_event.set()

    previous_handlers = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    tty = sys.stdout.isatty()
    shown_lines = 0

    def show(table: str) -> None:
        nonlocal shown_lines
        if tty and shown_lines:
            sys.stdout.write(f"\x1b[{shown_lines}F\x1b[J")  # redraw the table in place
        sys.stdout.write(table + "\n")
        sys.stdout.flush()
        shown_lines = table.count("\n") + 1

    def print_urls(urls: dict[str, str]) -> None:
        nonlocal shown_lines
        print(
            "live pages (while the demo runs): " + "  ".join(f"{name} {url}" for name, url in urls.items()), flush=True
        )
        shown_lines = 0  # the status table starts below

    try:
        report = run_demo(
            config,
            stop_event=stop_event,
            on_status=None if args.quiet else show,
            on_urls=print_urls,
            on_note=lambda text: print(f"gleam-demo: {text}", flush=True),
        )
    except DemoError as exc:
        print(f"gleam-demo: {exc}", file=sys.stderr)
        return 1
    finally:
        for s, handler in previous_handlers.items():
            signal.signal(s, handler)
    summary = report["summary"]
    out = Path(config.out_dir)
    print(format_final_table(report))
    print(f"results in {out}/: report.json, comparison.png (the picture), nodes/, single/, logs/")
    if summary.get("mean_coverage_collaborating") is not None and summary.get("coverage_single") is not None:
        print(
            f"coverage: {100 * summary['mean_coverage_collaborating']:.1f}% per collaborating node "
            f"(mean of {config.nodes}) vs {100 * summary['coverage_single']:.1f}% alone"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
