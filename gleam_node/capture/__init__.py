"""Capture: camera sources (webcams, streams, video and image files), frames, colour, intrinsics,
and the exposure stage (brackets: fixed ``bracket``, scene-driven ``auto_bracket``; responses).

The synthetic scene (gleam_node.synthetic) is opened through capture.camera's registry of source
schemes: it models the whole world (room, target, ball), so it sits above the pipeline stages.
"""
