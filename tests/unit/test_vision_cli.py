"""`cellgate vision render` and `cellgate vision measure`: the CLI contract of BRIEF section 9."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cellgate.main import main


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    out = tmp_path_factory.mktemp("vision") / "target.png"
    assert main(["vision", "render", "--pose", "2000", "6", "-4", "30", "1.5", "-2", "--out", str(out)]) == 0
    return out


def test_render_then_measure_json(rendered, capsys):
    capsys.readouterr()
    assert main(["vision", "measure", str(rendered), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["valid"] is True and out["stage"] == "lowrank"
    assert out["rpy_deg"][0] is None
    assert np.allclose(out["position_mm"], [2000, 6, -4], atol=0.5)
    assert abs(out["rpy_deg"][1] - 1.5) < 0.1 and abs(out["rpy_deg"][2] + 2.0) < 0.1


def test_measure_text_output(rendered, capsys):
    assert main(["vision", "measure", str(rendered), "--stage", "ellipse"]) == 0
    text = capsys.readouterr().out
    assert "not measured" in text and "stage ellipse" in text


def test_unreadable_image_is_one_line_exit_2(tmp_path, capsys):
    bad = tmp_path / "corrupt.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    assert main(["vision", "measure", str(bad), "--json"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "cannot read image" in err


def test_image_without_target_is_valid_false(tmp_path, capsys):
    import cv2

    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((1536, 2048), 90, np.uint8))
    assert main(["vision", "measure", str(blank), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["valid"] is False and out["reason"] and out["position_mm"] is None


@pytest.mark.parametrize(
    "argv",
    [
        ["vision", "render", "--pose", "2000", "0", "0", "0", "0", "--out", "x.png"],
        ["vision", "render", "--pose", "2000", "0", "0", "0", "0", "nan", "--out", "x.png"],
    ],
)
def test_render_bad_pose_is_a_usage_error(argv):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2


def test_render_unwritable_output_exit_2(tmp_path, capsys):
    out = tmp_path / "target.unknown-extension"
    assert main(["vision", "render", "--pose", "2000", "0", "0", "0", "0", "0", "--out", str(out)]) == 2
    assert "cannot write image" in capsys.readouterr().err
