"""Bandwidth, two ways: the in-process token bucket on a real 10 s run through HostLink, and a
network namespace whose loopback is shaped by `tc tbf` with host and nodes running inside it.
"""

from __future__ import annotations

import asyncio
import os
import re
import secrets
import shutil
import subprocess
import time

import pytest

from gleam_node.transport import HostLink
from protocol import SampleList
from relay_peer import expected_block  # tests/integration is on sys.path (rootdir-less test dirs)

TARGET = "rig-1"


def test_hostlink_uplink_cap_holds_64kBps_within_5_percent_over_10_s(procs):
    cap_bytes_per_s = 64_000.0
    window_s = 10.0
    host, endpoint = procs.host()
    rx, rx_out = procs.peer("rx", endpoint, "--rate-lists-per-s", "0")
    procs.wait_peer(rx_out, lambda r: r["joined"], 15.0, "rx to join", rx)

    async def run() -> tuple[HostLink, int]:
        link = HostLink(
            endpoint=endpoint,
            node_id="tx",
            target_id=TARGET,
            max_age_ms=5000,
            uplink_bytes_per_s=cap_bytes_per_s,
            send_queue_max_lists=4,
        )
        run_task = asyncio.create_task(link.run())
        stop = asyncio.Event()

        async def publish() -> None:
            # 1000-sample lists (8 kB) at 16/s: twice the cap, so the bucket is what limits.
            seq = 0
            while not stop.is_set():
                link.publish(
                    SampleList(
                        node_id="tx",
                        target_id=TARGET,
                        sequence=seq,
                        capture_time_ms=int(time.time() * 1000),
                        max_age_ms=5000,
                        viewpoint=(0.0, 0.3, 0.5),
                        view_direction=(0.0, 0.0, -1.0),
                        count=1000,
                        block=expected_block("tx", seq, 1000),
                    )
                )
                seq += 1
                try:
                    await asyncio.wait_for(stop.wait(), 1.0 / 16.0)
                except TimeoutError:
                    pass

        pub_task = asyncio.create_task(publish())
        deadline = time.monotonic() + 15.0
        while link.stats.first_send_s is None:
            assert time.monotonic() < deadline, "tx never joined and sent"
            await asyncio.sleep(0.01)
        # The measurement window itself: everything handed to the socket in [first send, +10 s].
        await asyncio.sleep(link.stats.first_send_s + window_s - time.time())
        sent_in_window = link.stats.bytes_sent + link.stats.control_bytes_sent
        stop.set()
        await pub_task
        await link.close()
        await run_task
        return link, sent_in_window

    link, sent_in_window = asyncio.run(run())
    achieved = sent_in_window / window_s
    assert 0.95 * cap_bytes_per_s <= achieved <= 1.05 * cap_bytes_per_s, achieved
    st = link.stats
    assert st.dropped_for_bandwidth > 0  # offered twice the cap: the oldest lists had to go
    assert st.lists_published == (
        st.lists_sent + st.dropped_for_bandwidth + st.dropped_stale + st.dropped_while_away + link.send_queue_length
    )
    rx.stop()
    host.stop()
    stats = host.last_json_line()
    # The host received exactly what the link says it sent.
    assert stats["nodes"]["tx"]["lists_in"] == st.lists_sent
    assert stats["nodes"]["tx"]["bytes_in"] == st.bytes_sent
    rec = procs.read_json(rx_out)
    assert rec["corrupt"] == 0 and rec["received"]["tx"]["count"] >= st.lists_sent - 5


# --- network namespace with a tc tbf shaped loopback ----------------------------------------------

SHAPED_RATE = "512kbit"
SHAPED_RATE_BYTES_PER_S = 64_000.0


def _run(*argv: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(argv, capture_output=True, text=True, timeout=20, check=check)


@pytest.fixture
def shaped_netns():
    """A fresh network namespace whose `lo` is shaped to 512 kbit/s by tbf; always deleted."""
    if os.geteuid() != 0:
        pytest.skip("netns tier needs root (creates a network namespace and a tc qdisc)")
    missing = [tool for tool in ("ip", "tc") if shutil.which(tool) is None]
    if missing:
        pytest.skip(f"netns tier needs {' and '.join(missing)} (iproute2)")
    name = f"gleam-test-{os.getpid()}-{secrets.token_hex(3)}"
    created = _run("ip", "netns", "add", name, check=False)
    if created.returncode != 0:
        pytest.skip(f"cannot create a network namespace: {created.stderr.strip()}")
    try:
        # MTU 1500: on lo's default 64 KiB MTU, TCP sends packets larger than tbf's burst, which tbf
        # can never pass (it drops them), so the link would stall instead of being shaped.
        _run("ip", "netns", "exec", name, "ip", "link", "set", "lo", "up", "mtu", "1500")
        shaped = _run(
            "ip", "netns", "exec", name, "tc", "qdisc", "add", "dev", "lo", "root",
            "tbf", "rate", SHAPED_RATE, "burst", "16kb", "latency", "50ms", check=False,
        )  # fmt: skip
        if shaped.returncode != 0:
            pytest.skip(f"tc tbf is not available here: {shaped.stderr.strip()}")
        yield name
    finally:
        _run("ip", "netns", "del", name, check=False)


def _qdisc_sent_bytes(ns: str) -> int:
    out = _run("ip", "netns", "exec", ns, "tc", "-s", "qdisc", "show", "dev", "lo").stdout
    match = re.search(r"Sent (\d+) bytes", out)
    assert match, out
    return int(match.group(1))


@pytest.mark.netns
def test_relay_delivers_within_a_tbf_shaped_link_in_a_network_namespace(shaped_netns, procs):
    ns = shaped_netns
    inside = ("ip", "netns", "exec", ns)
    # Every relayed byte crosses the shaped lo twice (tx → host → rx), so the nodes' uplink and the
    # host's downlink are capped at 24 kB/s each, under half the link, as a deployment would.
    # --forward all: whole lists, so rx can check every block byte for byte (select would send the
    # parts of them that fit the 24 kB/s downlink)
    host, endpoint = procs.host("--downlink-bandwidth", "24kB/s", "--forward", "all", prefix=inside)
    assert endpoint.startswith("tcp://127.0.0.1:")
    rx, rx_out = procs.peer("rx", endpoint, "--rate-lists-per-s", "0", prefix=inside)
    procs.wait_peer(rx_out, lambda r: r["joined"], 15.0, "rx to join inside the namespace", rx)
    n_lists = 72
    tx, tx_out = procs.peer(
        "tx", endpoint,
        "--rate-lists-per-s", "12", "--samples", "1000", "--publish-count", str(n_lists),
        "--uplink-bandwidth", "24kB/s", "--max-age-ms", "3000",
        prefix=inside,
    )  # fmt: skip
    sent_before = _qdisc_sent_bytes(ns)

    def accounted():
        t, r = procs.read_json(tx_out), procs.read_json(rx_out)
        if t is None or r is None or t["published"] < n_lists or t["send_queue_length"] > 0:
            return None
        # Everything tx sent reached rx or was dropped by the host for rx (reported to rx).
        done = r["received_total"] + r["link"]["host_dropped_lists_for_us"] == t["link"]["lists_sent"]
        return (t, r) if done else None

    t, r = procs.wait_for(accounted, 30.0, "all lists delivered or accounted as dropped")
    shaped_bytes = _qdisc_sent_bytes(ns) - sent_before
    log = r["receive_log"]
    assert len(log) >= 5, log
    duration_s = log[-1][0] - log[0][0]
    per_list_bytes = r["link"]["bytes_received"] / r["received_total"]
    # Bytes delivered after the first list, over the time they took.
    throughput = per_list_bytes * (len(log) - 1) / duration_s
    assert 0.0 < throughput <= 1.1 * SHAPED_RATE_BYTES_PER_S, throughput
    # The payload really crossed the shaper (twice: uplink and downlink).
    assert shaped_bytes >= t["link"]["bytes_sent"] + r["link"]["bytes_received"]
    assert r["corrupt"] == 0 and set(r["received"]) == {"tx"}
    tl = t["link"]
    assert (
        t["published"]
        == tl["lists_sent"] + tl["dropped_for_bandwidth"] + tl["dropped_stale"] + tl["dropped_while_away"]
    )
    assert tl["dropped_for_bandwidth"] > 0  # 12 lists/s offered, ~3/s fit
    # Nobody timed out on the congested link: no re-joins, no PeerLeft.
    assert tl["rejoins"] == 0 and r["link"]["rejoins"] == 0
    assert not [e for e in r["events"] if e["type"] == "peer_left"]
    tx.stop()
    rx.stop()
    host.stop()
    stats = host.last_json_line()
    assert stats["nodes"]["tx"]["lists_in"] == tl["lists_sent"]
    node_rx = stats["nodes"]["rx"]
    assert (
        node_rx["lists_out"] + node_rx["dropped_lists_for_node"] + node_rx["stale_lists_for_node"] == tl["lists_sent"]
    )
