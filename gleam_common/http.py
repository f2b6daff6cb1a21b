"""Serving an aiohttp app on ``[HOST:]PORT`` (the node's viewer and the host's dashboard share it).

Light on purpose (no numpy, no mapping): gleam_host imports it.
"""

from __future__ import annotations

import ipaddress
import logging
import re
import socket

from aiohttp import web

log = logging.getLogger(__name__)


def parse_serve_address(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` → (host, port); host defaults to 127.0.0.1, ``[v6]:PORT`` for IPv6, port 0 =
    any free port. ValueError naming the value otherwise."""
    m = re.fullmatch(r"\s*(?:(\[[0-9A-Fa-f:.]+\]|[^:\s\[\]]+):)?(\d{1,5})\s*", str(text))
    if not m or int(m.group(2)) > 65535:
        raise ValueError(f"--serve {text!r}: expected [HOST:]PORT, e.g. 8080 or 0.0.0.0:8080")
    host = (m.group(1) or "127.0.0.1").strip("[]")
    return host, int(m.group(2))


def is_loopback_host(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def url_of(host: str, port: int) -> str:
    return f"http://[{host}]:{port}/" if ":" in host else f"http://{host}:{port}/"


def bind_socket(host: str, port: int) -> socket.socket:
    """A listening TCP socket on (host, port); port 0 picks a free one (OSError if in use)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a restarted program gets its port back
        sock.bind((host, port))
        sock.listen(128)
        sock.setblocking(False)
    except BaseException:
        sock.close()
        raise
    return sock


async def start_app(app: web.Application, host: str, port: int, what: str) -> tuple[web.AppRunner, int]:
    """Serve app on (host, port) in the running loop; returns (runner, bound port). Warns when the
    address is not loopback (there is no authentication). OSError if the address is in use."""
    if not is_loopback_host(host):
        log.warning(
            "%s on %s, which is not loopback: anyone who can reach it can read it (there is no authentication)",
            what,
            host,
        )
    sock = bind_socket(host, port)
    bound = int(sock.getsockname()[1])
    runner = web.AppRunner(app, access_log=None, handle_signals=False)
    try:
        await runner.setup()
        await web.SockSite(runner, sock).start()
    except BaseException:
        sock.close()
        await runner.cleanup()
        raise
    return runner, bound
