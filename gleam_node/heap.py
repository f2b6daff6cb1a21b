"""glibc's malloc, tuned for a one-shot: one arena, and freed memory handed back between stages.

A one-shot (``gleam-node run --once``) makes frame-sized arrays in one stage and frees them before the
next. glibc keeps what is freed: each thread allocates from an arena of its own (the outputs' thread
then grows a second heap beside the one the stages freed), and arrays below its mmap threshold --
raised up to 32 MB by every large free -- stay in the heap after ``free``. So a one-shot's peak was
the sum of its stages' temporaries, not the largest of them. ``one_arena()`` (before the threads
start) keeps every thread on the main arena, and ``release_freed_heap()`` (between stages) returns
the freed pages to the system (``malloc_trim``). Both do nothing where the C library is not glibc.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import logging

log = logging.getLogger(__name__)

_M_ARENA_MAX = -8  # glibc malloc.h


@functools.cache
def _libc():
    """glibc's handle (with mallopt and malloc_trim), or None on another C library."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
        libc.malloc_trim.argtypes = [ctypes.c_size_t]
        return libc
    except (OSError, AttributeError):
        return None


def one_arena() -> bool:
    """Every thread allocates from the main arena from now on (call before starting threads);
    whether glibc took it."""
    libc = _libc()
    ok = libc is not None and libc.mallopt(_M_ARENA_MAX, 1) == 1
    log.debug("malloc: one arena %s", "set" if ok else "not available")
    return ok


def release_freed_heap() -> None:
    """Return the pages of freed heap memory to the system (all arenas); a few ms."""
    libc = _libc()
    if libc is not None:
        libc.malloc_trim(0)
