"""Where numba keeps gleam's compiled kernels: a per-user cache folder, never the installed package.

``use_user_numba_cache`` runs when ``gleam_node`` is imported, before anything imports numba, and
sets ``NUMBA_CACHE_DIR`` to ``$XDG_CACHE_HOME/gleam-light/numba`` (``~/.cache/...``; on macOS
``~/Library/Caches``, on Windows ``%LOCALAPPDATA%``; a folder in the temp dir if none of those can
be written) unless it is set already. numba's default, the ``__pycache__`` beside each module, put
cache files into site-packages after ``pip install .``; that folder, left behind when
``pip install -e .`` replaced the install, then shadowed the editable package
(``ImportError: cannot import name 'cubemap' from 'gleam_node.mapping' (unknown location)``).
numba names each module's cache subfolder after the module's own folder, so an installed and an
editable copy never share entries.
"""

from __future__ import annotations

import os
import pathlib
import sys
import tempfile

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
    for folder in (
        user_cache_dir() / "numba",
        pathlib.Path(tempfile.gettempdir()) / f"{CACHE_NAME}-numba-{_user_tag()}",
    ):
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
