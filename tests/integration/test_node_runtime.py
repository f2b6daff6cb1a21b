"""The node runtime in-process: freshness vs resolution when a lamp switches off, camera faults,
marker loss, a host that goes away and comes back, and ``--once`` on an HDR image."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import math
import time

import numpy as np
import pytest

from gleam_node import cli
from gleam_node.mapping import compose, cubemap
from gleam_node.outputs import metrics
from gleam_node.config import NodeConfig
from gleam_node.policy import Policy, get_policy
from gleam_node.runtime import NodeRuntime, UpdateRecord
from inproc_host import start_host  # tests/integration is on sys.path
from static_shot import write_static_shot
from gleam_node.synthetic import SyntheticCamera, SyntheticConfig

LAMP_OFF_S = 1.5  # scene time at which the lamp switches off


@pytest.fixture(scope="module", autouse=True)
def _warm_kernels():
    # Compile/load numba kernels before the clocks of these tests start.
    compose.warm_up()


def _run(config: NodeConfig, *, opener, until, timeout_s: float = 20.0):
    """Run a NodeRuntime until ``until(records)`` is true (checked after every update)."""
    records: list[UpdateRecord] = []
    runtime: NodeRuntime | None = None

    def on_update(rec: UpdateRecord) -> None:
        records.append(rec)
        if until(records):
            runtime.request_stop("test condition met")

    runtime = NodeRuntime(config, on_update=on_update, camera_opener=opener)

    async def main():
        return await asyncio.wait_for(runtime.run(), timeout_s)

    code = asyncio.run(main())
    return code, records, runtime


def _lamp_value(faces: np.ndarray, direction: np.ndarray) -> float:
    return float(cubemap.sample_cubemap(faces, direction[None], bilinear=True)[0, 0])  # red channel


@pytest.mark.parametrize("policy_name", ["freshness-5", "resolution-2"])
def test_lamp_off_leaves_fresh_maps_and_lingers_in_resolution_maps(policy_name, tmp_path):
    """Thesis §4.1.4/§4.2.3: freshness purges stale light within max age + one update interval;
    resolution keeps the lamp's old samples (up to its 1 s age) and the lamp lingers.

    The own map is built from the sent lists here (own_map "list", the thesis's way): with the
    default whole-frame own map the newest frame replaces older ones wherever it sees."""
    policy = dataclasses.replace(get_policy(policy_name), own_map="list")
    cams: list[SyntheticCamera] = []

    def opener():
        cam = SyntheticCamera(
            SyntheticConfig(azimuth_deg=215, elevation_deg=20, ldr=False, fps=0, lamp_off_s=LAMP_OFF_S)
        )
        cams.append(cam)
        return cam

    stop_after_s = LAMP_OFF_S + policy.max_age_s + 2 * policy.update_interval_s + 0.1
    cfg = NodeConfig(camera="synthetic", node_id="lamp-watch", policy=policy, seconds=15.0, quality=False)
    code, records, _ = _run(
        cfg, opener=opener, until=lambda rs: rs[-1].scene_time_s is not None and rs[-1].scene_time_s > stop_after_s
    )
    assert code == 0
    scene = cams[0].scene
    lamp = scene.environment.lamp_direction
    on = float(scene.ground_truth_radiance(lamp[None], 0.0)[0, 0])
    off = float(scene.ground_truth_radiance(lamp[None], LAMP_OFF_S + 1.0)[0, 0])
    threshold = off + 0.2 * (on - off)
    seen = [(r.scene_time_s, _lamp_value(r.faces, lamp)) for r in records if r.faces is not None and r.sampled]
    before = [v for t, v in seen if t < LAMP_OFF_S]
    after = [(t, v) for t, v in seen if t >= LAMP_OFF_S]
    assert before and after, f"run did not straddle the switch-off: {[t for t, _ in seen]}"
    assert min(before) > threshold, f"lamp not visible before it switched off: {before}"
    gone_at = next((t for t, v in after if v < threshold), None)
    assert gone_at is not None, f"lamp never left the {policy_name} map: {after}"
    # Once gone it stays gone (no stale sample comes back).
    assert all(v < threshold for t, v in after if t >= gone_at), after
    # Map time is the capture time of the sampled frame; allow 50 ms of capture-clock jitter.
    assert gone_at - LAMP_OFF_S <= policy.max_age_s + policy.update_interval_s + 0.05, (gone_at, after)
    if policy.priority == "freshness":
        assert after[0][1] < threshold, f"stale lamp in the first fresh map after switch-off: {after}"
    else:
        assert after[0][1] > threshold, f"resolution map dropped the lamp at once (no lingering): {after}"


class _ScriptedCamera:
    """A synthetic camera whose marker disappears between two scene times, then which ends."""

    is_live = False

    def __init__(self, *, hide_from_s: float, hide_until_s: float, end_after_frames: int) -> None:
        self._cam = SyntheticCamera(SyntheticConfig(azimuth_deg=0, elevation_deg=30, fps=0, width=320, height=240))
        self.scene = self._cam.scene
        self._hide = (hide_from_s, hide_until_s)
        self._frames = 0
        self._end_after = end_after_frames

    def default_intrinsics(self):
        return self._cam.default_intrinsics()

    def read(self):
        if self._frames >= self._end_after:
            return None
        self._frames += 1
        frame = self._cam.read()
        t = frame.truth["time_s"]
        if self._hide[0] <= t < self._hide[1]:  # something covers the marker and the ball
            frame = type(frame)(
                image=np.zeros_like(frame.image),
                capture_time_s=frame.capture_time_s,
                index=frame.index,
                is_hdr=frame.is_hdr,
                saturated=None,
                truth=frame.truth,
                gray=np.zeros_like(frame.gray) if frame.gray is not None else None,
            )
        return frame

    def close(self):
        self._cam.close()


def test_marker_loss_ages_samples_out_and_camera_end_wraps(tmp_path):
    policy = Policy("fault-test", "coverage", 300, 1, 300, 100, 16, 1)
    opened: list[_ScriptedCamera] = []

    def opener():
        cam = _ScriptedCamera(hide_from_s=0.5, hide_until_s=1.3, end_after_frames=20)
        opened.append(cam)
        return cam

    cfg = NodeConfig(
        camera="synthetic",
        node_id="faulty",
        policy=policy,
        seconds=15.0,
        out_dir=tmp_path,
        camera_retry_s=0.3,
        quality=False,
        write_interval_s=0.0,
    )
    code, records, runtime = _run(cfg, opener=opener, until=lambda rs: len(opened) >= 2 and rs[-1].sampled > 0)
    assert code == 0
    hidden = [r for r in records if r.scene_time_s is not None and 0.5 <= r.scene_time_s < 1.3]
    assert hidden and all(r.sampled == 0 and not r.pose_ok for r in hidden)
    # While the marker is hidden old samples age out: after max age the map holds none.
    late = [r for r in hidden if r.scene_time_s >= 0.5 + policy.max_age_s + 0.05]
    assert late and all(r.composed_samples == 0 for r in late), [(r.scene_time_s, r.composed_samples) for r in hidden]
    # ... and the last cubemap is kept (not replaced by an empty one).
    assert runtime.result is not None and runtime.result.sample_count > 0
    # End of the source: started again at once (a wrap, not a fault), sampling resumes.
    assert len(opened) == 2 and records[-1].sampled > 0
    stats = json.loads((tmp_path / "stats.json").read_text())
    assert stats["camera_feed"]["wraps"] == 1 and stats["camera_feed"]["errors"] == 0
    assert stats["pose_failures"].get("no_marker", 0) >= len(hidden)
    assert (tmp_path / "cubemap.npz").is_file()


def test_host_gone_keeps_composing_and_rejoins(tmp_path):
    from gleam_host.relay import RelayConfig
    from gleam_host.server import HostConfig, serve

    policy = Policy("host-test", "coverage", 300, 1, 500, 100, 16, 1)

    async def scenario():
        # Find a free port, then serve on it explicitly so the restarted host has the same endpoint.
        first_stop = asyncio.Event()
        ready = tmp_path / "ready"
        relay = RelayConfig(heartbeat_timeout_ms=1000)
        host1 = asyncio.create_task(
            serve(
                HostConfig(bind="tcp://127.0.0.1:*", ready_file=ready, relay=relay, stats_interval_s=0),
                shutdown_trigger=first_stop,
            )
        )
        deadline = time.monotonic() + 10
        while not ready.exists():
            assert time.monotonic() < deadline, "host never became ready"
            await asyncio.sleep(0.02)
        endpoint = ready.read_text().strip()
        phases: dict[str, int] = {}
        runtime: NodeRuntime | None = None
        second_stop = asyncio.Event()
        host2: list[asyncio.Task] = []

        def on_update(rec: UpdateRecord) -> None:
            link = runtime.link
            if "joined" not in phases and link.joined and runtime.stats()["link"]["lists_sent"] > 0:
                phases["joined"] = rec.index
                first_stop.set()  # the host goes away
            elif "joined" in phases and "alone" not in phases and not link.joined:
                phases["alone"] = rec.index
                host2.append(
                    asyncio.get_running_loop().create_task(
                        serve(HostConfig(bind=endpoint, relay=relay, stats_interval_s=0), shutdown_trigger=second_stop)
                    )
                )
            elif "alone" in phases and link.joined and link.stats.rejoins >= 1:
                phases["rejoined"] = rec.index
                runtime.request_stop("rejoined")
            if "alone" in phases and "rejoined" not in phases:
                # Alone: still sampling and composing its own samples.
                assert rec.sampled > 0 and rec.composed_samples > 0

        cfg = NodeConfig(
            camera="synthetic",
            node_id="lonely",
            policy=policy,
            host=endpoint,
            seconds=20.0,
            quality=False,
            heartbeat_interval_ms=200,
            heartbeat_timeout_ms=800,
        )
        opener = lambda: SyntheticCamera(SyntheticConfig(fps=0, width=320, height=240))  # noqa: E731
        runtime = NodeRuntime(cfg, on_update=on_update, camera_opener=opener)
        code = await asyncio.wait_for(runtime.run(), 25)
        second_stop.set()
        await asyncio.wait_for(host1, 5)
        if host2:
            await asyncio.wait_for(host2[0], 5)
        return code, phases

    code, phases = asyncio.run(scenario())
    assert code == 0
    assert {"joined", "alone", "rejoined"} <= set(phases), phases
    assert phases["joined"] < phases["alone"] < phases["rejoined"]


def test_once_on_an_hdr_image_with_a_static_pose_writes_all_outputs(tmp_path, capsys):
    cam = SyntheticCamera(SyntheticConfig(azimuth_deg=30, elevation_deg=35, ldr=False, fps=0))
    image, target, frame = write_static_shot(tmp_path, cam)
    out = tmp_path / "out"
    code = cli.main(
        [
            "--camera",
            str(image),
            "--target",
            str(target),
            "--fov-deg",
            str(cam.config.fov_deg),
            "--policy",
            "resolution-2",
            "--once",
            "--out",
            str(out),
            "--log-level",
            "WARNING",
        ]
    )
    assert code == 0, capsys.readouterr().err
    for name in (
        "cubemap.npz",
        "px.png",
        "nx.png",
        "py.png",
        "ny.png",
        "pz.png",
        "nz.png",
        "cross.png",
        "equirect.hdr",
        "sh9.json",
        "light.json",
        "stats.json",
    ):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    stats = json.loads((out / "stats.json").read_text())
    # The own map uses the whole frame (every usable ball pixel), more than the 2000-sample list.
    assert (
        stats["frames_sampled"] == 1
        and stats["cubemap"]["sample_count"] == stats["samples"]["own_frame_samples"] > 2000
    )
    rejected = stats["samples"]["rejected_pixels"]
    assert rejected["total"] == rejected["last_update"] and rejected["total"].get("grazing", 0) > 0
    assert stats["running"] is False and stats["stop_reason"] == "--once done"
    assert stats["times_ms"]["outputs"]["n"] == 1  # the map is written once, not again at shutdown
    faces = np.load(out / "cubemap.npz")["faces"]
    truth = cam.scene.ground_truth_cubemap(faces.shape[1], 0.0)
    # The camera-facing half of the map (where the 2000 centre samples are) matches the scene.
    dirs = cubemap.face_texel_directions(faces.shape[1])
    facing = dirs @ (frame.truth["camera_position_m"] / np.linalg.norm(frame.truth["camera_position_m"])) > 0.9
    rel = np.abs(faces[facing] - truth[facing]).mean(axis=-1) / truth[facing].mean(axis=-1)
    assert np.median(rel) < 0.05, np.median(rel)  # the sun's rim is blurred by IDW; the rest is close
    # The sun is the dominant light, found where the scene has it.
    assert metrics.dominant_light_error_deg(faces, truth) < 5.0
    light = json.loads((out / "light.json").read_text())
    assert all(math.isfinite(x) for x in light["main_light"]["direction"])


def test_once_with_a_curve_host_composes_with_the_replayed_peer_list(tmp_path):
    """Over CurveZMQ, a --once node joins first and gets the host's replay of a live peer's newest
    list, so its single map has two viewpoints."""
    from gleam_common.keys import generate_keypair

    keys, authorised = tmp_path / "keys", tmp_path / "authorised"
    keys.mkdir()
    authorised.mkdir()
    host_public, host_secret = generate_keypair(keys, "host")
    node_keys = {}
    for name in ("peer", "once"):
        public, secret = generate_keypair(keys, name)
        (authorised / public.name).write_bytes(public.read_bytes())
        node_keys[name] = dict(curve_secret_key=secret, curve_server_key=host_public)

    policy = Policy("once-test", "coverage", 300, 1, 2000, 100, 16, 1)

    async def scenario():
        host, stop_host, endpoint = await start_host(tmp_path, curve_dir=authorised, curve_secret_key=host_secret)
        peer_sent = asyncio.Event()
        peer: NodeRuntime | None = None

        def on_peer_update(rec: UpdateRecord) -> None:
            if rec.sent:
                peer_sent.set()

        peer = NodeRuntime(
            NodeConfig(
                camera="synthetic",
                node_id="peer",
                policy=policy,
                host=endpoint,
                seconds=20.0,
                quality=False,
                **node_keys["peer"],
            ),
            on_update=on_peer_update,
            camera_opener=lambda: SyntheticCamera(SyntheticConfig(azimuth_deg=180, fps=0, width=320, height=240)),
        )
        peer_task = asyncio.create_task(peer.run())
        await asyncio.wait_for(peer_sent.wait(), 10)
        once = NodeRuntime(
            NodeConfig(
                camera="synthetic",
                node_id="once",
                policy=policy,
                host=endpoint,
                once=True,
                out_dir=tmp_path / "out",
                quality=False,
                **node_keys["once"],
            ),
            camera_opener=lambda: SyntheticCamera(SyntheticConfig(azimuth_deg=0, fps=0, width=320, height=240)),
        )
        code = await asyncio.wait_for(once.run(), 15)
        peer.request_stop("test done")
        await asyncio.wait_for(peer_task, 10)
        stop_host.set()
        await asyncio.wait_for(host, 5)
        return code, json.loads((tmp_path / "out" / "stats.json").read_text())

    code, stats = asyncio.run(scenario())
    assert code == 0
    assert stats["cubemap"]["nodes"] == ["once", "peer"], stats["cubemap"]
    assert stats["link"]["lists_sent"] == 1 and stats["samples"]["lists_received"] >= 1


def test_peer_lists_are_decoded_and_stored_off_the_event_loop(tmp_path):
    """Up to 16 MiB of peers' lists per drain: decoding and storing them runs in the compose
    worker, never on the loop (the store's one writer)."""
    import threading

    policy = Policy("ingest-test", "coverage", 300, 1, 2000, 100, 16, 1)
    adds: list[tuple[str, bool]] = []  # (node, on the loop thread)

    async def scenario():
        host, stop_host, endpoint = await start_host(tmp_path)
        loop_thread = threading.get_ident()
        done = asyncio.Event()
        a: NodeRuntime | None = None

        def on_a_update(rec: UpdateRecord) -> None:
            store = a.store
            if not getattr(store, "_spied", False):
                real_add = store.add

                def add(node_id, *args):  # records the calling thread, then stores as usual
                    adds.append((node_id, threading.get_ident() == loop_thread))
                    return real_add(node_id, *args)

                store.add, store._spied = add, True
            if sum(1 for node, _ in adds if node == "b") >= 3:
                done.set()

        def camera(azimuth):
            return lambda: SyntheticCamera(SyntheticConfig(azimuth_deg=azimuth, fps=20, width=320, height=240))

        a = NodeRuntime(
            NodeConfig(camera="synthetic", node_id="a", policy=policy, host=endpoint, seconds=20.0, quality=False),
            on_update=on_a_update,
            camera_opener=camera(0),
        )
        b = NodeRuntime(
            NodeConfig(camera="synthetic", node_id="b", policy=policy, host=endpoint, seconds=20.0, quality=False),
            camera_opener=camera(180),
        )
        tasks = [asyncio.create_task(n.run()) for n in (a, b)]
        await asyncio.wait_for(done.wait(), 15)
        for n in (a, b):
            n.request_stop("test done")
        await asyncio.wait_for(asyncio.gather(*tasks), 10)
        stop_host.set()
        await asyncio.wait_for(host, 5)

    asyncio.run(scenario())
    peer_adds = [on_loop for node, on_loop in adds if node == "b"]
    assert len(peer_adds) >= 3 and not any(peer_adds)
    assert not any(on_loop for node, on_loop in adds if node == "a")  # one writer: own lists too


def test_clipped_samples_travel_marked_and_stay_marked(tmp_path):
    """An 8-bit camera at exposure 1 clips the sun: its lists say so (SampleList.clipped_count) and
    its peer keeps the mark through the store into its map's stats."""
    policy = Policy("clip-test", "coverage", 800, 1, 2000, 100, 16, 1)
    got: list[int] = []  # clipped_count of b's lists as a stored them

    async def scenario():
        host, stop_host, endpoint = await start_host(tmp_path)
        done = asyncio.Event()
        a: NodeRuntime | None = None

        def on_a_update(rec: UpdateRecord) -> None:
            store = a.store
            if not getattr(store, "_spied", False):
                real_add = store.add

                def add(node_id, *args):  # (sequence, time, viewpoint, d, rad, solid, weight, clipped_count)
                    if node_id == "b":
                        got.append(int(args[7]) if len(args) > 7 else 0)
                    return real_add(node_id, *args)

                store.add, store._spied = add, True
            if len(got) >= 3 and a.selection is not None and a.selection.clipped is not None:
                done.set()

        def camera(**kw):
            return lambda: SyntheticCamera(SyntheticConfig(fps=20, width=320, height=240, **kw))

        a = NodeRuntime(
            NodeConfig(camera="synthetic", node_id="a", policy=policy, host=endpoint, seconds=20.0, quality=False),
            on_update=on_a_update,
            camera_opener=camera(azimuth_deg=0),
        )
        b = NodeRuntime(
            NodeConfig(
                camera="synthetic:ldr=1",
                node_id="b",
                policy=policy,
                host=endpoint,
                seconds=20.0,
                quality=False,
                exposure=1.0,
            ),
            camera_opener=camera(azimuth_deg=120, ldr=True, exposure=1.0),
        )
        tasks = [asyncio.create_task(n.run()) for n in (a, b)]
        await asyncio.wait_for(done.wait(), 15)
        stats = a.stats()
        for n in (a, b):
            n.request_stop("test done")
        await asyncio.wait_for(asyncio.gather(*tasks), 10)
        stop_host.set()
        await asyncio.wait_for(host, 5)
        return stats

    stats = asyncio.run(scenario())
    assert len(got) >= 3 and max(got) > 0  # the sun's pixels, the tail of b's lists
    assert stats["cubemap"]["clipped_samples"] > 0
