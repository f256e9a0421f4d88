"""The config loader: every bad file is one line naming the key path and the problem."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from gateway.config import DEFAULT_CONFIG, ConfigError, config_from_dict, load_config

RAW = yaml.safe_load(DEFAULT_CONFIG.read_text())


def variant(**changes) -> dict:
    """The default config with dotted-path changes; a value of ... deletes the key."""
    data = copy.deepcopy(RAW)
    for dotted, value in changes.items():
        *parents, leaf = dotted.split("__")
        node = data
        for p in parents:
            node = node[p]
        if value is ...:
            del node[leaf]
        else:
            node[leaf] = value
    return data


def error_of(data: dict) -> str:
    with pytest.raises(ConfigError) as err:
        config_from_dict(data, source="cell.yaml")
    msg = str(err.value)
    assert "\n" not in msg
    return msg


def test_default_config_loads_and_is_dict_like():
    cfg = load_config()
    assert cfg.axes["B1"].max == 600.0
    assert list(cfg.axes) == ["X", "Y", "B1", "B2", "C"]
    assert cfg.cycle_ms == 2.0
    assert cfg.resolve("standard_path.csv") == DEFAULT_CONFIG.parent / "standard_path.csv"
    with pytest.raises(KeyError, match="unknown axis 'Z'"):
        cfg.axes["Z"]


def test_min_above_max_names_the_key():
    msg = error_of(variant(axes__B1__min=700.0))
    assert msg == "cell.yaml: axes.B1.max: must be > min (700.0)"


def test_missing_key():
    assert error_of(variant(kinematics__L_mm=...)) == "cell.yaml: kinematics.L_mm: required key is missing"
    assert error_of(variant(axes__C=...)) == "cell.yaml: axes.C: required key is missing"


def test_wrong_type():
    msg = error_of(variant(axes__X__vmax="fast"))
    assert msg.startswith("cell.yaml: axes.X.vmax: Input should be a valid number")
    assert "'fast'" in msg


def test_unknown_key_suggests_the_close_one():
    data = variant()
    data["axes"]["B2"]["vmaxx"] = 3.0
    assert error_of(data) == "cell.yaml: axes.B2.vmaxx: unknown key; did you mean 'vmax'?"
    data = variant()
    data["kinematic"] = {}
    assert "kinematic: unknown key; did you mean 'kinematics'?" in error_of(data)


def test_unknown_key_in_list_item_section():
    data = variant()
    data["laser"]["sensors"][2]["orign_mm"] = [0, 0, 0]
    assert "laser.sensors.2.orign_mm: unknown key; did you mean 'origin_mm'?" in error_of(data)


@pytest.mark.parametrize(
    ("changes", "expected"),
    [
        ({"axes__X__vmax": -1.0}, "axes.X.vmax: Input should be greater than 0"),
        ({"axes__Y__node_id": 1}, "axes: Y.node_id 1 is already used by axis X"),
        ({"axes__C__node_id": 200}, "axes.C.node_id: Input should be less than or equal to 127"),
        ({"kinematics__B0_mm": 1500.0}, "kinematics: B0_mm (1500.0) must be < 2 * L_mm (1400.0)"),
        (
            {"kinematics__tool_offset_mm": [1, 2]},
            "kinematics.tool_offset_mm: List should have at least 3 items",
        ),
        (
            {"target__ring_edges_mm": [10.0, 20.0]},
            "target.ring_edges_mm: must hold an odd number of radii, got 2",
        ),
        ({"target__ring_edges_mm": [10.0, 30.0, 20.0]}, "target.ring_edges_mm: must be increasing"),
        ({"axes__X__max": float("nan")}, "axes.X.max: Input should be a finite number"),
        (
            {"can__interface": "pcan"},
            "can.interface: Input should be 'virtual', 'socketcan' or 'udp_multicast'",
        ),
        ({"cycle_ms": 0.1}, "cycle_ms: Input should be greater than or equal to 0.5"),
        (
            {"gateway": {"read_us": 150.0}},
            "gateway.read_us = 150 must lie between gateway.spin_us (200) and the cycle (2000 us)",
        ),
        (
            {"cycle_ms": 0.5, "gateway": {"spin_us": 300.0}},
            "gateway.read_us = 250 (half the cycle) must lie between gateway.spin_us (300)",
        ),
    ],
)
def test_value_errors(changes, expected):
    assert expected in error_of(variant(**changes))


def test_counts_how_many_more_problems():
    msg = error_of(variant(axes__X__vmax=-1.0, axes__Y__amax=-1.0))
    assert msg.endswith("(and 1 more problem)")


def test_file_errors(tmp_path: Path):
    with pytest.raises(ConfigError, match="cannot read config"):
        load_config(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("axes:\n  X: [1, 2\n")
    with pytest.raises(ConfigError, match=r"bad.yaml:\d+:\d+: YAML syntax error"):
        load_config(bad)
    listy = tmp_path / "list.yaml"
    listy.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="must be a YAML mapping of sections, got list"):
        load_config(listy)


def test_relative_paths_resolve_against_the_config_file(tmp_path: Path):
    f = tmp_path / "cell.yaml"
    f.write_text(yaml.safe_dump(RAW))
    cfg = load_config(f)
    assert cfg.resolve(cfg.trajectory.path) == tmp_path / "standard_path.csv"


def test_overrides_merge_and_validate():
    cfg = load_config(overrides={"axes": {"X": {"vmax": 10.0}}})
    assert cfg.axes.X.vmax == 10.0 and cfg.axes.X.amax == RAW["axes"]["X"]["amax"]
    with pytest.raises(ConfigError, match=r"axes\.X\.vmax"):
        load_config(overrides={"axes": {"X": {"vmax": 0}}})


def test_config_is_immutable():
    cfg = load_config()
    with pytest.raises(ValueError, match="frozen"):
        cfg.axes.X.vmax = 1.0  # type: ignore[misc]


sections = sorted(k for k, v in RAW.items() if isinstance(v, dict))


@settings(max_examples=60, deadline=None)
@given(
    section=st.sampled_from(sections),
    key=st.text(st.characters(categories=["Ll", "Nd"], include_characters="_"), min_size=1, max_size=12),
)
def test_any_unknown_key_is_rejected_by_path(section, key):
    data = variant()
    if key in data[section]:
        return
    data[section][key] = 1
    assert f"{section}.{key}: unknown key" in error_of(data)


@settings(max_examples=60, deadline=None)
@given(
    axis=st.sampled_from(["X", "Y", "B1", "B2", "C"]),
    field=st.sampled_from(["counts_per_unit", "vmax", "amax", "jmax", "min", "max"]),
    junk=st.one_of(st.text(max_size=5), st.lists(st.integers(), max_size=2), st.none()),
)
def test_any_non_number_is_rejected_by_path(axis, field, junk):
    assert f"axes.{axis}.{field}: " in error_of(variant(**{f"axes__{axis}__{field}": junk}))
