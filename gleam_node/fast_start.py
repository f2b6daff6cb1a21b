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
package (gleam_node.kernel_cache, set up by ``import gleam_node``). Only the first run after an
install compiles; ``python -m gleam_node.fast_start`` compiles the kernels of the sphere path (and
of the library's photo -> map pass, ``mapping.photo_map``) ahead of time: the Dockerfile runs it,
so containers start warm, and gleam-demo runs it once beside its nodes, which start on the numpy
kernels (``--kernels numpy-first``) and switch once it is done, so they do not all compile the same
kernels at once.
"""

from __future__ import annotations

import contextlib
import gc
import importlib
import logging
import sys

log = logging.getLogger(__name__)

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
    from gleam_node.capture import bracket_kernels  # noqa: F401 - HDR brackets' kernels compile when imported
    from gleam_node.mapping import compose, photo_map_kernels  # noqa: F401 - the photo -> map kernel too
    from gleam_node.sampling import dense_kernels, order_kernels  # noqa: F401 - their kernels compile when imported

    compose.warm_up()


if __name__ == "__main__":  # pragma: no cover - the ahead-of-time warm step
    skip_numba_blas_probe()
    warm_kernels()
