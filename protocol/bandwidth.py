"""Bandwidth rates and a token bucket — pure, the caller passes the time in.

`parse_rate` turns the human rates used on the command line ("64kB/s", "512kbit/s", "8Mbit/s",
"64KiB/s", "0", "unlimited") into bytes per second. `TokenBucket` caps a byte stream at a rate: the
node's uplink (`gleam-node --bandwidth`) and the host's per-downlink cap both use it.

A message larger than the bucket's burst would never fit in a plain token bucket, so the bucket
lets such a message go once the bucket is full and then runs into debt (negative tokens) that is
paid back at the rate. Over any interval of length T the bytes let through never exceed
``burst_bytes + rate_bytes_per_s * T`` plus at most one message, which is what a rate cap means.
"""

from __future__ import annotations

import math
import re

__all__ = ["parse_rate", "format_rate", "TokenBucket", "MAX_RATE_BYTES_PER_S", "RATE_UNITS"]

# The largest rate the wire carries (PROTOCOL.md, type "rate": 0 <= x <= 2^63 - 1 bytes per second).
MAX_RATE_BYTES_PER_S = 2**63 - 1
RATE_UNITS = "B/s, kB/s, MB/s, GB/s, KiB/s, MiB/s, GiB/s or bit/s with the same prefixes (512kbit/s); 0 = uncapped"

_RATE_RE = re.compile(
    r"^\s*(?P<num>[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE](?P<exp>[+-]?[0-9]+))?\s*"
    r"(?P<prefix>[kKMGT]i?)?(?P<unit>B|bit|b|byte|bytes|bps|Bps)?(?P<per>/s|ps)?\s*$"
)
_DECIMAL = {"": 1.0, "k": 1e3, "K": 1e3, "M": 1e6, "G": 1e9, "T": 1e12}
_BINARY = {"Ki": 1024.0, "KI": 1024.0, "ki": 1024.0, "Mi": 1024.0**2, "Gi": 1024.0**3, "Ti": 1024.0**4}


def parse_rate(text: str) -> float:
    """Parse a rate into bytes per second; ``0`` and ``unlimited`` mean uncapped and give 0.0.

    Units: ``B``/``byte`` (bytes) or ``bit``/``b`` (bits), optional ``/s``; prefixes k, M, G, T are
    powers of 1000 and Ki, Mi, Gi, Ti powers of 1024. A number needs its unit ("64" could be bytes
    or kilobytes: refused, not guessed); only 0 stands alone. At most ``MAX_RATE_BYTES_PER_S``, the
    wire's range, so a rate accepted here is never refused by the host.
    Examples: "64kB/s" → 64000.0, "512kbit/s" → 64000.0, "64KiB/s" → 65536.0, "8Mbit/s" → 1e6.

    Raises:
        ValueError: the text is not a rate; the message quotes it and says what units exist.
    """
    if not isinstance(text, str):
        raise ValueError(f"bandwidth rate must be a string like '64kB/s', got {text!r}")
    stripped = text.strip()
    if stripped.lower() in ("0", "unlimited", "none", "inf", "uncapped"):
        return 0.0
    if stripped.startswith("-"):
        raise ValueError(f"bandwidth rate {text!r} is negative; a rate is >= 0 (0 = uncapped)")
    match = _RATE_RE.match(stripped)
    if match is None:
        raise ValueError(f"cannot parse bandwidth rate {text!r} (units: {RATE_UNITS})")
    if match["unit"] is None and float(match["num"]) != 0.0:
        raise ValueError(f"bandwidth rate {text!r} has no unit (units: {RATE_UNITS})")
    try:
        value = float(match["num"]) * (10.0 ** int(match["exp"]) if match["exp"] else 1.0)
    except OverflowError:
        value = math.inf
    prefix = match["prefix"] or ""
    scale = _BINARY[prefix] if prefix.endswith("i") else _DECIMAL[prefix]
    unit = match["unit"] or "B"
    bits = unit in ("bit", "b", "bps")
    bytes_per_s = value * scale / (8.0 if bits else 1.0)
    if not math.isfinite(bytes_per_s) or bytes_per_s < 0.0:
        raise ValueError(f"bandwidth rate {text!r} is not a finite non-negative rate")
    if bytes_per_s > MAX_RATE_BYTES_PER_S:
        raise ValueError(
            f"bandwidth rate {text!r} is above the protocol's largest rate, 2^63-1 B/s (use 0 for uncapped)"
        )
    return bytes_per_s


def format_rate(bytes_per_s: float) -> str:
    """A short human form of a rate in bytes per second, e.g. 64000.0 → '64.0kB/s'; 0 → 'unlimited'."""
    if bytes_per_s <= 0.0:
        return "unlimited"
    for scale, prefix in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if bytes_per_s >= scale:
            return f"{bytes_per_s / scale:.1f}{prefix}B/s"
    return f"{bytes_per_s:.0f}B/s"


class TokenBucket:
    """A byte-rate limiter; a rate of 0 means unlimited.

    Args:
        rate_bytes_per_s: long-term rate (bytes/s), >= 0 (0 = no cap).
        burst_bytes: bucket size (bytes), > 0; the bucket starts full.
        now_s: the caller's clock at creation (seconds; any monotonic-enough clock).
    """

    __slots__ = ("_rate_bytes_per_s", "_burst_bytes", "_tokens", "_last_s")

    def __init__(self, rate_bytes_per_s: float, burst_bytes: float, now_s: float = 0.0) -> None:
        if not math.isfinite(rate_bytes_per_s) or rate_bytes_per_s < 0.0:
            raise ValueError(f"token bucket rate must be finite and >= 0 bytes/s, got {rate_bytes_per_s!r}")
        if not math.isfinite(burst_bytes) or burst_bytes <= 0.0:
            raise ValueError(f"token bucket burst must be finite and > 0 bytes, got {burst_bytes!r}")
        self._rate_bytes_per_s = float(rate_bytes_per_s)
        self._burst_bytes = float(burst_bytes)
        self._tokens = float(burst_bytes)
        self._last_s = float(now_s)

    @property
    def rate_bytes_per_s(self) -> float:
        return self._rate_bytes_per_s

    @property
    def burst_bytes(self) -> float:
        return self._burst_bytes

    @property
    def unlimited(self) -> bool:
        return self._rate_bytes_per_s == 0.0

    def _refill(self, now_s: float) -> None:
        # A clock that steps back mints nothing; the reference time only moves forward.
        if now_s > self._last_s:
            self._tokens = min(self._burst_bytes, self._tokens + (now_s - self._last_s) * self._rate_bytes_per_s)
            self._last_s = now_s

    def available(self, now_s: float) -> float:
        """Tokens (bytes) available at `now_s`; negative while paying back an oversized message."""
        if self.unlimited:
            return math.inf
        self._refill(now_s)
        return self._tokens

    def _needed(self, nbytes: float) -> float:
        # Oversized messages need a full bucket, not more than the bucket can ever hold.
        return min(float(nbytes), self._burst_bytes)

    def consume(self, nbytes: float, now_s: float) -> bool:
        """Take `nbytes` if the cap allows sending them now; False (nothing taken) otherwise."""
        if nbytes < 0:
            raise ValueError(f"cannot consume a negative byte count ({nbytes})")
        if self.unlimited:
            return True
        self._refill(now_s)
        if self._tokens >= self._needed(nbytes):
            self._tokens -= nbytes
            return True
        return False

    def force(self, nbytes: float, now_s: float) -> None:
        """Charge `nbytes` unconditionally (small control messages that must go out anyway)."""
        if self.unlimited:
            return
        self._refill(now_s)
        self._tokens -= nbytes

    def wait_time_s(self, nbytes: float, now_s: float) -> float:
        """Seconds from `now_s` until `consume(nbytes)` would succeed (0.0 if it would now)."""
        if self.unlimited:
            return 0.0
        self._refill(now_s)
        missing = self._needed(nbytes) - self._tokens
        return 0.0 if missing <= 0.0 else missing / self._rate_bytes_per_s

    def set_rate(self, rate_bytes_per_s: float, now_s: float, burst_bytes: float | None = None) -> None:
        """Change the rate (and optionally the burst) from `now_s` on; tokens already earned are kept."""
        if not math.isfinite(rate_bytes_per_s) or rate_bytes_per_s < 0.0:
            raise ValueError(f"token bucket rate must be finite and >= 0 bytes/s, got {rate_bytes_per_s!r}")
        self._refill(now_s)
        self._last_s = max(self._last_s, float(now_s))
        if burst_bytes is not None:
            if not math.isfinite(burst_bytes) or burst_bytes <= 0.0:
                raise ValueError(f"token bucket burst must be finite and > 0 bytes, got {burst_bytes!r}")
            self._burst_bytes = float(burst_bytes)
        if self.unlimited:
            # Leaving "unlimited" starts with a full bucket rather than an old debt.
            self._tokens = self._burst_bytes
        self._rate_bytes_per_s = float(rate_bytes_per_s)
        self._tokens = min(self._tokens, self._burst_bytes)

    def __repr__(self) -> str:
        return f"TokenBucket(rate_bytes_per_s={self._rate_bytes_per_s}, burst_bytes={self._burst_bytes})"
