"""Sample store: keys, purging, bounded size, newest-first selection with per-node fairness."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gleam_node.mapping.store import SampleStore, SampleStoreError


def _samples(n, value):
    d = np.tile(np.array([[0.0, 0.0, 1.0]], np.float32), (n, 1))
    rad = np.full((n, 3), value, np.float32)
    rad[:, 1] = np.arange(n)  # sample index, to see which were taken
    return d, rad


def _add(store, node, seq, t, n, value=1.0):
    store.add(node, seq, t, (0.0, 0.0, 0.5), *_samples(n, value))


def test_select_takes_newest_lists_first_within_a_node():
    s = SampleStore()
    _add(s, "a", 1, 10.0, 100, value=1.0)
    _add(s, "a", 2, 10.5, 100, value=2.0)
    sel = s.select(now_s=10.6, max_samples=150, max_age_ms=1000)
    assert sel.sample_count == 150 and sel.list_count == 2
    assert np.all(sel.radiance[:100, 0] == 2.0)  # newest list first, whole
    assert np.all(sel.radiance[100:, 0] == 1.0)
    np.testing.assert_array_equal(sel.radiance[100:, 1], np.arange(50))  # older list cut short, first samples kept
    assert sel.newest_age_s == pytest.approx(0.1) and sel.oldest_age_s == pytest.approx(0.6)
    assert sel.node_ids == ("a",)


def test_budget_is_shared_fairly_between_nodes():
    s = SampleStore()
    _add(s, "big", 1, 5.0, 1000)
    _add(s, "big", 2, 5.1, 1000)
    _add(s, "small", 1, 5.0, 100)
    _add(s, "mid", 1, 5.0, 400)
    sel = s.select(now_s=5.2, max_samples=900, max_age_ms=1000)
    # Water-filling: small keeps all 100, the remaining 800 split 400/400.
    assert sel.per_node_samples == {"big": 400, "mid": 400, "small": 100}
    assert sel.node_ids == ("big", "mid", "small")
    assert sel.sample_count == 900


def test_stale_lists_are_not_selected_and_purge_drops_them():
    s = SampleStore()
    _add(s, "a", 1, 0.0, 10)
    _add(s, "b", 1, 0.9, 10)
    sel = s.select(now_s=1.0, max_samples=100, max_age_ms=500)
    assert sel.node_ids == ("b",) and sel.sample_count == 10
    assert s.purge(now_s=1.0, max_age_ms=500) == 1
    assert len(s) == 1 and s.total_samples == 10 and s.nodes() == frozenset({"b"})


def test_same_key_replaces_and_total_is_bounded():
    s = SampleStore(max_total_samples=250)
    _add(s, "a", 1, 1.0, 100)
    _add(s, "a", 1, 1.0, 50)  # same (node, sequence): replaced, not added
    assert len(s) == 1 and s.total_samples == 50
    _add(s, "b", 1, 2.0, 100)
    _add(s, "c", 1, 3.0, 100)
    assert s.total_samples == 250
    _add(s, "d", 1, 4.0, 100)  # 350 > 250: the oldest lists go (a, then b) until within the bound
    assert s.total_samples == 200 and s.nodes() == frozenset({"c", "d"}) and s.evicted_lists == 2
    _add(s, "e", 1, 5.0, 1000)  # a list bigger than the bound keeps its first samples only
    assert s.total_samples == 250 and s.nodes() == frozenset({"e"})


def test_empty_selection():
    sel = SampleStore().select(now_s=0.0, max_samples=10, max_age_ms=100)
    assert sel.directions.shape == (0, 3) and sel.radiance.shape == (0, 3)
    assert sel.node_ids == () and sel.list_count == 0 and sel.oldest_age_s is None


def test_remove_node():
    s = SampleStore()
    _add(s, "a", 1, 1.0, 10)
    _add(s, "a", 2, 1.0, 10)
    _add(s, "b", 1, 1.0, 10)
    assert s.remove_node("a") == 2 and s.total_samples == 10


def test_bad_input_raises():
    s = SampleStore()
    with pytest.raises(SampleStoreError, match=r"'a', 3"):
        s.add("a", 3, 0.0, (0, 0, 0), np.zeros((4, 3)), np.zeros((5, 3)))
    with pytest.raises(SampleStoreError, match="viewpoint"):
        s.add("a", 3, 0.0, (0, 0), np.zeros((4, 3)), np.zeros((4, 3)))
    with pytest.raises(SampleStoreError, match="max_total_samples"):
        SampleStore(max_total_samples=0)


@settings(max_examples=40, deadline=None)
@given(
    lists=st.lists(
        st.tuples(st.sampled_from("abcd"), st.integers(0, 5), st.floats(0, 10), st.integers(0, 60)), max_size=20
    ),
    budget=st.integers(0, 300),
    now=st.floats(0, 12),
    max_age_ms=st.integers(0, 5000),
)
def test_selection_invariants(lists, budget, now, max_age_ms):
    s = SampleStore(max_total_samples=500)
    for node, seq, t, n in lists:
        _add(s, node, seq, t, n)
    assert s.total_samples <= 500
    assert s.total_samples == sum(e.count for e in s.lists())
    sel = s.select(now_s=now, max_samples=budget, max_age_ms=max_age_ms)
    fresh = {}
    for e in s.lists():
        if now - e.capture_time_s <= max_age_ms / 1000 and e.count:
            fresh[e.node_id] = fresh.get(e.node_id, 0) + e.count
    assert sel.sample_count == min(budget, sum(fresh.values()))
    assert sum(sel.per_node_samples.values()) == sel.sample_count
    # Fairness: a node gets less than another only if it has nothing more to give.
    for a, na in sel.per_node_samples.items():
        for _b, nb in sel.per_node_samples.items():
            if na < nb - 1:
                assert na == fresh[a]


def test_own_frame_joins_the_selection_in_sorted_node_layout_and_replaces_its_own_list():
    from gleam_node.mapping.store import with_own_frame

    st = SampleStore()
    rng = np.random.default_rng(3)
    for node in ("a", "b", "c"):
        d = rng.normal(size=(5, 3)).astype(np.float32)
        st.add(node, 1, 10.0, [0, 0, 1], d, np.full((5, 3), ord(node), np.float32))
    st.add("b", 2, 10.05, [0, 0, 1], rng.normal(size=(3, 3)), np.full((3, 3), -1, np.float32))
    sel = st.select(10.1, 1000, 500, exclude_lists={("b", 2)})
    assert sel.node_ids == ("a", "b", "c") and sel.sample_count == 15
    own = rng.normal(size=(7, 3)).astype(np.float32)
    merged = with_own_frame(sel, "b", own, np.full((7, 3), ord("b"), np.float32), 0.05, np.full(7, 0.01, np.float32))
    assert merged.node_ids == ("a", "b", "c") and merged.per_node_samples == {"a": 5, "b": 12, "c": 5}
    np.testing.assert_array_equal(merged.radiance[:, 0], [ord("a")] * 5 + [ord("b")] * 12 + [ord("c")] * 5)
    np.testing.assert_array_equal(merged.directions[5:12], own)
    assert np.isnan(merged.solid_angle_sr[:5]).all() and np.all(merged.solid_angle_sr[5:12] == np.float32(0.01))
    assert np.isnan(merged.solid_angle_sr[12:]).all()
    assert merged.list_count == 4 and merged.newest_age_s == pytest.approx(0.05)


def test_solid_angles_and_weights_travel_with_their_lists_and_views_are_found_by_viewpoint():
    from gleam_node.mapping.store import with_own_frame

    st = SampleStore()
    d = np.tile([[0.0, 0.0, 1.0]], (4, 1)).astype(np.float32)
    st.add("a", 1, 10.0, [0, 0, 1], d, np.ones((4, 3)), np.full(4, 1e-4), np.array([1, 5, 5, 5]))
    st.add("b", 1, 10.0, [1, 0, 0], d[:2], np.ones((2, 3)))  # an older node: no solid angles
    st.add("a", 2, 10.0, [0, 0.001, 1], d[:1], np.ones((1, 3)), np.full(1, 2e-4), np.ones(1))
    sel = st.select(10.0, 100, 500)
    assert sel.per_node_samples == {"a": 5, "b": 2}
    np.testing.assert_allclose(sel.solid_angle_sr[:5], [2e-4, 1e-4, 1e-4, 1e-4, 1e-4])
    assert np.isnan(sel.solid_angle_sr[5:]).all()
    np.testing.assert_array_equal(sel.weight, [1, 1, 5, 5, 5, 1, 1])
    merged = with_own_frame(sel, "a", d[:3], np.ones((3, 3)), 0.0, np.full(3, 3e-4, np.float32))
    np.testing.assert_array_equal(merged.weight, [1, 1, 1, 1, 1, 5, 5, 5, 1, 1])  # the frame stands for itself
    # Lists seen from (nearly) the same place, as the object sees it: a's two, not b's.
    assert st.lists_seen_from("a", [0, 0, 2], [0, 0, 0], 1.0) == {("a", 1), ("a", 2)}
    assert st.lists_seen_from("a", [1, 0, 1], [0, 0, 0], 1.0) == set()
    with pytest.raises(SampleStoreError):
        st.add("c", 1, 10.0, [0, 0, 1], d, np.ones((4, 3)), weight=np.ones(3))


def test_clipped_samples_stay_marked_through_select_and_the_own_frame():
    from gleam_node.mapping.store import with_own_frame

    st_ = SampleStore()
    d = np.tile(np.array([[0.0, 0.0, 1.0]], np.float32), (10, 1))
    st_.add("b", 1, 0.0, np.zeros(3), d, np.ones((10, 3), np.float32), clipped_count=3)  # its last 3
    st_.add("a", 1, 0.0, np.zeros(3), d[:4], np.ones((4, 3), np.float32))
    sel = st_.select(0.0, 100, 1000)
    assert sel.per_node_samples == {"a": 4, "b": 10}
    np.testing.assert_array_equal(sel.clipped, [False] * 4 + [False] * 7 + [True] * 3)
    cut = st_.select(0.0, 12, 1000)  # b's list cut to 8 (a prefix): one of its clipped tail is in
    np.testing.assert_array_equal(cut.clipped, [False] * 4 + [False] * 7 + [True])
    assert SampleStore().select(0.0, 5, 1000).clipped is None and st_.select(0.0, 4, 1000).clipped is None
    own = with_own_frame(sel, "a", d[:2], np.ones((2, 3), np.float32), 0.0, clipped=np.array([True, False]))
    np.testing.assert_array_equal(own.clipped, [True, False] + [False] * 4 + [False] * 7 + [True] * 3)


def test_a_slow_peers_newest_list_stays_fresh_for_one_more_of_its_intervals():
    s = SampleStore()
    _add(s, "slow", 1, 10.0, 10, value=1.0)
    _add(s, "slow", 2, 11.2, 10, value=2.0)  # a loaded device: 1.2 s between lists, max age 0.5 s
    _add(s, "fast", 1, 12.0, 10, value=3.0)
    # The thesis's max age alone: at 12.3 neither of slow's lists counts any more.
    assert s.select(now_s=12.3, max_samples=100, max_age_ms=500).node_ids == ("fast",)
    # With the grace its newest (0.5 + 1.2 s) does, its older list does not.
    sel = s.select(now_s=12.3, max_samples=100, max_age_ms=500, newest_grace=True)
    assert sel.per_node_samples == {"fast": 10, "slow": 10} and set(sel.radiance[:, 0]) == {2.0, 3.0}
    assert s.select(now_s=12.95, max_samples=100, max_age_ms=500, newest_grace=True).node_ids == ()
    # A gap longer than GRACE_MAX_AGES max ages gives no more than that.
    _add(s, "slow", 3, 30.0, 10, value=4.0)
    assert s.fresh_limit_s("slow", 30.0, 500, True) == pytest.approx(0.5 + 4 * 0.5)
    assert s.purge(now_s=32.4, max_age_ms=500, newest_grace=True) == 3  # all but slow's newest
    assert s.purge(now_s=32.6, max_age_ms=500, newest_grace=True) == 1


def _sky(n, rng, level, lamp=None, lamp_level=None):
    """n directions over the sphere at radiance ``level``, those within 10 deg of ``lamp`` at ``lamp_level``."""
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    rad = np.full((n, 3), level, np.float32) * rng.uniform(0.9, 1.1, size=(n, 1)).astype(np.float32)
    if lamp is not None:
        rad[d @ lamp > np.cos(np.radians(10.0))] = lamp_level
    return d.astype(np.float32), rad


def test_a_newer_list_showing_a_change_supersedes_older_samples_there():
    rng = np.random.default_rng(3)
    lamp = np.array([1.0, 0.0, 0.0])
    s = SampleStore()
    for seq in (1, 2):  # the lamp on (16x its surroundings) ...
        s.add("a", seq, 0.1 * seq, (0, 0, 0.5), *_sky(4000, rng, 1.0, lamp, 16.0))
    s.add("a", 3, 0.3, (0, 0, 0.5), *_sky(4000, rng, 1.0))  # ... then off
    s.add("b", 1, 0.1, (0, 0.5, 0), *_sky(4000, rng, 1.0, lamp, 16.0))  # another node's older list
    near = lambda sel: sel.directions @ lamp > np.cos(np.radians(6.0))  # noqa: E731
    plain = s.select(0.3, 10**6, 1000)
    sel = s.select(0.3, 10**6, 1000, supersede_changes=True)
    a_plain = slice(0, plain.per_node_samples["a"])
    a_sel = slice(0, sel.per_node_samples["a"])
    old_lamp = (plain.radiance[a_plain][near(plain)[a_plain], 0] > 8).sum()
    assert old_lamp >= 15  # the old light is still there
    # Node a's old lamp is gone but where the newer list has no sample near (7 deg cells)
    assert (sel.radiance[a_sel][near(sel)[a_sel], 0] > 8).sum() <= 0.25 * old_lamp
    assert (sel.radiance[a_sel][near(sel)[a_sel], 0] < 2).sum() > 10  # its new samples there stay
    # Away from the change every list still counts, and another node's lists are its own business.
    assert sel.per_node_samples["a"] > 0.95 * plain.per_node_samples["a"]
    assert sel.per_node_samples["b"] == plain.per_node_samples["b"] == 4000


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 4), st.integers(0, 40))
def test_supersede_without_a_change_keeps_everything_and_the_clipped_tail_last(seed, lists, clipped):
    rng = np.random.default_rng(seed)
    s = SampleStore()
    for seq in range(lists):
        d, rad = _sky(300, rng, 1.0)
        s.add("a", seq, 0.1 * seq, (0, 0, 0.5), d, rad, clipped_count=clipped)
    plain = s.select(1.0, 10**6, 2000)
    sel = s.select(1.0, 10**6, 2000, supersede_changes=True)
    np.testing.assert_array_equal(sel.directions, plain.directions)
    np.testing.assert_array_equal(sel.clipped, plain.clipped)


def test_superseded_samples_keep_each_lists_clipped_tail_marked():
    rng = np.random.default_rng(5)
    lamp = np.array([0.0, 0.0, 1.0])
    s = SampleStore()
    d, rad = _sky(2000, rng, 1.0, lamp, 16.0)
    d[-50:] = lamp + rng.normal(scale=0.03, size=(50, 3))  # half the clipped tail in the lamp
    d[-50:] /= np.linalg.norm(d[-50:], axis=1, keepdims=True)
    rad[-50:] = 16.0
    s.add("a", 1, 0.0, (0, 0, 0.5), d, rad, clipped_count=100)
    s.add("a", 2, 0.1, (0, 0, 0.5), *_sky(2000, rng, 1.0))
    sel = s.select(0.1, 10**6, 1000, supersede_changes=True)
    old = slice(2000, sel.per_node_samples["a"])  # the older list's kept samples (after the newer list)
    kept_tail = sum(bool((sel.directions[old] == x).all(1).any()) for x in d[-100:])
    assert sel.per_node_samples["a"] < 4000 and 0 < kept_tail < 100  # some lamp samples went, tail ones too
    assert int(sel.clipped.sum()) == kept_tail and sel.clipped[old][-kept_tail:].all()
