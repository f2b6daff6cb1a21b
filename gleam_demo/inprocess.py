"""The demo's nodes in one process, on a fixed scene clock: for benchmarks and tests of what the
nodes make of each other's lists, without sockets, timing or the machine's load.

Each node is a real ``gleam_node.runtime.NodeRuntime`` built from the demo's own command line
(``gleam_demo.demo._node_argv``: the same cameras, brackets, exposures, gains and policy), and one
``step()`` runs every node's own update (``NodeRuntime._update``: capture with its bracket, pose,
sampling, the list and its scheduler budget, the gain graph, composition) once, then moves the scene
clock on by the policy's interval. Lists go through the real wire codec (``protocol.encode_message``
/ ``decode_message``) to every other node at once: an ideal host and link; or (``forward="all"``
or ``"select"``) through the host's real relay (``gleam_host.relay.Relay``, sans-IO) on the scene
clock, each node's downlink paced by its cap as the host paces it (``RelayRoom``: a link without
latency or loss, the relay's decisions and buckets as they are). A node's camera can be blind
(``marker=0``: it sees no marker). ``quality(node)`` scores its map as its stats.json would.
"""

from __future__ import annotations

import asyncio
import dataclasses
import pathlib
import tempfile
import time
from collections import deque
from types import SimpleNamespace

import numpy as np

from gleam_demo import demo

SCENE_START_S = 0.4


class Room:
    """An ideal host: every list published goes through the wire codec to every other node."""

    def __init__(self) -> None:
        self.inbox: dict[str, list] = {}

    def join(self, node_id: str) -> Link:
        self.inbox[node_id] = []
        return Link(node_id, self)

    def leave(self, node_id: str) -> None:
        self.inbox.pop(node_id, None)

    def deliver(self, sender: str, msg) -> None:
        from protocol import decode_message, encode_message

        frames = encode_message(msg)
        for node, box in self.inbox.items():
            if node != sender:
                box.append(decode_message(frames))


class RelayRoom:
    """A host's relay in the room: lists go to ``gleam_host.relay.Relay`` (``forward`` "all" or
    "select", the host's own decisions and downlink buckets, on the scene clock) and what it sends
    lands in the receivers' inboxes at once. Counts every node's uplink and downlink bytes, and
    of the samples each receives how many are *new* to it: in a cell (HEALPix order 4, ~3.7 deg)
    where it had no sample of its own or received within the list's max age."""

    PUMP_STEP_S = 0.01  # the relay is asked for what it may send this often (its shell's timer)
    NEW_CELL_ORDER = 4
    HEARTBEAT_INTERVAL_S = 1.0  # every node's Heartbeat, as its transport sends it (Hello's default)

    def __init__(self, forward: str, t0_s: float) -> None:
        from gleam_host.relay import Relay, RelayConfig
        from protocol import SAMPLE_ENCODINGS

        self.relay = Relay(RelayConfig(forward=forward), host_epoch="inprocess", now_s=t0_s)
        self.forward, self.now_s = forward, t0_s
        self.host_decodes = SAMPLE_ENCODINGS
        self.inbox: dict[str, list] = {}
        self._rid: dict[str, bytes] = {}
        self._ids: dict[bytes, str] = {}
        self.up_bytes: dict[str, int] = {}
        self.down_bytes: dict[str, int] = {}
        self.received: dict[str, int] = {}
        self.new: dict[str, int] = {}
        self._own_until: dict = {}
        self._got_until: dict = {}
        self._next_heartbeat_s: dict[str, float] = {}

    def join(self, node_id: str, *, target_id: str, downlink_bytes_per_s: float, max_age_ms: int) -> Link:
        import numpy as np

        from protocol import Hello, encode_message
        from protocol.healpix import pixel_count

        self._target = target_id
        rid = f"rid-{node_id}".encode()
        self._rid[node_id], self._ids[rid] = rid, node_id
        self.inbox[node_id] = []
        for table in (self.up_bytes, self.down_bytes, self.received, self.new):
            table[node_id] = 0
        cells = pixel_count(self.NEW_CELL_ORDER)
        self._own_until[node_id] = np.full(cells, -np.inf)
        self._got_until[node_id] = np.full(cells, -np.inf)
        self.relay.receive(
            rid,
            encode_message(
                Hello(
                    node_id=node_id,
                    target_id=target_id,
                    decodes=self.host_decodes,
                    max_age_ms=max_age_ms,
                    downlink_bytes_per_s=int(downlink_bytes_per_s),
                )
            ),
            self.now_s,
        )
        self._next_heartbeat_s[node_id] = self.now_s + self.HEARTBEAT_INTERVAL_S
        self.pump(self.now_s)
        link = Link(node_id, self)
        link.host_forward = self.forward
        return link

    def leave(self, node_id: str) -> None:
        from protocol import Leave, encode_message

        rid = self._rid.pop(node_id, None)
        self._next_heartbeat_s.pop(node_id, None)
        if rid is not None:
            self.relay.receive(rid, encode_message(Leave(node_id=node_id, target_id=self._target)), self.now_s)
        self.inbox.pop(node_id, None)

    def _cells(self, msg):
        from protocol import decode_block
        from protocol.healpix import directions_to_pixels

        d, _ = decode_block(msg.block, msg.count, msg.encoding)
        return directions_to_pixels(d.astype(np.float64), self.NEW_CELL_ORDER) if msg.count else np.zeros(0, np.int64)

    def deliver(self, sender: str, msg) -> None:
        from protocol import encode_message, frames_wire_bytes

        self._target = msg.target_id
        frames = encode_message(msg)
        self.up_bytes[sender] += frames_wire_bytes(frames)
        cells = self._cells(msg)
        np.maximum.at(self._own_until[sender], cells, self.now_s + msg.max_age_ms / 1000.0)
        self.relay.receive(self._rid[sender], frames, self.now_s)

    def pump(self, until_s: float) -> None:
        """Run the relay's timer and sends from its clock to ``until_s`` (scene seconds)."""
        from protocol import Heartbeat, decode_message, encode_message, frames_wire_bytes

        t = self.now_s
        while True:
            # A node that sends no lists (its camera blind) still heartbeats, or the host drops it
            # after heartbeat_timeout_ms (as a real node's transport does, whatever it publishes).
            for node, due_s in self._next_heartbeat_s.items():
                if t >= due_s:
                    beat = Heartbeat(node_id=node, target_id=self._target, sent_time_ms=int(t * 1000))
                    self.relay.receive(self._rid[node], encode_message(beat), t)
                    self._next_heartbeat_s[node] = t + self.HEARTBEAT_INTERVAL_S
            self.relay.handle_timer(t)
            for item in self.relay.pop_outgoing(t):
                self.relay.sent(item, t)
                node = self._ids.get(item.routing_id)
                if not item.is_list or node not in self.inbox:
                    continue
                msg = decode_message(item.frames)
                self.down_bytes[node] += frames_wire_bytes(item.frames)
                cells = self._cells(msg)
                fresh = (self._own_until[node][cells] <= t) & (self._got_until[node][cells] <= t)
                self.received[node] += msg.count
                self.new[node] += int(fresh.sum())
                np.maximum.at(self._got_until[node], cells, t + msg.max_age_ms / 1000.0)
                self.inbox[node].append(msg)
            if t >= until_s:
                break
            t = min(t + self.PUMP_STEP_S, until_s)
        self.now_s = until_s


class Link:
    """What NodeRuntime reads of its HostLink (transport.HostLink), for one node in a Room."""

    def __init__(self, node_id: str, room: Room) -> None:
        from protocol import SAMPLE_ENCODINGS

        self.node_id, self.room = node_id, room
        self.joined = True
        self.host_decodes, self.host_forward = SAMPLE_ENCODINGS, "all"  # an ideal host takes every encoding
        self.endpoint = "in-process"
        self.send_queue_length = 0
        self.stats = SimpleNamespace(
            send_latency_s=deque(),
            dropped_for_bandwidth=0,
            host_dropped_lists_for_us=0,
            host_dropped_lists_from_us=0,
            bytes_sent=0,
        )

    @property
    def peers(self) -> frozenset[str]:
        return frozenset(self.room.inbox)

    def publish(self, msg) -> None:
        self.room.deliver(self.node_id, msg)

    def drain_received(self) -> list:
        out, self.room.inbox[self.node_id] = self.room.inbox.get(self.node_id, []), []
        return out


class InProcessRoom:
    """``nodes`` demo nodes (``demo.DemoConfig``) 360/N degrees apart, or node 0's camera alone
    (``lone``); ``blind``: indices of nodes whose camera sees no marker; ``forward``: lists go
    through the host's relay in that mode (``RelayRoom``), else to every node at once."""

    def __init__(self, config: demo.DemoConfig, *, blind=(), lone: bool = False, forward: str | None = None) -> None:
        from gleam_node.cli import _run_parser, build_config
        from gleam_node.runtime import NodeRuntime
        from gleam_node.scheduler import LinkCaps, Scheduler, wire_size_function
        from gleam_node.synthetic import SyntheticCamera, SyntheticConfig
        from protocol import MAX_SAMPLES_PER_LIST

        self.t_s = SCENE_START_S
        self.epoch_s = time.time() - 3600.0  # capture times an hour ago: never clamped to "now"
        self.room = None if lone else Room() if forward is None else RelayRoom(forward, SCENE_START_S)
        self._tmp = tempfile.TemporaryDirectory()
        self.nodes: dict[str, NodeRuntime] = {}
        for k in range(1 if lone else config.nodes):
            node_id = "single" if lone else f"node-{k}"
            spec = demo._camera_spec(360.0 * k / config.nodes, config, self.epoch_s, k, room=not lone)
            if k in blind:
                spec += ",marker=0"
            argv = demo._node_argv(node_id, spec, pathlib.Path(self._tmp.name) / node_id, config, None, k)
            cfg = dataclasses.replace(
                build_config(_run_parser().parse_args(argv[argv.index("run") + 1 :])),
                out_dir=None,
                host=None,
                kernels="numba",
            )
            cam = SyntheticCamera(SyntheticConfig.from_options(spec.split(":", 1)[1]))
            cam.read = self._reader(cam)
            rt = NodeRuntime(cfg, camera_opener=lambda cam=cam: cam)
            rt._setup_blocking()
            rt.scheduler = Scheduler(
                policy=rt.policy,
                caps=LinkCaps(
                    uplink_bytes_per_s=cfg.bandwidth_bytes_per_s,
                    downlink_bytes_per_s=cfg.effective_downlink_bytes_per_s,
                ),
                list_bytes=wire_size_function(
                    node_id=node_id,
                    target_id=rt.target.target_id,
                    peers=lambda rt=rt: () if rt.link is None else tuple(rt.link.peers),
                    encoding=rt.list_encoding,
                    estimate=rt.block_size,
                ),
                max_samples=MAX_SAMPLES_PER_LIST,
            )
            rt._stop = asyncio.Event()
            if isinstance(self.room, RelayRoom):
                rt.link = self.room.join(
                    node_id,
                    target_id=rt.target.target_id,
                    max_age_ms=rt.policy.max_age_ms,
                    downlink_bytes_per_s=cfg.effective_downlink_bytes_per_s,
                )
            elif self.room is not None:
                rt.link = self.room.join(node_id)
            self.nodes[node_id] = rt
        self.step_s = next(iter(self.nodes.values())).policy.update_interval_s

    def _reader(self, cam):
        count = iter(range(10**9))

        def read():  # the frame at the scene clock, at the exposure its bracket set
            return cam.frame_at(self.t_s, index=next(count), capture_time_s=self.epoch_s + self.t_s)

        return read

    async def step(self) -> None:
        """Every node's update once (in id order), then the clock moves on by one interval."""
        for rt in self.nodes.values():
            await rt._update()
        self.t_s += self.step_s
        if isinstance(self.room, RelayRoom):
            self.room.pump(self.t_s)

    def run(self, updates: int) -> None:
        async def go():
            for rt in self.nodes.values():  # an asyncio.Event binds to the first loop that waits on it
                rt._stop = asyncio.Event()
            for _ in range(updates):
                await self.step()

        asyncio.run(go())

    def remove(self, node_id: str) -> None:
        """``node_id`` leaves the room (its peers see it gone, as after a host's peer_left)."""
        rt = self.nodes.pop(node_id)
        rt.feed.close()
        if self.room is not None:
            self.room.leave(node_id)

    def quality(self, node_id: str) -> dict:
        """The node's map against the ground truth (stats.json's ``quality``), plus ``sampled``."""
        from gleam_node.runtime import _Snapshot

        rt = self.nodes[node_id]
        if rt.result is None:
            return {"sampled": rt._frames_sampled}
        q = rt._compute_quality(_Snapshot(rt.result, rt._selection, rt._map_time_s, rt._scene_time_s)) or {}
        return {**q, "sampled": rt._frames_sampled}

    def close(self) -> None:
        for rt in self.nodes.values():
            rt.feed.close()
        self._tmp.cleanup()
