"""The host's relay logic, sans-IO: frames and `now` in, frames to send out.

`Relay` owns membership (join by Hello, liveness by any valid message, leave by Leave or heartbeat
timeout), routing, a per-downlink token bucket, and the counters behind the host's stats. Routing
is one of two modes (``RelayConfig.forward``, ``gleam-host --forward``):

- ``select`` (the default): the target's window holds every sender's newest list, and each
  receiver's downlink is filled, at most every ``select_interval_s``, with what its bucket holds
  of the samples that add most to its map: directions it has no recent sample of (its own lists
  say what it sees), then the changes, then the rest (gleam_host.forward). Forwarded lists stay
  one sender's each (its id, sequence and header, the runs recounted), never back to the sender;
  a late joiner is offered the whole window at its first turn.
- ``all`` (the thesis's host): a SampleList goes to every other joined node on the same target,
  never back to its sender, through per-recipient bounded queues (a slow receiver loses its
  *oldest* lists), with late-joiner replay (the newest list of each live peer younger than its
  max age).

Either way a receiver gets lists in an encoding its Hello ``decodes`` (a node of an older version
gets oct16_rgb9e5, re-encoded once per list). It never touches a socket or a clock: the asyncio
shell in `gleam_host.server` feeds it what the ROUTER socket received and sends what it hands back.

**Identity.** A node id belongs to the connection (ZMQ routing id) that joined with it, and, with
CurveZMQ, only to a key authorised for it (the shell passes the ids the connection's key may use).
A Hello claiming an id that another connection holds is refused unless that holder is gone: silent
for two of its heartbeat intervals, or unreachable (a probe sent to it fails). Refusals are answered
with a ``peer_left`` naming the claimed id itself and the reason (``id_in_use``, ``wrong_key``,
``host_full``), counted under that reason and logged at WARNING (rate-limited). Every other message
must carry the id its connection joined with, so nothing relayed carries an id its sender does not own.

**Fairness.** Each sender has an ingress budget (`RelayConfig.node_bytes_per_s`): a list beyond it
is dropped on arrival (``over_budget``, not even decoded) and the sender is told in its host
heartbeat (``dropped_lists_from_you``) so that it can send less. A connection that has not joined
has no budget: a message bigger than a control message from it is rejected (``not_joined``)
undecoded. Each recipient's queue is split by sender and served round-robin; when it is full the oldest list of the sender with the most queued is
dropped, so a flood only ever pushes out the flooder's own lists. Drops are counted by reason
globally and, per sender, in its `NodeStats.lists_dropped`.

Remote garbage is counted by reason and dropped, never forwarded and never raised (h11's "whose
fault" rule). Reasons beyond `ProtocolError.reason`: ``not_joined`` (a message other than Hello
from a routing id that has not joined), ``spoofed_id`` (a node id in the body other than the one its
connection joined with), ``wrong_target`` (target id differs from the one joined),
``host_only_type`` (a node sent a message only the host may send), and the refusals above.

All `now_s` arguments are one clock, unix epoch seconds (float): HostHeartbeat carries it as
`sent_time_ms`, and the age of a list is measured on it from the list's receipt (a queued list
older than its `max_age_ms` is dropped as ``stale`` instead of sent).
"""

from __future__ import annotations

import logging
import math
from collections import OrderedDict, deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from protocol import (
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
    frames_wire_bytes,
)
from protocol.bandwidth import TokenBucket
from protocol.messages import FORWARD_MODES

from . import forward as fwd

__all__ = ["RelayConfig", "Relay", "Outgoing", "NodeStats", "percentile", "REFUSAL_REASONS"]

log = logging.getLogger(__name__)

# Bounds on what a remote party can make the host remember.
_MAX_HINTED_IDS = 1024
_MIN_HEARTBEAT_INTERVAL_MS = 50
# Messages at most this big are control messages: never held against the ingress budget, so a node
# that spends its budget on lists still heartbeats.
_CONTROL_BYTES = 2048
_WARN_EVERY_S = 5.0  # one WARNING per (reason, node id) per this many seconds; the rest are counted
_CLAIM_TIMEOUT_S = 1.0  # a probe whose fate the shell never reported counts as "holder alive"

# Why a Hello was refused (sent back as peer_left.reason naming the node itself).
REFUSAL_REASONS = ("id_in_use", "wrong_key", "host_full")


@dataclass(frozen=True)
class RelayConfig:
    """Relay tunables (units in the names).

    heartbeat_timeout_ms: a node silent this long is dropped and its peers are told.
    downlink_bytes_per_s: cap on what the host sends to each node (0 = uncapped); a node may ask
        for a lower cap in its Hello.
    downlink_burst_s: bucket size of the downlink cap, as seconds of the rate (at least 1500 bytes).
    queue_max_lists: per-recipient queue of sample lists; when full the oldest is dropped.
    control_queue_max: per-recipient queue of control messages (joins, leaves, heartbeats).
    max_nodes: joined nodes beyond this are rejected (``host_full``).
    latency_window: how many recent relay latencies the percentiles are computed over.
    node_bytes_per_s: ingress budget of each sender (0 = unlimited); lists beyond it are dropped.
    node_burst_s: bucket size of that budget, as seconds of its rate.
    forward: "select" (fill each downlink with what its node lacks, gleam_host.forward) or "all"
        (relay every list to every other node of the target, as the thesis's host did).
    select_interval_s: with "select", a node's downlink is filled at most this often.
    select_burst_s: with "select", the downlink bucket holds this many seconds of its rate (what
        one turn may send).
    """

    heartbeat_timeout_ms: int = 3000
    downlink_bytes_per_s: float = 0.0
    downlink_burst_s: float = 0.1
    queue_max_lists: int = 16
    control_queue_max: int = 256
    max_nodes: int = 1024
    latency_window: int = 4096
    node_bytes_per_s: float = 0.0
    node_burst_s: float = 1.0
    forward: str = "select"
    select_interval_s: float = fwd.SELECT_INTERVAL_S
    select_burst_s: float = 0.3

    def __post_init__(self) -> None:
        if self.forward not in FORWARD_MODES:
            raise ValueError(f"forward must be one of {', '.join(FORWARD_MODES)}, got {self.forward!r}")
        if not (math.isfinite(self.select_interval_s) and self.select_interval_s > 0):
            raise ValueError(f"select_interval_s must be finite and > 0, got {self.select_interval_s}")
        if not (math.isfinite(self.select_burst_s) and self.select_burst_s > 0):
            raise ValueError(f"select_burst_s must be finite and > 0, got {self.select_burst_s}")
        if self.heartbeat_timeout_ms < 2 * _MIN_HEARTBEAT_INTERVAL_MS:
            raise ValueError(
                f"heartbeat_timeout_ms must be >= {2 * _MIN_HEARTBEAT_INTERVAL_MS}, got {self.heartbeat_timeout_ms}"
            )
        if not (math.isfinite(self.downlink_bytes_per_s) and self.downlink_bytes_per_s >= 0):
            raise ValueError(f"downlink_bytes_per_s must be finite and >= 0, got {self.downlink_bytes_per_s}")
        if not (math.isfinite(self.node_bytes_per_s) and self.node_bytes_per_s >= 0):
            raise ValueError(f"node_bytes_per_s must be finite and >= 0, got {self.node_bytes_per_s}")
        if not (math.isfinite(self.node_burst_s) and self.node_burst_s > 0):
            raise ValueError(f"node_burst_s must be finite and > 0, got {self.node_burst_s}")
        if self.queue_max_lists < 1 or self.control_queue_max < 1 or self.max_nodes < 1:
            raise ValueError("queue_max_lists, control_queue_max and max_nodes must be >= 1")


@dataclass
class NodeStats:
    """Counters for one node id (kept across rejoins)."""

    target_id: str = ""
    lists_in: int = 0
    bytes_in: int = 0
    lists_out: int = 0
    bytes_out: int = 0
    dropped_lists_for_node: int = 0  # recipient queue full → oldest dropped
    stale_lists_for_node: int = 0  # older than their max age before they could be sent
    unsendable_lists_for_node: int = 0  # the socket refused (peer gone)
    joins: int = 0
    left_reason: str | None = None
    lists_dropped: dict = field(default_factory=dict)  # this node's own lists dropped, by reason
    # --forward select: samples sent to this node by class (gleam_host.forward.CLASSES), and lists
    # of its peers it never got any of (a newer list of the same peer came first)
    samples_out: dict = field(default_factory=dict)
    lists_superseded_for_node: int = 0
    lists_transcoded_for_node: int = 0  # lists re-encoded for it (it does not decode their encoding)

    def as_dict(self) -> dict:
        out = dict(self.__dict__)
        out["lists_dropped"] = dict(sorted(self.lists_dropped.items()))
        out["samples_out"] = dict(self.samples_out)
        return out


@dataclass(slots=True)
class _Queued:
    frames: Sequence
    nbytes: int
    arrived_s: float
    expires_s: float
    sender: str


@dataclass(slots=True)
class Outgoing:
    """One multipart message for the shell to send to `routing_id` (ROUTER prepends it)."""

    routing_id: bytes
    frames: Sequence
    nbytes: int
    is_list: bool
    arrived_s: float = 0.0
    charged: bool = False
    expires_s: float = math.inf
    sender: str = ""
    probe: bool = False  # sent only to learn whether the recipient's connection is still there


class _Transcoded:
    """A list in the encodings it was asked for, each made once (for nodes that do not decode its own)."""

    __slots__ = ("msg", "_frames")

    def __init__(self, msg: SampleList) -> None:
        self.msg = msg
        self._frames: dict[str, tuple] = {}

    def frames(self, encoding: str) -> tuple:
        got = self._frames.get(encoding)
        if got is None:
            wl = fwd.window_list(self.msg, (), 0, 0.0)
            got = self._frames[encoding] = fwd.forwarded_frames(wl, np.arange(wl.count), encoding)
        return got


@dataclass(slots=True)
class _Latest:
    frames: Sequence
    nbytes: int
    arrived_s: float
    expires_s: float
    encoding: str = SAMPLE_ENCODING
    transcoded: _Transcoded | None = None


@dataclass(slots=True)
class _Node:
    routing_id: bytes
    node_id: str
    target_id: str
    max_age_ms: int
    heartbeat_interval_s: float
    last_seen_s: float
    next_heartbeat_s: float
    bucket: TokenBucket
    budget: TokenBucket
    stats: NodeStats
    # Lists for this node, one queue per sender, served round-robin (order = turn).
    data: OrderedDict = field(default_factory=OrderedDict)
    queued: int = 0
    control: deque = field(default_factory=deque)
    latest: _Latest | None = None
    blocked_until_s: float = 0.0
    dropped_since_join: int = 0
    over_budget_since_join: int = 0  # this node's own lists dropped over its ingress budget
    decodes: tuple = (SAMPLE_ENCODING,)  # the sample encodings it takes (its Hello)
    cells: fwd.ReceiverCells | None = None  # --forward select: what it holds, per cell
    last_select_s: float = -math.inf  # its last turn that sent something
    select_wait_s: float = -math.inf  # no turn before this (its bucket is filling)
    select_pending: bool = False  # the window may hold lists it has not had
    select_sends: deque = field(default_factory=deque)  # (time s, bytes) of its turns' lists (forward.CAP_WINDOW_S)

    def next_select_s(self, interval_s: float) -> float:
        return max(self.last_select_s + interval_s, self.select_wait_s)


@dataclass(slots=True)
class _Claim:
    """A Hello for an id held by another connection, waiting for the probe of that holder."""

    routing_id: bytes
    hello: Hello
    key_ids: frozenset | None
    since_s: float


def percentile(values: Sequence[float], q: float) -> float:
    """The q-th percentile (0..100) by nearest rank; nan for no values."""
    if not values:
        return math.nan
    ordered = sorted(values)
    rank = max(0, min(len(ordered) - 1, math.ceil(q / 100.0 * len(ordered)) - 1))
    return ordered[rank]


class Relay:
    """The relay state machine. See the module docstring.

    Args:
        config: tunables.
        host_epoch: identifies this run of the host (nodes rejoin when it changes).
        now_s: creation time, unix epoch seconds.
        seed: of the random part of ``--forward select``'s choices (the same inputs, the same choices).
    """

    def __init__(self, config: RelayConfig, *, host_epoch: str, now_s: float, seed: int = 0) -> None:
        self.config = config
        self._select = config.forward == "select"
        self._window: dict[str, dict[str, deque]] = {}  # target -> sender -> its newest WindowLists
        self._sender_cells: dict[str, dict[str, fwd.SenderCells]] = {}  # target -> sender -> levels
        self._rng = np.random.default_rng(seed)  # the random part of a selection (reproducible)
        self.select_turns = 0
        self.host_epoch = host_epoch
        self.started_s = now_s
        self._nodes: dict[bytes, _Node] = {}
        self._by_id: dict[str, bytes] = {}  # node id -> routing id of the connection that owns it
        self._claims: dict[bytes, _Claim] = {}  # holder's routing id -> contested claim
        self._warned_s: dict[tuple[str, str], list] = {}  # (reason, id) -> [last warning s, suppressed]
        self._targets: dict[str, dict[bytes, _Node]] = {}
        self._pending: set[bytes] = set()  # nodes with something queued
        self._hints: deque[Outgoing] = deque(maxlen=256)
        self._hinted_s: OrderedDict[bytes, float] = OrderedDict()
        self._node_stats: OrderedDict[str, NodeStats] = OrderedDict()
        self.rejects: dict[str, int] = {}
        self.drops: dict[str, int] = {}
        self.peers_left: dict[str, int] = {}
        self.messages_in = 0
        self.send_blocked = 0  # sends put back because a node's ZMQ pipe was full
        self.bytes_in = 0
        self._latencies_s: deque[float] = deque(maxlen=config.latency_window)
        self._next_timer_s = now_s
        self._next_send_s = math.inf

    # --- inspection -------------------------------------------------------------------------

    def members(self, target_id: str) -> tuple[str, ...]:
        """Node ids joined on `target_id`, in join order."""
        return tuple(n.node_id for n in self._targets.get(target_id, {}).values())

    @property
    def node_count(self) -> int:
        return len(self._nodes)

    def queued_lists(self, node_id: str) -> int:
        node = self._node_by_id(node_id)
        return node.queued if node else 0

    def _node_by_id(self, node_id: str) -> _Node | None:
        rid = self._by_id.get(node_id)
        return None if rid is None else self._nodes.get(rid)

    def next_deadline_s(self) -> float:
        """When the shell should call `handle_timer` / `pop_outgoing` again at the latest."""
        return min(self._next_timer_s, self._next_send_s)

    # --- input --------------------------------------------------------------------------------

    def receive(self, routing_id: bytes, frames: Sequence, now_s: float, key_ids: frozenset | None = None) -> None:
        """Handle one multipart message (`frames` without the routing id) from `routing_id`.

        Frames may be bytes or zmq.Frame objects (anything with the buffer protocol and len());
        accepted sample lists are forwarded as the very objects received (zero-copy fan-out).
        `key_ids`: with CurveZMQ, the node ids the sending connection's key is authorised for
        (None without CurveZMQ: any id may join).
        """
        nbytes = 0
        for frame in frames:
            nbytes += len(frame)
        self.messages_in += 1
        self.bytes_in += nbytes
        node = self._nodes.get(routing_id)
        if node is None and nbytes > _CONTROL_BYTES:
            # Only a Hello or a Heartbeat (far below the control size) makes sense before joining;
            # anything bigger is refused undecoded, so an unjoined connection has no budget to spend.
            self._reject("not_joined")
            return
        if node is not None and nbytes > _CONTROL_BYTES and not node.budget.consume(nbytes, now_s):
            # Over the sender's budget: dropped before the (costly) decode. It is still a sign of
            # life from that connection.
            node.last_seen_s = now_s
            self._drop_from(node.stats, "over_budget")
            node.over_budget_since_join += 1
            return
        try:
            msg = decode_message(frames)
        except ProtocolError as exc:
            self._reject(exc.reason)
            return
        if isinstance(msg, Hello):
            self._on_hello(routing_id, msg, now_s, key_ids)
            return
        if isinstance(msg, (Welcome, HostHeartbeat, PeerJoined, PeerLeft)):
            self._reject("host_only_type")
            return
        if node is None:
            self._reject("not_joined")
            holder = self._by_id.get(msg.node_id)
            if holder is None or holder == routing_id:  # an id another connection holds gets no hint
                self._hint(routing_id, msg.target_id, msg.node_id, now_s)
            return
        if msg.node_id != node.node_id:
            self._reject("spoofed_id")
            return
        if msg.target_id != node.target_id:
            self._reject("wrong_target")
            return
        node.last_seen_s = now_s
        if isinstance(msg, SampleList):
            self._on_sample_list(node, msg, frames, nbytes, now_s)
        elif isinstance(msg, Heartbeat):
            pass  # liveness only (last_seen_s above)
        elif isinstance(msg, Leave):
            self._remove(node, "leave", now_s)
        else:  # pragma: no cover - decode_message only returns the known types
            self._reject("unknown_type")

    def _reject(self, reason: str) -> None:
        self.rejects[reason] = self.rejects.get(reason, 0) + 1

    def _drop(self, reason: str, n: int = 1) -> None:
        self.drops[reason] = self.drops.get(reason, 0) + n

    def _drop_from(self, sender: NodeStats | None, reason: str, n: int = 1) -> None:
        """Count `n` dropped lists globally and against the sender whose lists they were."""
        self._drop(reason, n)
        if sender is not None:
            sender.lists_dropped[reason] = sender.lists_dropped.get(reason, 0) + n

    def _warn(self, reason: str, node_id: str, text: str, now_s: float) -> None:
        """WARNING at most once per `_WARN_EVERY_S` per (reason, id); says how many were held back."""
        key = (reason, node_id)
        entry = self._warned_s.get(key)
        if entry is not None and now_s - entry[0] < _WARN_EVERY_S:
            entry[1] += 1
            return
        more = f" ({entry[1]} more like it in the last {_WARN_EVERY_S:.0f} s)" if entry and entry[1] else ""
        if len(self._warned_s) > _MAX_HINTED_IDS:
            self._warned_s.clear()
        self._warned_s[key] = [now_s, 0]
        log.warning("%s%s", text, more)

    def _stats_for(self, node_id: str) -> NodeStats:
        stats = self._node_stats.get(node_id)
        if stats is None:
            stats = self._node_stats[node_id] = NodeStats()
            # Bounded memory: forget the oldest departed nodes first.
            while len(self._node_stats) > 2 * self.config.max_nodes:
                for key in self._node_stats:
                    if key not in self._by_id:
                        del self._node_stats[key]
                        break
                else:
                    break
        return stats

    def _hint(self, routing_id: bytes, target_id: str, node_id: str, now_s: float, reason: str = "not_joined") -> bool:
        """Tell a connection that talks to us without having joined why it is not joined.

        A ``peer_left`` naming the node itself: reason ``not_joined`` makes it re-join at once, both
        after a host restart (new epoch) and after this host timed it out (same epoch, which a
        heartbeat could not tell it); a refusal reason (`REFUSAL_REASONS`) tells it to give up.
        Rate-limited per routing id; the ids remembered are bounded. Returns whether it was sent.
        """
        last_s = self._hinted_s.get(routing_id)
        if last_s is not None and now_s - last_s < 0.25:
            return False
        self._hinted_s[routing_id] = now_s
        self._hinted_s.move_to_end(routing_id)
        while len(self._hinted_s) > _MAX_HINTED_IDS:
            self._hinted_s.popitem(last=False)
        frames = encode_message(
            PeerLeft(target_id=target_id, node_id=node_id, host_epoch=self.host_epoch, reason=reason)
        )
        self._hints.append(Outgoing(routing_id, frames, _size(frames), False))
        return True

    def _refuse(self, routing_id: bytes, msg: Hello, reason: str, detail: str, now_s: float) -> None:
        self._reject(reason)
        self._hint(routing_id, msg.target_id, msg.node_id, now_s, reason)
        self._warn(reason, msg.node_id, f"refused a hello as {msg.node_id!r} ({reason}): {detail}", now_s)

    def _stale_after_s(self, node: _Node) -> float:
        """Silence after which a held id may be taken over by a new connection (two missed beats)."""
        return min(self.config.heartbeat_timeout_ms / 1000.0, 2.0 * node.heartbeat_interval_s + 0.1)

    def _on_hello(self, routing_id: bytes, msg: Hello, now_s: float, key_ids: frozenset | None = None) -> None:
        if key_ids is not None and msg.node_id not in key_ids:
            allowed = ", ".join(sorted(key_ids)) or "no id"
            self._refuse(routing_id, msg, "wrong_key", f"its CurveZMQ key is authorised as {allowed}", now_s)
            return
        node = self._nodes.get(routing_id)
        if node is not None and node.node_id != msg.node_id:
            self._reject("spoofed_id")  # one connection, one id
            return
        holder_rid = self._by_id.get(msg.node_id)
        if holder_rid is not None and holder_rid != routing_id:
            holder = self._nodes[holder_rid]
            if now_s - holder.last_seen_s <= self._stale_after_s(holder):
                # Live by its messages; ask the socket whether its connection still exists (a
                # restarted node's old connection is gone at once). The answer comes to
                # sent() / blocked() (alive: refuse) or failed() (gone: the claim joins).
                if holder_rid not in self._claims:
                    frames = encode_message(self._host_heartbeat(holder, now_s))
                    self._hints.append(Outgoing(holder_rid, frames, _size(frames), False, now_s, probe=True))
                self._claims[holder_rid] = _Claim(routing_id, msg, key_ids, now_s)
                return
            self._remove(holder, "replaced", now_s)
        node = self._nodes.get(routing_id)
        if node is not None and node.target_id != msg.target_id:
            self._remove(node, "moved", now_s)
            node = None
        if node is None and len(self._nodes) >= self.config.max_nodes:
            self._refuse(
                routing_id, msg, "host_full", f"{len(self._nodes)} nodes joined, the most this host takes", now_s
            )
            return
        interval_ms = max(
            _MIN_HEARTBEAT_INTERVAL_MS, min(msg.heartbeat_interval_ms, self.config.heartbeat_timeout_ms // 2)
        )
        rate = _min_cap(self.config.downlink_bytes_per_s, float(msg.downlink_bytes_per_s))
        burst_s = max(self.config.downlink_burst_s, self.config.select_burst_s if self._select else 0.0)
        burst = max(1500.0, rate * burst_s)
        stats = self._stats_for(msg.node_id)
        stats.target_id = msg.target_id
        stats.joins += 1
        stats.left_reason = None
        is_new = node is None
        if is_new:
            budget_rate = self.config.node_bytes_per_s
            node = _Node(
                routing_id=routing_id,
                node_id=msg.node_id,
                target_id=msg.target_id,
                max_age_ms=msg.max_age_ms,
                heartbeat_interval_s=interval_ms / 1000.0,
                last_seen_s=now_s,
                next_heartbeat_s=now_s + interval_ms / 1000.0,
                bucket=TokenBucket(rate, burst, now_s),
                budget=TokenBucket(budget_rate, max(1500.0, budget_rate * self.config.node_burst_s), now_s),
                stats=stats,
            )
            self._nodes[routing_id] = node
            self._by_id[msg.node_id] = routing_id
            self._targets.setdefault(msg.target_id, {})[routing_id] = node
            log.info("node %s joined target %s", msg.node_id, msg.target_id)
        else:
            # A rejoin (the node thinks it lost us): refresh its parameters, welcome it again.
            node.max_age_ms = msg.max_age_ms
            node.heartbeat_interval_s = interval_ms / 1000.0
            node.last_seen_s = now_s
            node.bucket.set_rate(rate, now_s, burst)
            node.data.clear()
            node.queued = 0
            node.control.clear()
        node.dropped_since_join = 0
        node.over_budget_since_join = 0
        node.decodes = tuple(msg.decodes)
        if self._select:
            # A (re)join starts from nothing held: every fresh list of the window is on offer again.
            node.cells = fwd.ReceiverCells()
            node.select_pending = True
            node.last_select_s = node.select_wait_s = -math.inf
            for lists in self._window.get(msg.target_id, {}).values():
                for wl in lists:
                    wl.sent_to.discard(msg.node_id)
            self._pending.add(routing_id)
        others = self._others(node)
        peers = tuple(n.node_id for n in others)
        self._control(
            node,
            Welcome(
                target_id=msg.target_id,
                node_id=msg.node_id,
                host_epoch=self.host_epoch,
                protocol_version=msg.protocol_version,
                peers=peers,
                heartbeat_interval_ms=interval_ms,
                heartbeat_timeout_ms=self.config.heartbeat_timeout_ms,
                decodes=SAMPLE_ENCODINGS,
                forward=self.config.forward,
            ),
            now_s,
        )
        if is_new:
            announce = encode_message(
                PeerJoined(target_id=msg.target_id, node_id=msg.node_id, host_epoch=self.host_epoch)
            )
            for other in others:
                self._control_frames(other, announce)
        # Late-joiner replay: the newest list of each live peer that is still fresh (with "select"
        # the window offers those at the node's first turn).
        for other in others if not self._select else ():
            latest = other.latest
            if latest is not None and latest.expires_s > now_s:
                self._enqueue(
                    node,
                    self._queued_for(
                        node,
                        latest.frames,
                        latest.nbytes,
                        latest.arrived_s,
                        latest.expires_s,
                        other.node_id,
                        latest.encoding,
                    ),
                )
        self._next_timer_s = min(self._next_timer_s, node.next_heartbeat_s)

    def _on_sample_list(self, node: _Node, msg: SampleList, frames: Sequence, nbytes: int, now_s: float) -> None:
        stats = node.stats
        stats.lists_in += 1
        stats.bytes_in += nbytes
        # Ages are measured on the host's clock from receipt (PROTOCOL.md §9): the sender's clock
        # may be skewed or stepped, so capture_time_ms is passed on but never trusted here.
        expires_s = now_s + msg.max_age_ms / 1000.0
        frames = tuple(frames)
        if self._select:
            self._into_window(node, msg, frames, nbytes, now_s)
            return
        node.latest = _Latest(frames, nbytes, now_s, expires_s, msg.encoding, _Transcoded(msg))
        for other in self._others(node):
            self._enqueue(
                other,
                self._queued_for(
                    other, frames, nbytes, now_s, expires_s, node.node_id, msg.encoding, node.latest.transcoded
                ),
            )

    def _queued_for(
        self,
        node: _Node,
        frames,
        nbytes: int,
        arrived_s: float,
        expires_s: float,
        sender: str,
        encoding: str,
        transcoded: _Transcoded | None = None,
    ) -> _Queued:
        """A list for ``node`` as it takes it: as received, or re-encoded once (cached) when it does
        not decode the list's encoding (a node of an older version)."""
        if encoding not in node.decodes and transcoded is not None:
            frames = transcoded.frames(fwd.best_encoding(node.decodes))
            nbytes = _size(frames)
            node.stats.lists_transcoded_for_node += 1
        return _Queued(frames, nbytes, arrived_s, expires_s, sender)

    # --- --forward select ---------------------------------------------------------------------

    def _into_window(self, node: _Node, msg: SampleList, frames: tuple, nbytes: int, now_s: float) -> None:
        """A sender's list replaces its previous one in the target's window; what it says the
        sender's camera sees and where its light changed is noted; its peers get a turn."""
        try:
            wl = fwd.window_list(msg, frames, nbytes, now_s, self._rng)
        except ProtocolError as exc:  # pragma: no cover - decode_message checked the block already
            self._reject(exc.reason)
            return
        lists = self._window.setdefault(node.target_id, {}).setdefault(node.node_id, deque())
        others = self._others(node)
        lists.append(wl)
        while lists and (len(lists) > fwd.WINDOW_LISTS or lists[0].expires_s <= now_s):
            old = lists.popleft()
            for other in others:
                if other.node_id not in old.sent_to and old.expires_s > now_s:
                    other.stats.lists_superseded_for_node += 1
        sender = self._sender_cells.setdefault(node.target_id, {}).setdefault(node.node_id, fwd.SenderCells())
        changed_cells = sender.update(wl, now_s)
        if node.cells is not None:
            node.cells.saw_own(wl, now_s)
        for other in others:
            other.select_pending = True
            if changed_cells >= fwd.CHANGE_TURN_CELLS:
                other.last_select_s = -math.inf  # a turn now (its bucket and cap window permitting)
            self._pending.add(other.routing_id)

    def _select_turn(self, node: _Node, now_s: float, out: list) -> None:
        """Fill ``node``'s downlink with what it lacks of the window (gleam_host.forward), and note
        when its next turn may come (``select_pending`` False: nothing is left to offer)."""
        window = self._window.get(node.target_id, {})
        senders = self._sender_cells.get(node.target_id, {})
        cands = [
            wl
            for sender, lists in window.items()
            if sender != node.node_id
            for wl in lists
            if node.node_id not in wl.sent_to and wl.expires_s > now_s
        ]
        if not cands:
            node.select_pending = False
            return
        bucket = node.bucket
        rate = bucket.rate_bytes_per_s
        # Within the cap over any window of CAP_WINDOW_S, not only on average: the bucket's burst
        # would put a few seconds' mean over it.
        budget = min(
            bucket.available(now_s), fwd.window_room_bytes(node.select_sends, now_s, rate) if rate else math.inf
        )
        best = fwd.best_encoding(node.decodes)
        # A list goes whole in its own encoding where the node takes it (as received, no copy); a
        # part of one in the densest the node takes.
        cost = [
            len(wl.msg.block) / max(wl.count, 1)
            if wl.msg.encoding in node.decodes
            else (wl.dense_bytes_per_sample() if best != SAMPLE_ENCODING else 8.0)
            for wl in cands
        ]
        overhead = [float(fwd.list_overhead_bytes(wl)) for wl in cands]
        smallest = min(o + c * min(fwd.MIN_SAMPLES_PER_LIST, wl.count) for o, c, wl in zip(overhead, cost, cands))
        if budget < smallest:
            node.select_wait_s = now_s + self._select_wait_s(node, smallest, now_s)
            return
        self.select_turns += 1
        classes = [
            fwd.classify(wl, senders.get(wl.msg.node_id) or fwd.SenderCells(), node.cells, now_s) for wl in cands
        ]
        # A part of a list costs more per sample than the whole (its directions lie further apart).
        picks = fwd.choose(
            classes,
            [wl.first for wl in cands],
            [c * 1.15 for c in cost],
            overhead,
            budget,
            self._rng,
            ranks=[wl.rank for wl in cands],
        )
        sent_any = False
        room = budget
        for wl, cl, idx in zip(cands, classes, picks):
            if not idx.size:
                continue
            whole = idx.size == wl.count and wl.msg.encoding in node.decodes
            frames = fwd.forwarded_frames(wl, idx, wl.msg.encoding if whole else best)
            nbytes = frames_wire_bytes(frames)  # (what the link carries: the cap counts ZMTP framing too)
            if nbytes > room:  # (the choice's estimate fell short: the part waits for a later turn)
                continue
            room -= nbytes
            bucket.force(nbytes, now_s)
            if rate:
                node.select_sends.append((now_s, nbytes))
            out.append(
                Outgoing(node.routing_id, frames, nbytes, True, wl.arrived_s, True, wl.expires_s, wl.msg.node_id)
            )
            wl.sent_to.add(node.node_id)
            node.cells.got(wl.cells[idx], now_s, wl.expires_s)
            by_class = np.bincount(cl[idx], minlength=len(fwd.CLASSES))
            samples_out = node.stats.samples_out
            for name, n in zip(fwd.CLASSES, by_class.tolist()):
                samples_out[name] = samples_out.get(name, 0) + n
            sent_any = True
        node.select_pending = any(node.node_id not in wl.sent_to for wl in cands)
        if sent_any:
            node.last_select_s = now_s
        else:  # the budget did not reach any list's share: wait for more of it
            node.select_wait_s = now_s + self._select_wait_s(node, 2 * smallest, now_s)

    def _select_wait_s(self, node: _Node, nbytes: float, now_s: float) -> float:
        """Seconds until ``node``'s downlink may take ``nbytes`` (its bucket and its cap's window)."""
        rate = node.bucket.rate_bytes_per_s
        window = fwd.window_wait_s(node.select_sends, nbytes, now_s, rate) if rate else 0.0
        return max(node.bucket.wait_time_s(nbytes, now_s), window)

    def _others(self, node: _Node) -> list[_Node]:
        """The other joined nodes of ``node``'s target (everyone it relays to and hears from)."""
        return [n for rid, n in self._targets.get(node.target_id, {}).items() if rid != node.routing_id]

    def _enqueue(self, node: _Node, item: _Queued, front: bool = False) -> None:
        queue = node.data.get(item.sender)
        if queue is None:
            queue = node.data[item.sender] = deque()
            if front:
                node.data.move_to_end(item.sender, last=False)
        if front:
            queue.appendleft(item)
            node.data.move_to_end(item.sender, last=False)  # its turn again first
        else:
            queue.append(item)
        node.queued += 1
        if node.queued > self.config.queue_max_lists:
            # Fair drop: the oldest list of the sender with the most queued (a flood evicts itself).
            victim = max(node.data, key=lambda s: len(node.data[s]))
            vq = node.data[victim]
            vq.popleft()
            if not vq:
                del node.data[victim]
            node.queued -= 1
            node.stats.dropped_lists_for_node += 1
            node.dropped_since_join += 1
            self._drop_from(self._node_stats.get(victim), "queue_full")
        self._pending.add(node.routing_id)

    def _control(self, node: _Node, msg, now_s: float) -> None:
        self._control_frames(node, encode_message(msg))

    def _control_frames(self, node: _Node, frames: list[bytes]) -> None:
        if len(node.control) >= self.config.control_queue_max:
            node.control.popleft()
            self._drop("control_queue_full")
        node.control.append(frames)
        self._pending.add(node.routing_id)

    def _remove(self, node: _Node, reason: str, now_s: float) -> None:
        self._nodes.pop(node.routing_id, None)
        if self._by_id.get(node.node_id) == node.routing_id:
            del self._by_id[node.node_id]
        self._pending.discard(node.routing_id)
        members = self._targets.get(node.target_id, {})
        members.pop(node.routing_id, None)
        if not members:
            self._targets.pop(node.target_id, None)
        # Its lists leave the window with it (a peer that left is no longer relayed).
        for table in (self._window, self._sender_cells):
            entries = table.get(node.target_id)
            if entries is not None:
                entries.pop(node.node_id, None)
                if not entries:
                    del table[node.target_id]
        if node.queued:
            self._drop(f"recipient_{reason}", node.queued)
        node.stats.left_reason = reason
        self.peers_left[reason] = self.peers_left.get(reason, 0) + 1
        log.info("node %s left target %s (%s)", node.node_id, node.target_id, reason)
        announce = encode_message(
            PeerLeft(target_id=node.target_id, node_id=node.node_id, host_epoch=self.host_epoch, reason=reason)
        )
        for other in members.values():
            self._control_frames(other, announce)

    def _host_heartbeat(self, node: _Node, now_s: float) -> HostHeartbeat:
        return HostHeartbeat(
            target_id=node.target_id,
            node_id=node.node_id,
            host_epoch=self.host_epoch,
            sent_time_ms=_ms(now_s),
            peers=tuple(n.node_id for n in self._others(node)),
            dropped_lists_for_you=node.dropped_since_join,
            queued_lists_for_you=node.queued,
            dropped_lists_from_you=node.over_budget_since_join,
        )

    def _settle_claim(self, holder_rid: bytes, holder_alive: bool, now_s: float) -> None:
        claim = self._claims.pop(holder_rid, None)
        if claim is None:
            return
        holder = self._nodes.get(holder_rid)
        if holder_alive and holder is not None:
            self._refuse(claim.routing_id, claim.hello, "id_in_use", "a live connection has joined with that id", now_s)
            return
        if holder is not None:
            self._remove(holder, "disconnected", now_s)
        self._on_hello(claim.routing_id, claim.hello, now_s, claim.key_ids)

    # --- timers -------------------------------------------------------------------------------

    def handle_timer(self, now_s: float) -> None:
        """Expire silent nodes and queue due host heartbeats."""
        timeout_s = self.config.heartbeat_timeout_ms / 1000.0
        next_s = now_s + timeout_s
        for holder_rid, claim in list(self._claims.items()):
            if now_s - claim.since_s > _CLAIM_TIMEOUT_S:
                self._settle_claim(holder_rid, True, now_s)
        for node in list(self._nodes.values()):
            if now_s - node.last_seen_s > timeout_s:
                self._remove(node, "timeout", now_s)
                continue
            next_s = min(next_s, node.last_seen_s + timeout_s)
            if now_s >= node.next_heartbeat_s:
                self._control(node, self._host_heartbeat(node, now_s), now_s)
                node.next_heartbeat_s = now_s + node.heartbeat_interval_s
            next_s = min(next_s, node.next_heartbeat_s)
        if self._claims:
            next_s = min(next_s, now_s + _CLAIM_TIMEOUT_S)
        self._next_timer_s = next_s

    # --- output -------------------------------------------------------------------------------

    def pop_outgoing(self, now_s: float) -> list[Outgoing]:
        """Everything that may be sent now: control first, then lists the downlink cap allows,
        taking the senders queued for each recipient in turn.

        The shell must report each item back with `sent`, `blocked` (socket full: it is put back)
        or `failed` (peer unreachable).
        """
        out: list[Outgoing] = []
        if self._hints:
            out.extend(self._hints)
            self._hints.clear()
        next_send_s = math.inf
        for rid in list(self._pending):
            node = self._nodes.get(rid)
            if node is None:
                self._pending.discard(rid)
                continue
            if node.blocked_until_s > now_s:
                next_send_s = min(next_send_s, node.blocked_until_s)
                continue
            while node.control:
                frames = node.control.popleft()
                nbytes = _size(frames)
                node.bucket.force(nbytes, now_s)
                out.append(Outgoing(rid, frames, nbytes, False, now_s, True))
            if node.select_pending and not node.data:
                if now_s >= node.next_select_s(self.config.select_interval_s):
                    self._select_turn(node, now_s, out)
                if node.select_pending:
                    next_send_s = min(next_send_s, node.next_select_s(self.config.select_interval_s))
            data = node.data
            while data:
                sender = next(iter(data))
                queue = data[sender]
                item = queue[0]
                if item.expires_s <= now_s:
                    queue.popleft()
                    node.queued -= 1
                    if not queue:
                        del data[sender]
                    node.stats.stale_lists_for_node += 1
                    node.dropped_since_join += 1
                    self._drop_from(self._node_stats.get(sender), "stale")
                    continue
                if not node.bucket.consume(item.nbytes, now_s):
                    next_send_s = min(next_send_s, now_s + node.bucket.wait_time_s(item.nbytes, now_s))
                    break
                queue.popleft()
                node.queued -= 1
                if queue:
                    data.move_to_end(sender)  # next sender's turn
                else:
                    del data[sender]
                out.append(Outgoing(rid, item.frames, item.nbytes, True, item.arrived_s, True, item.expires_s, sender))
            if not data and not node.control and not node.select_pending:
                self._pending.discard(rid)
        self._next_send_s = next_send_s
        return out

    def sent(self, item: Outgoing, now_s: float) -> None:
        """The shell handed `item` to the socket."""
        if item.probe:
            self._settle_claim(item.routing_id, True, now_s)
            return
        if not item.is_list:
            return
        node = self._nodes.get(item.routing_id)
        if node is not None:
            node.stats.lists_out += 1
            node.stats.bytes_out += item.nbytes
        self._latencies_s.append(now_s - item.arrived_s)

    def blocked(self, items: Sequence[Outgoing], now_s: float, retry_after_s: float = 0.005) -> None:
        """The socket's pipe to these recipients is full: requeue them in order, retry later."""
        self.send_blocked += len(items)
        for item in reversed(items):
            if item.probe:  # a full pipe is a live connection
                self._settle_claim(item.routing_id, True, now_s)
                continue
            node = self._nodes.get(item.routing_id)
            if node is None:
                continue
            if item.charged:
                node.bucket.force(-item.nbytes, now_s)
            if item.is_list:
                self._enqueue(
                    node, _Queued(item.frames, item.nbytes, item.arrived_s, item.expires_s, item.sender), front=True
                )
            else:
                node.control.appendleft(item.frames)
            node.blocked_until_s = now_s + retry_after_s
            self._pending.add(item.routing_id)
        self._next_send_s = min(self._next_send_s, now_s + retry_after_s)

    def failed(self, item: Outgoing, reason: str, now_s: float | None = None) -> None:
        """The socket could not route `item` (e.g. EHOSTUNREACH: the node's connection is gone)."""
        if item.probe:
            self._settle_claim(item.routing_id, False, item.arrived_s if now_s is None else now_s)
            return
        node = self._nodes.get(item.routing_id)
        if item.is_list:
            self._drop_from(self._node_stats.get(item.sender), reason)
            if node is not None:
                node.stats.unsendable_lists_for_node += 1

    # --- stats --------------------------------------------------------------------------------

    def stats(self, now_s: float) -> dict:
        """A JSON-able snapshot: per-node counters, rejects and drops by reason, relay latency."""
        lat = list(self._latencies_s)
        return {
            "host_epoch": self.host_epoch,
            "uptime_s": round(now_s - self.started_s, 3),
            "nodes_joined": len(self._nodes),
            "targets": {t: [n.node_id for n in m.values()] for t, m in self._targets.items()},
            "messages_in": self.messages_in,
            "bytes_in": self.bytes_in,
            "lists_in": sum(s.lists_in for s in self._node_stats.values()),
            "lists_out": sum(s.lists_out for s in self._node_stats.values()),
            "bytes_out": sum(s.bytes_out for s in self._node_stats.values()),
            "rejects": dict(sorted(self.rejects.items())),
            "rejects_total": sum(self.rejects.values()),
            "drops": dict(sorted(self.drops.items())),
            "peers_left": dict(sorted(self.peers_left.items())),
            "send_blocked": self.send_blocked,
            "forward": self.config.forward,
            "select_turns": self.select_turns,
            "relay_latency_ms": {
                "count": len(lat),
                "p50": _round_ms(percentile(lat, 50)),
                "p99": _round_ms(percentile(lat, 99)),
                "max": _round_ms(max(lat) if lat else math.nan),
            },
            "nodes": {node_id: s.as_dict() for node_id, s in self._node_stats.items()},
            # Joined nodes' queues now: lists waiting for them, and control messages.
            "queues": {n.node_id: {"lists": n.queued, "control": len(n.control)} for n in self._nodes.values()},
        }


def _size(frames: Sequence) -> int:
    return sum(len(f) for f in frames)


def _ms(now_s: float) -> int:
    return max(1, int(now_s * 1000.0))


def _round_ms(value_s: float) -> float | None:
    return None if math.isnan(value_s) else round(value_s * 1000.0, 3)


def _min_cap(a: float, b: float) -> float:
    """The tighter of two rate caps where 0 means uncapped."""
    if a <= 0.0:
        return b
    if b <= 0.0:
        return a
    return min(a, b)
