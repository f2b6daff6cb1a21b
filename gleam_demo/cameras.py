"""The demo's cameras as the real world has them: 8-bit, each at its own exposure and colour gain.

Real webcams are 8-bit sRGB, each device exposes differently, and each has its own sensor gain and
white balance. By default every demo node gets an 8-bit synthetic camera (``ldr=1``), its own
exposure (``EXPOSURE_OFFSETS_STOPS`` around ``BASE_EXPOSURE``; the node knows it, as a webcam under
manual exposure does) and its own colour gain (``COLOUR_GAINS``; the node does not know it — its
peers estimate it, gleam_node.mapping.gains), and brackets: ``--bracket auto`` from its exposure
(gleam_node.capture.auto_bracket: as many exposures, at most 4 stops apart, as the target's
brightest and darkest pixels need, rolling: each new frame completes a cycle with the previous
ones), so a sun 8 or 16 stops above white is measured rather than clipped. ``bracket=N`` gives the
fixed bracket of before (N frames ``bracket_stops`` apart around the exposure).

Node k's settings are the k-th entry of each table (cycled); the lone node has node 0's. A user's
``exposure=`` option becomes every node's bracket middle; ``exposures=`` (a cycle of its own) is
refused while the demo brackets (``--bracket 1`` uses it), rather than one silently undoing the other.
``--camera-options ldr=0`` (HDR cameras) turns bracketing off; ``DemoConfig.bracket = 1``,
``vary_exposure = False``, ``vary_gain = False`` turn each part off.
"""

from __future__ import annotations

from dataclasses import dataclass

# The bracket's middle exposure: 1/32, so that 4 stops below (1/512) keeps the procedural sun
# (radiance ~250 x reflectance 0.85) under 8-bit white even at the largest gain below.
BASE_EXPOSURE = 1.0 / 32.0
EXPOSURE_OFFSETS_STOPS = (0.0, 0.5, -1.0)
COLOUR_GAINS = ((1.0, 1.0, 1.0), (0.6, 0.8, 1.3), (1.5, 1.1, 0.75))
DEFAULT_BRACKET: int | str = "auto"
DEFAULT_BRACKET_STOPS = 4.0


@dataclass(frozen=True)
class NodeCamera:
    """Camera-spec options (prepended; user options override), node flags, and the true colour gain."""

    options: tuple[str, ...]
    argv: tuple[str, ...]
    gain: tuple[float, float, float]


def _user_keys(camera_options: str) -> set[str]:
    return {part.split("=", 1)[0].strip() for part in camera_options.split(",") if "=" in part}


def _is_hdr(camera_options: str) -> bool:
    for part in camera_options.split(","):
        key, _, value = part.partition("=")
        if key.strip() == "ldr":
            return value.strip().lower() in ("0", "false", "off", "no")
    return False


def _brackets(bracket: int | str) -> bool:
    return bracket == "auto" or (isinstance(bracket, int) and bracket > 1)


def check_camera_options(camera_options: str, bracket: int | str) -> None:
    """ValueError (one line) for --camera-options that the demo's own exposure flags would undo."""
    if _brackets(bracket) and not _is_hdr(camera_options) and "exposures" in _user_keys(camera_options):
        raise ValueError(
            f"exposures= (an exposure cycle) and the demo's --bracket {bracket} would both set each "
            "frame's exposure; give --bracket 1 to use your cycle"
        )


def node_camera(
    index: int,
    camera_options: str,
    *,
    bracket: int | str = DEFAULT_BRACKET,
    bracket_stops: float = DEFAULT_BRACKET_STOPS,
    vary_exposure: bool = True,
    vary_gain: bool = True,
) -> NodeCamera:
    """Node ``index``'s camera realism (module docstring); ValueError as check_camera_options."""
    check_camera_options(camera_options, bracket)
    user = _user_keys(camera_options)
    options: list[str] = ["ldr=1"]
    gain = COLOUR_GAINS[index % len(COLOUR_GAINS)] if vary_gain else (1.0, 1.0, 1.0)
    if "gain" in user:
        from gleam_node.synthetic import SyntheticConfig

        gain = SyntheticConfig.from_options(camera_options).gain
    elif gain != (1.0, 1.0, 1.0):
        options.append("gain=" + ":".join(f"{g:g}" for g in gain))
    offset = EXPOSURE_OFFSETS_STOPS[index % len(EXPOSURE_OFFSETS_STOPS)] if vary_exposure else 0.0
    argv: list[str] = []
    if _brackets(bracket) and not _is_hdr(camera_options):
        exposure = BASE_EXPOSURE * 2.0**offset
        if "exposure" in user:
            # The user's exposure= is the bracket's middle (every node's), still bracketed.
            from gleam_node.synthetic import SyntheticConfig

            exposure = SyntheticConfig.from_options(camera_options).exposure
        argv += ["--bracket", str(bracket), "--bracket-stops", f"{bracket_stops:g}", "--exposure", f"{exposure:.6g}"]
    elif not ({"exposure", "exposures"} & user):
        # One exposure per frame: 1, the sky and walls well exposed (the sun clips).
        argv += ["--exposure", f"{2.0**offset:.6g}"]
    return NodeCamera(tuple(options), tuple(argv), gain)
