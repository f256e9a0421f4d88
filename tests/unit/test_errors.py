"""One exception base for cellgate's own errors, the built-in bases kept, the causes chained."""

from __future__ import annotations

import importlib
import inspect
import pkgutil

import pytest

import cellgate
import drives
import gateway
import vision
from cellgate.main import main
from gateway.config import ConfigError, load_config
from gateway.errors import CellgateError
from gateway.trajectory import PathError, read_path


def _own_exceptions() -> list[type]:
    found = []
    for package in (gateway, drives, vision, cellgate):
        for info in pkgutil.walk_packages(package.__path__, package.__name__ + "."):
            module = importlib.import_module(info.name)
            found += [
                obj
                for _, obj in inspect.getmembers(module, inspect.isclass)
                if issubclass(obj, BaseException) and obj.__module__ == info.name
            ]
    return found


def test_every_own_exception_is_a_cellgate_error():
    classes = _own_exceptions()
    assert len(classes) >= 12
    assert [c.__qualname__ for c in classes if not issubclass(c, CellgateError)] == []


def test_the_builtin_bases_stay():
    from gateway.kinematics import KinematicsError
    from gateway.master import MasterError

    assert issubclass(KinematicsError, ValueError) and issubclass(MasterError, RuntimeError)


def test_causes_are_chained(tmp_path):
    with pytest.raises(ConfigError) as cfg_err:
        load_config(tmp_path / "missing.yaml")
    assert isinstance(cfg_err.value.__cause__, FileNotFoundError)
    (tmp_path / "path.csv").write_bytes(b"\xff\xfe")
    with pytest.raises(PathError) as path_err:
        read_path(tmp_path / "path.csv")
    assert isinstance(path_err.value.__cause__, UnicodeDecodeError)


def test_the_cli_still_prints_one_line_and_exits_2(tmp_path, capsys):
    assert (
        main(["ik", "--config", str(tmp_path / "missing.yaml"), "1562.2", "62.3", "1159.6", "-2.27", "2"])
        == 2
    )
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cannot read config" in err
