"""``gleam-node``: run a node, print an ArUco marker, or calibrate a camera.

    gleam-node [run] --camera SOURCE [--target FILE.toml | --ball auto|X,Y,R] [--intrinsics FILE | --fov-deg F]
        [--host tcp://127.0.0.1:PORT | --host auto | --host-ready-file PATH] [--node-id ID]
        [--policy NAME | --policy-file FILE] [--bandwidth RATE] [--out DIR]
        [--seconds S | --frames N | --once] [--frame target|y-up]
        [--curve-secret-key FILE --curve-server-key FILE] [--serve [HOST:]PORT] [--log-level INFO]
    gleam-node marker --dictionary DICT_4X4_50 --id 0 --out marker.png [--size-px 800] [--side-m 0.10]
    gleam-node calibrate --camera SOURCE --out intrinsics.yaml [--squares-x 5 --squares-y 7 ...]
    gleam-node policies        # list the named policies
    gleam-node hosts [--timeout-s 2] [--target-id ID] [--curve-server-key FILE] [--json]
    gleam-node response --camera "bracket/*.jpg" --out response.json [--method debevec|robertson]

Exposure: ``--exposure E`` (webcams: manual exposure in the driver's units), ``--bracket N`` (merge
every N frames into one HDR frame; photos take their exposures from EXIF), ``--bracket-stops S``
(webcams and synthetic: cycle N exposures S stops apart), ``--bracket auto`` (live sources: the
exposures the target needs, gleam_node.capture.auto_bracket), ``--response FILE`` (camera response
instead of sRGB). stats.json ``camera_feed.exposure`` counts frames of unknown exposure and gives
the bracket (``bracket``, ``bracket_range_stops``, ``target_clipped_pixels``, ...).

``--host auto`` listens for gleam-hosts on the local networks (mDNS/DNS-SD, ``_gleam._tcp``) for
``--discovery-timeout-s`` (2 s, while the camera opens) and joins the one that serves the node's
target, logging which; none or several is one line naming them, exit 2. With
``--curve-server-key`` only a host advertising that key is taken. ``gleam-node hosts`` lists what
it hears.

Exit codes: 0 success (also after SIGINT/SIGTERM, within 2 s even during a long computation: the
final outputs and stats are written, each file whole), 1 the run failed (e.g. ``--once`` on a frame
where the target was not found, or stopped before its map; a camera source that stopped working),
2 bad flags or input files, including a finite source that never gives a frame (one line on stderr
naming what and where).

stats.json (in --out, rewritten atomically about once a second): ``times_ms`` per module (capture,
pose, sampling, network, receive, composition, outputs, update_total, update_interval: n, mean, sd,
max in ms — the thesis's Table 6.2 columns are sampling, network and composition),
``update_interval_ms`` (target and achieved), ``samples`` (sent/received), ``link`` (bytes and lists
sent/received, uplink_bytes_per_s, peers, drops, rejoins), ``cubemap`` (sample count, nodes, newest/
oldest sample age in ms), ``scheduler`` (samples per list, what limits it, AIMD scale), ``camera_feed``
(frames read, ``wraps`` of a finite source, errors, ``exposure``: frames of known/unknown exposure,
bracket, response), ``peer_gains`` (per peer: ``gain`` per channel, ``sigma_log``, ``texels``,
``state``), ``pose_failures`` by reason and, for synthetic
cameras, ``quality`` against the scene's ground truth (``psnr_log_db`` is the PSNR to read;
``psnr_linear_db`` is ruled by the sun's few texels); with ``--ball``, ``ball`` (the circle x, y, r
in pixels, its mirror-ball score and the score's parts, how it was found, orthographic or not).

``--camera synthetic[:k=v,...]`` renders gleam_node.synthetic's scene (options in docs/demo.md and in
gleam_node.capture.camera); with ``--target FILE`` it draws that target's marker and object.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import pathlib
import re
import signal
import socket
import sys

from gleam_common.cli_args import bracket_arg, join_flag_values

log = logging.getLogger(__name__)

SUBCOMMANDS = ("run", "marker", "calibrate", "policies", "response", "hosts")


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2 (argparse's default prints usage first)
        raise _UsageError(message)  # main() puts "gleam-node CMD: error:" in front


class _UsageError(Exception):
    pass


# Flags whose value may start with "-" (a mistyped negative rate): argparse takes "-5kB/s" for an
# unknown option and says only "expected one argument".
RATE_FLAGS = ("--bandwidth", "--downlink-bandwidth")


def _default_node_id() -> str:
    host = re.sub(r"[^A-Za-z0-9_.-]", "-", socket.gethostname())[:40] or "node"
    return f"{host}-{os.getpid()}"


def _run_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="gleam-node run", description="Run a gleam node (capture, share, compose).")
    p.add_argument("--camera", required=True, help='"0", a video/image/folder/glob, a URL, or "synthetic[:k=v,...]"')
    t = p.add_mutually_exclusive_group()
    t.add_argument("--target", type=pathlib.Path, help="target TOML (marker/board/static pose + object)")
    t.add_argument(
        "--ball",
        help='a chrome ball without a marker: "auto" (find it) or X,Y,R in pixels; the map is in the camera frame',
    )
    g = p.add_mutually_exclusive_group()
    g.add_argument("--intrinsics", type=pathlib.Path, help="OpenCV YAML/JSON camera intrinsics")
    g.add_argument("--fov-deg", type=float, help="horizontal field of view if no intrinsics file")
    p.add_argument("--camera-size", help="WxH to request from / resize the camera to")
    p.add_argument("--camera-fps", type=float)
    p.add_argument(
        "--exposure",
        type=float,
        help="manual exposure in the camera driver's units (auto-exposure off); photos take theirs from EXIF",
    )
    p.add_argument(
        "--bracket",
        type=bracket_arg,
        default=1,
        metavar="N|auto",
        help="merge every N frames into one HDR frame; auto (webcams, streams, synthetic): as many "
        "exposures as the target needs, from --exposure, whole stops within the camera's range",
    )
    p.add_argument(
        "--bracket-stops",
        type=float,
        metavar="S",
        help="webcams/synthetic: cycle the exposure over N settings S stops apart around --exposure "
        "(with --bracket auto: the most stops between two frames, default 4)",
    )
    p.add_argument(
        "--no-peer-gains",
        action="store_true",
        help="compose peers' samples as they come (no relative gain estimate per peer)",
    )
    p.add_argument(
        "--response",
        type=pathlib.Path,
        metavar="FILE",
        help="camera response JSON from gleam-node response (default: sRGB)",
    )
    h = p.add_mutually_exclusive_group()
    h.add_argument(
        "--host",
        help="gleam-host endpoint, e.g. tcp://127.0.0.1:5555, or auto: find the host of "
        "the target over mDNS/DNS-SD (omit: standalone)",
    )
    h.add_argument("--host-ready-file", type=pathlib.Path, help="read the endpoint from gleam-host --ready-file")
    p.add_argument(
        "--discovery-timeout-s",
        type=float,
        default=2.0,
        help="--host auto: listen for hosts this long (default %(default)s)",
    )
    p.add_argument("--node-id", default=None, help="1-64 chars of [A-Za-z0-9_.-] (default: hostname-pid)")
    pol = p.add_mutually_exclusive_group()
    pol.add_argument("--policy", default=None, help="a named policy (gleam-node policies)")
    pol.add_argument("--policy-file", type=pathlib.Path, help="a policy TOML file")
    p.add_argument("--bandwidth", default="0", help='link cap, e.g. "64kB/s", "512kbit/s", "0" = uncapped')
    p.add_argument("--downlink-bandwidth", default=None, help="downlink cap if different from --bandwidth")
    p.add_argument("--out", type=pathlib.Path, help="output folder (cubemap, images, stats.json)")
    b = p.add_mutually_exclusive_group()
    b.add_argument("--seconds", type=float, help="stop after this many seconds")
    b.add_argument("--frames", type=int, help="stop after this many sampled frames")
    b.add_argument("--once", action="store_true", help="one frame: sample, compose, write, exit")
    p.add_argument("--frame", choices=("target", "y-up"), default="target", help="frame of the written cubemap")
    p.add_argument("--curve-secret-key", type=pathlib.Path)
    p.add_argument("--curve-server-key", type=pathlib.Path)
    p.add_argument("--status-interval-s", type=float, default=5.0)
    p.add_argument("--stats-interval-s", type=float, default=1.0)
    p.add_argument("--write-interval-s", type=float, default=1.0, help="how often outputs are rewritten")
    p.add_argument("--no-quality", action="store_true", help="skip the ground-truth comparison (synthetic)")
    p.add_argument(
        "--kernels",
        choices=("auto", "numba", "numpy", "numpy-first"),
        default="auto",
        help="sampling and composition kernels: numba, numpy, or auto (default: numpy for --once, "
        "which then never imports numba; numba otherwise); numpy-first: start on numpy and "
        "switch to numba once its kernels are loaded (in the background)",
    )
    p.add_argument(
        "--kernels-ready-file",
        type=pathlib.Path,
        default=None,
        metavar="FILE",
        help="with --kernels numpy-first: load the numba kernels only once FILE exists (another "
        "process compiles them into the shared cache meanwhile)",
    )
    p.add_argument(
        "--list-encoding",
        choices=("auto", "hpx_lc_rice", "oct16_rgb9e5"),
        default="auto",
        help="block encoding of our sample lists: auto (default: the densest the host takes), "
        "hpx_lc_rice (3-4.5 bytes a sample) or oct16_rgb9e5 (8 bytes, every host takes it)",
    )
    p.add_argument("--quality-interval-s", type=float, default=2.0, help="ground-truth comparison period")
    p.add_argument(
        "--serve",
        metavar="[HOST:]PORT",
        default=None,
        help="serve the viewer page, /ws map stream and /api/state (loopback unless HOST is given)",
    )
    p.add_argument("--log-level", default="INFO")
    return p


def _size(text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m:
        raise ValueError(f"--camera-size {text!r}: expected WxH, e.g. 640x480")
    return int(m.group(1)), int(m.group(2))


def build_config(args: argparse.Namespace):
    """NodeConfig from parsed ``run`` flags (ValueError naming the flag on bad values)."""
    from gleam_node.config import NodeConfig
    from gleam_node.policy import DEFAULT_POLICY, get_policy, load_policy_file
    from protocol.bandwidth import parse_rate

    policy = load_policy_file(args.policy_file) if args.policy_file else get_policy(args.policy or DEFAULT_POLICY)
    try:
        bandwidth = parse_rate(args.bandwidth)
    except ValueError as exc:
        raise ValueError(f"--bandwidth: {exc}") from None
    try:
        downlink = None if args.downlink_bandwidth is None else parse_rate(args.downlink_bandwidth)
    except ValueError as exc:
        raise ValueError(f"--downlink-bandwidth: {exc}") from None
    if args.ball is not None:
        from gleam_node.pose.ballfinder import parse_ball_spec

        parse_ball_spec(args.ball)  # ValueError naming --ball
    node_id = args.node_id or _default_node_id()
    if not re.fullmatch(r"[A-Za-z0-9_.-]{1,64}", node_id):
        raise ValueError(f"--node-id {node_id!r}: use 1-64 characters of A-Z a-z 0-9 _ . -")
    # ZeroMQ would only refuse a malformed endpoint inside the running link.
    if not args.discovery_timeout_s > 0:
        raise ValueError(f"--discovery-timeout-s {args.discovery_timeout_s}: must be > 0")
    if (
        args.host is not None
        and args.host != "auto"
        and not re.fullmatch(r"tcp://(\[[0-9A-Fa-f:.]+\]|[^:/\s]+):\d{1,5}|ipc://\S+", args.host)
    ):
        raise ValueError(f"--host {args.host!r}: expected tcp://HOST:PORT (or ipc://PATH)")
    if args.host is not None and args.host.startswith("tcp://") and not 1 <= int(args.host.rsplit(":", 1)[1]) <= 65535:
        raise ValueError(f"--host {args.host!r}: port {args.host.rsplit(':', 1)[1]} is not 1-65535")
    auto = args.bracket == "auto"
    bracket = 3 if auto else args.bracket  # auto starts as 3 frames --bracket-stops apart
    if not 1 <= bracket <= 16:
        raise ValueError(f"--bracket {args.bracket}: use 1..16 frames or auto")
    if args.bracket_stops is not None and not (1 if auto else 0) < args.bracket_stops <= 8:
        raise ValueError(
            f"--bracket-stops {args.bracket_stops}: use a number of stops in "
            f"{'[1, 8] with --bracket auto' if auto else '(0, 8]'}"
        )
    if args.bracket_stops is not None and bracket < 2:
        raise ValueError("--bracket-stops needs --bracket N (N >= 2)")
    if args.exposure is not None and not (args.exposure == args.exposure and abs(args.exposure) < 1e9):
        raise ValueError(f"--exposure {args.exposure}: not a number")
    if args.bracket_stops is not None and args.exposure is None and not str(args.camera).startswith("synthetic"):
        raise ValueError("--bracket-stops needs --exposure (the middle exposure, in the camera driver's units)")
    for flag in ("intrinsics", "target", "policy_file", "curve_secret_key", "curve_server_key", "response"):
        path = getattr(args, flag)
        if path is not None and not path.is_file():
            raise ValueError(f"--{flag.replace('_', '-')} {path}: no such file")
    if args.out is not None:
        from gleam_node.outputs.files import check_output_dir

        check_output_dir(args.out)  # now, not after the camera is up and the first map is composed
    return NodeConfig(
        camera=args.camera,
        node_id=node_id,
        policy=policy,
        target_path=args.target,
        ball=args.ball,
        intrinsics_path=args.intrinsics,
        fov_deg=args.fov_deg,
        camera_size=_size(args.camera_size),
        camera_fps=args.camera_fps,
        host=args.host,
        host_ready_file=args.host_ready_file,
        discovery_timeout_s=args.discovery_timeout_s,
        bandwidth_bytes_per_s=bandwidth,
        downlink_bytes_per_s=downlink,
        out_dir=args.out,
        seconds=args.seconds,
        frames=args.frames,
        once=args.once,
        output_frame="y_up" if args.frame == "y-up" else "target",
        curve_secret_key=args.curve_secret_key,
        curve_server_key=args.curve_server_key,
        status_interval_s=args.status_interval_s,
        stats_interval_s=args.stats_interval_s,
        write_interval_s=args.write_interval_s,
        quality=not args.no_quality,
        kernels=args.kernels,
        kernels_ready_file=args.kernels_ready_file,
        quality_interval_s=args.quality_interval_s,
        exposure=args.exposure,
        bracket=bracket,
        bracket_auto=auto,
        bracket_stops=args.bracket_stops,
        response_path=args.response,
        peer_gains=not args.no_peer_gains,
        list_encoding=args.list_encoding,
    )


async def _serve(runtime, serve_address: tuple[str, int] | None = None) -> int:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, runtime.request_stop, signal.Signals(sig).name)
        except (NotImplementedError, RuntimeError):  # not the main thread / not POSIX
            pass
    if serve_address is None:
        return await runtime.run()
    from gleam_node.viewer.server import ViewerServer

    viewer = ViewerServer(runtime, *serve_address)
    try:
        await viewer.start()
    except OSError as exc:
        raise ValueError(f"--serve {serve_address[0]}:{serve_address[1]}: {exc.strerror or exc}") from None
    try:
        return await runtime.run()
    finally:
        await viewer.stop()


def _cmd_run(argv: list[str]) -> int:
    args = _run_parser().parse_args(join_flag_values(argv, RATE_FLAGS))
    _setup_logging(args.log_level)
    config = build_config(args)
    from gleam_node import fast_start

    if config.once:  # one photo's frame-sized arrays, freed stage by stage: one heap holds them all
        from gleam_node.heap import one_arena

        one_arena()

    serve_address = None
    if args.serve is not None:  # the viewer's aiohttp takes ~0.15 s to import: only when serving
        from gleam_common.http import parse_serve_address

        serve_address = parse_serve_address(args.serve)
    with fast_start.gc_paused(config.once):  # a single shot ends before cyclic garbage matters
        from gleam_node.runtime import NodeRuntime

        if config.kernel_backend == "numba":
            fast_start.skip_numba_blas_probe()  # ~0.1 s less before the first kernel loads
        runtime = NodeRuntime(config)
        code = asyncio.run(_serve(runtime, serve_address))
    failure = runtime.stats().get("failure") if code else None
    if failure:
        print(f"gleam-node: {failure}", file=sys.stderr)
    return code


def _cmd_marker(argv: list[str]) -> int:
    p = _Parser(prog="gleam-node marker", description="Write a printable ArUco marker image.")
    p.add_argument("--dictionary", default="DICT_4X4_50")
    p.add_argument("--id", type=int, default=0, dest="marker_id")
    p.add_argument("--out", type=pathlib.Path, required=True)
    p.add_argument("--size-px", type=int, default=800, help="the black square's width in pixels (plus a white margin)")
    p.add_argument(
        "--side-m", type=float, help="the target's side_m: write the DPI that prints the black square so wide"
    )
    p.add_argument("--border-bits", type=int, default=1)
    p.add_argument("--log-level", default="INFO")
    args = p.parse_args(argv)
    _setup_logging(args.log_level)
    from gleam_node.pose import markers

    written = markers.write_marker_png(
        args.out,
        args.dictionary,
        args.marker_id,
        size_px=args.size_px,
        border_bits=args.border_bits,
        side_m=args.side_m,
    )
    print(written.instructions(args.side_m))
    return 0


def _cmd_calibrate(argv: list[str]) -> int:
    p = _Parser(prog="gleam-node calibrate", description="Calibrate a camera from ChArUco board views.")
    p.add_argument("--camera", required=True)
    p.add_argument("--out", type=pathlib.Path, required=True)
    p.add_argument("--squares-x", type=int, default=5)
    p.add_argument("--squares-y", type=int, default=7)
    p.add_argument("--square-m", type=float, default=0.04)
    p.add_argument("--marker-m", type=float, default=0.02)
    p.add_argument("--dictionary", default=None, help="the board's markers (default DICT_5X5_100: not the targets')")
    p.add_argument("--max-views", type=int, default=40, help="board views used (spread over the source)")
    p.add_argument("--timeout-s", type=float, default=120.0, help="live cameras: stop collecting after this")
    p.add_argument("--log-level", default="INFO")
    args = p.parse_args(argv)
    _setup_logging(args.log_level)
    from gleam_node.pose import calibration
    from gleam_node.capture.intrinsics import save_intrinsics
    from gleam_node.pose.target import BOARD_DICTIONARY, MARKER_DICTIONARY, BoardSpec, aruco_dictionary

    args.dictionary = args.dictionary or BOARD_DICTIONARY
    aruco_dictionary(args.dictionary)  # TargetError naming the dictionary if unknown
    if args.dictionary.upper().removeprefix("DICT_") == MARKER_DICTIONARY.removeprefix("DICT_"):
        log.warning(
            "the board's markers (%s ids 0-%d) are also target markers (the examples use %s ids 0 and 1): "
            "keep the board out of running nodes' view, or use the default %s",
            args.dictionary,
            (args.squares_x * args.squares_y) // 2 - 1,
            MARKER_DICTIONARY,
            BOARD_DICTIONARY,
        )
    if args.marker_m >= args.square_m:
        raise ValueError(f"--marker-m {args.marker_m} must be smaller than --square-m {args.square_m}")
    board = BoardSpec(
        dictionary=args.dictionary,
        squares_x=args.squares_x,
        squares_y=args.squares_y,
        square_m=args.square_m,
        marker_m=args.marker_m,
    )
    intr, rms_px = calibration.calibrate_from_source(
        args.camera, board, max_views=args.max_views, timeout_s=args.timeout_s
    )
    save_intrinsics(args.out, intr, rms_px=rms_px)
    print(f"{args.out}: {intr.width}x{intr.height}, fx {intr.camera_matrix[0, 0]:.1f} px, rms {rms_px:.3f} px")
    return 0


def _cmd_response(argv: list[str]) -> int:
    p = _Parser(
        prog="gleam-node response", description="Recover a camera's response curve from a bracket of one static view."
    )
    p.add_argument("--camera", required=True, help="the bracket: a glob or folder of photos with EXIF exposure")
    p.add_argument("--out", type=pathlib.Path, required=True, help="response JSON to write")
    p.add_argument("--method", choices=("debevec", "robertson"), default="debevec")
    p.add_argument("--max-frames", type=int, default=16)
    p.add_argument("--log-level", default="INFO")
    args = p.parse_args(argv)
    _setup_logging(args.log_level)
    from gleam_node.capture.camera import open_camera
    from gleam_node.capture.response import recover_from_frames, save_response, srgb_response

    frames = []
    with open_camera(args.camera) as source:
        while len(frames) < args.max_frames:
            frame = source.read()
            if frame is None:
                break
            frames.append(frame)
    response = recover_from_frames(frames, method=args.method)
    save_response(args.out, response)
    srgb = srgb_response().linear
    mid = response.linear[128] / srgb[128]
    print(
        f"{args.out}: {args.method} response from {len(frames)} frames; linear value of level 64 / 128 / 192 "
        f"vs sRGB: "
        + " / ".join(f"{float((response.linear[i] / srgb[i]).mean()):.3f}" for i in (64, 128, 192))
        + f" (per channel at 128: {', '.join(f'{v:.3f}' for v in mid)})"
    )
    return 0


def _cmd_policies(argv: list[str]) -> int:
    from gleam_node.policy import DEFAULT_POLICY, get_policy, policy_names

    _Parser(prog="gleam-node policies").parse_args(argv)
    print("name          priority    samples  skip  age_ms  interval_ms  face  radius")
    for name in policy_names():
        p = get_policy(name)
        mark = " (default)" if name == DEFAULT_POLICY else ""
        print(
            f"{p.name:<13} {p.priority:<11} {p.samples_per_list:>7} {p.skip_pixels:>5} {p.max_age_ms:>7} "
            f"{p.update_interval_ms:>12} {p.face_size:>5} {p.radius_texels:>7}{mark}"
        )
    return 0


def _cmd_hosts(argv: list[str]) -> int:
    p = _Parser(prog="gleam-node hosts", description="List the gleam-hosts that answer over mDNS/DNS-SD.")
    p.add_argument("--timeout-s", type=float, default=2.0, help="listen this long (default %(default)s)")
    p.add_argument("--target-id", help="also say which host `--host auto` would take for this target id")
    p.add_argument("--curve-server-key", type=pathlib.Path, help="... given this --curve-server-key")
    p.add_argument("--json", action="store_true", help="one JSON document instead of the table")
    p.add_argument("--log-level", default="WARNING")
    args = p.parse_args(argv)
    _setup_logging(args.log_level)
    if not args.timeout_s > 0:
        raise ValueError(f"--timeout-s {args.timeout_s}: must be > 0")
    if args.curve_server_key is not None and not args.curve_server_key.is_file():
        raise ValueError(f"--curve-server-key {args.curve_server_key}: no such file")
    import dataclasses
    import json

    from gleam_node.discovery import HostDiscoveryError, browse_hosts, find_host

    browse = asyncio.run(browse_hosts(args.timeout_s))
    verdict = None
    if args.target_id is not None:
        try:
            verdict = (
                f"--host auto for {args.target_id!r}: {find_host(browse, args.target_id, args.curve_server_key)[0]}"
            )
        except HostDiscoveryError as exc:
            verdict = str(exc)  # "--host auto: ..." naming what was seen
    if args.json:
        print(
            json.dumps(
                {
                    "hosts": [dataclasses.asdict(h) for h in browse.hosts],
                    "rejected": browse.rejected,
                    "timeout_s": args.timeout_s,
                    "target_id": args.target_id,
                    "choice": verdict,
                },
                indent=1,
            )
        )
        return 0
    if not browse.hosts:
        print(f"no gleam-host answered within {args.timeout_s:g} s", file=sys.stderr)
    else:
        print(f"{'name':<24} {'endpoint':<24} {'proto':<5} {'curve key':<16}  targets")
    for h in browse.hosts:
        print(
            f"{h.name:<24} {h.endpoint():<24} v{h.protocol_version:<4} {(h.key_fingerprint or '-')[:16]:<16}  "
            f"{','.join(h.targets)}" + (f"  (also {', '.join(h.addresses[1:])})" if len(h.addresses) > 1 else "")
        )
    if browse.rejected:
        print(f"unusable advertisements: {json.dumps(browse.rejected)}", file=sys.stderr)
    if verdict is not None:
        print(verdict)
    return 0


def _setup_logging(level: str) -> None:
    lvl = logging.getLevelName(str(level).upper())
    if not isinstance(lvl, int):
        raise ValueError(f"--log-level {level!r}: use DEBUG, INFO, WARNING or ERROR")
    logging.basicConfig(level=lvl, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)


def _input_errors() -> tuple[type[BaseException], ...]:
    """Exception types that mean bad user input (turned into one line and exit 2)."""
    kinds: list[type[BaseException]] = [ValueError, FileNotFoundError, IsADirectoryError, _UsageError]
    for mod, name in (
        ("gleam_node.pose.target", "TargetError"),
        ("gleam_node.capture.intrinsics", "IntrinsicsError"),
        ("gleam_node.capture.camera", "CameraError"),
        ("gleam_node.mapping.envmaps", "EnvironmentFileError"),
        ("gleam_node.pose.calibration", "CalibrationError"),
        ("gleam_node.pose.markers", "MarkerError"),
        ("gleam_common.keys", "KeyFileError"),
    ):
        try:
            module = __import__(mod, fromlist=[name])
        except Exception:  # noqa: BLE001 - a module that is absent or broken adds no error type
            continue
        kind = getattr(module, name, None)
        if isinstance(kind, type) and issubclass(kind, BaseException):
            kinds.append(kind)
    return tuple(kinds)


def main(argv: list[str] | None = None) -> int:
    code = _main(argv)
    if argv is None:  # the program itself (not a caller in-process): exit without the final GC walk
        from gleam_node.fast_start import freeze_for_exit
        from gleam_node.worker import work_running

        freeze_for_exit()
        if work_running():  # a stop left a long stage call running (gleam_node.worker): do not wait for it
            logging.shutdown()
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(code)
    return code


def _main(argv: list[str] | None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    cmd = "run"
    if argv and argv[0] in SUBCOMMANDS:
        cmd, argv = argv[0], argv[1:]
    elif argv and argv[0] in ("-h", "--help"):
        print(__doc__.strip())
        return 0
    handler = {
        "run": _cmd_run,
        "marker": _cmd_marker,
        "calibrate": _cmd_calibrate,
        "policies": _cmd_policies,
        "response": _cmd_response,
        "hosts": _cmd_hosts,
    }[cmd]
    try:
        return handler(argv)
    except KeyboardInterrupt:
        return 0
    except SystemExit as exc:  # argparse --help
        return int(exc.code or 0)
    except _input_errors() as exc:
        text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"gleam-node {cmd}: error: {text}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
