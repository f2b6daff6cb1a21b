"""--forward select: the relay fills each downlink with what its receiver lacks (gleam_host.forward), sans-IO."""

from __future__ import annotations

import dataclasses
from collections import deque
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gleam_host import forward as fwd
from gleam_host.relay import Relay, RelayConfig
from protocol import (
    DENSE_ENCODING,
    SAMPLE_ENCODING,
    SAMPLE_ENCODINGS,
    Hello,
    SampleList,
    decode_block,
    decode_message,
    encode_block,
    encode_gain_report,
    encode_message,
    encode_solid_angle_runs,
    solid_angles_from_runs,
)
from protocol.healpix import directions_to_pixels

T0 = 1_800_000_000.0
TARGET = "rig-1"


def _hemisphere(n: int, axis, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.where((d @ a)[:, None] < 0, -d, d)


def _list(
    node, seq, directions, radiance=None, *, encoding=DENSE_ENCODING, max_age_ms=1000, runs=True, report=False
) -> SampleList:
    n = len(directions)
    rad = np.full((n, 3), 0.5) if radiance is None else radiance
    counts = [n // 4, n - n // 4]  # a bright run of weight 1 and a spread one of weight 5
    block, order = encode_block(directions, rad, encoding=encoding, segments=counts)
    kw = {}
    if runs:
        kw["solid_angle_runs"] = encode_solid_angle_runs(counts, [1e-4, 2e-4], [1.0, 5.0])
    if report:
        kw.update(gain_peers=("zz",), gain_report=encode_gain_report([[0.1, 0.0, -0.1]], [[0.01, 0.01, 0.01]]))
    return SampleList(
        node_id=node,
        target_id=TARGET,
        sequence=seq,
        capture_time_ms=int(T0 * 1000) + seq,
        max_age_ms=max_age_ms,
        viewpoint=(0.3, 0.0, 0.2),
        view_direction=(-1.0, 0.0, 0.0),
        encoding=encoding,
        count=n,
        block=block,
        **kw,
    )


def _relay(*nodes, downlink=0.0, decodes=None, forward="select"):
    relay = Relay(RelayConfig(downlink_bytes_per_s=downlink, forward=forward), host_epoch="e", now_s=T0)
    for n in nodes:
        takes = SAMPLE_ENCODINGS if decodes is None or n not in decodes else decodes[n]
        relay.receive(n.encode(), encode_message(Hello(node_id=n, target_id=TARGET, decodes=takes)), T0)
    _flush(relay, T0)
    return relay


def _flush(relay, now_s):
    out = {}
    for item in relay.pop_outgoing(now_s):
        relay.sent(item, now_s)
        out.setdefault(item.routing_id.decode(), []).append(item)
    return out


def _lists(items):
    return [m for m in (decode_message(i.frames) for i in items) if isinstance(m, SampleList)]


# --- the pure parts -------------------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.tuples(st.integers(0, 300), st.integers(0, 3)), min_size=1, max_size=5),
    st.floats(0, 20_000),
    st.integers(0, 2**32 - 1),
)
def test_choose_keeps_the_budget_and_takes_the_classes_in_order(shape, budget, seed):
    rng = np.random.default_rng(seed)
    classes = [rng.integers(0, 4, n).astype(np.int8) for n, _ in shape]
    firsts = [rng.random(n) < 0.3 for n, _ in shape]
    bps = [4.0 + k for _, k in shape]
    overhead = [300.0 + 10 * k for _, k in shape]
    picks = fwd.choose(classes, firsts, bps, overhead, budget, np.random.default_rng(seed), min_samples=8)
    spent = sum(len(p) * b + (o if len(p) else 0) for p, b, o in zip(picks, bps, overhead))
    assert spent <= budget + 1e-6
    worst_taken = max((int(c[p].max()) for c, p in zip(classes, picks) if len(p)), default=-1)
    for c, p in zip(classes, picks):
        assert np.all(np.diff(p) > 0) and (len(p) == 0 or (p[0] >= 0 and p[-1] < len(c)))
        if len(p):  # a list that sends leaves nothing of a better class than the worst sent anywhere
            left = np.setdiff1d(np.arange(len(c)), p)
            assert not np.any(c[left] < worst_taken) or worst_taken == int(c[p].max())
    everything = fwd.choose(classes, firsts, bps, overhead, math.inf, np.random.default_rng(0))
    assert all(len(p) == len(c) for p, c in zip(everything, classes))


def test_classes_own_view_lacking_changed_and_rest():
    north = _hemisphere(400, (0, 0, 1), 1)
    wl_own = fwd.window_list(_list("b", 1, north), (), 0, T0)
    receiver, sender = fwd.ReceiverCells(), fwd.SenderCells()
    receiver.saw_own(wl_own, T0)
    everywhere = np.concatenate([north, -north])
    wl = fwd.window_list(_list("a", 1, everywhere), (), 0, T0)
    sender.update(wl, T0)
    cl = fwd.classify(wl, sender, receiver, T0 + 0.1)
    own_cells = np.isin(wl.cells, wl_own.cells)
    assert np.all(cl[own_cells] == fwd.OWN) and np.all(cl[~own_cells] == fwd.LACKING)
    receiver.got(wl.cells[~own_cells], T0 + 0.1, T0 + 1.0)
    assert np.all(fwd.classify(wl, sender, receiver, T0 + 0.2)[~own_cells] == fwd.REST)
    # The sender's light changes by 3 stops in a patch of the south: those cells are changes for
    # its next list, not for the list from before, and small changes are none.
    rad = np.full((len(everywhere), 3), 0.5)
    patch = everywhere @ np.array([0, 0, -1.0]) > 0.9
    rad[patch] = 4.0
    rad[~patch] *= 1.3  # 0.4 stop: noise, not a change
    wl2 = fwd.window_list(_list("a", 2, everywhere, rad), (), 0, T0 + 0.3)
    patch = wl2.block.samples()[0] @ np.array([0, 0, -1.0]) > 0.9  # in block order
    assert np.array_equal(wl2.cells, wl.cells)  # the same directions, sorted the same way
    # every cell the patch fills changes; cells it only shares with the unchanged rest may too
    changed = sender.update(wl2, T0 + 0.3)
    pure = np.setdiff1d(wl2.cells[patch], wl2.cells[~patch])
    assert pure.size <= changed <= np.unique(wl2.cells[patch]).size
    cl2 = fwd.classify(wl2, sender, receiver, T0 + 0.35)
    assert np.all(cl2[np.isin(wl2.cells, pure)] == fwd.CHANGED)
    assert not np.any(cl2[~np.isin(wl2.cells, wl2.cells[patch])] == fwd.CHANGED)
    assert not np.any(fwd.classify(wl, sender, receiver, T0 + 0.35) == fwd.CHANGED)
    # A change in the receiver's own view is a change too (before the rest; unchanged own cells stay last).
    north_patch = wl2.block.samples()[0] @ np.array([0, 0, 1.0]) > 0.9
    sender.changed_at[np.unique(wl2.cells[north_patch])] = T0 + 0.3
    cl3 = fwd.classify(wl2, sender, receiver, T0 + 0.35)
    assert np.all(cl3[north_patch] == fwd.CHANGED)
    assert np.all(cl3[own_cells & ~np.isin(wl2.cells, wl2.cells[north_patch])] == fwd.OWN)


@pytest.mark.parametrize("encoding", [DENSE_ENCODING, SAMPLE_ENCODING])
def test_a_forwarded_part_keeps_the_header_runs_and_report(encoding):
    d = _hemisphere(200, (1, 0, 0), 3)
    rad = np.exp(np.random.default_rng(3).normal(size=(200, 3)))
    msg = _list("a", 7, d, rad, encoding=encoding, report=True)
    frames = encode_message(msg)
    wl = fwd.window_list(decode_message(frames), frames, 0, T0)
    assert fwd.forwarded_frames(wl, np.arange(200), encoding) is wl.frames  # all of it: as received
    idx = np.array([3, 10, 49, 50, 51, 120, 199])  # across both runs
    for out_encoding in (DENSE_ENCODING, SAMPLE_ENCODING):
        sub = decode_message(fwd.forwarded_frames(wl, idx, out_encoding))
        assert (sub.node_id, sub.sequence, sub.capture_time_ms, sub.viewpoint) == (
            "a",
            7,
            msg.capture_time_ms,
            msg.viewpoint,
        )
        assert sub.gain_peers == msg.gain_peers and sub.gain_report == msg.gain_report
        assert sub.count == len(idx) and sub.encoding == out_encoding
        sr, w = solid_angles_from_runs(sub.solid_angle_runs, sub.count)
        full_sr, full_w = solid_angles_from_runs(msg.solid_angle_runs, msg.count)
        np.testing.assert_array_equal(sr, full_sr[idx])
        np.testing.assert_array_equal(w, full_w[idx])
        got_d, got_rad = decode_block(sub.block, sub.count, sub.encoding)
        all_d, all_rad = decode_block(msg.block, msg.count, msg.encoding)
        np.testing.assert_allclose(got_d, all_d[idx], atol=2e-3)
        # re-quantised: intensity within 1.1 %, each channel's share of it within 1/510
        assert np.all(np.abs(got_rad - all_rad[idx]).max(axis=1) <= 0.015 * all_rad[idx].sum(axis=1))
        if out_encoding == encoding:  # no re-quantising in its own encoding
            np.testing.assert_array_equal(got_d, all_d[idx])
            np.testing.assert_array_equal(got_rad, all_rad[idx])


# --- the relay in select mode ------------------------------------------------------------------------


def test_without_a_downlink_cap_every_list_goes_whole_to_every_other_node():
    relay = _relay("a", "b", "c")
    msg = _list("a", 1, _hemisphere(300, (1, 0, 0), 0))
    frames = encode_message(msg)
    relay.receive(b"a", frames, T0)
    out = _flush(relay, T0)
    assert sorted(out) == ["b", "c"]
    for node in ("b", "c"):
        (item,) = out[node]
        assert list(item.frames) == list(frames)  # zero-copy: the frames as received
    assert _flush(relay, T0 + 1.0).get("b") is None  # once each


def test_a_tight_downlink_carries_the_receivers_missing_directions_first():
    relay = _relay("a", "b", downlink=8_000.0)
    # b's own lists cover the north; a's list covers the whole sphere, more than the budget holds.
    relay.receive(b"b", encode_message(_list("b", 1, _hemisphere(8000, (0, 0, 1), 1))), T0)
    everywhere = np.concatenate([_hemisphere(2000, (0, 0, 1), 2), _hemisphere(2000, (0, 0, -1), 3)])
    relay.receive(b"a", encode_message(_list("a", 1, everywhere)), T0)
    got = []
    for k in range(1, 6):
        got += _lists(_flush(relay, T0 + 0.25 * k).get("b", []))
    assert got and all(m.node_id == "a" and m.sequence == 1 for m in got)
    d = np.concatenate([decode_block(m.block, m.count, m.encoding)[0] for m in got])
    south = float(np.mean(d[:, 2] < 0))
    assert south > 0.9 and len(d) < len(everywhere)
    stats = relay.stats(T0 + 2)["nodes"]["b"]
    assert stats["samples_out"]["lacking"] >= 0.9 * len(d) and stats["bytes_out"] <= 8_000 * 2.5


def test_a_change_at_the_sender_goes_before_the_rest():
    relay = _relay("a", "b", downlink=12_000.0)  # about a third of what a sends
    d = _hemisphere(1500, (1, 0, 0), 4)
    rad = np.full((len(d), 3), 0.5)
    t = T0
    for seq in range(1, 16):  # steady: b holds a recent sample of (nearly) every cell a sees
        relay.receive(b"a", encode_message(_list("a", seq, d, rad, max_age_ms=1000)), t)
        _flush(relay, t)
        t += 0.2
        _flush(relay, t - 0.1)
    lamp = d @ np.array([1.0, 0.0, 0.0]) > 0.97
    rad = rad.copy()
    rad[lamp] = 0.02  # the lamp goes out: 4.6 stops
    relay.receive(b"a", encode_message(_list("a", 99, d, rad, max_age_ms=1000)), t)
    got = [m for m in _lists(_flush(relay, t).get("b", []) + _flush(relay, t + 0.2).get("b", [])) if m.sequence == 99]
    assert got, "the list with the change was not forwarded"
    dd, rr = decode_block(got[0].block, got[0].count, got[0].encoding)
    out = np.flatnonzero(dd @ np.array([1.0, 0.0, 0.0]) > 0.975)
    assert len(out) >= 0.8 * np.count_nonzero(d @ np.array([1.0, 0.0, 0.0]) > 0.98)
    assert got[0].count < len(d) and np.all(rr[out].sum(axis=1) < 0.1)


def test_a_node_of_an_older_version_gets_lists_it_decodes():
    for forward in ("select", "all"):
        relay = _relay("a", "old", decodes={"old": (SAMPLE_ENCODING,)}, forward=forward)
        msg = _list("a", 1, _hemisphere(100, (1, 0, 0), 5))
        relay.receive(b"a", encode_message(msg), T0)
        (sub,) = _lists(_flush(relay, T0)["old"])
        assert sub.encoding == SAMPLE_ENCODING and sub.count == 100 and sub.solid_angle_runs == msg.solid_angle_runs
        np.testing.assert_allclose(
            decode_block(sub.block, 100, SAMPLE_ENCODING)[0], decode_block(msg.block, 100, DENSE_ENCODING)[0], atol=1e-4
        )
        assert relay.stats(T0)["nodes"]["old"]["lists_transcoded_for_node"] == (1 if forward == "all" else 0)


def test_the_window_is_bounded_and_a_leaver_takes_its_lists_with_it():
    relay = _relay("a", "b", downlink=1.0)  # b's downlink all but shut: lists pile up in the window
    for seq in range(20):
        relay.receive(b"a", encode_message(_list("a", seq, _hemisphere(50, (1, 0, 0), seq))), T0)
    assert len(relay._window[TARGET]["a"]) == fwd.WINDOW_LISTS
    assert relay.stats(T0)["nodes"]["b"]["lists_superseded_for_node"] == 20 - fwd.WINDOW_LISTS
    relay.receive(b"a", encode_message(Hello(node_id="a", target_id="elsewhere")), T0)
    assert TARGET not in relay._window or "a" not in relay._window[TARGET]


def test_cells_match_the_healpix_pixels_of_the_samples():
    d = _hemisphere(500, (0, 1, 0), 6)
    wl = fwd.window_list(_list("a", 1, d, encoding=SAMPLE_ENCODING), (), 0, T0)
    dec = decode_block(_list("a", 1, d, encoding=SAMPLE_ENCODING).block, 500, SAMPLE_ENCODING)[0]
    np.testing.assert_array_equal(wl.cells, directions_to_pixels(dec, fwd.CELL_ORDER))


def test_a_forwarded_part_recounts_the_clipped_tail():
    # The last 50 samples (the second run) are clipped: a part keeps as clipped exactly those it carries.
    d = _hemisphere(200, (0, 1, 0), 4)
    rad = np.exp(np.random.default_rng(4).normal(size=(200, 3)))
    block, _ = encode_block(d, rad, encoding=DENSE_ENCODING, segments=[150, 50])
    msg = SampleList(
        node_id="a",
        target_id=TARGET,
        sequence=3,
        capture_time_ms=int(T0 * 1000),
        max_age_ms=1000,
        viewpoint=(0.3, 0.0, 0.2),
        view_direction=(-1.0, 0.0, 0.0),
        encoding=DENSE_ENCODING,
        count=200,
        block=block,
        solid_angle_runs=encode_solid_angle_runs([150, 50], [1e-4, 2e-4], [1.0, 1.0]),
        clipped_count=50,
    )
    frames = encode_message(msg)
    wl = fwd.window_list(decode_message(frames), frames, 0, T0)
    _, all_rad = decode_block(msg.block, msg.count, msg.encoding)
    for idx, clipped in ((np.array([0, 5, 149, 150, 160, 199]), 3), (np.arange(0, 150, 2), 0)):
        for out_encoding in (DENSE_ENCODING, SAMPLE_ENCODING):
            sub = decode_message(fwd.forwarded_frames(wl, idx, out_encoding))
            assert sub.clipped_count == clipped
            got_d, got_rad = decode_block(sub.block, sub.count, sub.encoding)
            # the clipped ones are still the list's last: the brightest stays the tail's brightest
            if clipped:
                np.testing.assert_allclose(got_rad[-clipped:], all_rad[idx[-clipped:]], rtol=0.02)


def test_an_unchecked_part_is_the_list_the_checks_would_build():
    msg = _list("a", 9, _hemisphere(300, (0, 0, 1), 5), report=True)
    values = {f.name: getattr(msg, f.name) for f in dataclasses.fields(SampleList)}
    assert SampleList.unchecked(**values) == msg == SampleList(**values)


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.tuples(st.floats(0.0, 0.3), st.integers(1, 30000)), min_size=1, max_size=60),
    st.floats(1000.0, 100000.0),
)
def test_the_cap_window_holds_no_window_over_the_rate_and_its_wait_is_exact(steps, rate):
    sends: deque = deque()
    log, t = [], 0.0
    for gap, nbytes in steps:
        t += gap
        wait = fwd.window_wait_s(sends, nbytes, t, rate)
        if nbytes <= rate * fwd.CAP_WINDOW_S:
            assert fwd.window_room_bytes(deque(sends), t + wait, rate) >= nbytes - 1e-6
            if wait > 1e-9:
                assert fwd.window_room_bytes(deque(sends), t + 0.999 * wait, rate) < nbytes
        if nbytes <= fwd.window_room_bytes(sends, t, rate):
            sends.append((t, nbytes))
            log.append((t, nbytes))
    for end, _ in log:  # every window [end - W, end] of the sends, closed at both ends
        assert sum(n for s, n in log if end - fwd.CAP_WINDOW_S <= s <= end) <= rate * fwd.CAP_WINDOW_S + 1e-6


def test_a_change_does_not_wait_out_the_receivers_turn_interval():
    relay = _relay("a", "b", downlink=64_000.0)
    d = _hemisphere(800, (1, 0, 0), 5)
    rad = np.full((len(d), 3), 0.5)
    t = T0
    for seq in range(1, 6):
        relay.receive(b"a", encode_message(_list("a", seq, d, rad)), t)
        _flush(relay, t)  # b's turn
        t += 0.2
    t -= 0.2 - 0.05  # 50 ms after b's last turn, within its interval
    relay.receive(b"a", encode_message(_list("a", 6, d, rad)), t)
    assert not _lists(_flush(relay, t).get("b", []))  # no change: it waits for b's next turn
    rad = rad.copy()
    rad[d @ np.array([1.0, 0.0, 0.0]) > 0.9] = 8.0  # a lamp comes on: 4 stops in a few cells
    relay.receive(b"a", encode_message(_list("a", 7, d, rad)), t + 0.01)
    got = _lists(_flush(relay, t + 0.01).get("b", []))
    assert [m.sequence for m in got if m.sequence == 7] == [7]
