"""gleam-node: radiance sampling, sample sharing and cubemap composition on one device."""

from __future__ import annotations

from gleam_node.kernel_cache import use_user_numba_cache as _use_user_numba_cache

# Before anything imports numba: its kernel cache goes to the user's cache folder, not into the
# installed package (see gleam_node.kernel_cache).
_use_user_numba_cache()

__all__ = ["compose_cubemap", "ComposeResult"]


def __getattr__(name: str):
    # Lazy so that `import gleam_node` stays cheap (no numba compile) for the CLI and the host.
    if name in __all__:
        from gleam_node.mapping import compose

        return getattr(compose, name)
    raise AttributeError(f"module 'gleam_node' has no attribute {name!r}")
