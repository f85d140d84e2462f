"""Shared fixtures: the paper's reference numbers, read from ../shared (never copied by hand)."""

from __future__ import annotations

import gc
import json

import pytest

# Collection imports numpy, scipy, pandas, hypothesis, rerun and every test module: ~400,000
# objects that all live to the end. With the default thresholds the collector ran ~2,000 times
# while they were built (1-2.6 CPU s per xdist worker, of a 4 s collection); it waits here until
# collection is over (pytest_collection_finish restores the default and freezes what was built).
_COLLECTION_GC_THRESHOLD = (100_000, 50, 1000)
_default_gc_threshold = gc.get_threshold()
gc.set_threshold(*_COLLECTION_GC_THRESHOLD)

from tests.helpers import REFERENCE_PATH, REPO  # noqa: E402, F401 (REPO: for files that import it from here)


def load_reference() -> dict:
    if not REFERENCE_PATH.exists():
        raise FileNotFoundError(
            f"the paper's reference file is expected at {REFERENCE_PATH} (shared/ beside the clone)"
        )
    return json.loads(REFERENCE_PATH.read_text())


@pytest.fixture(scope="session")
def reference() -> dict:
    return load_reference()


# A shell starts a background job (`pytest ... &` in a script) with SIGINT ignored, and Python
# then installs no KeyboardInterrupt handler; every process the tests start inherits that, so
# the Ctrl-C tests (SIGINT to a command, the viewer watchdog's interrupt) saw no Ctrl-C at all.
# They test what a user at a terminal gets: the default handler, restored here for the session.
import signal as _signal

if _signal.getsignal(_signal.SIGINT) is _signal.SIG_IGN:
    _signal.signal(_signal.SIGINT, _signal.default_int_handler)


# Hypothesis: randomized examples on developers' machines (new inputs every run, so the fuzz
# tests keep finding things), a fixed, reproducible sequence in CI (CI=true), so a submission's
# CI result does not depend on the luck of the draw.
import os as _os

from hypothesis import settings as _settings

_settings.register_profile("ci", derandomize=True, print_blob=True)
if _os.environ.get("CI"):
    _settings.load_profile("ci")


# xdist (`-n 2`): whole test files per worker (a module's fixtures are built once, on one worker),
# handed out slowest first so that the quick files fill in at the end. The order is a measurement
# (per-file seconds of `-n 2` on 2 cores, December 2026), not a requirement: files not listed run
# after these in collection order; an explicit --dist other than the default is left alone.
SLOWEST_FIRST = (
    "test_live.py", "test_trust_corpus.py", "test_trust_reading.py", "test_trust_bounds.py",
    "test_study_batch.py", "test_isl_calibration_session.py",
    "test_api.py", "test_reduction_sim.py", "test_outputs.py", "test_cohort_study.py",
    "test_reduction_synth.py", "test_reliability_acquisition.py", "test_reliability_fuzz.py",
    "test_rerun_replay.py", "test_reliability_damage.py", "test_acquisition_cli.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(SLOWEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: files stay whole


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_make_scheduler(config, log):
    if config.getoption("dist") != "load":  # the default of -n; any other choice is the user's
        return None
    from xdist.scheduler import LoadFileScheduling

    config.option.loadscopereorder = False  # keep SLOWEST_FIRST's order
    return LoadFileScheduling(config, log)


def pytest_collection_finish(session):
    """What collection imported (numpy, scipy, pandas, hypothesis, rerun, every test module)
    lives to the end of the session: :func:`gc.freeze` keeps the collector from walking it again
    on each of the session's ~30 full collections (5.5 of 7 CPU seconds of GC in a `-n 2` run)."""
    gc.set_threshold(*_default_gc_threshold)
    gc.freeze()
