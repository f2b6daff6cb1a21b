"""Policies: Table 6.1 presets, registry, TOML files, and how each priority thins a list."""

from __future__ import annotations

import pathlib

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from gleam_node.policy import (
    DEFAULT_POLICY,
    PRESETS,
    Policy,
    PolicyError,
    get_policy,
    load_policy_file,
    policy_names,
    retention_window_s,
)

EXAMPLES = pathlib.Path(__file__).resolve().parents[2] / "gleam_node" / "examples"

# Thesis Table 6.1: samples per list, skipping factor, age (ms), update interval (ms).
TABLE_6_1 = {
    "resolution-1": (4000, 0, 1000, 1000),
    "resolution-2": (2000, 0, 1000, 500),
    "coverage-3": (4000, 1, 500, 1000),
    "coverage-4": (800, 2, 500, 200),
    "freshness-5": (800, 0, 25, 200),
    "freshness-6": (400, 1, 25, 100),
}


def test_presets_match_table_6_1():
    assert set(PRESETS) == set(TABLE_6_1)
    for name, (samples, skip, age, interval) in TABLE_6_1.items():
        p = get_policy(name)
        assert (p.samples_per_list, p.skip_pixels, p.max_age_ms, p.update_interval_ms) == (samples, skip, age, interval)
        assert p.priority == name.split("-")[0]
    assert DEFAULT_POLICY in policy_names()


def test_unknown_policy_names_the_known_ones():
    with pytest.raises(PolicyError, match="unknown policy 'fastest'.*coverage-4"):
        get_policy("fastest")


def test_coverage_thins_by_stride_others_by_truncation():
    cov, res, fresh = get_policy("coverage-4").thesis(), get_policy("resolution-2"), get_policy("freshness-5")
    idx = cov.thin_indices(800, 200)
    assert len(idx) == 200 and idx[0] == 0 and idx[-1] >= 796  # reaches the outer (wide) samples
    assert np.all(np.diff(idx) == 4)
    np.testing.assert_array_equal(res.thin_indices(800, 200), np.arange(200))
    np.testing.assert_array_equal(fresh.thin_indices(800, 200), np.arange(200))
    np.testing.assert_array_equal(cov.thin_indices(50, 200), np.arange(50))


@given(count=st.integers(0, 5000), budget=st.integers(0, 5000))
def test_thin_indices_are_increasing_unique_in_range(count, budget):
    for name in ("coverage-3", "resolution-1"):
        idx = get_policy(name).thin_indices(count, budget)
        assert len(idx) == min(count, budget)
        assert np.all(np.diff(idx) > 0)
        if len(idx):
            assert idx[0] == 0 and idx[-1] < count


def test_retention_window_is_age_plus_interval():
    assert retention_window_s(get_policy("freshness-5")) == pytest.approx(0.225)
    assert retention_window_s(get_policy("resolution-1")) == pytest.approx(2.0)


def test_policy_validation_names_the_field():
    with pytest.raises(PolicyError, match="samples_per_list=0"):
        Policy("x", "coverage", 0, 0, 100, 100, 32, 1)
    with pytest.raises(PolicyError, match="priority 'speed'"):
        Policy("x", "speed", 10, 0, 100, 100, 32, 1)  # type: ignore[arg-type]
    with pytest.raises(PolicyError, match="face_size must be an integer"):
        Policy("x", "coverage", 10, 0, 100, 100, 32.0, 1)  # type: ignore[arg-type]
    # Only what composition accepts: a bad file fails at load, not at the first update.
    with pytest.raises(PolicyError, match=r"face_size=8 is outside \[16, 512\]"):
        Policy("x", "coverage", 10, 0, 100, 100, 8, 1)
    with pytest.raises(PolicyError, match=r"radius_texels=17 is outside \[0, 16\]"):
        Policy("x", "coverage", 10, 0, 100, 100, 16, 17)


def test_policy_file_full_and_based_on_a_preset(tmp_path):
    full = tmp_path / "full.toml"
    full.write_text(
        '[policy]\nname = "mine"\npriority = "freshness"\nsamples_per_list = 300\n'
        "skip_pixels = 1\nmax_age_ms = 50\nupdate_interval_ms = 100\nface_size = 16\n"
        "radius_texels = 1\n"
    )
    p = load_policy_file(full)
    assert (p.name, p.samples_per_list, p.max_age_ms) == ("mine", 300, 50)
    based = tmp_path / "based.toml"
    based.write_text('base = "coverage-4"\nupdate_interval_ms = 250\n')
    q = load_policy_file(based)
    assert q.update_interval_ms == 250 and q.samples_per_list == 800 and q.skip_pixels == 2
    assert q.name == "coverage-4-custom"


@pytest.mark.parametrize(
    "text, message",
    [
        ('base = "coverage-4"\nsamples_per_lst = 3\n', "unknown policy key.*samples_per_lst"),
        ('name = "a"\n', "missing policy key"),
        ('base = "coverage-4"\nmax_age_ms = -5\n', "max_age_ms=-5"),
        ('base = "nope"\n', "unknown policy 'nope'"),
        ("this is not toml", "invalid TOML"),
    ],
)
def test_bad_policy_files_say_what_and_where(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(PolicyError, match=message) as info:
        load_policy_file(path)
    assert str(path) in str(info.value)
    assert "\n" not in str(info.value)


def test_missing_policy_file(tmp_path):
    with pytest.raises(PolicyError, match="cannot read policy file"):
        load_policy_file(tmp_path / "absent.toml")


def test_example_policy_files_load_and_match_presets():
    files = sorted(EXAMPLES.glob("policy-*.toml"))
    assert files, f"no policy examples in {EXAMPLES}"
    for path in files:
        p = load_policy_file(path)
        if p.name in PRESETS:
            assert p == PRESETS[p.name]


def test_spread_lists_thin_to_their_head_and_thesis_variant_restores_the_thesis():
    cov = get_policy("coverage-4")
    assert cov.list_order == "spread" and cov.own_map == "frame" and cov.composition == "mean"
    np.testing.assert_array_equal(cov.thin_indices(800, 200), np.arange(200))  # coverage-first head
    assert get_policy("resolution-1").list_order == "centre" and get_policy("freshness-6").list_order == "centre"
    t = cov.thesis()
    assert (t.list_order, t.own_map, t.composition) == ("centre", "list", "thesis")
    assert (t.samples_per_list, t.skip_pixels, t.update_interval_ms) == (800, 2, 200)
    assert cov.max_own_frame_samples == 64 * 6 * 32 * 32


def test_policy_choice_fields_are_checked(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('base = "coverage-4"\nsample_order = "random"\n')
    with pytest.raises(PolicyError, match="sample_order 'random' is not one of auto, spread, centre"):
        load_policy_file(bad)
    ok = tmp_path / "ok.toml"
    ok.write_text('base = "coverage-4"\nown_map = "list"\ncomposition = "thesis"\n')
    p = load_policy_file(ok)
    assert p.own_map == "list" and p.composition == "thesis"
