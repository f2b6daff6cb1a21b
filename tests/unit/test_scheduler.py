"""Scheduler math: S_bytes/U ≤ B on the uplink and (N−1)·S_bytes/U ≤ B on the downlink, for every
preset and 1–16 nodes, with the exact wire size of a list; AIMD backs off and probes back."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gleam_node.policy import PRESETS, get_policy
from gleam_node.scheduler import (
    LinkCaps,
    LinkObservation,
    Scheduler,
    budget_for,
    max_count_within,
    wire_size_function,
)
from protocol import BYTES_PER_SAMPLE, MAX_SAMPLES_PER_LIST, list_wire_bytes

NODE, TARGET = "node-with-a-longish-id.07", "gleam-target"
LIST_BYTES = wire_size_function(node_id=NODE, target_id=TARGET)

rates = st.floats(min_value=2_000.0, max_value=20_000_000.0, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(
    name=st.sampled_from(sorted(PRESETS)),
    nodes=st.integers(1, 16),
    uplink=rates,
    downlink=st.one_of(st.just(0.0), rates),
    headroom=st.floats(0.0, 0.5),
    scale=st.floats(0.05, 1.0),
)
def test_bound_holds_for_every_preset_and_1_to_16_nodes(name, nodes, uplink, downlink, headroom, scale):
    policy = get_policy(name)
    caps = LinkCaps(uplink_bytes_per_s=uplink, downlink_bytes_per_s=downlink, headroom=headroom)
    b = budget_for(policy, caps, nodes=nodes, list_bytes=LIST_BYTES, scale=scale, max_samples=MAX_SAMPLES_PER_LIST)
    u_s = policy.update_interval_s
    s = b.samples_per_list
    assert 0 <= s <= policy.samples_per_list
    if s == 0:
        assert LIST_BYTES(1) > b.budget_bytes  # nothing fits, so nothing is sent
        return
    wire = list_wire_bytes(s, node_id=NODE, target_id=TARGET, solid_angle_runs=min(s, 16))
    assert b.list_bytes == wire
    usable = scale * (1.0 - headroom)
    assert wire / u_s <= uplink * usable * (1 + 1e-12)
    if downlink > 0:
        assert (nodes - 1) * wire / u_s <= downlink * usable * (1 + 1e-12)
    # Maximal: one more sample would break a cap (or exceed the policy's own list).
    if s < policy.samples_per_list:
        more = list_wire_bytes(s + 1, node_id=NODE, target_id=TARGET, solid_angle_runs=min(s + 1, 16))
        assert more > b.budget_bytes


def test_table_6_1_at_64_kB_per_s():
    """The thesis's 64 kB/s: alone every preset sends its whole list; 3 nodes sharing a 64 kB/s
    downlink halve it, and 16 nodes cut it further (more peers, fewer samples each)."""
    caps = LinkCaps(uplink_bytes_per_s=64_000, downlink_bytes_per_s=64_000, headroom=0.1)
    for name, policy in PRESETS.items():
        per_n = [budget_for(policy, caps, nodes=n, list_bytes=LIST_BYTES).samples_per_list for n in range(1, 17)]
        assert per_n[0] == min(policy.samples_per_list, per_n[0])
        assert all(a >= b for a, b in zip(per_n, per_n[1:])), (name, per_n)  # non-increasing
        assert per_n[-1] < per_n[0], name
        full_rate = policy.samples_per_list * BYTES_PER_SAMPLE / policy.update_interval_s
        if full_rate < 0.9 * 64_000 * 0.95:
            assert per_n[0] == policy.samples_per_list, name
    b3 = budget_for(get_policy("coverage-4"), caps, nodes=3, list_bytes=LIST_BYTES)
    assert b3.limited_by == "downlink" and 600 < b3.samples_per_list < 800


def test_uncapped_sends_the_policy_list():
    b = budget_for(get_policy("resolution-1"), LinkCaps(), nodes=16, list_bytes=LIST_BYTES)
    assert b.samples_per_list == 4000 and b.limited_by == "policy" and math.isinf(b.budget_bytes)


@given(budget=st.floats(0, 1e6), step=st.integers(1, 20), overhead=st.integers(0, 500), upper=st.integers(0, 50_000))
def test_max_count_within_is_exact_for_step_functions(budget, step, overhead, upper):
    # msgpack-like size: a length prefix that grows at 256 and 65536 bytes.
    def size(n):
        body = n * step
        return overhead + body + (2 if body < 256 else 3 if body < 65536 else 5)

    s = max_count_within(budget, size, upper)
    assert 0 <= s <= upper
    if s:
        assert size(s) <= budget
    if s < upper:
        assert size(s + 1) > budget


def _scheduler(policy="coverage-4"):
    return Scheduler(
        policy=get_policy(policy),
        list_bytes=LIST_BYTES,
        caps=LinkCaps(uplink_bytes_per_s=64_000, downlink_bytes_per_s=64_000),
    )


def test_aimd_backs_off_on_drops_then_probes_back():
    sch = _scheduler()
    full = sch.update(0.0, LinkObservation(nodes=3)).samples_per_list
    d = sch.update(0.2, LinkObservation(nodes=3, dropped_for_bandwidth=1))
    assert d.congested and d.scale == pytest.approx(0.7) and d.samples_per_list < full
    # A second signal inside the hold-off does not cut again.
    d = sch.update(0.4, LinkObservation(nodes=3, dropped_for_bandwidth=2))
    assert d.scale == pytest.approx(0.7)
    d = sch.update(1.3, LinkObservation(nodes=3, dropped_for_bandwidth=2, host_dropped_for_us=3))
    assert d.scale == pytest.approx(0.49) and sch.decreases == 2
    t, scales = 1.3, []
    while t < 8.0:
        t += 0.2
        scales.append(sch.update(t, LinkObservation(nodes=3, dropped_for_bandwidth=2, host_dropped_for_us=3)).scale)
    assert all(a <= b for a, b in zip(scales, scales[1:]))  # additive increase, monotone
    assert scales[-1] == 1.0
    assert (
        sch.update(t + 0.2, LinkObservation(nodes=3, dropped_for_bandwidth=2, host_dropped_for_us=3)).samples_per_list
        == full
    )


@pytest.mark.parametrize(
    "obs",
    [
        LinkObservation(nodes=3, send_queue_lists=2),
        LinkObservation(nodes=3, send_latency_s=0.5),
    ],
)
def test_queue_growth_and_latency_are_congestion(obs):
    sch = _scheduler()
    sch.update(0.0, LinkObservation(nodes=3))
    d = sch.update(0.2, obs)
    assert d.congested and d.scale < 1.0


def test_scale_never_below_minimum():
    sch = _scheduler()
    for i in range(100):
        d = sch.update(float(i) * 2, LinkObservation(nodes=4, dropped_for_bandwidth=i))
    assert d.scale == pytest.approx(sch.min_scale)
    # 5 % of a 64 kB/s link shared by 3 peers does not even carry an empty list: send nothing.
    assert d.samples_per_list == 0 and d.budget.budget_bytes < LIST_BYTES(0)


def test_bad_caps_raise():
    with pytest.raises(ValueError, match="uplink_bytes_per_s"):
        LinkCaps(uplink_bytes_per_s=-1.0)
    with pytest.raises(ValueError, match="nodes=0"):
        budget_for(get_policy("coverage-4"), LinkCaps(), nodes=0, list_bytes=LIST_BYTES)


def test_an_uncapped_node_backs_off_when_the_host_drops_its_lists_over_budget():
    """--bandwidth 0: no cap to scale, so the host's report is the only signal; the list shrinks."""
    policy = get_policy("coverage-4")
    sch = Scheduler(policy=policy, list_bytes=LIST_BYTES, caps=LinkCaps())
    assert sch.update(0.0, LinkObservation(nodes=2)).samples_per_list == policy.samples_per_list
    d = sch.update(0.2, LinkObservation(nodes=2, host_dropped_from_us=4))
    assert d.congested and "over our budget" in d.reason
    assert d.samples_per_list == int(0.7 * policy.samples_per_list) and d.budget.limited_by == "backoff"
    d = sch.update(1.4, LinkObservation(nodes=2, host_dropped_from_us=9))
    assert d.samples_per_list == int(d.scale * policy.samples_per_list) and d.scale == pytest.approx(0.49)
    t = 1.4
    while t < 8.0:  # no more drops: probes back to the whole list
        t += 0.2
        d = sch.update(t, LinkObservation(nodes=2, host_dropped_from_us=9))
    assert d.samples_per_list == policy.samples_per_list and d.budget.limited_by == "policy"
