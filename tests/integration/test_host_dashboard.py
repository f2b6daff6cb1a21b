"""gleam-host --serve: the room's dashboard JSON and page, from a real host process and relay peers."""

from __future__ import annotations

import json
import socket
import urllib.request


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _get(url: str):
    try:
        with urllib.request.urlopen(url, timeout=2) as resp:
            return resp.read()
    except OSError:
        return None


def test_dashboard_shows_nodes_rates_and_link_states(procs):
    port = _free_port()
    host, endpoint = procs.host("--serve", f"127.0.0.1:{port}")
    base = f"http://127.0.0.1:{port}/"
    common = ("--rate-lists-per-s", "20")
    a, _ = procs.peer("a", endpoint, *common)
    b, _ = procs.peer("b", endpoint, *common)

    def state_with(pred):
        raw = _get(base + "api/state")
        doc = json.loads(raw) if raw else None
        return doc if doc and doc.get("serving") and pred(doc) else None

    def both_sending(doc):
        rows = {r["node_id"]: r for r in doc["nodes"]}
        return all(n in rows and rows[n]["state"] == "joined" and (rows[n]["lists_in_per_s"] or 0) > 5 for n in "ab")

    doc = procs.wait_for(lambda: state_with(both_sending), 20.0, "both peers joined and sending on the dashboard")
    assert doc["stats"]["nodes_joined"] == 2 and doc["stats"]["endpoint"] == endpoint
    assert doc["stats"]["connections_dropped"] == {}  # the shell's counters, not only the relay's
    assert doc["rates"]["bytes_in_per_s"] > 0 and doc["history"]
    page = _get(base).decode()
    assert "gleam host" in page and "/api/state" in page
    b.stop()
    doc = procs.wait_for(
        lambda: state_with(lambda d: any(r["node_id"] == "b" and r["state"].startswith("left") for r in d["nodes"])),
        10.0,
        "b shown as left",
    )
    assert {r["node_id"]: r["state"] for r in doc["nodes"]}["b"] == "left (leave)"
    a.stop()
    host.stop()
