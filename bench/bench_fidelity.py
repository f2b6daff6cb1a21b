"""Benchmark: what the maps keep of the light, the thesis's way against gleam's, in one run.

Real HDR probes (St Peter's, Grace; ../shared/data) rendered as a mirror ball (radius 175 px) seen
by a 1024x1024 pinhole camera on a static rig (``gleam_node.photo.mirror_ball``), and a small
sun (3° disk, 0.0086 sr) over a dim sky. Policy coverage-4 (800 samples per list, 32² faces, IDW
radius 2) against ``coverage-4.thesis()`` (centre-out list with skip 2, own map from the list,
IDW + nearest-neighbour fill). Four tables:

1. one frame, the node's own map: coverage (``idw_mask``), log-luminance correlation, SH9
   irradiance error, dominant-light error, time (sampling + composition);
2. coverage per list (Figure 4.1 style): one list's own coverage (fraction of the sphere within 5°
   of a sample) and the map a peer builds from 1 and 3 such lists, as a share of what the
   sending node's ball shows, against samples per list, for the thesis's centre-out order (skip 2)
   and the coverage-first spread;
3. the small sun: its integral and apparent solid angle (``dominant_light``) in the own map, as
   ratios to the truth, at 32² faces;
4. dense composition speed: every pixel of the ball at 64² faces, numba against the numpy reference.

    python3 bench/bench_fidelity.py [--quick]
"""

from __future__ import annotations

import argparse
import math
import os
import pathlib
import statistics
import sys
import time

for _name in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from gleam_node.capture.frame import Frame  # noqa: E402
from gleam_node.mapping import compose, cubemap, envmaps, lighting  # noqa: E402
from gleam_node.mapping.store import SampleStore  # noqa: E402
from gleam_node.outputs import metrics  # noqa: E402
from gleam_node.policy import get_policy  # noqa: E402
from gleam_node.sampling.frame import frame_seed, sample_frame, select_list  # noqa: E402
from gleam_node.photo.mirror_ball import log_luminance_correlation, render_mirror_ball  # noqa: E402
from protocol import decode_samples, encode_samples  # noqa: E402

DATA = pathlib.Path(os.environ.get("GLEAM_SHARED_DATA") or ROOT.parent / "shared" / "data")
PROBES = ("stpeters_cross.hdr", "grace_cross.hdr")
LIST_SIZES = (100, 400, 800, 2000, 4000)


def _ms(fn, repeats=5):
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times), out


def own_map(shot, pol):
    """The node's own map from one frame under ``pol``: (ComposeResult, samples used)."""
    if pol.own_map == "frame":
        s = sample_frame(
            shot.frame,
            shot.pose,
            shot.target,
            shot.intrinsics,
            order="image",
            max_dense_samples=pol.max_own_frame_samples,
        )
    else:
        s = sample_frame(
            shot.frame,
            shot.pose,
            shot.target,
            shot.intrinsics,
            skip_pixels=pol.skip_pixels,
            max_samples=pol.samples_per_list,
            order=pol.list_order,
        )
    res = compose.compose_cubemap(
        s.directions,
        s.radiance,
        face_size=pol.face_size,
        radius_texels=pol.radius_texels,
        mode=pol.composition,
        solid_angle_sr=s.solid_angle_sr,
    )
    return res, s


def one_frame_table(shots) -> list[str]:
    lines = [
        "| probe | way | samples | coverage | log-lum corr | SH9 irradiance err | light err ° | ms |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    new = get_policy("coverage-4")
    for name, shot in shots:
        truth = shot.truth_faces(new.face_size)
        for label, pol in (("thesis (list, IDW+NN)", new.thesis()), ("gleam (whole frame, mean)", new)):
            ms, (res, s) = _ms(lambda: own_map(shot, pol))
            lines.append(
                f"| {name} | {label} | {s.count} | {res.idw_mask.mean():.3f} | "
                f"{log_luminance_correlation(res.faces, truth):.3f} | "
                f"{metrics.sh9_irradiance_relative_error(res.faces, truth):.3f} | "
                f"{metrics.dominant_light_error_deg(res.faces, truth):.2f} | {ms:.1f} |"
            )
    return lines


def _lists(shot, n, order, skip, count):
    """``count`` successive lists of n samples (frames 200 ms apart), through the wire encoding."""
    out = []
    dense = sample_frame(shot.frame, shot.pose, shot.target, shot.intrinsics, order="image")
    for k in range(count):
        frame = Frame(shot.frame.image, 0.2 * k, k, True)
        if order == "spread":
            lst = select_list(dense, max_samples=n, order="spread", skip_pixels=0, seed=frame_seed(frame))
        else:
            lst = sample_frame(frame, shot.pose, shot.target, shot.intrinsics, skip_pixels=skip, max_samples=n)
        out.append(decode_samples(encode_samples(lst.directions, lst.radiance), lst.count))
    return out, dense


def coverage_table(shot) -> list[str]:
    pol = get_policy("coverage-4")
    lines = [
        "| samples per list | list coverage, thesis (centre, skip 2) | list coverage, spread | "
        "peer map / ball shows, thesis, 1 list | spread, 1 list | thesis, 3 lists | spread, 3 lists |",
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for n in LIST_SIZES:
        row = [str(n)]
        peer = []
        for order in ("centre", "spread"):
            lists, dense = _lists(shot, n, order, 2, 3)
            shown = compose.compose_cubemap(
                dense.directions,
                dense.radiance,
                face_size=pol.face_size,
                radius_texels=pol.radius_texels,
                solid_angle_sr=dense.solid_angle_sr,
            ).idw_mask
            row.append(f"{metrics.coverage(lists[0][0]):.3f}")
            mode = "thesis" if order == "centre" else "mean"
            for used in (1, 3):
                store = SampleStore()
                for k, (d, rad) in enumerate(lists[:used]):
                    store.add("a", k, 0.2 * k, dense.viewpoint, d, rad)
                sel = store.select(0.2 * (used - 1), store.max_total_samples, pol.max_age_ms)
                m = compose.compose_cubemap(
                    sel.directions, sel.radiance, face_size=pol.face_size, radius_texels=pol.radius_texels, mode=mode
                ).idw_mask
                peer.append(((order, used), (m & shown).sum() / shown.sum()))
        p = dict(peer)
        row += [
            f"{p[('centre', 1)]:.3f}",
            f"{p[('spread', 1)]:.3f}",
            f"{p[('centre', 3)]:.3f}",
            f"{p[('spread', 3)]:.3f}",
        ]
        lines.append("| " + " | ".join(row) + " |")
    return lines


def sun_table() -> list[str]:
    view = np.array([1.0, 0.3, 0.4]) / np.linalg.norm([1.0, 0.3, 0.4])
    sun_dir = np.array([0.2, -0.5, 0.8]) / np.linalg.norm([0.2, -0.5, 0.8])
    sky, sun, radius_deg = 0.2, 2000.0, 3.0
    cos_r = math.cos(math.radians(radius_deg))
    omega = 2 * math.pi * (1 - cos_r)

    def env(d):
        out = np.full((d.shape[0], 3), sky, np.float32)
        out[d @ sun_dir >= cos_r] = sun
        return out

    shot = render_mirror_ball(env, view_direction=view)
    dirs, w = cubemap.texel_geometry(32)
    near = dirs @ sun_dir >= math.cos(math.radians(12))
    lines = [
        f"Sun: {2 * radius_deg:.0f}° disk, {omega:.4f} sr, radiance {sun:g} over a sky of {sky:g}; 32² faces.",
        "",
        "| way | sun integral / truth | apparent solid angle / truth | light err ° |",
        "|---|---:|---:|---:|",
    ]
    new = get_policy("coverage-4")
    cases = (
        ("thesis (list, IDW+NN)", new.thesis()),
        ("thesis composition of the whole frame", None),
        ("gleam (whole frame, mean)", new),
    )
    for label, pol in cases:
        if pol is None:
            s = sample_frame(shot.frame, shot.pose, shot.target, shot.intrinsics)
            res = compose.compose_cubemap(s.directions, s.radiance, face_size=32, radius_texels=2, mode="thesis")
        else:
            res, _ = own_map(shot, pol)
        lum = lighting.luminance(res.faces.reshape(-1, 3))
        integral = float(((lum - sky) * w)[near].sum()) / ((sun - sky) * omega)
        light = lighting.dominant_light(res.faces)
        err = math.degrees(math.acos(np.clip(light.direction @ sun_dir, -1, 1)))
        lines.append(f"| {label} | {integral:.3f} | {light.solid_angle_sr / omega:.2f} | {err:.2f} |")
    return lines


def dense_speed_table(shots) -> list[str]:
    lines = [
        "| probe | ball px | samples | sample_frame ms | compose numba ms | compose numpy ms | speed-up |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    env = shots[0][2]
    for radius_px in (128, 256, 512):
        shot = render_mirror_ball(env, size_px=2 * radius_px + 16, ball_radius_px=radius_px)
        t_s, s = _ms(lambda: sample_frame(shot.frame, shot.pose, shot.target, shot.intrinsics), 7)
        kw = dict(face_size=64, radius_texels=0, solid_angle_sr=s.solid_angle_sr)
        t_c, _ = _ms(lambda: compose.compose_cubemap(s.directions, s.radiance, **kw), 7)
        t_r, _ = _ms(lambda: compose.compose_cubemap_reference(s.directions, s.radiance, **kw), 2)
        lines.append(
            f"| {shots[0][0]} | {radius_px} | {s.count} | {t_s:.1f} | {t_c:.1f} | {t_r:.1f} | {t_r / t_c:.0f}× |"
        )
    return lines


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="St Peter's only")
    args = parser.parse_args(argv)
    if not DATA.is_dir():
        print(f"real probes not found at {DATA} (set GLEAM_SHARED_DATA)", file=sys.stderr)
        return 2
    compose.warm_up()
    shots = []
    for probe in PROBES[:1] if args.quick else PROBES:
        env = envmaps.load_environment(DATA / "probes" / probe)
        shots.append((probe.split("_")[0], render_mirror_ball(env), env))
    print("### One frame, the node's own map (1024² pinhole, ball radius 175 px, coverage-4)\n")
    print("\n".join(one_frame_table([(n, s) for n, s, _ in shots])))
    print("\n### Coverage per list (Figure 4.1 style; St Peter's; peer share of what the sender's ball shows)\n")
    print("\n".join(coverage_table(shots[0][1])))
    print("\n### A small sun\n")
    print("\n".join(sun_table()))
    print("\n### Dense path speed (every ball pixel -> 64² faces, mean mode, single thread)\n")
    print("\n".join(dense_speed_table(shots)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
