"""Process start-up and exit costs of the command-line programs (measured by bench/bench_startup.py).

Fixed costs of a short ``gleam-node`` run that are not gleam's work:

- numba itself: importing it and loading even cached kernels takes ~0.3-0.4 s, more than the numpy
  versions of the kernels need for one photo. So a single shot (``--once``, ``--kernels auto``) runs
  the numpy kernels and never imports numba (its kernels live in ``*_kernels.py`` modules imported
  on first use); a stream of frames (or ``--kernels numba``) uses numba and pays this once.

- numba, when it loads its first kernel (also from its on-disk cache), imports its BLAS support,
  which probes for SciPy by importing ``scipy.linalg`` (~0.1 s). gleam's kernels call no BLAS
  routine, so ``skip_numba_blas_probe`` lets that probe fail once and then restores the import:
  SciPy stays importable as usual (trimesh uses it for mesh targets); numba then uses its own
  loop for the one helper the probe gates (``np.dot``-like inner products in jitted code).
- Python's cyclic garbage collector runs over and over while numba and friends import (~0.1 s of
  CPU). A single shot (``--once``) ends long before cyclic garbage could matter, so
  ``gc_paused`` switches the collector off for it; plain reference counting still frees frames.
- The interpreter's final garbage collections walk every object that numba, llvmlite, OpenCV and
  numpy created (~0.15 s). ``freeze_for_exit`` moves them to the permanent generation just before
  the program returns, so exit does not walk them; files and sockets are closed by then.

numba's kernel cache (``cache=True``) lives in a per-user cache folder, never in the installed
package: ``use_user_numba_cache`` (run by ``import gleam_node``, before anything imports numba) sets
``NUMBA_CACHE_DIR`` to ``$XDG_CACHE_HOME/gleam-light/numba`` (``~/.cache/...``; on macOS
``~/Library/Caches``, on Windows ``%LOCALAPPDATA%``) unless it is set already. numba's default, the
``__pycache__`` beside each module, put cache files into site-packages after ``pip install .``, and
that folder, left behind when ``pip install -e .`` replaced the install, shadowed the editable
package (``ImportError: cannot import name 'cubemap' from 'gleam_node.mapping' (unknown location)``).
numba names each module's cache subfolder after the module's own folder, so an installed and an
editable copy never share entries. Only the first run after an install compiles;
``python -m gleam_node.fast_start`` compiles the kernels of the sphere path (and of the library's
photo -> map pass, ``mapping.photo_map``) ahead of time (the Dockerfile runs it, so containers
start warm).
"""

from __future__ import annotations

import contextlib
import gc
import importlib
import logging
import os
import pathlib
import sys
import tempfile

log = logging.getLogger(__name__)

CACHE_NAME = "gleam-light"  # the distribution's name: the per-user cache folder


def user_cache_dir() -> pathlib.Path:
    """The per-user cache folder for gleam (XDG_CACHE_HOME, ~/Library/Caches, %LOCALAPPDATA%)."""
    home = pathlib.Path.home()
    if sys.platform == "win32":
        base = pathlib.Path(os.environ.get("LOCALAPPDATA") or home / "AppData" / "Local")
    elif sys.platform == "darwin":
        base = home / "Library" / "Caches"
    else:
        xdg = os.environ.get("XDG_CACHE_HOME", "")
        base = pathlib.Path(xdg) if os.path.isabs(xdg) else home / ".cache"  # the spec ignores relative paths
    return base / CACHE_NAME


def use_user_numba_cache() -> str | None:
    """Point numba's kernel cache at the per-user folder (module docstring) unless NUMBA_CACHE_DIR is
    set; the folder in use, or None if none could be made (numba then picks its own)."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return os.environ["NUMBA_CACHE_DIR"]
    for folder in (user_cache_dir() / "numba", pathlib.Path(tempfile.gettempdir()) / f"{CACHE_NAME}-numba-{_user_tag()}"):
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError:
            continue
        if os.access(folder, os.W_OK):
            break
    else:
        return None
    os.environ["NUMBA_CACHE_DIR"] = str(folder)
    config = sys.modules.get("numba.core.config")
    if config is not None:  # numba came first (a library user's import): it re-reads the environment
        config.reload_config()
    return str(folder)


def _user_tag() -> str:
    getuid = getattr(os, "getuid", None)
    return str(getuid()) if getuid is not None else (os.environ.get("USERNAME") or "user")

_BLAS_PROBE = "scipy.linalg.cython_blas"


def skip_numba_blas_probe() -> bool:
    """Import numba's array-math registry without its SciPy BLAS probe; True if the probe was skipped.

    Does nothing when SciPy's linalg is already loaded (the probe is then free) or numba's registry
    is already imported.
    """
    if "numba.np.arraymath" in sys.modules or _BLAS_PROBE in sys.modules or "scipy.linalg" in sys.modules:
        return False
    sys.modules[_BLAS_PROBE] = None  # makes `import scipy.linalg.cython_blas` fail at once
    try:
        importlib.import_module("numba.np.arraymath")
    except Exception as exc:  # noqa: BLE001 - an unknown numba layout: it probes again later, slower
        log.debug("numba start-up shortcut not applied: %s", exc)
        return False
    finally:
        if sys.modules.get(_BLAS_PROBE, 0) is None:
            del sys.modules[_BLAS_PROBE]
    return True


@contextlib.contextmanager
def gc_paused(active: bool = True):
    """The cyclic garbage collector off inside the block (when ``active``), as it was afterwards."""
    was_enabled = gc.isenabled()
    if active:
        gc.disable()
    try:
        yield
    finally:
        if active and was_enabled:
            gc.enable()


def freeze_for_exit() -> None:
    """Keep the interpreter's exit from garbage-collecting every long-lived object (call last)."""
    gc.freeze()


def warm_kernels() -> None:
    """Compile (or load from the cache) the numba kernels a sphere target's update runs."""
    from gleam_node.capture import bracket  # noqa: F401 - HDR brackets' kernels compile when imported
    from gleam_node.mapping import compose, photo_map_kernels  # noqa: F401 - the photo -> map kernel too
    from gleam_node.sampling import dense_kernels, order  # noqa: F401 - their kernels compile when imported

    compose.warm_up()


if __name__ == "__main__":  # pragma: no cover - the ahead-of-time warm step
    skip_numba_blas_probe()
    warm_kernels()
