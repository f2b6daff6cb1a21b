"""deploy/systemd: the units pass systemd's own checks, and their command lines parse with the real
argument parsers (no systemd runs here: each check skips with a reason where systemd-analyze is
missing)."""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
UNITS = ROOT / "deploy" / "systemd"
BIN = Path(sys.executable).parent
# What systemd puts for the specifiers the units use (%i instance, %H host name, %S/%C state/cache).
SPECIFIERS = {"%i": "cam0", "%H": "pi-kitchen", "%S": "/var/lib", "%C": "/var/cache"}


def _service(path: Path) -> dict[str, list[str]]:
    """The [Service] section's settings, every value of a repeated key in order."""
    out: dict[str, list[str]] = {}
    section = None
    for line in path.read_text(encoding="utf-8").splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("["):
            section = line
            continue
        if section == "[Service]":
            key, _, value = line.partition("=")
            out.setdefault(key, []).append(value)
    return out


def _env_file(path: Path) -> dict[str, str]:
    pairs = (ln.split("=", 1) for ln in path.read_text(encoding="utf-8").splitlines() if ln and ln[0] != "#")
    return {k: v for k, v in pairs}


def _exec_argv(unit: Path, env_file: Path) -> list[str]:
    """ExecStart= as systemd runs it: the unit's Environment= defaults, overridden by the example env
    file, ``${VAR}`` as one word and ``$VAR`` split at whitespace, specifiers replaced."""
    service = _service(unit)
    env = dict(e.split("=", 1) for e in service["Environment"])
    env.update(_env_file(env_file))
    argv = []
    for word in shlex.split(service["ExecStart"][0]):
        for spec, value in SPECIFIERS.items():
            word = word.replace(spec, value)
        whole = re.fullmatch(r"\$([A-Z_]+)", word)
        if whole:
            argv += env[whole.group(1)].split()
        else:
            argv.append(re.sub(r"\$\{([A-Z_]+)\}", lambda m: env[m.group(1)], word))
    return argv


def test_node_unit_command_parses_and_writes_into_its_state_directory():
    from gleam_node.cli import _run_parser

    unit = UNITS / "gleam-node@.service"
    argv = _exec_argv(unit, UNITS / "node.env.example")
    assert argv[:2] == ["/opt/gleam/bin/gleam-node", "run"]
    args = _run_parser().parse_args(argv[2:])
    assert args.host == "auto" and args.node_id == "pi-kitchen-cam0" and args.camera == "0"
    service = _service(unit)
    state = service["StateDirectory"][0].replace("%i", "cam0")
    assert str(args.out) == f"/var/lib/{state}"  # ProtectSystem=strict: the only writable place
    assert args.serve == "0.0.0.0:8080"


def test_node_unit_sandbox_still_lets_it_open_the_camera_and_run_numba():
    service = _service(UNITS / "gleam-node@.service")
    assert service["DynamicUser"] == ["yes"] and service["ProtectSystem"] == ["strict"]
    assert service["DeviceAllow"] == ["char-video4linux rw"] and service["SupplementaryGroups"] == ["video"]
    assert service.get("PrivateDevices", ["no"]) == ["no"]  # yes would hide /dev/video*
    assert service.get("MemoryDenyWriteExecute", ["no"]) == ["no"]  # numba's JIT
    assert "AF_INET" in service["RestrictAddressFamilies"][0].split()  # the host, mDNS


def test_host_unit_command_parses():
    from gleam_host.cli import _run_parser

    argv = _exec_argv(UNITS / "gleam-host.service", UNITS / "host.env.example")
    assert argv[0] == "/opt/gleam/bin/gleam-host"
    args = _run_parser().parse_args(argv[1:])
    assert args.bind == "tcp://0.0.0.0:5555" and args.targets == ["chrome-ball"] and args.serve == "0.0.0.0:8081"
    assert str(args.stats_file).startswith("/var/lib/gleam-host/")


def _installed_copies(tmp_path: Path) -> list[Path]:
    """The units with ExecStart pointing at this environment's programs (verify checks they exist)."""
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze is not installed (systemd)")
    if not (BIN / "gleam-node").exists():
        pytest.skip(f"gleam-node is not installed in {BIN} (pip install -e .)")
    out = []
    for name, instance in (
        ("gleam-host.service", "gleam-host.service"),
        ("gleam-node@.service", "gleam-node@cam0.service"),
    ):
        text = (UNITS / name).read_text(encoding="utf-8").replace("/opt/gleam/bin/", f"{BIN}/")
        (tmp_path / instance).write_text(text, encoding="utf-8")
        out.append(tmp_path / instance)
    return out


def test_units_pass_systemd_analyze_verify(tmp_path):
    units = _installed_copies(tmp_path)
    # With docs/deploy.md's drop-in for a CurveZMQ secret key (a credential) in place.
    dropin = re.search(r"```ini\n(.*?)```", (ROOT / "docs" / "deploy.md").read_text(encoding="utf-8"), re.S).group(1)
    (tmp_path / "gleam-node@cam0.service.d").mkdir()
    (tmp_path / "gleam-node@cam0.service.d" / "keys.conf").write_text(dropin, encoding="utf-8")
    done = subprocess.run(
        ["systemd-analyze", "verify", "--man=no", *(u.name for u in units)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
        env={**os.environ, "SYSTEMD_UNIT_PATH": f"{tmp_path}:"},
    )
    # verify exits 0 on unknown keys too, and only says so: any output is a finding.
    assert done.returncode == 0 and not (done.stdout + done.stderr).strip(), done.stdout + done.stderr


def test_units_are_well_sandboxed_by_systemd_analyze_security(tmp_path):
    units = _installed_copies(tmp_path)
    for unit in units:
        done = subprocess.run(
            ["systemd-analyze", "security", "--offline=yes", str(unit)],
            capture_output=True,
            text=True,
            timeout=60,
            cwd=tmp_path,
        )
        if done.returncode != 0 and "offline" in done.stderr:
            pytest.skip(f"systemd-analyze security has no --offline here: {done.stderr.strip()[:120]}")
        level = re.search(r"Overall exposure level for \S+: ([0-9.]+)", done.stdout)
        assert level, done.stdout[-500:] + done.stderr
        # 0 = fully locked down, 10 = unprotected; systemd calls below 2.5 "OK".
        assert float(level.group(1)) <= 2.0, done.stdout[-2000:]
