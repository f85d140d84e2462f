"""Shared fixtures: the paper's reference numbers, read from ../shared (never copied by hand)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
REFERENCE_PATH = REPO.parent / "shared" / "reference" / "loch1992.json"


def load_reference() -> dict:
    if not REFERENCE_PATH.exists():
        raise FileNotFoundError(
            f"the paper's reference file is expected at {REFERENCE_PATH} (shared/ beside the clone)"
        )
    return json.loads(REFERENCE_PATH.read_text())


@pytest.fixture(scope="session")
def reference() -> dict:
    return load_reference()
