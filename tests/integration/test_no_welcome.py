"""A node that gets no welcome says why it may be: no host at the address, a CurveZMQ handshake
that fails (wrong host key), or a connection that nobody answers (real sockets, in-process)."""

from __future__ import annotations

import asyncio
import logging
import time

import pytest
import zmq

from gleam_node import transport
from gleam_node.transport import CurveClientKeys, HostLink


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def _first_warning_of(link: HostLink, caplog, timeout_s: float = 10.0) -> str:
    """The first "no welcome" WARNING of a running `link` (fails after `timeout_s` without one)."""
    task = asyncio.create_task(link.run())

    def first():
        return next(
            (r.getMessage() for r in caplog.records if r.levelno == logging.WARNING and "no welcome" in r.getMessage()),
            None,
        )

    deadline = time.monotonic() + timeout_s
    try:
        while (text := first()) is None:
            assert not task.done(), task
            assert time.monotonic() < deadline, f"no 'no welcome' warning within {timeout_s} s"
            await asyncio.sleep(0.01)
    finally:
        await link.close()
        await task
    return text


@pytest.mark.parametrize("case", ["no_host", "wrong_host_key", "silent_router"])
def test_no_welcome_warnings_say_why(case, caplog, tmp_path, monkeypatch):
    monkeypatch.setattr(transport, "_NO_WELCOME_WARN_S", 0.4)
    caplog.set_level(logging.WARNING, logger="gleam_node.transport")
    ctx = zmq.Context()
    router = None
    curve = None
    endpoint = f"tcp://127.0.0.1:{_free_port()}"
    if case != "no_host":
        router = ctx.socket(zmq.ROUTER)
        router.setsockopt(zmq.LINGER, 0)
        if case == "wrong_host_key":
            host_public, host_secret = zmq.curve_keypair()
            router.curve_secretkey, router.curve_publickey, router.curve_server = host_secret, host_public, True
            mine_public, mine_secret = zmq.curve_keypair()
            other_public, _ = zmq.curve_keypair()
            curve = CurveClientKeys(mine_public, mine_secret, other_public)  # not the host's key
        router.bind(endpoint)
    expected = {
        "no_host": "cannot connect",
        "wrong_host_key": "CurveZMQ handshake fails",
        "silent_router": "does not answer our hello",
    }[case]

    async def scenario():
        link = HostLink(
            endpoint=endpoint,
            node_id="lonely",
            target_id="t",
            max_age_ms=1000,
            curve=curve,
            heartbeat_interval_ms=200,
            heartbeat_timeout_ms=600,
            context=zmq.asyncio.Context.instance(),
        )
        return await _first_warning_of(link, caplog)

    try:
        text = asyncio.run(scenario())
    finally:
        if router is not None:
            router.close()
        ctx.term()
    assert expected in text and endpoint in text, text
