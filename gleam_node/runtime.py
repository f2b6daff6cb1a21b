"""The node's asyncio runtime: capture → pose → sample → publish → receive → compose → outputs.

One update per policy interval, on a deadline schedule. The event loop only schedules; capture,
pose, sampling and composition run on one worker thread (numba kernels release the GIL) and outputs,
quality and stats.json are written by a background task on another (gleam_node.worker: a thread
each, so a malloc arena each; a stop does not wait for a long stage call), so the HostLink's
heartbeats and socket I/O never stall behind them. Each update reads one frame, and gleam_node.capture.camera's live sources keep
only the newest one, so frames that arrive while the node is busy are dropped, never queued; an
update that overruns its slot makes the loop skip the missed slots (counted) instead of catching up
with a burst. Between slots the map is also recomposed when peers' lists arrive (at most once per
half interval), as the thesis's map "updates on every newly processed list of samples" (§3.3): with
an age shorter than the interval (coverage-3, freshness-5/6) a peer's list would otherwise expire
before the next own update whenever the two nodes' update phases are far apart.

Faults: a camera that ends or fails is reported and retried while the last cubemap stays (see
FrameFeed); a lost marker gives no samples, so the old ones age out of the map (which is then kept,
not blanked); a lost host leaves the node composing alone while HostLink re-joins by itself.

Time: every sample carries its capture time in unix seconds. An update's *map time* is the capture
time of the frame it sampled (or the wall clock when it sampled nothing), and sample ages are
measured against it — so a sample's own processing latency never counts against a 25 ms freshness
budget, while a peer's list is as old as its capture. Peer capture times are on the peer's clock;
a time in our future is clamped to its arrival time so a fast peer clock cannot make a list
immortal.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import pathlib
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from gleam_node.config import NodeConfig
from gleam_node.heap import release_freed_heap
from gleam_node.policy import Policy
from gleam_node.scheduler import Decision, LinkCaps, LinkObservation, Scheduler, wire_size_function
from gleam_node.worker import StageWorker, Stopped

log = logging.getLogger(__name__)

STATS_FILE = "stats.json"
QUALITY_FACE_SIZE = 32
SAME_VIEW_DEG = 1.0  # an older own list seen from within this of the newest frame's viewpoint is the same view


class RunningStat:
    """Mean and sample standard deviation (Welford), plus count and max; values in ms."""

    __slots__ = ("n", "_mean", "_m2", "max")

    def __init__(self) -> None:
        self.n = 0
        self._mean = 0.0
        self._m2 = 0.0
        self.max = 0.0

    def add(self, x: float) -> None:
        self.n += 1
        d = x - self._mean
        self._mean += d / self.n
        self._m2 += d * (x - self._mean)
        self.max = max(self.max, x)

    @property
    def mean(self) -> float:
        return self._mean if self.n else float("nan")

    @property
    def sd(self) -> float:
        return math.sqrt(self._m2 / (self.n - 1)) if self.n > 1 else 0.0

    def to_dict(self) -> dict[str, float | int | None]:
        if not self.n:
            return {"n": 0, "mean": None, "sd": None, "max": None}
        return {"n": self.n, "mean": round(self.mean, 4), "sd": round(self.sd, 4), "max": round(self.max, 4)}


@dataclass(frozen=True)
class _Snapshot:
    """The map as of one update (all parts immutable), handed to the background writer."""

    result: Any
    selection: Any
    map_time_s: float | None
    scene_time_s: float | None


@dataclass(frozen=True)
class UpdateRecord:
    """What one update produced (handed to ``on_update`` observers, e.g. tests and the bench)."""

    index: int
    started_s: float  # time.perf_counter() when the update began (intervals between updates)
    map_time_s: float  # unix s
    scene_time_s: float | None  # synthetic cameras: the scene clock of the sampled frame
    sampled: int  # own samples taken this update
    sent: int  # samples put in this update's list (0 when none was published)
    received_lists: int
    composed_samples: int
    faces: np.ndarray | None  # (6, R, R, 3) float32, None when nothing was composed yet
    times_ms: dict[str, float]
    pose_ok: bool
    decision: Decision | None
    trigger: str = "own"  # "own": a capture slot; "peer": recomposed because peers' lists arrived


class SourceEnded(Exception):
    """A finite camera source can give no more frames; the run ends with this one-line message.

    ``exit_code``: 2 when the input can never work (bad input), 1 when it stopped working.
    """

    def __init__(self, message: str, *, exit_code: int) -> None:
        super().__init__(message)
        self.exit_code = exit_code


class FrameFeed:
    """Newest-frame access to a CameraSource, with retry on failure (one read per update).

    gleam_node.capture.camera's live sources (webcams, streams, the synthetic camera) already keep only the
    newest frame, so reading one frame per update never queues old frames. A camera error (a frame
    that cannot be decoded, a live camera reconnecting) is reported and the next update reads again.
    At the end of a finite source (a video, a glob of photos) the feed reopens it at once and reads
    its first frame in the same call: wrapping is normal, counted in ``wraps``, not a fault. A finite
    source that can never feed the pipeline ends the run instead of being reopened for ever
    (``SourceEnded``): a whole pass that gave no frame (every frame undecodable, or fewer frames
    than ``--bracket N`` merges), one that ends right after reopening, or one that cannot be
    reopened (its files are gone). A single still image is a camera that never moves: its frame is
    sampled every update. The node keeps composing (peers, ageing samples) meanwhile.
    ``request_stop()`` (any thread) makes a read in progress return None at its next frame.
    """

    def __init__(self, opener: Callable[[], Any], *, retry_s: float, still_image: bool, exposure: Any = None) -> None:
        from gleam_node.capture.exposure import ExposureStage

        self._opener = opener
        # Response, brackets and the unknown-exposure account (gleam_node.capture.exposure).
        self.exposure = exposure if exposure is not None else ExposureStage()
        self._retry_s = retry_s
        self._still = still_image
        self._source: Any = None
        self._retry_at_s = 0.0
        self._still_frame: Any = None
        self.frames_read = 0
        self.errors = 0
        self.reopens = 0
        self.wraps = 0
        self.state = "closed"
        self.last_error = ""
        self._delivered = 0  # frames handed to the pipeline (merged brackets count once)
        self._delivered_at_pass_start = 0
        self._stop = threading.Event()

    def request_stop(self) -> None:
        self._stop.set()

    @property
    def source(self) -> Any:
        return self._source

    def open(self) -> Any:
        """Open the source now (blocking; call from a thread). Errors propagate (bad spec)."""
        self._source = self._opener()
        self.state = "open"
        return self._source

    def _fail(self, why: str, *, reopen: bool) -> None:
        self.errors += 1
        if why != self.last_error or self.state == "open":
            log.warning(
                "camera: %s; keeping the last cubemap%s", why, f", reopening in {self._retry_s:.1f} s" if reopen else ""
            )
        self.last_error = why
        if reopen:
            self.state = "reopening"
            self._retry_at_s = time.monotonic() + self._retry_s
            self._close_source()
        else:
            self.state = "error"

    def _close_source(self) -> None:
        if self._source is not None:
            with contextlib.suppress(Exception):
                self._source.close()
        self._source = None

    def next_frame(self) -> Any:
        """The next (for live sources: newest) frame — with ``--bracket N`` the merge of the next N —
        or None when there is none now. Blocking; call from a worker thread."""
        from gleam_node.capture.camera import CameraError

        try:
            frame = self.exposure.next_frame(self._read_one, lambda: self._source)
        except CameraError as exc:  # a bracket that cannot be merged
            self._fail(str(exc), reopen=False)
            return None
        if frame is not None:
            self._delivered += 1
        return frame

    def _read_one(self) -> Any:
        from gleam_node.capture.camera import CameraError

        if self._stop.is_set():
            return None
        if self._still_frame is not None:
            self.frames_read += 1
            return dataclasses.replace(
                self._still_frame, capture_time_s=time.time(), index=self._still_frame.index + self.frames_read - 1
            )
        if self._source is None:
            if self.state != "reopening" or time.monotonic() < self._retry_at_s:
                return None
            try:
                self.open()
            except Exception as exc:  # noqa: BLE001 - a camera still unplugged: try again later
                self._fail(f"reopen failed: {exc}", reopen=True)
                return None
            self.reopens += 1
            log.info("camera: reopened")
        try:
            frame = self._source.read()
        except CameraError as exc:
            self._fail(str(exc), reopen=False)
            return None
        except Exception as exc:  # noqa: BLE001 - a driver failure is a disconnect to us
            self._fail(f"{type(exc).__name__}: {exc}", reopen=True)
            return None
        if frame is None:
            frame = self._wrap()
            if frame is None:
                return None
        self.state = "open"
        self.frames_read += 1
        if self._still and self.frames_read == 1:
            self._still_frame = frame
        return frame

    def _wrap(self) -> Any:
        """Start a finite source again from its first frame; SourceEnded if it can never feed us."""
        name = self._source_name()
        if self._delivered == self._delivered_at_pass_start:
            why = f": {self.last_error}" if self.last_error else ""
            bracket = self.exposure.bracket
            if not why and bracket is not None:
                why = f" (it has fewer frames than --bracket {bracket.n} merges)"
            raise SourceEnded(f"camera {name}: a whole pass through it gave no frame{why}", exit_code=2)
        self._delivered_at_pass_start = self._delivered
        self._close_source()
        try:
            self.open()
            frame = self._source.read()
        except Exception as exc:  # noqa: BLE001 - e.g. a file removed meanwhile
            raise SourceEnded(f"camera {name}: cannot start it again at its end: {exc}", exit_code=1) from None
        if frame is None:
            raise SourceEnded(f"camera {name}: it ended right after starting again", exit_code=1)
        self.wraps += 1
        self.exposure.source_restarted()  # a bracket never spans the end and the start of a source
        log.debug("camera: end of the source, starting again from its first frame (wrap %d)", self.wraps)
        return frame

    def _source_name(self) -> str:
        return str(getattr(self._source, "name", "") or "source")

    def close(self) -> None:
        self._close_source()
        self.state = "closed"

    def to_dict(self) -> dict[str, Any]:
        return {
            "state": self.state,
            "frames_read": self.frames_read,
            "errors": self.errors,
            "reopens": self.reopens,
            "wraps": self.wraps,
            "last_error": self.last_error,
            "exposure": self.exposure.to_dict(),
        }


_STILL_SUFFIXES = (
    ".png",
    ".jpg",
    ".jpeg",
    ".hdr",
    ".exr",
    ".tif",
    ".tiff",
    ".bmp",
    ".pfm",
    ".webp",
    ".dng",
    ".cr2",
    ".cr3",
    ".nef",
    ".arw",
    ".raf",
    ".orf",
    ".rw2",
    ".pef",
    ".srw",
    ".heic",
    ".heif",
    ".hif",
)


@dataclasses.dataclass(frozen=True)
class _FrameTimes:
    """What an update reads of its frame after sampling (a one-shot frees the frame itself)."""

    capture_time_s: float
    truth: dict | None


def _is_still_image(spec: str) -> bool:
    p = pathlib.Path(spec)
    return p.suffix.lower() in _STILL_SUFFIXES and p.is_file()


def _exif_focal_photo(source: Any) -> pathlib.Path | None:
    """The (first) photo of an image-file source if its EXIF gives a focal length, else None."""
    from gleam_node.capture.exif import read_exif

    paths = getattr(source, "paths", None)
    if not paths:
        return None
    path = pathlib.Path(paths[0])
    try:
        found = read_exif(path).focal_length_px(1000, 1000)
    except Exception:  # noqa: BLE001 - no readable EXIF: as if none
        return None
    return path if found is not None else None


class NodeRuntime:
    """One gleam node. ``await run()`` until a bound is reached or :meth:`request_stop`."""

    def __init__(
        self,
        config: NodeConfig,
        *,
        on_update: Callable[[UpdateRecord], None] | None = None,
        camera_opener: Callable[[], Any] | None = None,
    ) -> None:
        from gleam_node.capture import camera as camera_mod

        self.config = config
        self.policy: Policy = config.policy
        self._on_update = on_update
        self._numba_loaded = threading.Event()  # --kernels numpy-first: the numba kernels are ready
        self._numba_stop = threading.Event()  # (ends their loader's wait for the ready file)
        # More observers of every composed map (the viewer's stream); each is called on the event
        # loop right after on_update and must not block (the viewer only stores a reference).
        self.map_listeners: list[Callable[[UpdateRecord], None]] = []
        self._opener = camera_opener or (
            lambda: camera_mod.open_camera(
                config.camera,
                size=config.camera_size,
                fps=config.camera_fps,
                target_path=config.target_path,
                exposure=config.exposure,
                # A still photo's ball one-shot reads the ball's region only: linearised on demand.
                linear_frames=not (config.once and config.ball is not None and config.response_path is None),
            )
        )
        self._stop: asyncio.Event | None = None  # created in run(), on the running loop
        self._worker = StageWorker(f"gleam-stage-{config.node_id}")  # set-up, capture, pose, sampling, composition
        # Outputs, quality and stats.json: a thread of their own (one malloc arena, as for the stages).
        self._io_worker = StageWorker(f"gleam-io-{config.node_id}")
        self._stop_reason = ""
        self.target: Any = None
        self.intrinsics: Any = None
        self.scene: Any = None
        self.link: Any = None
        self.store: Any = None
        self.scheduler: Scheduler | None = None
        from gleam_node.sample_lists import BlockSizeEstimate

        self.block_size = BlockSizeEstimate()  # what our dense lists take per sample (the scheduler's sizes)
        self.feed: FrameFeed | None = None
        self.gains: Any = None  # mapping.gains.PeerGains: peers' relative gains, set up with the store
        self._truth_gain: Any = None
        self._truth_reference: Any = None  # (full-resolution faces, metrics.TruthReference of them)
        self.result: Any = None  # newest ComposeResult
        self._selection: Any = None
        self._tracker: Any = None
        self._ball: Any = None  # gleam_node.photo.ballmode.BallMode with --ball
        self._exif_photo: pathlib.Path | None = None  # intrinsics from this photo's EXIF
        self._no_samples_why = ""
        self._outline_checked = False
        self._pending_lists: list[Any] = []
        self._present_peers: frozenset[str] | None = None  # link.peers as of the last compose (gains prune)
        self._own_frame: Any = None  # Samples of the newest frame's whole object (policy own_map "frame")
        self._own_frame_key: tuple[str, int] | None = None  # the store key of that frame's list
        self._rejected_last: dict[str, int] = {}  # object pixels rejected, by reason: last frame
        self._rejected_total: dict[str, int] = {}  # ... and since the start
        self._last_compose_loop_s = -math.inf
        self._peer_composes = 0
        self._sequence = 0
        self._updates = 0
        self._frames_sampled = 0
        self._skipped_slots = 0
        self._pose_failures: dict[str, int] = {}
        self._sample_watch: Any = None  # gleam_node.sample_watch.SampleWatch, made with the target
        self._bad_peer_lists: dict[str, int] = {}
        self._samples_sent = 0
        self._samples_received = 0
        self._lists_received = 0
        self._lists_published = 0
        self._times = {
            k: RunningStat()
            for k in (
                "capture",
                "pose",
                "sampling",
                "network",
                "receive",
                "composition",
                "outputs",
                "update_total",
                "update_interval",
            )
        }
        self._last_update_start: float | None = None
        self._started_unix_s = time.time()
        self._started_mono_s = time.monotonic()
        self._last_decision: Decision | None = None
        self._last_stats_mono_s = -math.inf
        self._last_status_mono_s = time.monotonic()
        self._last_write_mono_s = -math.inf
        self._last_quality_mono_s = -math.inf
        self._io_task: asyncio.Task | None = None
        self._quality: dict[str, Any] | None = None
        self._map_time_s: float | None = None
        self._scene_time_s: float | None = None
        self._status_prev: tuple[float, int, int] = (time.monotonic(), 0, 0)
        self._outputs_written = 0
        self._written_result: Any = None  # the ComposeResult last written to --out
        self._warned_clipped_map = False
        self._clipped_writes = 0
        self._exit_code = 0
        self._failure = ""

    # ----------------------------------------------------------------------------------- setup

    def _setup_blocking(self) -> None:
        """Load target/intrinsics, open the camera, warm the kernels (raises on bad input)."""
        from gleam_node.mapping import compose, store
        from gleam_node.capture.intrinsics import load_intrinsics
        from gleam_node.pose.target import load_target, synthetic_target

        cfg = self.config
        from gleam_node.capture.exposure import exposure_stage

        self.feed = FrameFeed(
            self._opener,
            retry_s=cfg.camera_retry_s,
            still_image=_is_still_image(cfg.camera) and not cfg.once,  # (a one-shot reads its photo once)
            exposure=exposure_stage(
                cfg.bracket,
                cfg.bracket_stops,
                cfg.exposure,
                cfg.response_path,
                auto=cfg.bracket_auto,
                backend=cfg.kernel_backend,
            ),
        )
        source = self.feed.open()
        paths = getattr(source, "paths", None)
        if cfg.bracket > 1 and paths is not None and len(paths) < cfg.bracket:
            from gleam_node.capture.camera import CameraError

            raise CameraError(
                f"--bracket {cfg.bracket}: camera {cfg.camera} has {len(paths)} image"
                f"{'s' if len(paths) != 1 else ''}; each bracket merges {cfg.bracket}"
            )
        bracket = self.feed.exposure.bracket
        if (
            bracket is not None
            and bracket.stops is not None
            and cfg.exposure is None
            and hasattr(source, "exposure_for")
        ):
            bracket.base_setting = source.exposure_for(0)  # synthetic: around its own exposure=, not 1
        self.scene = getattr(source, "scene", None)
        self._truth_gain = getattr(source, "colour_gain", None)  # synthetic: the scale of our own map
        if cfg.ball is not None:
            from gleam_node.photo.ballmode import STILL_MAX_STORE_SAMPLES, BallMode

            # Still-photo mode: one image, or one bracket of photos merged into one frame (--bracket N).
            paths = getattr(source, "paths", None) or []
            still = _is_still_image(cfg.camera) or (cfg.bracket > 1 and len(paths) == cfg.bracket)
            self._ball = BallMode(cfg.ball, node_id=cfg.node_id, still=still)
            self.target = self._ball.target
        elif cfg.target_path is not None:
            self.target = load_target(cfg.target_path)
        elif self.scene is not None or cfg.camera.startswith("synthetic"):
            self.target = getattr(source, "target", None) or synthetic_target()  # synthetic:target=FILE
        else:
            raise ValueError(
                f"--target is required for camera {cfg.camera!r} (only synthetic cameras have a built-in target)"
            )
        if cfg.intrinsics_path is not None:
            self.intrinsics = load_intrinsics(cfg.intrinsics_path)
        elif cfg.fov_deg is not None:
            self.intrinsics = None  # needs the frame size: made from the first frame
        else:
            default = getattr(source, "default_intrinsics", None)
            self.intrinsics = default() if callable(default) else None
            if self.intrinsics is None:
                self._exif_photo = _exif_focal_photo(source)
                if self._exif_photo is None and self._ball is not None and getattr(source, "paths", None):
                    from gleam_node.capture.exif import ExifError, read_exif

                    with contextlib.suppress(ExifError, OSError):
                        self._ball.exif_missing = read_exif(source.paths[0]).focal_length_missing()
            if self.intrinsics is None and self._exif_photo is None and self._ball is None:
                raise ValueError(
                    f"camera {cfg.camera!r}: give --intrinsics FILE or --fov-deg F "
                    "(no EXIF focal length in the photo either)"
                )
        still_ball = self._ball is not None and self._ball.still
        self.store = store.SampleStore(
            max_total_samples=max(cfg.max_store_samples, STILL_MAX_STORE_SAMPLES)
            if still_ball
            else cfg.max_store_samples
        )
        if cfg.peer_gains:
            from gleam_node.mapping.gains import PeerGains

            self.gains = PeerGains(cfg.node_id)
        from gleam_node.sample_watch import SampleWatch

        self._sample_watch = SampleWatch(self.target, warn_after_s=cfg.no_samples_warn_s, now_s=time.monotonic())
        self.kernels = cfg.kernel_backend
        if self.kernels == "numba":
            log.debug("loading the numba kernels (the first run after an install compiles them)")
            compose.warm_up()
        elif cfg.kernels == "numpy-first":
            threading.Thread(target=self._load_numba_later, name="gleam-kernels", daemon=True).start()

    def _load_numba_later(self) -> None:
        """--kernels numpy-first: wait for the ready file (while another process compiles them), load
        the numba kernels here, then let the next update switch to them (``_numba_loaded``)."""
        ready = self.config.kernels_ready_file
        while ready is not None and not ready.exists():
            if self._numba_stop.wait(0.1):
                return
        from gleam_node import fast_start

        t0 = time.perf_counter()
        try:
            fast_start.warm_kernels()
        except Exception as exc:  # a compiler failure: numpy stays (slower, same maps)
            log.warning("loading the numba kernels failed (%s); staying on the numpy kernels", exc)
            return
        log.info("numba kernels loaded in %.1f s: switching from the numpy kernels", time.perf_counter() - t0)
        self._numba_loaded.set()

    def _intrinsics_for(self, frame: Any) -> Any:
        from gleam_node.capture.intrinsics import intrinsics_from_fov

        h, w = frame.image.shape[:2]
        if self.intrinsics is None and self._exif_photo is not None:
            from gleam_node.capture.intrinsics import intrinsics_from_exif

            found = intrinsics_from_exif(self._exif_photo, w, h)
            if found is not None:
                self.intrinsics, how = found
                log.info("intrinsics from %s: %s", self._exif_photo.name, how)
            self._exif_photo = None
        if self.intrinsics is None:
            if self.config.fov_deg is None:
                return None  # --ball on a crop: gleam_node.photo.ballmode decides
            self.intrinsics = intrinsics_from_fov(self.config.fov_deg, w, h)
        elif (self.intrinsics.width, self.intrinsics.height) != (w, h):
            from gleam_node.capture.intrinsics import IntrinsicsError

            try:
                self.intrinsics = self.intrinsics.for_size(w, h)
            except IntrinsicsError as exc:
                if self.config.intrinsics_path is None:
                    raise
                raise IntrinsicsError(f"--intrinsics {self.config.intrinsics_path}: {exc}") from None
        return self.intrinsics

    async def _make_link(self, discovery: asyncio.Task | None = None) -> None:
        cfg = self.config
        endpoint = cfg.host
        if discovery is not None:  # --host auto: the browse ran while the node set up
            from gleam_node.discovery import find_host

            endpoint, _ = find_host(await discovery, self.target.target_id, cfg.curve_server_key)
        if endpoint is None and cfg.host_ready_file is not None:
            endpoint = await _read_ready_file(cfg.host_ready_file, cfg.host_ready_timeout_s, self._stop)
        if endpoint is None:
            return
        from gleam_node.transport import HostLink  # (zmq: not imported by a standalone node)

        curve = None
        if cfg.curve_secret_key is not None:
            from gleam_node.transport import CurveClientKeys

            curve = CurveClientKeys.from_files(cfg.curve_secret_key, cfg.curve_server_key)
        kwargs: dict[str, Any] = dict(
            endpoint=endpoint,
            node_id=cfg.node_id,
            target_id=self.target.target_id,
            max_age_ms=self.policy.max_age_ms,
            uplink_bytes_per_s=cfg.bandwidth_bytes_per_s,
            heartbeat_interval_ms=cfg.heartbeat_interval_ms,
            heartbeat_timeout_ms=cfg.heartbeat_timeout_ms,
            curve=curve,
        )
        kwargs["downlink_bytes_per_s"] = cfg.effective_downlink_bytes_per_s
        self.link = HostLink(**kwargs)

    # ------------------------------------------------------------------------------------- run

    def _on_link_done(self, task: asyncio.Task) -> None:
        # The link only ends on close(); ending by itself is a failure the node must not hide.
        if task.cancelled() or task.exception() is None:
            return
        from gleam_node.transport import HostRefusedError

        exc = task.exception()
        if isinstance(exc, HostRefusedError):  # our id or keys are wrong: a configuration error
            self._exit_code, self._failure = 2, str(exc)
            self.request_stop("refused by the host")
            return
        log.error("node %s: host link failed: %s", self.config.node_id, exc)
        self._exit_code = 1
        self.request_stop("host link failed")

    def request_stop(self, reason: str = "stop requested") -> None:
        self._stop_reason = self._stop_reason or reason
        self._numba_stop.set()
        if self._stop is not None:
            self._stop.set()

    async def run(self) -> int:
        """Run until a bound (seconds/frames/once) or request_stop(); returns the exit code."""
        self._stop = asyncio.Event()
        if self._stop_reason:
            self._stop.set()
        cfg = self.config
        discovery = None
        if cfg.host == "auto":
            from gleam_node.discovery import browse_hosts

            # Listen for hosts while the camera opens and the kernels load; the target id that
            # picks one is known after the set-up.
            discovery = asyncio.create_task(browse_hosts(cfg.discovery_timeout_s), name="gleam-discovery")
        try:
            await self._worker.run(self._stop, self._setup_blocking)
            await self._make_link(discovery)
        except Stopped:  # a signal during set-up (a first numba compile, a camera slow to open)
            await _cancel(discovery)
            self._stopped_before_map()
            await self._close_feed()
            if cfg.out_dir is not None:  # the run's record (stop reason, failure); there is no map
                from gleam_node.outputs.files import write_json_atomic

                await asyncio.to_thread(write_json_atomic, pathlib.Path(cfg.out_dir) / STATS_FILE, self.stats())
            return self._exit_code
        except BaseException:
            await _cancel(discovery)
            await self._close_feed()
            raise
        from protocol import MAX_SAMPLES_PER_LIST

        self.scheduler = Scheduler(
            policy=self.policy,
            caps=LinkCaps(
                uplink_bytes_per_s=cfg.bandwidth_bytes_per_s, downlink_bytes_per_s=cfg.effective_downlink_bytes_per_s
            ),
            list_bytes=wire_size_function(
                node_id=cfg.node_id,
                target_id=self.target.target_id,
                peers=lambda: () if self.link is None else tuple(self.link.peers),
                encoding=self.list_encoding,
                estimate=self.block_size,
            ),
            max_samples=MAX_SAMPLES_PER_LIST,
        )
        link_task: asyncio.Task | None = None
        if self.link is not None:
            link_task = asyncio.create_task(self.link.run(), name="gleam-hostlink")
            link_task.add_done_callback(self._on_link_done)
        if cfg.quality and self.scene is not None and cfg.out_dir is not None and not cfg.once:
            warm = self._io_worker.submit(self._warm_quality)
            warm.add_done_callback(lambda f: f.cancelled() or f.exception())  # a failure shows in the first score
        self._started_unix_s = time.time()
        self._started_mono_s = time.monotonic()
        where = f"host {self.link.endpoint}" if self.link else "standalone"
        if cfg.once:  # no update interval, ages or list sizes: one frame, one map
            log.info("node %s: one shot of camera %s, policy %s, %s", cfg.node_id, cfg.camera, self.policy.name, where)
        else:
            log.info(
                "node %s: policy %s (S=%d, skip %d, age %d ms, every %d ms, R=%d, radius %d), %s, camera %s",
                cfg.node_id,
                self.policy.name,
                self.policy.samples_per_list,
                self.policy.skip_pixels,
                self.policy.max_age_ms,
                self.policy.update_interval_ms,
                self.policy.face_size,
                self.policy.radius_texels,
                where,
                cfg.camera,
            )
        try:
            await self._loop()
        except Stopped:
            self._stopped_before_map()
        except SourceEnded as exc:
            self._exit_code, self._failure = exc.exit_code, str(exc)
            self.request_stop("the camera source ended")
        finally:
            await self._shutdown(link_task)
        return self._exit_code

    def _stopped_before_map(self) -> None:
        """A stop while a stage call ran: a one-shot that made no map did not do its job."""
        if self.config.once and self.result is None:
            self._exit_code = 1
            self._failure = f"stopped ({self._stop_reason}) before the one shot's map was made; nothing written"

    async def _close_feed(self) -> None:
        if self.feed is not None:
            self.feed.request_stop()
        if self._worker.busy:  # a call a stop left running may be reading the camera: close after it
            self._worker.post(self._close_feed_blocking)
        else:
            await asyncio.to_thread(self._close_feed_blocking)
        self._worker.close()

    def _close_feed_blocking(self) -> None:
        if self.feed is not None:
            self.feed.close()

    async def _loop(self) -> None:
        cfg = self.config
        loop = asyncio.get_running_loop()
        period_s = self.policy.update_interval_s
        deadline = None if cfg.seconds is None else loop.time() + cfg.seconds
        if cfg.once and self.link is not None:
            await self._await_join(cfg.host_ready_timeout_s)
        next_s = loop.time()
        while not self._stop.is_set():
            await self._update()
            if cfg.once:
                if self._frames_sampled == 0 and self._ball is not None and self._ball.still and self._ball.choices:
                    # The photo's ball is not clearly one circle: bad input, with the choices to give.
                    self._exit_code, self._failure = 2, self._ball.failure
                    if cfg.out_dir is not None:
                        path = await asyncio.to_thread(self._ball.write_candidates, pathlib.Path(cfg.out_dir))
                        if path is not None:
                            self._failure += f"; see {path}"
                elif self._frames_sampled == 0 and self._ball is not None and self._ball.missing_intrinsics:
                    # No focal length for a ball that does not fill the photo: missing input.
                    self._exit_code, self._failure = 2, f"{cfg.camera}: {self._ball.failure}"
                elif self._frames_sampled == 0:
                    self._exit_code = 1
                    why = f": {self._no_samples_why}" if self._no_samples_why else ""
                    self._failure = self._failure or f"no samples from the frame{why}"
                self.request_stop("--once done")
                break
            if cfg.frames is not None and self._frames_sampled >= cfg.frames:
                self.request_stop(f"{cfg.frames} frames done")
                break
            now = loop.time()
            if deadline is not None and now >= deadline:
                self.request_stop(f"{cfg.seconds} s done")
                break
            next_s += period_s
            if now >= next_s + period_s:  # behind by whole slots: skip them (never run a backlog)
                missed = int((now - next_s) // period_s)
                self._skipped_slots += missed
                next_s += missed * period_s
            # A slot that has already begun starts now (on the newest frame), keeping the grid.
            wait_s = max(0.0, next_s - now)
            if deadline is not None:
                wait_s = min(wait_s, max(0.0, deadline - now))
            await self._idle(loop.time() + wait_s)

    async def _wait_stop(self, timeout_s: float) -> None:
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(self._stop.wait(), timeout=max(0.0, timeout_s))

    async def _idle(self, until_s: float) -> None:
        """Wait for the next slot (loop time ``until_s``). Meanwhile, as the thesis's map "updates on
        every newly processed list of samples" (§3.3), recompose when peers' lists arrive — at most
        once per half update interval, so many peers cannot turn it into a busy loop."""
        loop = asyncio.get_running_loop()
        min_gap_s = self.policy.update_interval_s / 2.0
        while not self._stop.is_set():
            now = loop.time()
            if now >= until_s:
                return
            if self.link is None:
                await self._wait_stop(until_s - now)
                return
            if not self._pending_lists:
                stop = asyncio.ensure_future(self._stop.wait())
                recv = asyncio.ensure_future(self.link.wait_received(until_s - now))
                try:
                    await asyncio.wait({stop, recv}, return_when=asyncio.FIRST_COMPLETED)
                finally:
                    for t in (stop, recv):
                        t.cancel()
                    await asyncio.gather(stop, recv, return_exceptions=True)
                self._pending_lists.extend(self.link.drain_received())
                continue
            gap_until_s = self._last_compose_loop_s + min_gap_s
            if loop.time() < gap_until_s:
                await self._wait_stop(min(gap_until_s, until_s) - loop.time())
                if loop.time() >= until_s:
                    return  # the own update will take these lists
                continue
            await self._peer_update()

    async def _await_join(self, timeout_s: float) -> None:
        """--once with a host: join first (and take the peers' lists the host replays to late
        joiners), so the one update publishes and composes with them. Polls the link's state with a
        deadline (the link exposes no join event)."""
        deadline = time.monotonic() + timeout_s
        while not self.link.joined and time.monotonic() < deadline and not self._stop.is_set():
            await asyncio.sleep(0.01)
        if not self.link.joined:
            log.warning(
                "--once: host %s did not welcome us within %.0f s; composing alone", self.link.endpoint, timeout_s
            )
            return
        if self.link.peers - {self.config.node_id}:
            await self.link.wait_received(0.5)

    async def _drain_uplink(self, timeout_s: float) -> None:
        """Give lists still queued for the host a bounded time to go out before Leave."""
        deadline = time.monotonic() + timeout_s
        while self.link.joined and self.link.send_queue_length and time.monotonic() < deadline:
            await asyncio.sleep(0.01)

    # ---------------------------------------------------------------------------------- update

    def _capture_pose_sample(self, frame: Any) -> tuple[Any, Any, dict[str, float]]:
        """Pose and samples of one frame (worker thread). Returns (pose, samples | None, times)."""
        from gleam_node.sampling.frame import frame_seed, sample_frame, select_list
        from gleam_node.pose.tracking import PoseTracker

        times: dict[str, float] = {}
        intr = self._intrinsics_for(frame)
        if self._ball is not None:
            pose, samples, times = self._ball.sample(frame, intr, self.policy, backend=self.kernels)
            if self._ball.still_policy is not None:
                self.policy = self._ball.still_policy
            return pose, samples, times
        if self._tracker is None or self._tracker.intrinsics is not intr:
            self._tracker = PoseTracker(self.target, intr)  # remembers the marker's last position
        t0 = time.perf_counter()
        pose = self._tracker.estimate(frame)
        t1 = time.perf_counter()
        times["pose"] = (t1 - t0) * 1e3
        if not pose.ok:
            self.feed.exposure.target_missing()
            return pose, None, times
        pol = self.policy
        if pol.own_map == "frame":
            # The own map gets every usable pixel; the list (what travels) is chosen from them.
            self._own_frame = sample_frame(
                frame,
                pose,
                self.target,
                intr,
                order="image",
                max_dense_samples=pol.max_own_frame_samples,
                backend=self.kernels,
                keep_clipped=True,
            )
            samples = select_list(
                self._own_frame,
                max_samples=pol.samples_per_list,
                order=pol.list_order,
                skip_pixels=pol.skip_pixels,
                object_centre_m=self.target.obj.bounding_centre_m,
                seed=frame_seed(frame),
                backend=self.kernels,
            )
        else:
            samples = sample_frame(
                frame,
                pose,
                self.target,
                intr,
                skip_pixels=pol.skip_pixels,
                max_samples=pol.samples_per_list,
                order=pol.list_order,
                backend=self.kernels,
                keep_clipped=True,
            )
        samples = samples.clipped_last()  # the layout a list travels in (SampleList.clipped_count)
        times["sampling"] = (time.perf_counter() - t1) * 1e3
        # The object's pixels (clipped ones too) tell the exposure stage what the bracket must span.
        seen = self._own_frame if pol.own_map == "frame" else samples
        if seen is not None and seen.pixels is not None and seen.count:
            self.feed.exposure.observe_target(frame, seen.pixels[:, 0], seen.pixels[:, 1], pose.corners_px)
        if not self._outline_checked:
            self._outline_checked = True
            from gleam_node.pose.ballfinder import OUTLINE_MIN_SCORE, check_target_outline

            score = check_target_outline(frame, pose, self.target, intr)
            if score is not None and score < OUTLINE_MIN_SCORE:
                log.warning(
                    "target %s: the object's projected outline has a silhouette edge on only %.0f %% of it "
                    "in the image; the [object] placement (or the intrinsics) may be wrong",
                    self.target.target_id,
                    100 * score,
                )
        return pose, samples, times

    def _count_rejected(self, samples: Any) -> None:
        """Object pixels rejected in this frame (the whole frame's when the own map uses it)."""
        own = self._own_frame if self.policy.own_map == "frame" else None
        src = own if own is not None and samples is not None else samples
        self._rejected_last = dict(src.rejected) if src is not None else {}
        for reason, n in self._rejected_last.items():
            self._rejected_total[reason] = self._rejected_total.get(reason, 0) + int(n)

    def _observation(self) -> LinkObservation:
        if self.link is None:
            return LinkObservation(nodes=1)
        s = self.link.stats
        recent = list(s.send_latency_s)[-4:]
        peers = self.link.peers - {self.config.node_id}
        return LinkObservation(
            nodes=len(peers) + 1 if self.link.joined else 1,
            dropped_for_bandwidth=int(s.dropped_for_bandwidth),
            host_dropped_for_us=int(s.host_dropped_lists_for_us),
            send_queue_lists=int(self.link.send_queue_length),
            send_latency_s=float(np.mean(recent)) if recent else None,
            host_dropped_from_us=int(s.host_dropped_lists_from_us),
            relay_selects=getattr(self.link, "host_forward", "all") == "select",
        )

    def list_encoding(self) -> str:
        """The block encoding of our next list (config.list_encoding; "auto": the densest the host takes)."""
        from gleam_node.sample_lists import choose_encoding

        return choose_encoding(getattr(self.link, "host_decodes", ()), self.config.list_encoding)

    def _publish(self, samples: Any, budget: int, sequence: int, budget_bytes: float = math.inf) -> int:
        from gleam_node.sample_lists import fit_list, healpix_order_for, list_message

        n = int(samples.directions.shape[0])
        idx = self.policy.thin_indices(n, budget)
        if len(idx) == 0:
            return 0
        pol = self.policy
        # The clipped samples travel as the list's tail (SampleList.clipped_count: its last ones),
        # kept whatever the cut (up to a quarter of it): they are the light an 8-bit frame lost.
        k = samples.clipped_count  # (samples come clipped-last: Samples.clipped_last)
        tail = min(k, max(len(idx) // 4, 1)) if len(idx) else 0
        if tail:
            head = self.policy.thin_indices(n - k, max(len(idx) - tail, 0))
            idx = np.concatenate([head, np.arange(n - tail, n)])
        report = None if self.gains is None else self.gains.report()
        encoding = self.list_encoding()

        def build(keep):
            msg = list_message(
                samples,
                keep,
                node_id=self.config.node_id,
                target_id=self.target.target_id,
                sequence=sequence,
                max_age_ms=pol.max_age_ms,
                report=report,
                even=pol.list_order == "spread" or pol.priority == "coverage",  # (thin_indices)
                keep_last=tail,
                encoding=encoding,
                healpix_order=healpix_order_for(pol.face_size),
            )
            return dataclasses.replace(msg, clipped_count=tail) if tail else msg

        msg = fit_list(build, idx, budget_bytes, self.block_size, keep_last=tail)
        self.link.publish(msg)
        self._lists_published += 1
        self._samples_sent += msg.count
        return msg.count

    def _take_received(self) -> list[Any]:
        """The peers' lists received so far, undecoded (on the loop: only swaps the lists out)."""
        if self.link is None:
            return []
        lists = self._pending_lists + self.link.drain_received()
        self._pending_lists = []
        return lists

    def _store_received(self, lists: list[Any]) -> float | None:
        """Decode and store peers' lists (in the compose worker: up to 16 MiB a drain must not stall
        the loop); the newest capture time stored, unix s."""
        from gleam_node.sample_lists import read_list
        from protocol import ProtocolError

        now_s = time.time()
        newest_s: float | None = None
        for sl in lists:
            try:
                got = read_list(sl)
            except ProtocolError as exc:
                self._bad_peer_lists = {**self._bad_peer_lists, exc.reason: self._bad_peer_lists.get(exc.reason, 0) + 1}
                log.warning("dropping a list from %s: %s", sl.node_id, exc)
                continue
            capture_s = min(sl.capture_time_ms / 1000.0, now_s)
            self.store.add(
                sl.node_id,
                sl.sequence,
                capture_s,
                np.asarray(sl.viewpoint, dtype=np.float64),
                got.directions,
                got.radiance,
                got.solid_angle_sr,
                got.weight,
                sl.clipped_count,
            )
            if self.gains is not None:
                self.gains.record_report(
                    sl.node_id, sl.sequence, got.report_peers, got.report_log_gain, got.report_sigma_log
                )
            self._samples_received += sl.count
            newest_s = capture_s if newest_s is None else max(newest_s, capture_s)
        self._lists_received += len(lists)
        return newest_s

    def _compose(
        self,
        map_time_s: float | None,
        lists: list[Any] = (),
        own: tuple | None = None,
        times: dict[str, float] | None = None,
    ) -> tuple[Any, Any, float]:
        """Store ``own`` (store.add's arguments) and the peers' ``lists``, then compose the map as of
        map_time_s (None: the newest capture among the lists now stored and the last map's, never in
        the future). Runs in a worker thread; the store's only writer is this method, one call at a
        time (each is awaited before the next), so the loop never touches the store meanwhile."""
        from gleam_node.mapping.compose import compose_cubemap, compose_views
        from gleam_node.mapping.store import with_own_frame

        if own is not None:
            self.store.add(*own)
        t0 = time.perf_counter()
        newest_s = self._store_received(lists) if lists else None
        if times is not None and lists:
            times["receive"] = (time.perf_counter() - t0) * 1e3
        if map_time_s is None:
            map_time_s = min(
                time.time(), max(self._map_time_s or -math.inf, newest_s if newest_s is not None else -math.inf)
            )
        # The thesis's tables keep its plain max age, and older lists' samples where the light changed;
        # so does resolution priority, which keeps every sample younger than its max age (§4.2).
        grace = self.policy.composition == "mean"
        supersede = grace and self.policy.priority != "resolution"
        self.store.purge(map_time_s, self.policy.max_age_ms, newest_grace=grace)
        budget = self.policy.max_compose_samples or self.store.max_total_samples
        own = self._own_frame
        age_s = None if own is None else map_time_s - own.capture_time_s
        if (
            own is not None
            and own.count
            and age_s
            <= self.store.fresh_limit_s(self.config.node_id, own.capture_time_s, self.policy.max_age_ms, grace)
        ):
            # The frame's own list is a subset of the frame: leave it out, and older own lists seen from
            # (nearly) the same viewpoint too: sparse copies of the same view would only add noise.
            # Own lists from elsewhere (a moving camera) stay while they are fresh (max age).
            same = self.store.lists_seen_from(
                self.config.node_id, own.viewpoint, self.target.obj.bounding_centre_m, SAME_VIEW_DEG
            )
            sel = self.store.select(
                map_time_s,
                budget,
                self.policy.max_age_ms,
                exclude_lists={self._own_frame_key, *same},
                newest_grace=grace,
                supersede_changes=supersede,
            )
            sel = with_own_frame(
                sel, self.config.node_id, own.directions, own.radiance, age_s, own.solid_angle_sr, clipped=own.clipped
            )
        else:
            sel = self.store.select(
                map_time_s, budget, self.policy.max_age_ms, newest_grace=grace, supersede_changes=supersede
            )
        if sel.directions.shape[0] == 0:
            return sel, None, map_time_s
        radiance = sel.radiance
        if self.gains is not None:  # peers to our scale; a peer is re-estimated only when its newest list changed
            newest: dict[str, tuple[int, float]] = {}
            for sl in self.store.lists():  # newest first
                newest.setdefault(sl.node_id, (sl.sequence, sl.capture_time_s))
            radiance = self.gains.correct(sel, present=self._present_peers, versions=newest)
        if self.policy.composition == "mean":  # each node's samples a view: mapping.compose.compose_views
            nodes = sorted(sel.per_node_samples)  # the selection's blocks, in this order
            own_view = nodes.index(self.config.node_id) if self.config.node_id in nodes else None
            res = compose_views(
                sel.directions,
                radiance,
                [sel.per_node_samples[k] for k in nodes],
                face_size=self.policy.face_size,
                radius_texels=self.policy.radius_texels,
                backend=self.kernels,
                solid_angle_sr=sel.solid_angle_sr,
                weight=sel.weight,
                own_view=own_view,
                clipped=sel.clipped,
                keep_bright_energy=True,
            )
        else:
            res = compose_cubemap(
                sel.directions,
                radiance,
                face_size=self.policy.face_size,
                radius_texels=self.policy.radius_texels,
                backend=self.kernels,
                mode="thesis",
                clipped=sel.clipped,
            )
        return sel, res, map_time_s

    async def _update(self) -> None:
        if self.kernels != "numba" and self._numba_loaded.is_set():
            self.kernels = "numba"  # (--kernels numpy-first: between updates, so one map is one backend's)
            if self.feed is not None:
                self.feed.exposure.use_backend("numba")  # (the capture stage's next bracket)
        t_start = time.perf_counter()
        if self._last_update_start is not None:
            self._times["update_interval"].add((t_start - self._last_update_start) * 1e3)
        self._last_update_start = t_start
        times: dict[str, float] = {}
        frame = await self._worker.run(self._stop, self.feed.next_frame)
        times["capture"] = (time.perf_counter() - t_start) * 1e3
        pose_ok, samples = False, None
        pose = None
        if frame is not None:
            pose, samples, t = await self._worker.run(self._stop, self._capture_pose_sample, frame)
            times.update(t)
            pose_ok = bool(pose.ok)
            if not pose.ok:
                self._pose_failures[pose.reason] = self._pose_failures.get(pose.reason, 0) + 1
            self._count_rejected(samples)
        if frame is not None and self.config.once:
            # A one-shot's photo is sampled: free it (hundreds of MB at 18 MP) before composition and
            # the outputs, keeping what this update still reads of it.
            frame = _FrameTimes(float(frame.capture_time_s), getattr(frame, "truth", None))
            release_freed_heap()
        if samples is None or samples.directions.shape[0] == 0:
            from gleam_node.sampling.explain import no_samples_reason

            self._no_samples_why = no_samples_reason(
                pose, samples, self.target, self._ball.failure if self._ball is not None else ""
            )
            if frame is None and self.feed.last_error:  # why the camera gave none (a bracket without EXIF, ...)
                self._no_samples_why = self.feed.last_error
        sampled = 0
        own_list = None  # store.add's arguments for this frame's list (stored by the compose worker)
        map_time_s = time.time()
        scene_time_s = None
        if samples is not None and samples.directions.shape[0] > 0:
            sampled = int(samples.directions.shape[0])
            map_time_s = float(samples.capture_time_s)
            self._frames_sampled += 1
            self._sequence += 1
            own_list = (
                self.config.node_id,
                self._sequence,
                map_time_s,
                np.asarray(samples.viewpoint, dtype=np.float64),
                samples.directions,
                samples.radiance,
                samples.solid_angle_sr,
                samples.weight,
                samples.clipped_count,
            )
            self._own_frame_key = (self.config.node_id, self._sequence)
        elif frame is not None:
            map_time_s = float(frame.capture_time_s)
        if not self.config.once:  # a one-shot's single frame may take long (a ball search); it fails by itself
            self._sample_watch.observe(time.monotonic(), sampled > 0, self._pose_failures)
        if frame is not None and getattr(frame, "truth", None):
            scene_time_s = frame.truth.get("time_s")
        decision = None
        sent = 0
        if self.link is not None:
            decision = self.scheduler.update(time.monotonic(), self._observation())
            self._last_decision = decision
            if sampled and self.link.joined:
                t0 = time.perf_counter()
                sent = self._publish(samples, decision.samples_per_list, self._sequence, decision.budget.budget_bytes)
                times["network"] = (time.perf_counter() - t0) * 1e3
        lists = self._take_received()
        received = len(lists)
        sel, res = await self._compose_map(map_time_s, times, lists, own_list)
        self._scene_time_s = scene_time_s if scene_time_s is not None else self._scene_time_s
        self._updates += 1
        times["update_total"] = (time.perf_counter() - t_start) * 1e3
        for k, v in times.items():
            self._times[k].add(v)
        if self._on_update is not None or self.map_listeners:
            self._notify(
                UpdateRecord(
                    index=self._updates,
                    started_s=t_start,
                    map_time_s=map_time_s,
                    scene_time_s=scene_time_s,
                    sampled=sampled,
                    sent=sent,
                    received_lists=received,
                    composed_samples=int(sel.directions.shape[0]),
                    faces=None if res is None else res.faces,
                    times_ms=times,
                    pose_ok=pose_ok,
                    decision=decision,
                )
            )
        await self._periodic_io()

    def _notify(self, record: UpdateRecord) -> None:
        if self._on_update is not None:
            self._on_update(record)
        for listener in self.map_listeners:
            try:
                listener(record)
            except Exception:  # noqa: BLE001 - an observer's bug must not stop the node
                log.exception("map listener failed")

    @property
    def selection(self) -> Any:
        """The samples of the current map (gleam_node.mapping.store.Selection), None before the first."""
        return self._selection

    @property
    def map_time_s(self) -> float | None:
        return self._map_time_s

    @property
    def quality(self) -> dict[str, Any] | None:
        """The latest score of the map against the scene's truth (synthetic cameras), else None."""
        return self._quality

    async def _compose_map(
        self, map_time_s: float | None, times: dict[str, float], lists: list[Any] = (), own: tuple | None = None
    ):
        """Store and compose (``_compose``) off the loop; the new map becomes current."""
        t0 = time.perf_counter()
        self._last_compose_loop_s = asyncio.get_running_loop().time()
        if self.link is not None:
            self._present_peers = frozenset(self.link.peers)  # read on the loop, used by the worker
        sel, res, map_time_s = await self._worker.run(self._stop, self._compose, map_time_s, lists, own, times)
        if res is not None:
            times["composition"] = (time.perf_counter() - t0) * 1e3
            self.result = res
            # The selection and time of the map that is current: with no fresh sample the last map
            # stays (a renderer keeps its light), and stats.json says what made it and how old it is.
            self._selection = sel
            self._map_time_s = map_time_s
        return sel, res

    async def _peer_update(self) -> None:
        """Recompose because peers' lists arrived between our own updates. Map time: the newest
        capture among the lists now stored (ours or the peers'), never in the future."""
        t_start = time.perf_counter()
        times: dict[str, float] = {}
        lists = self._take_received()
        received = len(lists)
        if not received:
            return
        sel, res = await self._compose_map(None, times, lists)
        map_time_s = self._map_time_s
        self._peer_composes += 1
        for k, v in times.items():
            self._times[k].add(v)
        if self._on_update is not None or self.map_listeners:
            self._notify(
                UpdateRecord(
                    index=self._updates,
                    started_s=t_start,
                    map_time_s=map_time_s,
                    scene_time_s=None,
                    sampled=0,
                    sent=0,
                    received_lists=received,
                    composed_samples=int(sel.directions.shape[0]),
                    faces=None if res is None else res.faces,
                    times_ms=times,
                    pose_ok=False,
                    decision=None,
                    trigger="peer",
                )
            )
        await self._periodic_io()

    # ------------------------------------------------------------------------------ outputs/stats

    async def _periodic_io(self, *, final: bool = False) -> None:
        """Write outputs / quality / stats when due. They run as one background task (worker
        threads), so slow disks or a big PNG never delay the next update; if the previous batch is
        still running the due work waits for the next update. ``final`` waits and writes
        everything."""
        cfg = self.config
        now = time.monotonic()
        if final and self._io_task is not None:
            with contextlib.suppress(Exception):
                await self._io_task
        elif self._io_task is not None and not self._io_task.done():
            return
        if self._io_task is not None and self._io_task.done():
            exc = None if self._io_task.cancelled() else self._io_task.exception()
            self._io_task = None
            if exc is not None:
                log.error("writing outputs failed: %s", exc)
        force = final or cfg.once
        write = (
            cfg.out_dir is not None
            and self.result is not None
            and (force or now - self._last_write_mono_s >= cfg.write_interval_s)
        )
        if final and cfg.once and self.result is self._written_result:
            write = False  # --once wrote this very map already; writing it again doubles the run's I/O
        stats_due = force or now - self._last_stats_mono_s >= cfg.stats_interval_s
        quality = (
            stats_due
            and cfg.quality
            and self.scene is not None
            and self.result is not None
            and (force or now - self._last_quality_mono_s >= cfg.quality_interval_s)
        )
        if write:
            self._last_write_mono_s = now
        if stats_due:
            self._last_stats_mono_s = now
        if quality:
            self._last_quality_mono_s = now
        if write or stats_due:
            snap = _Snapshot(self.result, self._selection, self._map_time_s, self._scene_time_s)
            job = self._io(snap, write=write, quality=quality, stats=stats_due and cfg.out_dir is not None)
            if final or cfg.once:
                await job
            else:
                self._io_task = asyncio.create_task(job, name="gleam-node-io")
        if cfg.once:  # one frame: no rates or intervals to report, only what it made
            if final and self.result is not None:
                log.info("%s", self._one_shot_line())
        elif final or now - self._last_status_mono_s >= cfg.status_interval_s:
            self._last_status_mono_s = now
            log.info("%s", self.status_line())

    async def _io(self, snap: _Snapshot, *, write: bool, quality: bool, stats: bool) -> None:
        from gleam_node.outputs.files import write_json_atomic

        if write:
            t0 = time.perf_counter()
            await self._io_worker.submit(self._write_outputs, snap)
            self._times["outputs"].add((time.perf_counter() - t0) * 1e3)
        if quality:
            self._quality = await self._io_worker.submit(self._compute_quality, snap)
        if stats:
            await self._io_worker.submit(
                write_json_atomic, pathlib.Path(self.config.out_dir) / STATS_FILE, self.stats()
            )

    def _write_outputs(self, snap: _Snapshot) -> None:
        from gleam_node.outputs.files import write_outputs

        sel = snap.selection
        nodes = sorted(set(sel.node_ids)) if sel is not None else [self.config.node_id]
        ball = self._ball
        extra = {"node_id": self.config.node_id, "policy": self.policy.name, "target_id": self.target.target_id}
        if ball is not None:
            extra["ball"] = ball.to_dict()
        write_outputs(
            pathlib.Path(self.config.out_dir),
            snap.result,
            time_s=snap.map_time_s,
            sample_count=int(snap.result.sample_count),
            nodes=nodes,
            frame="camera" if ball is not None else self.config.output_frame,
            extra_metadata=extra,
        )
        if ball is not None:
            ball.write_previews(pathlib.Path(self.config.out_dir), snap.result.faces)
        self._outputs_written += 1
        self._written_result = snap.result
        # Said once clipping persists (three writes, a second apart: an auto bracket reaches a sun
        # within about a second), or at once for a single shot; a warning when a bracket was meant
        # to reach it, else information (one 8-bit frame per update clips a sun by design).
        self._clipped_writes = self._clipped_writes + 1 if snap.result.clipped_texels else 0
        if self._clipped_writes >= (1 if self.config.once else 3) and not self._warned_clipped_map:
            self._warned_clipped_map = True
            c = self._clipped_summary()
            bracketed = self.feed is not None and self.feed.exposure.bracket is not None
            log.log(
                logging.WARNING if bracketed else logging.INFO,
                "map: %d texels (%.2f %% of the sphere, %.1f %% of the map's energy) were clipped in every "
                "exposure: their light is a lower bound (cubemap.npz clipped_mask, light.json lower_bound)",
                c["clipped_texels"],
                100 * c["clipped_solid_angle_fraction"],
                100 * c["clipped_energy_fraction"],
            )

    def _reference_of_truth(self, scene_time_s: float, truth_gain) -> Any:
        """SH9, light and bright share of the truth from the environment at full resolution (once per
        environment state and scale: the procedural room's lamp may switch off)."""
        from gleam_node.outputs import metrics

        full = self.scene.environment_faces(scene_time_s)
        key = (id(full), None if truth_gain is None else tuple(np.round(np.asarray(truth_gain, float), 6)))
        if self._truth_reference is None or self._truth_reference[0] != key:
            self._truth_reference = (key, metrics.truth_reference(full, truth_gain))
        return self._truth_reference[1]

    def _warm_quality(self) -> None:
        """The first score's one-time work (the environment at full resolution, its reference, the
        coverage metric's neighbour table: ~1 s), done on the outputs thread before any write, so
        no write and no stop waits behind it."""
        from gleam_node.outputs import metrics

        epoch_s = getattr(self.feed.source, "epoch_s", None)  # the synthetic scene's clock
        self._reference_of_truth(0.0 if epoch_s is None else time.time() - epoch_s, self._truth_gain)
        metrics.coverage(np.array([[0.0, 0.0, 1.0]], np.float32))

    def _compute_quality(self, snap: _Snapshot) -> dict[str, Any] | None:
        from gleam_node.outputs import metrics

        if snap.scene_time_s is None or snap.selection is None:
            return None
        sel = snap.selection
        # Compared at a fixed 32 texels a face: cheap at every preset, and comparable across them.
        size = min(QUALITY_FACE_SIZE, self.policy.face_size)
        truth = self.scene.ground_truth_cubemap(size, snap.scene_time_s)
        truth_gain, reference = self._truth_gain, "own camera"
        if self.gains is not None and self.gains.reference == "room":
            # Our map is on the room's reference (we sample nothing ourselves): scored on that.
            room = self.gains.room_dict()["log_gain"]
            scale = getattr(self.feed.source, "room_reference_gain", lambda nodes: None)(room)
            truth_gain, reference = (scale, "room") if scale is not None else (truth_gain, "own camera (room unknown)")
        if truth_gain is not None:
            truth = truth * truth_gain
        q = metrics.compare(
            metrics.resample_faces(snap.result.faces, size),
            truth,
            sel.directions,
            reference=self._reference_of_truth(snap.scene_time_s, truth_gain),
        )
        out = {k: _jsonable(v) for k, v in dict(q).items()}
        # Coverage of this node's own samples in the same map: what it would cover alone.
        start = 0
        for node in sorted(sel.per_node_samples):  # Selection concatenates nodes in sorted order
            n = sel.per_node_samples[node]
            if node == self.config.node_id:
                own = sel.directions[start : start + n]
                out["coverage_own"] = _jsonable(metrics.coverage(own)) if n else 0.0
            start += n
        out.setdefault("coverage_own", 0.0)
        out["colour_reference"] = reference
        out["scene_time_s"] = round(float(snap.scene_time_s), 4)
        return out

    def stats(self) -> dict[str, Any]:
        """The stats.json document (see the module docstring of cli for field meanings)."""
        elapsed_s = max(1e-9, time.monotonic() - self._started_mono_s)
        sel = self._selection
        link: dict[str, Any] = {"connected": False}
        if self.link is not None:
            s = self.link.stats
            # Rate over the time since the first send: the uplink is idle before the join.
            since_s = None if s.first_send_s is None else max(1e-3, time.time() - s.first_send_s)
            total_up = s.bytes_sent + s.control_bytes_sent
            link = {
                "connected": True,
                "endpoint": self.link.endpoint,
                "joined": bool(self.link.joined),
                "host_epoch": self.link.host_epoch,
                "peers": sorted(self.link.peers - {self.config.node_id}),
                "lists_sent": s.lists_sent,
                "bytes_sent": s.bytes_sent,
                "control_bytes_sent": s.control_bytes_sent,
                "lists_received": s.lists_received,
                "bytes_received": s.bytes_received,
                "uplink_bytes_per_s": None if since_s is None else round(total_up / since_s, 1),
                "uplink_cap_bytes_per_s": self.config.bandwidth_bytes_per_s,
                "sending_s": None if since_s is None else round(since_s, 3),
                "downlink_bytes_per_s": round(s.bytes_received / elapsed_s, 1),
                "send_queue_lists": self.link.send_queue_length,
                "transport": _jsonable(s.as_dict()),
            }
        d = self._last_decision
        interval = self._times["update_interval"]
        doc = {
            "node_id": self.config.node_id,
            "target_id": self.target.target_id if self.target is not None else None,
            "policy": self.policy.to_dict(),
            "kernels": self.kernels,  # the backend of the latest update (numpy-first: numpy until loaded)
            "camera": self.config.camera,
            "running": not (self._stop is not None and self._stop.is_set()),
            "stop_reason": self._stop_reason,
            "started_unix_s": round(self._started_unix_s, 3),
            "elapsed_s": round(elapsed_s, 3),
            "updates": self._updates,
            "peer_composes": self._peer_composes,
            "frames_sampled": self._frames_sampled,
            "skipped_update_slots": self._skipped_slots,
            "pose_failures": dict(self._pose_failures),
            "times_ms": {k: v.to_dict() for k, v in self._times.items()},
            "update_interval_ms": {"target": self.policy.update_interval_ms, **interval.to_dict()},
            "samples": {
                "sent": self._samples_sent,
                "received": self._samples_received,
                "lists_published": self._lists_published,
                "lists_received": self._lists_received,
                "bad_peer_lists": dict(self._bad_peer_lists),
                "own_frame_samples": 0 if self._own_frame is None else int(self._own_frame.count),
                "rejected_pixels": {"last_update": dict(self._rejected_last), "total": dict(self._rejected_total)},
            },
            "cubemap": {
                "face_size": self.policy.face_size,
                "sample_count": 0 if sel is None else int(sel.directions.shape[0]),
                "list_count": 0 if sel is None else int(sel.list_count),
                "nodes": [] if sel is None else sorted(set(sel.node_ids)),
                "newest_sample_age_ms": None
                if sel is None or not sel.directions.shape[0]
                else round(float(sel.newest_age_s) * 1e3, 1),
                "oldest_sample_age_ms": None
                if sel is None or not sel.directions.shape[0]
                else round(float(sel.oldest_age_s) * 1e3, 1),
                "map_time_unix_s": self._map_time_s,
                "outputs_written": self._outputs_written,
                "clipped_samples": 0 if sel is None or sel.clipped is None else int(np.count_nonzero(sel.clipped)),
                # Texels whose value is a lower bound (clipped samples): count, share of the sphere and of
                # the map's energy (gleam_node.outputs.files.clipped_summary).
                **self._clipped_summary(),
            },
            "scheduler": None
            if d is None
            else {
                "samples_per_list": d.samples_per_list,
                "list_bytes": d.budget.list_bytes,
                "limited_by": d.budget.limited_by,
                "scale": round(d.scale, 3),
                "backoffs": self.scheduler.decreases,
                "uplink_cap_bytes_per_s": self.config.bandwidth_bytes_per_s,
                "downlink_cap_bytes_per_s": self.config.effective_downlink_bytes_per_s,
            },
            "link": link,
            "camera_feed": None if self.feed is None else self.feed.to_dict(),
            "quality": self._quality,
            "peer_gains": None if self.gains is None else self.gains.to_dict(),
            "room_gains": None if self.gains is None else self.gains.room_dict(),
        }
        if self._ball is not None:
            doc["ball"] = _jsonable(self._ball.to_dict())
        if self._failure:
            doc["failure"] = self._failure
        return doc

    def _clipped_summary(self) -> dict[str, Any]:
        from gleam_node.outputs.files import clipped_summary

        res = self.result
        if res is None:
            return {"clipped_texels": 0, "clipped_solid_angle_fraction": 0.0, "clipped_energy_fraction": 0.0}
        return _jsonable(clipped_summary(res.faces, res.clipped_mask))

    def status_line(self) -> str:
        now = time.monotonic()
        t_prev, upd_prev, sent_prev = self._status_prev
        dt = max(1e-9, now - t_prev)
        sent_bytes = self.link.stats.bytes_sent if self.link is not None else 0
        self._status_prev = (now, self._updates, sent_bytes)
        sel = self._selection
        n = 0 if sel is None else int(sel.directions.shape[0])
        age = "-" if not n else f"{sel.newest_age_s * 1e3:.0f}-{sel.oldest_age_s * 1e3:.0f} ms"
        iv = self._times["update_interval"]
        interval = f"{iv.mean:.0f}±{iv.sd:.0f}" if iv.n else "-"
        parts = [
            f"node {self.config.node_id}: {(self._updates - upd_prev) / dt:.1f} upd/s "
            f"(interval {interval} ms of {self.policy.update_interval_ms})",
            f"map {n} samples age {age}",
            f"sampled {self._frames_sampled} frames",
        ]
        if self.link is not None:
            d = self._last_decision
            peers = len(self.link.peers - {self.config.node_id})
            parts.append(f"peers {peers}{'' if self.link.joined else ' (host not joined)'}")
            parts.append(f"up {(sent_bytes - sent_prev) / dt / 1000:.1f} kB/s")
            if d is not None:
                parts.append(f"S={d.samples_per_list} ({d.budget.limited_by}, x{d.scale:.2f})")
        if self.feed is not None and self.feed.state != "open":
            parts.append(f"camera {self.feed.state}")
        # Log-space PSNR: linear PSNR of an HDR map is ruled by the few sun texels alone.
        if self._quality and self._quality.get("psnr_log_db") is not None:
            parts.append(f"psnr(log) {self._quality['psnr_log_db']:.1f} dB")
        return ", ".join(parts)

    def _one_shot_line(self) -> str:
        sel = self._selection
        n = 0 if sel is None else int(sel.directions.shape[0])
        where = f", written to {self.config.out_dir}" if self._outputs_written else ""
        return (
            f"node {self.config.node_id}: one shot: {n} samples in a map of {self.result.faces.shape[1]}² texels "
            f"a face{where} ({time.monotonic() - self._started_mono_s:.1f} s)"
        )

    async def _shutdown(self, link_task: asyncio.Task | None) -> None:
        try:
            if self.result is not None or self.config.out_dir is not None:
                await self._periodic_io(final=True)
        except Exception:  # noqa: BLE001 - never lose the close below
            log.exception("writing the final outputs failed")
            self._exit_code = self._exit_code or 1
        if self.link is not None:
            if self.config.once and self._stop_reason == "--once done":
                await self._drain_uplink(1.0)
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self.link.close(), timeout=2.0)
        if link_task is not None:
            if not link_task.done():
                link_task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await asyncio.wait_for(link_task, timeout=2.0)
        await self._close_feed()
        self._io_worker.close()
        # --once fails loudly by itself; so does a run that failed for another reason (its last line says why).
        if self._sample_watch is not None and not self.config.once and not self._failure:
            self._sample_watch.at_exit(self._frames_sampled, self._pose_failures)
        if not self.config.once:
            log.info(
                "node %s stopped (%s): %d updates, %d frames sampled",
                self.config.node_id,
                self._stop_reason or "done",
                self._updates,
                self._frames_sampled,
            )


def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, deque)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist())
    if isinstance(v, (np.floating, float)):
        f = float(v)
        return round(f, 6) if math.isfinite(f) else None
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.bool_,)):
        return bool(v)
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return _jsonable(dataclasses.asdict(v))
    return v


async def _cancel(task: asyncio.Task | None) -> None:
    if task is not None and not task.done():
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)


async def _read_ready_file(path: pathlib.Path, timeout_s: float, stop: asyncio.Event | None = None) -> str:
    """The endpoint gleam-host --ready-file wrote (waits for the file to appear; Stopped if ``stop``)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            text = pathlib.Path(path).read_text(encoding="utf-8").strip()
            if text:
                return text.splitlines()[0].strip()
        except FileNotFoundError:
            pass
        if time.monotonic() >= deadline:
            raise ValueError(f"--host-ready-file {path}: no endpoint written within {timeout_s:.0f} s")
        if stop is None:
            await asyncio.sleep(0.05)
            continue
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(stop.wait(), 0.05)
        if stop.is_set():
            raise Stopped("waiting for --host-ready-file")
