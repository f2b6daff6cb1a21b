"""The sun with the cameras people have: gleam-demo runs on HDRIs with a sun, scored against the
environment at full resolution, for HDR cameras, the fixed 8-bit bracket of before and --bracket auto.

    python3 bench/bench_sun.py [--seconds 10] [--nodes 3] [--quick]

Environments: ``royal_esplanade_1k.hdr`` (the shared HDRI with a sun: about 31 % of its energy in a
sun near the zenith and 20 % in a second light 18 degrees away) and ``venice_sunset_1k.hdr`` with a
physically sized sun added (0.5 degrees, half of the energy, max ~1e5; gleam_node.synthetic.sun).
Camera modes, each one real ``gleam-demo`` run (host, N nodes and the lone node, 64 kB/s):

- HDR cameras (``--camera-options ldr=0``): one float frame per update;
- 8-bit, the fixed bracket of before (``--bracket 3 --bracket-stops 4``: 8 stops);
- 8-bit, ``--bracket auto`` (the demo's default);
- 8-bit, ``--bracket auto`` with a webcam's exposure range (``min_exposure=0.0256``: 100 us at f/2,
  the shortest a typical UVC webcam sets): the sun stays clipped and is marked (clipped texels,
  ``light.json`` ``lower_bound``).

Per mode: the worst node (of the N collaborating ones and the lone one) for the SH9 band powers
(|error| of P1/P0 and P2/P0 over the channels), the share of energy in the brightest 2 % of solid
angle (estimate / truth), the dominant light's direction; the frames a merged frame is made of
(the update rate stays the policy's: brackets roll, one new frame per update), the exposure range
they span, the update interval achieved and the map's clipped texels. Issue 22's bar: bands within
15 %, bright share within 25 %, light within 2 degrees. The last column scores every node's final
``cubemap.npz`` again here (divided by its camera's gain, against the same truth), so the nodes'
own reports (their last quality reading, up to 2 s before the end) can be checked against it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
from pathlib import Path

for _name in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
DATA = Path(os.environ.get("GLEAM_SHARED_DATA") or ROOT.parent / "shared" / "data")

MODES = (
    ("HDR cameras (ldr=0)", dict(camera_options="ldr=0")),
    ("8-bit, fixed bracket 3 x 4 stops (before)", dict(bracket=3)),
    ("8-bit, --bracket auto (default)", dict(bracket="auto")),
    ("8-bit, auto, webcam range (min_exposure=0.0256)", dict(bracket="auto", camera_options="min_exposure=0.0256")),
)
BAR = {"bands": 0.15, "bright": 0.25, "light_deg": 2.0}


def sun_hdri(out_dir: Path) -> Path:
    """venice_sunset_1k.hdr with a 0.5-degree sun holding half of the energy, at elevation 40 degrees."""
    import cv2
    import numpy as np

    from gleam_node.mapping.envmaps import read_image_rgb
    from gleam_node.synthetic.sun import add_sun

    sky = read_image_rgb(DATA / "equirect" / "venice_sunset_1k.hdr")
    el, az = math.radians(40.0), math.radians(30.0)
    image, _ = add_sun(sky, np.array([math.cos(el) * math.cos(az), math.sin(el), math.cos(el) * math.sin(az)]))
    path = out_dir / "venice_sunset_with_a_half_degree_sun.hdr"
    cv2.imwrite(str(path), image[:, :, ::-1])
    return path


def run_mode(environment: Path, mode: dict, seconds: float, nodes: int, out: Path) -> list[dict]:
    """One gleam-demo run; per node (the lone one first) its figures."""
    from gleam_demo.demo import DemoConfig, SINGLE_NODE_ID, run_demo

    config = DemoConfig(
        out_dir=out, nodes=nodes, environment=environment, run_time_s=seconds, serve=False, log_level="WARNING", **mode
    )
    report = run_demo(config)
    truth, reference = _truth(config)
    rows = []
    for name, entry in [(SINGLE_NODE_ID, report["single"]), *sorted(report["nodes"].items())]:
        light = json.loads((Path(entry["out_dir"]) / "light.json").read_text())["main_light"]
        again = _rescore(config, name, Path(entry["out_dir"]), truth, reference)
        rows.append(
            {
                "node": name,
                "bands": entry.get("sh9_band_power_max_error"),
                "bright": entry.get("bright_share_ratio"),
                "light_deg": entry.get("dominant_light_error_deg"),
                "frames": entry.get("bracket_frames"),
                "range_stops": entry.get("bracket_range_stops"),
                "interval_ms": (entry.get("update_interval_ms") or {}).get("mean"),
                "clipped": entry.get("clipped_texels") or 0,
                "lower_bound": bool(light.get("lower_bound")),
                # The final cubemap.npz scored here, independently of the node's own report.
                "rescored_bands": again["sh9_band_power_max_error"],
                "rescored_bright": again["bright_energy_share_ratio"],
                "rescored_light_deg": again["dominant_light_error_deg"],
            }
        )
    return rows


def _truth(config):
    """The truth map at 32² and the full-resolution reference of the demo's environment."""
    from gleam_demo.demo import ground_truth_faces
    from gleam_node import synthetic
    from gleam_node.outputs import metrics

    camera = synthetic.SyntheticCamera(synthetic.SyntheticConfig(env=str(config.environment)))
    try:
        return ground_truth_faces(config, 32), metrics.truth_reference(camera.scene.environment_faces())
    finally:
        camera.close()


def _rescore(config, name: str, out_dir: Path, truth, reference) -> dict:
    """A node's final map (on the truth's colour scale: divided by its camera's gain) scored again."""
    import numpy as np

    from gleam_demo.demo import SINGLE_NODE_ID, _node_camera
    from gleam_node.outputs import metrics

    with np.load(out_dir / "cubemap.npz") as data:
        faces = np.asarray(data["faces"], np.float32)
    index = 0 if name == SINGLE_NODE_ID else int(name.rsplit("-", 1)[-1])
    gain = np.asarray(_node_camera(index, config).gain, np.float32)
    return metrics.compare(metrics.resample_faces(faces / gain, 32), truth, reference=reference)


def _fmt(x, spec: str) -> str:
    return "–" if x is None else format(x, spec)


def _passes(r: dict) -> bool:
    return (
        r["bands"] is not None
        and r["bands"] <= BAR["bands"]
        and r["bright"] is not None
        and abs(r["bright"] - 1.0) <= BAR["bright"]
        and r["light_deg"] is not None
        and r["light_deg"] <= BAR["light_deg"]
    )


def table(results: list[tuple[str, str, list[dict]]]) -> str:
    lines = [
        "| environment | cameras | frames per merged frame | range (stops) | update ms | SH9 bands, worst | "
        "bright 2 % (est / truth), range | light err °, worst | clipped texels | every node within the bar | "
        "final maps rescored: bands, light ° (worst) |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---|---:|",
    ]
    for env, mode, rows in results:
        frames = sorted({r["frames"] for r in rows if r["frames"]})
        stops = sorted({r["range_stops"] for r in rows if r["range_stops"] is not None})
        bands = [r["bands"] for r in rows if r["bands"] is not None]
        bright = [r["bright"] for r in rows if r["bright"] is not None]
        light = [r["light_deg"] for r in rows if r["light_deg"] is not None]
        interval = [r["interval_ms"] for r in rows if r["interval_ms"] is not None]
        clipped = [r["clipped"] for r in rows]
        lower = sum(r["lower_bound"] for r in rows)
        lines.append(
            f"| {env} | {mode} | {'/'.join(map(str, frames)) or '–'} | {'/'.join(f'{s:g}' for s in stops) or '–'} | "
            f"{_fmt(max(interval) if interval else None, '.0f')} | {_fmt(max(bands) if bands else None, '.1%')} | "
            f"{_fmt(min(bright) if bright else None, '.2f')}–{_fmt(max(bright) if bright else None, '.2f')} | "
            f"{_fmt(max(light) if light else None, '.1f')} | {max(clipped) if clipped else 0}"
            f"{f' ({lower} lower bound)' if lower else ''} | {'yes' if all(map(_passes, rows)) else 'no'} | "
            f"{_fmt(max(r['rescored_bands'] for r in rows), '.1%')}, "
            f"{_fmt(max(r['rescored_light_deg'] for r in rows), '.1f')} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="each demo's run time (default 10)")
    parser.add_argument("--nodes", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="the synthetic-sun HDRI only, 6 s runs")
    parser.add_argument("--out", type=Path, default=None, help="keep the demos' results here")
    args = parser.parse_args(argv)
    if not DATA.is_dir():
        print(f"real HDRIs not found at {DATA} (set GLEAM_SHARED_DATA)", file=sys.stderr)
        return 2
    seconds = 6.0 if args.quick else args.seconds
    with tempfile.TemporaryDirectory(prefix="gleam-bench-sun-") as tmp:
        work = args.out or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        envs = [("venice_sunset + 0.5° sun", sun_hdri(work))]
        if not args.quick:
            envs.insert(0, ("royal_esplanade_1k", DATA / "equirect" / "royal_esplanade_1k.hdr"))
        results = []
        for env_name, env in envs:
            for k, (mode_name, mode) in enumerate(MODES):
                print(f"bench_sun: {env_name}, {mode_name} ...", file=sys.stderr, flush=True)
                rows = run_mode(env, mode, seconds, args.nodes, work / f"{env.stem}-{k}")
                results.append((env_name, mode_name, rows))
                for r in rows:
                    print(f"  {r}", file=sys.stderr, flush=True)
    print(
        f"{args.nodes} nodes and the lone one, coverage-4, 64 kB/s, {seconds:g} s runs; the bar: SH9 bands "
        f"within {BAR['bands']:.0%}, bright 2 % within {BAR['bright']:.0%}, light within {BAR['light_deg']:g}°\n"
    )
    print(table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
