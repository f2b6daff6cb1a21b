"""The host's asyncio shell: one zmq ROUTER socket around the sans-IO `Relay`.

Only this module touches the socket and the clock. One task loops: wait for input (or the relay's
next deadline), receive a batch without blocking, feed it to the relay, run its timers, and send
what it hands back with ``NOBLOCK`` (a full pipe puts the message back into the relay's bounded
queue instead of blocking the loop).
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import json
import logging
import os
import secrets
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlsplit

import zmq
import zmq.asyncio

from gleam_common.zmq_monitor import pending_monitor_events
from protocol import MAX_MESSAGE_BYTES

from .keys import key_ids
from .relay import Relay, RelayConfig

__all__ = ["HostConfig", "serve", "is_loopback_endpoint", "check_bind_endpoint", "write_text_atomic"]

log = logging.getLogger(__name__)

_RECV_BATCH = 512  # messages taken per wake-up before sending, so input cannot starve output
_MAX_WAIT_S = 0.1  # upper bound on one poll, so a shutdown request is seen promptly


@dataclass(frozen=True)
class HostConfig:
    """Everything `serve` needs (units in the names).

    bind: ZMQ endpoint; ``tcp://127.0.0.1:*`` picks a free port (see the ready file for which).
    ready_file: gets the bound endpoint, one line, written atomically once serving.
    stats_interval_s: how often a stats line is logged (0 = never).
    curve_dir: directory of authorised node public keys (``*.key``); turns CurveZMQ on.
    curve_secret_key: the host's own secret certificate (``*.key_secret``), needed with curve_dir.
    send_hwm_messages: ZMQ pipe depth per node; kept small so that overload is handled by the
        relay's drop-oldest queues rather than by ZMQ.
    receive_hwm_messages: ZMQ receive pipe depth per connection; with the 1 MiB message cap it
        bounds what one flooding connection can make the host buffer (64 MiB).
    advertise: announce the host over mDNS/DNS-SD (gleam_host.advertise) once it serves, as
        advertise_name (default: the machine's name) for `targets` (empty: any target).
    """

    bind: str = "tcp://127.0.0.1:5555"
    ready_file: Path | None = None
    relay: RelayConfig = field(default_factory=RelayConfig)
    stats_interval_s: float = 5.0
    curve_dir: Path | None = None
    curve_secret_key: Path | None = None
    send_hwm_messages: int = 64
    receive_hwm_messages: int = 64
    max_message_bytes: int = MAX_MESSAGE_BYTES
    advertise: bool = False
    advertise_name: str | None = None
    targets: tuple[str, ...] = ()


def is_loopback_endpoint(endpoint: str) -> bool:
    """True for ipc://, inproc:// and tcp:// endpoints on a loopback address or localhost."""
    parts = urlsplit(endpoint)
    if parts.scheme in ("ipc", "inproc"):
        return True
    host = parts.hostname or ""
    if host == "localhost":
        return True
    # tcp://lo:5555 (an interface name) is loopback too on Linux.
    if host in ("lo",):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_bind_endpoint(endpoint: str) -> str:
    """`endpoint` if ZeroMQ can bind it as meant, else ValueError saying what is wrong.

    ZeroMQ itself takes ``tcp://127.0.0.1:99999`` and binds some other port, so the port is checked
    here: 1-65535, or ``*`` for any free port.
    """
    parts = urlsplit(endpoint)
    if parts.scheme in ("ipc", "inproc"):
        if not endpoint.split("://", 1)[1]:
            raise ValueError(f"{endpoint!r}: {parts.scheme}:// needs a path or name")
        return endpoint
    if parts.scheme != "tcp" or "://" not in endpoint:
        raise ValueError(f"{endpoint!r}: expected tcp://HOST:PORT (or ipc://PATH)")
    rest = endpoint.split("://", 1)[1]
    host, sep, port = rest.rpartition(":")
    if not sep or not host:
        raise ValueError(f"{endpoint!r}: expected tcp://HOST:PORT (PORT 1-65535, or * for any free port)")
    if port != "*" and not (port.isdigit() and 1 <= int(port) <= 65535):
        raise ValueError(f"{endpoint!r}: port {port!r} is not 1-65535 (or * for any free port)")
    return endpoint


def write_text_atomic(path: Path, text: str) -> None:
    """Write `text` to `path` via a temporary file and os.replace, so readers never see half."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


class _Readable:
    """Await "the socket may have input" through its edge-triggered ZMQ_FD.

    Cheaper than zmq.asyncio's poll (no Poller and futures per wait). The FD only signals that
    the socket's state changed; reading ZMQ_EVENTS (in the callback and just before waiting)
    consumes the signal and tells the truth, so no wake-up is lost and the reader never spins.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop, raw: zmq.Socket) -> None:
        self._loop = loop
        self._raw = raw
        self._fd = raw.getsockopt(zmq.FD)
        self._future: asyncio.Future | None = None
        loop.add_reader(self._fd, self._wake)

    def _wake(self) -> None:
        if not self._raw.closed:
            self._raw.getsockopt(zmq.EVENTS)  # consume the edge
        future = self._future
        if future is not None and not future.done():
            future.set_result(None)

    async def wait(self, timeout_s: float) -> None:
        if self._raw.getsockopt(zmq.EVENTS) & zmq.POLLIN:
            return
        future = self._future = self._loop.create_future()
        timer = self._loop.call_later(timeout_s, self._wake)
        try:
            await future
        finally:
            timer.cancel()
            self._future = None

    def close(self) -> None:
        self._loop.remove_reader(self._fd)


class _ConnectionWatch:
    """Counts (and logs at WARNING) connections the host's socket drops for breaking the protocol.

    ZeroMQ closes a connection that sends a frame over ``ZMQ_MAXMSGSIZE`` (or a broken handshake)
    without telling the application. The socket monitor reports every accepted and every closed
    connection by file descriptor; on "accepted" we keep a duplicate of the descriptor, so on
    "disconnected" the kernel socket is still there to ask: if the peer had closed it (end of
    stream), it was an ordinary goodbye; if its bytes are still unread, ZeroMQ gave up on them,
    i.e. the frame was oversized or the framing broken. Then our duplicate is closed too.
    """

    _EVENTS = (
        zmq.EVENT_ACCEPTED
        | zmq.EVENT_DISCONNECTED
        | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL
        | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL
    )

    def __init__(self, sock: zmq.asyncio.Socket) -> None:
        self._async = sock.get_monitor_socket(self._EVENTS)
        self._monitor = zmq.Socket.shadow(self._async.underlying)
        self._sock = sock
        self._open: dict[int, tuple[socket.socket, str]] = {}
        self.counts: dict[str, int] = {}
        self._warned_s = -1e9
        self._suppressed = 0

    def poll(self) -> None:
        for kind, value in pending_monitor_events(self._monitor):
            if kind == zmq.EVENT_ACCEPTED:
                try:
                    self._accepted(value)
                except Exception:  # noqa: BLE001 - bookkeeping must never take the host down
                    log.exception("connection watch: could not follow descriptor %s", value)
            elif kind == zmq.EVENT_DISCONNECTED:
                self._disconnected(value)
            else:
                self._count(
                    "handshake_failed",
                    "a connection failed the ZMTP/CurveZMQ handshake (a node "
                    "without keys on a CurveZMQ host, or the reverse, or not a gleam node)",
                )

    def _accepted(self, fd: int) -> None:
        old = self._open.pop(fd, None)
        if old is not None:  # the closing of the previous holder of this fd was missed
            old[0].close()
        try:
            dup = socket.socket(fileno=os.dup(fd))
        except OSError:
            return  # already gone
        try:
            name = dup.getpeername()
        except OSError:
            name = "?"
        peer = f"{name[0]}:{name[1]}" if isinstance(name, tuple) else (name or "a local (ipc) peer")
        self._open[fd] = (dup, peer)

    def _disconnected(self, fd: int) -> None:
        entry = self._open.pop(fd, None)
        if entry is None:
            return
        dup, peer = entry
        try:
            dup.setblocking(False)
            broken = dup.recv(1, socket.MSG_PEEK) != b""  # unread bytes: ZeroMQ refused them
        except BlockingIOError:
            broken = True  # the peer still holds it open: we closed it
        except OSError:
            broken = False  # reset by the peer
        finally:
            dup.close()
        if broken:
            self._count(
                "oversize_frame",
                f"dropped the connection from {peer}: it sent a frame over the "
                f"{MAX_MESSAGE_BYTES // 1024} KiB limit (or broke the ZMTP framing)",
            )

    def _count(self, reason: str, text: str) -> None:
        self.counts[reason] = self.counts.get(reason, 0) + 1
        now_s = time.monotonic()
        if now_s - self._warned_s < 5.0:
            self._suppressed += 1
            return
        more = f" ({self._suppressed} more in the last 5 s)" if self._suppressed else ""
        self._warned_s, self._suppressed = now_s, 0
        log.warning("%s%s", text, more)

    def close(self) -> None:
        with contextlib.suppress(zmq.ZMQError):
            self._sock.disable_monitor()
        self._async.close(linger=0)
        for dup, _ in self._open.values():
            dup.close()
        self._open.clear()


class _Shell:
    def __init__(self, config: HostConfig, sock: zmq.asyncio.Socket, relay: Relay, authenticator=None) -> None:
        self.config = config
        self.sock = sock
        self.raw = zmq.Socket.shadow(sock.underlying)  # sync view of the same socket for NOBLOCK calls
        self.relay = relay
        self.authenticator = authenticator
        self.watch: _ConnectionWatch | None = None

    def stats(self) -> dict:
        """The relay's stats plus what only the shell sees (CurveZMQ handshakes refused)."""
        if self.watch is not None:
            self.watch.poll()
        stats = self.relay.stats(time.time())
        if self.watch is not None:
            stats["connections_dropped"] = dict(sorted(self.watch.counts.items()))
        if self.authenticator is not None:
            stats["curve_refused"] = self.authenticator.refused
        return stats

    def receive_batch(self) -> int:
        raw, relay = self.raw, self.relay
        curve = self.authenticator is not None
        n = 0
        while n < _RECV_BATCH:
            try:
                parts = raw.recv_multipart(zmq.NOBLOCK, copy=False)
            except zmq.Again:
                break
            n += 1
            try:
                # With CurveZMQ the ZAP handler named the ids this connection's key may use.
                ids = key_ids(_user_id(parts[-1])) if curve else None
                relay.receive(parts[0].bytes, parts[1:], time.time(), ids)
            except Exception:  # noqa: BLE001 - a remote message must never take the host down
                log.exception("relay failed on a message from %r; dropped", parts[0].bytes[:64])
                relay.rejects["internal_error"] = relay.rejects.get("internal_error", 0) + 1
        return n

    def flush(self) -> None:
        relay, raw = self.relay, self.raw
        now_s = time.time()
        if now_s >= relay.next_deadline_s():
            relay.handle_timer(now_s)
        items = relay.pop_outgoing(now_s)
        if not items:
            return
        blocked = []
        blocked_ids: set[bytes] = set()
        send = raw.send
        more = zmq.SNDMORE
        more_noblock = zmq.SNDMORE | zmq.NOBLOCK
        for item in items:
            if item.routing_id in blocked_ids:
                blocked.append(item)  # keep per-recipient order behind the one that did not fit
                continue
            try:
                # ROUTER checks the pipe (HWM, EHOSTUNREACH) on the routing-id frame only, so
                # the later frames cannot fail. Small bytes frames are copied; received zmq.Frame
                # bodies go zero-copy (one buffer shared by every recipient).
                send(item.routing_id, more_noblock)
                frames = item.frames
                last = len(frames) - 1
                for i, frame in enumerate(frames):
                    send(frame, more if i < last else 0)
            except zmq.Again:
                blocked.append(item)
                blocked_ids.add(item.routing_id)
            except zmq.ZMQError as exc:
                if exc.errno != zmq.EHOSTUNREACH:
                    raise
                relay.failed(item, "unreachable", time.time())
            else:
                relay.sent(item, time.time())
        if blocked:
            relay.blocked(blocked, time.time())


async def serve(
    config: HostConfig,
    *,
    shutdown_trigger: asyncio.Event | None = None,
    context: zmq.asyncio.Context | None = None,
    on_stats_source: Callable[[Callable[[], dict]], None] | None = None,
) -> dict:
    """Run the host until `shutdown_trigger` is set; return the final stats (JSON-able dict).

    on_stats_source, if given, is called once serving starts with a function that returns a stats
    snapshot now (the dashboard polls it on this loop).

    Raises:
        zmq.ZMQError: the endpoint cannot be bound (e.g. address in use).
        ValueError: inconsistent Curve configuration.
    """
    stop = shutdown_trigger or asyncio.Event()
    own_context = context is None
    ctx = context or zmq.asyncio.Context()
    authenticator = None
    sock = ctx.socket(zmq.ROUTER)
    try:
        sock.setsockopt(zmq.LINGER, 0)
        # No ROUTER_HANDOVER: a connection can never take over another's routing id (nodes let
        # the ROUTER pick a fresh one per connection; the relay binds node ids to it).
        sock.setsockopt(zmq.ROUTER_HANDOVER, 0)
        # Unroutable sends raise EHOSTUNREACH (counted) instead of vanishing silently.
        sock.setsockopt(zmq.ROUTER_MANDATORY, 1)
        sock.setsockopt(zmq.MAXMSGSIZE, config.max_message_bytes)
        sock.setsockopt(zmq.SNDHWM, config.send_hwm_messages)
        sock.setsockopt(zmq.RCVHWM, config.receive_hwm_messages)
        if config.curve_dir is not None:
            authenticator = await _start_curve(ctx, sock, config)
        elif not is_loopback_endpoint(config.bind):
            log.warning(
                "binding %s, which is not loopback, without CurveZMQ: anyone who can reach it can join; "
                "use --curve-dir and --curve-secret-key",
                config.bind,
            )
        sock.bind(config.bind)
        endpoint = sock.getsockopt_string(zmq.LAST_ENDPOINT)
        relay = Relay(config.relay, host_epoch=secrets.token_hex(8), now_s=time.time())
        shell = _Shell(config, sock, relay, authenticator)
        log.info("host serving on %s (epoch %s)", endpoint, relay.host_epoch)
        if on_stats_source is not None:
            # The shell's stats: the relay's plus what only the shell sees (dropped connections,
            # refused CurveZMQ handshakes).
            on_stats_source(lambda: {**shell.stats(), "endpoint": endpoint})
        if config.ready_file is not None:
            write_text_atomic(Path(config.ready_file), endpoint + "\n")
        next_stats_s = time.time() + config.stats_interval_s if config.stats_interval_s > 0 else float("inf")
        readable = _Readable(asyncio.get_running_loop(), shell.raw)
        shell.watch = _ConnectionWatch(sock)
        advertising = None
        try:
            if config.advertise:
                advertising = asyncio.get_running_loop().create_task(
                    _advertise(config, endpoint), name="gleam-host-advertise"
                )
            busy = False
            while not stop.is_set():
                now_s = time.time()
                wait_s = min(relay.next_deadline_s(), next_stats_s, now_s + _MAX_WAIT_S) - now_s
                if busy or wait_s <= 0:
                    await asyncio.sleep(0)  # a flood must still let the signal handler run
                else:
                    await readable.wait(wait_s)
                busy = shell.receive_batch() == _RECV_BATCH
                shell.flush()
                shell.watch.poll()
                if time.time() >= next_stats_s:
                    _log_stats(shell.stats())
                    next_stats_s += config.stats_interval_s
            stats = shell.stats()
        finally:
            readable.close()
            shell.watch.close()
            if advertising is not None:
                advertising.cancel()  # withdraws the advertisement (goodbye packets, bounded)
                with contextlib.suppress(asyncio.CancelledError):
                    await advertising
        stats["endpoint"] = endpoint
        return stats
    finally:
        sock.close(linger=0)
        if authenticator is not None:
            authenticator.stop()
        if own_context:
            ctx.term()


async def _advertise(config: HostConfig, endpoint: str) -> None:
    """Advertise the host until cancelled. A failure is logged, never fatal: the relay serves on,
    and nodes can still be given --host tcp://ADDRESS:PORT."""
    from gleam_common.keys import key_fingerprint

    from .advertise import HostAdvertiser

    advertiser = None
    try:
        fingerprint = key_fingerprint(config.curve_secret_key) if config.curve_dir is not None else None
        advertiser = HostAdvertiser(
            endpoint, name=config.advertise_name, targets=config.targets, key_fingerprint=fingerprint
        )
        await advertiser.start()
        await asyncio.Event().wait()  # until cancelled at shutdown
    except asyncio.CancelledError:
        raise
    except Exception as exc:  # noqa: BLE001 - discovery is a convenience; the relay must go on
        log.error("cannot advertise %s over mDNS (%s); nodes need --host %s", endpoint, exc, endpoint)
    finally:
        if advertiser is not None:
            await advertiser.stop()


async def _start_curve(ctx: zmq.asyncio.Context, sock: zmq.asyncio.Socket, config: HostConfig):
    from gleam_common.keys import load_secret_key

    from .keys import start_authenticator

    if config.curve_secret_key is None:
        raise ValueError("--curve-dir needs --curve-secret-key (the host's *.key_secret file)")
    public, secret = load_secret_key(config.curve_secret_key)
    authenticator = start_authenticator(ctx, config.curve_dir)
    sock.curve_secretkey = secret
    sock.curve_publickey = public
    sock.curve_server = True
    return authenticator


def _user_id(frame: zmq.Frame) -> str | None:
    try:
        return frame.get("User-Id")
    except zmq.ZMQError:  # no ZAP User-Id on this connection: it may use no id
        return None


def _log_stats(stats: dict) -> None:
    lat = stats["relay_latency_ms"]
    per_node = ", ".join(
        f"{node_id}: in {n['lists_in']}/{n['bytes_in'] // 1000}kB out {n['lists_out']}/{n['bytes_out'] // 1000}kB"
        f" dropped {n['dropped_lists_for_node'] + n['stale_lists_for_node']}"
        for node_id, n in list(stats["nodes"].items())[:32]
        if n["left_reason"] is None
    )
    log.info(
        "stats: %d nodes, lists in %d out %d, bytes in %d out %d, rejects %s, drops %s, "
        "relay latency p50 %s ms p99 %s ms; %s",
        stats["nodes_joined"],
        stats["lists_in"],
        stats["lists_out"],
        stats["bytes_in"],
        stats["bytes_out"],
        json.dumps(stats["rejects"]),
        json.dumps(stats["drops"]),
        lat["p50"],
        lat["p99"],
        per_node or "no nodes",
    )
