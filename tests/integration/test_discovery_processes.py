"""Discovery over real mDNS: gleam-host advertises, ``gleam-node run --host auto`` finds it.

Two network namespaces joined by a veth pair make a small LAN of their own (so nothing reaches the
machine's real networks, and parallel runs do not hear each other): hosts run in one, nodes in the
other, every process a real program. Skips with a reason without root or ip netns.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from gleam_common.keys import generate_keypair

pytestmark = pytest.mark.netns

ROOT = Path(__file__).resolve().parents[2]

TARGET = "chrome-ball"  # the synthetic camera's target
HOST_ADDRESS = "10.77.0.1"
NODE_ADDRESS = "10.77.0.2"
# Small frames and no ground-truth scoring: these tests are about finding the host, not the map.
CAMERA = "synthetic:width=240,height=180,azimuth={az}"


def _ip(*argv: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *argv], capture_output=True, text=True, timeout=20, check=check)


@pytest.fixture
def lan():
    """(host namespace, node namespace) joined by a veth pair 10.77.0.1 <-> 10.77.0.2; always deleted."""
    if os.geteuid() != 0:
        pytest.skip("the discovery tests need root (they create network namespaces and a veth pair)")
    if shutil.which("ip") is None:
        pytest.skip("the discovery tests need ip (iproute2)")
    tag = f"{os.getpid() % 100000}{secrets.token_hex(2)}"
    host_ns, node_ns = f"gleam-mdns-h-{tag}", f"gleam-mdns-n-{tag}"
    veth_h, veth_n = f"gmh{tag}"[:15], f"gmn{tag}"[:15]
    made = _ip("netns", "add", host_ns, check=False)
    if made.returncode != 0:
        pytest.skip(f"cannot create a network namespace: {made.stderr.strip()}")
    try:
        _ip("netns", "add", node_ns)
        pair = _ip("link", "add", veth_h, "type", "veth", "peer", "name", veth_n, check=False)
        if pair.returncode != 0:
            pytest.skip(f"cannot create a veth pair: {pair.stderr.strip()}")
        for dev, ns, address in ((veth_h, host_ns, HOST_ADDRESS), (veth_n, node_ns, NODE_ADDRESS)):
            _ip("link", "set", dev, "netns", ns)
            _ip("-n", ns, "addr", "add", f"{address}/24", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
        yield host_ns, node_ns
    finally:
        for ns in (host_ns, node_ns):  # deleting a namespace deletes its end of the pair, and so both
            _ip("netns", "del", ns, check=False)


def _inside(ns: str) -> tuple[str, ...]:
    return ("ip", "netns", "exec", ns)


def _advertised_host(procs, ns, name, *extra, bind=f"tcp://{HOST_ADDRESS}:*"):
    """A gleam-host advertising as `name`, once its advertisement is out (probing takes ~1-2 s)."""
    proc, endpoint = procs.host("--advertise-name", name, *extra, bind=bind, prefix=_inside(ns))

    def advertised():
        if not proc.alive():
            raise AssertionError(f"host {name} exited {proc.popen.returncode}\n{proc.stderr_tail()}")
        return f"advertising {name!r} over mDNS" in proc.stderr_tail(20000)

    procs.wait_for(advertised, 20.0, f"host {name} to advertise itself")
    return proc, endpoint


def _node(procs, ns, name, out, *extra):
    return procs.spawn(
        name,
        [
            "-m",
            "gleam_node.cli",
            "run",
            "--host",
            "auto",
            "--node-id",
            name,
            "--out",
            str(out),
            "--no-quality",
            "--status-interval-s",
            "1",
            *extra,
        ],
        prefix=_inside(ns),
    )


def test_three_nodes_find_their_host_and_relay_and_a_second_host_makes_auto_exit_2(lan, procs, tmp_path):
    host_ns, node_ns = lan
    host, endpoint = _advertised_host(procs, host_ns, "room", "--target", TARGET, bind="tcp://0.0.0.0:*")
    port = endpoint.rsplit(":", 1)[1]
    # A host for another target is seen and left alone.
    _advertised_host(procs, host_ns, "lab", "--target", "figurine")
    nodes = {
        name: _node(procs, node_ns, name, tmp_path / name, "--camera", CAMERA.format(az=az), "--seconds", "60")
        for name, az in (("n1", 0), ("n2", 120), ("n3", 240))
    }

    def relayed():
        for name, proc in nodes.items():
            if not proc.alive():
                raise AssertionError(f"{name} exited {proc.popen.returncode}\n{proc.stderr_tail()}")
        docs = {n: procs.read_json(tmp_path / n / "stats.json") for n in nodes}
        ok = all(d and len(d["link"].get("peers", [])) == 2 and d["link"]["lists_received"] > 0 for d in docs.values())
        return docs if ok else None

    docs = procs.wait_for(relayed, 90.0, "three --host auto nodes joined to one host, each receiving its peers' lists")
    for name, doc in docs.items():
        assert doc["link"]["endpoint"] == f"tcp://{HOST_ADDRESS}:{port}"  # 0.0.0.0 advertised as the veth address
        assert f"--host auto: target '{TARGET}' is served by 'room' at tcp://{HOST_ADDRESS}:{port}" in nodes[
            name
        ].stderr_tail(20000)

    # A second host for the same target: a node can no longer tell which, and says so.
    _advertised_host(procs, host_ns, "room-2", "--target", TARGET)
    listing = subprocess.run(
        [*_inside(node_ns), sys.executable, "-m", "gleam_node.cli", "hosts", "--json", "--target-id", TARGET],
        capture_output=True,
        text=True,
        timeout=30,
        cwd=ROOT,
    )
    assert listing.returncode == 0, listing.stderr
    seen = json.loads(listing.stdout)
    by_name = {h["name"]: h for h in seen["hosts"]}
    assert set(by_name) == {"room", "room-2", "lab"}, seen
    assert by_name["lab"]["targets"] == ["figurine"] and by_name["room"]["key_fingerprint"] is None
    assert "2 gleam-hosts serve target" in seen["choice"]
    fourth = _node(procs, node_ns, "n4", tmp_path / "n4", "--camera", CAMERA.format(az=60), "--once")
    rc = fourth.popen.wait(timeout=60)
    err = fourth.stderr_tail()
    line = [ln for ln in err.splitlines() if "--host auto" in ln][-1]
    assert rc == 2, err
    assert "2 gleam-hosts serve target 'chrome-ball'" in line and "'room' at" in line and "'room-2' at" in line
    for proc in nodes.values():
        proc.stop(timeout_s=20)
    host.stop()
    stats = host.last_json_line()["nodes"]
    assert all(stats[n]["lists_in"] > 0 and stats[n]["lists_out"] > 0 for n in nodes), stats


def test_a_node_with_the_host_key_refuses_an_impostor_for_the_same_target(lan, procs, tmp_path):
    host_ns, node_ns = lan
    keys = tmp_path / "keys"
    authorised = tmp_path / "authorised"
    authorised.mkdir()
    for name in ("host", "impostor", "n1"):
        generate_keypair(keys, name)
    shutil.copy(keys / "n1.key", authorised / "n1.key")
    curve = ("--curve-dir", str(authorised))
    host, endpoint = _advertised_host(
        procs, host_ns, "room", "--target", TARGET, *curve, "--curve-secret-key", str(keys / "host.key_secret")
    )
    _advertised_host(
        procs, host_ns, "impostor", "--target", TARGET, *curve, "--curve-secret-key", str(keys / "impostor.key_secret")
    )
    node = _node(
        procs,
        node_ns,
        "n1",
        tmp_path / "n1",
        "--camera",
        CAMERA.format(az=0),
        "--once",
        "--curve-secret-key",
        str(keys / "n1.key_secret"),
        "--curve-server-key",
        str(keys / "host.key"),
    )
    rc = node.popen.wait(timeout=90)
    err = node.stderr_tail(20000)
    assert rc == 0, err
    assert f"--host auto: target '{TARGET}' is served by 'room' at {endpoint}" in err
    refusal = [ln for ln in err.splitlines() if "--host auto: not 'impostor'" in ln]
    assert refusal and "an impostor, or the wrong key file" in refusal[0], err
    host.stop()
    assert host.last_json_line()["nodes"]["n1"]["joins"] == 1
