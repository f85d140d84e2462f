"""kneerig: cadaveric knee-testing pipeline (acquisition -> recordings -> reduction -> knee_model).

The distribution holds four top-level packages; this one carries what every stage shares (the
exception hierarchy, the q/f conventions), the ``kneerig`` console script, and the Python API
(:mod:`kneerig.api`): ``kneerig.open_recording``, ``kneerig.identify``, ``kneerig.load_knee``,
``kneerig.predict``, ``kneerig.cases``, ``kneerig.sweep``. The API is loaded on first use, so
``import kneerig`` imports neither numpy, pandas nor rerun.
"""

from kneerig.version import __version__

_API = ("open_recording", "Recording", "Hold", "identify", "IdentifyResult", "LaxityIdentifyResult",
        "calibrate_isl", "load_knee", "predict", "cases", "table1", "sweep", "generalized_force",
        "simulate", "simulate_cohort", "import_simvitro",
        "catalog", "batch_identify", "study_recordings", "study_summary", "study_paired")

__all__ = ["__version__", *_API]


def __getattr__(name: str):  # PEP 562: the API module is imported on first use
    if name in _API:
        from kneerig import api

        value = getattr(api, name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'kneerig' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_API))
