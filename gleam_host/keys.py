"""The host's CurveZMQ authenticator (pyzmq's ZAP handler); the key files themselves are
gleam_common.keys (shared with the node).

The host admits exactly the nodes whose public ``*.key`` files are in its ``--curve-dir``.

A key is authorised for the node id that is its file's name: ``authorised/phone-1.key`` lets its
holder join as ``phone-1`` and as nothing else (copy the file under several names to allow several
ids). The ZAP handler hands those ids to the socket as the connection's ZMQ ``User-Id``
(comma-separated), which the relay checks against the Hello. Refused handshakes are logged at
WARNING (rate-limited per key) and counted in `GleamAuthenticator.refused`.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import zmq
from zmq.auth.asyncio import AsyncioAuthenticator
from zmq.utils import z85

from gleam_common.keys import KeyFileError, load_public_key

__all__ = ["GleamAuthenticator", "start_authenticator", "key_ids"]

log = logging.getLogger(__name__)

_WARN_EVERY_S = 5.0


def key_ids(user_id: str | None) -> frozenset:
    """The node ids a connection may use, from the ``User-Id`` our ZAP handler gave it."""
    return frozenset(x for x in (user_id or "").split(",") if x)


class GleamAuthenticator(AsyncioAuthenticator):
    """pyzmq's ZAP handler, with keys tied to node ids (their file names) and refusals reported."""

    def __init__(self, context: zmq.Context, curve_dir: Path) -> None:
        super().__init__(context)
        self.curve_dir = Path(curve_dir)
        self.refused = 0
        self._ids_by_key: dict[bytes, tuple[str, ...]] = {}
        self._address = "?"
        self._warned_s: dict[bytes, list] = {}

    def load_keys(self) -> int:
        """Read every ``*.key`` of the curve dir; returns how many distinct keys are authorised."""
        ids: dict[bytes, list[str]] = {}
        for path in sorted(self.curve_dir.glob("*.key")):
            ids.setdefault(load_public_key(path), []).append(path.stem)
        self._ids_by_key = {k: tuple(v) for k, v in ids.items()}
        self.configure_curve(domain="*", location=str(self.curve_dir))
        return len(self._ids_by_key)

    async def handle_zap_message(self, msg: list[bytes]) -> None:
        if len(msg) > 3:  # ZAP request: version, request id, domain, address, ... (RFC 27)
            self._address = msg[3].decode("utf-8", "replace")
        await super().handle_zap_message(msg)

    async def _authenticate_curve(self, domain: str, client_key: bytes) -> tuple[bool, bytes]:
        allowed, reason = await super()._authenticate_curve(domain, client_key)
        if not allowed:
            self.refused += 1
            z85_key = z85.encode(client_key)
            now_s = time.monotonic()
            entry = self._warned_s.get(z85_key)
            if entry is not None and now_s - entry[0] < _WARN_EVERY_S:
                entry[1] += 1
            else:
                more = f" ({entry[1]} more in the last {_WARN_EVERY_S:.0f} s)" if entry and entry[1] else ""
                if len(self._warned_s) > 1024:
                    self._warned_s.clear()
                self._warned_s[z85_key] = [now_s, 0]
                log.warning(
                    "CurveZMQ refused a node from %s: its public key %s is not in %s%s",
                    self._address,
                    z85_key.decode(),
                    self.curve_dir,
                    more,
                )
        return allowed, reason

    def curve_user_id(self, client_public_key: bytes) -> str:
        return ",".join(self._ids_by_key.get(z85.encode(client_public_key), ()))


def start_authenticator(context: zmq.Context, curve_dir: Path) -> GleamAuthenticator:
    """Start a ZAP authenticator admitting the public keys in `curve_dir` (all ``*.key`` files),
    each for the node id that is its file name."""
    curve_dir = Path(curve_dir)
    if not curve_dir.is_dir():
        raise KeyFileError(f"--curve-dir {curve_dir} is not a directory")
    authenticator = GleamAuthenticator(context, curve_dir)
    n_keys = authenticator.load_keys()
    if not n_keys:
        log.warning("curve dir %s holds no *.key public keys: no node can join", curve_dir)
    authenticator.start()
    log.info("CurveZMQ on: %d authorised public key(s) in %s", n_keys, curve_dir)
    return authenticator
