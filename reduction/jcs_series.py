"""Grood–Suntay joint coordinates (:mod:`kneerig.jcs`) of a recording's samples, ours or imported.

Arrays: ``v_isl`` ``(n, 6)`` V; ``T`` ``(n, 4, 4)`` the tibial frame in the femoral frame (mm);
``jcs`` ``(n, 6)`` (medial, posterior, superior [mm], flexion, valgus, internal_rotation [rad]),
absolute (not relative to an equilibrium: the paper's small-angle q stays the internal form).
Our recordings: ``jcs = jcs_from_pose(T_femur_tibia(v_isl), side=session.knee_side)``. Imported
simVITRO recordings already hold the absolute JCS in ``/isl/potentiometers`` columns 0..5.
"""

from __future__ import annotations

import math
from typing import Any, Iterable

import numpy as np

from kneerig.conventions import NS_PER_S
from kneerig.jcs import JCS_REPORT_NAMES, jcs_from_pose, jcs_to_report

BATCH_SAMPLES = 20_000
"""Samples converted per batch (bounds the ``(n, 4, 4)`` working memory)."""


def is_imported_session(session: dict[str, Any]) -> bool:
    """A session record written by ``kneerig import simvitro`` (the one rule:
    :func:`recordings.kinds.session_kind`)."""
    from recordings.kinds import session_kind

    return session_kind(session) == "laxity"


def jcs_from_isl_volts(v_isl: np.ndarray, calibration: Any, *, side: str) -> np.ndarray:
    """Potentiometer volts ``(n, 6)`` -> absolute JCS ``(n, 6)`` (mm, rad) of our recordings.

    ``calibration``: a :class:`reduction.calibration.Calibration`.
    """
    from reduction.calibration import compute_femur_tibia

    return jcs_from_pose(compute_femur_tibia(v_isl, calibration.isl), side=side)


class _BinMeans:
    """Bin means of rows keyed by (group k, time bin); rows arrive in time order."""

    def __init__(self, start_ns: int, bin_ns: int | None) -> None:
        self.start_ns, self.bin_ns = int(start_ns), bin_ns
        self.parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []

    def feed(self, t_ns: np.ndarray, values: np.ndarray, k: np.ndarray) -> None:
        rel = (t_ns - np.int64(self.start_ns)).astype(np.int64)
        if self.bin_ns is None:
            self.parts.append((rel, k, rel.astype(float), values, np.ones(rel.size)))
            return
        b = rel // self.bin_ns
        first = np.r_[0, np.flatnonzero((np.diff(b) != 0) | (np.diff(k) != 0)) + 1]
        counts = np.diff(np.r_[first, rel.size]).astype(float)
        self.parts.append((b[first], k[first], np.add.reduceat(rel.astype(float), first),
                           np.add.reduceat(values, first, axis=0), counts))

    def result(self, width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(time_s (m,), means (m, width), k (m,))``."""
        if not self.parts:
            return np.empty(0), np.empty((0, width)), np.empty(0, dtype=int)
        key = np.concatenate([p[0] for p in self.parts])
        k = np.concatenate([p[1] for p in self.parts])
        t = np.concatenate([p[2] for p in self.parts])
        v = np.concatenate([p[3] for p in self.parts])
        n = np.concatenate([p[4] for p in self.parts])
        if self.bin_ns is not None and key.size > 1:  # a bin split across two batches
            first = np.r_[0, np.flatnonzero((np.diff(key) != 0) | (np.diff(k) != 0)) + 1]
            t, v, n, k = (np.add.reduceat(t, first), np.add.reduceat(v, first, axis=0),
                          np.add.reduceat(n, first), k[first])
        return t / n / NS_PER_S, v / n[:, None], k.astype(int)


def recording_jcs(reader: Iterable[Any], *, session: dict[str, Any], calibration: dict[str, Any],
                  start_ns: int, series_starts: list[tuple[int, str]], rate_hz: float | None = None,
                  series: str | None = None) -> Any:
    """The JCS of every ``/isl/potentiometers`` sample (or bin means) as a DataFrame.

    Parameters
    ----------
    reader : iterable
        A :class:`recordings.reader.RecordingReader` (items ``(topic, SampleBlock)``).
    session, calibration : dict
        The recording's metadata records.
    series_starts : list of (t_ns, name)
        Our recordings: each ``series_start`` (a sample belongs to the last one at or before
        it). Imported recordings: ignored; the groups are the trials (``session.simvitro``).
    rate_hz : float, optional
        Bin means over ``[k/rate, (k+1)/rate)`` s (split at a group boundary); None: every sample.
    series : str, optional
        Keep only this series (ours) or trial (imported).

    Returns
    -------
    pandas.DataFrame
        Index ``time_s``; columns :data:`kneerig.jcs.JCS_REPORT_NAMES` (mm, deg) and ``series``
        (the series, or the trial name of an imported recording).
    """
    import pandas as pd

    from recordings import recording_format as rf
    from kneerig.errors import BadInputError, RecordingError

    imported = is_imported_session(session)
    if imported:
        trials = session["simvitro"].get("trials", [])
        from reduction.laxity_recording import trial_start_ns

        bounds = np.array([trial_start_ns(t) for t in trials], dtype=np.int64)
        names = [str(t["name"]) for t in trials]
        cal = None
    else:
        from reduction.calibration import Calibration

        bounds = np.array([t for t, _ in series_starts], dtype=np.int64)
        names = [s for _, s in series_starts]
        cal = Calibration.from_dict(calibration, source="the recording")
    if not names:
        raise RecordingError("no series_start events (or trials), so no series to group samples by")
    if series is not None and series not in names:
        raise BadInputError(f"series {series!r} is not in this recording; it has "
                            f"{', '.join(dict.fromkeys(names))}")
    side = str(session.get("knee_side", "right"))
    bin_ns = None if rate_hz is None else max(1, int(round(NS_PER_S / float(rate_hz))))
    acc = _BinMeans(start_ns, bin_ns)
    batch: list[tuple[np.ndarray, np.ndarray]] = []
    batch_n = 0

    def flush() -> None:
        nonlocal batch_n
        if not batch:
            return
        t = np.concatenate([b[0] for b in batch])
        v = np.concatenate([b[1] for b in batch])
        batch.clear()
        batch_n = 0
        jcs = v[:, :6] if imported else jcs_from_isl_volts(v, cal, side=side)
        k = np.maximum(np.searchsorted(bounds, t, side="right") - 1, 0)
        if series is not None:
            sel = np.array([n == series for n in names])[k]
            t, jcs, k = t[sel], jcs[sel], k[sel]
            if not t.size:
                return
        acc.feed(t, jcs, k)

    width = 7 if imported else 6
    for item in reader:
        if type(item) is not tuple:
            continue
        topic, block = item
        if topic != rf.TOPIC_ISL or block.n_channels != width:
            continue
        batch.append((block.times_ns(), block.volts))
        batch_n += block.n_samples
        if batch_n >= BATCH_SAMPLES:
            flush()
    flush()
    t, v, k = acc.result(6)
    df = pd.DataFrame(jcs_to_report(v), columns=list(JCS_REPORT_NAMES),
                      index=pd.Index(t, name="time_s"))
    df["series"] = np.array(names, dtype=object)[k] if k.size else np.empty(0, dtype=object)
    df.attrs.update({"side": side, "rate_hz": rate_hz, "imported": imported,
                     "frame": "absolute Grood-Suntay JCS of the tibia relative to the femur"})
    return df


def equilibrium_jcs(v_eq: dict[str, np.ndarray], calibration: dict[str, Any], *,
                    side: str) -> dict[str, dict[str, float]]:
    """Each series' equilibrium pose ``T_eq`` (from its reference volts ``(6,)``) in JCS, mm/deg."""
    from reduction.calibration import Calibration

    cal = Calibration.from_dict(calibration, source="the recording")
    out = {}
    for name, v in v_eq.items():
        j = jcs_to_report(jcs_from_isl_volts(np.asarray(v, dtype=float)[None, :], cal, side=side))[0]
        out[name] = {c: float(x) for c, x in zip(JCS_REPORT_NAMES, j)}
    return out


def identification_jcs(series: dict[str, Any], *, side: str) -> dict[str, Any]:
    """The ``jcs`` block of ``kneerig identify --json``: per series, the equilibrium ``T_eq`` in
    JCS and the JCS change of each load's mean response (``T_eq pose(U[:, j])``, U from the
    reduction), mm/deg. ``series``: ``{name: reduction.measure.SeriesMeasurement}``."""
    from acquisition.rigid import pose_from_q
    from kneerig.conventions import WRENCH_NAMES

    def plain(a: np.ndarray) -> list[Any]:
        return [float(x) if math.isfinite(x) else None for x in np.asarray(a, dtype=float).ravel()]

    out: dict[str, Any] = {
        "frame": "absolute Grood-Suntay JCS of the tibia relative to the femur (kneerig.jcs)",
        "side": side, "columns": list(JCS_REPORT_NAMES), "loads": list(WRENCH_NAMES), "series": {}}
    for name, s in series.items():
        eq = jcs_to_report(jcs_from_pose(np.asarray(s.T_eq, dtype=float), side=side))
        resp = jcs_to_report(jcs_from_pose(s.T_eq @ pose_from_q(np.asarray(s.U, dtype=float).T),
                                           side=side)) - eq
        out["series"][name] = {"equilibrium": plain(eq),
                               "load_response": [plain(row) for row in resp]}
    return out


__all__ = ["recording_jcs", "identification_jcs", "jcs_from_isl_volts", "equilibrium_jcs", "is_imported_session",
           "BATCH_SAMPLES"]
