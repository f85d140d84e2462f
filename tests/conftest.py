"""Shared fixtures and the session's settings.

- ``reference``: the paper's reference numbers, read from ../shared (never copied by hand).
- ``small_recording``: a 6 s simulated session (``tests.helpers.SMALL_SESSION``), written once
  per test process for the files that only read it.
- ``identified``: a simulated session at 50 Hz identified with the default options and saved as
  ``identify --rerun`` saves it (:func:`reduction.inspect_identify.save_identification`), read
  back with rerun's reader: what test_rerun_identify.py and test_views.py look at.
- Ctrl-C: a shell starts a background job (``pytest ... &``) with SIGINT ignored, and every
  command a test starts would inherit that; the tests of Ctrl-C test what a user at a terminal
  gets, so the default handler is restored for the session.
- Hypothesis: new random examples on a developer's machine (the fuzz tests keep finding things),
  a fixed, reproducible sequence in CI (``CI`` set), so a CI result does not depend on luck.
"""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import pytest
from hypothesis import settings

from kneerig.testing import run
from tests.helpers import REFERENCE_PATH, SMALL_SESSION

if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")


@pytest.fixture(scope="session")
def reference() -> dict:
    if not REFERENCE_PATH.exists():
        raise FileNotFoundError(
            f"the paper's reference file is expected at {REFERENCE_PATH} (shared/ beside the clone)")
    return json.loads(REFERENCE_PATH.read_text())


@pytest.fixture(scope="session")
def small_recording(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("small") / "small.mcap"
    code, _out, err = run("simulate", "--out", out, *SMALL_SESSION)
    assert code == 0, err
    return out


@pytest.fixture(scope="session")
def identified(tmp_path_factory):
    """(IdentifyResult, its .rrd, the .rrd read by :func:`bench.common.read_rrd`); read only."""
    from bench.common import read_rrd
    from reduction.identify import IdentifyOptions, identify_recording
    from reduction.inspect_identify import save_identification

    d = tmp_path_factory.mktemp("ident")
    rec = d / "rec.mcap"
    code, _out, err = run("simulate", "--out", rec, "--rate", "50", "--repeats", "2",
                          "--settle-s", "10", "--recovery-s", "5", "--seed", "3")
    assert code == 0, err
    result = identify_recording(rec, options=IdentifyOptions())
    out = d / "ident.rrd"
    save_identification(out, result)
    return result, out, read_rrd(out)
