"""The synthetic scene: a chrome ball (or a target file's mesh) above its marker in a known HDR room.

It models the whole world (room, target, camera), so it sits above the pipeline stages and is opened
through ``capture.camera``'s registry of source schemes (``synthetic:k=v,...``). Modules:
``scene`` (the scene, its camera source and ground truth), ``mesh`` (mesh objects drawn by ray
casting), ``pixels`` (pixels that integrate light over their area, as a sensor's do) and ``sun``
(a physically sized sun added to an HDRI: the hard outdoor case for tests and benchmarks).
"""

from gleam_node.synthetic.scene import (
    CubemapEnvironment,
    ProceduralEnvironment,
    SyntheticCamera,
    SyntheticConfig,
    SyntheticScene,
    linear_to_srgb8,
    load_environment_file,
    look_at_pose,
    open_synthetic,
    orbit_position,
)

__all__ = [
    "CubemapEnvironment",
    "ProceduralEnvironment",
    "SyntheticCamera",
    "SyntheticConfig",
    "SyntheticScene",
    "linear_to_srgb8",
    "load_environment_file",
    "look_at_pose",
    "open_synthetic",
    "orbit_position",
]
