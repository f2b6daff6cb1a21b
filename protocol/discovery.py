"""Discovery over DNS-SD (RFC 6763): the host's TXT record, and how a node picks its host. Pure.

A ``gleam-host`` advertises one service instance of type ``_gleam._tcp.local.`` (mDNS, RFC 6762;
the zeroconf I/O lives in gleam_host.advertise and gleam_node.discovery, not here) whose SRV
record gives the ZeroMQ port and whose TXT record holds:

- ``txtvers=1``: this TXT layout's version;
- ``proto=1``: the wire protocol's major version (`protocol.PROTOCOL_VERSION`);
- ``targets=ID,ID,...``: the target ids the host is there for, or ``*`` for any target;
- ``curve=HEX`` (only with CurveZMQ): the fingerprint of the host's public key,
  `public_key_fingerprint`.

`choose_host` is the node's decision (``gleam-node run --host auto``): among the advertisements
seen, the hosts for its target (by name, else by ``*``), speaking its protocol, with the key its
``--curve-server-key`` names; exactly one must remain. A fingerprint is public, so it only sorts
advertisements: an impostor that copies it still fails the CurveZMQ handshake, which needs the
host's secret key.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

from .errors import ProtocolError

__all__ = [
    "SERVICE_TYPE",
    "ANY_TARGET",
    "TXT_VERSION",
    "HostAdvert",
    "HostChoice",
    "public_key_fingerprint",
    "encode_txt",
    "decode_txt",
    "choose_host",
]

SERVICE_TYPE = "_gleam._tcp.local."
ANY_TARGET = "*"
TXT_VERSION = 1
_MAX_TXT_ITEM_BYTES = 255  # one TXT string: a length byte, then at most 255 bytes (RFC 6763 §6.1)
_ID_RE = re.compile(r"[A-Za-z0-9_.\-]{1,64}")
_FINGERPRINT_RE = re.compile(r"[0-9a-f]{64}")


def public_key_fingerprint(public_key_z85: bytes | str) -> str:
    """SHA-256 (64 lower-case hex digits) of a CurveZMQ public key's 40-character Z85 text.

    Z85 is a one-to-one encoding of the 32 key bytes, so this names the key as well as a hash of the
    raw bytes would, and any implementation can compute it from the ``.key`` file's text.
    """
    text = public_key_z85.decode("ascii") if isinstance(public_key_z85, bytes) else public_key_z85
    if len(text) != 40:
        raise ValueError(f"a CurveZMQ public key is 40 Z85 characters, got {len(text)}")
    return hashlib.sha256(text.encode("ascii")).hexdigest()


@dataclass(frozen=True)
class HostAdvert:
    """One host as its advertisement describes it.

    name: the DNS-SD instance name (``NAME._gleam._tcp.local.`` without the type), e.g. the host's
        machine name; addresses: IPv4/IPv6 address strings from its A/AAAA records; port: SRV port.
    targets: the ids it serves, ``("*",)`` for any; key_fingerprint: None without CurveZMQ.
    """

    name: str
    addresses: tuple[str, ...]
    port: int
    targets: tuple[str, ...]
    protocol_version: int
    key_fingerprint: str | None = None

    @property
    def any_target(self) -> bool:
        return ANY_TARGET in self.targets

    def serves(self, target_id: str) -> bool:
        return self.any_target or target_id in self.targets

    def endpoint(self, address: str | None = None) -> str:
        """``tcp://ADDRESS:PORT`` (IPv6 in brackets) for `address`, by default the first one."""
        address = address if address is not None else (self.addresses[0] if self.addresses else "?")
        return f"tcp://[{address}]:{self.port}" if ":" in address else f"tcp://{address}:{self.port}"

    def describe(self) -> str:
        """``'NAME' at tcp://A:P`` for one-line messages."""
        return f"{self.name!r} at {self.endpoint()}"


def encode_txt(targets: Iterable[str], protocol_version: int, key_fingerprint: str | None = None) -> dict[str, str]:
    """The host's TXT record as key → value strings (an empty `targets` means any target).

    Raises ValueError (local misuse: the host's own flags) for a bad target id, a bad fingerprint or
    a target list longer than one TXT string holds (255 bytes: about three 64-character ids).
    """
    ids = sorted(set(targets))
    for target_id in ids:
        if not _ID_RE.fullmatch(target_id):
            raise ValueError(f"target id {target_id!r}: use 1-64 characters of A-Z a-z 0-9 _ . -")
    value = ",".join(ids) if ids else ANY_TARGET
    if len(f"targets={value}".encode()) > _MAX_TXT_ITEM_BYTES:
        raise ValueError(
            f"targets {value[:60]}...: {len(value)} characters do not fit one DNS-SD TXT string "
            f"({_MAX_TXT_ITEM_BYTES - len('targets=')} at most); run one host per few targets"
        )
    txt = {"txtvers": str(TXT_VERSION), "proto": str(int(protocol_version)), "targets": value}
    if key_fingerprint is not None:
        if not _FINGERPRINT_RE.fullmatch(key_fingerprint):
            raise ValueError(f"key fingerprint {key_fingerprint!r}: expected 64 lower-case hex digits")
        txt["curve"] = key_fingerprint
    return txt


def decode_txt(properties: Mapping[bytes | str, bytes | str | None]) -> tuple[tuple[str, ...], int, str | None]:
    """(targets, protocol version, key fingerprint or None) from a TXT record as zeroconf gives it.

    Raises ProtocolError (remote garbage: the caller counts and skips that advertisement) with reason
    ``missing_field`` or ``bad_field``. Keys this version does not know are ignored (RFC 6763 §6.4).
    """
    txt: dict[str, str | None] = {}
    for key, value in properties.items():
        k = key.decode("ascii", "replace") if isinstance(key, bytes) else str(key)
        v = value.decode("utf-8", "replace") if isinstance(value, bytes) else value
        txt[k.lower()] = v
    for key in ("proto", "targets"):
        if txt.get(key) is None:
            raise ProtocolError("missing_field", f"discovery TXT record has no {key}=")
    proto_text = txt["proto"]
    if not proto_text.isdigit() or len(proto_text) > 6:
        raise ProtocolError("bad_field", f"discovery TXT proto={proto_text[:20]!r} is not a version number")
    targets = tuple(t for t in txt["targets"].split(",") if t)
    if not targets or not all(t == ANY_TARGET or _ID_RE.fullmatch(t) for t in targets):
        raise ProtocolError("bad_field", f"discovery TXT targets={txt['targets'][:80]!r} is not a list of target ids")
    fingerprint = txt.get("curve")
    if fingerprint is not None and not _FINGERPRINT_RE.fullmatch(fingerprint):
        raise ProtocolError("bad_field", f"discovery TXT curve={fingerprint[:80]!r} is not a key fingerprint")
    return targets, int(proto_text), fingerprint


@dataclass(frozen=True)
class HostChoice:
    """What `choose_host` decided: `chosen` (None unless exactly one host remained), the hosts that
    remained (`candidates`), those serving the target but refused (`refused`: advert, one-line
    reason) and those for other targets (`others`)."""

    target_id: str
    chosen: HostAdvert | None
    candidates: tuple[HostAdvert, ...] = ()
    refused: tuple[tuple[HostAdvert, str], ...] = ()
    others: tuple[HostAdvert, ...] = field(default=())

    def problem(self, seen_s: float) -> str | None:
        """None when a host was chosen, else one line naming what was seen (for ``--host auto``)."""
        if self.chosen is not None:
            return None
        if self.candidates:
            names = ", ".join(a.describe() for a in self.candidates)
            return (
                f"--host auto: {len(self.candidates)} gleam-hosts serve target {self.target_id!r}: {names}; "
                f"give one with --host tcp://ADDRESS:PORT (or give each host its own --target)"
            )
        seen = [f"{a.describe()} refused: {why}" for a, why in self.refused]
        seen += [f"{a.describe()} (targets {','.join(a.targets)})" for a in self.others]
        tail = (
            f"; seen: {'; '.join(seen)}"
            if seen
            else "; none answered (is gleam-host running on this network, "
            "with a non-loopback --bind, and does the network pass multicast DNS, UDP 5353?)"
        )
        return f"--host auto: no gleam-host for target {self.target_id!r} found in {seen_s:g} s{tail}"


def _refusal(advert: HostAdvert, protocol_version: int, server_key_fingerprint: str | None) -> str | None:
    if advert.protocol_version != protocol_version:
        return f"it speaks protocol v{advert.protocol_version}, this node v{protocol_version}"
    if server_key_fingerprint is None:
        if advert.key_fingerprint is not None:
            return "it uses CurveZMQ: give this node --curve-secret-key and --curve-server-key"
        return None
    if advert.key_fingerprint is None:
        return "it advertises no CurveZMQ key, and this node has --curve-server-key"
    if advert.key_fingerprint != server_key_fingerprint:
        return (
            f"it advertises CurveZMQ key {advert.key_fingerprint[:16]}, not the --curve-server-key's "
            f"{server_key_fingerprint[:16]} (an impostor, or the wrong key file)"
        )
    return None


def choose_host(
    adverts: Iterable[HostAdvert], target_id: str, *, protocol_version: int, server_key_fingerprint: str | None = None
) -> HostChoice:
    """Pick the one host for `target_id` among `adverts` (see the module docstring).

    Hosts that name the target win over hosts for any target (``*``). A host for the target that
    speaks another protocol version, or whose key fingerprint is not `server_key_fingerprint` (a
    node with a server key refuses hosts without CurveZMQ, and a node without one refuses hosts
    with it, which it could not join), is refused with the reason.
    """
    named: list[HostAdvert] = []
    wildcard: list[HostAdvert] = []
    refused: list[tuple[HostAdvert, str]] = []
    others: list[HostAdvert] = []
    for advert in sorted(adverts, key=lambda a: (a.name, a.port)):
        if not advert.serves(target_id):
            others.append(advert)
            continue
        why = _refusal(advert, protocol_version, server_key_fingerprint)
        if why is not None:
            refused.append((advert, why))
        elif target_id in advert.targets:
            named.append(advert)
        else:
            wildcard.append(advert)
    candidates = tuple(named or wildcard)
    return HostChoice(
        target_id=target_id,
        chosen=candidates[0] if len(candidates) == 1 else None,
        candidates=candidates,
        refused=tuple(refused),
        others=tuple(others),
    )
