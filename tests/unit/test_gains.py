"""Devices that agree: peers' relative gains from shared directions, and maps without seams."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from gleam_node.capture.bracket import merge_bracket
from gleam_node.mapping.compose import compose_cubemap
from gleam_node.mapping.gains import PeerGains, estimate_gain
from gleam_node.mapping.store import SampleStore
from gleam_node.outputs import metrics
from gleam_node.pose.target import synthetic_target
from gleam_node.pose.tracking import Pose
from gleam_node.sampling.frame import sample_frame
from gleam_node.synthetic import SyntheticCamera, SyntheticConfig

GAINS = ((1.0, 1.0, 1.0), (0.5, 0.6, 0.4), (2.0, 1.7, 2.3))  # per node, per channel: unknown to the nodes
BRACKET = (1.0, 1 / 16, 1 / 256)


@functools.cache
def _node_samples(gains: tuple):
    """Each node's samples of one bracketed 8-bit view, 120 degrees apart, with its colour gain."""
    target, out = synthetic_target(), []
    for k, g in enumerate(gains):
        cam = SyntheticCamera(SyntheticConfig(fps=0, azimuth_deg=120.0 * k, gain=g, ldr=True, exposures=BRACKET))
        frame = merge_bracket([cam.frame_at(0.0, index=i) for i in range(len(BRACKET))])
        rvec, tvec = cam.pose_at(0.0)
        out.append(sample_frame(frame, Pose(rvec, tvec, True), target, cam.intrinsics, skip_pixels=2, max_samples=800))
    return out, cam.scene.ground_truth_cubemap(32)


def _maps(samples, gains, *, correct: bool):
    """Each node's map (as its runtime composes it), divided by the node's own true gain."""
    maps, estimates = [], []
    for k in range(len(samples)):
        store = SampleStore()
        for j, s in enumerate(samples):
            store.add(f"node-{j}", 1, 0.0, np.zeros(3), s.directions, s.radiance)
        sel = store.select(0.0, 100_000, 1000)
        peer_gains = PeerGains(f"node-{k}")
        radiance = peer_gains.correct(sel) if correct else sel.radiance
        faces = compose_cubemap(sel.directions, radiance, face_size=32, radius_texels=2).faces
        maps.append(faces / np.asarray(gains[k], np.float32))
        estimates.append(peer_gains.to_dict())
    return maps, estimates


def test_three_nodes_with_different_colour_gains_agree_after_scaling():
    equal_samples, truth = _node_samples((GAINS[0],) * 3)
    equal_maps, _ = _maps(equal_samples, (GAINS[0],) * 3, correct=True)
    samples, _ = _node_samples(GAINS)
    maps, estimates = _maps(samples, GAINS, correct=True)
    for k in range(3):
        assert metrics.sh9_irradiance_relative_error(maps[k], maps[0]) <= 0.05
        assert abs(metrics.psnr(maps[k], truth, log=True) - metrics.psnr(equal_maps[k], truth, log=True)) <= 0.5
    # node-0 sees node-1 at (0.5, 0.6, 0.4) of its own scale: its gain for node-1 is the inverse.
    est = estimates[0]["node-1"]
    assert est["state"] == "estimated" and est["texels"] >= 100
    np.testing.assert_allclose(est["gain"], 1.0 / np.asarray(GAINS[1]), rtol=0.03)
    assert all(0 < s < 0.02 for s in est["sigma_log"])
    # Without the correction the same samples leave seams: maps disagree and lose log-PSNR.
    raw, _ = _maps(samples, GAINS, correct=False)
    assert max(metrics.sh9_irradiance_relative_error(raw[k], raw[0]) for k in (1, 2)) > 0.2
    equal_psnr = metrics.psnr(equal_maps[0], truth, log=True)
    assert min(metrics.psnr(raw[k], truth, log=True) for k in range(3)) < equal_psnr - 2


def test_gain_estimate_is_robust_to_outlying_directions():
    rng = np.random.default_rng(3)
    d = rng.normal(size=(3000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    rad = (0.2 + np.abs(d)).astype(np.float32)  # a smooth environment
    peer = rad * np.float32([0.5, 2.0, 1.0])
    bad = d @ np.array([0.6, 0.0, 0.8]) > 0.6  # a fifth of the sphere: the peer sees something else there
    assert 0.15 < bad.mean() < 0.25
    peer[bad] *= 5.0
    est = estimate_gain(d, rad, d, peer)
    np.testing.assert_allclose(est.gain, [2.0, 0.5, 1.0], rtol=0.03)
    assert estimate_gain(d[:5], rad[:5], d[:5], peer[:5]) is None  # too little overlap
    up = d[:, 2] > 0.5
    assert estimate_gain(d[up], rad[up], d[~up & (d[:, 2] < -0.5)], peer[~up & (d[:, 2] < -0.5)]) is None


def test_peer_gains_keep_the_last_estimate_and_report_overlap():
    samples, _ = _node_samples(GAINS[:2])
    store = SampleStore()
    for j, s in enumerate(samples):
        store.add(f"node-{j}", 1, 0.0, np.zeros(3), s.directions, s.radiance)
    pg = PeerGains("node-0")
    pg.correct(store.select(0.0, 100_000, 1000))
    first = pg.to_dict()["node-1"]["gain"]
    only_peer = SampleStore()
    only_peer.add("node-1", 2, 0.0, np.zeros(3), samples[1].directions, samples[1].radiance)
    sel = only_peer.select(0.0, 100_000, 1000)
    out = pg.correct(sel)
    assert pg.to_dict()["node-1"]["gain"] == first and pg.to_dict()["node-1"]["state"] == "no own samples"
    np.testing.assert_allclose(out, sel.radiance * np.float32(first), rtol=1e-4)  # to_dict rounds
    assert first == pytest.approx(list(1 / np.asarray(GAINS[1])), rel=0.03)


def test_a_peer_is_re_estimated_only_when_its_newest_list_changes_and_forgotten_when_it_leaves():
    samples, _ = _node_samples(GAINS[:2])
    store = SampleStore()
    for j, s in enumerate(samples):
        store.add(f"node-{j}", 1, 0.0, np.zeros(3), s.directions, s.radiance)
    sel = store.select(0.0, 100_000, 1000)
    pg = PeerGains("node-0")
    present = {"node-0", "node-1"}
    first = pg.correct(sel, present=present, versions={"node-1": (1, 0.0)})
    assert pg.estimates_made == 1
    again = pg.correct(sel, present=present, versions={"node-1": (1, 0.0)})
    assert pg.estimates_made == 1  # nothing new from node-1: its stored gain applied
    np.testing.assert_array_equal(again, first)
    pg.correct(sel, present=present, versions={"node-1": (2, 0.1)})
    assert pg.estimates_made == 2
    # node-1 leaves; it comes back (a restart) three times brighter: a fresh estimate, not smoothed
    # with its old gain.
    pg.correct(sel, present={"node-0"}, versions={"node-1": (2, 0.1)})
    assert pg.estimates_made == 3  # forgotten on leaving, so estimated afresh
    old_gain = 1 / np.asarray(GAINS[1])
    restarted = SampleStore()
    restarted.add("node-0", 1, 0.0, np.zeros(3), samples[0].directions, samples[0].radiance)
    restarted.add("node-1", 1, 0.0, np.zeros(3), samples[1].directions, samples[1].radiance * np.float32(3.0))
    pg.prune({"node-0"})
    assert "node-1" not in pg.to_dict() and np.all(pg.gain_of("node-1") == 1.0)
    pg.correct(restarted.select(0.0, 100_000, 1000), present=present, versions={"node-1": (1, 5.0)})
    np.testing.assert_allclose(pg.gain_of("node-1"), old_gain / 3.0, rtol=0.03)
