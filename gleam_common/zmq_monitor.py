"""Draining a ZeroMQ socket monitor without blocking (the host's connection watch and the node's
link both read their sockets' events this way)."""

from __future__ import annotations

from collections.abc import Iterator

import zmq
from zmq.utils.monitor import parse_monitor_message

__all__ = ["pending_monitor_events"]


def pending_monitor_events(monitor: zmq.Socket) -> Iterator[tuple[int, int]]:
    """(event kind, value) of each event a ZMQ monitor socket holds now, oldest first; never blocks."""
    while True:
        try:
            event = parse_monitor_message(monitor.recv_multipart(zmq.NOBLOCK))
        except zmq.Again:
            return
        yield event["event"], event["value"]
