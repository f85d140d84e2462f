"""Rerun output shared by the stages: open a stream, columnar scalars, text logs, blueprints.

Foundation level: imports no stage, and imports ``rerun`` only inside functions (``import
rerun`` is slow), so modules that import this one stay light.

Outputs (:class:`Target`)
    ``save``: an ``.rrd`` file written through :mod:`kneerig.outputs` (a temp file in the same
    directory, moved into place only when logging finished; a failure leaves nothing behind);
    ``spawn``: a native viewer bound to 127.0.0.1 (:mod:`kneerig.viewer`; refused in one line
    without a display); ``serve``: a gRPC server bound to 127.0.0.1 only (rerun's own default
    would listen on all interfaces), until Ctrl-C (exit 130).

Arrays
------
``times_s``: ``(n,)`` float seconds on a duration timeline (e.g. seconds from session start).
``values``: ``(n,)`` or ``(n, k)``: one or ``k`` scalar series logged on one entity; the
series are named with ``names`` (which carry their units, e.g. ``"ux (mm)"``).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from kneerig.errors import BadInputError

if TYPE_CHECKING:  # numpy is imported inside the functions: `kneerig --help` stays light
    import numpy as np

APPLICATION_ID = "kneerig"
SLICE_ROWS = 10_000
"""Rows per ``send_columns`` call (columnar logging in slices of about 10k rows)."""
from kneerig.viewer import SERVE_BIND_IP  # noqa: E402 (the one definition: kneerig.viewer)
RUST_LOG_DEFAULT = "off"
"""rerun's log level unless ``RUST_LOG`` is set: kneerig reports rerun's failures in one line."""
DEFAULT_SERVE_PORT = 9876

GREY = (150, 150, 150, 255)
RED = (220, 30, 30, 255)


@dataclass(frozen=True)
class Target:
    """Where a recording stream goes: ``mode`` is ``"save"``, ``"spawn"`` or ``"serve"``."""

    mode: str
    path: str | None = None
    port: int = DEFAULT_SERVE_PORT

    def __post_init__(self) -> None:
        if self.mode not in ("save", "spawn", "serve"):
            raise BadInputError(f"unknown rerun output {self.mode!r}")
        if self.mode == "save" and not self.path:
            raise BadInputError("--save needs a path")


def add_output_options(parser: argparse.ArgumentParser, *, required: bool = True) -> None:
    """Add ``--save OUT.rrd | --spawn | --serve`` (one of them) and ``--port`` to ``parser``."""
    group = parser.add_mutually_exclusive_group(required=required)
    from kneerig.argtypes import output_path

    output_path(group, "--save", metavar="OUT.rrd", help="write a rerun recording (.rrd)")
    group.add_argument("--spawn", action="store_true", help="open a rerun viewer and stream to it")
    group.add_argument("--serve", action="store_true",
                       help=f"serve over gRPC on {SERVE_BIND_IP} (local connections only) "
                            "until Ctrl-C")
    from kneerig.argtypes import bounded_int

    parser.add_argument("--port", type=bounded_int(0, 65535), default=DEFAULT_SERVE_PORT,
                        help=f"port for --serve (default {DEFAULT_SERVE_PORT})")


def check_serve_address(bind: str, port: int, *, port_option: str = "--port",
                        bind_option: str = "--bind") -> None:
    """Refuse (one line, :class:`BadInputError`) a server address that cannot be bound now: a
    port in use, a port this user may not bind, an address that is not this machine's. Checked
    before anything is written (rerun's own error is a traceback from its server thread)."""
    import errno
    import socket

    if port == 0:
        raise BadInputError(f"{port_option} 0: give the port to serve on (a viewer has to be told "
                            "it; port 0 would be one the system picks and nobody knows)")
    family = socket.AF_INET6 if ":" in bind else socket.AF_INET
    try:
        with socket.socket(family, socket.SOCK_STREAM) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            probe.bind((bind, port))
    except OSError as error:
        if error.errno == errno.EADDRINUSE:
            raise BadInputError(f"{port_option} {port}: the port is in use on {bind} (another "
                                f"viewer or server?); choose another {port_option}") from None
        if error.errno == errno.EADDRNOTAVAIL:
            raise BadInputError(f"{bind_option} {bind}: not an address of this machine") from None
        if error.errno == errno.EACCES:
            raise BadInputError(f"{port_option} {port}: not allowed for this user (ports below "
                                "1024 need privileges)") from None
        raise BadInputError(f"{port_option} {port} on {bind}: cannot serve "
                            f"({error.strerror or error})") from None


def serve_uri(bind: str, port: int) -> str:
    """The address a viewer connects to (``rerun --connect URI``); IPv6 in brackets."""
    host = f"[{bind}]" if ":" in bind else bind
    return f"rerun+http://{host}:{port}/proxy"


def grpc_server_sink(bind: str, port: int, *, port_option: str = "--port") -> Any:
    """rerun's gRPC server sink on ``bind``:``port``, or one line naming the port."""
    import rerun as rr

    check_serve_address(bind, port, port_option=port_option)
    try:
        return rr.GrpcServerSink(bind_ip=bind, port=port)
    except (RuntimeError, OSError) as error:
        raise BadInputError(f"{port_option} {port} on {bind}: cannot serve "
                            f"({' '.join(str(error).split())[:160]})") from None


def target_from_args(args: argparse.Namespace) -> Target:
    """The :class:`Target` chosen by :func:`add_output_options`' options."""
    if getattr(args, "save", None):
        return Target("save", path=args.save)
    if getattr(args, "spawn", False):
        from kneerig.viewer import check_can_spawn

        check_can_spawn()  # no display or no viewer executable: one line, before any work
        quiet_rerun_log()
        return Target("spawn")
    if getattr(args, "serve", False):
        port = int(getattr(args, "port", DEFAULT_SERVE_PORT))
        if not 0 <= port <= 65535:
            raise BadInputError(f"--port {port} is not a TCP port (0..65535)")
        check_serve_address(SERVE_BIND_IP, port)
        quiet_rerun_log()
        return Target("serve", port=port)
    raise BadInputError("choose one of --save OUT.rrd, --spawn, --serve")


FLUSH_TIMEOUT_S = 120.0
"""Longest wait for rerun's file sink to take the logged data (a dead sink never hangs us)."""


def _save_failure(where: str, path: str, why: str) -> BadInputError:
    from kneerig.outputs import OutputError

    return OutputError(f"{where} {path}: cannot write ({why}); nothing was replaced")


def _sink_failed(directory: str) -> str:
    from kneerig.outputs import MIN_FREE_BYTES, free_bytes

    free = free_bytes(directory)
    if free is not None and free < MIN_FREE_BYTES:
        return "no space left on device"
    return "rerun's file sink stopped"


def quiet_rerun_log() -> None:
    """Silence the rerun SDK's own log lines (a lost viewer is reported by kneerig in one line).

    Read by the SDK when ``rerun`` is first imported, so this must run before that; an explicit
    ``RUST_LOG`` is kept.
    """
    os.environ.setdefault("RUST_LOG", RUST_LOG_DEFAULT)


@contextlib.contextmanager
def open_stream(
    target: Target | str,
    *,
    blueprint: Any = None,
    recording_id: str | None = None,
    application_id: str = APPLICATION_ID,
    serve_forever: bool = True,
    name: str | None = None,
) -> Iterator[Any]:
    """A ``rerun.RecordingStream`` (not the global one) sending to ``target``.

    Parameters
    ----------
    target : Target or str
        A :class:`Target`, or a path (shorthand for ``Target("save", path)``).
    blueprint : rerun.blueprint.Blueprint or container, optional
        Embedded as the default blueprint (the layout a first-time viewer sees).
    recording_id : str, optional
        Fixed recording id (default: a random one).
    serve_forever : bool
        For ``serve``: after the body, keep the server up until Ctrl-C.
    name : str, optional
        The recording's name in the viewer's source list (:func:`name_recording`; default:
        the application id).

    Notes
    -----
    ``save`` to a temporary file staged by a command's :class:`kneerig.outputs.OutputTransaction`
    writes that file (the command commits it); to any other path it stages its own (replacing
    an existing file, as the API always did) and commits it when the body completes. The
    stream is flushed with a timeout (:data:`FLUSH_TIMEOUT_S`); a sink that failed (disk full,
    unwritable) raises :class:`kneerig.outputs.OutputError` and nothing is replaced.
    The ``log_time`` timeline is disabled so files depend only on the data.
    """
    import rerun as rr

    if isinstance(target, (str, os.PathLike)):
        target = Target("save", path=os.fspath(target))
    tmp, tx, where, shown = _stage(target)
    viewer = None
    if target.mode == "spawn":  # refuses (no display, no executable) before anything starts
        from kneerig.viewer import spawn_viewer

        viewer = spawn_viewer()
    try:
        rec = rr.RecordingStream(application_id, recording_id=recording_id, send_properties=False)
        rec.set_log_time_enabled(False)
        if name is None:  # (a saved file's own name may be a staged temporary one)
            name = application_id
        ok = False
        try:
            _attach(rec, target, blueprint=blueprint, tmp=tmp, viewer=viewer, where=where,
                    shown=shown)
            name_recording(rec, name)  # after the sink: the viewer lists it by this name
            try:
                yield rec
                _flush(rec, target, tmp=tmp, viewer=viewer, where=where, shown=shown)
            finally:
                if viewer is not None:
                    viewer.stop_watchdog()
            ok = True
            if target.mode == "serve" and serve_forever:
                while True:  # until Ctrl-C: KeyboardInterrupt ends the command (exit 130)
                    time.sleep(0.5)
        finally:
            try:
                if viewer is not None:
                    viewer.disconnect(rec, sent=ok)  # bounded: a lost viewer cannot hang the command
                else:
                    rec.disconnect()
            finally:
                if target.mode == "save" and ok:
                    why = _saved_file_problem(tmp)  # type: ignore[arg-type]
                    if why is not None:
                        ok = False
                        if tx is not None:
                            tx.close()
                        raise _save_failure(where, shown, why)
                if tx is not None:
                    if ok:
                        tx.commit()
                    else:
                        tx.close()
    except KeyboardInterrupt:
        # the watchdog's interrupt (a viewer that exited) can land anywhere from
        # start_watchdog() to the disconnect: the body, a finally block
        if viewer is not None and viewer.closed_early:
            raise viewer.closed_error() from None
        raise


def _stage(target: Target) -> tuple[str | None, Any, str, str]:
    """Where ``save`` writes: the temporary file a command's transaction staged for this path,
    or one of its own (``(tmp, transaction, where, shown)``; no file for the other modes)."""
    from kneerig import outputs

    where, shown = "rerun output", str(target.path)
    if target.mode != "save":
        return None, None, where, shown
    staged = outputs.staged_target(target.path)  # type: ignore[arg-type]
    if staged is not None:
        return os.path.abspath(target.path), None, *staged  # type: ignore[arg-type]
    tx = outputs.OutputTransaction(force=True)
    try:
        return tx.path(where, target.path), tx, where, shown  # type: ignore[arg-type]
    except BaseException:
        tx.close()
        raise


def _attach(rec: Any, target: Target, *, blueprint: Any, tmp: str | None, viewer: Any,
            where: str, shown: str) -> None:
    """Give ``rec`` its sink: the file, the spawned viewer, or a server on 127.0.0.1."""
    if target.mode == "save":
        try:
            rec.save(tmp, default_blueprint=blueprint)
        except RuntimeError as error:  # e.g. "Failed to encode LogMsg: ... No space left"
            raise _save_failure(where, shown, _sink_failed(os.path.dirname(tmp))
                                if "space" not in str(error) else "no space left on device"
                                ) from None
    elif target.mode == "spawn":
        # not rec.spawn(): its viewer listens on 0.0.0.0 and its flush can hang (kneerig.viewer)
        viewer.connect(rec, blueprint=blueprint)
        # the note before the watchdog: its interrupt (a viewer that died) landing between
        # print's two writes ran the note and the error into one line (seen under load)
        print(f"streaming to a rerun viewer on {viewer.url} ({SERVE_BIND_IP} only)", file=sys.stderr)
        viewer.start_watchdog()
    else:
        sink = grpc_server_sink(SERVE_BIND_IP, target.port)
        rec.set_sinks(sink, default_blueprint=blueprint)
        print(f"serving on {sink.uri} (127.0.0.1 only); connect with `rerun --connect "
              f"{sink.uri}`; Ctrl-C to stop", file=sys.stderr)


def _flush(rec: Any, target: Target, *, tmp: str | None, viewer: Any, where: str,
           shown: str) -> None:
    """Send what the body logged; a file sink that failed is an :class:`OutputError`."""
    if target.mode == "save":
        try:
            rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
        except RuntimeError:  # "File-writer thread shut down prematurely", or the timeout
            raise _save_failure(where, shown, _sink_failed(os.path.dirname(tmp))) from None
    elif viewer is not None:
        viewer.flush(rec)  # in short slices: Ctrl-C and a closed viewer are noticed
    else:
        rec.flush()


def _saved_file_problem(tmp: str) -> str | None:
    """Why the file written to ``tmp`` cannot be kept, if it cannot: the footer is written at
    disconnect, and a failing sink only logs, so a full disk after it may cut the file short."""
    why = _sink_failed(os.path.dirname(tmp))
    try:
        size = os.path.getsize(tmp)
    except OSError:
        size, why = 0, "the temporary file vanished"
    if why == "no space left on device" or not size:
        return why
    return None


# --------------------------------------------------------------------------------------------
# logging helpers
# --------------------------------------------------------------------------------------------
def name_recording(rec: Any, name: str) -> None:
    """Give ``rec`` the name the viewer lists it under (rerun's recording property ``name``;
    without it every kneerig recording is listed as "<unknown>")."""
    rec.send_recording_name(str(name))


def recording_label(path: Any) -> str:
    """The file name of a recording ``path`` (what a view's name says it shows)."""
    return os.path.basename(os.fspath(path))


def series_style(rec: Any, entity_path: str, *, names: Sequence[str],
                 colors: Sequence[Sequence[int]] | None = None, points: bool = False) -> None:
    """Static series names (with units) and colours of a scalar entity (lines or points)."""
    import rerun as rr

    kwargs: dict[str, Any] = {"names": list(names)}
    if colors is not None:
        kwargs["colors"] = [list(c) for c in colors]
    rec.log(entity_path, rr.SeriesPoints(**kwargs) if points else rr.SeriesLines(**kwargs),
            static=True)


def send_scalars(
    rec: Any,
    entity_path: str,
    times_s: np.ndarray,
    values: np.ndarray,
    *,
    names: Sequence[str] | None = None,
    colors: Sequence[Sequence[int]] | None = None,
    timeline: str = "time",
    slice_rows: int = SLICE_ROWS,
    points: bool = False,
    style: bool = True,
    time_columns: Sequence[Any] | None = None,
) -> None:
    """Columnar scalar logging: ``values`` ``(n,)`` or ``(n, k)`` at ``times_s`` ``(n,)``.

    Sent with ``rec.send_columns`` in slices of ``slice_rows`` rows (never one ``log`` per
    sample). ``names`` (``k`` of them, units included) are logged once as static series style
    unless ``style`` is False (e.g. for later slices of a streamed series). ``time_columns``:
    :func:`time_columns` of these ``times_s``, ``timeline`` and ``slice_rows``, made once for
    several entities logged at the same times (the same columns; building one costs about as
    much as sending a small slice).
    """
    import numpy as np
    import rerun as rr

    t = np.asarray(times_s, dtype=np.float64).reshape(-1)
    v = np.asarray(values, dtype=np.float64)
    if v.shape[0] != t.shape[0]:
        raise ValueError(f"{entity_path}: {v.shape[0]} values for {t.shape[0]} times")
    if v.ndim == 2 and v.shape[1] == 1:
        v = v[:, 0]
    if style and names is not None:
        series_style(rec, entity_path, names=names, colors=colors, points=points)
    step = max(1, int(slice_rows))
    starts = range(0, t.shape[0], step)
    if time_columns is None:  # (the parameter hides the module's function of that name)
        time_columns = _slice_time_columns(t, timeline, step)
    elif len(time_columns) != len(starts):
        raise ValueError(f"{entity_path}: {len(time_columns)} time columns for "
                         f"{len(starts)} slices")
    for start, index in zip(starts, time_columns):
        rec.send_columns(
            entity_path,
            indexes=[index],
            columns=rr.Scalars.columns(scalars=v[start:start + step]),
        )


def time_columns(times_s: np.ndarray, *, timeline: str = "time",
                 slice_rows: int = SLICE_ROWS) -> list[Any]:
    """The ``rr.TimeColumn`` of each slice :func:`send_scalars` sends ``times_s`` (s) in."""
    import numpy as np

    return _slice_time_columns(np.asarray(times_s, dtype=np.float64).reshape(-1), timeline,
                               max(1, int(slice_rows)))


def _slice_time_columns(t: np.ndarray, timeline: str, step: int) -> list[Any]:
    """One ``rr.TimeColumn`` per ``step`` rows of ``t`` (s, float64, flat)."""
    import rerun as rr

    return [rr.TimeColumn(timeline, duration=t[start:start + step])
            for start in range(0, t.shape[0], step)]


def send_sequence_scalars(rec: Any, entity_path: str, steps: np.ndarray, values: np.ndarray, *,
                          timeline: str, names: Sequence[str] | None = None,
                          points: bool = False) -> None:
    """Like :func:`send_scalars` on an integer sequence timeline (one row per step);
    ``points``: drawn as unjoined points (discrete cases), not lines."""
    import numpy as np
    import rerun as rr

    s = np.asarray(steps, dtype=np.int64).reshape(-1)
    v = np.asarray(values, dtype=np.float64)
    if names is not None:
        series_style(rec, entity_path, names=names, points=points)
    for start in range(0, s.shape[0], SLICE_ROWS):
        stop = start + SLICE_ROWS
        rec.send_columns(entity_path, indexes=[rr.TimeColumn(timeline, sequence=s[start:stop])],
                         columns=rr.Scalars.columns(scalars=v[start:stop]))


def send_text_log(rec: Any, entity_path: str, times_s: np.ndarray, texts: Sequence[str], *,
                  levels: Sequence[str] | None = None, timeline: str = "time",
                  sequence: bool = False) -> None:
    """Text-log rows ``texts`` at ``times_s`` (seconds, or integer steps if ``sequence``)."""
    import numpy as np
    import rerun as rr

    if len(texts) == 0:
        return
    t = np.asarray(times_s)
    index = (rr.TimeColumn(timeline, sequence=t.astype(np.int64)) if sequence
             else rr.TimeColumn(timeline, duration=t.astype(np.float64)))
    kwargs: dict[str, Any] = {"text": list(texts)}
    if levels is not None:
        kwargs["level"] = list(levels)
    rec.send_columns(entity_path, indexes=[index], columns=rr.TextLog.columns(**kwargs))


def lerp_colors(values: np.ndarray, *, vmax: float, low: Sequence[int] = GREY,
                high: Sequence[int] = RED) -> np.ndarray:
    """Linear colormap ``low`` (at 0) to ``high`` (at ``vmax``), ``(n,)`` -> ``(n, 4)`` uint8.

    Values are clipped to ``[0, vmax]``; ``vmax <= 0`` maps everything to ``low``.
    """
    import numpy as np
    v = np.asarray(values, dtype=float).reshape(-1)
    frac = np.zeros_like(v) if vmax <= 0 else np.clip(v / vmax, 0.0, 1.0)
    lo = np.asarray(low, dtype=float)
    hi = np.asarray(high, dtype=float)
    return np.rint(lo + frac[:, None] * (hi - lo)).astype(np.uint8)


# --------------------------------------------------------------------------------------------
# blueprints
# --------------------------------------------------------------------------------------------
def whole_range_axis() -> Any:
    """A time axis that spans the whole recording (``rrb.TimeAxis`` with both ends infinite):
    a plot opens on the whole session, not on a window at its end."""
    import rerun.blueprint as rrb

    return rrb.TimeAxis(view_range=rrb.TimeRange(start=rrb.TimeRangeBoundary.infinite(),
                                                 end=rrb.TimeRangeBoundary.infinite()))


def series_view(origin: str, name: str, *, axis_x: Any = None, **kwargs: Any) -> Any:
    """A ``TimeSeriesView`` of ``origin`` that opens on the whole recording
    (:func:`whole_range_axis`, unless ``axis_x`` is given)."""
    import rerun.blueprint as rrb

    return rrb.TimeSeriesView(origin=origin, name=name,
                              axis_x=whole_range_axis() if axis_x is None else axis_x, **kwargs)


def scene_blueprint(*, scene_origin: str, plot_origins: Sequence[tuple[str, str]],
                    log_origin: str | None = None, extra: Sequence[Any] = (),
                    timeline: str | None = None, time_axis: Any = None) -> Any:
    """3D scene on the left; time series (one view per ``(origin, name)``; ``time_axis``: their
    ``rrb.TimeAxis``, default the whole recording) and the log on the right."""
    import rerun.blueprint as rrb

    right: list[Any] = [series_view(o, n, axis_x=time_axis) for o, n in plot_origins]
    right.extend(extra)
    if log_origin is not None:
        right.append(rrb.TextLogView(origin=log_origin, name="events"))
    panel = rrb.Horizontal(
        rrb.Spatial3DView(origin=scene_origin, name="3D scene"),
        rrb.Vertical(*right),
        column_shares=[3, 2],
    )
    parts: list[Any] = [panel]
    if timeline is not None:
        parts.append(rrb.TimePanel(timeline=timeline))
    return rrb.Blueprint(*parts, collapse_panels=False)


__all__ = [
    "APPLICATION_ID",
    "SLICE_ROWS",
    "SERVE_BIND_IP",
    "Target",
    "add_output_options",
    "target_from_args",
    "open_stream",
    "series_style",
    "send_scalars",
    "send_sequence_scalars",
    "send_text_log",
    "time_columns",
    "lerp_colors",
    "scene_blueprint",
    "series_view",
    "whole_range_axis",
    "name_recording",
    "recording_label",
]
