"""Where the shipped defaults live: the default cell, the drive EDS, the standard path, the examples.

They are the repository's config/ folder. A wheel ships that folder as the package data
`gateway.defaults` (pyproject: package-dir), so an installed cellgate finds them from any
directory; a checkout run without installing (PYTHONPATH=.) reads config/ itself.
"""

from __future__ import annotations

import importlib.resources
from pathlib import Path

DATA_PACKAGE = "gateway.defaults"


def data_dir() -> Path:
    """The folder holding cell.yaml, drive.eds, standard_path.csv and the other shipped files."""
    checkout = Path(__file__).resolve().parents[2]
    if (checkout / "pyproject.toml").is_file() and (checkout / "config" / "cell.yaml").is_file():
        return checkout / "config"
    return Path(str(importlib.resources.files(DATA_PACKAGE)))
