"""Mapping: samples -> cube map (sample store, composition, cube-map geometry, SH9 and main light, environment files)."""
