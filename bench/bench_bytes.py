"""Benchmark: more light per byte (issue 25). The two list encodings' bytes per sample and map
quality, and the host's two relay modes (``--forward all`` / ``select``) for 1-8 nodes.

``codec``: HDR frames of the chrome ball from 4 azimuths (the synthetic room and real HDRIs from ../shared/data
as its environment), its list of N samples (``sampling.frame.select_list``, the node's own runs and
weights), encoded in ``oct16_rgb9e5`` and in ``hpx_lc_rice`` (and, as the reference, not encoded:
float32) and decoded as a peer would (``sample_lists.read_list``), composed as a peer's map
(``compose_cubemap`` at 32², the quality score's face size, with the runs' solid angles and
weights) and scored against the scene's truth (``metrics.compare``: PSNR (log), SH9 irradiance
error). Bytes per sample: the whole SampleList on the wire (framing, runs, a gain report on two
peers) over its sample count.

``relay``: the demo's nodes (``gleam_demo.inprocess.InProcessRoom``: real NodeRuntime updates with
the demo's cameras, brackets, gains and 64 kB/s links, on a fixed scene clock, every node in this
process) whose lists go through the host's real relay (``gleam_host.relay.Relay``, sans-IO, its
downlink buckets on the scene clock: a link without latency or loss) in each mode. Per run, per
node: uplink and downlink bytes/s (downlink cap 64 kB/s), the share of received samples that were
new to the receiver (a ~3.7 degree cell it had no sample of, own or received, within the max age),
coverage, PSNR (log), SH9 error at the end, and how long the lamp switching off (``lamp_off_s``)
takes to show in each node's map (the lamp's disk against its surroundings down half way from
before; the step is the policy's 200 ms update; and the share of that contrast still in the worst
map 1, 2 and 5 updates after), and how many nodes see the lamp in their map before and with their
own camera. The scenes (``SCENES``): ``ball`` and ``figurine`` with the room's lamp at azimuth
215, elevation 12 deg (every ball, and every figurine view, shows it), and ``figurine-hidden``,
the lamp low behind the figurine for node-0, a direction only node-2 sees at 3 nodes (the
figurine hides its marker from node-1). Each row is ``--repeats`` runs (the modes interleaved;
runs of the same code differ, by up to tens of points in the lamp figures): traffic and quality their means, the lamp
figures the median run's. The scene clock makes the figures independent of this machine's load;
in it a list published in one update reaches its receivers' next (the relay runs between
updates), in both modes. The cost of the relay's decisions is in ``cost`` (host CPU per list at
8 and 32 senders, select against all).

    python3 bench/bench_bytes.py [--section codec,relay,cost] [--nodes 1,2,4,6,8]
        [--targets ball,figurine,figurine-hidden] [--repeats 3] [--quick]

Prints markdown tables.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import statistics
import sys
import time
from pathlib import Path

for _name in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
DATA = Path(os.environ.get("GLEAM_SHARED_DATA") or ROOT.parent / "shared" / "data")

import numpy as np  # noqa: E402

LUMA = np.array([0.2126, 0.7152, 0.0722])
# Issue 25's done-when
MAX_BYTES_PER_SAMPLE = 5.0
PSNR_SLACK_DB, SH9_SLACK = 0.1, 0.002
UPLINK_SHARE_AT_6 = 0.8
DOWNLINK_CAP_BYTES_PER_S = 64000  # the demo's links (and so every downlink's cap in the relay runs)


# --- codec ----------------------------------------------------------------------------------------


def _environments() -> list[tuple[str, str | None]]:
    envs = [("synthetic room", None)]
    for rel in (
        "equirect/royal_esplanade_1k.hdr",
        "equirect/venice_sunset_1k.hdr",
        "probes/grace_cross.hdr",
        "probes/stpeters_cross.hdr",
    ):
        if (DATA / rel).is_file():
            envs.append((Path(rel).stem, str(DATA / rel)))
    return envs


AZIMUTHS = (0.0, 90.0, 180.0, 270.0)


def codec_table(counts=(800, 4000), face_size: int = 32, environments=()) -> bool:
    from gleam_node.mapping.compose import compose_cubemap
    from gleam_node.outputs import metrics
    from gleam_node.pose.target import synthetic_target
    from gleam_node.pose.tracking import Pose
    from gleam_node.sample_lists import healpix_order_for, list_message, read_list
    from gleam_node.sampling.frame import sample_frame, select_list
    from gleam_node.synthetic import SyntheticCamera, SyntheticConfig
    from protocol import DENSE_ENCODING, SAMPLE_ENCODING, encode_message, frames_wire_bytes
    from gleam_node.mapping.gains import GainReport

    print(
        f"\n### Codecs: bytes per sample and a peer's map from one list ({face_size}², radius 2; means over "
        f"the ball seen from {len(AZIMUTHS)} azimuths)\n"
    )
    print(
        "| environment | samples | encoding | bytes/sample (wire) | block bytes/sample | PSNR (log) dB | SH9 error "
        "| vs oct16: PSNR, SH9 |"
    )
    print("|---|---:|---|---:|---:|---:|---:|---|")
    report = GainReport(peers=("node-1", "node-2"), log_gain=np.zeros((2, 3)), sigma_log=np.full((2, 3), 0.01))
    ok = True
    for name, env in environments:
        views = []
        for az in AZIMUTHS:
            cfg = SyntheticConfig(fps=0, azimuth_deg=az, **({} if env is None else {"env": env}))
            cam = SyntheticCamera(cfg)
            frame = cam.frame_at(0.3)
            pose = Pose(frame.truth["rvec"], frame.truth["tvec"], True)
            dense = sample_frame(frame, pose, synthetic_target(), cam.intrinsics, order="image")
            views.append(dense)
        truth = cam.scene.ground_truth_cubemap(face_size, 0.3)
        reference = metrics.truth_reference(cam.scene.environment_faces())
        for n in counts:
            rows = {enc: [] for enc in (None, SAMPLE_ENCODING, DENSE_ENCODING)}
            for dense in views:
                lst = select_list(dense, max_samples=n, order="spread", skip_pixels=0, seed=1)
                for enc in rows:
                    msg = list_message(
                        lst,
                        np.arange(lst.count),
                        node_id="node-0",
                        target_id="table",
                        sequence=1,
                        max_age_ms=1000,
                        report=report,
                        encoding=enc or SAMPLE_ENCODING,
                        healpix_order=healpix_order_for(64),
                    )
                    got = read_list(msg)
                    d, rad = _list_floats(lst, msg) if enc is None else (got.directions, got.radiance)
                    res = compose_cubemap(
                        d,
                        rad,
                        face_size=face_size,
                        radius_texels=2,
                        solid_angle_sr=got.solid_angle_sr,
                        weight=got.weight,
                    )
                    q = metrics.compare(res.faces, truth, reference=reference)
                    rows[enc].append(
                        (
                            frames_wire_bytes(encode_message(msg)) / msg.count,
                            len(msg.block) / msg.count,
                            q["psnr_log_db"],
                            q["sh9_irradiance_relative_error"],
                        )
                    )
            mean = {enc: np.mean(np.array(v), axis=0) for enc, v in rows.items()}
            base = mean[SAMPLE_ENCODING]
            for enc, label in (
                (None, "float32 (not encoded)"),
                (SAMPLE_ENCODING, SAMPLE_ENCODING),
                (DENSE_ENCODING, DENSE_ENCODING),
            ):
                wire, block, psnr, sh9 = mean[enc]
                vs = ""
                if enc == DENSE_ENCODING:
                    worst = max(v[0] for v in rows[enc])
                    meets = (
                        worst <= MAX_BYTES_PER_SAMPLE and psnr >= base[2] - PSNR_SLACK_DB and sh9 <= base[3] + SH9_SLACK
                    )
                    ok &= meets
                    spread = [100 * (a[3] - b[3]) for a, b in zip(rows[enc], rows[SAMPLE_ENCODING])]
                    vs = (
                        f"{psnr - base[2]:+.2f} dB, {100 * (sh9 - base[3]):+.2f} pt (views {min(spread):+.2f} to "
                        f"{max(spread):+.2f}) {'meets' if meets else 'NO'}"
                    )
                wire_s = "-" if enc is None else f"{wire:.2f}"
                block_s = "12" if enc is None else f"{block:.2f}"
                print(f"| {name} | {n} | {label} | {wire_s} | {block_s} | {psnr:.2f} | {100 * sh9:.2f} % | {vs} |")
            sys.stdout.flush()
    return ok


def _list_floats(lst, msg):
    """The float32 samples of ``msg`` before encoding: the list's, matched to the block's order by
    the oct16 block's directions (the runs reorder a list; the oct16 block keeps that order)."""
    from protocol import decode_block

    d8, _ = decode_block(msg.block, msg.count, msg.encoding)
    near = np.argmax(d8 @ lst.directions.T, axis=1)
    return lst.directions[near].astype(np.float32), lst.radiance[near].astype(np.float32)


# --- relay ----------------------------------------------------------------------------------------

LAMP_OFF_S = 3.0  # scene seconds: the maps have settled by then
AFTER_S = 3.0


def _lamp_contrast(faces: np.ndarray, lamp: np.ndarray) -> float:
    """Luminance of the lamp's disk (6 deg) over its ring (10-16 deg) in a map: 1 when it is off."""
    from gleam_node.mapping import cubemap

    r = faces.shape[1]
    dirs = cubemap.face_texel_directions(r).reshape(-1, 3)
    cos = dirs @ lamp
    lum = faces.reshape(-1, 3) @ LUMA
    disk = cos > np.cos(np.radians(6.0))
    ring = (cos < np.cos(np.radians(10.0))) & (cos > np.cos(np.radians(16.0)))
    return float(lum[disk].mean() / max(lum[ring].mean(), 1e-9)) if disk.any() and ring.any() else float("nan")


TARGETS = {
    "ball": ROOT / "gleam_node" / "examples" / "target-chrome-ball.toml",
    "figurine": ROOT / "gleam_node" / "examples" / "target-figurine.toml",
}
# The relay section's scenes: (target, where the lamp hangs: azimuth, elevation deg). "figurine-hidden"
# puts the lamp low behind the figurine for node-0 (its view of the figurine reaches no direction
# within 9 deg of it) and the figurine hides its marker from node-1 (and node-2 at 6 nodes): at 3
# nodes only node-2 sees the lamp (the "a direction only that node sees"), at 4-6 nodes
# 2-3 nodes do (the fewest any direction gets with cameras 360/N degrees apart).
SCENES = {
    "ball": ("ball", (215.0, 12.0)),
    "figurine": ("figurine", (215.0, 12.0)),
    "figurine-hidden": ("figurine", (186.0, -42.0)),
}
OWN_LAMP_DEG = 9.0  # a node sees the lamp itself: at least OWN_LAMP_SAMPLES of its own samples this near
OWN_LAMP_SAMPLES = 3


async def _run_relay(nodes: int, forward: str, scene: str = "ball") -> dict:
    from gleam_demo import demo
    from gleam_demo.inprocess import InProcessRoom
    from gleam_node.synthetic.scene import ProceduralEnvironment

    target, (lamp_az, lamp_el) = SCENES[scene]
    cfg = demo.DemoConfig(
        nodes=nodes,
        include_single=False,
        serve=False,
        camera_options=f"target={TARGETS[target]},lamp_off_s={LAMP_OFF_S + 0.4:g},"
        f"lamp_azimuth_deg={lamp_az:g},lamp_elevation_deg={lamp_el:g}",
    )  # (scene time; the room starts at 0.4)
    room = InProcessRoom(cfg, forward=forward)
    lamp = ProceduralEnvironment(lamp_azimuth_deg=lamp_az, lamp_elevation_deg=lamp_el).lamp_direction
    try:
        steps_before = int(round(LAMP_OFF_S / room.step_s))
        steps_after = int(round(AFTER_S / room.step_s))
        for _ in range(steps_before):
            await room.step()
        quality = {node: room.quality(node) for node in room.nodes}
        sees = {
            node: rt._own_frame is not None
            and int((rt._own_frame.directions @ lamp > np.cos(np.radians(OWN_LAMP_DEG))).sum()) >= OWN_LAMP_SAMPLES
            for node, rt in room.nodes.items()
        }
        before = {node: _lamp_contrast(rt.result.faces, lamp) for node, rt in room.nodes.items()}
        up0 = dict(room.room.up_bytes)
        down0 = dict(room.room.down_bytes)
        rec0, new0 = dict(room.room.received), dict(room.room.new)
        seen = {node: None for node in room.nodes}
        left = {node: [] for node in room.nodes}  # the lamp's contrast still in the map, per update after
        for k in range(steps_after):
            await room.step()
            for node, rt in room.nodes.items():
                c = _lamp_contrast(rt.result.faces, lamp)
                left[node].append((c - 1.0) / (before[node] - 1.0))
                if seen[node] is None and c < 1.0 + 0.5 * (before[node] - 1.0):
                    seen[node] = (k + 1) * room.step_s
        secs = steps_after * room.step_s
        r = room.room
        per = {}
        for node, rt in room.nodes.items():
            received = r.received[node] - rec0[node]
            per[node] = dict(
                new_per_s=(r.new[node] - new0[node]) / secs,
                up=(r.up_bytes[node] - up0[node]) / secs,
                down=(r.down_bytes[node] - down0[node]) / secs,
                up_samples=rt._samples_sent,
                new=(r.new[node] - new0[node]) / received if received else None,
                lamp_s=seen[node],
                lamp_before=before[node],
                sees_lamp=sees[node],
                lamp_left=left[node],
                **{k: quality[node].get(k) for k in ("coverage", "psnr_log_db", "sh9_irradiance_relative_error")},
            )
        return per
    finally:
        room.close()


def _scene_note(scene: str) -> str:
    target, (az, el) = SCENES[scene]
    return "" if scene == target else f", the lamp at azimuth {az:g}, elevation {el:g} deg"


def _left(pers: list[dict], k: int) -> str:
    """The largest share of the lamp's contrast still in a map ``k + 1`` updates after it went off
    (the median over the runs ``pers``)."""
    return f"{100 * statistics.median(max(p['lamp_left'][k] for p in per.values()) for per in pers):.0f} %"


def _median_s(values: list[float | None]) -> str:
    """The median of the runs' "every map lost it" seconds (None: a map never did)."""
    known = sorted(v for v in values if v is not None)
    if len(known) * 2 <= len(values):
        return "never"
    return f"{statistics.median(known + [math.inf] * (len(values) - len(known))):.1f}"


def relay_table(node_counts, target: str = "ball", modes=("all", "select"), repeats: int = 1) -> bool:
    print(
        f"\n### Relay modes: the demo's nodes ({target}{_scene_note(target)}) through the host's relay, `all` against `select` (64 kB/s "
        f"links, scene clock; traffic over the {AFTER_S:g} s after the lamp switched off, quality just before; "
        f"{repeats} run{'s' if repeats > 1 else ''} of each, the modes interleaved: means, lamp figures the median run)\n"
    )
    print(
        "| nodes | forward | uplink B/s (mean) | uplink vs 1 node | downlink B/s (max) | new share of received "
        "(new samples/s) | coverage | PSNR (log) dB | SH9 error | lamp off in every map (s) | lamp left after 0.2 / 0.4 / "
        "1 s (worst map) | nodes that see the lamp (in their map; themselves) |"
    )
    print("|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---|---|")
    single_up = None
    ok = True
    for n in node_counts:
        forwards = ("select",) if n == 1 else modes
        runs: dict[str, list[dict]] = {f: [] for f in forwards}
        for _ in range(repeats):  # the modes interleaved
            for forward in forwards:
                t0 = time.perf_counter()
                per = asyncio.run(_run_relay(n, forward, target))
                runs[forward].append(per)
                print(
                    f"<!-- {n} {forward}: {time.perf_counter() - t0:.0f} s; per node lamp s "
                    f"{[p['lamp_s'] for p in per.values()]} -->",
                    file=sys.stderr,
                )
        for forward in forwards:
            pers = runs[forward]
            every = [p for per in pers for p in per.values()]
            up = statistics.mean(p["up"] for p in every)
            if n == 1:
                single_up = up
            down = max(p["down"] for p in every)
            new = [p["new"] for p in every if p["new"] is not None]
            lamp = [[p["lamp_s"] for p in per.values()] for per in pers]
            reach = _median_s([None if None in x else max(x) for x in lamp])
            own = statistics.median(sum(1 for p in per.values() if p["lamp_before"] > 1.5) for per in pers)
            sees = statistics.median(sum(p["sees_lamp"] for p in per.values()) for per in pers)
            share = up / single_up if single_up else float("nan")
            print(
                f"| {n} | {forward} | {up:.0f} | {100 * share:.0f} % | {down:.0f} | "
                f"{'-' if not new else f'{100 * statistics.mean(new):.0f} %'} "
                f"({statistics.mean(p['new_per_s'] for p in every):.0f}) | "
                f"{100 * statistics.mean(p['coverage'] or 0 for p in every):.1f} % | "
                f"{statistics.mean(p['psnr_log_db'] for p in every):.2f} | "
                f"{100 * statistics.mean(p['sh9_irradiance_relative_error'] for p in every):.2f} % | "
                f"{reach} | {_left(pers, 0)} / {_left(pers, 1)} / {_left(pers, 4)} | {own:g} of {n} (lamp/ring "
                f"{min(p['lamp_before'] for p in every):.1f}-{max(p['lamp_before'] for p in every):.1f}); "
                f"{sees:g} of {n} |"
            )
            sys.stdout.flush()
            if n == 6 and forward == "select" and single_up:
                ok &= share >= UPLINK_SHARE_AT_6 and down <= DOWNLINK_CAP_BYTES_PER_S
    return ok


# --- cost -----------------------------------------------------------------------------------------


def cost_table(sender_counts=(8, 32), lists_per_sender: int = 20) -> None:
    """Host CPU per received list, select against all, A/B interleaved in this process (medians)."""
    from gleam_host.relay import Relay, RelayConfig
    from protocol import (
        DENSE_ENCODING,
        SAMPLE_ENCODINGS,
        Hello,
        SampleList,
        encode_block,
        encode_message,
        encode_solid_angle_runs,
    )

    rng = np.random.default_rng(0)

    def lists(node, k):
        out = []
        for s in range(k):
            d = rng.normal(size=(800, 3))
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            rad = np.exp(rng.normal(size=(800, 3)))
            block, _ = encode_block(d, rad, encoding=DENSE_ENCODING, segments=[200, 600])
            out.append(
                encode_message(
                    SampleList(
                        node_id=node,
                        target_id="t",
                        sequence=s,
                        capture_time_ms=s,
                        max_age_ms=1000,
                        viewpoint=(0, 0, 0.3),
                        view_direction=(0, 0, -1.0),
                        encoding=DENSE_ENCODING,
                        count=800,
                        block=block,
                        solid_angle_runs=encode_solid_angle_runs([200, 600], [1e-4, 2e-4], [1.0, 5.0]),
                    )
                )
            )
        return out

    print("\n### Host CPU per list (800-sample dense lists, every sender one list each 200 ms, 64 kB/s downlinks)\n")
    print("| senders | forward | µs per received list (median of 3) |")
    print("|---:|---|---:|")
    for n in sender_counts:
        senders = [f"n{i}" for i in range(n)]
        frames = {s: lists(s, lists_per_sender) for s in senders}
        times = {"all": [], "select": []}
        for _ in range(3):
            for forward in ("all", "select"):
                relay = Relay(RelayConfig(forward=forward), host_epoch="e", now_s=0.0)
                for s in senders:
                    relay.receive(
                        s.encode(),
                        encode_message(
                            Hello(node_id=s, target_id="t", decodes=SAMPLE_ENCODINGS, downlink_bytes_per_s=64000)
                        ),
                        0.0,
                    )
                relay.pop_outgoing(0.0)
                t = 0.0
                t0 = time.process_time()
                for k in range(lists_per_sender):
                    for s in senders:
                        relay.receive(s.encode(), frames[s][k], t)
                    for step in range(20):
                        now = t + 0.01 * step
                        relay.handle_timer(now)
                        for item in relay.pop_outgoing(now):
                            relay.sent(item, now)
                    t += 0.2
                times[forward].append((time.process_time() - t0) / (n * lists_per_sender))
        for forward in ("all", "select"):
            print(f"| {n} | {forward} | {1e6 * statistics.median(times[forward]):.0f} |")
        sys.stdout.flush()


def main(argv=None) -> int:
    import logging

    logging.basicConfig(level=logging.ERROR)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--section", default="codec,relay,cost")
    parser.add_argument("--nodes", default="1,2,4,6,8")
    parser.add_argument(
        "--targets", default="ball,figurine,figurine-hidden", help=f"the relay section's scenes ({', '.join(SCENES)})"
    )
    parser.add_argument("--forward", default="all,select", help="the relay section's modes")
    parser.add_argument("--repeats", type=int, default=3, help="runs of each relay row (the modes interleaved)")
    parser.add_argument("--quick", action="store_true", help="the synthetic room, nodes 1 and 3 (ball), 8 senders")
    args = parser.parse_args(argv)
    sections = set(args.section.split(","))
    nodes = [1, 3] if args.quick else [int(x) for x in args.nodes.split(",")]
    targets = ["ball"] if args.quick else args.targets.split(",")
    ok = True
    if "codec" in sections:
        ok &= codec_table(environments=_environments()[:1] if args.quick else _environments())
    if "relay" in sections:
        for target in targets:
            ok &= relay_table(nodes, target, tuple(args.forward.split(",")), 1 if args.quick else args.repeats)
    if "cost" in sections:
        cost_table((8,) if args.quick else (8, 32))
    print(
        f"\nDone-when, of the sections run (codec ≤ {MAX_BYTES_PER_SAMPLE:g} B/sample within {PSNR_SLACK_DB} dB / {100 * SH9_SLACK:.1f} pt; "
        f"select's uplink at 6 nodes ≥ {100 * UPLINK_SHARE_AT_6:.0f} % of one node's, downlinks within the cap): "
        f"{'met' if ok else 'NOT met'}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
