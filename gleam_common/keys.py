"""CurveZMQ key files, shared by gleam-host and gleam-node (pyzmq's `zmq.auth` certificate format).

`gleam-host keygen DIR --name NAME` writes ``DIR/NAME.key`` (public, safe to share) and
``DIR/NAME.key_secret`` (secret, keep it on the device). A node needs its own secret file and the
host's public key file; the host needs its secret file and a folder of its nodes' public keys.
`key_fingerprint` names a public key in the host's discovery advertisement
(`protocol.discovery`), so that a node can tell its host from an impostor before connecting.
"""

from __future__ import annotations

import os
from pathlib import Path

import zmq
import zmq.auth

from protocol.discovery import public_key_fingerprint

__all__ = ["KeyFileError", "generate_keypair", "load_secret_key", "load_public_key", "key_fingerprint"]


class KeyFileError(ValueError):
    """A key file or directory is missing or malformed; the message names the path."""


def _check_name(name: str) -> None:
    if not name or any(c in name for c in "/\\") or name.startswith("."):
        raise KeyFileError(f"key name {name!r} must be a plain file name (no slashes, not hidden)")


def generate_keypair(key_dir: Path, name: str) -> tuple[Path, Path]:
    """Create ``key_dir/name.key`` and ``key_dir/name.key_secret``; returns (public, secret) paths.

    Refuses to overwrite an existing pair, since that would lock out whoever holds the old one.
    """
    _check_name(name)
    key_dir = Path(key_dir)
    public = key_dir / f"{name}.key"
    secret = key_dir / f"{name}.key_secret"
    if public.exists() or secret.exists():
        raise KeyFileError(f"{public} or {secret} already exists; pick another --name or remove them")
    key_dir.mkdir(parents=True, exist_ok=True)
    public_s, secret_s = zmq.auth.create_certificates(key_dir, name)
    os.chmod(secret_s, 0o600)
    return Path(public_s), Path(secret_s)


def load_secret_key(path: Path) -> tuple[bytes, bytes]:
    """(public, secret) Z85 keys from a ``*.key_secret`` file."""
    path = Path(path)
    try:
        public, secret = zmq.auth.load_certificate(path)
    except (OSError, ValueError) as exc:
        raise KeyFileError(f"cannot read CurveZMQ secret key file {path}: {exc}") from None
    if not secret:
        raise KeyFileError(f"{path} holds no secret key (pass the .key_secret file, not the .key)")
    return public, secret


def load_public_key(path: Path) -> bytes:
    """The Z85 public key from a ``*.key`` (or ``*.key_secret``) file."""
    path = Path(path)
    try:
        public, _ = zmq.auth.load_certificate(path)
    except (OSError, ValueError) as exc:
        raise KeyFileError(f"cannot read CurveZMQ public key file {path}: {exc}") from None
    if not public:
        raise KeyFileError(f"{path} holds no public key")
    return public


def key_fingerprint(path: Path) -> str:
    """The fingerprint (`protocol.discovery.public_key_fingerprint`) of the public key in a ``*.key``
    or ``*.key_secret`` file (KeyFileError naming the file if it holds none)."""
    return public_key_fingerprint(load_public_key(path))
