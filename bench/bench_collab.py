"""Benchmark: collaboration only helps. Per node SH9 irradiance error, PSNR (log) and dominant-light
error, alone against collaborating, for the chrome ball and the figurine, 1-4 nodes, with and
without a node that cannot see its marker, equal and unequal camera gains, in one run.

Each scenario runs the nodes' own update (``gleam_node.runtime.NodeRuntime._update``: capture with
the bracket, pose, sampling, the list and its scheduler budget, the gain graph, composition) for
every node in one process, on a fixed scene clock — ``--updates`` updates 200 ms of scene time
apart — with the demo's cameras and flags (``gleam_demo``: 8-bit, a 3-frame bracket 4 stops apart,
each node its own exposure and colour gain; ``--bracket 1`` is not used), at the demo's azimuths
(360 k / N degrees). Lists travel through the real wire codec (``encode_message`` /
``decode_message``) to every other node at once: an ideal host and link, no losses, no timing, so
the figures do not depend on the machine's load. "alone" is node 0's camera without peers (the
demo's lone node). A blind node's camera shows no marker (synthetic ``marker=0``; the figurine
hides its marker from node 1 at 3 nodes by itself). The truth of a map on the room's reference (a
node that samples nothing) is the geometric mean of the cameras' true gains (``room_gains``).

Also (``--section mesh``): the mesh path's error by cause — one HDR frame of the figurine at the true
pose from six azimuths, its own map, with each fix of issue 21 added in turn; and (``cost``) what
composition by views and the synthetic camera's area-averaged mesh pixels cost, A/B in one process.

    python3 bench/bench_collab.py [--quick] [--updates 10] [--section collab,mesh,cost] [--targets ball,figurine]

Prints markdown tables. ``--quick``: 3 nodes only, 6 updates.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import pathlib
import sys
import time

for _name in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from gleam_demo import demo  # noqa: E402
from gleam_demo.inprocess import SCENE_START_S, InProcessRoom  # noqa: E402

TARGETS = {
    "ball": ROOT / "gleam_node" / "examples" / "target-chrome-ball.toml",
    "figurine": ROOT / "gleam_node" / "examples" / "target-figurine.toml",
}
# Done-when of issue 21, per collaborating node against the lone node.
SH9_SLACK, SH9_MAX, PSNR_SLACK_DB = 0.02, 0.10, 0.5


def scenario(
    target: str,
    nodes: int,
    *,
    blind: int | None,
    gains: bool,
    updates: int,
    lone: bool = False,
    environment: pathlib.Path | None = None,
) -> dict[str, dict]:
    """Quality per node of one scenario (``lone``: node 0's camera alone, no room)."""
    cfg = demo.DemoConfig(
        nodes=nodes,
        camera_options=f"target={TARGETS[target]}",
        vary_gain=gains,
        include_single=False,
        serve=False,
        environment=environment,
    )
    room = InProcessRoom(cfg, blind=() if blind is None else (blind,), lone=lone)
    try:
        room.run(updates)
        return {node: room.quality(node) for node in room.nodes}
    finally:
        room.close()


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.1f} %"


def _num(x, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)


def collab_table(
    targets: list[str],
    node_counts: list[int],
    updates: int,
    environment: pathlib.Path | None = None,
    gain_cases=(False, True),
) -> bool:
    """Print the alone vs collaborating table; True when every row meets issue 21's done-when."""
    scene = f", environment {environment.name}" if environment else ""
    print(
        f"\n### Collaboration, alone vs collaborating ({updates} updates of every node, coverage-4, 64 kB/s{scene})\n"
    )
    print(
        "| target | nodes | blind node | gains | node | samples itself | SH9 error | PSNR (log) dB | light error ° "
        "| vs alone: SH9, PSNR | meets |"
    )
    print("|---|---:|---|---|---|---|---:|---:|---:|---|---|")
    ok_all = True
    for target in targets:
        for gains in gain_cases:
            lone = scenario(target, 1, blind=None, gains=gains, updates=updates, lone=True, environment=environment)[
                "single"
            ]
            g = "unequal" if gains else "equal"
            print(
                f"| {target} | 1 | - | {g} | alone | yes | {_pct(lone.get('sh9_irradiance_relative_error'))} "
                f"| {_num(lone.get('psnr_log_db'), '.1f')} | {_num(lone.get('dominant_light_error_deg'), '.1f')} "
                f"| | |"
            )
            for n in node_counts:
                if n < 2:
                    continue
                for blind in (None, n - 1):
                    per = scenario(target, n, blind=blind, gains=gains, updates=updates, environment=environment)
                    for node, q in sorted(per.items()):
                        sh9, psnr = q.get("sh9_irradiance_relative_error"), q.get("psnr_log_db")
                        ok = (
                            sh9 is not None
                            and psnr is not None
                            and sh9 <= min(lone["sh9_irradiance_relative_error"] + SH9_SLACK, SH9_MAX)
                            and psnr >= lone["psnr_log_db"] - PSNR_SLACK_DB
                        )
                        ok_all &= ok
                        d_sh9 = None if sh9 is None else 100 * (sh9 - lone["sh9_irradiance_relative_error"])
                        d_psnr = None if psnr is None else psnr - lone["psnr_log_db"]
                        print(
                            f"| {target} | {n} | {'-' if blind is None else f'node-{blind}'} | {g} | {node} "
                            f"| {'yes' if q.get('sampled') else 'no'} | {_pct(sh9)} | {_num(psnr, '.1f')} "
                            f"| {_num(q.get('dominant_light_error_deg'), '.1f')} "
                            f"| {_num(d_sh9, '+.1f')} pt, {_num(d_psnr, '+.1f')} dB | {'yes' if ok else 'NO'} |"
                        )
                    sys.stdout.flush()
    return ok_all


def mesh_causes_table() -> None:
    """The figurine's own map from one HDR frame at the true pose, with each fix added in turn."""
    from gleam_node.capture.camera import open_camera
    from gleam_node.mapping.compose import compose_cubemap
    from gleam_node.outputs import metrics
    from gleam_node.pose.tracking import Pose, estimate_pose
    from gleam_node.sampling import mesh as meshcast
    from gleam_node.sampling.frame import sample_frame

    azimuths = (0, 60, 120, 180, 240, 300)
    steps = [
        ("before: centre-ray camera, samples as points", dict(pixel_area=0, solid=False, mixed=False, pose="true")),
        ("+ the camera's pixels average over their area", dict(pixel_area=1, solid=False, mixed=False, pose="true")),
        ("+ each mesh sample's solid angle", dict(pixel_area=1, solid=True, mixed=False, pose="true")),
        (
            "+ pixels beside the object's own reflection rejected",
            dict(pixel_area=1, solid=True, mixed=True, pose="true"),
        ),
        ("same, the marker's estimated pose", dict(pixel_area=1, solid=True, mixed=True, pose="estimated")),
        (
            "same, a camera that sees facets (flat normals), smooth in the target",
            dict(pixel_area=1, solid=True, mixed=True, pose="true", flat_camera=True),
        ),
    ]
    print(
        "\n### The figurine's own map from one HDR frame, by cause (SH9 irradiance error per azimuth; texel "
        "means, compose_cubemap)\n"
    )
    print("| step | " + " | ".join(f"{a}°" for a in azimuths) + " | mean | mean PSNR (log) dB |")
    print("|---|" + "---:|" * (len(azimuths) + 2))
    for name, o in steps:
        errors, psnrs = [], []
        for az in azimuths:
            spec = f"synthetic:azimuth={az},fps=0,pixel_area={o['pixel_area']}"
            cam = open_camera(spec, target_path=TARGETS["figurine"])
            if o.get("flat_camera"):  # the scene draws a faceted figurine; the target file still says smooth
                cam.scene.mesh_object = dataclasses.replace(cam.target.obj, smooth_normals=False, _cache={})
            frame = cam.frame_at(SCENE_START_S)
            pose = Pose(frame.truth["rvec"], frame.truth["tvec"], True)
            if o["pose"] == "estimated":
                pose = estimate_pose(frame, cam.target, cam.intrinsics)
                if not pose.ok:
                    errors.append(None)
                    continue
            orig = meshcast.cast_mesh
            meshcast.cast_mesh = lambda *a, **k: orig(*a, **{**k, "mixed_edges": o["mixed"]})
            try:
                s = sample_frame(frame, pose, cam.target, cam.intrinsics, order="image")
            finally:
                meshcast.cast_mesh = orig
            res = compose_cubemap(
                s.directions,
                s.radiance,
                face_size=32,
                radius_texels=2,
                solid_angle_sr=s.solid_angle_sr if o["solid"] else None,
            )
            truth = cam.scene.ground_truth_cubemap(32, SCENE_START_S)
            errors.append(metrics.sh9_irradiance_relative_error(res.faces, truth))
            psnrs.append(metrics.psnr(res.faces, truth, log=True))
        known = [e for e in errors if e is not None]
        print(
            f"| {name} | "
            + " | ".join("no pose" if e is None else f"{100 * e:.1f} %" for e in errors)
            + f" | {100 * float(np.mean(known)):.1f} % | {float(np.mean(psnrs)):.1f} |"
        )
        sys.stdout.flush()


def cost_table(repeats: int = 15) -> None:
    """What the changes cost per update, interleaved A/B in this process (medians, ms)."""

    from gleam_node.capture.camera import open_camera
    from gleam_node.mapping.compose import compose_cubemap, compose_views

    print("\n### Cost per update (medians of interleaved runs, ms)\n")
    print("| what | before | now |")
    print("|---|---:|---:|")
    for target in ("ball", "figurine"):
        room = InProcessRoom(
            demo.DemoConfig(nodes=3, camera_options=f"target={TARGETS[target]}", include_single=False, serve=False)
        )
        try:
            room.run(4)
            sel = room.nodes["node-0"]._selection
        finally:
            room.close()
        nodes = sorted(sel.per_node_samples)

        def old():
            return compose_cubemap(
                sel.directions, sel.radiance, face_size=32, radius_texels=2, solid_angle_sr=sel.solid_angle_sr
            )

        def new():
            return compose_views(
                sel.directions,
                sel.radiance,
                [sel.per_node_samples[k] for k in nodes],
                face_size=32,
                radius_texels=2,
                solid_angle_sr=sel.solid_angle_sr,
                weight=sel.weight,
                own_view=0,
            )

        print(
            f"| composition, {target}, node-0 of 3 ({sel.sample_count} samples): compose_cubemap -> compose_views "
            f"| {_ab(old, new, repeats)} |"
        )
    cams = [
        open_camera(f"synthetic:azimuth=0,fps=0,ldr=1,pixel_area={p}", target_path=TARGETS["figurine"]) for p in (0, 1)
    ]
    print(
        f"| synthetic figurine frame (640x480): centre rays -> pixels averaged over their area "
        f"| {_ab(cams[0].read, cams[1].read, repeats)} |"
    )
    for cam in cams:
        cam.close()


def _ab(a, b, repeats: int) -> str:
    import statistics

    a(), b()
    ta, tb = [], []
    for _ in range(repeats):
        t = time.perf_counter()
        a()
        ta.append(time.perf_counter() - t)
        t = time.perf_counter()
        b()
        tb.append(time.perf_counter() - t)
    return f"{1e3 * statistics.median(ta):.1f} | {1e3 * statistics.median(tb):.1f}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="3 nodes only, 6 updates")
    p.add_argument("--updates", type=int, default=None, help="updates per node (default 10; --quick 6)")
    p.add_argument("--section", default="collab,mesh,cost", help="collab, mesh, cost (comma-separated)")
    p.add_argument("--targets", default="ball,figurine")
    p.add_argument("--nodes", default=None, help="node counts, e.g. 2,3 (default 2,3,4; --quick 3)")
    p.add_argument(
        "--environment",
        type=pathlib.Path,
        default=None,
        help="an HDRI lights the scene (as gleam-demo --environment) instead of the procedural room",
    )
    p.add_argument("--gains", default="equal,unequal", help="equal, unequal or both")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    updates = args.updates or (6 if args.quick else 10)
    counts = [int(x) for x in (args.nodes or ("3" if args.quick else "2,3,4")).split(",")]
    sections = set(args.section.split(","))
    t0 = time.perf_counter()
    ok = True
    if "collab" in sections:
        ok = collab_table(
            [t for t in args.targets.split(",") if t],
            counts,
            updates,
            args.environment,
            [g == "unequal" for g in args.gains.split(",")],
        )
    if "mesh" in sections:
        mesh_causes_table()
    if "cost" in sections:
        cost_table()
    print(
        f"\n({time.perf_counter() - t0:.0f} s; every collaborating node within issue 21's bounds: "
        f"{'yes' if ok else 'no'})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
