"""One colour reference for the room: the gain graph every node solves (mapping.gains)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gleam_node.mapping.gains import GainReport, PeerGains, solve_room_gains
from gleam_node.mapping.store import SampleStore

TRUE_LOG = {"a": [0.0, 0.0, 0.0], "b": [-0.5, -0.2, 0.3], "c": [0.4, 0.1, -0.3], "d": [0.1, 0.6, -0.6]}


def _report(reporter, peers, sigma=0.01, noise=0.0, rng=None):
    """What ``reporter`` would estimate of ``peers``: ln(g_reporter / g_peer) (+ noise)."""
    lg = np.array([np.subtract(TRUE_LOG[reporter], TRUE_LOG[p]) for p in peers], float).reshape(-1, 3)
    if noise:
        lg = lg + rng.normal(0, noise, lg.shape)
    return GainReport(tuple(peers), lg, np.full(lg.shape, sigma))


def _relative(solution, nodes):
    """True log gains minus their mean over ``nodes`` (what the room's reference makes of them)."""
    true = np.array([TRUE_LOG[n] for n in nodes])
    return dict(zip(nodes, true - true.mean(axis=0)))


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(st.sampled_from("abcd"), st.sampled_from("abcd")), min_size=1, max_size=8))
def test_noise_free_reports_give_the_true_gains_relative_to_each_groups_mean(pairs):
    reports: dict[str, list[str]] = {}
    for r, p in pairs:
        if r != p and p not in reports.setdefault(r, []):
            reports[r].append(p)
    sol = solve_room_gains({r: _report(r, ps) for r, ps in reports.items() if ps})
    for g in set(sol.group.values()):
        members = sorted(n for n, k in sol.group.items() if k == g)
        want = _relative(sol, members)
        for n in members:
            np.testing.assert_allclose(sol.log_gain[n], want[n], atol=1e-9)
        np.testing.assert_allclose(np.mean([sol.log_gain[n] for n in members], axis=0), 0.0, atol=1e-12)


def test_the_solution_is_the_same_whatever_order_the_reports_came_in_and_a_chain_suffices():
    """Every node solves the same problem: a chain a-b, b-c, c-d relates a and d, which share no
    directions, and the answer does not depend on who holds which report first."""
    rng = np.random.default_rng(0)
    reports = {
        "a": _report("a", ["b"], noise=0.005, rng=rng),
        "b": _report("b", ["c"], noise=0.005, rng=rng),
        "c": _report("c", ["d", "b"], noise=0.005, rng=rng),
    }
    solutions = [solve_room_gains(dict(order)) for order in itertools.permutations(reports.items())]
    for s in solutions[1:]:
        for n in "abcd":
            np.testing.assert_array_equal(s.log_gain[n], solutions[0].log_gain[n])
    want = _relative(solutions[0], list("abcd"))
    for n in "abcd":
        np.testing.assert_allclose(solutions[0].log_gain[n], want[n], atol=0.02)
    # a's factor for d's samples is g_a / g_d, through b and c.
    np.testing.assert_allclose(
        np.log(solutions[0].factor("d", "a")), np.subtract(TRUE_LOG["a"], TRUE_LOG["d"]), atol=0.03
    )


def test_reports_weigh_by_their_uncertainty_and_dead_nodes_drop_out():
    good = _report("a", ["b"], sigma=0.002)
    bad = GainReport(("a",), np.full((1, 3), 0.9), np.full((1, 3), 0.2))  # b's poor estimate of a
    sol = solve_room_gains({"a": good, "b": bad})
    np.testing.assert_allclose(sol.log_gain["a"] - sol.log_gain["b"], good.log_gain[0], atol=0.01)
    # Only live nodes' pairs count: without b, a is alone (its own reference) and b unknown.
    sol = solve_room_gains({"a": good, "b": bad}, nodes={"a"}, cameras={"a"})
    assert sol.factor("b") is None and np.all(sol.log_gain["a"] == 0.0)


def _views(rng, gains: dict[str, tuple], n=6000):
    """Each node's samples of one smooth environment: random directions, radiance x its gain."""
    out = {}
    for node, g in gains.items():
        d = rng.normal(size=(n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        out[node] = (d.astype(np.float32), ((0.2 + np.abs(d)) * np.float32(g)).astype(np.float32))
    return out


def _exchange(gains: dict[str, PeerGains], views: dict, present: set[str], sequence: int) -> dict[str, np.ndarray]:
    """One round: every node composes its store (own view, if it has one, plus the others'), then
    publishes its report, which every other node records. Returns each node's corrected radiance."""
    out = {}
    for node, pg in gains.items():
        store = SampleStore()
        for other, (d, rad) in views.items():
            if other in present:
                store.add(other, sequence, 0.0, np.zeros(3), d, rad)
        out[node] = (store.select(0.0, 10**6, 1000), pg.correct(store.select(0.0, 10**6, 1000), present=present))
    for node, pg in gains.items():
        rep = pg.report()
        for other, opg in gains.items():
            if other != node:
                opg.record_report(node, sequence, rep.peers, rep.log_gain, rep.sigma_log)
    return out


def _per_node(selection, radiance):
    out, start = {}, 0
    for node in sorted(selection.per_node_samples):
        k = selection.per_node_samples[node]
        out[node] = radiance[start : start + k]
        start += k
    return out


def test_three_nodes_converge_on_one_solution_and_a_node_without_a_view_adopts_it():
    rng = np.random.default_rng(1)
    cams = {"n0": (1.0, 1.0, 1.0), "n1": (0.6, 0.8, 1.3), "n2": (1.5, 1.1, 0.75)}
    views = _views(rng, cams)
    gains = {n: PeerGains(n) for n in [*cams, "blind"]}
    present = set(cams) | {"blind"}
    for seq in range(1, 6):
        rounds = _exchange(gains, views, present, seq)
    solutions = {n: pg.room(present, cameras=cams) for n, pg in gains.items()}
    for _n, sol in solutions.items():  # every node, the blind one too, holds the same solution
        for cam in cams:
            np.testing.assert_allclose(sol.log_gain[cam], solutions["n0"].log_gain[cam], atol=2e-3)
    geomean = np.exp(np.mean(np.log(list(cams.values())), axis=0))
    for cam, g in cams.items():  # ... and it is the truth relative to the cameras' geometric mean
        np.testing.assert_allclose(np.exp(solutions["n0"].log_gain[cam]), np.asarray(g) / geomean, rtol=0.01)
    # The blind node maps on the room's reference: every peer's samples there, so they agree.
    assert gains["blind"].reference == "room" and gains["n0"].reference == "own camera"
    sel, rad = rounds["blind"]
    scaled = _per_node(sel, rad)
    truth = _per_node(sel, sel.radiance)
    for cam, g in cams.items():
        np.testing.assert_allclose(scaled[cam], truth[cam] / np.float32(g) * geomean.astype(np.float32), rtol=0.02)
    assert {v["state"] for v in gains["blind"].to_dict().values()} == {"room"}
    # A node with a view keeps its own camera's scale: n1's samples at n0's gain.
    sel, rad = rounds["n0"]
    np.testing.assert_allclose(
        _per_node(sel, rad)["n1"], _per_node(sel, sel.radiance)["n1"] / np.float32(cams["n1"]), rtol=0.02
    )


def test_a_node_leaving_moves_the_reference_to_the_others_and_one_that_returns_is_estimated_afresh():
    rng = np.random.default_rng(2)
    cams = {"n0": (1.0, 1.0, 1.0), "n1": (0.5, 0.5, 0.5), "n2": (2.0, 2.0, 2.0)}
    views = _views(rng, cams)
    gains = {n: PeerGains(n) for n in [*cams, "blind"]}
    present = set(cams) | {"blind"}
    for seq in range(1, 4):
        _exchange(gains, views, present, seq)
    np.testing.assert_allclose(np.exp(gains["blind"].room(present, cameras=cams).log_gain["n0"]), 1.0, rtol=0.01)
    # n2 leaves: its reports and its pairs go; the room's reference is now n0 and n1's mean.
    present -= {"n2"}
    views_left = {k: v for k, v in views.items() if k != "n2"}
    for seq in range(4, 6):
        _exchange({k: v for k, v in gains.items() if k != "n2"}, views_left, present, seq)
    sol = gains["blind"].room(present, cameras=set(views_left))
    assert "n2" not in sol.log_gain
    np.testing.assert_allclose(np.exp(sol.log_gain["n0"]), np.sqrt(1.0 / 0.5), rtol=0.01)
    assert "n2" not in gains["n0"].to_dict()
    # It comes back (restarted: a fresh node) with another camera, 4x brighter: the others estimate
    # it afresh, not from its old gain.
    views["n2"] = (views["n2"][0], views["n2"][1] * np.float32(4.0))
    gains["n2"] = PeerGains("n2")
    present |= {"n2"}
    for seq in range(6, 9):
        _exchange(gains, views, present, seq)
    np.testing.assert_allclose(gains["n0"].gain_of("n2"), 1.0 / 8.0, rtol=0.02)


def test_record_report_keeps_the_newest_list_and_ignores_its_own():
    pg = PeerGains("me")
    pg.record_report("p", 5, ("me",), np.full((1, 3), 0.5), np.full((1, 3), 0.01))
    pg.record_report("p", 4, ("me",), np.full((1, 3), 9.0), np.full((1, 3), 0.01))  # older list: ignored
    pg.record_report("me", 9, ("p",), np.full((1, 3), 9.0), np.full((1, 3), 0.01))
    sol = pg.room({"me", "p"})
    np.testing.assert_allclose(sol.log_gain["p"] - sol.log_gain["me"], 0.5, atol=1e-9)


@pytest.mark.parametrize("sigma", [1e-9, 0.001])
def test_sigma_floor_keeps_overconfident_pairs_from_dominating(sigma):
    """Two reports of one pair that disagree: the floor (0.5 %) makes them count alike however
    small a sigma the estimates claim."""
    a = GainReport(("b",), np.full((1, 3), 0.10), np.full((1, 3), sigma))
    b = GainReport(("a",), np.full((1, 3), 0.00), np.full((1, 3), 0.004))
    sol = solve_room_gains({"a": a, "b": b})
    np.testing.assert_allclose(sol.log_gain["a"] - sol.log_gain["b"], 0.05, atol=1e-9)
