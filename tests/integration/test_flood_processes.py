"""Fairness under a flood: one joined client sends the largest legal lists (65,536 samples) as fast
as its socket takes them, against a real host (default --node-bandwidth) and honest nodes — two
relay peers at 5 lists/s and a real gleam-node. Honest nodes must keep >= 60 % of their relayed
rate, and their memory (RSS) must come back to within 20 % of what it was before the flood.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

FLOODER = Path(__file__).with_name("flooder.py")


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise AssertionError(f"no VmRSS for {pid}")


def _count_from(rec: dict, sender: str, t0: float, t1: float) -> int:
    return sum(1 for e in rec["receive_log"] if e[1] == sender and t0 < e[0] <= t1)


def test_a_flood_of_maximal_lists_leaves_honest_nodes_their_rate_and_their_memory(procs, tmp_path):
    import time

    host, endpoint = procs.host()
    from gleam_node.pose.target import SYNTHETIC_TARGET_ID as target  # the synthetic camera's: all share lists

    peer_args = ("--rate-lists-per-s", "5", "--samples", "800", "--max-age-ms", "2000", "--target", target)
    a, a_out = procs.peer("a", endpoint, *peer_args)
    b, b_out = procs.peer("b", endpoint, *peer_args)
    node = procs.spawn(
        "node-n1",
        [
            "-m",
            "gleam_node.cli",
            "run",
            "--camera",
            "synthetic:width=320,height=240",
            "--node-id",
            "n1",
            "--host",
            endpoint,
            "--seconds",
            "60",
            "--no-quality",
            "--out",
            str(tmp_path / "n1"),
        ],
    )
    for out, proc in ((a_out, a), (b_out, b)):
        procs.wait_peer(out, lambda r: _received_from_all(r, ("a", "b", "n1"), 5), 30.0, f"{proc.name} warm", proc)
    honest = {"a": a.pid, "b": b.pid, "n1": node.pid}
    t_before = time.time()
    time.sleep(3.0)
    rss_before = {k: rss_mb(pid) for k, pid in honest.items()}
    host_rss_before = rss_mb(host.pid)
    t_flood = time.time()
    flood = procs.spawn("flooder", [str(FLOODER), "--endpoint", endpoint, "--duration-s", "4", "--target", target])
    procs.wait_for(lambda: not flood.alive(), 30.0, "the flood to end")
    t_end = time.time()
    flood_report = json.loads(flood.stdout().strip().splitlines()[-1])
    time.sleep(2.0)
    rss_after = {k: rss_mb(pid) for k, pid in honest.items()}
    host_rss_after = rss_mb(host.pid)
    rec_a, rec_b = procs.read_json(a_out), procs.read_json(b_out)
    rates = {}
    for rec, sender in ((rec_b, "a"), (rec_a, "b"), (rec_b, "n1")):
        normal = _count_from(rec, sender, t_before, t_flood) / (t_flood - t_before)
        during = _count_from(rec, sender, t_flood + 0.5, t_end) / (
            t_end - t_flood - 0.5
        )  # after the flooder's start-up
        rates[sender] = (round(normal, 2), round(during, 2))
    report = {
        "flood": flood_report,
        "rates_lists_per_s(normal, during)": rates,
        "rss_mb(before, after)": {k: (round(rss_before[k], 1), round(rss_after[k], 1)) for k in honest},
        "host_rss_mb(before, after)": (round(host_rss_before, 1), round(host_rss_after, 1)),
    }
    print(json.dumps(report), file=sys.stderr)
    assert flood_report["bytes_sent"] > 20e6, report  # it really was a flood (> 5 MB/s)
    for normal, during in rates.values():
        assert normal > 1.0 and during >= 0.6 * normal, report
    for k in honest:
        assert rss_after[k] <= 1.2 * rss_before[k], report
    assert host_rss_after <= host_rss_before + 80.0, report  # its receive pipes hold <= 64 messages each
    for p in (a, b):
        p.stop()
    node.stop()
    host.stop()
    stats = host.last_json_line()
    assert stats["nodes"]["flood"]["lists_dropped"]["over_budget"] > 0.9 * flood_report["lists_sent"], stats["nodes"][
        "flood"
    ]
    assert stats["nodes"]["a"]["lists_dropped"].get("queue_full", 0) == 0


def _received_from_all(rec: dict, senders, n: int) -> bool:
    return all(rec["received"].get(s, {}).get("count", 0) >= n for s in senders if s != rec["node_id"])
