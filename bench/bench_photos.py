"""Benchmark: gleam on the real chrome-ball photos of ../shared/data/ball_photos (README and circles.json there).

Three tables, each measured in this one run:

1. **Finder** (``gleam_node.pose.ballfinder.find_ball`` on the photo's 8-bit grey, as the one-shot
   calls it, with the EXIF intrinsics where the photo has them): the circle's centre error (% of the
   hand-measured r) and radius error, what it decided (found / refused with choices), its score and
   the runner-up's, and its time (median of ``--repeats``: CPU time of this process and wall
   time). Beside it ``cv2.HoughCircles`` with the parameters a user would try (OpenCV's tutorial:
   median blur 5, ``HOUGH_GRADIENT``, dp 1, minDist rows/8, param1 100, param2 30, radii rows/40 to
   rows/2, on the photo at most 1024 px wide so that it finishes): its first (strongest) circle.
2. **One-shot** ``gleam-node run --camera PHOTO --ball auto --once --out DIR`` against
   ``python -c "import numpy, cv2; cv2.imread(PHOTO)"`` on a 1 MP, a 1.5 MP and an 18 MP photo (the dark tripod frame: the bright one is refused),
   the two commands interleaved, medians of ``--repeats`` (warm: page cache and .pyc files made by a
   first run of each, even under PYTHONDONTWRITEBYTECODE, as an installed copy has them); their CPU
   time (user + system), the one-shot's stages from its stats.json and its peak memory (max RSS).
3. **Bracket merge** against ``cv2.createMergeDebevec`` with the same response (sRGB): Royal
   Esplanade (a sun, max ~4000 x the median) rendered as a mirror ball, 4 and 6 shots 4 stops
   apart saved as quality-92 JPEGs with 4:2:0 and with 4:4:4 chroma, both merges sampled and
   composed the same way into 32² faces; SH9 irradiance error and the bright-2 % energy share
   against the truth.

The machine is shared: times are medians of interleaved runs; CPU times are less disturbed by other
load than wall times.

    python3 bench/bench_photos.py [--repeats 3] [--only finder,oneshot,merge] [--data DIR] [--finder-baseline REV]

``--finder-baseline REV`` adds a table of the finder of git revision REV (its ``pose/ballfinder.py`` and
``ballsearch.py``, imported from a temporary package) against this tree's, run for run interleaved.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

SECTIONS = ("finder", "oneshot", "merge")
DEFAULT_DATA = pathlib.Path(os.environ.get("GLEAM_SHARED_DATA") or ROOT.parent / "shared" / "data")
RIGHT_FRACTION = 0.04  # the "right": centre within 4 % of r, radius within 4 %


def _errors(x, y, r, truth) -> tuple[float, float]:
    return math.hypot(x - truth["cx"], y - truth["cy"]) / truth["r"], r / truth["r"] - 1.0


def _hough(grey: np.ndarray) -> tuple[tuple[float, float, float] | None, float]:
    """(the first circle in photo px or None, seconds) of the tutorial's HoughCircles call."""
    h, w = grey.shape
    s = min(1.0, 1024 / max(h, w))
    t0 = time.perf_counter()
    small = cv2.resize(grey, None, fx=s, fy=s, interpolation=cv2.INTER_AREA) if s < 1 else grey
    rows = small.shape[0]
    circles = cv2.HoughCircles(
        cv2.medianBlur(small, 5),
        cv2.HOUGH_GRADIENT,
        1,
        rows / 8,
        param1=100,
        param2=30,
        minRadius=max(1, rows // 40),
        maxRadius=rows // 2,
    )
    dt = time.perf_counter() - t0
    if circles is None:
        return None, dt
    x, y, r = (float(v) for v in circles.reshape(-1, 3)[0])
    return ((x + 0.5) / s - 0.5, (y + 0.5) / s - 0.5, r / s), dt


def _photo_input(path: pathlib.Path):
    """(8-bit grey, EXIF intrinsics or None) of a photo, as the one-shot gives them to the finder."""
    from gleam_node.capture.intrinsics import intrinsics_from_exif

    grey = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2GRAY)
    got = intrinsics_from_exif(path, grey.shape[1], grey.shape[0])
    return grey, (got[0] if got else None)


def _timed_find(finder, grey: np.ndarray, intr):
    """(CPU s, wall s, BallCircle or the BallNotFound raised) of one ``finder.find_ball``."""
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        result = finder.find_ball(gray8=grey, intrinsics=intr)
    except finder.BallNotFound as exc:
        result = exc
    return time.process_time() - c0, time.perf_counter() - t0, result


def finder_table(data: pathlib.Path, repeats: int) -> str:
    from gleam_node.pose import ballfinder

    folder = data / "ball_photos"
    truth = json.loads((folder / "circles.json").read_text())
    lines = [
        "| photo | size | gleam: centre err | radius err | decision | score (runner-up) | CPU ms | wall ms "
        "| HoughCircles: centre err | radius err | ms |",
        "|---|---|---:|---:|---|---|---:|---:|---:|---:|---:|",
    ]
    right = 0
    for name in sorted(truth):
        grey, intr = _photo_input(folder / name)
        h, w = grey.shape
        cpu, wall, result = [], [], None
        for _ in range(repeats):
            c, t, result = _timed_find(ballfinder, grey, intr)
            wall.append(t)
            cpu.append(c)
        t = truth[name]
        if isinstance(result, ballfinder.BallNotFound):
            first = result.choices[0] if result.choices else None
            kind = "ambiguous" if isinstance(result, ballfinder.BallAmbiguous) else "weak"
            decision = f"refused ({kind}); first choice " + (
                "right"
                if first is not None and max(abs(v) for v in _errors(first.x, first.y, first.r, t)) <= RIGHT_FRACTION
                else "wrong"
            )
            ce = re = None
            score = f"{first.score:.2f}" if first is not None else "-"
            if len(result.choices) > 1:
                score += f" ({result.choices[1].score:.2f})"
        else:
            ce, re = _errors(result.x, result.y, result.r, t)
            ok = ce <= RIGHT_FRACTION and abs(re) <= RIGHT_FRACTION
            right += ok
            decision = "found, right" if ok else "found, WRONG"
            runner = result.details.get("runner_up_score")
            score = f"{result.score:.2f}" + (f" ({runner:.2f})" if runner is not None else "")
        hough, hough_s = _hough(grey)
        hce, hre = _errors(*hough, t) if hough is not None else (None, None)

        def pct(v):
            return "-" if v is None else f"{100 * v:.1f} %"

        lines.append(
            f"| {name} | {w}x{h} | {pct(ce)} | {pct(re)} | {decision} | {score} | "
            f"{1e3 * statistics.median(cpu):.0f} | {1e3 * statistics.median(wall):.0f} | "
            f"{pct(hce)} | {pct(hre)} | {1e3 * hough_s:.0f} |"
        )
    lines += ["", f"Right (centre and radius within {100 * RIGHT_FRACTION:.0f} % of r): {right} of {len(truth)}."]
    return "\n".join(lines)


def _baseline_finder(rev: str, into: pathlib.Path):
    """The ball finder (``pose/ballfinder.py``, ``ballsearch.py``) of git revision ``rev`` as a
    package of its own under ``into``, imported beside this tree's."""
    import importlib

    pkg = into / "baseline_pose"
    pkg.mkdir(parents=True, exist_ok=True)
    (pkg / "__init__.py").write_text("")
    for name in ("ballfinder", "ballsearch"):
        text = subprocess.run(
            ["git", "show", f"{rev}:gleam_node/pose/{name}.py"], capture_output=True, text=True, cwd=ROOT, check=True
        ).stdout
        (pkg / f"{name}.py").write_text(
            text.replace("from gleam_node.pose import ballsearch", "from baseline_pose import ballsearch")
        )
    sys.path.insert(0, str(into))
    return importlib.import_module("baseline_pose.ballfinder")


def finder_ab_table(data: pathlib.Path, repeats: int, rev: str) -> str:
    """The finder of ``rev`` against this tree's on the same photos, interleaved run by run in this
    process (CPU and wall medians of ``repeats``), and what each decided."""
    from gleam_node.pose import ballfinder

    folder = data / "ball_photos"
    truth = json.loads((folder / "circles.json").read_text())
    with tempfile.TemporaryDirectory() as tmp:
        base = _baseline_finder(rev, pathlib.Path(tmp))
        lines = [
            f"| photo | {rev}: CPU ms | wall ms | decision | this tree: CPU ms | wall ms | decision |",
            "|---|---:|---:|---|---:|---:|---|",
        ]
        for name in sorted(truth):
            grey, intr = _photo_input(folder / name)
            runs = {"base": [], "this": []}
            for _ in range(repeats):
                for key, mod in (("base", base), ("this", ballfinder)):
                    runs[key].append((*_timed_find(mod, grey, intr), mod))
            row = [name]
            for key in ("base", "this"):
                cpu = statistics.median(r[0] for r in runs[key])
                wall = statistics.median(r[1] for r in runs[key])
                _, _, res, mod = runs[key][-1]
                if isinstance(res, mod.BallNotFound):
                    decision = "refused"
                else:
                    err = max(abs(v) for v in _errors(res.x, res.y, res.r, truth[name]))
                    decision = f"found, {'right' if err <= RIGHT_FRACTION else 'off'} ({100 * err:.1f} %)"
                row += [f"{1e3 * cpu:.0f}", f"{1e3 * wall:.0f}", decision]
            lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def _rss_run(cmd: list[str], cwd: pathlib.Path) -> tuple[float, int, float]:
    """(wall s, peak RSS kB, CPU s: user + system) of a command run under /usr/bin/time.

    Python writes its bytecode caches as a user's does (into ``cwd``'s ``pycache``, never into the
    checkout), even where PYTHONDONTWRITEBYTECODE is set: without them every run compiles gleam's
    modules again (~0.25 s), which no installed copy does."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env.update(PYTHONPATH=str(ROOT), PYTHONPYCACHEPREFIX=str(cwd / "pycache"))
    t0 = time.perf_counter()
    proc = subprocess.run(
        ["/usr/bin/time", "-f", "%M %U %S", *cmd], capture_output=True, text=True, cwd=cwd, timeout=600, env=env
    )
    wall = time.perf_counter() - t0
    lines = proc.stderr.strip().splitlines()
    fields = lines[-1].split() if lines else []
    if proc.returncode not in (0,) or len(fields) != 3:
        raise RuntimeError(f"{' '.join(cmd[:6])}...: exit {proc.returncode}: {proc.stderr.strip()[-300:]}")
    return wall, int(fields[0]), float(fields[1]) + float(fields[2])


def _inputs(data: pathlib.Path, tmp: pathlib.Path) -> list[tuple[str, pathlib.Path, list[str]]]:
    """(label, photo, extra flags) of the one-shot table: 1 MP, 1.5 MP and 18 MP."""
    from PIL import Image

    folder = data / "ball_photos"
    mp1 = tmp / "boey_lab_1-25s_1024.jpg"
    with Image.open(folder / "boey_lab_1-25s_crop.jpg") as img:  # a 1024² crop-like photo, its EXIF kept
        img.resize((1024, 1024), Image.Resampling.BOX).save(mp1, quality=92, exif=img.getexif().tobytes())
    return [
        ("1 MP: boey_lab_1-25s (resized to 1024x1024)", mp1, []),
        (
            "1.5 MP: zhiyu_conference_room_full.png (no EXIF: --fov-deg 60)",
            folder / "zhiyu_conference_room_full.png",
            ["--fov-deg", "60"],
        ),
        ("18 MP: bgl_backyard_1-800s_full.jpg", folder / "bgl_backyard_1-800s_full.jpg", []),
    ]


def oneshot_table(data: pathlib.Path, repeats: int) -> str:
    lines = [
        "| photo | `imread` s | one-shot s | one-shot - imread s | CPU s (imread / one-shot) | stages ms (capture "
        "/ pose / sampling / composition / outputs) | peak RSS MB (imread / one-shot) | circle |",
        "|---|---:|---:|---:|---:|---|---:|---|",
    ]
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = pathlib.Path(tmp_name)
        for label, photo, extra in _inputs(data, tmp):
            base = [sys.executable, "-c", f"import numpy, cv2; cv2.imread({str(photo)!r})"]
            out = tmp / "out"
            shot = [
                sys.executable,
                "-m",
                "gleam_node.cli",
                "run",
                "--camera",
                str(photo),
                "--ball",
                "auto",
                "--once",
                "--out",
                str(out),
                "--log-level",
                "WARNING",
                *extra,
            ]
            _rss_run(base, tmp)
            _rss_run(shot, tmp)  # warm: page cache, .pyc files
            b_runs, s_runs = [], []
            for _ in range(repeats):
                b_runs.append(_rss_run(base, tmp))
                s_runs.append(_rss_run(shot, tmp))
            stats = json.loads((out / "stats.json").read_text())
            stages = " / ".join(
                f"{stats['times_ms'][k]['mean']:.0f}" if stats["times_ms"][k]["n"] else "-"
                for k in ("capture", "pose", "sampling", "composition", "outputs")
            )
            b = statistics.median(r[0] for r in b_runs)
            s = statistics.median(r[0] for r in s_runs)
            c = stats["ball"]["circle"]
            cpu = " / ".join(f"{statistics.median(r[2] for r in runs):.2f}" for runs in (b_runs, s_runs))
            lines.append(
                f"| {label} | {b:.2f} | {s:.2f} | {s - b:.2f} | {cpu} | {stages} | "
                f"{statistics.median(r[1] for r in b_runs) / 1024:.0f} / "
                f"{statistics.median(r[1] for r in s_runs) / 1024:.0f} | "
                f"({c['x']:.1f}, {c['y']:.1f}) r {c['r']:.1f}, score {c['score']:.2f} |"
            )
    return "\n".join(lines)


def merge_table(data: pathlib.Path) -> str:
    from PIL import Image

    from gleam_node.capture.bracket import merge_bracket
    from gleam_node.capture.colour import linear_to_srgb, srgb_to_linear
    from gleam_node.capture.frame import Frame, frame_from_rgb8
    from gleam_node.mapping.compose import compose_cubemap
    from gleam_node.mapping.envmaps import load_environment
    from gleam_node.outputs import metrics
    from gleam_node.photo.mirror_ball import render_mirror_ball
    from gleam_node.sampling.frame import sample_frame

    shot = render_mirror_ball(
        load_environment(data / "equirect" / "royal_esplanade_1k.hdr", 128),
        size_px=512,
        ball_radius_px=200.0,
        reflectance=0.9,
    )
    truth = shot.truth_faces(32)
    linear = shot.frame.image
    base = 0.5 / float(np.median(linear[linear > 0]))  # the longest shot: the ball's median at half of white
    response = srgb_to_linear(np.arange(256) / 255.0).astype(np.float32)
    response[0] = response[1] / 2  # OpenCV takes the response's log
    cv_response = np.repeat(response[:, None, None], 3, axis=2)

    def jpeg(rgb8: np.ndarray, subsampling: int) -> np.ndarray:
        buf = io.BytesIO()
        Image.fromarray(rgb8).save(buf, format="JPEG", quality=92, subsampling=subsampling)
        with Image.open(io.BytesIO(buf.getvalue())) as img:
            return np.array(img.convert("RGB"))

    def scores(hdr_rgb: np.ndarray) -> tuple[float, float]:
        frame = Frame(np.ascontiguousarray(hdr_rgb, dtype=np.float32), 0.0, 0, True, exposure=1.0)
        s = sample_frame(frame, shot.pose, shot.target, shot.intrinsics, backend="numpy")
        res = compose_cubemap(
            s.directions,
            s.radiance,
            face_size=32,
            radius_texels=1,
            backend="numpy",
            mode="mean",
            solid_angle_sr=s.solid_angle_sr,
        )
        return (
            metrics.sh9_irradiance_relative_error(res.faces, truth),
            metrics.bright_energy_share(res.faces) / metrics.bright_energy_share(truth),
        )

    lines = [
        "| shots (4 stops apart) | chroma | SH9 error: gleam | OpenCV MergeDebevec | bright-2 % energy / truth: "
        "gleam | OpenCV |",
        "|---:|---|---:|---:|---:|---:|",
    ]
    for n in (4, 6):
        exposures = [base * 2.0 ** (-4 * k) for k in range(n)]
        for subsampling, chroma in ((2, "4:2:0"), (0, "4:4:4")):
            shots = [
                jpeg(np.round(linear_to_srgb(np.clip(linear * e, 0, 1)) * 255).astype(np.uint8), subsampling)
                for e in exposures
            ]
            ours = merge_bracket(
                [
                    frame_from_rgb8(s, capture_time_s=0.0, index=k, exposure=e)
                    for k, (s, e) in enumerate(zip(shots, exposures))
                ]
            ).image
            theirs = cv2.createMergeDebevec().process(
                [cv2.cvtColor(s, cv2.COLOR_RGB2BGR) for s in shots], np.asarray(exposures, np.float32), cv_response
            )
            g, o = scores(ours), scores(cv2.cvtColor(theirs, cv2.COLOR_BGR2RGB))
            lines.append(f"| {n} | {chroma} | {g[0]:.3f} | {o[0]:.3f} | {g[1]:.2f} | {o[1]:.2f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--only", default=",".join(SECTIONS))
    p.add_argument("--data", type=pathlib.Path, default=DEFAULT_DATA, help="the shared data folder")
    p.add_argument(
        "--finder-baseline",
        metavar="REV",
        help="also time the finder of this git revision against this tree's, interleaved (e.g. main)",
    )
    args = p.parse_args(argv)
    wanted = [s.strip() for s in args.only.split(",") if s.strip()]
    if not (args.data / "ball_photos" / "circles.json").is_file():
        print(f"bench_photos: no ball photos under {args.data} (give --data)", file=sys.stderr)
        return 2
    if "finder" in wanted:
        print("### Finder on the real photos\n\n" + finder_table(args.data, args.repeats) + "\n", flush=True)
        if args.finder_baseline:
            print(
                f"### Finder: {args.finder_baseline} against this tree, interleaved\n\n"
                + finder_ab_table(args.data, args.repeats, args.finder_baseline)
                + "\n",
                flush=True,
            )
    if "oneshot" in wanted:
        print(
            "### One-shot `gleam-node run --ball auto --once` against `cv2.imread`\n\n"
            + oneshot_table(args.data, args.repeats)
            + "\n",
            flush=True,
        )
    if "merge" in wanted:
        print(
            "### Bracket merge against OpenCV (same JPEGs, same response)\n\n" + merge_table(args.data) + "\n",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
