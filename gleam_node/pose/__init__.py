"""Pose: where the target is in each frame (ArUco markers and boards, fixed rigs) and what the target is."""
