"""Bad input of every kind: path files, unreachable points, impossible limits; the CLI's exit status 2;
properties of the path parser and of the frame transforms."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from cellgate.main import main
from gateway.kinematics import KinematicsError, PosePlatform
from gateway.trajectory import PathError, TrajectoryError, parse_path, plan_path
from gateway.trajectory.path import (
    apply_transform,
    homogeneous,
    path_in_A,
    pose_transforms,
    transforms_to_poses,
)

GOOD = "x_mm,z_mm,alpha_deg\n0,0,0\n500,10,0.5\n1000,0,0\n"


@pytest.mark.parametrize(
    "text, message",
    [
        ("", "empty path file"),
        ("# only a comment\n", "empty path file"),
        ("x_mm,z_mm\n0,0\n", "missing column 'alpha_deg'"),
        ("x_mm,z_mm,alpha_deg,y_mm\n0,0,0,0\n", ":1: column 4 of 4 is not a known column"),
        ("x_mm,z_mm,z_mm\n0,0,0\n", "missing column"),
        ("x_mm,z_mm,alpha_deg\n0,0,0\n10,abc,0\n", ":3: z_mm is not a number"),
        ("x_mm,z_mm,alpha_deg\n0,0,0\n10,0\n", ":3: expected 3 values, got 2"),
        ("x_mm,z_mm,alpha_deg\n0,0,0\n10,nan,0\n", ":3: z_mm is not finite"),
        ("x_mm,z_mm,alpha_deg\n0,0,0\n", "at least 2 points"),
        (
            "x_mm,z_mm,alpha_deg\n0,0,0\n20,0,0\n10,0,0\n",
            ":4: x_mm is not greater than the previous point's",
        ),
        ("x_mm,z_mm,alpha_deg\n0,0,0\n0,1,0\n", ":3: x_mm is not greater"),
    ],
)
def test_malformed_paths_name_the_line_and_column(text, message):
    with pytest.raises(PathError) as exc:
        parse_path(text, "p.csv")
    assert message in str(exc.value)
    assert "\n" not in str(exc.value)


def test_comments_blank_lines_and_column_order():
    text = "# comment\n\nalpha_deg, x_mm, z_mm\n0,0,1\n  # mid comment\n0.5,100,2\n"
    assert np.array_equal(parse_path(text), [[0, 1, 0], [100, 2, 0.5]])


@settings(max_examples=60, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.floats(0.001, 100, allow_nan=False),
            st.floats(-200, 200, allow_nan=False),
            st.floats(-5, 5, allow_nan=False),
        ),
        min_size=2,
        max_size=30,
    )
)
def test_parser_round_trips_any_advancing_path(rows):
    x = np.cumsum([r[0] for r in rows])
    data = np.column_stack([x, [r[1] for r in rows], [r[2] for r in rows]])
    text = "x_mm,z_mm,alpha_deg\n" + "".join(",".join(repr(float(v)) for v in row) + "\n" for row in data)
    assert np.array_equal(parse_path(text), data)


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(-1e4, 1e4, allow_nan=False), min_size=3, max_size=3),
    st.lists(st.floats(-0.5, 0.5, allow_nan=False), min_size=3, max_size=3),
    st.floats(-30, 30),
    st.floats(-30, 30),
)
def test_closed_form_transform_equals_the_matrix_product(p, rotvec, pitch, yaw):
    """apply_transform (closed form, used by replan) == transforms_to_poses(T @ pose_transforms(...))."""
    T = homogeneous(Rotation.from_rotvec(rotvec), [1.0, -2.0, 3.0])
    pose = np.array([[*p, pitch, yaw]])
    a, ra = apply_transform(T, pose)
    b, rb = transforms_to_poses(T @ pose_transforms(pose))
    assert np.allclose(a, b, atol=1e-7) and np.allclose(ra, rb, atol=1e-7)
    # the engine axis moves with T exactly, the position too
    d = T[:3, :3] @ pose_transforms(pose)[0, :3, 0]
    d_new = PosePlatform.rotation(a[0]).apply([1.0, 0.0, 0.0])
    assert np.allclose(d, d_new, atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(st.floats(-5, 5), st.floats(-10, 10), st.floats(-500, 3000), st.floats(-100, 100))
def test_eq9_path_in_A(beta, alpha, x, z):
    """A_i = A_T_B B_i: position by hand, engine axis RotZ(beta) RotY(alpha) e_x met by pitch/yaw."""
    A_T_B = homogeneous(Rotation.from_euler("z", beta, degrees=True), [1600.0, 20.0, 1050.0])
    pose, roll = path_in_A(np.array([[x, z, alpha]]), A_T_B)
    b = math.radians(beta)
    assert np.allclose(pose[0, :3], [1600 + math.cos(b) * x, 20 + math.sin(b) * x, 1050 + z], atol=1e-9)
    d = Rotation.from_euler("ZY", [beta, alpha], degrees=True).apply([1.0, 0.0, 0.0])
    assert np.allclose(PosePlatform.rotation(pose[0]).apply([1.0, 0.0, 0.0]), d, atol=1e-12)
    # the leftover roll is exactly what the platform misses: platform orientation * RotX(roll) == planned
    planned = Rotation.from_euler("ZY", [beta, alpha], degrees=True)
    made = PosePlatform.rotation(pose[0]) * Rotation.from_euler("x", roll[0], degrees=True)
    assert (made.inv() * planned).magnitude() < 1e-9


def test_unreachable_point_names_index_and_axis(cfg):
    path = np.array([[0, 0, 0], [100, 0, 0], [200, 300, 0], [300, 0, 0]], dtype=float)
    with pytest.raises(KinematicsError) as exc:
        plan_path(cfg, path)
    assert exc.value.index == 2 and exc.value.axis in ("B1", "B2")
    assert "(point 2)" in str(exc.value)


def test_travel_limit_names_the_axis(cfg):
    path = np.array([[0, 0, 0], [1000, 0, 0], [2500, 0, 0]], dtype=float)
    short = cfg.model_copy(update={"axes": cfg.axes.model_copy(
        update={"X": cfg.axes.X.model_copy(update={"max": 2000.0})})})  # fmt: skip
    with pytest.raises(KinematicsError) as exc:
        plan_path(short, path)
    assert exc.value.axis == "X" and exc.value.index == 2


def test_limits_that_make_the_path_impossible(cfg):
    slow = cfg.model_copy(update={"axes": cfg.axes.model_copy(
        update={"B1": cfg.axes.B1.model_copy(update={"vmax": 0.01})})})  # fmt: skip
    with pytest.raises(TrajectoryError, match="max_duration_s"):
        plan_path(slow)


def test_cli_errors_are_one_line_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("x_mm,z_mm,alpha_deg\n0,0,0\n10,0,0\n5,0,0\n")
    assert main(["plan", "--path", str(bad), "--out", str(tmp_path / "o.csv")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("cellgate plan: error:") and "not greater" in err and "\n" not in err
    assert not (tmp_path / "o.csv").exists()
    far = tmp_path / "far.csv"
    far.write_text("x_mm,z_mm,alpha_deg\n0,0,0\n100,400,0\n200,0,0\n")
    assert main(["plan", "--path", str(far), "--out", str(tmp_path / "o.csv")]) == 2
    err = capsys.readouterr().err.strip()
    assert "(point 1)" in err and ("B1" in err or "B2" in err)
    assert main(["plan", "--path", str(tmp_path / "missing.csv"), "--out", str(tmp_path / "o.csv")]) == 2
    assert "cannot read path file" in capsys.readouterr().err


def test_good_small_path_plans(cfg, tmp_path):
    f = tmp_path / "p.csv"
    f.write_text(GOOD)
    plan = plan_path(cfg, f)
    assert plan.duration > 0 and plan.corridor_mm <= cfg.trajectory.corridor_mm


def test_cli_impossible_limits_exit_2(tmp_path, capsys):
    import yaml

    from gateway.config import DEFAULT_CONFIG

    data = yaml.safe_load(DEFAULT_CONFIG.read_text())
    data["axes"]["X"]["vmax"] = 0.5
    data["trajectory"]["path"] = str(DEFAULT_CONFIG.parent / data["trajectory"]["path"])
    cfg_file = tmp_path / "slow.yaml"
    cfg_file.write_text(yaml.safe_dump(data))
    assert main(["plan", "--config", str(cfg_file), "--out", str(tmp_path / "o.csv")]) == 2
    err = capsys.readouterr().err.strip()
    assert "max_duration_s" in err and "\n" not in err
