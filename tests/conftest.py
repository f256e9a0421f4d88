"""Shared fixtures: the default cell config, a correction worker fed by hand."""

from __future__ import annotations

from collections import Counter
from types import SimpleNamespace

import pytest

from gateway.config import CellConfig, load_config


@pytest.fixture(scope="session")
def cfg() -> CellConfig:
    """The project's default cell (config/cell.yaml)."""
    return load_config()


@pytest.fixture
def correction_worker(cfg):
    """(CorrectionWorker, Counter): the daemon's vision-pose intake on a stand-in corrector that
    counts what reaches it (`handled`) and what is refused before (`invalid`, `replayed`)."""
    from gateway.daemon.corrections import CorrectionWorker

    counts = Counter()
    corrector = SimpleNamespace(
        cfg=cfg,
        refuse=lambda kind, reason: counts.update([kind]),
        handle=lambda message, now: counts.update(["handled"]),
        tick=lambda now: None,
    )
    session = SimpleNamespace(declare_subscriber=lambda key, cb: SimpleNamespace(undeclare=lambda: None))
    worker = CorrectionWorker(corrector, session)
    yield worker, counts
    worker.close()
