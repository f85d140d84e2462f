"""A simulated cohort written as one output: ``DIR/<specimen_id>.mcap`` for each specimen.

Each specimen (:mod:`acquisition.cohort`) is recorded by the ``simulate`` command's library entry
(:func:`recordings.session.record_simulation`: its checks and its writer) into a hidden staging folder
inside ``DIR``; only when every recording is complete are they moved into place, together, as
members of the output layer's one directory output (locked while the cohort is written). A
cohort that fails or is stopped leaves ``DIR`` as it was. The free space for the whole cohort is
checked before the first recording starts. The drawn stiffness is only in each file's
``simulation_truth``.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import tempfile

from kneerig.errors import KneerigError

STAGING_PREFIX = ".kneerig-cohort-"
"""The hidden folder in ``DIR`` where a cohort is recorded before it is moved into place."""


def simulate_cohort(out_dir: str | os.PathLike[str], *, n: int, seed: int, rate_hz: float,
                    noise: str, block_s: float, settle_s: float, force: bool = False,
                    progress=None) -> list[str]:  # noqa: ANN001
    """Simulate ``n`` specimens around the paper's knee into ``out_dir``; the paths written.

    ``force`` replaces existing recordings of the same names; ``progress(i, n, path)`` is called
    after each recording.
    """
    from acquisition.cohort import draw_cohort, recording_seed
    from acquisition.options import SimulationOptions
    from acquisition.protocol import ProtocolPlan
    from acquisition.simulate import check_bounds
    from acquisition.specimen import SpecimenProperties
    from kneerig import outputs
    from recordings.session import record_simulation

    docs = draw_cohort(n, seed=seed)  # validates n, seed
    opts = SimulationOptions(seed=seed, rate_hz=rate_hz, block_s=block_s, noise=noise,
                             plan=ProtocolPlan(settle_s=settle_s))
    check_bounds(opts)  # simulate's own bounds, once, before the directory exists
    out = os.fspath(out_dir)
    names = [f"{doc['specimen_id']}.mcap" for doc in docs]
    with outputs.transaction(force=force) as tx:
        tx.directory("--out", out)
        _remove_abandoned_staging(out)  # the lock is ours: no live cohort is writing them
        for name in names:  # every name checked (exists without --force?) before any work
            tx.check_member("--out", name)
        _check_cohort_space(opts, out, len(docs))
        staging = tempfile.mkdtemp(prefix=STAGING_PREFIX, dir=out)
        try:
            written = []
            for i, (doc, name) in enumerate(zip(docs, names)):
                path = os.path.join(staging, name)
                member = dataclasses.replace(
                    opts, seed=recording_seed(seed, i),
                    specimen=SpecimenProperties.from_dict(doc, source=f"the cohort's {name}"))
                with outputs.running(outputs.OutputTransaction()) as own:  # simulate's own files
                    try:
                        code = record_simulation(path, member).exit_code
                        own.commit()
                    finally:
                        own.close()
                if code:
                    raise CohortStopped(f"simulate-cohort {'interrupted' if code == 130 else 'stopped'}"
                                        f" at {name} ({i} of {len(docs)} recorded); {out} was "
                                        "left as it was", code)
                written.append(path)
                if progress is not None:
                    progress(i + 1, len(docs), os.path.join(out, name))
            for name, path in zip(names, written):
                tx.adopt_member("--out", name, path)
            tx.commit()
        finally:
            shutil.rmtree(staging, ignore_errors=True)
    return [os.path.join(out, name) for name in names]


def _remove_abandoned_staging(out: str) -> None:
    """Remove the staging folders a killed cohort left in ``out`` (said on stderr)."""
    import sys

    for name in sorted(os.listdir(out)):
        path = os.path.join(out, name)
        if name.startswith(STAGING_PREFIX) and os.path.isdir(path) and not os.path.islink(path):
            shutil.rmtree(path, ignore_errors=True)
            print(f"kneerig: note: removed {path}, the unfinished recordings of a cohort that was "
                  "killed", file=sys.stderr)


class CohortStopped(KneerigError):
    """A cohort's recording ended early (a signal): nothing was moved into ``DIR``."""

    def __init__(self, message: str, code: int) -> None:
        super().__init__(message)
        self.code = code


def _check_cohort_space(opts, out: str, n: int) -> None:  # noqa: ANN001
    """Free space for all ``n`` recordings at once (each projected like ``simulate``'s)."""
    from acquisition.simulate import check_disk_space, projected_recording_bytes

    one = projected_recording_bytes(opts.plan, rate_hz=opts.rate_hz, block_s=opts.block_s)
    check_disk_space(opts, os.path.join(out, "x.mcap"), need_bytes=one * n,
                     what=f"the cohort's {n} recordings")


__all__ = ["CohortStopped", "STAGING_PREFIX", "simulate_cohort"]
