"""The installable package: one-way layers, every package folder in the wheel, a wheel that runs anywhere."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())
SETUPTOOLS = PYPROJECT["tool"]["setuptools"]


def _imported_by(module: str) -> list[str]:
    """The modules a fresh interpreter has loaded after importing `module`."""
    code = f"import json, sys; import {module}; print(json.dumps(sorted(sys.modules)))"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO)
    return json.loads(res.stdout)


def test_the_daemon_imports_no_simulator_and_no_tool():
    loaded = _imported_by("gateway.daemon.main")
    assert "gateway.daemon.main" in loaded
    outside = [m for m in loaded if m.split(".")[0] in ("drives", "tools", "cellgate", "vision")]
    assert outside == []


def test_an_operator_command_imports_neither_planner_nor_master():
    """Every subcommand builds the whole parser, and `job start` needs only the Zenoh client: the
    planner (toppra, which loads matplotlib's pyplot), scipy and the CANopen master stay unloaded
    (`job start` started in 2.2 s with them, 0.9 s without, on this machine)."""
    loaded = _imported_by("cellgate.main; cellgate.main.build_parser(); import gateway.daemon.client")
    heavy = [m for m in loaded if m.split(".")[0] in ("toppra", "scipy", "matplotlib", "canopen", "ruckig")]
    assert heavy == []
    assert [m for m in loaded if m.startswith(("gateway.trajectory", "gateway.master", "gateway.rt"))] == []


def _folder(package: str) -> Path:
    """The source folder of a package, through [tool.setuptools.package-dir]."""
    for prefix, folder in sorted(SETUPTOOLS["package-dir"].items(), key=lambda item: -len(item[0])):
        if package == prefix or package.startswith(prefix + "."):
            return REPO / folder / package[len(prefix) :].lstrip(".").replace(".", "/")
    return REPO / package.replace(".", "/")


def test_every_package_folder_is_in_the_wheel():
    """pyproject lists the packages by hand (package-dir maps two of them): a new folder must be added."""
    listed = set(SETUPTOOLS["packages"])
    assert [p for p in listed if not _folder(p).is_dir()] == []
    tops = {p for p in listed if "." not in p} | set(SETUPTOOLS["package-dir"])
    found = {
        ".".join((top, *init.parent.relative_to(_folder(top)).parts))
        for top in tops
        for init in _folder(top).rglob("__init__.py")
    }
    assert found - listed == set(), "package folders missing from [tool.setuptools] packages"


def test_package_dir_points_at_the_folders():
    assert SETUPTOOLS["package-dir"] == {"cellgate": "tools/cli", "gateway.defaults": "config"}
    assert PYPROJECT["project"]["scripts"] == {"cellgate": "cellgate.main:main"}


@pytest.mark.slow
def test_wheel_installs_and_runs_from_any_directory(tmp_path):
    """`pip install` of the built wheel into a fresh venv: the CLI runs from elsewhere, tools/ is absent.

    The dependencies come from this interpreter's site-packages through a .pth file (offline), the
    package itself only from the wheel.
    """
    # a copy, as a clone would be: pip builds in the source tree (build/, *.egg-info)
    src = tmp_path / "src"
    shutil.copytree(
        REPO, src, ignore=shutil.ignore_patterns(".*", "build", "*.egg-info", "__pycache__", "runs")
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    dist = tmp_path / "dist"
    pip_wheel = [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(dist), str(src)]
    subprocess.run(pip_wheel, check=True, capture_output=True, env=env)
    (wheel,) = dist.glob("cellgate-*.whl")
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    # the wheel first, into the empty venv (with the .pth in place, pip would see the
    # dependencies' environment and its cellgate as already installed)
    install = [sys.executable, "-m", "pip", "--python", str(python), "install", "-q", "--no-deps", str(wheel)]
    subprocess.run(install, check=True, capture_output=True, env=env)
    site = Path(
        subprocess.run(
            [python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    )
    assert (site / "cellgate" / "main.py").is_file()
    (site / "zz-deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    work = tmp_path / "elsewhere"
    work.mkdir()

    def run(*argv: str) -> subprocess.CompletedProcess:
        return subprocess.run(argv, cwd=work, env=env, capture_output=True, text=True, check=False)

    ik = run(str(venv / "bin" / "cellgate"), "ik", "--json", "1562.2", "62.3", "1159.6", "-2.27", "2")
    assert ik.returncode == 0, ik.stderr
    assert set(json.loads(ik.stdout)["counts"]) == {"X", "Y", "B1", "B2", "C"}
    plan = run(str(venv / "bin" / "cellgate"), "plan", "--out", "p.csv")
    assert plan.returncode == 0, plan.stderr
    assert (work / "p.csv").read_text().count("\n") > 100
    where = run(str(python), "-c", "import gateway.config as c; print(c.PROJECT_CONFIG_DIR)")
    assert Path(where.stdout.strip()).is_relative_to(site), where.stderr
    # the whole cell in simulated time from the wheel (the uncorrected run: the corrected one adds
    # only the vision service, whose modules are imported here too)
    sim = run(str(venv / "bin" / "cellgate"), "demo", "--sim-time", "--only", "uncorrected", "--json")
    assert sim.returncode == 0, sim.stderr[-2000:]
    assert json.loads(sim.stdout)["uncorrected"]["job"] == "completed"
    assert run(str(python), "-c", "import cellgate.demo.simtime, vision.service").returncode == 0
    no_tools = run(str(python), "-c", "import tools")
    assert no_tools.returncode == 1 and "No module named 'tools'" in no_tools.stderr
