"""--bracket auto: the bracket follows the target's brightest and darkest pixels, within the camera's range."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gleam_node.capture.auto_bracket import DARK_LEVEL, SHORTEN_STOPS, WHITE_LEVEL, AutoBracket
from gleam_node.capture.exposure import ExposureStage, exposure_stage
from gleam_node.capture.frame import Frame


def _frame(exposure: float, index: int = 0) -> Frame:
    return Frame(
        image=np.zeros((4, 4, 3), np.float32), capture_time_s=float(index), index=index, is_hdr=True, exposure=exposure
    )


def _merged(values: np.ndarray, clipped: np.ndarray | None = None) -> Frame:
    """A merged frame whose 1 x N image holds the target's pixel values (radiance at exposure 1)."""
    img = np.repeat(np.asarray(values, np.float32)[None, :, None], 3, axis=2)
    sat = None if clipped is None else np.asarray(clipped, bool)[None, :]
    return Frame(image=img, capture_time_s=0.0, index=0, is_hdr=True, saturated=sat, exposure=1.0)


def _cycle(b: AutoBracket, base: float = 1.0, clamp=(0.0, math.inf)) -> None:
    """Feed one full cycle of frames taken at the bracket's settings (a driver clamping to ``clamp``)."""
    for _ in range(b.n):
        setting = b.setting_for(b.step)
        b.add(_frame(min(max(setting * base, clamp[0]), clamp[1]), b._count))


def test_the_bracket_spans_the_targets_pixels_in_whole_stops():
    b = AutoBracket(3, None, 1.0, max_spacing_stops=4.0)
    assert b.offsets == [4, 0, -4] and b.n == 3  # starts as the fixed bracket
    values = np.array([100.0, 1.0, 0.5, 0.2] + [0.01] * 2 + [0.05] * 100)
    _cycle(b)
    assert b.observe(_merged(values), np.arange(values.size), np.zeros(values.size, int))
    short = math.floor(math.log2(WHITE_LEVEL / 100.0))  # the brightest pixel at 0.8 of white
    dark = max(np.percentile(values, 2.0), np.median(values) * 2.0**-10)
    long_ = math.ceil(math.log2(DARK_LEVEL / dark))
    assert min(b.offsets) == short and max(b.offsets) == long_
    assert all(0 < a - c <= 4 for a, c in zip(b.offsets, b.offsets[1:]))  # brightest first, <= 4 stops apart
    assert b.n == 1 + math.ceil((long_ - short) / 4) and b.range_stops == long_ - short
    # Until a cycle at the new settings is in, it waits; then the same scene changes nothing.
    assert not b.observe(_merged(values), np.arange(values.size), np.zeros(values.size, int))
    _cycle(b)
    assert not b.observe(_merged(values), np.arange(values.size), np.zeros(values.size, int))
    # A dim scene needs one frame.
    flat = np.full(50, 0.2)
    dim = AutoBracket(3, None, 1.0)
    _cycle(dim)
    dim.observe(_merged(flat), np.arange(50), np.zeros(50, int))
    assert dim.n == 1


def test_clipped_target_pixels_shorten_it_until_the_camera_cannot():
    b = AutoBracket(3, None, 1.0, exposure_range=(2.0**-9, 2.0**6))
    values = np.array([2.0] * 10 + [0.1] * 90)
    clipped = np.arange(100) < 3
    _cycle(b)
    b.observe(_merged(values, clipped), np.arange(100), np.zeros(100, int))
    assert min(b.offsets) == -4 - SHORTEN_STOPS and b.limited_by is None
    _cycle(b)
    b.observe(_merged(values, clipped), np.arange(100), np.zeros(100, int))
    assert min(b.offsets) == -9 and b.limited_by == "camera_min_exposure"  # 2^-9: the camera's shortest
    assert b.to_dict()["target_clipped_pixels"] == 3 and b.to_dict()["bracket_limited_by"] == "camera_min_exposure"


def test_a_driver_that_clamps_teaches_it_the_range():
    b = AutoBracket(3, None, 1.0)
    _cycle(b, clamp=(2.0**-2, 64.0))  # the -4 stop frame comes back at 2^-2
    assert b.exposure_range[0] == pytest.approx(0.25) and b.base_exposure == pytest.approx(1.0)


def test_no_target_for_two_cycles_goes_back_to_the_start():
    b = AutoBracket(3, None, 1.0)
    _cycle(b)
    b.observe(_merged(np.full(50, 0.2)), np.arange(50), np.zeros(50, int))
    assert b.offsets != [4, 0, -4]
    for _ in range(2 * b.n - 1):
        assert not b.target_missing()
    assert b.target_missing() and b.offsets == [4, 0, -4]


def test_a_synthetic_camera_brackets_its_sun_unclipped():
    """End to end through the exposure stage: the procedural sun (radiance 250, 8 stops above white at
    exposure 1) starts clipped and ends unclipped on the ball, the marker still found."""
    from gleam_node.pose.target import synthetic_target
    from gleam_node.pose.tracking import estimate_pose
    from gleam_node.sampling.frame import sample_frame
    from gleam_node.synthetic import SyntheticCamera, SyntheticConfig

    cam = SyntheticCamera(SyntheticConfig(ldr=True, fps=0.0, width=400, height=300, azimuth_deg=30.0))
    stage = exposure_stage(3, None, 1.0, auto=True)
    assert isinstance(stage, ExposureStage) and stage.auto
    target = synthetic_target()
    clipped_first = None
    for _ in range(24):
        frame = stage.next_frame(cam.read, lambda: cam)
        pose = estimate_pose(frame, target, cam.intrinsics)
        if not pose.ok:
            stage.target_missing()
            continue
        s = sample_frame(frame, pose, target, cam.intrinsics, order="image", keep_clipped=True)
        stage.observe_target(frame, s.pixels[:, 0], s.pixels[:, 1], pose.corners_px)
        if clipped_first is None:
            clipped_first = s.clipped_count
    d = stage.to_dict()
    assert clipped_first and d["bracket_auto"] and d["bracket_changes"] >= 1
    assert d["target_clipped_pixels"] == 0 and d["target_pixels"] > 1000
    assert d["bracket_range_stops"] == max(d["bracket_offsets_stops"]) - min(d["bracket_offsets_stops"])
    assert min(d["bracket_exposures"]) < 1.0 / 64  # the sun needs at least 6 stops below exposure 1
