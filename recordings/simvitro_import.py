"""simVITRO trials -> one kneerig recording: :func:`import_simvitro`, behind ``kneerig import simvitro``
and :func:`kneerig.import_simvitro`.

The layout written is documented in ``recordings/SIMVITRO.md``. It is the layout of
:class:`recordings.writer.RecordingWriter` (written in its parallel mode, which compresses
chunks on threads), so the two sample topics keep their names and carry
the imported streams, told apart by their channel ``device`` metadata (``simvitro_jcs``,
``simvitro_loads``) and a ``calibration`` record of its own format (so the volts reduction refuses
it with one line instead of computing from joint coordinates as if they were volts).

Arrays: ``/isl/potentiometers`` blocks ``(n, 7)`` = absolute JCS (mm, rad; ``kneerig.jcs.JCS_NAMES``)
+ ``Flexion Angle`` (rad); ``/loadcell/bridges`` blocks ``(n, 6)`` or ``(n, 12)`` = measured load
channels (N, N mm, channel senses) [+ commanded]. Times int ns, one session start.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Sequence

from recordings.kinds import IMPORT_FORMAT  # noqa: E402 (re-exported)
CALIBRATION_FORMAT = "kneerig.simvitro_calibration.v1"
DEVICE_JCS = "simvitro_jcs"
DEVICE_LOADS = "simvitro_loads"
START_NS = 946_684_800 * 1_000_000_000  # 2000-01-01T00:00:00Z: a fixed start, reproducible files
TRIAL_GAP_NS = 1_000_000_000  # trials follow one another 1 s apart on the recording's timeline
DEFAULT_BLOCK_SAMPLES = 2000  # 2 s at 1 kHz: large blocks, little per-message cost
TIME_TOLERANCE_NS = 1_000  # a block's uniform times t0 + i*period match the dt running sum to 1 us
_WIDE_ADC = {"bits": 52, "v_min": -1e12, "v_max": 1e12}  # no rails: these are not ADC volts

JCS_COLUMNS = ("medial_mm", "posterior_mm", "superior_mm", "flexion_rad", "valgus_rad",
               "internal_rotation_rad", "flexion_angle_rad")
JCS_UNITS = ("mm", "mm", "mm", "rad", "rad", "rad", "rad")
LOAD_COLUMNS = ("lateral_drawer_N", "anterior_drawer_N", "distraction_N", "extension_torque_Nmm",
                "varus_torque_Nmm", "external_rotation_torque_Nmm")
LOAD_UNITS = ("N", "N", "N", "N mm", "N mm", "N mm")


def _uniform_blocks(t_ns: Any, max_samples: int) -> list[tuple[int, int, int]]:
    """Split sample times ``(n,)`` int ns into ``(i0, i1, period_ns)`` runs of uniform spacing."""
    import numpy as np

    n = int(t_ns.shape[0])
    if n >= 2:  # the common case, checked at once: one period fits every sample time
        period = int(t_ns[1] - t_ns[0])
        dev = np.abs(t_ns - (t_ns[0] + np.arange(n, dtype=np.int64) * period))
        if period > 0 and int(dev.max()) <= TIME_TOLERANCE_NS:
            return [(i, min(i + max_samples, n), period) for i in range(0, n, max_samples)]
    out = []
    i = 0
    while i < n:
        if i == n - 1:
            period = out[-1][2] if out else 1_000_000
            out.append((i, n, period))
            break
        period = int(t_ns[i + 1] - t_ns[i])
        stop = min(n, i + max_samples)
        k = np.arange(stop - i, dtype=np.int64)
        dev = np.abs(t_ns[i:stop] - (t_ns[i] + k * period))
        bad = np.nonzero(dev > TIME_TOLERANCE_NS)[0]
        j = i + (int(bad[0]) if bad.size else stop - i)
        out.append((i, j, period))
        i = j
    return out


IMPORT_ZSTD_LEVEL = 1
"""zstd level of the import's chunks: level 1 compresses imported channels to about the size the
writer's default 3 gives, in less time (``bench/bench_import.py`` prints both)."""


def _load_columns(with_commanded: bool) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """The load topic's column names and units (measured [+ commanded])."""
    cols = LOAD_COLUMNS + (tuple(f"commanded_{c}" for c in LOAD_COLUMNS) if with_commanded else ())
    return cols, LOAD_UNITS * (2 if with_commanded else 1)


def _new_writer(path: str | os.PathLike[str], *, with_commanded: bool, chunk_bytes: int | None,
                compress: Any, workers: int | None) -> Any:
    from recordings import recording_format as rf
    from kneerig.version import __version__

    from recordings.writer import RecordingWriter, zstd_compressor

    load_cols, load_units = _load_columns(with_commanded)
    return RecordingWriter(path, channels={
        rf.TOPIC_ISL: (DEVICE_JCS, JCS_COLUMNS, JCS_UNITS),
        rf.TOPIC_LOADCELL: (DEVICE_LOADS, load_cols, load_units)},
        software=f"kneerig {__version__}", chunk_bytes=chunk_bytes, parallel=True,
        compress=compress if compress is not None else zstd_compressor(IMPORT_ZSTD_LEVEL),
        workers=workers)


def _trial_times(tr: Any, t_start_ns: int) -> Any:
    """The trial's sample times ``(n,)`` int ns on the recording's timeline, from ``t_start_ns``."""
    import numpy as np

    return t_start_ns + np.rint((tr.time_s - tr.time_s[0]) * 1e9).astype(np.int64)


def _trial_doc(tr: Any, t_ns: Any) -> dict[str, Any]:
    return {
        "name": tr.name, "side": tr.side, "flexion_deg": tr.flexion_deg,
        "start_ns": int(t_ns[0]), "n_samples": tr.n_samples, "t_first_s": float(tr.time_s[0]),
        "offset_m_rad": tr.offset_m_rad.tolist(), "offset_mm_rad": tr.offset.tolist(),
        "sources": dict(tr.sources), "warnings": list(tr.warnings),
        "commanded": tr.commanded is not None, "lag_ms": tr.lag_ms,
        "lag_se_ms": getattr(tr, "lag_se_ms", None), "shift_ms": tr.shift_ms,
        "holds": [{"index": h.index, "i0": h.i0, "i1": h.i1, "window_i0": h.window_i0,
                   "source": h.source} for h in tr.holds],
    }


def _session_and_calibration(*, specimen_id: str, side: str, period_ns: int, block_samples: int,
                             convention: Any, with_commanded: bool,
                             trial_docs: list[dict[str, Any]]) -> tuple[dict[str, Any], dict[str, Any]]:
    from recordings import recording_format as rf
    from kneerig.version import __version__

    session = {
        "format": rf.FORMAT_VERSION, "specimen_id": specimen_id, "knee_side": side,
        "flexion_deg": None, "operator": "", "date": "2000-01-01T00:00:00+00:00",
        "software_version": f"kneerig {__version__}", "sample_rate_Hz": 1e9 / period_ns,
        "block_samples": block_samples, "start_ns": START_NS, "period_ns": period_ns,
        "simulated": False, "source": "simvitro",
        "simvitro": {"format": IMPORT_FORMAT, "convention": convention,
                     "jcs_columns": list(JCS_COLUMNS),
                     "load_columns": list(_load_columns(with_commanded)[0]),
                     "trials": trial_docs},
    }
    calibration = {"format": CALIBRATION_FORMAT,
                   "note": "imported simVITRO joint coordinates and loads, not volts",
                   "isl": {"adc": dict(_WIDE_ADC)}, "load_cell": {"adc": dict(_WIDE_ADC)}}
    return session, calibration


def _first_period_ns(t_ns: Any) -> int:
    import numpy as np

    return int(np.median(np.diff(t_ns))) if t_ns.size > 1 else 1_000_000


def _emit_trial(writer: Any, tr: Any, t_ns: Any, *, seq: int, signs: Any, with_commanded: bool,
                block_samples: int) -> tuple[int, int]:
    """The trial's sample blocks and events, in time order; returns (next sequence, holds)."""
    import numpy as np

    from recordings import recording_format as rf
    from recordings.simvitro import HOLD_SCALES
    from kneerig.jcs import JCS_NAMES

    from recordings.simvitro import NEUTRAL_FRACTION, neutral_level

    jcs_block, load_block = _record_blocks(tr, with_commanded)
    events = [rf.ProtocolEvent(t_ns=int(t_ns[0]), kind="series_start")]
    means = [tr.hold_means(h) for h in tr.holds]
    fs = np.array([m.get("f_commanded", m["f_mean"]) for m in means]).reshape(-1, 6)
    # a hold loads the DOF whose load differs most from the trial's neutral level (a preload
    # held through the trial loads nothing)
    neutral = [neutral_level(fs[:, j], NEUTRAL_FRACTION * HOLD_SCALES[j]) for j in range(6)] if len(fs) else 0.0
    for h, f in zip(tr.holds, fs):
        ratio = np.abs(f - neutral) / HOLD_SCALES
        ratio[JCS_NAMES.index("flexion")] = 0.0  # position-controlled
        k = int(np.argmax(ratio))
        load_index = signs[k][0] if ratio[k] > NEUTRAL_FRACTION else -1  # -1: a neutral hold
        events.append(rf.ProtocolEvent(t_ns=int(t_ns[h.i0]), kind="load_applied",
                                       load_index=load_index, repeat=h.index))
        events.append(rf.ProtocolEvent(t_ns=int(t_ns[h.i1 - 1]), kind="load_removed",
                                       load_index=load_index, repeat=h.index))
    events.append(rf.ProtocolEvent(t_ns=int(t_ns[-1]), kind="series_end"))
    events.sort(key=lambda e: e.t_ns)
    ei = 0
    for i0, i1, per in _uniform_blocks(t_ns, block_samples):
        while ei < len(events) and events[ei].t_ns < int(t_ns[i0]):
            writer.write_event(events[ei])
            ei += 1
        t0 = int(t_ns[i0])
        writer.write_block(rf.TOPIC_ISL, sequence=seq, t0_ns=t0, period_ns=per,
                           volts=jcs_block[i0:i1])
        writer.write_block(rf.TOPIC_LOADCELL, sequence=seq, t0_ns=t0, period_ns=per,
                           volts=load_block[i0:i1])
        seq += 1
    for e in events[ei:]:
        writer.write_event(e)
    return seq, len(tr.holds)


def _discard(tmp: Path) -> None:
    for p in (tmp, Path(f"{tmp}.flushlog")):
        try:
            p.unlink()
        except OSError:
            pass


def _move_into_place(tmp: Path, out: Path, *, overwrite: bool) -> None:
    if out.exists() and not overwrite:  # appeared meanwhile
        tmp.unlink()
        from kneerig.errors import OutputExistsError

        raise OutputExistsError(f"output {out} exists (use --force to overwrite)")
    if tmp != out:
        os.replace(tmp, out)


def _importing_path(out: Path) -> Path:
    from kneerig.outputs import staged_target

    if staged_target(out) is not None:  # an OutputTransaction's temporary file: write it itself
        return out  # (a SIGKILL then leaves only a .part, which the next writer removes)
    return out.with_name(f".{out.name}.importing")


def write_simvitro_recording(trials: Sequence[Any], path: str | os.PathLike[str], *, overwrite: bool,
                             block_samples: int = DEFAULT_BLOCK_SAMPLES,
                             chunk_bytes: int | None = None, compress: Any = None,
                             workers: int | None = None) -> dict[str, Any]:
    """Write imported trials to one recording (atomically: a temporary file renamed into place)
    with :class:`recordings.writer.RecordingWriter`'s parallel mode (``compress``, ``workers``:
    its options; ``compress`` defaults to zstd level :data:`IMPORT_ZSTD_LEVEL`).
    :class:`SimVitroImport` writes the same bytes while it reads the trials.

    Returns a summary ``{"path", "trials", "samples", "holds", "warnings"}``.
    """
    from recordings import recording_format as rf
    from kneerig.errors import BadInputError
    from kneerig.jcs import one_side, q_signs

    if not trials:
        raise BadInputError("no trials to import")
    side = one_side((t.side for t in trials), purpose="one specimen per recording")
    warnings = [w for t in trials for w in t.warnings]
    with_commanded = all(t.commanded is not None for t in trials)
    if not with_commanded and any(t.commanded is not None for t in trials):
        warnings.append(_MIXED_COMMANDED)
    # timeline: trial k starts TRIAL_GAP_NS after the previous one's last sample
    plans = []
    t_next = START_NS
    for tr in trials:
        t_ns = _trial_times(tr, t_next)
        plans.append(t_ns)
        t_next = int(t_ns[-1]) + TRIAL_GAP_NS
    session, calibration = _session_and_calibration(
        specimen_id=trials[0].name, side=side, period_ns=_first_period_ns(plans[0]),
        block_samples=block_samples, convention=trials[0].convention,
        with_commanded=with_commanded, trial_docs=[_trial_doc(tr, t) for tr, t in zip(trials, plans)])
    out = Path(path)
    tmp = _importing_path(out)
    writer = _new_writer(tmp, with_commanded=with_commanded, chunk_bytes=chunk_bytes,
                         compress=compress, workers=workers)
    signs = q_signs(side)
    n_holds = 0
    try:
        writer.open(session=session, calibration=calibration, simulation_truth=None, overwrite=True)
        writer.write_event(rf.ProtocolEvent(t_ns=START_NS, kind="session_start"))
        seq = 0
        for tr, t_ns in zip(trials, plans):
            seq, holds = _emit_trial(writer, tr, t_ns, seq=seq, signs=signs,
                                     with_commanded=with_commanded, block_samples=block_samples)
            n_holds += holds
        writer.write_event(rf.ProtocolEvent(t_ns=int(plans[-1][-1]), kind="session_end",
                                            status="completed", reason="imported"))
        writer.close()
    except BaseException:
        writer.abandon()
        _discard(tmp)
        raise
    _move_into_place(tmp, out, overwrite=overwrite)
    return {"path": str(out), "trials": len(trials), "samples": int(sum(t.n_samples for t in trials)),
            "holds": n_holds, "side": side, "warnings": warnings,
            "lag_ms": {t.name: t.lag_ms for t in trials}}


_MIXED_COMMANDED = "some trials lack Kinetics.JCS.Desired: commanded loads not written for any"


class SimVitroImport:
    """The recording of trials given one at a time, in order (:meth:`add`), built as they come:
    each trial's sample blocks and events go into chunks at once, which are compressed on
    threads while the next trial is read; :meth:`finish` writes the file (the session's
    metadata, which describe every trial, come first in it). The bytes are those of
    :func:`write_simvitro_recording` of the same trials (a test checks this).

    The load topic's columns are those of the first trial: if it has commanded loads and a
    later one has none, :meth:`add` returns False and the trials must be written with
    :func:`write_simvitro_recording` (which then writes the measured loads only, as it
    always does for such a set).
    """

    def __init__(self, *, block_samples: int = DEFAULT_BLOCK_SAMPLES, chunk_bytes: int | None = None,
                 compress: Any = None, workers: int | None = None) -> None:
        self.block_samples = int(block_samples)
        if workers is None:  # the reading thread (npTDMS: the GIL) keeps a core of its own
            workers = max(1, min((os.cpu_count() or 2) - 1, 4))
        self._options = {"chunk_bytes": chunk_bytes, "compress": compress, "workers": workers}
        self._writer: Any = None
        self._with_commanded = False
        self._any_commanded = False
        self._signs: Any = None
        self._t_next = START_NS
        self._t_last = START_NS
        self._seq = 0
        self._period_ns = 1_000_000
        self._first: dict[str, Any] = {}
        self._sides: list[str] = []
        self._docs: list[dict[str, Any]] = []
        self._warnings: list[str] = []
        self._lags: dict[str, Any] = {}
        self._samples = 0
        self._holds = 0
        self.sources: list[str] = []
        """Every file the trials were read from, in order."""

    def add(self, tr: Any) -> bool:
        """Build the trial's records; False if the set needs :func:`write_simvitro_recording`."""
        from recordings import recording_format as rf
        from kneerig.jcs import q_signs

        if self._writer is None:
            self._with_commanded = tr.commanded is not None
            self._signs = q_signs(tr.side)  # a set of both sides is refused in finish()
            self._first = {"name": tr.name, "side": tr.side, "convention": tr.convention}
            self._writer = _new_writer(Path(os.devnull), with_commanded=self._with_commanded,
                                       **self._options)
            self._writer.begin()
            self._writer.write_event(rf.ProtocolEvent(t_ns=START_NS, kind="session_start"))
        elif self._with_commanded and tr.commanded is None:
            return False
        self._any_commanded |= tr.commanded is not None
        t_ns = _trial_times(tr, self._t_next)
        if not self._docs:
            self._period_ns = _first_period_ns(t_ns)
        if tr.side == self._first["side"]:
            self._seq, holds = _emit_trial(self._writer, tr, t_ns, seq=self._seq, signs=self._signs,
                                           with_commanded=self._with_commanded,
                                           block_samples=self.block_samples)
            self._holds += holds
        self._sides.append(tr.side)
        self._docs.append(_trial_doc(tr, t_ns))
        self._warnings.extend(tr.warnings)
        self._lags[tr.name] = tr.lag_ms
        self._samples += tr.n_samples
        self.sources.extend(tr.sources)
        self._t_last = int(t_ns[-1])
        self._t_next = self._t_last + TRIAL_GAP_NS
        return True

    def finish(self, path: str | os.PathLike[str], *, overwrite: bool) -> dict[str, Any]:
        """Write the recording to ``path`` (a temporary file renamed into place); the summary of
        :func:`write_simvitro_recording`."""
        from recordings import recording_format as rf
        from kneerig.errors import BadInputError
        from kneerig.jcs import one_side

        if self._writer is None:
            raise BadInputError("no trials to import")
        writer = self._writer
        side = one_side(self._sides, purpose="one specimen per recording")
        warnings = list(self._warnings)
        if not self._with_commanded and self._any_commanded:
            warnings.append(_MIXED_COMMANDED)
        session, calibration = _session_and_calibration(
            specimen_id=self._first["name"], side=side, period_ns=self._period_ns,
            block_samples=self.block_samples, convention=self._first["convention"],
            with_commanded=self._with_commanded, trial_docs=self._docs)
        out = Path(path)
        tmp = _importing_path(out)
        writer.path = tmp
        try:
            writer.write_event(rf.ProtocolEvent(t_ns=self._t_last, kind="session_end",
                                                status="completed", reason="imported"))
            writer.finish(session=session, calibration=calibration, simulation_truth=None,
                          overwrite=True)
        except BaseException:
            self.abandon()
            _discard(tmp)
            raise
        self._writer = None
        _move_into_place(tmp, out, overwrite=overwrite)
        return {"path": str(out), "trials": len(self._docs), "samples": int(self._samples),
                "holds": self._holds, "side": side, "warnings": warnings, "lag_ms": dict(self._lags)}

    def abandon(self) -> None:
        """Stop the compression threads; nothing is written."""
        if self._writer is not None:
            self._writer.abandon()
            self._writer = None


def _record_blocks(tr: Any, with_commanded: bool) -> tuple[Any, Any]:
    """The trial's ``(n, 7)`` JCS and ``(n, 6|12)`` load block arrays (C-contiguous rows)."""
    import numpy as np

    blocks = getattr(tr, "record_blocks", None)
    if blocks is not None:
        jcs7, lb = blocks
        if (jcs7.shape == (tr.n_samples, 7) and np.shares_memory(jcs7, tr.jcs)
                and np.shares_memory(lb, tr.loads)):
            if lb.shape[1] == (12 if with_commanded else 6):
                return jcs7, lb
            return jcs7, np.ascontiguousarray(lb[:, :6])
    jcs7 = np.column_stack([tr.jcs, tr.flexion_angle])
    lb = tr.loads if not with_commanded else np.column_stack([tr.loads, tr.commanded])
    return jcs7, np.ascontiguousarray(lb)


def read_trials(paths: Sequence[str], *, workers: int | None = None, **kw: Any) -> list[Any]:
    """:func:`recordings.simvitro.read_trial` of every path, in order, on up to ``workers``
    threads (default: the CPUs, at most 4; file reads, SHA-256 and most numpy work release the
    GIL), each reading into one reused buffer. The first failing path (in order) raises."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from recordings.simvitro import ReadBuffer, read_trial

    n = min(len(paths), workers or min(os.cpu_count() or 1, 4))
    if n <= 1:
        scratch = ReadBuffer()
        return [read_trial(p, scratch=scratch, **kw) for p in paths]
    local = threading.local()

    def one(p: str) -> Any:
        if not hasattr(local, "scratch"):
            local.scratch = ReadBuffer()
        return read_trial(p, scratch=local.scratch, **kw)

    with ThreadPoolExecutor(max_workers=n, thread_name_prefix="kneerig-import") as pool:
        futures = [pool.submit(one, p) for p in paths]
        try:
            return [f.result() for f in futures]
        except BaseException:
            for f in futures:
                f.cancel()
            raise


def _refuse_a_trial_given_twice(paths: Sequence[str]) -> None:
    """The same TDMS file named twice (a folder and its file, a link, a repeated argument) would
    import its trial twice: one clear line instead. Paths that do not resolve to a TDMS file
    are left to the reading, which names what is wrong with them."""
    from kneerig.errors import BadInputError
    from recordings.simvitro import SimVitroError, trial_tdms_file

    seen: dict[tuple[int, int], str] = {}
    for p in paths:
        try:
            st = os.stat(trial_tdms_file(Path(p)))
        except (OSError, SimVitroError):
            continue
        key = (st.st_dev, st.st_ino)
        if key in seen:
            raise BadInputError(f"PATH {p} is the trial {seen[key]} again (the same TDMS file): "
                                f"give each trial once")
        seen[key] = p


class _ContentSeen:
    """The trials already read, by the SHA-256 of their TDMS file: the same bytes under another
    name (a copied folder) are imported once, with a warning naming both paths."""

    def __init__(self) -> None:
        self._first: dict[str, str] = {}
        self.warnings: list[str] = []
        self.sources: list[str] = []
        """The files of the trials left out (still inputs: never an output)."""

    def first_time(self, tr: Any, path: str) -> bool:
        digest = tr.content_sha256
        if digest is None:
            return True
        if digest in self._first:
            self.warnings.append(f"PATH {path} has the same content as {self._first[digest]} "
                                 f"(SHA-256 {digest[:16]}...): imported once")
            self.sources.extend(tr.sources)
            return False
        self._first[digest] = path
        return True


def import_simvitro(paths: Sequence[str], out: str, *, state_cfg: str | None,
                    setup_cfg: str | None, side: str | None, convention: str | None,
                    shift_ms: float, force: bool) -> dict[str, Any]:
    """Import the simVITRO trials ``paths`` (trial folders or TDMS files) into the recording ``out``.

    Every trial is read and checked before anything is written; each one's chunks are built (and
    compressed on threads while the next one is read) as it comes. A trial given twice (the same
    file) is refused; the same content under another name is imported once, with a warning.
    ``out`` is written through the output layer (never an input; an existing file only with
    ``force``). ``state_cfg``, ``setup_cfg``, ``convention`` are files or None (``convention``:
    a sign-convention JSON); ``side`` (or None) overrides Setup.cfg's; ``shift_ms`` moves the
    kinematics earlier. The command's options, whose defaults and bounds its parser holds.

    Returns the import's summary (``path``, ``trials``, ``samples``, ``holds``, ``side``,
    ``lag_ms``, ``warnings``, ...): what ``kneerig import simvitro --json`` prints.
    """
    from kneerig.outputs import transaction
    from recordings.simvitro import load_convention

    inputs = [("PATH", p) for p in paths] + [
        ("--state-cfg", state_cfg), ("--setup-cfg", setup_cfg), ("--convention", convention)]
    _refuse_a_trial_given_twice(paths)
    kw = dict(state_cfg=state_cfg, setup_cfg=setup_cfg, side=side,
              convention=load_convention(convention), shift_ms=shift_ms)
    build = SimVitroImport()
    try:
        with transaction(inputs=inputs, force=force) as tx:
            tx.check("--out", out)  # before any trial is read: not an input, nor there unforced
            trials, seen = _read_once(paths, build, kw)
            sources = build.sources if trials is None else [s for tr in trials for s in tr.sources]
            for src in sources + seen.sources:  # (a trial's files are inputs too)
                tx.add_input("PATH", src)
            staged = tx.path("--out", out)
            if trials is None:
                summary = build.finish(staged, overwrite=True)
            else:
                summary = write_simvitro_recording(trials, staged, overwrite=True)
    finally:
        build.abandon()
    summary["path"] = str(out)
    summary["warnings"] = seen.warnings + summary["warnings"]
    return summary


def _read_once(paths: Sequence[str], build: "SimVitroImport",
               kw: dict[str, Any]) -> tuple[list[Any] | None, "_ContentSeen"]:
    """Read every trial of ``paths`` once, each added to ``build`` as it comes (the next one's
    file read and hashed meanwhile); (None, the contents seen), or, when some trials lack
    commanded loads, (every trial read again, to be written as a set, the contents seen).
    On an error the caller abandons ``build`` (:func:`import_simvitro`'s ``finally``)."""
    from recordings.simvitro import ReadAhead, read_trial

    seen = _ContentSeen()
    ahead = ReadAhead()
    try:
        for i, p in enumerate(paths):
            if i + 1 < len(paths):
                ahead.prefetch(paths[i + 1], state_cfg=kw["state_cfg"])
            tr = read_trial(p, scratch=ahead, **kw)
            if not seen.first_time(tr, p):
                continue
            if not build.add(tr):
                build.abandon()  # commanded loads in some trials only: the set as a whole
                seen = _ContentSeen()
                return [t for t, q in zip(read_trials(paths, **kw), paths)
                        if seen.first_time(t, q)], seen
    finally:
        ahead.close()
    return None, seen


def import_from_arguments(args: Any) -> dict[str, Any]:
    """:func:`import_simvitro` of ``import simvitro``'s parsed arguments (the command's, or the
    API's keywords set on its parser's namespace)."""
    return import_simvitro(args.paths, args.out, state_cfg=args.state_cfg,
                           setup_cfg=args.setup_cfg, side=args.side, convention=args.convention,
                           shift_ms=args.shift_ms, force=args.force)


__all__ = ["import_simvitro", "import_from_arguments", "write_simvitro_recording", "SimVitroImport", "read_trials",
           "IMPORT_ZSTD_LEVEL", "IMPORT_FORMAT", "CALIBRATION_FORMAT", "DEVICE_JCS",
           "DEVICE_LOADS", "JCS_COLUMNS", "LOAD_COLUMNS"]
