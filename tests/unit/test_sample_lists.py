"""Samples that weigh what they stand for, and lists that keep the lights (gleam_node.sample_lists,
sampling.frame.select_list, the wire's solid-angle runs and mapping.compose.compose_views)."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gleam_node.mapping import cubemap
from gleam_node.mapping.compose import compose_cubemap, compose_views, resolution_weights
from gleam_node.pose.target import synthetic_target
from gleam_node.pose.tracking import Pose
from gleam_node.sample_lists import MAX_RUNS, RUN_RATIO, group_by_solid_angle, list_message, read_list
from gleam_node.sampling.frame import BRIGHT_SHARE, sample_frame, select_list
from gleam_node.synthetic import SyntheticCamera, SyntheticConfig
from protocol import ProtocolError, decode_message, decode_solid_angle_runs, encode_message, encode_solid_angle_runs

LUMA = np.array([0.2126, 0.7152, 0.0722])


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(1e-6, 1e-2), min_size=1, max_size=300), st.integers(0, 3), st.integers(0, 5))
def test_runs_are_a_stable_regrouping_that_keeps_the_total_and_the_tail(solid, n_weights, keep_last):
    s = np.array(solid)
    w = np.resize(np.arange(1, n_weights + 2, dtype=np.float32), s.size)
    keep_last = min(keep_last, s.size - 1)
    order, counts, values, weights = group_by_solid_angle(s, w, keep_last=keep_last)
    runs = (MAX_RUNS // 2 if keep_last else MAX_RUNS) // len(np.unique(w))
    assert sorted(order) == list(range(s.size)) and counts.sum() == s.size and len(counts) <= MAX_RUNS
    if keep_last:
        assert set(order[-keep_last:]) == set(range(s.size - keep_last, s.size))
    per_sample = np.repeat(values, counts)
    np.testing.assert_allclose(per_sample.sum(), s.sum(), rtol=1e-9)  # the list's total solid angle
    np.testing.assert_array_equal(np.repeat(weights, counts), w[order])  # a run holds one weight
    ratio = per_sample / s[order]
    bound = max(RUN_RATIO, (s.max() / s.min()) ** (1 / max(runs, 1))) * (1 + 1e-9)
    assert np.all((ratio <= bound) & (ratio >= 1 / bound))
    for k in range(len(counts)):  # within a run the samples keep their order
        run = order[counts[:k].sum() : counts[: k + 1].sum()]
        if not keep_last:
            assert np.all(np.diff(run) > 0)


def test_run_records_round_trip_and_are_checked():
    buf = encode_solid_angle_runs([3, 5], [1e-4, 3e-4], [1.0, 6.5])
    counts, sr, w = decode_solid_angle_runs(buf, 8)
    assert list(counts) == [3, 5] and list(w) == [1.0, 6.5]
    np.testing.assert_allclose(sr, [1e-4, 3e-4], rtol=1e-6)
    for bad, reason in ((buf[:-1], "bad_field"), (encode_solid_angle_runs([3, 4], [1e-4, 1e-4]), "count_mismatch")):
        with pytest.raises(ProtocolError) as info:
            decode_solid_angle_runs(bad, 8)
        assert info.value.reason == reason
    with pytest.raises(ProtocolError):
        encode_solid_angle_runs([1], [1e-4], [0.0])


@functools.cache
def _frame():
    """One HDR frame of the built-in ball rig: its dense samples (every pixel, their solid angles)."""
    cam = SyntheticCamera(SyntheticConfig(fps=0, azimuth_deg=30.0))
    frame = cam.frame_at(0.3)
    pose = Pose(frame.truth["rvec"], frame.truth["tvec"], True)
    dense = sample_frame(frame, pose, synthetic_target(), cam.intrinsics, order="image")
    return cam, dense


def _sun(cam):
    return cam.scene.environment.sun_direction.astype(np.float32)


def test_a_list_keeps_the_sun_its_ring_and_stands_for_the_whole_view():
    cam, dense = _frame()
    lst = select_list(dense, max_samples=800, order="spread", skip_pixels=2, seed=7)
    assert lst.count == 800 and lst.bright.sum() <= int(np.ceil(BRIGHT_SHARE * 800))
    near = dense.directions @ _sun(cam) > np.cos(np.radians(3.0))
    assert near.sum() > 5
    in_list = lst.directions @ _sun(cam) > np.cos(np.radians(3.0))
    assert in_list.sum() == near.sum()  # every pixel that sees the sun travels
    assert np.all(lst.weight[lst.bright] == 1.0) and np.all(lst.weight[~lst.bright] > 3.0)
    # What the list stands for is the frame's whole view: sum of solid angle x weight.
    np.testing.assert_allclose((lst.solid_angle_sr * lst.weight).sum(), dense.solid_angle_sr.sum(), rtol=1e-5)
    # Any prefix (the scheduler's cut) keeps the bright share.
    for k in (100, 400):
        assert abs(lst.bright[:k].mean() - lst.bright.mean()) < 0.02


@pytest.mark.parametrize("keep", [800, 300])
def test_wire_round_trip_keeps_solid_angles_and_weights(keep):
    cam, dense = _frame()
    lst = select_list(dense, max_samples=800, order="spread", skip_pixels=2, seed=3)
    msg = list_message(lst, np.arange(keep), node_id="n", target_id="t", sequence=1, max_age_ms=500)
    got = read_list(decode_message(encode_message(msg)))
    assert len(got.solid_angle_sr) == keep and len(msg.solid_angle_runs) <= 12 * MAX_RUNS
    # The view's area is kept by the runs (and after a cut: the kept samples take it over).
    np.testing.assert_allclose((got.solid_angle_sr * got.weight).sum(), dense.solid_angle_sr.sum(), rtol=1e-4)
    # Each sample's solid angle within its run's ratio (a ball: all within a few runs); the block's
    # directions are the list's to the codec's 0.003 degrees.
    idx = np.argmax(got.directions @ lst.directions[:keep].T, axis=1)
    assert len(set(idx)) == keep
    ratio = got.solid_angle_sr / lst.solid_angle_sr[idx]
    assert np.all(np.abs(np.log(ratio)) <= np.log(RUN_RATIO) + 1e-3)


def _energy(faces, centre, deg=8.0):
    r = faces.shape[1]
    dirs = cubemap.face_texel_directions(r).reshape(-1, 3)
    m = dirs @ centre > np.cos(np.radians(deg))
    return float(((faces.reshape(-1, 3) @ LUMA) * cubemap.texel_solid_angles(r).reshape(-1))[m].sum())


def test_a_peer_map_from_lists_keeps_the_suns_energy():
    """A node that only has a peer's lists: the sun's energy in its map is the dense frame's within
    a few %."""
    cam, dense = _frame()
    full = compose_cubemap(
        dense.directions, dense.radiance, face_size=32, radius_texels=2, solid_angle_sr=dense.solid_angle_sr
    )
    lists = [select_list(dense, max_samples=800, order="spread", skip_pixels=2, seed=s) for s in (1, 2, 3)]
    d = np.concatenate([x.directions for x in lists])
    rad = np.concatenate([x.radiance for x in lists])
    solid = np.concatenate([x.solid_angle_sr for x in lists])
    weight = np.concatenate([x.weight for x in lists])
    weighted = compose_views(d, rad, [len(d)], face_size=32, radius_texels=2, solid_angle_sr=solid, weight=weight)
    assert abs(_energy(weighted.faces, _sun(cam)) / _energy(full.faces, _sun(cam)) - 1) < 0.05


def test_compose_views_of_one_view_is_compose_cubemap_sharpest_first():
    cam, dense = _frame()
    sharp = resolution_weights(dense.directions, dense.solid_angle_sr, 32)
    assert sharp is not None and sharp.min() < 0.5 and np.median(sharp) == 1.0  # only the rim's wide pixels
    a = compose_cubemap(
        dense.directions,
        dense.radiance,
        face_size=32,
        radius_texels=2,
        solid_angle_sr=dense.solid_angle_sr,
        weight=sharp,
    )
    b = compose_views(
        dense.directions,
        dense.radiance,
        [dense.count],
        face_size=32,
        radius_texels=2,
        solid_angle_sr=dense.solid_angle_sr,
        backend="numba",
    )
    c = compose_views(
        dense.directions,
        dense.radiance,
        [dense.count],
        face_size=32,
        radius_texels=2,
        solid_angle_sr=dense.solid_angle_sr,
        backend="numpy",
    )
    np.testing.assert_allclose(b.faces, a.faces, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(c.faces, b.faces, rtol=2e-4, atol=1e-6)
    np.testing.assert_array_equal(a.idw_mask, b.idw_mask)


def test_a_weight_is_that_many_copies_and_views_combine_by_evidence():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(400, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    rad = rng.uniform(0.1, 1.0, (400, 3)).astype(np.float32)
    solid = np.full(400, 1e-4, np.float32)
    w = np.where(np.arange(400) % 2 == 0, 2.0, 1.0).astype(np.float32)
    twice = np.concatenate([np.arange(400), np.flatnonzero(w == 2.0)])
    a = compose_views(d, rad, [400], face_size=16, solid_angle_sr=solid, weight=w)
    b = compose_views(d[twice], rad[twice], [len(twice)], face_size=16, solid_angle_sr=solid[twice])
    np.testing.assert_allclose(a.faces, b.faces, rtol=1e-5)
    # Two views of one direction: a dense one (10 pixels) and a list's sample standing for 10: the
    # texel takes them by their evidence, 10 : 1, not by what the sample stands for.
    dd = np.tile([[0.0, 0.0, 1.0]], (11, 1))
    rr = np.array([[1.0, 1.0, 1.0]] * 10 + [[12.0, 12.0, 12.0]], np.float32)
    views = [10, 1]
    out = compose_views(
        dd,
        rr,
        views,
        face_size=16,
        solid_angle_sr=np.full(11, 1e-4, np.float32),
        weight=np.array([1.0] * 10 + [10.0], np.float32),
    )
    centre = out.faces[4, 7:9, 7:9].max()
    np.testing.assert_allclose(centre, (10 * 1.0 + 12.0) / 11, rtol=1e-4)
    # The own view counts 4x (a peer's sample also carries its gain's and pose's errors, and is older).
    own = compose_views(dd, rr, views, face_size=16, solid_angle_sr=np.full(11, 1e-4, np.float32), own_view=0)
    np.testing.assert_allclose(own.faces[4, 7:9, 7:9].max(), (40 * 1.0 + 12.0) / 41, rtol=1e-4)


def test_a_list_cut_to_its_budget_keeps_its_clipped_tail():
    from gleam_node.sample_lists import BlockSizeEstimate, fit_list
    from protocol import DENSE_ENCODING, encode_message, frames_wire_bytes

    cam, dense = _frame()
    lst = select_list(dense, max_samples=800, order="spread", skip_pixels=2, seed=3)
    tail = 40
    seen = []

    def build(keep):
        seen.append(keep)
        msg = list_message(
            lst, keep, node_id="n", target_id="t", sequence=1, max_age_ms=500, keep_last=tail, encoding=DENSE_ENCODING
        )
        return msg

    idx = np.arange(lst.count)
    whole = frames_wire_bytes(encode_message(build(idx)))
    seen.clear()
    msg = fit_list(build, idx, whole * 0.6, BlockSizeEstimate(), keep_last=tail)
    assert frames_wire_bytes(encode_message(msg)) <= whole * 0.6 and msg.count < lst.count
    assert set(seen[-1][-tail:]) == set(idx[-tail:])  # the cut came out of the head
