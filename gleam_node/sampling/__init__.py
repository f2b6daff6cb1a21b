"""Sampling: a posed frame -> radiance samples (direction in the target frame -> linear RGB), spheres and meshes."""
