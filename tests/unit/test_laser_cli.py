"""`cellgate laser ...`: the CLI contracts and their one-line errors (exit 2)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cellgate.main import main


def _run(capsys, *argv) -> tuple[int, str, str]:
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    d = tmp_path_factory.mktemp("laser")
    assert main(["laser", "simulate", "--planes", str(d / "p.csv"), "--truth", str(d / "truth.json")]) == 0
    assert main(["laser", "calibrate", "--planes", str(d / "p.csv"), "--out", str(d / "cal.json")]) == 0
    return d


def test_calibrate_contract(calibrated, capsys):
    cal = json.loads((calibrated / "cal.json").read_text())
    assert list(cal)[:3] == ["sensors", "rms_mm", "condition"]
    assert len(cal["sensors"]) == 4 and all(
        len(s["origin_mm"]) == 3 and len(s["direction"]) == 3 for s in cal["sensors"]
    )
    truth = json.loads((calibrated / "truth.json").read_text())
    for s, t in zip(cal["sensors"], truth["sensors"]):
        assert np.degrees(np.arccos(np.dot(s["direction"], t["direction"]))) < 0.1
    rc, out, _ = _run(
        capsys,
        "laser",
        "calibrate",
        "--planes",
        str(calibrated / "p.csv"),
        "--out",
        str(calibrated / "c6.json"),
        "--method",
        "paper6",
        "--json",
    )
    assert rc == 0 and json.loads(out)["method"] == "paper6"


def test_normal_contract(calibrated, capsys):
    rc, out, _ = _run(capsys, "laser", "simulate", "--surface", "plate", "--tilt-deg", "2", "--json")
    readings = [str(v) for v in json.loads(out)["readings_mm"]]
    rc, out, _ = _run(
        capsys, "laser", "normal", "--calibration", str(calibrated / "cal.json"), *readings, "--json"
    )
    obj = json.loads(out)
    assert rc == 0 and list(obj)[:4] == ["normal", "tilt_deg", "residual_mm", "valid"]
    assert obj["valid"] and obj["normal"][2] < 0 and obj["tilt_deg"] == pytest.approx(2.0, abs=0.05)
    # A fastener head under L1: printed, refused, exit 1.
    rc, out, _ = _run(capsys, "laser", "simulate", "--tilt-deg", "2", "--head-mm", "0.3", "--json")
    readings = [str(v) for v in json.loads(out)["readings_mm"]]
    rc, out, _ = _run(
        capsys, "laser", "normal", "--calibration", str(calibrated / "cal.json"), *readings, "--json"
    )
    assert rc == 1 and not json.loads(out)["valid"] and "fastener head" in json.loads(out)["reason"]


def test_plan_prints_poses(capsys):
    rc, out, _ = _run(capsys, "laser", "plan", "--poses", "12", "--json")
    obj = json.loads(out)
    assert rc == 0 and len(obj["poses"]) == 12 and obj["condition"] < 20
    rc, out, _ = _run(capsys, "laser", "plan", "--poses", "8")
    assert rc == 0 and "predicted at 5 um tracker noise" in out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["normal", "--calibration", "CAL", "95", "95", "95"], "the following arguments are required"),
        (["normal", "--calibration", "CAL", "95", "nan", "95", "95"], "must be finite"),
        (
            ["normal", "--calibration", "CAL", "95", "95", "95", "300"],
            "L4 = 300 mm is outside the measuring range",
        ),
        (["normal", "--calibration", "MISSING", "95", "95", "95", "95"], "cannot read calibration"),
        (["calibrate", "--planes", "BADCSV", "--out", "OUT"], "row 2, column l3: not a number"),
        (["calibrate", "--planes", "FEWCSV", "--out", "OUT"], "too few poses: 2 < 10"),
    ],
)
def test_bad_input_is_one_line_exit_2(calibrated, tmp_path, capsys, argv, message):
    (tmp_path / "bad.csv").write_text("a,b,c,d,l1,l2,l3,l4\n0,0,-1,-85,90,90,oops,90\n")
    (tmp_path / "few.csv").write_text("a,b,c,d,l1,l2,l3,l4\n0,0,-1,-85,90,90,90,90\n0,0,-1,-86,91,91,91,91\n")
    subs = {
        "CAL": str(calibrated / "cal.json"),
        "MISSING": str(tmp_path / "none.json"),
        "BADCSV": str(tmp_path / "bad.csv"),
        "FEWCSV": str(tmp_path / "few.csv"),
        "OUT": str(tmp_path / "o.json"),
    }
    try:
        code = main(["laser", *[subs.get(a, a) for a in argv]])
    except SystemExit as exc:  # argparse's own errors (missing or non-finite arguments)
        code = exc.code
    _, err = capsys.readouterr()
    assert code == 2 and not (tmp_path / "o.json").exists()
    last = [line for line in err.splitlines() if line.strip()][-1]
    assert message in last
