"""The node's one typed configuration (built by the CLI from flags, or by tests directly)."""

from __future__ import annotations

import pathlib
from dataclasses import dataclass, field
from typing import Literal

from gleam_node.policy import DEFAULT_POLICY, Policy, get_policy

KERNEL_BACKENDS = ("auto", "numba", "numpy", "numpy-first")
LIST_ENCODINGS = ("auto", "hpx_lc_rice", "oct16_rgb9e5")

OutputFrame = Literal["target", "y_up"]


@dataclass(frozen=True)
class NodeConfig:
    """Everything one ``gleam-node run`` needs; times carry their unit in the name.

    ``host`` None runs standalone; ``"auto"`` finds the host of the target over mDNS/DNS-SD
    (gleam_node.discovery), listening for ``discovery_timeout_s``. Rates are bytes/s, 0 = uncapped; the downlink cap defaults to the
    uplink cap (the thesis's one "network bandwidth"). ``seconds``/``frames``/``once`` bound the run
    (none of them: run until a signal).
    """

    camera: str
    node_id: str
    policy: Policy = field(default_factory=lambda: get_policy(DEFAULT_POLICY))
    target_path: pathlib.Path | None = None
    ball: str | None = None  # --ball auto|X,Y,R: a chrome ball without a marker (camera frame)
    intrinsics_path: pathlib.Path | None = None
    fov_deg: float | None = None
    camera_size: tuple[int, int] | None = None
    camera_fps: float | None = None
    host: str | None = None
    host_ready_file: pathlib.Path | None = None
    host_ready_timeout_s: float = 10.0
    discovery_timeout_s: float = 2.0
    bandwidth_bytes_per_s: float = 0.0
    downlink_bytes_per_s: float | None = None
    out_dir: pathlib.Path | None = None
    seconds: float | None = None
    frames: int | None = None
    once: bool = False
    output_frame: OutputFrame = "target"
    curve_secret_key: pathlib.Path | None = None
    curve_server_key: pathlib.Path | None = None
    heartbeat_interval_ms: int = 1000
    heartbeat_timeout_ms: int = 3000
    status_interval_s: float = 5.0
    stats_interval_s: float = 1.0
    write_interval_s: float = 1.0
    camera_retry_s: float = 1.0
    max_store_samples: int = 200_000
    # numba | numpy | auto: numpy for --once (a single shot would spend ~0.3 s importing numba and
    # loading its kernels, more than the numpy kernels take on a photo), numba otherwise
    kernels: str = "auto"
    # "numpy-first": numba once this file exists (another process compiled the kernels; None: at once)
    kernels_ready_file: pathlib.Path | None = None
    quality: bool = True  # synthetic cameras: compare with ground truth in stats.json
    quality_interval_s: float = 2.0
    exposure: float | None = None  # manual camera exposure (driver units); None: auto / the file's EXIF
    bracket: int = 1  # frames merged into one HDR frame per update (gleam_node.capture.bracket)
    bracket_stops: float | None = None  # drive the camera's exposure over the bracket, stops apart
    bracket_auto: bool = False  # --bracket auto: the exposures the target needs (capture.auto_bracket)
    response_path: pathlib.Path | None = None  # camera response JSON (default: sRGB)
    peer_gains: bool = True  # scale peers' samples by their estimated relative gain (mapping.gains)
    no_samples_warn_s: float = 5.0  # warn (once per dry spell) after this long without a sampled frame
    # The block encoding of our lists: "auto" = the densest the host takes (its Welcome says which);
    # "oct16_rgb9e5" (8 bytes a sample) or "hpx_lc_rice" (3-4.5 bytes) when the host takes it.
    list_encoding: str = "auto"

    @property
    def kernel_backend(self) -> str:
        """The kernels this run starts on: "numba" or "numpy" (``kernels`` with "auto" resolved;
        "numpy-first" starts on numpy and switches to numba once they are loaded, NodeRuntime)."""
        if self.kernels == "numpy-first":
            return "numpy"
        if self.kernels == "auto":
            return "numpy" if self.once else "numba"
        return self.kernels

    @property
    def effective_downlink_bytes_per_s(self) -> float:
        if self.downlink_bytes_per_s is None:
            return self.bandwidth_bytes_per_s
        return self.downlink_bytes_per_s

    def __post_init__(self) -> None:
        _check_exposure_flags(str(self.camera), self.exposure, self.bracket, self.bracket_stops, self.bracket_auto)
        if self.list_encoding not in LIST_ENCODINGS:
            raise ValueError(f"--list-encoding must be one of {', '.join(LIST_ENCODINGS)}, got {self.list_encoding!r}")
        if self.kernels not in KERNEL_BACKENDS:
            raise ValueError(f"--kernels must be one of {', '.join(KERNEL_BACKENDS)}, got {self.kernels!r}")
        if self.seconds is not None and not self.seconds > 0:
            raise ValueError(f"--seconds must be > 0, got {self.seconds}")
        if self.frames is not None and self.frames < 1:
            raise ValueError(f"--frames must be >= 1, got {self.frames}")
        if self.bandwidth_bytes_per_s < 0:
            raise ValueError(f"--bandwidth must be >= 0 bytes/s, got {self.bandwidth_bytes_per_s}")
        if self.fov_deg is not None and not 1.0 <= self.fov_deg <= 179.0:
            raise ValueError(f"--fov-deg must be in [1, 179], got {self.fov_deg}")
        if (self.curve_secret_key is None) != (self.curve_server_key is None):
            raise ValueError("--curve-secret-key and --curve-server-key must be given together")
        for name in (
            "status_interval_s",
            "stats_interval_s",
            "camera_retry_s",
            "quality_interval_s",
            "no_samples_warn_s",
            "discovery_timeout_s",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"NodeConfig.{name} must be > 0")
        if self.ball is not None and self.target_path is not None:
            raise ValueError("--ball and --target are exclusive (a target file knows its object's pose)")
        if self.ball is not None and self.output_frame != "target":
            raise ValueError("--frame y-up needs a marker target; with --ball the map is in the camera frame")
        if self.write_interval_s < 0:
            raise ValueError("NodeConfig.write_interval_s must be >= 0")


def _check_exposure_flags(
    camera: str, exposure: float | None, bracket: int, bracket_stops: float | None, auto: bool = False
) -> None:
    """ValueError (one line) for exposure flags that would silently undo each other at run time."""
    scheme, _, options = camera.partition(":")
    live = camera.isdigit() or "://" in camera
    if scheme == "synthetic":
        keys = {part.split("=", 1)[0].strip() for part in options.split(",") if "=" in part}
        if "exposures" in keys and (exposure is not None or bracket_stops is not None or auto):
            flag = "--exposure" if exposure is not None else "--bracket auto" if auto else "--bracket-stops"
            raise ValueError(
                f"{flag} would override the synthetic camera's exposures= cycle on every frame; give one or the other"
            )
    elif auto and not live:
        raise ValueError(
            f"--bracket auto drives the camera's exposure: it needs a webcam, a stream or the synthetic "
            f"camera, not {camera!r} (photos are merged N by N: --bracket N)"
        )
    elif auto and exposure is None:
        raise ValueError(
            "--bracket auto on a webcam or stream needs --exposure E (where to start, in the driver's units)"
        )
    if auto:
        return
    if live and bracket > 1 and bracket_stops is None:
        raise ValueError(
            f"--bracket {bracket} on a webcam or stream needs --bracket-stops S (and --exposure E): "
            "without them every frame has the camera's own exposure and no bracket can be merged"
        )
