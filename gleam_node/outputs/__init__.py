"""Outputs: what renderers and people read (atomic files, previews) and how good a map is against a truth (metrics)."""
