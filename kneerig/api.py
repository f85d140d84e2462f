"""The Python API: a typed facade over the stages' functions (it computes nothing itself).

Everything here is reachable as ``kneerig.<name>`` (``kneerig/__init__.py`` loads this module on
first use). Only the standard library is imported at module level; numpy, pandas, mcap and the
stages are imported by the functions that need them, so ``import kneerig`` stays light.

Where the work is done: recordings as DataFrames in :mod:`reduction.frames` (events, samples,
motion, holds, truth); identification in :func:`reduction.entry.identify_any` (the command's and
the batch's entry too); result tables in :mod:`reduction.result_frames`; the model's in
:mod:`knee_model` (:mod:`knee_model.tables` for Table 1); simulation by the commands' own
handlers, given their options as keywords (:mod:`kneerig.keywords`).

Times in every DataFrame are float seconds from the session start (``session["start_ns"]``).
q and f carry their units in their names (``kneerig.conventions.DOF_REPORT_NAMES``,
``WRENCH_REPORT_NAMES``): ``ux_mm uy_mm uz_mm thx_deg thy_deg thz_deg`` and
``fx_N fy_N fz_N mx_Nmm my_Nmm mz_Nmm`` (the wrench at the tibial origin, in the axes of the
series' equilibrium frame, ``recordings/README.md``). Matrices (``K_knee``, ...) are numpy
``(6, 6)`` arrays in N, mm, rad, as the model takes them; :meth:`IdentifyResult.matrix` labels
them. Repeats count from 1.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from kneerig.outputs import declares

if TYPE_CHECKING:  # annotations only: the API stays import-light
    import numpy as np
    import pandas as pd

    from knee_model.cases import Case
    from knee_model.knee import Knee
    from knee_model.predict import Predictions
    from recordings.reader import ChannelInfo, ReadReport
    from reduction.entry import Reduction
    from reduction.frames import ReferenceScan
    from reduction.identify import Identification
    from reduction.laxity import LaxityResult
    from reduction.options import IdentifyOptions


def _identify_default(name: str) -> Any:
    """The default of one :class:`reduction.options.IdentifyOptions` field (the one definition)."""
    from kneerig.options import default_of
    from reduction.options import IdentifyOptions

    return default_of(IdentifyOptions, name)


# --------------------------------------------------------------------------------------------
# recordings
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Hold:
    """One hold of a recording (:meth:`Recording.hold`): from its ``load_applied`` to its
    ``load_removed``.

    Attributes
    ----------
    series, load : str
    repeat : int
        From 1.
    start_s, stop_s : float
        The half-open span, s from the session start.
    samples : pandas.DataFrame
        The ISL's and the load cell's volts side by side (:meth:`Recording.samples`' columns).
    motion : pandas.DataFrame
        :meth:`Recording.motion` over the span.
    """

    series: str
    load: str
    repeat: int
    start_s: float
    stop_s: float
    samples: pd.DataFrame
    motion: pd.DataFrame


class Recording:
    """One kneerig recording (``.mcap``), read lazily; see :func:`open_recording`.

    A context manager: ``with kneerig.open_recording(path) as rec:`` drops the cached passes at
    the end (the file itself is opened only while a pass runs).

    Attributes
    ----------
    path : str
    session, calibration : dict
        The recording's ``session`` and ``calibration`` metadata records.
    channels : dict
        ``{topic: recordings.reader.ChannelInfo}``.

    Examples
    --------
    >>> import kneerig
    >>> with kneerig.open_recording("recordings/loch1992_reference.mcap") as rec:
    ...     ev = rec.events
    ...     hold = rec.hold("acl_cut", "fx", 1)
    >>> str(ev.kind.dtype), int(ev.repeat.min())
    ('category', 1)
    >>> hold.repeat, round(hold.stop_s - hold.start_s, 1) > 0
    (1, True)
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        from recordings.reader import read_header

        self.path = os.fspath(path)
        self._header = read_header(self.path)
        self._scans: dict[float, ReferenceScan] = {}
        self._truth: dict[str, Any] | None | bool = False  # False: not read yet

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Drop the cached passes (events, reference volts, truth)."""
        self._scans.clear()
        self._truth = False

    # ---------------------------------------------------------------- header
    @property
    def session(self) -> dict[str, Any]:
        return self._header.session

    @property
    def calibration(self) -> dict[str, Any]:
        return self._header.calibration

    @property
    def channels(self) -> dict[str, ChannelInfo]:
        return self._header.channels

    @property
    def kind(self) -> str:
        """The reduction :func:`identify` does on it: ``stiffness`` or ``laxity`` (imported)."""
        from reduction.entry import kind_of_session

        return kind_of_session(self.session)

    @property
    def start_ns(self) -> int:
        """Session start, int ns since the epoch (the zero of every ``time_s``)."""
        from kneerig.errors import RecordingError

        try:
            return self._header.session_start_ns
        except (KeyError, TypeError, ValueError):
            raise RecordingError(f"{self.path}: the session record has no start_ns") from None

    @property
    def truth(self) -> dict[str, Any] | None:
        """The simulator's truth (the knee and loads it drew; ``simulation_truth`` record), or
        None for an imported or a real recording."""
        if self._truth is False:
            from reduction.frames import read_simulation_truth

            self._truth = None if self.kind == "laxity" else read_simulation_truth(self.path)
        return copy.deepcopy(self._truth)  # type: ignore[arg-type]

    @property
    def report(self) -> ReadReport:
        """The reader's account of the last full pass (:class:`recordings.reader.ReadReport`)."""
        return self._scan().report

    def __repr__(self) -> str:
        s = self.session
        proto = s.get("protocol") or {}
        planned = proto.get("duration_s")
        parts = [f"specimen {s.get('specimen_id', '?')}", f"{s.get('knee_side', '?')} knee",
                 f"{s.get('sample_rate_Hz', 0):g} Hz"]
        if planned is not None:
            parts.append(f"{float(planned) / 60:.1f} min planned")
        if proto.get("series"):
            parts.append("series " + ", ".join(proto["series"]))
        return f"<kneerig Recording {self.path!r}: " + "; ".join(parts) + ">"

    def _repr_html_(self) -> str:
        import html

        s = self.session
        rows = "".join(f"<tr><th style='text-align:left'>{html.escape(str(k))}</th>"
                       f"<td style='text-align:left'>{html.escape(str(s.get(k)))}</td></tr>"
                       for k in ("specimen_id", "knee_side", "date", "sample_rate_Hz", "operator",
                                 "software_version") if k in s)
        topics = ", ".join(html.escape(t) for t in self.channels)
        return (f"<b>kneerig Recording</b> <code>{html.escape(self.path)}</code>"
                f"<table>{rows}<tr><th style='text-align:left'>topics</th>"
                f"<td style='text-align:left'>{topics}</td></tr></table>")

    # ---------------------------------------------------------------- the events pass
    def _scan(self, baseline_s: float | None = None) -> ReferenceScan:
        from reduction.frames import scan_references, warn_damage

        if baseline_s is None:
            baseline_s = _identify_default("baseline_s")
        key = baseline_s if isinstance(baseline_s, (int, float)) else id(baseline_s)
        if key not in self._scans:
            scan = scan_references(self.path, baseline_s=baseline_s)
            warn_damage(scan.report, self.path, stacklevel=4)
            self._scans[key] = scan
        return self._scans[key]

    @property
    def notes(self) -> list[str]:
        """What the last pass found worth saying (damage, a series without loads)."""
        return list(self._scan().notes)

    @property
    def events(self) -> pd.DataFrame:
        """The protocol events as a DataFrame.

        Columns ``time_s, kind, series, load, repeat, status`` and the nominal wrench
        ``nominal_fx_N .. nominal_mz_Nmm``. ``kind`` is categorical (every event kind of the
        format); ``repeat`` counts from 1 (nullable ``Int64``); ``series``, ``load``, ``status``
        and the nominal wrench are missing on events that have none. Event times may lie one
        sample period after the last sample (``series_end``, ``session_end``).
        """
        from reduction.frames import events_frame

        return events_frame(self._scan().events, start_ns=self.start_ns)

    # ---------------------------------------------------------------- samples
    def _topic(self, topic: str) -> str:
        from kneerig.errors import BadInputError

        for t, info in self.channels.items():
            if topic in (t, info.device) and t != "/protocol/events":
                return t
        choices = [f"{t} ({i.device})" for t, i in self.channels.items() if t != "/protocol/events"]
        raise BadInputError(f"unknown sample topic {topic!r}; choose from {', '.join(choices)}")

    def samples(self, topic: str, start_s: float | None = None, stop_s: float | None = None, *,
                dtype: str | type = "float64") -> pd.DataFrame:
        """Raw voltages of one sample topic over ``[start_s, stop_s)`` as a DataFrame.

        Parameters
        ----------
        topic : str
            ``/isl/potentiometers`` or ``/loadcell/bridges``, or their device names ``isl``,
            ``load_cell``.
        start_s, stop_s : float, optional
            Half-open range in seconds from the session start (default: the whole recording);
            finite, the stop after the start.
        dtype : {"float64", "float32"}
            The volts' type (float32 halves the frame).

        Returns
        -------
        pandas.DataFrame
            Index ``time_s`` (s from the session start); one column per channel, named from the
            channel metadata (``pot_1`` ..., ``bridge_1`` ...), in volts
            (``df.attrs["units"]`` maps each column to its unit).

        Examples
        --------
        >>> import kneerig
        >>> rec = kneerig.open_recording("recordings/loch1992_reference.mcap")
        >>> df = rec.samples("isl", start_s=100.0, stop_s=101.0, dtype="float32")
        >>> df.shape, str(df.dtypes.iloc[0])
        ((100, 6), 'float32')
        """
        from reduction.frames import samples_frame

        topic = self._topic(topic)
        return samples_frame(self.path, topic, self.channels[topic], start_ns=self.start_ns,
                             start_s=start_s, stop_s=stop_s, dtype=_float_dtype(dtype))

    # ---------------------------------------------------------------- motion
    def motion(self, rate_hz: float | None = None, series: str | None = None, *,
               baseline_s: float | None = None, start_s: float | None = None,
               stop_s: float | None = None, dtype: str | type = "float64") -> pd.DataFrame:
        """q and f of every sample (or their bin means at ``rate_hz``) as a DataFrame.

        q is relative to each series' equilibrium ``T_eq`` -- the pose at the mean potentiometer
        volts over the ``baseline_s`` before the series' first ``load_applied`` (as the
        reduction defines it) -- and f is the load-cell wrench at the tibial origin in the
        equilibrium axes, both from :func:`reduction.calibration.compute_q_f`. A sample belongs
        to the series of the last ``series_start`` at or before it (samples before the first one:
        the first series).

        Parameters
        ----------
        rate_hz : float, optional
            Bin means: the session timeline is cut into bins ``[k/rate, (k+1)/rate)`` s (also
            split at a ``series_start``) and each bin with samples gives one row, at the mean
            time of its samples, holding the means of q and f over its samples. ``None``: every
            sample.
        series : str, optional
            ``intact`` or ``acl_cut``: only that series' samples.
        baseline_s : float, optional
            Length of the reference baseline (default: the reduction's, ``IdentifyOptions``).
        start_s, stop_s : float, optional
            Only the samples in ``[start_s, stop_s)`` s from the session start.
        dtype : {"float64", "float32"}
            The type of q and f (float32 halves the frame).

        Returns
        -------
        pandas.DataFrame
            Index ``time_s``; columns ``ux_mm uy_mm uz_mm thx_deg thy_deg thz_deg fx_N fy_N fz_N
            mx_Nmm my_Nmm mz_Nmm`` and ``series`` (categorical).

        Examples
        --------
        >>> import kneerig
        >>> rec = kneerig.open_recording("recordings/loch1992_reference.mcap")
        >>> m = rec.motion(rate_hz=1, series="acl_cut")
        >>> list(m.columns[:3]), m.series.unique().tolist()
        (['ux_mm', 'uy_mm', 'uz_mm'], ['acl_cut'])
        """
        from reduction.frames import motion_frame

        return motion_frame(self.path, self.calibration, self._scan(baseline_s), start_ns=self.start_ns,
                            rate_hz=rate_hz, series=series, lo_s=start_s, hi_s=stop_s,
                            dtype=_float_dtype(dtype))

    def hold(self, series: str, load: str, repeat: int) -> Hold:
        """One hold's samples and motion, from its ``load_applied`` to its ``load_removed``.

        Parameters
        ----------
        series : str
            ``intact`` or ``acl_cut``.
        load : str
            ``fx`` .. ``mz``.
        repeat : int
            From 1, as :attr:`events` and the reports count.

        Returns
        -------
        Hold
        """
        import pandas as pd

        from kneerig.conventions import NS_PER_S
        from recordings import recording_format as rf
        from reduction.frames import hold_span

        t0, t1 = hold_span(self._scan().events, series=series, load=load, repeat=repeat)
        start_s, stop_s = (t0 - self.start_ns) / NS_PER_S, (t1 - self.start_ns) / NS_PER_S
        parts = [self.samples(t, start_s, stop_s) for t in (rf.TOPIC_ISL, rf.TOPIC_LOADCELL)]
        samples = pd.concat(parts, axis=1)
        samples.attrs["units"] = {**parts[0].attrs["units"], **parts[1].attrs["units"]}
        return Hold(series=series, load=load, repeat=int(repeat), start_s=start_s, stop_s=stop_s,
                    samples=samples, motion=self.motion(series=series, start_s=start_s, stop_s=stop_s))

    def jcs(self, rate_hz: float | None = None, series: str | None = None) -> pd.DataFrame:
        """Grood–Suntay joint coordinates of every sample (or bin means at ``rate_hz``).

        Absolute: the tibia relative to the femur (:mod:`kneerig.jcs`; a left knee mirrored),
        from the calibrated pose of our recordings or as imported (``kneerig import simvitro``).
        :meth:`motion`'s small-angle q stays the internal form.

        Parameters
        ----------
        rate_hz : float, optional
            Bin means over ``[k/rate, (k+1)/rate)`` s; None: every sample.
        series : str, optional
            Only this series (an imported recording: this trial).

        Returns
        -------
        pandas.DataFrame
            Index ``time_s``; columns ``medial_mm posterior_mm superior_mm flexion_deg
            valgus_deg internal_rotation_deg`` and ``series``. ``attrs["equilibrium"]``
            (our recordings): each series' ``T_eq`` in the same columns.
        """
        from reduction.frames import jcs_frame

        scan = None if self.kind == "laxity" else self._scan()
        return jcs_frame(self.path, session=self.session, calibration=self.calibration,
                         start_ns=self.start_ns, scan=scan, rate_hz=rate_hz, series=series)


def _float_dtype(dtype: Any) -> np.dtype[Any]:
    """``float64`` or ``float32`` as a numpy dtype; anything else refused in one line."""
    import numpy as np

    from kneerig.errors import BadInputError

    try:
        d = np.dtype(dtype)
    except TypeError:
        d = None
    if d not in (np.dtype(np.float64), np.dtype(np.float32)):
        raise BadInputError(f"dtype must be float64 or float32, got {dtype!r}")
    return d


@declares(inputs=("path",))
def open_recording(path: str | os.PathLike[str]) -> Recording:
    """Open a kneerig recording (reads only its start; the data are streamed on demand).

    Examples
    --------
    >>> import kneerig
    >>> rec = kneerig.open_recording("recordings/loch1992_reference.mcap")
    >>> rec.kind, rec.truth is not None
    ('stiffness', True)
    """
    return Recording(path)


# --------------------------------------------------------------------------------------------
# identification
# --------------------------------------------------------------------------------------------
class IdentifyResult:
    """A stiffness identification (:func:`identify`): matrices, measured U and F, warnings, the document.

    Attributes
    ----------
    K_knee, K_joint_acl_cut, K_layer, K_acl : numpy.ndarray, shape (6, 6)
        N, mm, rad blocks.
    U : dict of pandas.DataFrame
        ``{series: U}``, measured repeat means; rows ``ux_mm .. thz_deg``, columns the loads
        ``fx .. mz`` (as the paper prints U).
    F : dict of pandas.Series
        ``{series: measured diagonal loads}``, index ``fx_N .. mz_Nmm``.
    warnings : list of str
    identification : reduction.identify.Identification
        Everything the reduction computed.

    Examples
    --------
    >>> import kneerig
    >>> res = kneerig.identify("recordings/loch1992_reference.mcap", method="lsq")
    >>> se = res.matrix("K_knee_se")          # labelled, with units, as to_dict() holds it
    >>> list(se.index[:2]), list(se.columns[3:5])
    (['fx_N', 'fy_N'], ['thx_rad', 'thy_rad'])
    >>> bool((se.to_numpy() == res.to_dict()["K_knee_se"]).all())
    True
    """

    kind = "stiffness"

    def __init__(self, identification: Identification, document: dict[str, Any] | None = None) -> None:
        self.identification = identification
        self._doc = document

    @property
    def method(self) -> str:
        return self.identification.options.method

    @property
    def options(self) -> IdentifyOptions:
        return self.identification.options

    @property
    def K_knee(self) -> np.ndarray:
        return self.identification.K_knee

    @property
    def K_joint_acl_cut(self) -> np.ndarray:
        return self.identification.K_joint_acl_cut

    @property
    def K_layer(self) -> np.ndarray:
        return self.identification.K_layer

    @property
    def K_acl(self) -> np.ndarray:
        return self.identification.K_acl

    @property
    def warnings(self) -> list[str]:
        return list(self.identification.warnings)

    @property
    def U(self) -> dict[str, pd.DataFrame]:
        from reduction.result_frames import series_U

        return series_U(self.identification.measurement)

    @property
    def F(self) -> dict[str, pd.Series]:
        from reduction.result_frames import series_F

        return series_F(self.identification.measurement)

    def to_dict(self) -> dict[str, Any]:
        """The result document: exactly what ``kneerig identify --json`` prints (a copy)."""
        return copy.deepcopy(self._document())

    def matrix_names(self) -> list[str]:
        """The names :meth:`matrix` takes (the matrices this result holds)."""
        from reduction.result_frames import matrix_names

        return matrix_names(self.to_dict())

    def matrix(self, name: str) -> pd.DataFrame:
        """One matrix of :meth:`to_dict` as a labelled DataFrame (rows and columns named with
        units; ``attrs["units"]``), its values those of the document; see
        :mod:`reduction.result_frames` for the names (``K_knee``, ``K_knee_se``, ``K_knee_cov``,
        ``U_acl_cut``, ...)."""
        from reduction.result_frames import matrix_frame

        return matrix_frame(self._document(), name)

    def _document(self) -> dict[str, Any]:
        from reduction.identify import result_to_dict

        if self._doc is None:
            self._doc = result_to_dict(self.identification)
        return self._doc

    @declares(outputs=("path",))
    def save(self, path: str | os.PathLike[str], *, force: bool = False) -> str:
        """Write :meth:`to_dict` as JSON, as ``identify --out`` does (loadable by the model).

        Written through the output layer (:func:`kneerig.outputs.transaction`), so an
        existing file is never half overwritten. Refuses an existing ``path`` unless ``force``.

        Returns
        -------
        str
            The path written.
        """
        return _save_document(self.to_dict(), path, force=force,
                              recording=self.identification.input_path)

    def frames(self) -> pd.DataFrame:
        """One row per series/load/repeat: where it was read and what was measured.

        Columns: ``series, load, repeat, source, usable, creeping, t_applied_s, t_removed_s,
        baseline_start_s, baseline_stop_s, window_start_s, window_stop_s`` (s from the session
        start; windows half-open), the increments ``ux_mm .. thz_deg``, ``fx_N .. mz_Nmm`` and
        ``note``. Unusable repeats have NaN increments and say why in ``note``.
        """
        from reduction.result_frames import segment_frame

        return segment_frame(self.identification.measurement)

    def knee(self) -> Knee:
        """The identified knee as a :class:`knee_model.knee.Knee` (what ``--stiffness`` loads)."""
        from knee_model.knee import knee_from_dict

        return knee_from_dict(self.to_dict(), source=f"identification of {self.identification.input_path}")

    def _diag(self, K: np.ndarray) -> str:
        d = [float(x) for x in K.diagonal()]
        return ("[" + ", ".join(f"{x:.4g}" for x in d[:3]) + "] N/mm, ["
                + ", ".join(f"{x:.4g}" for x in d[3:]) + "] N mm/rad")

    def __repr__(self) -> str:
        n = len(self.identification.warnings)
        return (f"<kneerig IdentifyResult: method {self.method}, {self.identification.input_path!r}\n"
                f" K_knee diagonal: {self._diag(self.K_knee)}\n"
                f" K_joint(acl_cut) diagonal: {self._diag(self.K_joint_acl_cut)}\n"
                f" {n} warning{'s' if n != 1 else ''} (.warnings); .to_dict(), .save(path), .frames()>")

    def _repr_html_(self) -> str:
        import html

        from kneerig.conventions import DOF_NAMES

        head = "".join(f"<th>{n}</th>" for n in DOF_NAMES)
        body = "".join("<tr><th>" + n + "</th>" + "".join(f"<td>{x:.4g}</td>" for x in row) + "</tr>"
                       for n, row in zip(DOF_NAMES, self.K_knee.tolist()))
        warns = "".join(f"<li>{html.escape(w)}</li>" for w in self.identification.warnings[:10])
        more = len(self.identification.warnings) - 10
        if more > 0:
            warns += f"<li>... {more} more (.warnings)</li>"
        return (f"<b>kneerig IdentifyResult</b> (method {html.escape(self.method)}, "
                f"<code>{html.escape(str(self.identification.input_path))}</code>)"
                f"<br>K_knee (N, mm, rad):<table><tr><th></th>{head}</tr>{body}</table>"
                f"{len(self.identification.warnings)} warning(s)<ul>{warns}</ul>")


def _save_document(doc: dict[str, Any], path: str | os.PathLike[str], *, force: bool,
                   recording: str | os.PathLike[str] | None = None) -> str:
    """``doc`` as JSON at ``path`` through the output layer (what ``--out`` does); never over
    the ``recording`` it was computed from."""
    from kneerig.outputs import transaction

    p = os.fspath(path)
    if recording is None:
        recording = (doc.get("provenance") or {}).get("input_file")
    with transaction(inputs=[("recording", recording)], force=force) as tx:
        tx.path("path", p)
        tx.write_text("path", p, json.dumps(doc, indent=1) + "\n")
    return p


class LaxityIdentifyResult:
    """A laxity identification (:func:`identify` of a recording written by ``kneerig import
    simvitro``): the tangent stiffness per flexion angle.

    Attributes
    ----------
    laxity : reduction.laxity.LaxityResult
        Everything the laxity reduction computed (``.flexion``, ``.table``).
    warnings : list of str
    """

    kind = "laxity"

    def __init__(self, reduction: Reduction) -> None:
        self._reduction = reduction
        self.laxity: LaxityResult = reduction.laxity

    @property
    def warnings(self) -> list[str]:
        return self._reduction.warnings

    @property
    def table(self) -> pd.DataFrame:
        """One row per hold: the end-of-hold loads and displacements (``kneerig laxity --csv``)."""
        return self.laxity.table

    def to_dict(self) -> dict[str, Any]:
        """The result document: exactly what ``kneerig identify --json`` prints (a copy)."""
        return copy.deepcopy(self._reduction.document)

    @declares(outputs=("path",))
    def save(self, path: str | os.PathLike[str], *, force: bool = False) -> str:
        """Write :meth:`to_dict` as JSON, as ``identify --out`` does; refuses an existing
        ``path`` unless ``force``. Returns the path written."""
        return _save_document(self.to_dict(), path, force=force)

    def __repr__(self) -> str:
        flex = ", ".join(f"{fs.flexion_deg:.0f}" for fs in self.laxity.flexion)
        n = len(self.warnings)
        return (f"<kneerig LaxityIdentifyResult: tangent stiffness at flexion {flex} deg; "
                f"{n} warning{'s' if n != 1 else ''} (.warnings); .to_dict(), .save(path), .table>")


def identify(recording: str | os.PathLike[str] | Recording, method: str | None = None,
             **options: Any) -> IdentifyResult | LaxityIdentifyResult:
    """Identify whatever recording it is given (``kneerig identify`` as a function).

    A voltage session gives the stiffness (:class:`IdentifyResult`); a recording written by
    ``kneerig import simvitro`` the tangent stiffness per flexion angle
    (:class:`LaxityIdentifyResult`), where the volts-reduction options are ignored with a
    warning naming them. Both come from :func:`reduction.entry.identify_any`, as the command's
    and ``batch identify``'s do.

    Parameters
    ----------
    recording : str, os.PathLike or Recording
    method : str, optional
        ``paper`` or ``lsq`` (default: ``IdentifyOptions``' default, the paper's method).
    **options
        Any other field of :class:`reduction.identify.IdentifyOptions` (``window_s``,
        ``baseline_s``, ``threshold_mm``, ``threshold_deg``, ``assume_diagonal_mm``,
        ``assume_diagonal_deg``, ``creep_mm_per_s``, ``creep_deg_per_s``, ``calibration_file``,
        ``geometry_file``, ``validate_crcs``); omitted ones keep their defaults.
        ``calibration`` (a path) is ``calibration_file``: a whole calibration document, or an
        ISL calibration file of ``kneerig calibrate`` (checked against the recording's linkage).

    Returns
    -------
    IdentifyResult or LaxityIdentifyResult

    Examples
    --------
    >>> import kneerig
    >>> res = kneerig.identify("recordings/loch1992_reference.mcap")
    >>> res.kind, res.to_dict()["format"]
    ('stiffness', 'kneerig.stiffness_result.v1')
    """
    import warnings

    from kneerig.errors import BadInputError
    from reduction.entry import identify_any

    path = recording.path if isinstance(recording, Recording) else os.fspath(recording)
    if "calibration" in options:  # the ISL calibration's keyword
        if "calibration_file" in options:
            raise BadInputError("identify(): give calibration or calibration_file, not both")
        cal = options.pop("calibration")
        options["calibration_file"] = None if cal is None else os.fspath(cal)
    # the options' errors name their fields: the keywords (kneerig.errors.OptionError)
    reduction = identify_any(path, options=_identify_options(method, options))
    if reduction.ignored:
        warnings.warn(f"{', '.join(reduction.ignored)} ignored: they set the volts reduction, not the "
                      "laxity one", stacklevel=2)
    if reduction.kind == "laxity":
        return LaxityIdentifyResult(reduction)
    return IdentifyResult(reduction.identification, reduction.document)


@declares(inputs=("session",), outputs=("out",))
def calibrate_isl(session: str | os.PathLike[str], *, parameters: list[str] | None = None,
                  out: str | os.PathLike[str] | None = None, force: bool = False) -> dict[str, Any]:
    """``kneerig calibrate`` as a function: the ISL calibration document of a calibration session.

    Parameters
    ----------
    session : str or os.PathLike
        A calibration session (``kneerig simulate-calibration``).
    parameters : list of str, optional
        Candidate parameters in priority order (default: all 48; names in
        ``recordings/CALIBRATION.md``).
    out : str or os.PathLike, optional
        Also write the file there (``identify(..., calibration=out)`` takes it); an existing file
        only with ``force``.

    Returns
    -------
    dict
        The ``kneerig.isl_calibration.v1`` document (estimates, SEs, what was left out and why,
        pose errors, resolution, accuracy).
    """
    from acquisition.isl_calibration_file import dumps
    from kneerig.outputs import transaction
    from reduction.isl_calibration import calibrate_session, calibration_document

    with transaction(inputs=[("session", session)], force=force) as tx:
        if out is not None:
            tx.path("out", out)
        doc = calibration_document(*calibrate_session(os.fspath(session), parameters=parameters))
        if out is not None:
            tx.write_text("out", out, dumps(doc))
    return doc


def _identify_options(method: str | None, options: dict[str, Any]) -> IdentifyOptions:
    """:class:`reduction.identify.IdentifyOptions` from keyword options (as :func:`identify`)."""
    from kneerig.errors import BadInputError
    from reduction.options import IdentifyOptions

    names = [f.name for f in dataclasses.fields(IdentifyOptions)]
    unknown = sorted(set(options) - set(names)) + (["method"] if "method" in options else [])
    if unknown:
        raise BadInputError(f"identify(): unknown option(s) {', '.join(unknown)}; "
                            f"options: {', '.join(n for n in names if n != 'method')}")
    if method is not None:
        options["method"] = method
    if "window_s" in options:
        try:
            options["window_s"] = tuple(float(x) for x in options["window_s"])
        except (TypeError, ValueError):
            raise BadInputError(f"window_s must be two numbers, got {options['window_s']!r}") from None
    return IdentifyOptions(**options)


# --------------------------------------------------------------------------------------------
# simulation
# --------------------------------------------------------------------------------------------
@declares(outputs=("out",), inputs=("specimen", "calibration"))
def simulate(out: str | os.PathLike[str], **options: Any) -> Recording:
    """``kneerig simulate`` as a function: simulate the paper's experiment into ``out``.

    Parameters
    ----------
    out : str or os.PathLike
        The recording to write (an existing one only with ``force=True``; it is replaced only
        when the new session completed, as the command does).
    **options
        The command's options by their names (``kneerig simulate --help``): ``seed``,
        ``rate_hz``, ``noise``, ``hold_s``, ``baseline_s``, ``recovery_s``, ``settle_s``,
        ``repeats``, ``series`` (``"intact,acl_cut"`` or a list), ``loads`` (``[0, 1, ...]``),
        ``magnitudes_intact``, ``magnitudes_acl_cut`` (6 numbers), ``nonlinearity``,
        ``block_s``, ``isl_seed``, ``specimen`` and ``calibration`` (paths), ``start``,
        ``force``; checked by the command's own bounds.

    Returns
    -------
    Recording
        The written recording (its :attr:`Recording.truth` is the simulation's truth). An
        option that is valid but changes nothing is a Python warning.

    Raises
    ------
    KneerigError
        The session was stopped (SIGINT, SIGTERM): the message says where its recording, finished
        cleanly, is (beside ``out`` when it was to replace it).

    Examples
    --------
    >>> import os, tempfile, kneerig
    >>> out = os.path.join(tempfile.mkdtemp(), "sim.mcap")
    >>> rec = kneerig.simulate(out, rate_hz=20, noise="none", loads=[0], repeats=1, hold_s=2,
    ...                        settle_s=1, recovery_s=1, baseline_s=1)
    >>> sorted(rec.truth)[:3], rec.events.kind.value_counts()["load_applied"]
    (['K_acl_rad', 'K_joint_rad', 'K_layer_rad'], np.int64(2))
    """
    import warnings

    from kneerig.errors import KneerigError
    from kneerig.keywords import command_parser, namespace_from_keywords
    from recordings import cli as recordings_cli
    from recordings.session import record_from_arguments

    parser = command_parser(recordings_cli.register, "simulate")
    args = namespace_from_keywords(parser, ["--out", os.fspath(out)], options,
                                   exclude=("out", "realtime", "speed"), what="simulate")
    done = record_from_arguments(args, warn=lambda line: warnings.warn(line, stacklevel=5))
    if done.status != "completed":
        raise KneerigError(done.stopped_text())
    return Recording(out)


@declares(outputs=("out",), inputs=("paths", "state_cfg", "setup_cfg", "convention"))
def import_simvitro(paths: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
                    out: str | os.PathLike[str], **options: Any) -> Recording:
    """``kneerig import simvitro`` as a function: simVITRO trials into one kneerig recording.

    Parameters
    ----------
    paths : path or sequence of paths
        Trial folders (``Data/*_main_processed.tdms`` + ``Configuration/Project.sVprj``) or
        TDMS files (with ``state_cfg``).
    out : str or os.PathLike
        The recording to write (an existing one only with ``force=True``).
    **options
        The command's options by their names (``kneerig import simvitro --help``): ``side``,
        ``state_cfg``, ``setup_cfg``, ``convention`` (paths), ``shift_ms``, ``force``.

    Returns
    -------
    Recording
        The written recording (``kind`` ``"imported"``: :func:`identify` gives its laxity). The
        import's warnings (a trial given twice under two names, a lag between loads and
        kinematics) are Python warnings.
    """
    import warnings

    from kneerig.keywords import command_parser, namespace_from_keywords
    from recordings import import_cli
    from recordings.simvitro_import import import_from_arguments

    paths = [paths] if isinstance(paths, (str, os.PathLike)) else list(paths)
    parser = command_parser(import_cli.register, "import simvitro")
    args = namespace_from_keywords(parser, [*map(os.fspath, paths), "--out", os.fspath(out)],
                                   options, exclude=("out", "json"), what="import_simvitro")
    summary = import_from_arguments(args)
    for line in summary["warnings"]:
        warnings.warn(line, stacklevel=2)
    return Recording(out)


@declares(directories=("out_dir",))
def simulate_cohort(out_dir: str | os.PathLike[str], *, n: int, seed: int | None = None,
                    rate_hz: float | None = None, **options: Any) -> list[str]:
    """``kneerig simulate-cohort`` as a function: ``n`` specimens drawn around the paper's knee,
    one recording each, ``out_dir/seedS_specimen_NNN.mcap``, all or none (the command's library
    entry, :func:`recordings.cohort.simulate_cohort`).

    Parameters
    ----------
    out_dir : str or os.PathLike
        Created if missing; existing specimen files only with ``force=True``.
    n : int
        Number of specimens.
    seed : int, optional
        The cohort's seed (each recording's seed derives from it; default: the command's).
    rate_hz : float, optional
        Sampling rate (default: the command's).
    **options
        The command's other options by their names: ``noise``, ``block_s``, ``settle_s``,
        ``force``.

    Returns
    -------
    list of str
        The recordings written, in specimen order (``catalog(out_dir)`` describes them).

    Examples
    --------
    >>> import tempfile, kneerig
    >>> paths = kneerig.simulate_cohort(tempfile.mkdtemp(), n=2, seed=1, rate_hz=10, settle_s=1)
    >>> [p.rsplit("/", 1)[1] for p in paths]
    ['seed1_specimen_000.mcap', 'seed1_specimen_001.mcap']
    """
    from kneerig.keywords import command_parser, namespace_from_keywords
    from recordings import cohort_cli
    from recordings.cohort import simulate_cohort as _simulate_cohort

    # the command's options (defaults and bounds) by their names, then the command's library entry
    parser = command_parser(cohort_cli.register, "simulate-cohort")
    given = {"n": n, **({} if seed is None else {"seed": seed}),
             **({} if rate_hz is None else {"rate_hz": rate_hz}), **options}
    args = namespace_from_keywords(parser, ["--n", "1", "--out", os.fspath(out_dir)], given,
                                   exclude=("out",), what="simulate_cohort")
    return list(_simulate_cohort(args.out, n=args.n, seed=args.seed, rate_hz=args.rate_hz, noise=args.noise,
                                 block_s=args.block_s, settle_s=args.settle_s, force=args.force))


# --------------------------------------------------------------------------------------------
# studies: catalog, batch identification, study tables
# --------------------------------------------------------------------------------------------
def catalog(*paths: str | os.PathLike[str], sha256: bool = True, check: bool = False) -> pd.DataFrame:
    """The catalog of every ``*.mcap`` under ``paths`` as a DataFrame (``kneerig catalog``;
    columns :data:`recordings.catalog.COLUMNS`; summary and metadata records only unless
    ``check``)."""
    from recordings.catalog import catalog as _catalog
    from recordings.catalog import catalog_frame

    return catalog_frame(_catalog(paths, sha256=sha256, check=check))


@declares(inputs=("inputs",), directories=("out",))
def batch_identify(inputs: str | os.PathLike[str] | pd.DataFrame | list[str | os.PathLike[str] | pd.DataFrame],
                   out: str | os.PathLike[str], *, executor: str = "processes",
                   workers: int | None = None, scheduler: str | None = None,
                   progress: bool = False, force: bool = False, method: str | None = None,
                   **options: Any) -> dict[str, Any]:
    """``kneerig batch identify`` as a function: ``{"computed", "cached", "failed", "results"}``.

    ``inputs``: a path, a catalog DataFrame (:func:`catalog`: its ``path`` column), or a list
    of catalogs (files or DataFrames), directories and recordings, handed to
    :func:`reduction.batch.batch_identify`; ``method`` and ``**options`` as :func:`identify`;
    ``force`` replaces the result of another recording of the same name in ``out``.

    Examples
    --------
    >>> import tempfile, kneerig
    >>> out = tempfile.mkdtemp() + "/out"
    >>> report = kneerig.batch_identify(kneerig.catalog("recordings"), out, executor="serial")
    >>> report["computed"], report["failed"]
    (1, 0)
    >>> len(kneerig.study_recordings(out)) > 0
    True
    """
    from reduction.batch import batch_identify as _batch

    if isinstance(inputs, (list, tuple)):
        items = [i if hasattr(i, "columns") else os.fspath(i) for i in inputs]
    else:  # one path, or one catalog DataFrame (the batch resolves its path column)
        items = [inputs if hasattr(inputs, "columns") else os.fspath(inputs)]
    return _batch(items, out, options=_identify_options(method, options), executor=executor,
                  workers=workers, scheduler=scheduler, progress=progress, force=force).to_dict()


def study_recordings(directory: str | os.PathLike[str]) -> pd.DataFrame:
    """Every identified term of every recording of a batch directory (tidy DataFrame:
    ``stem, specimen, side, condition, flexion_deg, method, series, term, value``)."""
    from reduction.study import load_study

    return load_study(directory)[0]


def study_summary(directory: str | os.PathLike[str], *,
                  by: tuple[str, ...] | list[str] = ("series", "flexion")) -> pd.DataFrame:
    """Mean, SD and t-based 95% CI of every term per group, across specimens (``kneerig study``)."""
    from reduction.study import study_tables

    return study_tables(directory, by=by).summary


def study_paired(directory: str | os.PathLike[str], *, by: tuple[str, ...] | list[str] = ("series", "flexion"),
                 pair: tuple[str, str] = ("intact", "acl_cut")) -> pd.DataFrame:
    """Statistics of the per-specimen differences ``pair[0] - pair[1]`` of every term."""
    from reduction.study import study_tables

    return study_tables(directory, by=by, pair=pair).paired


# --------------------------------------------------------------------------------------------
# the model
# --------------------------------------------------------------------------------------------
KneeLike = Any
"""What the model functions take as ``knee``: a :class:`knee_model.knee.Knee`, an
:class:`IdentifyResult`, a JSON path, or None (the paper's knee)."""


@declares(inputs=("path",))
def load_knee(path: str | os.PathLike[str] | None = None) -> Knee:
    """A :class:`knee_model.knee.Knee` from JSON (``None``: the paper's knee); see
    :func:`knee_model.knee.load_knee`."""
    from knee_model.knee import load_knee as _load_knee

    return _load_knee(path)


def _as_knee(knee: KneeLike) -> Knee:
    from knee_model.knee import Knee

    if isinstance(knee, Knee):
        return knee
    if isinstance(knee, IdentifyResult):
        return knee.knee()
    return load_knee(knee)


def _covariance(knee: KneeLike) -> np.ndarray | None:
    """The K_knee covariance ``knee`` carries (an lsq identification, a knee file), or None."""
    from knee_model.draws import covariance_from_doc

    if isinstance(knee, IdentifyResult):
        return covariance_from_doc(knee.to_dict(), source="the identification")
    if isinstance(knee, (str, os.PathLike)):
        from kneerig.jsonio import load_json_file

        path = os.fspath(knee)
        return covariance_from_doc(load_json_file(path, what="knee"), source=path)
    return None


def predict(knee: KneeLike, f: Any, *, slack_mm: float | None = None) -> Predictions:
    """The model's response to load increment(s) ``f`` (``(6,)`` or ``(n, 6)``, N and N mm).

    ``knee`` is a Knee, an :class:`IdentifyResult`, a JSON path, or ``None`` (the paper's knee).
    Returns :class:`knee_model.predict.Predictions` (``q`` in mm, rad; ``.case(i)`` in mm, deg).

    Examples
    --------
    >>> import kneerig
    >>> p = kneerig.predict(None, [55, 0, 0, 0, 0, 0])
    >>> round(p.case(0)["ux_mm"], 3), round(p.case(0)["graft_force_N"], 1)
    (2.036, 36.7)
    """
    from knee_model.predict import predict as _predict

    return _predict(_as_knee(knee), f, slack_mm=slack_mm)


def cases(knee: KneeLike = None) -> list[Case]:
    """The five Table 1 cases for ``knee`` (as :func:`predict`); see :func:`knee_model.cases.table1_cases`."""
    from knee_model.cases import table1_cases

    return table1_cases(_as_knee(knee))


def table1(knee: KneeLike = None, *, draws: int = 0, seed: int | None = None) -> pd.DataFrame:
    """Table 1 as a DataFrame: one row per case (index ``case`` 1..5), columns ``name``, the
    motion ``ux_mm .. thz_deg``, ``graft_force_N`` and ``contact_force_1_N`` ..; with
    ``draws > 0`` also ``X_sd``, ``X_p2_5``, ``X_p97_5`` of each over Monte Carlo draws of
    K_knee from the knee's covariance (an lsq :class:`IdentifyResult` or a knee file with
    ``K_knee_cov``); see :func:`knee_model.tables.table1_frame`.

    Examples
    --------
    >>> import kneerig
    >>> t = kneerig.table1()
    >>> t.loc[1, "name"], round(float(t.loc[1, "ux_mm"]), 3), round(float(t.loc[1, "graft_force_N"]), 1)
    ('intact', 2.036, 36.7)
    >>> res = kneerig.identify("recordings/loch1992_reference.mcap", method="lsq")
    >>> spread = kneerig.table1(res, draws=200, seed=1)
    >>> bool((spread["ux_mm_sd"] > 0).all()), "graft_force_N_p97_5" in spread
    (True, True)
    """
    from knee_model.tables import table1_frame

    cov = _covariance(knee) if draws else None
    return table1_frame(_as_knee(knee), cov=cov, draws=draws, seed=seed)


def sweep(knee: KneeLike, parameter: str, values: Any, f: Any, *,
          slack_mm: float | None = None) -> pd.DataFrame:
    """A one-parameter sweep as a DataFrame; see :func:`knee_model.sweep.sweep`."""
    from knee_model.sweep import sweep as _sweep

    return _sweep(_as_knee(knee), parameter, values, f, slack_mm=slack_mm)


def generalized_force(**kwargs: Any) -> np.ndarray:
    """eq 6: a force at a tibial point plus a moment -> f at the tibial origin; see
    :func:`knee_model.predict.generalized_force`."""
    from knee_model.predict import generalized_force as _generalized_force

    return _generalized_force(**kwargs)


__all__ = ["Recording", "Hold", "open_recording", "IdentifyResult", "LaxityIdentifyResult", "identify",
           "calibrate_isl", "load_knee", "predict", "cases", "table1", "sweep", "generalized_force",
           "simulate", "simulate_cohort", "import_simvitro"]
__all__ += ["catalog", "batch_identify", "study_recordings", "study_summary", "study_paired"]
