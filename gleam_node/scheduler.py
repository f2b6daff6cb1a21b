"""Bandwidth-capped choice of samples per list, with AIMD adaptation (thesis §4.1.1). Sans-IO.

With a link cap ``B`` and update interval ``U`` a node may put at most ``B·U`` bytes on its uplink
per update: ``S_bytes / U ≤ B``. A host that relays every list to the other ``N−1`` nodes of the
target (``gleam-host --forward all``) makes each node's downlink carry ``(N−1)·S_bytes / U`` when
every node sends lists of the same size at the same cadence; that must fit the downlink cap too.
A host that selects (``--forward select``, its Welcome says so) fills each downlink itself with what
that node lacks, so then only the uplink bounds our lists. ``S_bytes`` is the encoded size of a
SampleList on the wire (``protocol.list_wire_bytes``: topic frame + msgpack body, with the most
solid-angle runs and a gain report on the current peers): exact for oct16_rgb9e5 blocks, so
framing is paid for, not estimated; a dense block's size is estimated from our recent lists.

A fraction ``headroom`` of each cap is kept free (heartbeats, jitter of the update clock) so the
uplink token bucket never has to hold a list back and lists are not dropped.

When the link delivers less than it was declared to (lists dropped for bandwidth, a growing send
queue, send latency beyond the update interval, or the host reporting lists dropped on their way to
us, or ours dropped over our ingress budget there) the scheduler multiplies its budget by
``decrease_factor`` (multiplicative decrease, at most once per ``holdoff_s``), then adds
``increase_per_s`` of the full budget per second while the link is clean (additive increase:
probing back up). With no declared cap the same scale applies to the policy's list size. Every quantity is a function
of the inputs and ``now_s``: no clocks, no I/O.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from gleam_node.policy import Policy

log = logging.getLogger(__name__)

ListBytes = Callable[[int], int]


def wire_size_function(
    *,
    node_id: str,
    target_id: str,
    peers: Callable[[], Iterable[str]] = tuple,
    encoding: Callable[[], str] | None = None,
    estimate=None,
) -> ListBytes:
    """``count -> bytes`` a SampleList of ``count`` samples from this node can take on the wire, its
    solid-angle runs and a gain report on the current ``peers()`` included
    (gleam_node.sample_lists.list_wire_bytes_bound: exact for oct16_rgb9e5 but for fewer runs than
    the most; for the ``encoding()`` in use, a dense block as the BlockSizeEstimate ``estimate``
    expects it)."""
    from gleam_node.sample_lists import list_wire_bytes_bound

    def list_bytes(count: int) -> int:
        return list_wire_bytes_bound(
            count,
            node_id=node_id,
            target_id=target_id,
            peers=peers(),
            encoding=None if encoding is None else encoding(),
            estimate=estimate,
        )

    return list_bytes


def max_count_within(budget_bytes: float, list_bytes: ListBytes, upper: int) -> int:
    """Largest ``s`` in [0, upper] with ``list_bytes(s) <= budget_bytes`` (0 when even an empty list
    is too big). ``list_bytes`` must be non-decreasing (it is: a longer block never encodes shorter).
    Binary search, so the exact size including msgpack's length prefixes is honoured."""
    if upper <= 0 or not budget_bytes >= list_bytes(1):
        return 0
    if list_bytes(upper) <= budget_bytes:
        return upper
    lo, hi = 1, upper  # list_bytes(lo) fits, list_bytes(hi) does not
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if list_bytes(mid) <= budget_bytes:
            lo = mid
        else:
            hi = mid
    return lo


@dataclass(frozen=True, slots=True)
class LinkCaps:
    """Declared link capacity in bytes/s (0 = uncapped) and the fraction kept free."""

    uplink_bytes_per_s: float = 0.0
    downlink_bytes_per_s: float = 0.0
    headroom: float = 0.10

    def __post_init__(self) -> None:
        for name in ("uplink_bytes_per_s", "downlink_bytes_per_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"LinkCaps: {name}={v!r} must be a finite number >= 0")
        if not 0.0 <= self.headroom < 1.0:
            raise ValueError(f"LinkCaps: headroom={self.headroom!r} must be in [0, 1)")


@dataclass(frozen=True, slots=True)
class Budget:
    """The per-list budget for one update."""

    samples_per_list: int
    list_bytes: int  # wire bytes of a list with samples_per_list samples (0 when nothing is sent)
    budget_bytes: float  # bytes allowed per list (inf when uncapped)
    limited_by: str  # "policy", "uplink", "downlink", "protocol" or "backoff" (uncapped, scaled)


def budget_for(
    policy: Policy,
    caps: LinkCaps,
    *,
    nodes: int,
    list_bytes: ListBytes,
    scale: float = 1.0,
    max_samples: int | None = None,
    relay_selects: bool = False,
) -> Budget:
    """Samples per list S for ``nodes`` live nodes on the target (this one included).

    Guarantees, for the returned S > 0:
    ``list_bytes(S) / U <= scale·(1−headroom)·B_up`` and
    ``(nodes−1)·list_bytes(S) / U <= scale·(1−headroom)·B_down`` (caps of 0 are not constraints;
    the downlink is none either when the host selects what each downlink carries,
    ``relay_selects``: it fills ours with what we lack of everyone's full lists),
    ``S <= policy.samples_per_list`` and ``S <= max_samples``; S is the largest such count.
    With no cap at all, S is ``scale`` of that upper bound (at least 1).
    """
    if nodes < 1:
        raise ValueError(f"budget_for: nodes={nodes} must be >= 1 (this node counts)")
    if not 0.0 < scale <= 1.0:
        raise ValueError(f"budget_for: scale={scale!r} must be in (0, 1]")
    u_s = policy.update_interval_s
    usable = scale * (1.0 - caps.headroom)
    upper = policy.samples_per_list
    limited_by = "policy"
    if max_samples is not None and max_samples < upper:
        upper, limited_by = max_samples, "protocol"
    budget = math.inf
    if caps.uplink_bytes_per_s > 0:
        budget = caps.uplink_bytes_per_s * usable * u_s
        bound = "uplink"
    if caps.downlink_bytes_per_s > 0 and nodes >= 2 and not relay_selects:
        down = caps.downlink_bytes_per_s * usable * u_s / (nodes - 1)
        if down < budget:
            budget, bound = down, "downlink"
    if math.isfinite(budget):
        s = max_count_within(budget, list_bytes, upper)
        if s < upper:
            limited_by = bound
    else:
        # No declared cap to scale: a backed-off node (e.g. its lists over the host's budget) sends
        # that fraction of its list instead.
        s = max(1, int(scale * upper)) if upper > 0 else 0
        if s < upper:
            limited_by = "backoff"
    return Budget(
        samples_per_list=s, list_bytes=list_bytes(s) if s > 0 else 0, budget_bytes=budget, limited_by=limited_by
    )


@dataclass(frozen=True, slots=True)
class LinkObservation:
    """What the transport saw, as cumulative counters (the scheduler takes differences).

    ``nodes``: live nodes on the target including this one (len(peers) + 1).
    ``dropped_for_bandwidth``: lists our uplink dropped (send queue full / over the bucket).
    ``host_dropped_for_us``: lists the host dropped on their way to us (HostHeartbeat).
    ``host_dropped_from_us``: our own lists the host dropped over our ingress budget (HostHeartbeat).
    ``send_queue_lists``: lists waiting to be sent right now.
    ``send_latency_s``: recent publish → socket latency (None when nothing was sent yet).
    ``relay_selects``: the host chooses what each downlink carries (Welcome.forward "select"), so
    the downlink does not limit our lists.
    """

    nodes: int = 1
    dropped_for_bandwidth: int = 0
    host_dropped_for_us: int = 0
    send_queue_lists: int = 0
    send_latency_s: float | None = None
    host_dropped_from_us: int = 0
    relay_selects: bool = False


@dataclass(frozen=True, slots=True)
class Decision:
    budget: Budget
    scale: float
    congested: bool
    reason: str  # why the scale changed this time ("" when it did not)

    @property
    def samples_per_list(self) -> int:
        return self.budget.samples_per_list


@dataclass(slots=True)
class Scheduler:
    """AIMD around :func:`budget_for`. Call :meth:`update` once per update interval with the time
    and the link's counters; it returns the samples per list to send."""

    policy: Policy
    caps: LinkCaps
    list_bytes: ListBytes
    max_samples: int | None = None
    decrease_factor: float = 0.7
    increase_per_s: float = 0.1
    min_scale: float = 0.05
    holdoff_s: float = 1.0
    scale: float = 1.0
    _last: LinkObservation | None = field(default=None, repr=False)
    _last_now_s: float | None = field(default=None, repr=False)
    _last_decrease_s: float = field(default=-math.inf, repr=False)
    decreases: int = 0

    def __post_init__(self) -> None:
        if not 0.0 < self.decrease_factor < 1.0:
            raise ValueError(f"Scheduler: decrease_factor={self.decrease_factor!r} must be in (0, 1)")
        if not 0.0 < self.min_scale <= 1.0:
            raise ValueError(f"Scheduler: min_scale={self.min_scale!r} must be in (0, 1]")

    def congestion_reason(self, obs: LinkObservation) -> str:
        """Why ``obs`` says the link delivers less than declared ('' when it does not)."""
        prev = self._last
        u_s = self.policy.update_interval_s
        if prev is not None and obs.dropped_for_bandwidth > prev.dropped_for_bandwidth:
            return f"uplink dropped {obs.dropped_for_bandwidth - prev.dropped_for_bandwidth} list(s)"
        if prev is not None and obs.host_dropped_for_us > prev.host_dropped_for_us:
            return f"host dropped {obs.host_dropped_for_us - prev.host_dropped_for_us} list(s) for us"
        if prev is not None and obs.host_dropped_from_us > prev.host_dropped_from_us:
            return f"host dropped {obs.host_dropped_from_us - prev.host_dropped_from_us} of our list(s) over our budget"
        # One list in flight is normal; two or more waiting means we produce faster than it drains.
        if obs.send_queue_lists >= 2:
            return f"send queue holds {obs.send_queue_lists} lists"
        if obs.send_latency_s is not None and obs.send_latency_s > u_s:
            return f"send latency {obs.send_latency_s * 1e3:.0f} ms > update interval"
        return ""

    def update(self, now_s: float, obs: LinkObservation) -> Decision:
        reason = self.congestion_reason(obs)
        changed = ""
        if reason:
            if now_s - self._last_decrease_s >= self.holdoff_s:
                self.scale = max(self.min_scale, self.scale * self.decrease_factor)
                self._last_decrease_s = now_s
                self.decreases += 1
                changed = reason
                log.info("backing off to %.0f%% of the link budget: %s", self.scale * 100, reason)
        elif self._last_now_s is not None and self.scale < 1.0:
            dt_s = max(0.0, now_s - self._last_now_s)
            self.scale = min(1.0, self.scale + self.increase_per_s * dt_s)
            if self.scale == 1.0:
                changed = "probed back to the full budget"
        self._last = obs
        self._last_now_s = now_s
        budget = budget_for(
            self.policy,
            self.caps,
            nodes=max(1, obs.nodes),
            list_bytes=self.list_bytes,
            scale=self.scale,
            max_samples=self.max_samples,
            relay_selects=obs.relay_selects,
        )
        return Decision(budget=budget, scale=self.scale, congested=bool(reason), reason=changed)


__all__ = [
    "Budget",
    "Decision",
    "LinkCaps",
    "LinkObservation",
    "Scheduler",
    "budget_for",
    "max_count_within",
    "wire_size_function",
]
