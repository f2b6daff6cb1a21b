"""The host's DNS-SD advertisement over mDNS (python-zeroconf's asyncio API, in the host's loop).

One service instance of `protocol.discovery.SERVICE_TYPE` whose SRV record gives the bound ZeroMQ
port, whose A records give the addresses nodes can reach (the bound address, or every non-loopback
IPv4 address of the machine for ``0.0.0.0``), and whose TXT record names the targets, the protocol
version and, with CurveZMQ, the public key's fingerprint (`protocol.discovery.encode_txt`). A
name already taken on the network gets a suffix (zeroconf's probing, RFC 6762 §9); the name in use
is logged. Stopping sends the goodbye packets, so browsers forget the host at once.

IPv4 only: nodes connect to an A record's address (IPv6 link-local addresses would need a scope).
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import logging
import re
import socket
from collections.abc import Iterable
from urllib.parse import urlsplit

from protocol import PROTOCOL_VERSION
from protocol.discovery import SERVICE_TYPE, encode_txt

__all__ = ["HostAdvertiser", "advertised_addresses", "default_instance_name"]

log = logging.getLogger(__name__)

_GOODBYE_TIMEOUT_S = 1.0


def default_instance_name() -> str:
    """The machine's host name (the DNS-SD instance name when ``--advertise-name`` is not given)."""
    return socket.gethostname().split(".")[0] or "gleam-host"


def _dns_label(name: str) -> str:
    """`name` as one DNS host label (letters, digits, hyphens; at most 63)."""
    return re.sub(r"[^A-Za-z0-9-]+", "-", name).strip("-")[:50] or "gleam-host"


def advertised_addresses(bound_endpoint: str, interface_addresses: Iterable[str]) -> list[str]:
    """The IPv4 addresses to advertise for a bound ``tcp://ADDRESS:PORT``: the address itself, or
    for ``0.0.0.0`` every non-loopback address in `interface_addresses`. ValueError if none."""
    host = urlsplit(bound_endpoint).hostname or ""
    try:
        address = ipaddress.ip_address(host)
    except ValueError:
        raise ValueError(f"cannot advertise {bound_endpoint}: not an IP address") from None
    if address.version != 4:
        raise ValueError(f"cannot advertise {bound_endpoint}: discovery is IPv4 only; bind an IPv4 address")
    if address.is_loopback:
        raise ValueError(
            f"cannot advertise {bound_endpoint}: a loopback address is not reachable from other "
            "devices; bind an interface's address or 0.0.0.0"
        )
    if not address.is_unspecified:
        return [str(address)]
    found = sorted(
        {a for a in interface_addresses if not ipaddress.ip_address(a).is_loopback}, key=ipaddress.ip_address
    )
    if not found:
        raise ValueError(f"cannot advertise {bound_endpoint}: this machine has no non-loopback IPv4 address")
    return found


def _interface_addresses() -> list[str]:
    import ifaddr

    return [str(ip.ip) for adapter in ifaddr.get_adapters() for ip in adapter.ips if isinstance(ip.ip, str)]


class HostAdvertiser:
    """Advertise one bound host endpoint. ``await start()`` (probing takes ~1-2 s), ``await stop()``.

    Args:
        bound_endpoint: the socket's ``LAST_ENDPOINT``, e.g. ``tcp://0.0.0.0:5555``.
        name: DNS-SD instance name (default: the machine's host name).
        targets: target ids the host is there for (empty: any target, advertised as ``*``).
        key_fingerprint: `protocol.discovery.public_key_fingerprint` of the host's key, with CurveZMQ.
    """

    def __init__(
        self,
        bound_endpoint: str,
        *,
        name: str | None = None,
        targets: Iterable[str] = (),
        key_fingerprint: str | None = None,
    ) -> None:
        self.port = int(urlsplit(bound_endpoint).port or 0)
        self.addresses = advertised_addresses(bound_endpoint, _interface_addresses())
        self._wildcard = ipaddress.ip_address(urlsplit(bound_endpoint).hostname).is_unspecified
        self.txt = encode_txt(targets, PROTOCOL_VERSION, key_fingerprint)  # ValueError: bad flags
        self.requested_name = name or default_instance_name()
        self.name: str | None = None  # the instance name in use, once registered
        self._zc = None
        self._info = None

    async def start(self) -> str:
        """Register (probe, then announce); returns the instance name in use."""
        from zeroconf import IPVersion
        from zeroconf.asyncio import AsyncServiceInfo, AsyncZeroconf

        # A specific bound address: answer on that interface only (it is the only one nodes can use).
        interfaces = None if self._wildcard else list(self.addresses)
        self._zc = AsyncZeroconf(
            ip_version=IPVersion.V4Only, **({} if interfaces is None else {"interfaces": interfaces})
        )
        label = _dns_label(self.requested_name)
        self._info = AsyncServiceInfo(
            SERVICE_TYPE,
            f"{self.requested_name}.{SERVICE_TYPE}",
            port=self.port,
            properties=self.txt,
            parsed_addresses=self.addresses,
            server=f"{label}-gleam.local.",
        )
        await (await self._zc.async_register_service(self._info, allow_name_change=True))
        self.name = self._info.name.removesuffix(f".{SERVICE_TYPE}")
        log.info(
            "advertising %r over mDNS (%s) at %s port %d: targets %s, protocol v%s%s",
            self.name,
            SERVICE_TYPE,
            ", ".join(self.addresses),
            self.port,
            self.txt["targets"],
            self.txt["proto"],
            f", CurveZMQ key {self.txt['curve'][:16]}" if "curve" in self.txt else "",
        )
        return self.name

    async def stop(self) -> None:
        """Withdraw the advertisement (goodbye packets, bounded) and close the mDNS sockets."""
        if self._zc is None:
            return
        zc, self._zc = self._zc, None
        try:
            if self.name is not None:

                async def goodbye() -> None:
                    await (await zc.async_unregister_service(self._info))

                with contextlib.suppress(Exception):
                    await asyncio.wait_for(goodbye(), _GOODBYE_TIMEOUT_S)
        finally:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(zc.async_close(), _GOODBYE_TIMEOUT_S)
