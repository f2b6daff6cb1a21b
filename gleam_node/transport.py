"""The node's link to the host: a zmq DEALER in asyncio, joined as the node id.

`HostLink.run()` joins (Hello → Welcome), heartbeats, sends the lists given to `publish()` as fast
as the uplink token bucket allows, receives peers' lists into a bounded queue, and follows the
membership announcements. It notices a lost host (silence for `heartbeat_timeout_ms`) or a
restarted one (a host heartbeat with a new epoch) and re-joins by itself; meanwhile `publish()`
keeps accepting lists (the bounded send queue drops the oldest) so the node works alone.

Identity: the node id is claimed in the Hello; the host binds it to this connection (the ROUTER
picks the routing id; we set none, so a new socket is a new connection). If the host refuses the
id (another live node holds it, our CurveZMQ key is authorised for another id), or the CurveZMQ
handshake is refused, `run()` raises `HostRefusedError` with a one-line reason. A held id is
refused by the host only after it found the holder live (recent messages, and its connection
still there), so on our first connection, never joined, that is another node and we give up at
once; after a re-join on a fresh socket the holder may be our own stale connection, so the id is
retried for a heartbeat timeout and two intervals first.
A full host is retried for as long as it takes (a place frees when a node leaves), with the
periodic warning below.
While no Welcome comes, a WARNING every `_NO_WELCOME_WARN_S` says what the socket saw (no
connection, a failing handshake, or a connection that the host does not answer).

Nothing here blocks the event loop: every socket call is ``NOBLOCK`` and waiting is an awaited
poll. `publish`, `drain_received` and friends must be called from the loop's thread. The receive
side is bounded in messages (ZMQ pipe) and in lists and bytes (our queue, oldest dropped).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import zmq
import zmq.asyncio

from gleam_common.keys import KeyFileError as CurveKeyError
from gleam_common.keys import load_public_key, load_secret_key
from gleam_common.zmq_monitor import pending_monitor_events
from protocol import (
    MAX_MESSAGE_BYTES,
    SAMPLE_ENCODING,
    SAMPLE_ENCODINGS,
    Heartbeat,
    Hello,
    HostHeartbeat,
    Leave,
    PeerJoined,
    PeerLeft,
    ProtocolError,
    SampleList,
    Welcome,
    decode_message,
    encode_message,
)
from protocol.bandwidth import TokenBucket

__all__ = ["HostLink", "LinkStats", "CurveClientKeys", "CurveKeyError", "HostRefusedError"]

log = logging.getLogger(__name__)

# Uplink bucket size as seconds of its rate: short bursts on a slow link, yet room for a couple of
# lists so that a late wake-up of the loop does not cost bandwidth (a full bucket stops filling).
_BURST_S = 0.25
_MIN_BURST_BYTES = 1500.0
_RETRY_SEND_S = 0.005  # retry after the socket said "full"
_MIN_HEARTBEAT_INTERVAL_S = 0.05  # whatever a host's welcome asks for
_MAX_WAIT_S = 0.1  # longest single poll, so close() and rate changes take effect promptly
_HELLO_MIN_GAP_S = 0.2
_HELLO_RETRY_S = 0.02  # while the connection is not up yet
_SEND_HWM_MESSAGES = 8  # the real queue is ours (drop-oldest); ZMQ's pipe stays short
_RECV_HWM_MESSAGES = 64  # × the 1 MiB message cap bounds what ZMQ buffers for us
_RECV_BATCH = 256
_NO_WELCOME_WARN_S = 5.0  # first "no welcome" warning after this, then as often
_REFUSALS = {  # peer_left reasons by which the host refuses our hello (gleam_host.relay.REFUSAL_REASONS)
    "id_in_use": "node id {node} is in use on {endpoint}: another live node joined with it; give this one "
    "another --node-id",
    "wrong_key": "the host at {endpoint} refused node id {node}: our CurveZMQ key is authorised for another "
    "id (the host names keys by node id: its --curve-dir must hold {node}.key with our public key)",
    "host_full": "the host at {endpoint} is full (it takes no more nodes)",
}
# Refusals that pass (a node leaves, our previous run's connection is freed): hellos go on, with a
# periodic warning; "id_in_use" only for a while (a live holder is another node: give up).
_TRANSIENT_REFUSALS = ("id_in_use", "host_full")


class HostRefusedError(RuntimeError):
    """The host will not have us: the message is one line saying why and what to change."""


@dataclass(frozen=True)
class CurveClientKeys:
    """CurveZMQ keys of a node: its own pair (Z85 bytes) and the host's public key."""

    public_key: bytes
    secret_key: bytes
    server_public_key: bytes

    @classmethod
    def from_files(cls, secret_key_file: str | Path, server_key_file: str | Path) -> CurveClientKeys:
        """Load ``NAME.key_secret`` (this node) and ``HOST.key`` (the host's public key)."""
        public, secret = load_secret_key(Path(secret_key_file))
        return cls(public, secret, load_public_key(Path(server_key_file)))


@dataclass
class LinkStats:
    """Counters of one HostLink (bytes include all ZMQ frames' payload, not ZMTP headers).

    dropped_for_bandwidth: lists dropped oldest-first because the uplink could not keep up.
    dropped_while_away: lists dropped oldest-first while not joined to any host.
    dropped_stale: lists older than their max age before they could be sent.
    host_dropped_lists_for_us: what the host last reported dropping on our downlink since we joined.
    host_dropped_lists_from_us: our own lists the host dropped over our ingress budget, summed over
        every join (HostHeartbeat.dropped_lists_from_you counts since the last join).
    send_latency_s: recent publish → socket hand-over times (bounded).
    """

    lists_published: int = 0
    lists_sent: int = 0
    bytes_sent: int = 0
    control_bytes_sent: int = 0
    lists_received: int = 0
    bytes_received: int = 0
    dropped_for_bandwidth: int = 0
    dropped_while_away: int = 0
    dropped_stale: int = 0
    dropped_received_overflow: int = 0
    host_dropped_lists_for_us: int = 0
    host_queued_lists_for_us: int = 0
    host_dropped_lists_from_us: int = 0
    joins: int = 0
    rejoins: int = 0
    rejected: dict = field(default_factory=dict)
    send_latency_s: deque = field(default_factory=lambda: deque(maxlen=1024))
    first_send_s: float | None = None
    last_send_s: float | None = None

    def as_dict(self) -> dict:
        out = {k: v for k, v in self.__dict__.items() if k != "send_latency_s"}
        out["rejected"] = dict(self.rejected)
        lat = sorted(self.send_latency_s)
        out["send_latency_ms_p50"] = round(lat[len(lat) // 2] * 1000.0, 3) if lat else None
        out["send_latency_ms_max"] = round(lat[-1] * 1000.0, 3) if lat else None
        return out


@dataclass(slots=True)
class _Pending:
    frames: list
    nbytes: int
    published_s: float
    expires_s: float


def _ms(t_s: float) -> int:
    return max(1, int(t_s * 1000.0))


class HostLink:
    """One node's connection to the host (see the module docstring).

    Args:
        endpoint: host endpoint, e.g. ``tcp://127.0.0.1:5555``.
        node_id, target_id: ids, 1-64 chars of [A-Za-z0-9_.-]; node_id is also the ZMQ routing id.
        max_age_ms: the freshness this node asks for (sent in Hello; the host uses it for replay).
        uplink_bytes_per_s: cap on what we send (token bucket), 0 = uncapped.
        heartbeat_interval_ms, heartbeat_timeout_ms: our heartbeat period; host silence this long
            means the host is gone.
        curve: CurveZMQ keys, or None for a plain connection.
        send_queue_max_lists: lists waiting for the uplink; the oldest is dropped when full.
        receive_queue_max_lists: peers' lists not yet drained; the oldest is dropped when full.
        receive_queue_max_bytes: the same queue's bound in sample-block bytes.
        downlink_bytes_per_s: cap the host should apply to what it sends us, 0 = uncapped.
        context: a zmq.asyncio.Context to share; by default the global instance.
    """

    def __init__(
        self,
        *,
        endpoint: str,
        node_id: str,
        target_id: str,
        max_age_ms: int,
        uplink_bytes_per_s: float = 0.0,
        heartbeat_interval_ms: int = 1000,
        heartbeat_timeout_ms: int = 3000,
        curve: CurveClientKeys | None = None,
        send_queue_max_lists: int = 4,
        receive_queue_max_lists: int = 64,
        context: zmq.asyncio.Context | None = None,
        downlink_bytes_per_s: float = 0.0,
        receive_queue_max_bytes: int = 16 * 1024 * 1024,
    ) -> None:
        # Validate ids and intervals by building the Hello now: local misuse raises here.
        self._hello = Hello(
            node_id=node_id,
            target_id=target_id,
            decodes=SAMPLE_ENCODINGS,
            max_age_ms=max_age_ms,
            heartbeat_interval_ms=heartbeat_interval_ms,
            downlink_bytes_per_s=downlink_bytes_per_s,
        )
        if heartbeat_timeout_ms <= heartbeat_interval_ms:
            raise ValueError(
                f"heartbeat_timeout_ms ({heartbeat_timeout_ms}) must exceed heartbeat_interval_ms ({heartbeat_interval_ms})"
            )
        if send_queue_max_lists < 1 or receive_queue_max_lists < 1:
            raise ValueError("send_queue_max_lists and receive_queue_max_lists must be >= 1")
        if not (math.isfinite(uplink_bytes_per_s) and uplink_bytes_per_s >= 0):
            raise ValueError(f"uplink_bytes_per_s must be finite and >= 0, got {uplink_bytes_per_s}")
        self.endpoint = endpoint
        self.node_id = node_id
        self.target_id = target_id
        self.max_age_ms = max_age_ms
        self.curve = curve
        self._ctx = context or zmq.asyncio.Context.instance()
        self._own_heartbeat_interval_s = heartbeat_interval_ms / 1000.0
        self._heartbeat_interval_s = self._own_heartbeat_interval_s
        self._heartbeat_timeout_s = heartbeat_timeout_ms / 1000.0
        self._send_queue: deque[_Pending] = deque()
        self._send_queue_max = send_queue_max_lists
        self._received: deque[SampleList] = deque()
        self._received_max = receive_queue_max_lists
        self._received_max_bytes = receive_queue_max_bytes
        self._received_bytes = 0
        self._monitor: zmq.Socket | None = None
        self._seen: dict[str, float] = {}  # socket event name -> last time, for the no-welcome hint
        self._refused: tuple[str, float] | None = None  # (reason, first refusal time) while refused
        self._failure: HostRefusedError | None = None
        self._not_joined_since_s = self._last_no_welcome_warn_s = time.time()
        self._events: deque = deque(maxlen=256)
        self._received_event = asyncio.Event()
        now_s = time.time()
        self._bucket = TokenBucket(uplink_bytes_per_s, max(_MIN_BURST_BYTES, uplink_bytes_per_s * _BURST_S), now_s)
        self.stats = LinkStats()
        self.peers: frozenset[str] = frozenset()
        self.joined = False
        self.host_epoch: str | None = None
        # What the host we joined relays (its Welcome): the list encodings it takes, and whether
        # it selects what our downlink carries ("select") or relays every list ("all").
        self.host_decodes: tuple[str, ...] = (SAMPLE_ENCODING,)
        self.host_forward = "all"
        self._sock: zmq.asyncio.Socket | None = None
        self._raw: zmq.Socket | None = None
        self._closing = False
        self._closed = False
        self._running = False
        self._done = asyncio.Event()
        self._poll_future: asyncio.Future | None = None
        self._last_host_s = now_s  # last sign of life from the host (or socket creation)
        self._last_hello_s = -math.inf
        self._last_hello_try_s = -math.inf
        self._next_heartbeat_s = now_s
        self._retry_send_s = 0.0
        self._ever_joined = False
        self._sockets_opened = 0  # one until a re-join starts over on a fresh socket
        self._host_from_us = 0  # the host's last dropped_lists_from_you

    # --- public API ---------------------------------------------------------------------------

    @property
    def uplink_bytes_per_s(self) -> float:
        return self._bucket.rate_bytes_per_s

    def set_uplink_rate(self, bytes_per_s: float) -> None:
        """Change the uplink cap (bytes/s, 0 = uncapped) from now on."""
        if not (math.isfinite(bytes_per_s) and bytes_per_s >= 0):
            raise ValueError(f"uplink rate must be finite and >= 0 bytes/s, got {bytes_per_s}")
        self._bucket.set_rate(bytes_per_s, time.time(), max(_MIN_BURST_BYTES, bytes_per_s * _BURST_S))

    def publish(self, sample_list: SampleList) -> None:
        """Queue our list for the host; never blocks. The oldest queued list goes when full.

        Raises:
            ValueError: the list is not ours (node/target id) — a programming error.
        """
        if sample_list.node_id != self.node_id or sample_list.target_id != self.target_id:
            raise ValueError(
                f"publish: list is from {sample_list.node_id}/{sample_list.target_id}, "
                f"this link is {self.node_id}/{self.target_id}"
            )
        frames = encode_message(sample_list)
        now_s = time.time()
        self.stats.lists_published += 1
        if len(self._send_queue) >= self._send_queue_max:
            self._send_queue.popleft()
            if self.joined:
                self.stats.dropped_for_bandwidth += 1
            else:
                self.stats.dropped_while_away += 1
        # The list's own max age bounds how long it is worth sending.
        self._send_queue.append(
            _Pending(frames, len(frames[0]) + len(frames[1]), now_s, now_s + sample_list.max_age_ms / 1000.0)
        )
        if self._raw is not None and self.joined:
            self._pump(now_s)

    def drain_received(self) -> list[SampleList]:
        """Peers' lists received since the last call, oldest first."""
        out = list(self._received)
        self._received.clear()
        self._received_bytes = 0
        self._received_event.clear()
        return out

    def drain_events(self) -> list:
        """Welcome / PeerJoined / PeerLeft messages seen since the last call (bounded log)."""
        out = list(self._events)
        self._events.clear()
        return out

    async def wait_received(self, timeout_s: float) -> bool:
        """Wait until a peer's list is waiting (True) or `timeout_s` passes (False)."""
        if self._received:
            return True
        self._received_event.clear()
        try:
            await asyncio.wait_for(self._received_event.wait(), timeout_s)
        except TimeoutError:
            return bool(self._received)
        return True

    @property
    def send_queue_length(self) -> int:
        return len(self._send_queue)

    async def run(self) -> None:
        """Join and serve the link until `close()`; re-joins by itself after host loss."""
        if self._running or self._closed:
            raise RuntimeError("HostLink.run() may run once")
        self._running = True
        try:
            self._open_socket()
            self._send_hello(time.time())
            while not self._closing:
                now_s = time.time()
                wait_s = self._next_wake_s(now_s) - now_s
                if wait_s > 0:
                    # Round up: waking a hair early would cost a second wake-up.
                    self._poll_future = self._sock.poll(timeout=max(1, math.ceil(wait_s * 1000.0)), flags=zmq.POLLIN)
                    try:
                        await self._poll_future
                    except asyncio.CancelledError:
                        if self._closing:
                            break
                        raise
                    finally:
                        self._poll_future = None
                else:
                    await asyncio.sleep(0)
                if self._closing:
                    break
                self._receive_batch()
                self._on_socket_events(time.time())
                if self._failure is not None:
                    raise self._failure
                self._on_timers(time.time())
        finally:
            self._close_socket()
            self._closed = True
            self._done.set()

    async def close(self) -> None:
        """Send Leave (if joined), stop `run()`, close the socket with linger=0."""
        if self._closed:
            return
        if self._raw is not None and self.joined:
            self._send_control(Leave(node_id=self.node_id, target_id=self.target_id))
        self.joined = False
        self._closing = True
        if self._poll_future is not None and not self._poll_future.done():
            self._poll_future.cancel()
        if self._running:
            try:
                await asyncio.wait_for(self._done.wait(), 2.0)
            except TimeoutError:
                log.warning("%s: run() did not stop within 2 s of close()", self.node_id)
        else:
            self._close_socket()
            self._closed = True

    # --- socket -------------------------------------------------------------------------------

    def _open_socket(self) -> None:
        sock = self._ctx.socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        # No ROUTING_ID: the host's ROUTER gives each connection its own, so nobody can pose as
        # our connection, and a fresh socket after a stall is never mistaken for the stale one.
        # Queue only on a live connection: while the host is away sends fail fast (EAGAIN) and our
        # own bounded queue decides what is kept, instead of stale Hellos piling up in ZMQ.
        sock.setsockopt(zmq.IMMEDIATE, 1)
        sock.setsockopt(zmq.SNDHWM, _SEND_HWM_MESSAGES)
        sock.setsockopt(zmq.RCVHWM, _RECV_HWM_MESSAGES)
        sock.setsockopt(zmq.MAXMSGSIZE, MAX_MESSAGE_BYTES)
        sock.setsockopt(zmq.RECONNECT_IVL, 100)
        sock.setsockopt(zmq.RECONNECT_IVL_MAX, 1000)
        if self.curve is not None:
            sock.curve_secretkey = self.curve.secret_key
            sock.curve_publickey = self.curve.public_key
            sock.curve_serverkey = self.curve.server_public_key
        raw = zmq.Socket.shadow(sock.underlying)
        # The socket's own events tell why no Welcome comes (no TCP connection, a refused or
        # failing handshake); read without blocking on every wake-up.
        self._monitor_sock = sock.get_monitor_socket(
            zmq.EVENT_CONNECTED
            | zmq.EVENT_CONNECT_RETRIED
            | zmq.EVENT_DISCONNECTED
            | zmq.EVENT_HANDSHAKE_SUCCEEDED
            | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL
            | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL
            | zmq.EVENT_HANDSHAKE_FAILED_AUTH
        )
        self._monitor = zmq.Socket.shadow(self._monitor_sock.underlying)
        sock.connect(self.endpoint)
        self._sockets_opened += 1
        self._sock = sock
        self._raw = raw
        self._last_host_s = time.time()

    def _close_socket(self) -> None:
        if self._monitor is not None:
            with contextlib.suppress(zmq.ZMQError):
                self._sock.disable_monitor()
            self._monitor_sock.close(linger=0)
            self._monitor = self._monitor_sock = None
        if self._sock is not None:
            self._sock.close(linger=0)
        self._sock = None
        self._raw = None

    def _reconnect(self, now_s: float) -> None:
        self._close_socket()
        self._open_socket()
        self._send_hello(now_s)

    def _try_send(self, frames) -> bool:
        try:
            self._raw.send_multipart(frames, zmq.NOBLOCK)
        except zmq.Again:
            return False
        return True

    def _send_control(self, msg) -> bool:
        frames = encode_message(msg)
        if not self._try_send(frames):
            return False
        nbytes = len(frames[0]) + len(frames[1])
        self.stats.control_bytes_sent += nbytes
        self._bucket.force(nbytes, time.time())
        return True

    def _send_hello(self, now_s: float) -> None:
        if now_s - self._last_hello_s < _HELLO_MIN_GAP_S or now_s - self._last_hello_try_s < _HELLO_RETRY_S:
            return
        self._last_hello_try_s = now_s
        # Not connected yet (IMMEDIATE): the send fails and is retried every _HELLO_RETRY_S.
        if self._send_control(self._hello):
            self._last_hello_s = now_s

    def _pump(self, now_s: float) -> None:
        """Send queued lists while the uplink cap allows."""
        q = self._send_queue
        while q:
            item = q[0]
            if item.expires_s <= now_s:
                q.popleft()
                self.stats.dropped_stale += 1
                continue
            if not self._bucket.consume(item.nbytes, now_s):
                return
            if not self._try_send(item.frames):
                self._bucket.force(-item.nbytes, now_s)  # refund: nothing went out
                self._retry_send_s = now_s + _RETRY_SEND_S
                return
            q.popleft()
            st = self.stats
            st.lists_sent += 1
            st.bytes_sent += item.nbytes
            st.send_latency_s.append(now_s - item.published_s)
            if st.first_send_s is None:
                st.first_send_s = now_s
            st.last_send_s = now_s

    def _next_wake_s(self, now_s: float) -> float:
        wake = now_s + _MAX_WAIT_S
        if self.joined:
            wake = min(wake, self._next_heartbeat_s, self._last_host_s + self._heartbeat_timeout_s)
            if self._send_queue:
                head = self._send_queue[0]
                wake = min(wake, max(self._retry_send_s, now_s + self._bucket.wait_time_s(head.nbytes, now_s)))
        elif self._last_hello_try_s > self._last_hello_s:
            wake = min(wake, self._last_hello_try_s + _HELLO_RETRY_S)
        else:
            wake = min(wake, self._last_hello_s + self._heartbeat_interval_s)
        return wake

    # --- protocol -----------------------------------------------------------------------------

    def _on_timers(self, now_s: float) -> None:
        if self.joined:
            if now_s - self._last_host_s > self._heartbeat_timeout_s:
                log.warning("%s: host silent for %.1f s; reconnecting", self.node_id, now_s - self._last_host_s)
                self._lost_host()
                self._reconnect(now_s)
                return
            if now_s >= self._next_heartbeat_s:
                self._send_control(Heartbeat(node_id=self.node_id, target_id=self.target_id, sent_time_ms=_ms(now_s)))
                self._next_heartbeat_s = now_s + self._heartbeat_interval_s
            self._pump(now_s)
        else:
            if self._refused is not None:
                reason, since_s = self._refused
                # A held id may be our own previous run's, which the host frees within two missed
                # heartbeats; retry that long, and more, before giving up.
                patience_s = self._heartbeat_timeout_s + 2.0 * self._heartbeat_interval_s
                if reason not in _TRANSIENT_REFUSALS or (reason == "id_in_use" and now_s - since_s > patience_s):
                    self._fail(
                        _REFUSALS.get(reason, "the host at {endpoint} refused us ({reason})").format(
                            node=self.node_id, endpoint=self.endpoint, reason=reason
                        )
                    )
                    return
            if now_s - self._last_no_welcome_warn_s >= _NO_WELCOME_WARN_S:
                self._last_no_welcome_warn_s = now_s
                log.warning(
                    "%s: no welcome from %s for %.0f s: %s",
                    self.node_id,
                    self.endpoint,
                    now_s - self._not_joined_since_s,
                    self._why_no_welcome(now_s),
                )
            if now_s - self._last_host_s > self._heartbeat_timeout_s:
                # Still no Welcome: start over on a fresh socket (cheap; drops ZMQ's stale state).
                self._reconnect(now_s)
            elif (
                now_s - self._last_hello_s >= self._heartbeat_interval_s or self._last_hello_try_s > self._last_hello_s
            ):
                self._send_hello(now_s)

    def _lost_host(self) -> None:
        self.joined = False
        self.peers = frozenset()
        self._not_joined_since_s = self._last_no_welcome_warn_s = time.time()

    def _fail(self, text: str) -> None:
        # Not logged above DEBUG: run() raises it, and the node prints it once as its last line.
        log.debug("%s: %s", self.node_id, text)
        if self._failure is None:
            self._failure = HostRefusedError(text)

    def _on_socket_events(self, now_s: float) -> None:
        if self._monitor is None:
            return
        for kind, value in pending_monitor_events(self._monitor):
            self._seen[zmq.Event(kind).name] = now_s
            if kind == zmq.EVENT_HANDSHAKE_FAILED_AUTH:
                self._fail(
                    f"the host at {self.endpoint} refused our CurveZMQ key (--curve-secret-key): its "
                    f"public key is not in the host's --curve-dir"
                )
            elif kind == zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL and value == zmq.PROTOCOL_ERROR_ZMTP_MECHANISM_MISMATCH:
                mine = "uses CurveZMQ" if self.curve is not None else "does not use CurveZMQ"
                self._fail(
                    f"the host at {self.endpoint} and this node disagree on CurveZMQ (this node {mine}): "
                    f"give both keys (--curve-secret-key, --curve-server-key) or neither, as the host does"
                )

    def _why_no_welcome(self, now_s: float) -> str:
        """A guess from the socket's recent events (last heartbeat timeout) at why we are not joined."""
        if self._refused is not None:
            return _REFUSALS[self._refused[0]].format(node=self.node_id, endpoint=self.endpoint) + "; retrying"
        recent = {k for k, t in self._seen.items() if now_s - t <= max(self._heartbeat_timeout_s, 2.0)}
        if "HANDSHAKE_FAILED_NO_DETAIL" in recent or "HANDSHAKE_FAILED_PROTOCOL" in recent:
            return (
                "the connection is up but the CurveZMQ handshake fails: is --curve-server-key the host's "
                "public key (and is it a gleam-host)?"
            )
        if "HANDSHAKE_SUCCEEDED" in recent or "CONNECTED" in recent:
            return (
                "connected, but the host does not answer our hello: is it a gleam-host of protocol v1? "
                "(its log says why it drops our messages)"
            )
        return "cannot connect: is gleam-host running there, and are the address and port right (firewall)?"

    def _reject(self, reason: str) -> None:
        self.stats.rejected[reason] = self.stats.rejected.get(reason, 0) + 1

    def _receive_batch(self) -> None:
        for _ in range(_RECV_BATCH):
            try:
                frames = self._raw.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                return
            try:
                msg = decode_message(frames)
            except ProtocolError as exc:
                self._reject(exc.reason)
                continue
            self._on_message(msg, frames, time.time())

    def _on_message(self, msg, frames, now_s: float) -> None:
        if msg.target_id != self.target_id:
            self._reject("wrong_target")
            return
        if isinstance(msg, Welcome):
            if msg.node_id != self.node_id:
                self._reject("wrong_node")
                return
            if self._ever_joined and (not self.joined or msg.host_epoch != self.host_epoch):
                self.stats.rejoins += 1
            if not self.joined:
                self.stats.joins += 1
                log.info(
                    "%s joined %s (epoch %s, peers %s)", self.node_id, self.target_id, msg.host_epoch, list(msg.peers)
                )
            self._ever_joined = True
            self.joined = True
            self._host_from_us = 0  # the host counts dropped_lists_from_you from this join
            self._refused = None
            # Beat at least as often as the host asks, and three times per its timeout, so a host
            # configured with a short timeout never drops a node that only heartbeats.
            self._heartbeat_interval_s = max(
                _MIN_HEARTBEAT_INTERVAL_S,
                min(
                    self._own_heartbeat_interval_s,
                    msg.heartbeat_interval_ms / 1000.0,
                    msg.heartbeat_timeout_ms / 3000.0,
                ),
            )
            self.host_epoch = msg.host_epoch
            self.host_decodes = tuple(msg.decodes)
            self.host_forward = msg.forward
            self.peers = frozenset(msg.peers)
            self._last_host_s = now_s
            self._next_heartbeat_s = now_s + self._heartbeat_interval_s
            self._events.append(msg)
            self._pump(now_s)
        elif isinstance(msg, HostHeartbeat):
            if msg.host_epoch != self.host_epoch or not self.joined:
                # A host we have not joined (restarted, or it forgot us): join it now.
                if self.joined:
                    log.info(
                        "%s: host epoch changed %s -> %s; re-joining", self.node_id, self.host_epoch, msg.host_epoch
                    )
                    self._lost_host()
                self._last_host_s = now_s
                self._send_hello(now_s)
                return
            self._last_host_s = now_s
            self.peers = frozenset(msg.peers)
            self.stats.host_dropped_lists_for_us = msg.dropped_lists_for_you
            self.stats.host_queued_lists_for_us = msg.queued_lists_for_you
            # Counted by the host since our join: add what is new (a smaller count is a new join).
            reported = msg.dropped_lists_from_you
            new = reported - self._host_from_us if reported >= self._host_from_us else reported
            self.stats.host_dropped_lists_from_us += new
            self._host_from_us = reported
        elif isinstance(msg, PeerLeft) and msg.node_id == self.node_id and msg.reason in _REFUSALS:
            # The host refuses our hello; the timers give up (at once, or for a held id after a
            # heartbeat timeout and two intervals) unless a Welcome comes first. Hellos go on.
            if self.joined:
                self._lost_host()
            if msg.reason == "id_in_use" and not self._ever_joined and self._sockets_opened == 1:
                self._fail(_REFUSALS["id_in_use"].format(node=self.node_id, endpoint=self.endpoint))
                return
            if self._refused is None:
                log.warning("%s: host %s refused our hello (%s)", self.node_id, self.endpoint, msg.reason)
                self._refused = (msg.reason, now_s)
            self._last_host_s = now_s
        elif isinstance(msg, PeerLeft) and msg.node_id == self.node_id:
            # The host does not have us joined (it restarted, or timed us out): join it now.
            if self.joined:
                log.info(
                    "%s: host %s says we are not joined (%s); re-joining", self.node_id, msg.host_epoch, msg.reason
                )
                self._lost_host()
            self._last_host_s = now_s
            self._send_hello(now_s)
        elif isinstance(msg, (PeerJoined, PeerLeft)):
            if msg.host_epoch != self.host_epoch:
                # Another run of the host than the one we joined (PROTOCOL.md §9): join it.
                self._reject("other_epoch")
                if self.joined:
                    self._lost_host()
                self._send_hello(now_s)
                return
            self._last_host_s = now_s
            if isinstance(msg, PeerJoined):
                self.peers = self.peers | {msg.node_id}
            else:
                self.peers = self.peers - {msg.node_id}
            self._events.append(msg)
        elif isinstance(msg, SampleList):
            if not self.joined:
                self._reject("not_joined")
                return
            if msg.node_id == self.node_id:
                self._reject("own_list")
                return
            self._last_host_s = now_s
            self._received.append(msg)
            self._received_bytes += len(msg.block)
            while len(self._received) > self._received_max or (
                self._received_bytes > self._received_max_bytes and len(self._received) > 1
            ):
                self._received_bytes -= len(self._received.popleft().block)
                self.stats.dropped_received_overflow += 1
            self.stats.lists_received += 1
            self.stats.bytes_received += len(frames[0]) + len(frames[1])
            self._received_event.set()
        else:
            self._reject("node_only_type")
