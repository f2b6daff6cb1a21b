"""The demo's nodes in one process, on a fixed scene clock: for benchmarks and tests of what the
nodes make of each other's lists, without sockets, timing or the machine's load.

Each node is a real ``gleam_node.runtime.NodeRuntime`` built from the demo's own command line
(``gleam_demo.demo._node_argv``: the same cameras, brackets, exposures, gains and policy), and one
``step()`` runs every node's own update (``NodeRuntime._update``: capture with its bracket, pose,
sampling, the list and its scheduler budget, the gain graph, composition) once, then moves the scene
clock on by the policy's interval. Lists go through the real wire codec (``protocol.encode_message``
/ ``decode_message``) to every other node at once: an ideal host and link. A node's camera can be
blind (``marker=0``: it sees no marker). ``quality(node)`` scores its map as its stats.json would.
"""

from __future__ import annotations

import asyncio
import dataclasses
import pathlib
import tempfile
import time
from collections import deque
from types import SimpleNamespace

from gleam_demo import demo

SCENE_START_S = 0.4


class Room:
    """An ideal host: every list published goes through the wire codec to every other node."""

    def __init__(self) -> None:
        self.inbox: dict[str, list] = {}

    def join(self, node_id: str) -> "Link":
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


class Link:
    """What NodeRuntime reads of its HostLink (transport.HostLink), for one node in a Room."""

    def __init__(self, node_id: str, room: Room) -> None:
        from protocol import SAMPLE_ENCODINGS

        self.node_id, self.room = node_id, room
        self.joined = True
        self.host_decodes, self.host_forward = SAMPLE_ENCODINGS, "all"  # an ideal host takes every encoding
        self.endpoint = "in-process"
        self.send_queue_length = 0
        self.stats = SimpleNamespace(send_latency_s=deque(), dropped_for_bandwidth=0, host_dropped_lists_for_us=0,
                                     host_dropped_lists_from_us=0, bytes_sent=0)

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
    (``lone``); ``blind``: indices of nodes whose camera sees no marker."""

    def __init__(self, config: demo.DemoConfig, *, blind=(), lone: bool = False) -> None:
        from gleam_node.cli import _run_parser, build_config
        from gleam_node.runtime import NodeRuntime
        from gleam_node.scheduler import LinkCaps, Scheduler, wire_size_function
        from gleam_node.synthetic import SyntheticCamera, SyntheticConfig
        from protocol import MAX_SAMPLES_PER_LIST

        self.t_s = SCENE_START_S
        self.epoch_s = time.time() - 3600.0  # capture times an hour ago: never clamped to "now"
        self.room = None if lone else Room()
        self._tmp = tempfile.TemporaryDirectory()
        self.nodes: dict[str, NodeRuntime] = {}
        for k in range(1 if lone else config.nodes):
            node_id = "single" if lone else f"node-{k}"
            spec = demo._camera_spec(360.0 * k / config.nodes, config, self.epoch_s, k, room=not lone)
            if k in blind:
                spec += ",marker=0"
            argv = demo._node_argv(node_id, spec, pathlib.Path(self._tmp.name) / node_id, config, None, k)
            cfg = dataclasses.replace(build_config(_run_parser().parse_args(argv[argv.index("run") + 1:])),
                                      out_dir=None, host=None, kernels="numba")
            cam = SyntheticCamera(SyntheticConfig.from_options(spec.split(":", 1)[1]))
            cam.read = self._reader(cam)
            rt = NodeRuntime(cfg, camera_opener=lambda cam=cam: cam)
            rt._setup_blocking()
            rt.scheduler = Scheduler(
                policy=rt.policy, caps=LinkCaps(uplink_bytes_per_s=cfg.bandwidth_bytes_per_s,
                                                downlink_bytes_per_s=cfg.effective_downlink_bytes_per_s),
                list_bytes=wire_size_function(node_id=node_id, target_id=rt.target.target_id,
                                              peers=lambda rt=rt: () if rt.link is None else tuple(rt.link.peers),
                                              encoding=rt.list_encoding, estimate=rt.block_size),
                max_samples=MAX_SAMPLES_PER_LIST)
            rt._stop = asyncio.Event()
            if self.room is not None:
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

    def run(self, updates: int) -> None:
        async def go():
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
