"""Shared fixtures: the paper's reference numbers, read from ../shared (never copied by hand)."""

from __future__ import annotations

import json

import pytest

from tests.helpers import REFERENCE_PATH, REPO  # noqa: F401 (REPO: for files that import it from here)


def load_reference() -> dict:
    if not REFERENCE_PATH.exists():
        raise FileNotFoundError(
            f"the paper's reference file is expected at {REFERENCE_PATH} (shared/ beside the clone)"
        )
    return json.loads(REFERENCE_PATH.read_text())


@pytest.fixture(scope="session")
def reference() -> dict:
    return load_reference()


# Hypothesis: randomized examples on developers' machines (new inputs every run, so the fuzz
# tests keep finding things), a fixed, reproducible sequence in CI (CI=true), so a submission's
# CI result does not depend on the luck of the draw.
import os as _os

from hypothesis import settings as _settings

_settings.register_profile("ci", derandomize=True, print_blob=True)
if _os.environ.get("CI"):
    _settings.load_profile("ci")
