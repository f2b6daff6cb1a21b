"""Process-level fixtures: spawn the host and relay peers as separate programs, wait for files.

Every process gets a random loopback port (the host binds ``tcp://127.0.0.1:*`` and reports the
port through its ready file), its stdout/stderr in the test's tmp dir, and is killed at teardown if
a test left it running. Tests stop processes with `Proc.stop()`, which asserts the exit code.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PEER_SCRIPT = Path(__file__).with_name("relay_peer.py")


def wait_for(predicate: Callable[[], object], timeout_s: float, what: str, interval_s: float = 0.02):
    """Poll `predicate` until it returns something truthy; fail the test after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(interval_s)


def read_json(path: Path) -> dict | None:
    """The JSON in `path`, or None if it does not exist yet (writers replace it atomically)."""
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None


class Proc:
    """A child process with its output in files."""

    def __init__(self, name: str, argv: list[str], log_dir: Path, prefix: tuple[str, ...] = ()) -> None:
        self.name = name
        self.stdout_path = log_dir / f"{name}.stdout"
        self.stderr_path = log_dir / f"{name}.stderr"
        env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        with open(self.stdout_path, "ab") as out, open(self.stderr_path, "ab") as err:
            self.popen = subprocess.Popen([*prefix, sys.executable, *argv], stdout=out, stderr=err, cwd=ROOT, env=env)

    @property
    def pid(self) -> int:
        return self.popen.pid

    def alive(self) -> bool:
        return self.popen.poll() is None

    def kill(self) -> None:
        """SIGKILL: the process gets no chance to say goodbye."""
        if self.alive():
            self.popen.kill()
        self.popen.wait(timeout=10)

    def stop(self, timeout_s: float = 10.0, expect_rc: int = 0, sig: int = signal.SIGTERM) -> int:
        """Send `sig` (SIGTERM), wait, assert the exit code (killing it and failing if it hangs)."""
        if self.alive():
            self.popen.send_signal(sig)
        try:
            rc = self.popen.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            self.popen.wait(timeout=10)
            raise AssertionError(
                f"{self.name} did not exit within {timeout_s} s of signal {sig}\n{self.stderr_tail()}"
            ) from None
        assert rc == expect_rc, f"{self.name} exited {rc}, expected {expect_rc}\n{self.stderr_tail()}"
        return rc

    def stdout(self) -> str:
        return self.stdout_path.read_text(encoding="utf-8", errors="replace")

    def stderr_tail(self, n_chars: int = 3000) -> str:
        return self.stderr_path.read_text(encoding="utf-8", errors="replace")[-n_chars:]

    def last_json_line(self) -> dict:
        """The final stats: a host's --stats-file, else the last JSON line on stdout (peers)."""
        stats_path = getattr(self, "stats_path", None)
        if stats_path is not None:
            assert stats_path.is_file(), f"{self.name} wrote no --stats-file\n{self.stderr_tail()}"
            return json.loads(stats_path.read_text(encoding="utf-8"))
        lines = [ln for ln in self.stdout().splitlines() if ln.startswith("{")]
        assert lines, f"{self.name} printed no JSON stats line\n{self.stderr_tail()}"
        return json.loads(lines[-1])


def wait_peer(path: Path, predicate: Callable[[dict], object], timeout_s: float, what: str, proc: Proc | None = None):
    """Wait until the peer's JSON record satisfies `predicate`; returns the record."""

    def check():
        if proc is not None and not proc.alive():
            raise AssertionError(f"{proc.name} exited early with {proc.popen.returncode}\n{proc.stderr_tail()}")
        rec = read_json(path)
        return rec if rec is not None and predicate(rec) else None

    return wait_for(check, timeout_s, what)


class Procs:
    """Spawns hosts and peers for one test; kills leftovers at teardown."""

    # The helpers, reachable from tests through the fixture (test modules cannot import conftest).
    wait_for = staticmethod(wait_for)
    wait_peer = staticmethod(wait_peer)
    read_json = staticmethod(read_json)

    def __init__(self, tmp_path: Path) -> None:
        self.dir = tmp_path
        self.all: list[Proc] = []
        self._n = 0

    def spawn(self, name: str, argv: list[str], prefix: tuple[str, ...] = ()) -> Proc:
        self._n += 1
        proc = Proc(f"{self._n:02d}-{name}", argv, self.dir, prefix)
        self.all.append(proc)
        return proc

    def host(self, *extra: str, bind: str = "tcp://127.0.0.1:*", prefix: tuple[str, ...] = (), timeout_s: float = 15.0):
        """Start `gleam-host` (as python -m gleam_host); returns (proc, endpoint) once it serves."""
        ready = self.dir / f"host-{self._n + 1}.ready"
        stats_path = self.dir / f"host-{self._n + 1}.stats.json"
        proc = self.spawn(
            "host",
            [
                "-m",
                "gleam_host",
                "--bind",
                bind,
                "--ready-file",
                str(ready),
                "--stats-interval-s",
                "1",
                "--stats-file",
                str(stats_path),
                *extra,
            ],
            prefix,
        )
        proc.stats_path = stats_path

        def endpoint():
            if not proc.alive():
                raise AssertionError(f"host exited early with {proc.popen.returncode}\n{proc.stderr_tail()}")
            return ready.exists() and ready.read_text().strip()

        return proc, wait_for(endpoint, timeout_s, "the host's ready file")

    def peer(self, node_id: str, endpoint: str, *extra: str, prefix: tuple[str, ...] = ()) -> tuple[Proc, Path]:
        """Start a relay_peer; returns (proc, path of its JSON record)."""
        out = self.dir / f"peer-{node_id}.json"
        proc = self.spawn(
            f"peer-{node_id}",
            [str(PEER_SCRIPT), "--endpoint", endpoint, "--node-id", node_id, "--out", str(out), *extra],
            prefix,
        )
        return proc, out

    def cleanup(self) -> None:
        for proc in self.all:
            if proc.alive():
                proc.popen.kill()
                proc.popen.wait(timeout=10)


@pytest.fixture
def procs(tmp_path):
    p = Procs(tmp_path)
    try:
        yield p
    finally:
        p.cleanup()
