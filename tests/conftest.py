"""Shared helpers: edited copies of the default MJCF, written to a temporary file."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from exo_mj.model import DEFAULT_MODEL_PATH


def default_xml() -> str:
    return DEFAULT_MODEL_PATH.read_text()


def set_numeric(xml: str, name: str, value: str) -> str:
    """Replace the data of <numeric name=NAME> in an MJCF string (must exist exactly once)."""
    pattern = rf'(<numeric name="{name}" data=")[^"]*(")'
    new, n = re.subn(pattern, rf"\g<1>{value}\g<2>", xml)
    assert n == 1, f"numeric {name} not found exactly once"
    return new


@pytest.fixture
def write_model(tmp_path: Path):
    """write_model(xml_text) -> path of a model file inside tmp_path."""
    counter = {"n": 0}

    def _write(xml: str) -> Path:
        counter["n"] += 1
        p = tmp_path / f"model_{counter['n']}.xml"
        p.write_text(xml)
        return p

    return _write
