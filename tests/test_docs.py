"""Defaults quoted in the docs are the code's: a value followed by a configuration key
in parentheses, ``3 mm (`pipeline.scene.fg_margin_m`)``, must be that key's default,
and every configuration key named in the docs must exist."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from tofcell.app.config import FieldDoc, walk

ROOT = Path(__file__).resolve().parent.parent
DOCS = [*sorted((ROOT / "docs").glob("*.md")), ROOT / "README.md"]
SECTIONS = ("camera", "calibration", "pipeline", "tracker", "classify", "runner", "teach")
#: a quoted unit -> factor to the key's unit (by the key's name: _m, _m2, _mm, ...)
TO_SI = {"mm": 1e-3, "cm²": 1e-4, "m": 1.0, "cm": 1e-2}
QUOTE = re.compile(
    r"(-?\d+(?:\.\d+)?)\s*(mm|cm²|cm|m|deg|px|s)?\s*\(\s*`((?:{})\.[a-z0-9_.]+)`\s*\)".format(
        "|".join(SECTIONS)
    )
)
KEY = re.compile(r"`((?:{})(?:\.[a-z0-9_]+)+)`".format("|".join(SECTIONS)))


def _tree() -> tuple[dict[str, FieldDoc], set[str]]:
    keys: dict[str, FieldDoc] = {}
    tables: set[str] = set()
    for item in walk():
        if isinstance(item, tuple):
            tables.add(item[0])
        else:
            keys[item.key] = item
    return keys, tables


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_configuration_keys_named_in_the_docs_exist(doc: Path) -> None:
    keys, tables = _tree()
    text = doc.read_text()
    named = [k for k in KEY.findall(text) if not k.endswith((".py", ".md", ".json", ".toml"))]
    unknown = [k for k in named if k not in keys and k not in tables]
    assert unknown == [], f"{doc.name}: no such configuration key {unknown}"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_quoted_defaults_are_the_code_defaults(doc: Path) -> None:
    keys, _ = _tree()
    for value, unit, key in QUOTE.findall(doc.read_text().replace("\n", " ")):
        if key not in keys:
            continue  # reported by the test above
        default = float(keys[key].default)
        quoted = float(value)
        if unit in TO_SI and keys[key].unit in ("m", "m²"):
            quoted *= TO_SI[unit]
        assert quoted == pytest.approx(default, rel=1e-9), (
            f"{doc.name}: quotes {value} {unit} for {key}, the default is {default}"
        )


def test_the_docs_quote_defaults_at_all() -> None:
    """The check above is not vacuous: the pipeline and calibration docs use it."""
    text = (ROOT / "docs" / "pipeline.md").read_text().replace("\n", " ")
    assert len(QUOTE.findall(text)) >= 20
    text = (ROOT / "docs" / "calibration.md").read_text().replace("\n", " ")
    assert len(QUOTE.findall(text)) >= 8
