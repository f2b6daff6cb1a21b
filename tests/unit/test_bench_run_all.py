"""bench/run_all.py's flags: --quick is short and never overwrites the committed bench/RESULTS.md."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _load_run_all():
    saved = dict(os.environ)  # the script pins thread counts for its own process at import
    try:
        spec = importlib.util.spec_from_file_location("bench_run_all", ROOT / "bench" / "run_all.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module
    finally:
        os.environ.clear()
        os.environ.update(saved)


def test_quick_defaults_are_short_and_write_elsewhere():
    run_all = _load_run_all()
    parser_args = lambda *a: run_all.resolve_defaults(_ns(*a))  # noqa: E731
    quick = parser_args(True, None, None, None)
    assert quick.out == ROOT / "bench" / "out" / "RESULTS-quick.md"
    assert quick.max_nodes <= 2 and quick.nodes_seconds <= 3
    full = parser_args(False, None, None, None)
    assert full.out == ROOT / "bench" / "RESULTS.md" and full.max_nodes == 6 and full.nodes_seconds == 6
    asked = parser_args(True, ROOT / "bench" / "RESULTS.md", 5, 4.0)  # asked for explicitly: as asked
    assert (asked.out, asked.max_nodes, asked.nodes_seconds) == (ROOT / "bench" / "RESULTS.md", 5, 4.0)


def _ns(quick, out, max_nodes, nodes_seconds):
    import argparse

    return argparse.Namespace(quick=quick, out=out, max_nodes=max_nodes, nodes_seconds=nodes_seconds)


def test_a_quick_section_runs_and_writes_the_given_file(tmp_path):
    out = tmp_path / "sub" / "quick.md"
    done = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "run_all.py"), "--quick", "--only", "bytes", "--out", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
    )
    assert done.returncode == 0, done.stderr
    assert "Bytes per sample on the wire" in out.read_text()


def test_an_optional_section_without_its_extra_is_skipped_with_a_line(tmp_path, monkeypatch):
    """Issue 26: `run_all.py --quick` without the bench extra failed (exit 1) instead of skipping skylibs."""
    import importlib.util

    run_all = _load_run_all()
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "envmap" else real(name, *a))
    assert "skylibs is not installed" in run_all.skip_reason("skylibs")
    assert run_all.skip_reason("bytes") is None
    if real("envmap") is not None:
        return  # the bench extra is installed: the section would run for real
    out = tmp_path / "quick.md"
    done = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "run_all.py"), "--quick", "--only", "skylibs,bytes", "--out", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
    )
    assert done.returncode == 0, done.stderr
    assert "run_all: skylibs skipped: skylibs is not installed" in done.stderr
    assert "_Skipped: skylibs is not installed" in out.read_text()
