"""`gleam-host`: run the relay, or `gleam-host keygen DIR --name NAME` for CurveZMQ keys.

Exit codes: 0 clean shutdown (SIGINT/SIGTERM), 2 bad usage or configuration, including a ``--bind``
endpoint that cannot be bound (in use, not this machine's address; one line on stderr), 1 the host
failed while running.

``--stats-file PATH`` writes the relay's final statistics there (JSON, atomically) at a clean exit:
``nodes`` (per node: target, lists and bytes in/out, lists dropped for it, ...), ``rejects`` (remote
garbage by reason) and the totals; the same numbers are logged every ``--stats-interval-s``.
"""

from __future__ import annotations

import argparse
import asyncio
import errno
import json
import logging
import re
import signal
import sys
from pathlib import Path

import zmq

from protocol.bandwidth import format_rate, parse_rate

from gleam_common.keys import KeyFileError, generate_keypair
from .relay import RelayConfig
from .server import HostConfig, check_bind_endpoint, serve

log = logging.getLogger(__name__)

DEFAULT_NODE_BANDWIDTH = "128kB/s"  # per sender (see --node-bandwidth)


def _rate(text: str) -> float:
    try:
        return parse_rate(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2 (argparse's default prints the usage first)
        self.exit(2, f"{self.prog}: error: {message}\n")


def _run_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="gleam-host",
        description="Relay GLEAM sample lists between the nodes of each target (ZeroMQ ROUTER). "
        "Subcommand: 'gleam-host keygen DIR --name NAME' writes a CurveZMQ key pair.",
    )
    p.add_argument(
        "--bind", default="tcp://127.0.0.1:5555", help="ZMQ endpoint (default %(default)s; port * = any free port)"
    )
    p.add_argument("--ready-file", type=Path, help="write the bound endpoint here (atomically) once serving")
    p.add_argument(
        "--heartbeat-timeout-ms", type=int, default=3000, help="drop a node silent this long (default %(default)s)"
    )
    p.add_argument(
        "--downlink-bandwidth",
        type=_rate,
        default=0.0,
        metavar="RATE",
        help="cap on what the host sends each node, e.g. 64kB/s, 512kbit/s (default unlimited)",
    )
    p.add_argument(
        "--node-bandwidth",
        type=_rate,
        default=DEFAULT_NODE_BANDWIDTH,
        metavar="RATE",
        help="what each node may send the host; lists beyond it are dropped, so one node cannot "
        "crowd out the others (default %(default)s: twice the 64 kB/s device budget the "
        "policies are made for; 0 = unlimited)",
    )
    p.add_argument(
        "--queue-max-lists",
        type=int,
        default=16,
        help="per-node queue of lists; oldest dropped when full (default %(default)s)",
    )
    p.add_argument(
        "--forward",
        choices=("select", "all"),
        default="select",
        help="select (default): fill each node's downlink with what its map lacks of every peer's newest "
        "list (directions it has no recent sample of, then changes, then the rest); all: relay "
        "every list to every other node, as the thesis's host did",
    )
    p.add_argument(
        "--stats-interval-s", type=float, default=5.0, help="log stats this often, 0 = never (default %(default)s)"
    )
    p.add_argument("--curve-dir", type=Path, help="turn on CurveZMQ: directory of authorised node public keys (*.key)")
    p.add_argument("--curve-secret-key", type=Path, help="the host's own secret key file (*.key_secret)")
    p.add_argument(
        "--serve",
        metavar="[HOST:]PORT",
        default=None,
        help="serve the room's dashboard page and /api/state (loopback unless HOST is given)",
    )
    p.add_argument("--stats-file", type=Path, help="write the final relay statistics here (JSON) at exit")
    p.add_argument(
        "--advertise",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="announce the host over mDNS/DNS-SD (_gleam._tcp) for `gleam-node run --host auto` "
        "(default: on when --bind is a non-loopback tcp:// address)",
    )
    p.add_argument(
        "--advertise-name", metavar="NAME", help="the advertised instance name (default: this machine's name)"
    )
    p.add_argument(
        "--target",
        dest="targets",
        action="append",
        default=[],
        metavar="ID",
        help="a target id this host is for, advertised for --host auto (repeat for several; "
        "default: any target). The host relays any target either way",
    )
    p.add_argument(
        "--log-level",
        default="INFO",
        type=str.upper,
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        help="DEBUG, INFO, WARNING or ERROR, any case (default %(default)s)",
    )
    return p


def _keygen_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="gleam-host keygen", description="Write DIR/NAME.key and DIR/NAME.key_secret (CurveZMQ).")
    p.add_argument("dir", type=Path)
    p.add_argument("--name", required=True, help="e.g. host, or a node id")
    return p


def _keygen(argv: list[str]) -> int:
    args = _keygen_parser().parse_args(argv)
    try:
        public, secret = generate_keypair(args.dir, args.name)
    except KeyFileError as exc:
        print(f"gleam-host keygen: {exc}", file=sys.stderr)
        return 2
    print(f"public key: {public}\nsecret key: {secret}")
    return 0


async def _serve_until_signal(config: HostConfig, dashboard_address: tuple[str, int] | None = None) -> dict:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    dashboard = None
    try:
        if dashboard_address is not None:
            from .dashboard import HostDashboard

            dashboard = HostDashboard(*dashboard_address)
            try:
                await dashboard.start()
            except OSError as exc:
                raise ValueError(
                    f"--serve {dashboard_address[0]}:{dashboard_address[1]}: {exc.strerror or exc}"
                ) from None
        return await serve(
            config, shutdown_trigger=stop, on_stats_source=None if dashboard is None else dashboard.set_source
        )
    finally:
        if dashboard is not None:
            await dashboard.stop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "keygen":
        return _keygen(argv[1:])
    from gleam_common.cli_args import join_flag_values

    args = _run_parser().parse_args(join_flag_values(argv, ("--downlink-bandwidth", "--node-bandwidth")))
    logging.basicConfig(
        level=getattr(logging, args.log_level),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    if args.curve_dir is not None and args.curve_secret_key is None:
        print("gleam-host: --curve-dir needs --curve-secret-key (the host's *.key_secret file)", file=sys.stderr)
        return 2
    if args.curve_secret_key is not None and args.curve_dir is None:
        print(
            "gleam-host: --curve-secret-key needs --curve-dir (the authorised nodes' *.key files); "
            "without it the host would run unencrypted",
            file=sys.stderr,
        )
        return 2
    try:
        check_bind_endpoint(args.bind)
    except ValueError as exc:
        print(f"gleam-host: --bind {exc}", file=sys.stderr)
        return 2
    try:
        advertise = _check_advertise(args)
    except ValueError as exc:
        print(f"gleam-host: {exc}", file=sys.stderr)
        return 2
    try:
        relay_config = RelayConfig(
            heartbeat_timeout_ms=args.heartbeat_timeout_ms,
            downlink_bytes_per_s=args.downlink_bandwidth,
            queue_max_lists=args.queue_max_lists,
            node_bytes_per_s=args.node_bandwidth,
            forward=args.forward,
        )
    except ValueError as exc:
        print(f"gleam-host: {exc}", file=sys.stderr)
        return 2
    config = HostConfig(
        bind=args.bind,
        ready_file=args.ready_file,
        relay=relay_config,
        stats_interval_s=args.stats_interval_s,
        curve_dir=args.curve_dir,
        curve_secret_key=args.curve_secret_key,
        advertise=advertise,
        advertise_name=args.advertise_name,
        targets=tuple(args.targets),
    )
    log.info(
        "downlink cap per node: %s, uplink budget per node: %s",
        format_rate(args.downlink_bandwidth),
        format_rate(args.node_bandwidth),
    )
    try:
        dashboard_address = None
        if args.serve is not None:
            # Imported only for --serve: it brings aiohttp.
            from gleam_common.http import parse_serve_address

            dashboard_address = parse_serve_address(args.serve)
        stats = asyncio.run(_serve_until_signal(config, dashboard_address))
    except (KeyFileError, ValueError) as exc:
        print(f"gleam-host: {exc}", file=sys.stderr)
        return 2
    except zmq.ZMQError as exc:  # serve() raises it only for an endpoint it cannot bind: our input
        reason = re.sub(r"\s*\(addr=.*\)$", "", exc.strerror or str(exc))  # the endpoint is named already
        hint = (
            " (another gleam-host? give another port, or * for any free one)" if exc.errno == errno.EADDRINUSE else ""
        )
        print(f"gleam-host: --bind {args.bind}: cannot bind: {reason}{hint}", file=sys.stderr)
        return 2
    if args.stats_file is not None:
        try:
            _write_json_atomic(args.stats_file, stats)
        except OSError as exc:
            print(f"gleam-host: --stats-file {args.stats_file}: cannot write ({exc.strerror})", file=sys.stderr)
            return 1
    return 0


def _check_advertise(args: argparse.Namespace) -> bool:
    """Whether to advertise (the default follows --bind); ValueError naming the flag if it cannot be."""
    from protocol import PROTOCOL_VERSION
    from protocol.discovery import encode_txt

    from .server import is_loopback_endpoint

    try:
        encode_txt(args.targets, PROTOCOL_VERSION)
    except ValueError as exc:
        raise ValueError(f"--target: {exc}") from None
    reachable = args.bind.startswith("tcp://") and not is_loopback_endpoint(args.bind)
    if args.advertise and not reachable:
        raise ValueError(
            f"--advertise: --bind {args.bind} cannot be reached from other devices; bind an "
            "interface's address or tcp://0.0.0.0:PORT"
        )
    if args.advertise_name is not None and not 1 <= len(args.advertise_name.encode()) <= 63:
        raise ValueError(f"--advertise-name {args.advertise_name!r}: use 1-63 bytes (a DNS label)")
    return reachable if args.advertise is None else args.advertise


def _write_json_atomic(path: Path, obj: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, sort_keys=True, indent=1) + "\n", encoding="utf-8")
    tmp.replace(path)


if __name__ == "__main__":
    raise SystemExit(main())
