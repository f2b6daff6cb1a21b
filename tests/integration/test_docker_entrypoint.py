"""The node containers' entry point (docker/shaped-link.sh), run with a real POSIX shell, no Docker."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

SHAPED_LINK = Path(__file__).resolve().parents[2] / "docker" / "shaped-link.sh"
pytestmark = pytest.mark.skipif(shutil.which("sh") is None, reason="needs a POSIX sh")


def run(args: list[str], **env_overrides: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("GLEAM_LINK")}
    env.update(env_overrides)
    return subprocess.run(["sh", str(SHAPED_LINK), *args], env=env, capture_output=True, text=True, timeout=10)


def test_unshaped_it_runs_the_command_in_its_place():
    assert os.access(SHAPED_LINK, os.X_OK), f"{SHAPED_LINK} must be executable (it is the image's entry point)"
    done = run(["echo", "ran", "with args"])
    assert done.returncode == 0, done.stderr
    assert done.stdout == "ran with args\n" and done.stderr == ""
    # exec: the command's own exit code comes back.
    assert run(["sh", "-c", "exit 7"]).returncode == 7


def test_without_a_command_it_refuses():
    done = run([])
    assert done.returncode == 2 and "no command" in done.stderr


def test_shaping_without_tc_or_rights_fails_loudly_not_silently(tmp_path):
    # PATH without tc: the wrapper must stop with a message instead of running an unshaped link.
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for tool in ("echo", "sh"):
        (bin_dir / tool).symlink_to(shutil.which(tool))
    done = run(["echo", "should not run"], GLEAM_LINK_RATE="512kbit", PATH=str(bin_dir))
    assert done.returncode == 2 and "tc is not installed" in done.stderr
    assert "should not run" not in done.stdout


@pytest.fixture
def netns_with_veth():
    """A network namespace with an interface d0 (what a container's eth0 is to the entry point: one
    end of a veth pair)."""
    if os.geteuid() != 0 or shutil.which("ip") is None or shutil.which("tc") is None:
        pytest.skip("needs root, ip and tc (creates a network namespace)")
    name = f"gleam-entry-{os.getpid()}"
    made = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True)
    if made.returncode != 0:
        pytest.skip(f"cannot create a network namespace: {made.stderr.strip()}")
    try:
        veth = subprocess.run(
            ["ip", "netns", "exec", name, "ip", "link", "add", "d0", "type", "veth", "peer", "name", "d1"],
            capture_output=True,
            text=True,
        )
        if veth.returncode != 0:
            pytest.skip(f"no veth interfaces here: {veth.stderr.strip()}")
        subprocess.run(["ip", "netns", "exec", name, "ip", "link", "set", "d0", "up"], check=True)
        yield name
    finally:
        subprocess.run(["ip", "netns", "del", name], capture_output=True)


def _entry(netns: str, command: list[str], **link_env: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("GLEAM_LINK")}
    env.update({"GLEAM_LINK_DEV": "d0", **link_env})
    return subprocess.run(
        ["ip", "netns", "exec", netns, "sh", str(SHAPED_LINK), *command],
        env=env,
        capture_output=True,
        text=True,
        timeout=20,
    )


@pytest.mark.parametrize("delay", ["", "20ms"])
def test_shapes_both_directions_of_the_link(netns_with_veth, delay):
    done = _entry(
        netns_with_veth,
        ["sh", "-c", "tc qdisc show; tc filter show dev d0 parent ffff:"],
        GLEAM_LINK_RATE="512kbit",
        GLEAM_LINK_DELAY=delay,
    )
    if done.returncode == 2 and ("ifb" in done.stderr or "qdisc kind is unknown" in done.stderr):
        pytest.skip(f"this kernel lacks a module: {done.stderr.strip()}")
    assert done.returncode == 0, done.stderr
    qdiscs = done.stdout
    for dev in ("d0", "gleamifb0"):  # uplink on the interface, downlink on the ifb it redirects to
        if delay:
            assert f"qdisc netem 1: dev {dev} root" in qdiscs and "delay 20ms" in qdiscs, qdiscs
            assert f"qdisc tbf 10: dev {dev} parent 1:1 rate 512Kbit" in qdiscs, qdiscs
        else:
            assert any(
                line.startswith("qdisc tbf") and f"dev {dev} root" in line and "rate 512Kbit" in line
                for line in qdiscs.splitlines()
            ), qdiscs
    assert "qdisc ingress ffff: dev d0" in qdiscs and "mirred" in qdiscs and "gleamifb0" in qdiscs, qdiscs
    assert "both directions" in done.stderr


def test_a_failing_tc_step_is_named(netns_with_veth):
    done = _entry(netns_with_veth, ["echo", "ran"], GLEAM_LINK_RATE="fast")
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.startswith(
        "gleam-shaped-link: cannot limit the rate on d0 (tc qdisc replace dev d0 root tbf rate fast"
    ), done.stderr
    assert len(done.stderr.strip().splitlines()) == 1
    done = _entry(netns_with_veth, ["echo", "ran"], GLEAM_LINK_RATE="512kbit", GLEAM_LINK_DEV="eth9")
    assert done.returncode == 2 and "no interface eth9" in done.stderr
