"""Codecs of SampleList's per-list fields: the solid-angle runs and the gain report. Pure numpy.

``solid_angle_runs`` (bin): K runs of 12 bytes, little endian, ``uint32 count``, ``float32 sr``,
``float32 weight``: each of the first ``count_0`` samples of the list covers ``sr_0`` steradians of
the sphere of directions (the solid angle its pixel's reflection covers: where it lands) and counts
``weight_0`` times that in a texel's mean (1: it stands for itself; more: it also stands for
samples of the sender's view that the list left out), the next ``count_1`` samples ``sr_1`` and
``weight_1``, and so on; the counts add up to the list's ``count``. Empty: the solid angles are
unknown (the receiver weighs such samples as points). A sender groups its samples into a few runs
of similar solid angle (``MAX_SOLID_ANGLE_RUNS`` at most), so a list of N samples carries 12 K
bytes instead of 8 N.

``gain_report`` (bin, with the id list ``gain_peers``): 24 bytes per peer, little endian float32:
``ln f_r, ln f_g, ln f_b, sigma_r, sigma_g, sigma_b``, where ``f`` is the factor by which the
sender multiplies that peer's radiance to bring it to its own camera's scale (its estimate of the
ratio of the two cameras' gains, from directions both see) and ``sigma`` its standard error in log
units. Every node solves the same least-squares problem over all reports (gleam_node.mapping.gains).
"""

from __future__ import annotations

import numpy as np

from .errors import ProtocolError

__all__ = [
    "MAX_SOLID_ANGLE_RUNS",
    "SOLID_ANGLE_RUN_BYTES",
    "GAIN_REPORT_BYTES",
    "encode_solid_angle_runs",
    "decode_solid_angle_runs",
    "solid_angles_from_runs",
    "encode_gain_report",
    "decode_gain_report",
]

MAX_SOLID_ANGLE_RUNS = 256  # a receiver refuses more (a sender needs ~16)
SOLID_ANGLE_RUN_BYTES = 12
GAIN_REPORT_BYTES = 24  # per peer
MAX_LOG_GAIN = 20.0  # |ln f| above this (a factor of 5e8) is garbage, not a camera

_RUN_DTYPE = np.dtype([("count", "<u4"), ("sr", "<f4"), ("weight", "<f4")])
_GAIN_DTYPE = np.dtype([("log", "<f4", 3), ("sigma", "<f4", 3)])
assert _RUN_DTYPE.itemsize == SOLID_ANGLE_RUN_BYTES and _GAIN_DTYPE.itemsize == GAIN_REPORT_BYTES


def encode_solid_angle_runs(counts, solid_angles_sr, weights=None) -> bytes:
    """(K,) counts (ints >= 1), (K,) solid angles (finite, > 0, sr) and (K,) weights (finite, > 0;
    default 1) -> the field's bytes. Raises ProtocolError (bad_field / non_finite) on local misuse."""
    c = np.asarray(counts)
    s = np.asarray(solid_angles_sr, dtype=np.float64)
    w = np.ones(s.shape) if weights is None else np.asarray(weights, dtype=np.float64)
    if c.ndim != 1 or s.shape != c.shape or w.shape != c.shape:
        raise ProtocolError(
            "bad_field",
            f"encode_solid_angle_runs: counts {c.shape}, solid angles {s.shape} and weights {w.shape} must be (K,)",
        )
    if len(c) > MAX_SOLID_ANGLE_RUNS:
        raise ProtocolError("too_large", f"encode_solid_angle_runs: {len(c)} runs, max {MAX_SOLID_ANGLE_RUNS}")
    if len(c) and (not np.issubdtype(c.dtype, np.integer) or c.min() < 1 or c.max() > 2**32 - 1):
        raise ProtocolError("bad_field", "encode_solid_angle_runs: counts must be integers >= 1")
    if not (np.all(np.isfinite(s)) and np.all(np.isfinite(w))):
        raise ProtocolError("non_finite", "encode_solid_angle_runs: solid angles and weights must be finite")
    if len(s) and not (np.all(s.astype(np.float32) > 0) and np.all(w.astype(np.float32) > 0)):
        raise ProtocolError("bad_field", "encode_solid_angle_runs: solid angles and weights must be > 0")
    out = np.empty(len(c), _RUN_DTYPE)
    out["count"], out["sr"], out["weight"] = c, s, w
    return out.tobytes()


def decode_solid_angle_runs(
    buf, count: int, where: str = "solid_angle_runs"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The runs (counts (K,) int64, solid angles (K,) float32, weights (K,) float32) of a list of
    ``count`` samples. Raises ProtocolError: bad_field (length, a zero count, solid angle or
    weight), non_finite, too_large, count_mismatch (counts not adding up to ``count``). Empty
    bytes: three empty arrays."""
    n = len(buf)
    if n % SOLID_ANGLE_RUN_BYTES:
        raise ProtocolError("bad_field", f"{where} has {n} bytes, not a multiple of {SOLID_ANGLE_RUN_BYTES}")
    if n // SOLID_ANGLE_RUN_BYTES > MAX_SOLID_ANGLE_RUNS:
        raise ProtocolError("too_large", f"{where} has {n // SOLID_ANGLE_RUN_BYTES} runs, max {MAX_SOLID_ANGLE_RUNS}")
    rec = np.frombuffer(buf, dtype=_RUN_DTYPE)
    counts, sr, w = rec["count"].astype(np.int64), rec["sr"].astype(np.float32), rec["weight"].astype(np.float32)
    if not (np.all(np.isfinite(sr)) and np.all(np.isfinite(w))):
        raise ProtocolError("non_finite", f"{where} holds a solid angle or weight that is not finite")
    if n and (counts.min() < 1 or not np.all(sr > 0) or not np.all(w > 0)):
        raise ProtocolError("bad_field", f"{where}: every run needs a count >= 1, a solid angle > 0 and a weight > 0")
    if n and int(counts.sum()) != count:
        raise ProtocolError("count_mismatch", f"{where} covers {int(counts.sum())} samples, count is {count}")
    return counts, sr, w


def solid_angles_from_runs(buf, count: int) -> tuple[np.ndarray, np.ndarray] | None:
    """(solid angle (count,), weight (count,)) float32 of every sample of the list, or None when the
    field is empty."""
    if not len(buf):
        return None
    counts, sr, w = decode_solid_angle_runs(buf, count)
    return np.repeat(sr, counts), np.repeat(w, counts)


def encode_gain_report(log_gains, sigma_log) -> bytes:
    """(K, 3) ln factors and (K, 3) standard errors (> 0, log units) -> the field's bytes."""
    lg = np.asarray(log_gains, dtype=np.float64).reshape(-1, 3)
    sg = np.asarray(sigma_log, dtype=np.float64).reshape(-1, 3)
    if lg.shape != sg.shape:
        raise ProtocolError("bad_field", f"encode_gain_report: gains {lg.shape} and sigmas {sg.shape} differ")
    if not (np.all(np.isfinite(lg)) and np.all(np.isfinite(sg))):
        raise ProtocolError("non_finite", "encode_gain_report: gains and sigmas must be finite")
    if np.any(np.abs(lg) > MAX_LOG_GAIN) or (len(sg) and not np.all(sg.astype(np.float32) > 0)):
        raise ProtocolError("bad_field", f"encode_gain_report: |ln gain| must be <= {MAX_LOG_GAIN} and sigmas > 0")
    out = np.empty(len(lg), _GAIN_DTYPE)
    out["log"], out["sigma"] = lg, sg
    return out.tobytes()


def decode_gain_report(buf, peers: int, where: str = "gain_report") -> tuple[np.ndarray, np.ndarray]:
    """(ln factors (K, 3) float32, sigmas (K, 3) float32) of a report on ``peers`` peers. Raises
    ProtocolError: bad_field (length, |ln f| > MAX_LOG_GAIN, sigma <= 0), non_finite."""
    if len(buf) != GAIN_REPORT_BYTES * peers:
        raise ProtocolError(
            "bad_field", f"{where} has {len(buf)} bytes, {peers} peers need {GAIN_REPORT_BYTES * peers}"
        )
    rec = np.frombuffer(buf, dtype=_GAIN_DTYPE)
    lg, sg = rec["log"].astype(np.float32), rec["sigma"].astype(np.float32)
    if not (np.all(np.isfinite(lg)) and np.all(np.isfinite(sg))):
        raise ProtocolError("non_finite", f"{where} holds a value that is not finite")
    if np.any(np.abs(lg) > MAX_LOG_GAIN) or not np.all(sg > 0):
        raise ProtocolError("bad_field", f"{where}: |ln gain| must be <= {MAX_LOG_GAIN} and sigmas > 0")
    return lg, sg
