"""The vcan harness plumbing that runs on the host: job script, availability, junit mapping."""

from __future__ import annotations

import subprocess

import pytest

from tests.integration import harness
from tools import vcan


def test_job_script_quotes_the_command_and_environment(tmp_path):
    script = vcan._job_script(["echo", "a b", "$HOME"], tmp_path, {"K": "x y'z", "bad-name": "1"})
    out = subprocess.run(["sh", "-c", script], capture_output=True, text=True, check=True).stdout
    assert out == "a b $HOME\n"
    assert "bad-name" not in script and f"cd {tmp_path}" in script


def test_unavailable_harness_is_reported_not_run(monkeypatch):
    monkeypatch.setattr(vcan.shutil, "which", lambda name: None)
    reason = vcan.unavailable_reason()
    assert reason and "linux.uml not found" in reason
    result = vcan.run(["true"])
    assert result.returncode == vcan.HARNESS_FAILED and reason in result.stderr
    assert vcan.main(["--check"]) == vcan.HARNESS_FAILED


def test_no_command_is_a_usage_error():
    with pytest.raises(SystemExit) as exc:
        vcan.main(["--"])
    assert exc.value.code == 2


def test_junit_results_map_back_to_nodeids(tmp_path):
    xml = tmp_path / "j.xml"
    xml.write_text(
        '<testsuites><testsuite name="pytest">'
        '<testcase classname="tests.integration.test_x" name="test_ok"/>'
        '<testcase classname="tests.integration.test_x" name="test_bad[2]">'
        '<failure message="assert 1 == 2">trace</failure></testcase>'
        '<testcase classname="tests.integration.test_x.TestK" name="test_skip">'
        '<skipped message="no vcan"/></testcase>'
        "</testsuite></testsuites>"
    )
    ids = [
        "tests/integration/test_x.py::test_ok",
        "tests/integration/test_x.py::test_bad[2]",
        "tests/integration/test_x.py::TestK::test_skip",
        "tests/integration/test_x.py::test_gone",
    ]
    results = harness._parse_junit(xml, ids)
    assert results[ids[0]] == ("passed", "")
    assert results[ids[1]][0] == "failed" and "assert 1 == 2" in results[ids[1]][1]
    assert results[ids[2]] == ("skipped", "no vcan")
    assert results[ids[3]][0] == "missing"
