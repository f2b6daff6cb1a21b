"""Why a frame gave no samples, in one line a user can act on (for "no samples from the frame" errors)."""

from __future__ import annotations

_POSE_REASONS = {
    "no_marker": "no marker found in the frame",
    "too_small": "the marker is too small in the frame (under 12 px a side)",
    "reprojection": "the marker's pose does not fit its corners (reprojection error too large)",
    "behind_camera": "the marker's pose puts it behind the camera",
    "too_few_corners": "too few ChArUco board corners found",
    "pnp_failed": "the pose solver failed on the marker's corners",
}


def no_samples_reason(pose, samples, target=None, detail: str = "") -> str:
    """A short explanation for a frame with a failed pose or an empty ``Samples``.

    pose: gleam_node.pose.tracking.Pose (or None: no frame); samples: Samples or None; target: the
    Target (names the marker); detail: extra words from the pose stage (e.g. the ball finder's).
    """
    if pose is None:
        return "no frame from the camera"
    if not pose.ok:
        if pose.reason not in _POSE_REASONS and detail:
            return detail
        what = _POSE_REASONS.get(pose.reason, pose.reason or "no pose")
        marker = getattr(target, "marker", None)
        if pose.reason == "no_marker" and marker is not None:
            what = f"no marker {marker.dictionary} id {marker.marker_id} found in the frame"
        return f"{what}{': ' + detail if detail else ''}"
    rejected = dict(getattr(samples, "rejected", {}) or {})
    if rejected.get("object_off_screen"):
        return "the object's projection is off the frame (check the target's [object] placement)"
    total = sum(v for k, v in rejected.items() if k != "no_pose")
    if total == 0:
        return "the object covers no pixel of the frame"
    parts = ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in sorted(rejected.items(), key=lambda kv: -kv[1]))
    if rejected.get("saturated", 0) >= 0.9 * total:
        return f"all {total} object pixels were rejected, nearly all saturated (lower the exposure): {parts}"
    return f"all {total} object pixels were rejected: {parts}"
