"""Finding gleam-hosts over mDNS/DNS-SD: ``gleam-node run --host auto`` and ``gleam-node hosts``.

`browse_hosts` listens for `protocol.discovery.SERVICE_TYPE` for a window (python-zeroconf's
asyncio browser, in the node's loop: nothing blocks) and resolves each instance it hears of as it
appears, so the window is the whole cost; it has to be waited out, since "exactly one host" can
only be told by listening for a second one. `find_host` applies `protocol.discovery.choose_host`
and turns its verdict into an endpoint or a one-line `HostDiscoveryError` (exit 2).

An advertisement's TXT record that does not parse is remote garbage: counted by reason, logged at
WARNING once per instance, and left out. Of a host's addresses the node takes one on a network it
has an interface on (a host on two networks advertises both), else the first.
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from protocol import PROTOCOL_VERSION, ProtocolError
from protocol.discovery import SERVICE_TYPE, HostAdvert, HostChoice, choose_host, decode_txt

__all__ = ["HostDiscoveryError", "Browse", "browse_hosts", "find_host", "preferred_address"]

log = logging.getLogger(__name__)

DEFAULT_DISCOVERY_TIMEOUT_S = 2.0  # two of the browser's queries (at 0 s and ~1 s) and their answers
_RESOLVE_TIMEOUT_S = 1.5


class HostDiscoveryError(ValueError):
    """``--host auto`` found no host, or several, for this node (one line naming what it saw)."""


@dataclass
class Browse:
    """What one browsing window saw: the parsed advertisements, and the unusable ones by reason."""

    hosts: list[HostAdvert] = field(default_factory=list)
    rejected: dict[str, int] = field(default_factory=dict)
    timeout_s: float = 0.0


def preferred_address(addresses: Sequence[str], local_networks: Iterable[ipaddress.IPv4Network]) -> str | None:
    """The first of `addresses` inside one of `local_networks` (the node's own interfaces), else the
    first address; None for none."""
    networks = list(local_networks)
    for text in addresses:
        with contextlib.suppress(ValueError):
            address = ipaddress.ip_address(text)
            if any(address in net for net in networks if net.version == address.version):
                return text
    return addresses[0] if addresses else None


def _local_networks() -> list[ipaddress.IPv4Network]:
    import ifaddr

    nets = []
    for adapter in ifaddr.get_adapters():
        for ip in adapter.ips:
            if isinstance(ip.ip, str):  # IPv4 (IPv6 addresses come as tuples)
                nets.append(ipaddress.ip_network(f"{ip.ip}/{ip.network_prefix}", strict=False))
    return nets


def _advert(name: str, info) -> HostAdvert:
    """A HostAdvert from a resolved zeroconf ServiceInfo (ProtocolError for a bad TXT record)."""
    targets, proto, fingerprint = decode_txt(info.properties or {})
    local = _local_networks()
    addresses = [a for a in info.parsed_addresses() if ":" not in a]  # IPv4 (see gleam_host.advertise)
    if not addresses or not info.port:
        raise ProtocolError("missing_field", "the advertisement has no IPv4 address or no port")
    first = preferred_address(addresses, local)
    ordered = tuple([first] + [a for a in addresses if a != first]) if first else ()
    return HostAdvert(
        name=name.removesuffix(f".{SERVICE_TYPE}"),
        addresses=ordered,
        port=int(info.port or 0),
        targets=targets,
        protocol_version=proto,
        key_fingerprint=fingerprint,
    )


async def browse_hosts(timeout_s: float = DEFAULT_DISCOVERY_TIMEOUT_S) -> Browse:
    """Every gleam-host that answers on the local networks within `timeout_s` (see the module doc)."""
    from zeroconf import IPVersion, ServiceStateChange
    from zeroconf.asyncio import AsyncServiceBrowser, AsyncServiceInfo, AsyncZeroconf

    loop = asyncio.get_running_loop()
    found = Browse(timeout_s=timeout_s)
    resolving: dict[str, asyncio.Task] = {}
    gone: set[str] = set()
    try:
        azc = AsyncZeroconf(ip_version=IPVersion.V4Only)
    except OSError as exc:  # no interface to listen on, or UDP 5353 cannot be bound
        raise HostDiscoveryError(f"cannot listen for gleam-hosts over mDNS (UDP 5353): {exc}") from None

    async def resolve(name: str):
        info = AsyncServiceInfo(SERVICE_TYPE, name)
        return info if await info.async_request(azc.zeroconf, _RESOLVE_TIMEOUT_S * 1000) else None

    def on_change(zeroconf, service_type: str, name: str, state_change) -> None:
        # Called on the loop's thread by zeroconf's engine; a host that said goodbye is left out.
        if state_change is ServiceStateChange.Removed:
            gone.add(name)
        elif name not in resolving:
            gone.discard(name)
            resolving[name] = loop.create_task(resolve(name))

    browser = AsyncServiceBrowser(azc.zeroconf, SERVICE_TYPE, handlers=[on_change])
    try:
        await asyncio.sleep(timeout_s)  # the window itself: a second host can only be heard, not awaited
        if resolving:
            await asyncio.wait(resolving.values(), timeout=_RESOLVE_TIMEOUT_S)
    finally:
        for task in resolving.values():
            task.cancel()
        with contextlib.suppress(Exception):
            await browser.async_cancel()
        with contextlib.suppress(Exception):
            await azc.async_close()
    for name, task in sorted(resolving.items()):
        if name in gone:
            continue
        info = None if task.cancelled() or task.exception() is not None else task.result()
        if info is None:
            found.rejected["unresolved"] = found.rejected.get("unresolved", 0) + 1
            log.warning("discovery: %s did not answer its SRV/TXT/A query within %.1f s", name, _RESOLVE_TIMEOUT_S)
            continue
        try:
            found.hosts.append(_advert(name, info))
        except ProtocolError as exc:
            found.rejected[exc.reason] = found.rejected.get(exc.reason, 0) + 1
            log.warning("discovery: ignoring %s: %s", name, exc)
    return found


def find_host(browse: Browse, target_id: str, server_key_file: Path | None = None) -> tuple[str, HostChoice]:
    """The endpoint of the one host for `target_id` in `browse`; HostDiscoveryError otherwise.

    With `server_key_file` (the node's ``--curve-server-key``) only a host advertising that key's
    fingerprint is taken; hosts refused on the way are logged at WARNING with the reason.
    """
    fingerprint = None
    if server_key_file is not None:
        from gleam_common.keys import key_fingerprint

        fingerprint = key_fingerprint(server_key_file)
    choice = choose_host(browse.hosts, target_id, protocol_version=PROTOCOL_VERSION, server_key_fingerprint=fingerprint)
    for advert, why in choice.refused:
        log.warning("--host auto: not %s: %s", advert.describe(), why)
    problem = choice.problem(browse.timeout_s)
    if problem is not None:
        raise HostDiscoveryError(problem)
    chosen = choice.chosen
    log.info(
        "--host auto: target %r is served by %s (%d gleam-host(s) seen in %g s)",
        target_id,
        chosen.describe(),
        len(browse.hosts),
        browse.timeout_s,
    )
    return chosen.endpoint(), choice
