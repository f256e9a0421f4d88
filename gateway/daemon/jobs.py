"""Job files: which path files a `start` command may name, and reading them safely.

A `start` request names a path CSV (gateway.trajectory.path). The daemon may run with more rights
than its callers, so a name is only accepted inside the configured jobs directory
(trajectory.jobs_dir) or the config file's own directory: relative names are taken from the first
of those, every name is resolved (symlinks, `..`) and checked against them, and only a regular
`.csv` file of at most trajectory.max_job_bytes is read. Errors name the file and the line, never
the content of a line. The file is read by the caller's thread before the command lock is taken,
so a slow or refused file delays no other command.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gateway.config import CellConfig
from gateway.trajectory import PathError, read_path


@dataclass(frozen=True)
class JobFile:
    """A `start` request with its path read: `path_B` (M, 3) in frame B, None for trajectory.path."""

    name: str
    path_B: np.ndarray | None


def job_roots(cfg: CellConfig) -> list[Path]:
    """The directories job files may come from, the first one for relative names."""
    roots = [cfg.resolve(cfg.trajectory.jobs_dir)] if cfg.trajectory.jobs_dir else []
    return [*roots, cfg.base_dir.resolve()]


def job_file_path(cfg: CellConfig, name: str) -> Path:
    """The resolved file a job name refers to; PathError if it lies outside every job root."""
    roots = job_roots(cfg)
    given = Path(name).expanduser()
    file = (given if given.is_absolute() else roots[0] / given).resolve()
    if not any(file.is_relative_to(root) for root in roots):
        where = " or ".join(str(r) for r in roots)
        raise PathError(f"{name}: job files must lie in {where}")
    if file.suffix.lower() != ".csv":
        raise PathError(f"{name}: a job file is a .csv path file")
    return file


def read_job(cfg: CellConfig, request) -> JobFile:
    """The job a StartRequest asks for, its file checked and read (see the module docstring)."""
    if request.path is None:
        return JobFile("standard path", None)
    file = job_file_path(cfg, request.path)
    return JobFile(file.name, read_path(file, cfg.trajectory.max_job_bytes, name=request.path))
