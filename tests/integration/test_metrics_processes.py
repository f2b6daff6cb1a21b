"""GET /metrics of a real gleam-host --serve and gleam-node run --serve, parsed with prometheus-client's
own parser: the counters move while a node and a relay peer share lists through the host."""

from __future__ import annotations

import json
import re
import socket
import urllib.request
from pathlib import Path

from prometheus_client.parser import text_string_to_metric_families

TARGET = "chrome-ball"
DOCS = Path(__file__).resolve().parents[2] / "docs"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _families(url: str) -> list | None:
    """The parsed metric families at `url`, or None while nothing answers."""
    try:
        with urllib.request.urlopen(url, timeout=2) as resp:
            assert resp.headers["Content-Type"].startswith("text/plain"), resp.headers["Content-Type"]
            text = resp.read().decode()
    except OSError:
        return None
    return list(text_string_to_metric_families(text))


def _scrape(url: str) -> dict[tuple[str, tuple], float] | None:
    """{(sample name, sorted labels): value}, or None while nothing answers."""
    families = _families(url)
    if families is None:
        return None
    return {(s.name, tuple(sorted(s.labels.items()))): s.value for family in families for s in family.samples}


def test_host_and_node_metrics_parse_and_move(procs, tmp_path):
    host_port, node_port = _free_port(), _free_port()
    host, endpoint = procs.host("--serve", f"127.0.0.1:{host_port}")
    host_url, node_url = f"http://127.0.0.1:{host_port}/metrics", f"http://127.0.0.1:{node_port}/metrics"
    node = procs.spawn(
        "node",
        [
            "-m",
            "gleam_node.cli",
            "run",
            "--camera",
            "synthetic:width=320,height=240",
            "--host",
            endpoint,
            "--node-id",
            "n1",
            "--serve",
            f"127.0.0.1:{node_port}",
            "--no-quality",
            "--seconds",
            "90",
        ],
    )
    peer, _ = procs.peer("p", endpoint, "--target", TARGET, "--rate-lists-per-s", "10", "--no-verify")
    n1, p = (("node", "n1"), ("target", TARGET)), (("node", "p"), ("target", TARGET))

    def host_ready(m):
        return (
            m
            and m.get(("gleam_host_joined_nodes", (("target", TARGET),))) == 2
            and m.get(("gleam_host_sent_lists_total", n1), 0) > 0
            and m.get(("gleam_host_sent_lists_total", p), 0) > 0
        )

    def node_ready(m):
        return (
            m
            and m.get(("gleam_node_updates_total", (("trigger", "own"),)), 0) > 2
            and m.get(("gleam_node_received_lists_total", ()), 0) > 0
        )

    def alive():
        for proc in (host, node, peer):
            assert proc.alive(), f"{proc.name} exited {proc.popen.returncode}\n{proc.stderr_tail()}"

    def both(host_pred, node_pred):
        alive()
        h, n = _scrape(host_url), _scrape(node_url)
        return (h, n) if host_pred(h) and node_pred(n) else None

    h1, n1m = procs.wait_for(lambda: both(host_ready, node_ready), 90.0, "both /metrics to show relayed lists")
    h2, n2m = procs.wait_for(
        lambda: both(
            lambda h: (
                host_ready(h)
                and h[("gleam_host_received_lists_total", p)] > h1[("gleam_host_received_lists_total", p)]
                and h[("gleam_host_sent_lists_total", n1)] > h1[("gleam_host_sent_lists_total", n1)]
            ),
            lambda n: (
                node_ready(n)
                and n[("gleam_node_received_lists_total", ())] > n1m[("gleam_node_received_lists_total", ())]
                and n[("gleam_node_updates_total", (("trigger", "own"),))]
                > n1m[("gleam_node_updates_total", (("trigger", "own"),))]
            ),
        ),
        30.0,
        "the counters to move",
    )

    # The host: per node and target, and the same numbers as its JSON stats.
    assert h2[("gleam_host_received_bytes_total", p)] > h1[("gleam_host_received_bytes_total", p)] > 0
    assert h2[("gleam_host_sent_bytes_total", n1)] > 0
    assert ("gleam_host_queued_lists", n1) in h2 and ("gleam_host_queued_lists", p) in h2
    assert ("gleam_host_dropped_lists_for_node_total", (*n1[:1], ("reason", "queue_full"), n1[1])) in h2
    assert h2[("process_resident_memory_bytes", ())] > 1e6

    # The node: stage histograms, interval, map, link.
    stage = ("gleam_node_stage_duration_seconds_count", (("stage", "sampling"),))
    assert n2m[stage] > n1m[stage] > 0
    assert n2m[("gleam_node_stage_duration_seconds_bucket", (("le", "+Inf"), ("stage", "sampling")))] == n2m[stage]
    assert n2m[("gleam_node_update_interval_seconds_count", ())] > 0
    interval = (
        n2m[("gleam_node_update_interval_seconds_sum", ())] / n2m[("gleam_node_update_interval_seconds_count", ())]
    )
    assert 0.1 < interval < 2.0, interval  # coverage-4 asks for 0.2 s; a loaded machine is slower
    assert n2m[("gleam_node_update_interval_target_seconds", ())] == 0.2
    assert 0.0 < n2m[("gleam_node_map_coverage_ratio", ())] <= 1.0
    assert n2m[("gleam_node_map_samples", ())] > 0 and n2m[("gleam_node_map_nodes", ())] == 2
    assert n2m[("gleam_node_peers", ())] == 1 and n2m[("gleam_node_host_joined", ())] == 1
    assert n2m[("gleam_node_sent_bytes_total", ())] > n1m[("gleam_node_sent_bytes_total", ())] > 0
    assert n2m[("gleam_node_received_bytes_total", ())] > 0
    assert (
        n2m[
            (
                "gleam_node_info",
                (
                    ("camera", "synthetic:width=320,height=240"),
                    ("node", "n1"),
                    ("policy", "coverage-4"),
                    ("target", TARGET),
                ),
            )
        ]
        == 1
    )

    # docs/metrics.md lists every gleam metric served, and the Grafana dashboard queries only those.
    ours = {
        f.name
        for url in (host_url, node_url)
        for f in _families(url)
        if f.name.startswith("gleam_") and not f.name.endswith("_created")
    }  # a histogram's creation time
    page = (DOCS / "metrics.md").read_text(encoding="utf-8")
    assert not [f for f in ours if f"`{f}" not in page], "metrics missing from docs/metrics.md"
    dashboard = json.loads((DOCS / "grafana-dashboard.json").read_text(encoding="utf-8"))
    queried = {
        re.sub(r"_(total|bucket|count|sum)$", "", m)
        for panel in dashboard["panels"]
        for t in panel.get("targets", [])
        for m in re.findall(r"gleam_[a-z_]+", t["expr"])
    }
    assert queried and queried <= ours, queried - ours
    peer.stop()
    node.stop(timeout_s=20)
    host.stop()
    final = host.last_json_line()["nodes"]
    assert final["p"]["lists_in"] >= h2[("gleam_host_received_lists_total", p)]
