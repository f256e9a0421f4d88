"""tools/gen_config_doc.py: the configuration reference is generated from the schema and current."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from gateway.config.base import Section

_SPEC = importlib.util.spec_from_file_location(
    "gen_config_doc", Path(__file__).resolve().parents[2] / "tools" / "gen_config_doc.py"
)
gen = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(gen)


class Example(Section):
    """An example section.

    a, b: the pair, mm; continued
      on the next line.
    c / d: two more. e: inline after a sentence.
    """

    a: float = 1.0
    b: float = 2.0
    c: int = 3
    d: int = 4
    e: str = "x"
    f: str = "y"


def test_docstring_entries_cover_pairs_continuations_and_inline_keys():
    entries = gen.docstring_entries(Example)
    assert entries["a"] == entries["b"] == "the pair, mm; continued on the next line."
    assert entries["c"] == entries["d"] == "two more."
    assert entries["e"] == "inline after a sentence."
    assert "f" not in entries


def test_an_undocumented_key_is_refused(monkeypatch):
    monkeypatch.setattr(gen, "CellConfig", Example)
    with pytest.raises(gen.Undocumented, match=r"^f has no description"):
        gen.render()


def test_the_shipped_reference_is_current():
    assert gen.main(["--check"]) == 0
