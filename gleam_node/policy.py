"""Situation-driven policies (thesis §4.2): named, registered, loaded from TOML.

A policy fixes the four knobs of the thesis's Table 6.1 — samples per list, pixel skip factor,
sample max age and update interval — plus the two composition knobs the thesis leaves implicit:
the cubemap face resolution and the IDW neighbourhood radius.

How each priority spends its budget (§4.2):

* **resolution** keeps every sample younger than ``max_age_ms`` and, when the network budget is
  smaller than the list, sends the densest part (the list is ordered centre-outward, so the head).
* **coverage** spreads a fixed budget over a wider angle by *skipping*: pixels are skipped at
  sampling time (``skip_pixels``) and, when the network budget is smaller than the list, the list is
  thinned by an even stride over its whole length instead of being truncated to the centre.
* **freshness** purges everything older than its (short) age, so the map holds only the newest
  samples; like resolution it sends the head of the list.

Face size and IDW radius per preset (the thesis does not give them): a single viewpoint of a mirror
sphere covers about half the sphere, i.e. ``3 R^2`` texels, so a list of ``S`` samples leaves
``3 R^2 / S`` texels per sample and a mean spacing of ``sqrt(3 R^2 / S)`` texels. The IDW radius is
chosen near that spacing so that neighbourhoods overlap (the rest is nearest-neighbour fill), and
R is the largest power of two that keeps the spacing at ≲ 3 texels for the preset's own list:

=============  ====  ====  ===========================  =====
preset           S     R    texels/sample (1 view)      radius
=============  ====  ====  ===========================  =====
resolution-1   4000   128   12.3 (spacing 3.5)            3
resolution-2   2000    64    6.1 (spacing 2.5)            2
coverage-3     4000    64    3.1 (spread wider by skip)   2
coverage-4      800    32    3.8 (spacing 2.0)            2
freshness-5     800    32    3.8 (spacing 2.0)            1
freshness-6     400    16    1.9 (spacing 1.4)            1
=============  ====  ====  ===========================  =====

Freshness keeps the radius at 1: it composes few samples and its point is a cheap, fast update.

Three fields choose between the thesis's behaviour and gleam's (defaults: gleam's):

* ``sample_order``: which samples of a frame go into the list sent to peers. "spread" picks them
  evenly over the directions the object shows, a different choice every frame
  (``gleam_node.sampling.order``); "centre" is the thesis's centre-out order over the skip grid.
  "auto" (default): spread for coverage, centre for resolution (the dense centre) and freshness.
* ``own_map``: "frame" (default) composes the node's own map from every usable pixel of its newest
  frame (plus the peers' lists), the list only governs what travels; "list" composes from the
  node's own sent lists, as the thesis did.
* ``composition``: "mean" (default) texel means weighted by solid angle + IDW into empty texels +
  push-pull fill; "thesis" IDW + nearest-neighbour fill (``gleam_node.mapping.compose``).

``policy.thesis()`` is the same preset with all three set the thesis's way (Table 6.2, Figure 4.1).
"""

from __future__ import annotations

import dataclasses
import logging
import pathlib
import tomllib
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from gleam_node.mapping import cubemap

log = logging.getLogger(__name__)

Priority = Literal["resolution", "coverage", "freshness"]
PRIORITIES: tuple[str, ...] = ("resolution", "coverage", "freshness")

# Upper bounds that keep a user's policy file from asking for something the node cannot do.
MAX_RADIUS_TEXELS = 16
MAX_SAMPLES_PER_LIST_POLICY = 200_000
SAMPLE_ORDERS = ("auto", "spread", "centre")
OWN_MAPS = ("frame", "list")
COMPOSITIONS = ("mean", "thesis")
# The own map from the whole frame visits at most this many pixels per texel of the map (more add
# nothing to a texel mean); beyond it the frame is sampled on an even stride.
OWN_FRAME_SAMPLES_PER_TEXEL = 64


class PolicyError(ValueError):
    """A policy name or policy file is invalid; the message names what and where."""


@dataclass(frozen=True, slots=True)
class Policy:
    """One quality trade-off (thesis Table 6.1 plus composition parameters).

    ``samples_per_list`` is the most samples the node takes from one frame (and the most it sends in
    one list; the bandwidth scheduler may send fewer). ``skip_pixels`` is the thesis's skipping
    factor: 0 samples every pixel of the object, k samples every (k+1)-th. ``max_age_ms``: samples
    older than this leave the store. ``update_interval_ms``: the period of capture → compose.
    """

    name: str
    priority: Priority
    samples_per_list: int
    skip_pixels: int
    max_age_ms: int
    update_interval_ms: int
    face_size: int
    radius_texels: int
    description: str = ""
    sample_order: str = "auto"
    own_map: str = "frame"
    composition: str = "mean"

    def __post_init__(self) -> None:
        where = f"policy {self.name!r}"
        if not self.name or not isinstance(self.name, str):
            raise PolicyError("policy: name must be a non-empty string")
        if self.priority not in PRIORITIES:
            raise PolicyError(f"{where}: priority {self.priority!r} is not one of {', '.join(PRIORITIES)}")
        _check_int(where, "samples_per_list", self.samples_per_list, 1, MAX_SAMPLES_PER_LIST_POLICY)
        _check_int(where, "skip_pixels", self.skip_pixels, 0, 64)
        _check_int(where, "max_age_ms", self.max_age_ms, 1, 3_600_000)
        _check_int(where, "update_interval_ms", self.update_interval_ms, 10, 600_000)
        _check_int(where, "face_size", self.face_size, cubemap.MIN_FACE_SIZE, cubemap.MAX_FACE_SIZE)
        _check_int(where, "radius_texels", self.radius_texels, 0, min(MAX_RADIUS_TEXELS, self.face_size))
        for field, value, allowed in (
            ("sample_order", self.sample_order, SAMPLE_ORDERS),
            ("own_map", self.own_map, OWN_MAPS),
            ("composition", self.composition, COMPOSITIONS),
        ):
            if value not in allowed:
                raise PolicyError(f"{where}: {field} {value!r} is not one of {', '.join(allowed)}")

    @property
    def list_order(self) -> str:
        """The order a list's samples are chosen in: "spread" or "centre" ("auto" resolved)."""
        if self.sample_order != "auto":
            return self.sample_order
        return "spread" if self.priority == "coverage" else "centre"

    @property
    def max_own_frame_samples(self) -> int:
        """Most pixels of one frame the own map uses (``OWN_FRAME_SAMPLES_PER_TEXEL`` per texel)."""
        return OWN_FRAME_SAMPLES_PER_TEXEL * 6 * self.face_size * self.face_size

    def thesis(self) -> Policy:
        """This policy with the thesis's sampling and composition (centre order, own map from the
        sent lists, IDW + nearest-neighbour fill): what Table 6.2 and Figure 4.1 measured."""
        return dataclasses.replace(
            self, name=f"{self.name}-thesis", sample_order="centre", own_map="list", composition="thesis"
        )

    @property
    def update_interval_s(self) -> float:
        return self.update_interval_ms / 1000.0

    @property
    def max_age_s(self) -> float:
        return self.max_age_ms / 1000.0

    @property
    def max_compose_samples(self) -> int | None:
        """Most samples handed to composition per update (None = everything within the age).

        Resolution and coverage keep everything within their age (§4.2.1); freshness is bounded by
        its short age already. None means the store's own cap applies.
        """
        return None

    def thin_indices(self, count: int, budget: int) -> np.ndarray:
        """Indices (K,) int64, K = min(count, budget), of the samples to send from a list of
        ``count`` samples in the policy's ``list_order``.

        A spread list is coverage-first, so its head is the widest subset: the first ``budget``.
        A centre-out list under coverage priority keeps its angular spread by an even stride over
        the whole list (the thesis); the other priorities keep the dense centre, the head.
        """
        if count < 0 or budget < 0:
            raise ValueError(f"thin_indices: count={count} and budget={budget} must be >= 0")
        k = min(count, budget)
        if k == count:
            return np.arange(count, dtype=np.int64)
        if self.priority == "coverage" and self.list_order == "centre" and k > 0:
            # floor(i * count / k) is strictly increasing and spans [0, count) evenly.
            return (np.arange(k, dtype=np.int64) * count) // k
        return np.arange(k, dtype=np.int64)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _check_int(where: str, field: str, value: Any, lo: int, hi: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        raise PolicyError(f"{where}: {field} must be an integer, got {value!r}")
    if not lo <= value <= hi:
        raise PolicyError(f"{where}: {field}={value} is outside [{lo}, {hi}]")


_REGISTRY: dict[str, Policy] = {}


def register_policy(policy: Policy, *, replace: bool = False) -> Policy:
    """Make ``policy`` available by name (``--policy NAME``)."""
    if policy.name in _REGISTRY and not replace:
        raise PolicyError(f"policy {policy.name!r} is already registered")
    _REGISTRY[policy.name] = policy
    return policy


def policy_names() -> tuple[str, ...]:
    return tuple(_REGISTRY)


def get_policy(name: str) -> Policy:
    """The registered policy called ``name``; PolicyError naming the known ones otherwise."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise PolicyError(f"unknown policy {name!r}; known: {', '.join(_REGISTRY)}") from None


# Thesis Table 6.1, policies 1-6, with face size / radius chosen as in the module docstring.
PRESETS: dict[str, Policy] = {
    p.name: register_policy(p)
    for p in (
        Policy(
            "resolution-1",
            "resolution",
            4000,
            0,
            1000,
            1000,
            128,
            3,
            "Table 6.1 policy 1: all samples, 1 s age, 1 s updates",
        ),
        Policy(
            "resolution-2",
            "resolution",
            2000,
            0,
            1000,
            500,
            64,
            2,
            "Table 6.1 policy 2: all samples, 1 s age, 0.5 s updates",
        ),
        Policy(
            "coverage-3",
            "coverage",
            4000,
            1,
            500,
            1000,
            64,
            2,
            "Table 6.1 policy 3: skip 1 pixel to widen 4000 samples, 1 s updates",
        ),
        Policy(
            "coverage-4",
            "coverage",
            800,
            2,
            500,
            200,
            32,
            2,
            "Table 6.1 policy 4: skip 2 pixels to widen 800 samples, 0.2 s updates",
        ),
        Policy(
            "freshness-5", "freshness", 800, 0, 25, 200, 32, 1, "Table 6.1 policy 5: purge after 25 ms, 0.2 s updates"
        ),
        Policy(
            "freshness-6", "freshness", 400, 1, 25, 100, 16, 1, "Table 6.1 policy 6: purge after 25 ms, 0.1 s updates"
        ),
    )
}

# Balanced: wide coverage at 5 updates/s, well within 64 kB/s for a handful of peers.
DEFAULT_POLICY = "coverage-4"

_FIELDS = {f.name for f in dataclasses.fields(Policy)}
_OPTIONAL_FIELDS = {"description", "sample_order", "own_map", "composition"}


def policy_from_mapping(data: dict[str, Any], *, where: str) -> Policy:
    """A Policy from a mapping (a TOML table). ``base = "preset-name"`` starts from a preset and
    overrides only the fields given. Unknown keys are an error (typos must not pass silently)."""
    data = dict(data)
    base_name = data.pop("base", None)
    unknown = sorted(set(data) - _FIELDS)
    if unknown:
        raise PolicyError(
            f"{where}: unknown policy key(s) {', '.join(unknown)}; allowed: base, {', '.join(sorted(_FIELDS))}"
        )
    if base_name is not None:
        if not isinstance(base_name, str):
            raise PolicyError(f"{where}: base must be a preset name string")
        try:
            base = get_policy(base_name)
        except PolicyError as exc:
            raise PolicyError(f"{where}: {exc}") from None
        fields = base.to_dict()
        fields.update(data)
        if "name" not in data:
            fields["name"] = f"{base_name}-custom"
    else:
        missing = sorted(_FIELDS - _OPTIONAL_FIELDS - set(data))
        if missing:
            raise PolicyError(f"{where}: missing policy key(s) {', '.join(missing)} (or give base = PRESET)")
        fields = data
    try:
        return Policy(**fields)
    except PolicyError as exc:
        raise PolicyError(f"{where}: {exc}") from None
    except TypeError as exc:  # pragma: no cover - guarded by the key check above
        raise PolicyError(f"{where}: {exc}") from None


def load_policy_file(path: str | pathlib.Path) -> Policy:
    """Read a policy from TOML: either top-level keys or a ``[policy]`` table.

    Raises PolicyError (a ValueError) with the path for a missing file, bad TOML or bad values.
    """
    path = pathlib.Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise PolicyError(f"{path}: cannot read policy file ({exc.strerror or exc})") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise PolicyError(f"{path}: invalid TOML: {exc}") from None
    table = doc.get("policy", doc)
    if not isinstance(table, dict):
        raise PolicyError(f"{path}: [policy] must be a table")
    return policy_from_mapping(table, where=str(path))


def retention_window_s(policy: Policy) -> float:
    """Longest a lighting change can persist in the composed map: a sample is used while it is
    younger than max age, and the map is recomposed once per update interval."""
    return policy.max_age_s + policy.update_interval_s


def nominal_rate_bytes_per_s(policy: Policy, bytes_per_sample: float) -> float:
    """Payload rate of full lists at the policy's cadence (no framing), bytes/s."""
    return policy.samples_per_list * bytes_per_sample / policy.update_interval_s


__all__ = [
    "COMPOSITIONS",
    "DEFAULT_POLICY",
    "OWN_MAPS",
    "PRESETS",
    "PRIORITIES",
    "Policy",
    "PolicyError",
    "SAMPLE_ORDERS",
    "get_policy",
    "load_policy_file",
    "nominal_rate_bytes_per_s",
    "policy_from_mapping",
    "policy_names",
    "register_policy",
    "retention_window_s",
]
