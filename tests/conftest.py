"""Shared test configuration: tier markers by folder, and the path to the real test data."""

from __future__ import annotations

import os
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
# GLEAM_SHARED_DATA: for checkouts not beside shared/ (e.g. git worktrees).
SHARED_DATA = pathlib.Path(os.environ.get("GLEAM_SHARED_DATA") or ROOT.parent / "shared" / "data")


def pytest_collection_modifyitems(config, items):
    for item in items:
        parts = pathlib.Path(str(item.fspath)).parts
        if "unit" in parts:
            item.add_marker(pytest.mark.unit)
        elif "integration" in parts:
            item.add_marker(pytest.mark.integration)
        # Every test that reads the real data is marked, so `-m realdata` / `-m "not realdata"` select
        # exactly those (docs/development.md lists them).
        if "shared_data" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.realdata)


@pytest.fixture(scope="session")
def shared_data() -> pathlib.Path:
    """The real HDR probes and cubemaps in ../shared/data; skips when they are not there."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real test data not found at {SHARED_DATA}")
    return SHARED_DATA
