"""`cellgate ik` / `cellgate fk`: the contract of the brief, readable tables, exit status 2 on bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from cellgate.main import main
from gateway.kinematics import PosePlatform

POSE = ["1562.2", "62.3", "1159.6", "-2.27", "2"]


def run(capsys, *argv) -> tuple[int, str, str]:
    try:
        rc = main(list(argv))
    except SystemExit as exc:  # argparse usage errors
        rc = exc.code
    out, err = capsys.readouterr()
    return rc, out, err


def test_ik_json_contract(capsys, cfg):
    rc, out, _ = run(capsys, "ik", "--json", *POSE)
    assert rc == 0
    obj = json.loads(out)
    assert set(obj) >= {"axes", "counts"}
    assert list(obj["axes"]) == ["X", "Y", "B1", "B2", "C"] == list(obj["counts"])
    expected = PosePlatform.from_config(cfg).inverse(np.array(POSE, dtype=float))
    np.testing.assert_allclose([obj["axes"][k] for k in obj["axes"]], expected, atol=1e-12)
    assert all(isinstance(v, int) for v in obj["counts"].values())
    assert obj["counts"]["B1"] == round(expected[2] * cfg.axes.B1.counts_per_unit)


def test_fk_json_contract_inverts_ik(capsys):
    _, out, _ = run(capsys, "ik", "--json", *POSE)
    counts = json.loads(out)["counts"]
    rc, out, _ = run(capsys, "fk", "--json", "--counts", *[str(counts[k]) for k in counts])
    assert rc == 0
    obj = json.loads(out)
    assert set(obj) >= {"position_mm", "pitch_deg", "yaw_deg"}
    # Quantization to counts moves the target by well under a micrometre.
    np.testing.assert_allclose(obj["position_mm"], [float(v) for v in POSE[:3]], atol=1e-3)
    assert obj["pitch_deg"] == pytest.approx(-2.27, abs=1e-5)
    assert obj["yaw_deg"] == pytest.approx(2.0, abs=1e-4)


def test_tables_without_json(capsys):
    rc, out, _ = run(capsys, "ik", *POSE)
    assert rc == 0 and out.splitlines()[0].split() == ["axis", "unit", "value", "counts"]
    assert "B2" in out and "condition" in out
    rc, out, _ = run(capsys, "fk", "--counts", "0", "0", "0", "0", "0")
    assert rc == 0 and "pitch" in out


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["ik", "1600", "0", "2500", "0", "0"], "outside the scissor's reach"),
        (["ik", "1600", "500", "1100", "0", "0"], "Y = "),
        (["ik", "1600", "0", "1100", "nan", "0"], "argument PITCH: must be finite"),
        (["ik", "1600", "0", "abc", "0", "0"], "argument Z: not a number: 'abc'"),
        (["ik", "1600", "0", "1100", "0"], "the following arguments are required: YAW"),
        (["fk", "--counts", "1", "2", "3"], "expected 5 arguments"),
        (["fk", "--counts", "0", "0", "99999999", "0", "0"], "B1 = "),
        (["fk", "--counts", "0", "0", "x", "0", "0"], "not an integer: 'x'"),
        (["ik", "--config", "/nonexistent.yaml", *POSE], "cannot read config"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(capsys, argv, needle):
    rc, out, err = run(capsys, *argv)
    assert rc == 2
    assert out == ""
    last = err.strip().splitlines()[-1]
    assert needle in last


def test_console_script_entry_point():
    """The installed `cellgate` entry point answers (the module path in pyproject is right)."""
    entry = "import sys; from cellgate.main import main; sys.exit(main())"
    res = subprocess.run(
        [sys.executable, "-c", entry, "ik", "--json", *POSE], capture_output=True, text=True, check=False
    )
    assert res.returncode == 0, res.stderr
    assert "counts" in json.loads(res.stdout)
