"""Start-up: which heavy modules each program's import loads, and numba's BLAS-probe shortcut.

Each case runs in a fresh interpreter (the test process has long imported everything)."""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
HEAVY = ("cv2", "numba", "trimesh", "scipy")


def _python(code: str) -> str:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run([sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.strip()


@pytest.mark.parametrize("module", ["gleam_host.cli", "gleam_host.server", "gleam_demo.demo", "gleam_node.cli"])
def test_program_imports_load_no_heavy_module(module):
    loaded = _python(f"import sys, {module}; print(','.join(m for m in {HEAVY!r} if m in sys.modules))")
    assert loaded == "", f"importing {module} loads {loaded}"


def test_a_numpy_node_with_an_auto_bracket_updates_without_importing_numba(tmp_path):
    """Issue 25 item 4: the demo's nodes start on numpy (--kernels numpy-first); numba's kernels with
    explicit signatures compile when their module is imported (seconds with an empty cache), so
    nothing on a numpy node's path (bracket merge, spread order, composition) may import numba."""
    out = _python(
        "import sys\n"
        "from gleam_node.cli import main\n"
        f"code = main(['run', '--camera', 'synthetic:ldr=1', '--bracket', 'auto', '--kernels', 'numpy', "
        f"'--frames', '2', '--out', {str(tmp_path)!r}, '--log-level', 'WARNING'])\n"
        "print(code, 'numba' in sys.modules)\n"
    )
    assert out.splitlines()[-1] == "0 False"
    assert (tmp_path / "stats.json").exists()


def test_blas_probe_skipped_then_scipy_and_kernels_still_work():
    out = _python(
        "import sys\n"
        "from gleam_node import fast_start\n"
        "skipped = fast_start.skip_numba_blas_probe()\n"
        "probed = 'scipy.linalg' in sys.modules\n"
        "from gleam_node.mapping import compose\n"
        "compose.warm_up()\n"
        "import scipy.linalg.cython_blas\n"  # the shortcut must not leave SciPy unimportable
        "print(skipped, probed, fast_start.skip_numba_blas_probe())\n"
    )
    assert out == "True False False"


def test_gc_paused_switches_the_collector_off_only_inside_and_only_when_asked():
    import gc

    from gleam_node.fast_start import gc_paused

    assert gc.isenabled()
    with gc_paused(True):
        assert not gc.isenabled()
    assert gc.isenabled()
    with gc_paused(False):
        assert gc.isenabled()
    with pytest.raises(RuntimeError), gc_paused(True):
        raise RuntimeError("boom")
    assert gc.isenabled()


def test_ahead_of_time_warm_step_fills_an_empty_numba_cache(tmp_path):
    env = dict(
        os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""), NUMBA_CACHE_DIR=str(tmp_path)
    )
    proc = subprocess.run(
        [sys.executable, "-m", "gleam_node.fast_start"], env=env, cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    cached = {p.name.split("-")[0] for p in tmp_path.rglob("*.nbi")}
    assert {"compose_kernels._idw_kernel", "compose_kernels._fill_kernel"} <= cached, cached


def test_numba_caches_kernels_per_user_not_beside_the_installed_modules(tmp_path):
    """Issue 26: numba's default cache (the __pycache__ beside a module) filled site-packages after
    `pip install .`, and that leftover folder later shadowed an editable install. Importing gleam
    sends every cache=True kernel to $XDG_CACHE_HOME/gleam-light/numba; NUMBA_CACHE_DIR still wins."""
    package = tmp_path / "site" / "mykernels.py"  # stands in for an installed module in a writable folder
    package.parent.mkdir()
    package.write_text("import numba\n\n@numba.njit(cache=True)\ndef twice(x):\n    return 2 * x\n")
    code = "import gleam_node, mykernels; assert mykernels.twice(21) == 42"
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "XDG_CACHE_HOME")}
    env.update(PYTHONPATH=os.pathsep.join([str(ROOT), str(package.parent)]), XDG_CACHE_HOME=str(tmp_path / "xdg"))
    for extra in ({}, {"NUMBA_CACHE_DIR": str(tmp_path / "own")}):
        proc = subprocess.run(
            [sys.executable, "-c", code], env={**env, **extra}, cwd=tmp_path, capture_output=True, text=True, timeout=60
        )
        assert proc.returncode == 0, proc.stderr
    assert not list(package.parent.rglob("*.nb[ic]")), "numba wrote its cache beside the module"
    assert [p.name.split("-")[0] for p in (tmp_path / "xdg" / "gleam-light" / "numba").rglob("*.nbi")] == [
        "mykernels.twice"
    ]
    assert [p.name.split("-")[0] for p in (tmp_path / "own").rglob("*.nbi")] == ["mykernels.twice"]
