"""simVITRO / Open Knee(s) trials (TDMS + State.cfg/Setup.cfg) -> a validated trial record.

A trial folder holds ``Data/<trial>_main_processed.tdms`` and ``Configuration/Project.sVprj`` (a
zip holding ``State.cfg`` and ``Setup.cfg``); a bare TDMS file needs an explicit ``State.cfg``
(or ``.sVprj``). TDMS groups/channels read (each channel's ``unit_string`` is checked):

============================  ==========================================================  =====
group                         channels                                                    unit
============================  ==========================================================  =====
``State.Knee JCS``            Knee JCS Medial / Posterior / Superior                      mm
                              Knee JCS Flexion / Valgus / Internal Rotation               deg
``State.JCS Load``            JCS Load Lateral Drawer / Anterior Drawer / Distraction     N
                              JCS Load Extension / Varus / External Rotation Torque       N m
``Kinetics.JCS.Desired``      the ``State.JCS Load`` names (commanded; optional group)
``Kinematics.JCS.Actual``     Flexion Angle (taken as written: the trial's flexion)       deg
``Timing.Control Loop         Actual dt (time = running sum)                              ms
Actual dt``
============================  ==========================================================  =====

``State.cfg`` ``[Knee JCS] Position Offset (m,rad)`` is added back: absolute = relative +
offset (m -> mm; the TDMS degrees -> rad). ``Setup.cfg`` ``RecordSpecimenInfo.Specimen_Side``
gives the side.

Arrays (``n`` samples)
----------------------
``time_s`` ``(n,)``; ``jcs`` ``(n, 6)`` absolute joint coordinates in :data:`kneerig.jcs.JCS_NAMES`
order (mm, rad); ``loads`` ``(n, 6)`` the raw load channels in :data:`LOAD_CHANNELS` order
(N, N mm, channel senses); ``q_gen`` / ``f_gen`` ``(n, 6)`` the generalized coordinates and
forces in ``JCS_NAMES`` order and senses after the sign convention (:data:`DEFAULT_CONVENTION`):
by default ``f_gen = -loads`` (a Lateral Drawer load is a negative medial force, and so on),
``q_gen = jcs``. :data:`LAXITY_DOFS` are the five force-controlled ones.
"""

from __future__ import annotations

import configparser
import copy
import hashlib
import io
import json
import math
import os
import re
import struct
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from kneerig.conventions import RAD_PER_DEG, to_deg
from kneerig.errors import BadFileError, BadInputError, OptionError
from kneerig.jcs import JCS_NAMES, SIDES, pose_from_jcs


class SimVitroError(BadFileError):
    """A simVITRO trial (TDMS, State.cfg, Setup.cfg, project zip, convention) is unusable."""


GROUP_KINEMATICS = "State.Knee JCS"
GROUP_LOADS = "State.JCS Load"
GROUP_DESIRED = "Kinetics.JCS.Desired"
GROUP_FLEXION = "Kinematics.JCS.Actual"
GROUP_TIMING = "Timing.Control Loop Actual dt"
CHANNEL_FLEXION = "Flexion Angle"
CHANNEL_DT = "Actual dt"

KINEMATIC_CHANNELS: tuple[str, ...] = (
    "Knee JCS Medial", "Knee JCS Posterior", "Knee JCS Superior",
    "Knee JCS Flexion", "Knee JCS Valgus", "Knee JCS Internal Rotation")
KINEMATIC_UNITS: tuple[str, ...] = ("mm", "mm", "mm", "deg", "deg", "deg")
LOAD_CHANNELS: tuple[str, ...] = (
    "JCS Load Lateral Drawer", "JCS Load Anterior Drawer", "JCS Load Distraction",
    "JCS Load Extension Torque", "JCS Load Varus Torque", "JCS Load External Rotation Torque")
LOAD_UNITS: tuple[str, ...] = ("N", "N", "N", "Nm", "Nm", "Nm")

LAXITY_DOFS: tuple[str, ...] = ("medial", "posterior", "superior", "valgus", "internal_rotation")
"""The five force-controlled degrees of freedom (flexion is position-controlled)."""

CONVENTION_FORMAT = "kneerig.simvitro_convention.v1"
DEFAULT_CONVENTION: dict[str, Any] = {
    "format": CONVENTION_FORMAT,
    "doc": ("generalized coordinate/force -> [simVITRO channel, sign]; value = sign * channel. "
            "Coordinates are positive as the JCS channel names read (tibia relative to femur); "
            "loads are the force/moment on the tibia, so the generalized force in the sense of "
            "each coordinate is minus the oppositely named load channel."),
    "coordinates": {
        "medial": ["Knee JCS Medial", 1], "posterior": ["Knee JCS Posterior", 1],
        "superior": ["Knee JCS Superior", 1], "flexion": ["Knee JCS Flexion", 1],
        "valgus": ["Knee JCS Valgus", 1], "internal_rotation": ["Knee JCS Internal Rotation", 1]},
    "loads": {
        "medial": ["JCS Load Lateral Drawer", -1], "posterior": ["JCS Load Anterior Drawer", -1],
        "superior": ["JCS Load Distraction", -1], "flexion": ["JCS Load Extension Torque", -1],
        "valgus": ["JCS Load Varus Torque", -1],
        "internal_rotation": ["JCS Load External Rotation Torque", -1]},
}
"""The sign convention (override with a JSON file of the same layout, ``--convention FILE``)."""

DEFAULT_MIN_HOLD_S = 0.5
DEFAULT_LAG_WARN_MS = 10.0
DEFAULT_MAX_LAG_MS = 200.0
DECIMATE_TO_S = 0.005  # the lag estimate works on the 50 ms-smoothed signals at >= 5 ms spacing
DEFAULT_END_WINDOW_S = 0.5
MAX_DT_MS = 3_600_000.0
"""Largest ``Actual dt`` accepted (one hour): a larger step is not a control loop's."""
MAX_TRIAL_MS = 30 * 86_400_000.0
"""Longest trial accepted (30 days of ``Actual dt``): the recording's int64 nanosecond clock
holds centuries, so many such trials still fit; a longer sum is not a session's."""
GAP_WARN_FACTOR = 100.0
"""A step of ``Actual dt`` this many times its median (and above 1 s) is a gap: warned about."""
MAX_ABS_TRANSLATION_MM = 1e4
MAX_ABS_ROTATION_RAD = 1e4 * RAD_PER_DEG
MAX_ABS_FORCE_N = 1e6
MAX_ABS_MOMENT_NMM = 1e9
"""Bounds on every absolute joint coordinate (offset applied) and load (10 m, 10^4 deg, 1 MN,
1 MN m): beyond them a channel is not a knee's motion or load (a wrong scale, garbage), and
its squares would overflow the fits."""
M_TO_MM = 1000.0
NM_TO_NMM = 1000.0
MS_TO_S = 1e-3

_UNIT_ALIASES = {
    "mm": {"mm", "millimeter", "millimeters", "millimetre", "millimetres"},
    "deg": {"deg", "degree", "degrees", "°"},
    "N": {"n", "newton", "newtons"},
    "Nm": {"nm", "n·m", "n*m", "n-m", "n.m", "newtonmeter", "newtonmeters", "newtonmetre"},
    "ms": {"ms", "msec", "millisecond", "milliseconds"},
}


# --------------------------------------------------------------------------------------------
# convention
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Convention:
    """Validated sign convention: for each of :data:`JCS_NAMES`, a channel index and sign."""

    coordinate_channels: tuple[int, ...]
    coordinate_signs: tuple[float, ...]
    load_channels: tuple[int, ...]
    load_signs: tuple[float, ...]
    document: dict[str, Any]

    @classmethod
    def from_dict(cls, d: Any, *, source: str = "convention") -> "Convention":
        if not isinstance(d, dict):
            raise SimVitroError(f"{source}: a convention must be a JSON object")
        if d.get("format", CONVENTION_FORMAT) != CONVENTION_FORMAT:
            raise SimVitroError(f"{source}: format {d.get('format')!r}, expected {CONVENTION_FORMAT!r}")
        out: dict[str, tuple[tuple[int, ...], tuple[float, ...]]] = {}
        for key, channels in (("coordinates", KINEMATIC_CHANNELS), ("loads", LOAD_CHANNELS)):
            table = d.get(key)
            if not isinstance(table, dict) or set(table) != set(JCS_NAMES):
                raise SimVitroError(f"{source}: {key!r} must map each of {', '.join(JCS_NAMES)}")
            idx, signs = [], []
            for name in JCS_NAMES:
                entry = table[name]
                if (not isinstance(entry, (list, tuple)) or len(entry) != 2
                        or entry[0] not in channels or entry[1] not in (1, -1)):
                    raise SimVitroError(f"{source}: {key}.{name} must be [one of the {key} channels, "
                                        f"1 or -1], got {entry!r}")
                idx.append(channels.index(entry[0]))
                signs.append(float(entry[1]))
            if len(set(idx)) != 6:
                raise SimVitroError(f"{source}: {key} uses a channel twice")
            out[key] = (tuple(idx), tuple(signs))
        return cls(coordinate_channels=out["coordinates"][0], coordinate_signs=out["coordinates"][1],
                   load_channels=out["loads"][0], load_signs=out["loads"][1],
                   document=copy.deepcopy(d))

    def coordinates(self, jcs_channels: np.ndarray) -> np.ndarray:
        """Channel-order kinematics ``(n, 6)`` -> generalized coordinates ``(n, 6)``.

        The identity (the default) returns ``jcs_channels`` itself (read-only use)."""
        return _signed_columns(jcs_channels, self.coordinate_channels, self.coordinate_signs)

    def forces(self, load_channels: np.ndarray) -> np.ndarray:
        """Channel-order loads ``(n, 6)`` -> generalized forces ``(n, 6)``."""
        return _signed_columns(load_channels, self.load_channels, self.load_signs)


def _signed_columns(x: np.ndarray, idx: tuple[int, ...], signs: tuple[float, ...]) -> np.ndarray:
    """``sign[k] * x[:, idx[k]]``, without a copy for the identity and one pass for a negation."""
    if idx == tuple(range(6)):
        if all(s == 1.0 for s in signs):
            return x
        if all(s == -1.0 for s in signs):
            return np.negative(x)
    return np.take(x, idx, axis=1) * np.array(signs)


def load_convention(path: str | Path | None) -> Convention:
    """The default convention (``path`` None) or a JSON file of :data:`DEFAULT_CONVENTION`'s layout."""
    if path is None:
        return Convention.from_dict(DEFAULT_CONVENTION, source="default convention")
    p = Path(path)
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SimVitroError(f"convention file {str(p)!r} does not exist") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise SimVitroError(f"convention file {str(p)!r} is not readable JSON: {error}") from None
    except RecursionError:  # json's decoder recurses once per nesting level
        raise SimVitroError(f"convention file {str(p)!r} is not readable JSON: nested too deeply") from None
    return Convention.from_dict(doc, source=str(p))


# --------------------------------------------------------------------------------------------
# records
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Hold:
    """One load hold: samples ``[i0, i1)``; the end-of-hold window is ``[window_i0, i1)``."""

    index: int
    i0: int
    i1: int
    window_i0: int
    start_s: float
    end_s: float
    source: str  # "commanded" | "measured"

    def __post_init__(self) -> None:
        if not (0 <= self.i0 <= self.window_i0 < self.i1):
            raise ValueError(f"hold {self.index}: bad sample range {self.i0}, {self.window_i0}, {self.i1}")
        if self.source not in ("commanded", "measured"):
            raise ValueError(f"hold source must be 'commanded' or 'measured', got {self.source!r}")


@dataclass(frozen=True, slots=True)
class SimVitroTrial:
    """One imported simVITRO trial (internal units N, mm, rad, s; see the module docstring).

    Attributes
    ----------
    name : str
    side : {"right", "left"}
    time_s : numpy.ndarray, shape (n,)
    jcs : numpy.ndarray, shape (n, 6)
        Absolute joint coordinates (relative channels + Position Offset), channel order.
    jcs_relative : numpy.ndarray, shape (n, 6)
        (property) As in the TDMS, converted to mm, rad: ``jcs - offset``.
    offset : numpy.ndarray, shape (6,)
        The Position Offset in mm, rad (``offset_m_rad`` as written).
    loads : numpy.ndarray, shape (n, 6)
        Measured load channels, N and N mm, channel senses.
    commanded : numpy.ndarray or None, shape (n, 6)
        Commanded load channels (``Kinetics.JCS.Desired``), N and N mm, or None.
    q_gen, f_gen : numpy.ndarray, shape (n, 6)
        Generalized coordinates and forces (convention applied), :data:`JCS_NAMES` order.
    f_gen_commanded : numpy.ndarray or None, shape (n, 6)
        Given :data:`DERIVED`, ``f_gen`` (``f_gen_commanded``) is computed from ``loads``
        (``commanded``) and ``convention`` when first used (:func:`read_trial` does this: an
        import never needs the full arrays, and they are a third of a trial's memory).
    flexion_angle : numpy.ndarray, shape (n,)
        ``Kinematics.JCS.Actual/Flexion Angle`` in rad.
    flexion_deg : float
        The trial's flexion angle (median of ``flexion_angle``), degrees (a label).
    holds : tuple of Hold
    ramps : tuple of (float, float)
        Start and end time (s) between consecutive holds.
    sources : dict
        ``{path: sha256}`` of every file read.
    convention : dict
    warnings : list of str
    lag_ms : float or None
        Estimated lag of the kinematics behind the loads (ms; after ``shift_ms`` was applied),
        None if the loads do not vary.
    shift_ms : float
        The correction applied: kinematics moved this much earlier (``--shift-ms``).
    lag_se_ms : float or None
        The lag's standard error (:func:`estimate_lag`), None if not estimated.
    """

    name: str
    side: str
    time_s: np.ndarray
    jcs: np.ndarray
    offset: np.ndarray
    offset_m_rad: np.ndarray
    loads: np.ndarray
    commanded: np.ndarray | None
    q_gen: np.ndarray
    f_gen: np.ndarray
    f_gen_commanded: np.ndarray | None
    flexion_angle: np.ndarray
    flexion_deg: float
    holds: tuple[Hold, ...]
    ramps: tuple[tuple[float, float], ...]
    sources: dict[str, str]
    convention: dict[str, Any]
    warnings: list[str] = field(default_factory=list)
    lag_ms: float | None = None
    shift_ms: float = 0.0
    lag_se_ms: float | None = None
    tdms_source: str = ""
    """The key of ``sources`` that is the trial's TDMS file ("" if unknown): its SHA-256 is the
    trial's content (:attr:`content_sha256`)."""
    record_blocks: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False, compare=False)
    """``(jcs7 (n, 7), loads (n, 6 or 12))``: the arrays the trial's are views of (the recording's
    sample-block columns), or None."""

    def __post_init__(self) -> None:
        if self.side not in SIDES:
            raise ValueError(f"side must be one of {SIDES}, got {self.side!r}")
        n = self.time_s.shape[0]
        for name, source in _DERIVABLE.items():
            if self._stored(name) is DERIVED:
                if getattr(self, source) is None:
                    raise ValueError(f"{name} cannot be derived: {source} is None")
                object.__delattr__(self, name)  # computed on first use (__getattr__)
        for name in ("jcs", "loads", "q_gen", "f_gen"):
            value = self._stored(name)
            if value is not DERIVED and value.shape != (n, 6):
                raise ValueError(f"{name} must be ({n}, 6), got {value.shape}")
        for name in ("commanded", "f_gen_commanded"):
            value = self._stored(name)
            if value is not None and value is not DERIVED and value.shape != (n, 6):
                raise ValueError(f"{name} must be ({n}, 6), got {value.shape}")
        if self.flexion_angle.shape != (n,):
            raise ValueError(f"flexion_angle must be ({n},)")
        if self.offset.shape != (6,) or self.offset_m_rad.shape != (6,):
            raise ValueError("offsets must have 6 values")

    def _stored(self, name: str) -> Any:
        """A field's value as stored, or :data:`DERIVED` while a derivable one is not computed."""
        try:
            return object.__getattribute__(self, name)
        except AttributeError:
            return DERIVED

    def _derive(self, name: str, rows: slice) -> np.ndarray:
        """Rows of ``f_gen`` / ``f_gen_commanded`` from their load channels and the convention."""
        conv = Convention.from_dict(self.convention, source=f"trial {self.name!r} convention")
        return conv.forces(getattr(self, _DERIVABLE[name])[rows])

    def __getattr__(self, name: str) -> Any:  # only called for an empty slot
        if name in _DERIVABLE:
            value = self._derive(name, slice(None))
            object.__setattr__(self, name, value)
            return value
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def _forces(self, name: str, rows: slice) -> np.ndarray:
        value = self._stored(name)
        return self._derive(name, rows) if value is DERIVED else value[rows]

    @property
    def jcs_relative(self) -> np.ndarray:
        """The joint coordinates as in the TDMS (offset not applied), mm, rad, ``(n, 6)``."""
        return self.jcs - self.offset

    @property
    def n_samples(self) -> int:
        return int(self.time_s.shape[0])

    @property
    def content_sha256(self) -> str | None:
        """The SHA-256 of the trial's TDMS file (its content), or None if not recorded."""
        if not self.tdms_source:
            return None
        return self.sources.get(self.tdms_source) or None

    def poses(self) -> np.ndarray:
        """Tibial poses in the femoral frame ``(n, 4, 4)`` (kneerig axes, mirrored for a left knee)."""
        return pose_from_jcs(self.jcs, side=self.side)

    def hold_means(self, hold: Hold) -> dict[str, np.ndarray]:
        """End-of-hold means and SDs of ``q_gen``, ``f_gen`` (and ``f_gen_commanded``), each ``(6,)``."""
        sl = slice(hold.window_i0, hold.i1)
        f = self._forces("f_gen", sl)  # the window only (the same values as f_gen[sl])
        out = {"q_mean": self.q_gen[sl].mean(axis=0), "q_sd": self.q_gen[sl].std(axis=0, ddof=1)
               if hold.i1 - hold.window_i0 > 1 else np.zeros(6),
               "f_mean": f.mean(axis=0), "f_sd": f.std(axis=0, ddof=1)
               if hold.i1 - hold.window_i0 > 1 else np.zeros(6)}
        if self._stored("f_gen_commanded") is not None:
            out["f_commanded"] = self._forces("f_gen_commanded", sl).mean(axis=0)
        return out


DERIVED: Any = type("Derived", (), {"__repr__": lambda self: "DERIVED", "__slots__": ()})()
"""Pass as :class:`SimVitroTrial`'s ``f_gen`` / ``f_gen_commanded``: computed when first used."""
_DERIVABLE = {"f_gen": "loads", "f_gen_commanded": "commanded"}


# --------------------------------------------------------------------------------------------
# files
# --------------------------------------------------------------------------------------------
def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _read_bytes(path: Path) -> bytes:
    from kneerig.inputs import open_input

    with open_input(path, label=str(path), error=SimVitroError) as fh:
        try:
            return fh.read()
        except OSError as error:
            raise SimVitroError(f"{path}: it cannot be read ({error.strerror or error})") from None


class ReadBuffer:
    """A reusable byte buffer for :func:`read_trial` (grown as needed), so that reading many
    TDMS files does not pay for fresh memory each time (one per thread: not thread-safe)."""

    def __init__(self) -> None:
        self._buf = np.empty(0, dtype=np.uint8)
        self._work: dict[str, np.ndarray] = {}

    def work(self, key: str, shape: tuple[int, int]) -> np.ndarray:
        """A float64 array of ``shape`` for a temporary of :func:`read_trial` (``key``), in
        memory reused from call to call (valid until the next request of ``key``)."""
        size = shape[0] * shape[1]
        buf = self._work.get(key)
        if buf is None or buf.size < size:
            buf = self._work[key] = np.empty(size)
        return buf[:size].reshape(shape)

    def read(self, path: Path) -> memoryview:
        """The bytes of ``path`` (valid until the next call): read once, into the buffer."""
        from kneerig.inputs import open_input

        with open_input(path, label=str(path), error=SimVitroError) as fh:
            try:
                n = os.fstat(fh.fileno()).st_size
                if self._buf.size < n:
                    self._buf = np.empty(n, dtype=np.uint8)
                mv = memoryview(self._buf)[:n]
                got = 0
                while got < n:
                    k = fh.readinto(mv[got:])
                    if not k:
                        break
                    got += k
                rest = fh.read()  # grown meanwhile: keep every byte read (rare)
            except OSError as error:
                raise SimVitroError(f"{path}: it cannot be read ({error.strerror or error})") from None
        if rest:
            return memoryview(bytes(mv[:got]) + rest)
        return mv[:got]


    def read_hashed(self, path: Path) -> tuple[memoryview, Any]:
        """:meth:`read`, and the SHA-256 of those bytes being computed on a thread (its
        ``result()`` waits for the hex digest)."""
        raw = self.read(path)
        return raw, _Digest(raw)


class ReadAhead:
    """A :func:`read_trial` ``scratch`` that reads and hashes the next trial's TDMS file on a
    thread while the current one is parsed (two buffers, used in turn). Call
    :meth:`prefetch` with trial ``k + 1`` before ``read_trial`` of trial ``k``; a file it
    could not read is read again in its turn, which reports the error then."""

    def __init__(self) -> None:
        self._buffers = (ReadBuffer(), ReadBuffer())
        self.work = ReadBuffer().work  # the parsing thread's temporaries
        self._count = 0  # read_hashed calls so far: the turn's buffer is _count % 2
        self._ahead: dict[int, tuple[Path, Any]] = {}

    def prefetch(self, trial: str | Path, *, state_cfg: str | Path | None = None) -> None:
        """Start reading the TDMS file of the trial after the next ``read_hashed``."""
        import threading

        try:
            tdms_path = _resolve_trial_paths(Path(trial), None if state_cfg is None else Path(state_cfg))[0]
        except SimVitroError:
            return  # reported when the trial is read
        slot = (self._count + 1) % 2
        self._join(slot)
        done: dict[str, Any] = {}

        def run() -> None:
            try:
                raw = self._buffers[slot].read(tdms_path)
                done["raw"], done["hex"] = raw, _sha256(raw)
            except BaseException:  # noqa: BLE001 - read again in its turn, which reports it
                done.clear()

        thread = threading.Thread(target=run, daemon=True, name="kneerig-read-ahead")
        thread.start()
        self._ahead[slot] = (tdms_path, (thread, done))

    def _join(self, slot: int) -> dict[str, Any] | None:
        entry = self._ahead.pop(slot, None)
        if entry is None:
            return None
        thread, done = entry[1]
        thread.join()
        return done

    def read_hashed(self, path: Path) -> tuple[memoryview, Any]:
        slot = self._count % 2
        self._count += 1
        entry = self._ahead.get(slot)
        if entry is not None and entry[0] == Path(path):
            done = self._join(slot)
            if done:
                return done["raw"], _Hashed(done["hex"])
        self._join(slot)
        return self._buffers[slot].read_hashed(path)

    def close(self) -> None:
        """Wait for a read still running (its buffer is then dropped)."""
        for slot in (0, 1):
            self._join(slot)


class _Hashed:
    """A digest already computed (the ``result()`` of :class:`_Digest`)."""

    def __init__(self, hexdigest: str) -> None:
        self._hex = hexdigest

    def result(self) -> str:
        return self._hex


class _RawBuffer(io.RawIOBase):
    """A read-only raw binary file over a buffer, without copying it."""

    def __init__(self, data: memoryview) -> None:
        super().__init__()
        self._mv = data
        self._pos = 0

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def readinto(self, b: Any) -> int:
        dst = memoryview(b).cast("B")
        src = self._mv[self._pos:self._pos + len(dst)]
        k = len(src)
        dst[:k] = src
        self._pos += k
        return k

    def seek(self, offset: int, whence: int = os.SEEK_SET) -> int:
        base = {os.SEEK_SET: 0, os.SEEK_CUR: self._pos, os.SEEK_END: len(self._mv)}[whence]
        self._pos = max(0, base + offset)
        return self._pos

    def tell(self) -> int:
        return self._pos


def _buffer_file(data: memoryview) -> io.BufferedReader:
    """A binary file over ``data`` for npTDMS: its many small metadata reads are served by the
    C buffered reader, its channel data go straight into npTDMS's arrays."""
    return io.BufferedReader(_RawBuffer(data), buffer_size=1 << 16)


def check_tdms_segments(data: bytes | memoryview, where: str) -> int:
    """Walk the TDMS segment lead-ins; raise :class:`SimVitroError` if the file is cut off.

    npTDMS reads a truncated last segment with only a logged warning; a trial must be complete.
    Returns the number of segments.
    """
    pos, size, n = 0, len(data), 0
    if size == 0:
        raise SimVitroError(f"{where}: empty file, not a TDMS file")
    while pos < size:
        if size - pos < 28:
            raise SimVitroError(f"{where}: truncated TDMS file (cut off in the lead-in of segment "
                                f"{n + 1} at byte {pos})")
        tag = data[pos:pos + 4]
        if tag != b"TDSm":
            raise SimVitroError(f"{where}: not a TDMS file (no segment tag at byte {pos})")
        toc = struct.unpack_from("<I", data, pos + 4)[0]
        fmt = ">QQ" if toc & (1 << 6) else "<QQ"
        next_offset, _raw = struct.unpack_from(fmt, data, pos + 12)
        if next_offset == 0xFFFF_FFFF_FFFF_FFFF:
            raise SimVitroError(f"{where}: truncated TDMS file (segment {n + 1} at byte {pos} was "
                                "never completed)")
        end = pos + 28 + next_offset
        if end > size:
            raise SimVitroError(f"{where}: truncated TDMS file (segment {n + 1} at byte {pos} needs "
                                f"{end - size} more bytes)")
        pos = end
        n += 1
    return n


def _parse_cfg(text: str, where: str) -> configparser.ConfigParser:
    cfg = configparser.ConfigParser(interpolation=None, strict=False)
    try:
        cfg.read_string(text, source=where)
    except configparser.Error as error:
        first = str(error).splitlines()[0] if str(error) else type(error).__name__
        raise SimVitroError(f"{where}: malformed configuration file ({first})") from None
    return cfg


def _unquote(value: str) -> str:
    v = value.strip()
    if len(v) >= 2 and v[0] == v[-1] == '"':
        v = v[1:-1]
    return v.strip()


_ARRAY_RE = re.compile(r"^<size\(s\)=\s*(\d+)\s*>\s*(.*)$", re.S)


OFFSET_SECTIONS = ("Knee JCS", "JCS")
"""Sections that may hold the Position Offset: simVITRO's ``[Knee JCS]``, else ``[JCS]`` (the
spelling of KneeHub's calibration documents; accepted with a warning)."""


def parse_position_offset(cfg: configparser.ConfigParser, where: str, *,
                          warnings: list[str] | None = None) -> np.ndarray:
    """``[Knee JCS] Position Offset (m,rad)`` -> ``(6,)`` (m, m, m, rad, rad, rad) as written.

    Without a ``[Knee JCS]`` section, ``[JCS]``'s is read and a warning saying so is appended to
    ``warnings`` (if given)."""
    key = "Position Offset (m,rad)"
    section = next((s for s in OFFSET_SECTIONS if cfg.has_section(s)), None)
    if section is None:
        raise SimVitroError(f"{where}: no [Knee JCS] section (nor [JCS])")
    if not cfg.has_option(section, key):
        raise SimVitroError(f"{where}: [{section}] has no {key!r}")
    if section != "Knee JCS" and warnings is not None:
        warnings.append(f"{where}: the Position Offset read from [{section}] (no [Knee JCS] "
                        "section; KneeHub's spelling)")
    raw = _unquote(cfg.get(section, key))
    m = _ARRAY_RE.match(raw)
    if not m:
        raise SimVitroError(f"{where}: [{section}] {key} is not '<size(s)=6> m1 m2 m3 r1 r2 r3': {raw[:60]!r}")
    try:
        values = np.array([float(tok) for tok in m.group(2).split()], dtype=float)
    except ValueError:
        raise SimVitroError(f"{where}: [{section}] {key} has a non-numeric value: {raw[:60]!r}") from None
    if int(m.group(1)) != 6 or values.shape != (6,):
        raise SimVitroError(f"{where}: [{section}] {key} must hold 6 values (size {m.group(1)}, "
                            f"{values.size} given)")
    if not np.all(np.isfinite(values)):
        raise SimVitroError(f"{where}: [{section}] {key} has non-finite values")
    return values


def parse_specimen_side(cfg: configparser.ConfigParser, where: str) -> str | None:
    """``RecordSpecimenInfo.Specimen_Side`` from a Setup.cfg (any section), or None if absent."""
    value = None
    for section in cfg.sections():
        for key, v in cfg.items(section, raw=True):
            if key.lower() == "recordspecimeninfo.specimen_side" or (
                    section.lower() == "recordspecimeninfo" and key.lower() == "specimen_side"):
                value = v
    if value is None:
        return None
    side = _unquote(value).lower()
    if side in ("right", "r"):
        return "right"
    if side in ("left", "l"):
        return "left"
    raise SimVitroError(f"{where}: RecordSpecimenInfo.Specimen_Side is {value!r}, expected Left or Right")


def _read_project(path: Path) -> tuple[str, str | None, dict[str, str]]:
    """State.cfg text, Setup.cfg text (or None) and hashes from a Project.sVprj zip."""
    data = _read_bytes(path)
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as z:
            names = z.namelist()
            state = [n for n in names if n.replace("\\", "/").rsplit("/", 1)[-1].lower() == "state.cfg"]
            setup = [n for n in names if n.replace("\\", "/").rsplit("/", 1)[-1].lower() == "setup.cfg"]
            if not state:
                raise SimVitroError(f"{path}: the project zip holds no State.cfg")
            if len(state) > 1:
                raise SimVitroError(f"{path}: the project zip holds {len(state)} State.cfg files")
            state_bytes = z.read(state[0])
            setup_bytes = z.read(setup[0]) if setup else None
    except zipfile.BadZipFile as error:
        raise SimVitroError(f"{path}: not a readable zip ({error})") from None
    hashes = {str(path): _sha256(data)}
    return (state_bytes.decode("latin-1"), None if setup_bytes is None else setup_bytes.decode("latin-1"),
            hashes)


def _norm_unit(unit: str) -> str:
    return "".join(str(unit).split()).lower()


UNIT_PROPERTIES = ("unit_string", "NI_UnitDescription")
"""Channel properties that carry a unit: npTDMS/DIAdem's ``unit_string``, else
``NI_UnitDescription`` (what the public Open Knee(s) processing code reads; accepted with a
warning). When both are present, both must match."""


def _unit_matches(found: Any, unit: str) -> bool:
    return _norm_unit(found) in _UNIT_ALIASES[unit] or _norm_unit(found) == unit.lower()


def _channel(tdms: Any, group: str, name: str, unit: str, where: str,
             from_description: list[str] | None = None) -> np.ndarray:
    """The channel's values, its unit checked; ``from_description`` collects the channels whose
    unit came from ``NI_UnitDescription`` alone."""
    try:
        g = tdms[group]
    except KeyError:
        raise SimVitroError(f"{where}: no group {group!r}") from None
    try:
        ch = g[name]
    except KeyError:
        raise SimVitroError(f"{where}: group {group!r} has no channel {name!r}") from None
    given = [(prop, ch.properties[prop]) for prop in UNIT_PROPERTIES if prop in ch.properties]
    if not given:
        raise SimVitroError(f"{where}: {group}/{name} has no unit_string (nor NI_UnitDescription; "
                            f"expected {unit!r})")
    for prop, found in given:
        if not _unit_matches(found, unit):
            shown = "unit" if prop == "unit_string" else prop
            raise SimVitroError(f"{where}: {group}/{name} has {shown} {found!r}, expected {unit!r}")
    if given[0][0] != "unit_string" and from_description is not None:
        from_description.append(f"{group}/{name}")
    try:
        data = np.asarray(ch[:], dtype=float)
    except (TypeError, ValueError):
        raise SimVitroError(f"{where}: {group}/{name} is not numeric") from None
    return data


def trial_tdms_file(path: Path) -> Path:
    """The TDMS file of a trial given as its folder (``Data/<trial>_main_processed.tdms``) or as
    the file itself."""
    if path.is_dir():
        data_dir = path / "Data"
        found = sorted(data_dir.glob("*_main_processed.tdms")) if data_dir.is_dir() else []
        if not found:
            raise SimVitroError(f"{path}: no Data/<trial>_main_processed.tdms in the trial folder")
        if len(found) > 1:
            raise SimVitroError(f"{path}: {len(found)} *_main_processed.tdms files in Data/")
        return found[0]
    if not path.exists():
        raise SimVitroError(f"{path}: no such file or folder")
    return path


def _resolve_trial_paths(path: Path, state_cfg: Path | None) -> tuple[Path, Path | None, Path | None]:
    """-> (tdms, project zip or None, State.cfg or None)."""
    tdms = trial_tdms_file(path)
    if path.is_dir():
        project = path / "Configuration" / "Project.sVprj"
        if state_cfg is not None:
            return tdms, None, state_cfg
        if not project.is_file():
            raise SimVitroError(f"{path}: no Configuration/Project.sVprj (give --state-cfg FILE)")
        return tdms, project, None
    if state_cfg is None:
        raise SimVitroError(f"{path}: a TDMS file needs its State.cfg (--state-cfg FILE)")
    return path, None, state_cfg


def read_trial(
    path: str | Path,
    *,
    state_cfg: str | Path | None = None,
    setup_cfg: str | Path | None = None,
    side: str | None = None,
    convention: Convention | None = None,
    min_hold_s: float = DEFAULT_MIN_HOLD_S,
    end_window_s: float = DEFAULT_END_WINDOW_S,
    shift_ms: float = 0.0,
    lag_warn_ms: float = DEFAULT_LAG_WARN_MS,
    scratch: ReadBuffer | None = None,
) -> SimVitroTrial:
    """Read one simVITRO trial (folder, or TDMS file with ``state_cfg``).

    Parameters
    ----------
    path : str or Path
        A trial folder (``Data/*_main_processed.tdms`` + ``Configuration/Project.sVprj``) or a
        ``.tdms`` file.
    state_cfg : str or Path, optional
        A ``State.cfg`` or a ``Project.sVprj`` zip; required for a bare TDMS file.
    setup_cfg : str or Path, optional
        A ``Setup.cfg`` (the project zip's is used otherwise).
    side : {"right", "left"}, optional
        Overrides ``Setup.cfg`` (with a warning if they disagree); required if neither has it.
    convention : Convention, optional
        Sign convention; :data:`DEFAULT_CONVENTION` if None.
    min_hold_s, end_window_s : float
        Shortest hold kept; length of the end-of-hold window.
    shift_ms : float
        Move the kinematic channels this much earlier (linear interpolation in time; the ends
        hold their last value), to undo a lag of the kinematics behind the loads.
    lag_warn_ms : float
        Warn when the estimated lag (:func:`estimate_lag`) exceeds this and 3 standard errors.
    scratch : ReadBuffer, optional
        A buffer to read the TDMS file into (reused across calls on one thread).

    Raises
    ------
    SimVitroError
        Missing file/group/channel, wrong unit, malformed cfg, truncated TDMS, zip without State.cfg.
    """

    if side is not None and side not in SIDES:
        raise OptionError("side", f"must be 'right' or 'left', got {side!r}")
    for name, value in (("min_hold_s", min_hold_s), ("end_window_s", end_window_s),
                        ("lag_warn_ms", lag_warn_ms)):
        if not math.isfinite(value) or value <= 0:
            raise OptionError(name, f"must be finite and > 0, got {value}")
    if not math.isfinite(shift_ms):
        raise OptionError("shift_ms", f"must be finite, got {shift_ms}")
    conv = convention if convention is not None else load_convention(None)
    path = Path(path)
    tdms_path, project, state_path = _resolve_trial_paths(path, None if state_cfg is None else Path(state_cfg))
    sources: dict[str, str] = {}
    warnings: list[str] = []
    setup_text: str | None = None
    if state_path is not None and zipfile.is_zipfile(state_path):
        project, state_path = state_path, None
    if project is not None:
        state_text, setup_text, hashes = _read_project(project)
        sources.update(hashes)
        state_where = f"{project}!State.cfg"
        setup_where = f"{project}!Setup.cfg"
    else:
        assert state_path is not None
        data = _read_bytes(state_path)
        sources[str(state_path)] = _sha256(data)
        state_text = data.decode("latin-1")
        state_where = str(state_path)
        setup_where = ""
    if setup_cfg is not None:
        data = _read_bytes(Path(setup_cfg))
        sources[str(setup_cfg)] = _sha256(data)
        setup_text, setup_where = data.decode("latin-1"), str(setup_cfg)
    offset_m_rad = parse_position_offset(_parse_cfg(state_text, state_where), state_where,
                                         warnings=warnings)
    file_side = None
    if setup_text is not None:
        file_side = parse_specimen_side(_parse_cfg(setup_text, setup_where), setup_where)
    if side is None:
        if file_side is None:
            raise OptionError("side", f"is needed (left or right): {path} does not record the "
                              "specimen side (no Setup.cfg RecordSpecimenInfo.Specimen_Side)")
        side = file_side
    elif file_side is not None and file_side != side:
        warnings.append(f"side {side!r} given overrides Setup.cfg's {file_side!r}")

    # the TDMS bytes are read once: hashed (on a thread: hashlib releases the GIL, npTDMS's
    # parsing does not) while they are checked and parsed from the same buffer
    reader = scratch if scratch is not None else ReadBuffer()
    raw, digest = reader.read_hashed(tdms_path)
    try:
        sources[str(tdms_path)] = ""  # its place in the provenance's order; the hash below
        trial = _parse_trial(raw, tdms_path, path, conv=conv, side=side, sources=sources,
                             warnings=warnings, offset_m_rad=offset_m_rad, shift_ms=shift_ms,
                             min_hold_s=min_hold_s, end_window_s=end_window_s,
                             lag_warn_ms=lag_warn_ms, work=reader.work)
    finally:
        sources[str(tdms_path)] = digest.result()  # also before an error: the buffer is reused
    return trial


class _Digest:
    """SHA-256 of a buffer, computed on a thread of its own; :meth:`result` waits for it."""

    def __init__(self, data: bytes | memoryview) -> None:
        import threading

        self._hex: str | None = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, args=(data,), daemon=True,
                                        name="kneerig-sha256")
        self._thread.start()

    def _run(self, data: bytes | memoryview) -> None:
        try:
            self._hex = _sha256(data)
        except BaseException as error:  # noqa: BLE001  # pragma: no cover - hashlib on a buffer does not fail
            self._error = error

    def result(self) -> str:
        self._thread.join()
        if self._error is not None:
            raise self._error
        assert self._hex is not None
        return self._hex


_TDMS_LOG = __import__("threading").local()  # .notes: npTDMS's messages while this thread parses


def _short(text: str, limit: int = 160) -> str:
    """``text`` as one short printable line (npTDMS quotes whole damaged metadata blocks)."""
    text = "".join(c if c.isprintable() else "?" for c in " ".join(text.split()))
    return text if len(text) <= limit else text[:limit - 4] + " ..."


def _tdms_log_filter(record: Any) -> bool:
    """npTDMS prints its warnings (e.g. a whole undecodable metadata string) on stderr itself;
    while a trial is parsed on this thread they become the trial's warnings instead."""
    notes = getattr(_TDMS_LOG, "notes", None)
    if notes is None:
        return True
    notes.append(_short(record.getMessage()))
    return False


def _parse_trial(raw: memoryview, tdms_path: Path, path: Path, *, conv: Convention, side: str,
                 sources: dict[str, str], warnings: list[str], offset_m_rad: np.ndarray,
                 shift_ms: float, min_hold_s: float, end_window_s: float,
                 lag_warn_ms: float, work: Any) -> SimVitroTrial:
    """The rest of :func:`read_trial`: check and parse the TDMS bytes into the trial record."""
    where = str(tdms_path)
    tdms = _read_tdms(raw, where, warnings)
    kin, loads, commanded, flexion_deg_ch, dt_ms = _trial_channels(tdms, where, warnings)
    n = kin[0].shape[0]
    _check_dt(dt_ms, where, warnings)
    cmd_start = 0  # the first sample with every commanded load (the controller running)
    if commanded is not None:
        commanded, cmd_start = _fill_leading_nan(commanded, where, warnings)

    time_s = np.cumsum(dt_ms) * MS_TO_S
    offset = offset_m_rad * np.array([M_TO_MM] * 3 + [1.0] * 3)
    duration_s = float(time_s[-1] - time_s[0])
    if shift_ms and abs(shift_ms) * MS_TO_S >= duration_s:
        raise OptionError("shift_ms", f"{shift_ms:g} is not shorter than the trial {where} "
                          f"({duration_s:.3g} s): every kinematic sample would be its edge value")
    # The recording's blocks are built here, once, column by column from the TDMS arrays (no
    # intermediate (n, 6) copies): jcs7 = absolute JCS (mm, rad) + Flexion Angle (rad);
    # load_block = measured loads (N, N mm) [+ commanded]. The trial's arrays are views of them.
    # The generalized forces, in the same pass, only for the holds and the lag: the trial
    # derives its own when they are used.
    labels = [(GROUP_KINEMATICS, c) for c in KINEMATIC_CHANNELS] + [(GROUP_FLEXION, CHANNEL_FLEXION)]
    labels += [(GROUP_LOADS, c) for c in LOAD_CHANNELS] + [(GROUP_DESIRED, c) for c in LOAD_CHANNELS]
    raw_cols = kin + [flexion_deg_ch] + loads + (commanded or [])

    def check_finite() -> None:  # the channel and count of the first non-finite input
        for (group, name), ch in zip(labels, raw_cols):
            bad = int(np.sum(~np.isfinite(ch)))
            if bad:
                extra = (" (NaN is accepted only in its first samples, before the controller "
                         "runs)") if group == GROUP_DESIRED else ""
                raise SimVitroError(f"{where}: {group}/{name} has {bad} non-finite value(s){extra}")

    kin_cols = kin + [flexion_deg_ch]
    if shift_ms:
        check_finite()  # before the interpolation, which may skip a value
        kin_cols = [np.interp(time_s + shift_ms * 1e-3, time_s, x) for x in kin_cols]
    load_cols = loads + (commanded or [])
    load_scale = [1.0] * 3 + [NM_TO_NMM] * 3
    # generalized force k = sign_k * (channel idx_k scaled): sign * scale is exact for sign = +-1
    force_spec = ([load_cols[i] for i in conv.load_channels],
                  [sgn * load_scale[i] for i, sgn in zip(conv.load_channels, conv.load_signs)])
    targets = [(kin_cols, [1.0] * 3 + [RAD_PER_DEG] * 4, list(offset) + [0.0]),
               (load_cols, load_scale * (len(load_cols) // 6), [0.0] * len(load_cols))]
    (jcs7, load_block), finite = _fill_columns(targets, check=2)
    if not finite:
        check_finite()  # else a sum overflowed: every value is finite
    _check_magnitudes(jcs7, load_block, labels, where)
    # the generalized forces column by column (contiguous columns: the holds and the lag read
    # them one at a time; the same products as row blocks would hold)
    # (in reused memory: they do not outlive this call, and fresh pages cost more than the
    # products)
    f_gen = _scaled_columns(force_spec[0], force_spec[1], out=work("f_gen", (6, n)))
    f_cmd = None
    if commanded is not None:
        f_cmd = _scaled_columns([commanded[i] for i in conv.load_channels], force_spec[1],
                                out=work("f_cmd", (6, n)))
    jcs_abs = jcs7[:, :6]
    flexion_angle = jcs7[:, 6]
    loads_i = load_block[:, :6]
    commanded_i = None if commanded is None else load_block[:, 6:]
    flex_label = float(np.median(flexion_deg_ch))
    jcs_flex_deg = to_deg(float(np.median(jcs_abs[:, 3])))
    if abs(jcs_flex_deg - flex_label) > 1.0:
        warnings.append(f"{where}: Flexion Angle {flex_label:.2f} deg differs from the JCS flexion "
                        f"+ offset {jcs_flex_deg:.2f} deg")
    steps = np.diff(time_s)
    if not steps.min() > 0:  # e.g. one absurd dt: the running sum stops growing in floating point
        raise SimVitroError(f"{where}: the sample times (running sum of {GROUP_TIMING}/{CHANNEL_DT}) "
                            f"do not increase (largest dt {float(dt_ms.max()):g} ms)")
    dt_s = float(np.median(steps))  # once, for the holds and the lag
    if f_cmd is not None:  # holds only where the controller runs (cmd_start: see above)
        holds, ramps = detect_holds(time_s[cmd_start:], f_cmd[cmd_start:], commanded=True,
                                    min_hold_s=min_hold_s, end_window_s=end_window_s, dt_s=dt_s)
        if cmd_start:
            holds = [_offset_hold(h, cmd_start) for h in holds]
    else:
        holds, ramps = detect_holds(time_s, f_gen, commanded=False, min_hold_s=min_hold_s,
                                    end_window_s=end_window_s, dt_s=dt_s)
    if not holds:
        warnings.append(f"{where}: no load holds found")
    if shift_ms:
        _warn_shifted_edge(time_s, holds, shift_ms, where, warnings)
    q_gen = conv.coordinates(jcs_abs)
    lag = estimate_lag(time_s, f_gen, q_gen, holds=holds, dt_s=dt_s)
    lag_note = _lag_warning(lag, shift_ms=shift_ms, lag_warn_ms=lag_warn_ms)
    if lag_note:
        warnings.append(f"{where}: {lag_note}")
    name = path.name if path.is_dir() else tdms_path.stem.removesuffix("_main_processed")
    return SimVitroTrial(
        name=name, side=side, time_s=time_s, jcs=jcs_abs, offset=offset, offset_m_rad=offset_m_rad, loads=loads_i, commanded=commanded_i,
        q_gen=q_gen, f_gen=DERIVED, f_gen_commanded=None if f_cmd is None else DERIVED,
        flexion_angle=flexion_angle, flexion_deg=flex_label, holds=tuple(holds),
        ramps=tuple(ramps), sources=sources, convention=conv.document, warnings=warnings,
        lag_ms=None if lag is None else lag.lag_ms, shift_ms=float(shift_ms),
        lag_se_ms=None if lag is None else lag.se_ms, tdms_source=str(tdms_path),
        record_blocks=(jcs7, load_block))


def _read_tdms(raw: memoryview, where: str, warnings: list[str]) -> Any:
    """The TDMS file in ``raw`` (its segments checked first); npTDMS's own complaints about it
    become warnings."""
    from nptdms import TdmsFile
    from nptdms.log import log_manager

    check_tdms_segments(raw, where)
    if _tdms_log_filter not in log_manager.console_handler.filters:
        log_manager.console_handler.addFilter(_tdms_log_filter)
    _TDMS_LOG.notes = notes = []
    try:
        tdms = TdmsFile.read(_buffer_file(raw))
    except Exception as error:  # npTDMS raises many kinds on garbage
        raise SimVitroError(f"{where}: not a readable TDMS file "
                            f"({type(error).__name__}: {_short(str(error))})") from None
    finally:
        _TDMS_LOG.notes = None
    for note in dict.fromkeys(notes):  # (a damaged file: the checks below may refuse it)
        warnings.append(f"{where}: npTDMS: {note}")
    return tdms


def _trial_channels(tdms: Any, where: str, warnings: list[str]
                    ) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray] | None,
                               np.ndarray, np.ndarray]:
    """The kinematic, load, commanded-load (if any), flexion and dt channels, every one checked
    (group, name, unit, length) before any array is built."""
    from_description: list[str] = []

    def channels(group: str, names: tuple[str, ...], units: tuple[str, ...]) -> list[np.ndarray]:
        _same_lengths(tdms, group, names, where)
        return [_channel(tdms, group, c, u, where, from_description) for c, u in zip(names, units)]

    kin = channels(GROUP_KINEMATICS, KINEMATIC_CHANNELS, KINEMATIC_UNITS)
    loads = channels(GROUP_LOADS, LOAD_CHANNELS, LOAD_UNITS)
    commanded = None
    if GROUP_DESIRED in [g.name for g in tdms.groups()]:
        commanded = channels(GROUP_DESIRED, LOAD_CHANNELS, LOAD_UNITS)
    flexion_deg_ch = _channel(tdms, GROUP_FLEXION, CHANNEL_FLEXION, "deg", where, from_description)
    dt_ms = _channel(tdms, GROUP_TIMING, CHANNEL_DT, "ms", where, from_description)
    if from_description:
        warnings.append(f"{where}: the units of {len(from_description)} channel(s) read from "
                        f"NI_UnitDescription (no unit_string), e.g. {from_description[0]}")
    n = kin[0].shape[0]
    for label, arr in (("State.JCS Load", loads[0]), ("Kinetics.JCS.Desired", commanded and commanded[0]),
                       ("Flexion Angle", flexion_deg_ch), ("Actual dt", dt_ms)):
        if arr is not None and arr.shape[0] != n:
            raise SimVitroError(f"{where}: {label} has {arr.shape[0]} samples, State.Knee JCS {n}")
    if n < 2:
        raise SimVitroError(f"{where}: only {n} sample(s)")
    return kin, loads, commanded, flexion_deg_ch, dt_ms


def _lag_warning(lag: Any, *, shift_ms: float, lag_warn_ms: float) -> str | None:
    """What to say of the estimated lag of the kinematics behind the loads, if anything."""
    if lag is None:
        return None
    if abs(lag.lag_ms) >= 0.99 * DEFAULT_MAX_LAG_MS:
        return (f"the kinematics and the loads are out of step by {DEFAULT_MAX_LAG_MS:g} ms or "
                f"more (the lag estimate is at the edge of its search"
                f"{f', after --shift-ms {shift_ms:g}' if shift_ms else ''}): a stiffness from "
                "them means nothing")
    if lag.significant(min_ms=lag_warn_ms):
        se = "" if lag.se_ms is None else f" +- {lag.se_ms:.1f}"
        why = (f"{abs(lag.lag_ms) / lag.se_ms:.0f} standard errors" if lag.se_ms
               else "no standard error: too few ramps")
        return (f"the kinematics lag the loads by {lag.lag_ms:.1f}{se} ms (estimated; above "
                f"{lag_warn_ms:g} ms, {why}): correct with --shift-ms {shift_ms + lag.lag_ms:.0f}")
    return None


def _check_dt(dt_ms: np.ndarray, where: str, warnings: list[str]) -> None:
    """``Actual dt``: finite, positive (a first step of 0 accepted with a warning: the time
    starts at the first sample), at most :data:`MAX_DT_MS`; a gap is warned about."""
    label = f"{GROUP_TIMING}/{CHANNEL_DT}"
    if not np.all(np.isfinite(dt_ms)) or np.any(dt_ms[1:] <= 0) or dt_ms[0] < 0:
        raise SimVitroError(f"{where}: {label} has non-positive or non-finite values")
    if dt_ms[0] == 0:
        warnings.append(f"{where}: the first {CHANNEL_DT} is 0 (the trial's time starts at its "
                        "first sample)")
    i = int(np.argmax(dt_ms))
    big = float(dt_ms[i])
    if big > MAX_DT_MS:
        raise SimVitroError(f"{where}: {label} is {big:g} ms at sample {i}, above {MAX_DT_MS:g} ms "
                            "(one hour): not a control loop's step")
    total = float(np.sum(dt_ms))
    if total > MAX_TRIAL_MS:
        raise SimVitroError(f"{where}: {label} sums to {total / 86_400_000.0:.3g} days, above "
                            f"{MAX_TRIAL_MS / 86_400_000.0:g}: not a session's length")
    median = float(np.median(dt_ms))
    if big > 1000.0 and big > GAP_WARN_FACTOR * median:
        warnings.append(f"{where}: {label} jumps to {big:g} ms at sample {i} (median {median:g} ms): "
                        "a gap in the recording")


def _fill_leading_nan(commanded: list[np.ndarray], where: str,
                      warnings: list[str]) -> tuple[list[np.ndarray], int]:
    """``Kinetics.JCS.Desired`` before the controller runs: NaN in the first samples of a channel
    is accepted (with a warning); they are recorded as the first command, and no hold starts
    before every channel has one. Returns the channels and that first sample. NaN anywhere
    else is left for the finiteness check, which refuses it."""
    first = 0
    for ch in commanded:
        if not math.isnan(ch[0]):
            continue
        ok = ~np.isnan(ch)
        if not ok.any():
            return commanded, 0  # no command at all: refused by the finiteness check
        first = max(first, int(np.argmax(ok)))
    if first == 0:
        return commanded, 0
    out = []
    for ch in commanded:
        if np.isnan(ch[:first]).any():
            ch = ch.copy()
            ch[:first] = ch[first]
        out.append(ch)
    warnings.append(f"{where}: the first {first} sample(s) of {GROUP_DESIRED} are NaN (before the "
                    "controller runs): recorded as its first command; no hold starts before them")
    return out, first


def _offset_hold(h: Hold, k: int) -> Hold:
    return Hold(index=h.index, i0=h.i0 + k, i1=h.i1 + k, window_i0=h.window_i0 + k,
                start_s=h.start_s, end_s=h.end_s, source=h.source)


def _check_magnitudes(jcs7: np.ndarray, load_block: np.ndarray, labels: list[tuple[str, str]],
                      where: str) -> None:
    """Refuse a joint coordinate or load beyond the bounds of :data:`MAX_ABS_TRANSLATION_MM`."""
    units = ["mm"] * 3 + ["rad"] * 4 + (["N"] * 3 + ["N mm"] * 3) * 2
    limits = {"mm": MAX_ABS_TRANSLATION_MM, "rad": MAX_ABS_ROTATION_RAD, "N": MAX_ABS_FORCE_N,
              "N mm": MAX_ABS_MOMENT_NMM}
    peak = np.concatenate([np.max(np.abs(jcs7), axis=0), np.max(np.abs(load_block), axis=0)])
    for c, value in enumerate(peak):
        unit = units[c]
        limit = limits[unit]
        if value <= limit:
            continue
        group, name = labels[c]
        if unit == "rad":
            value, limit, unit = to_deg(value), to_deg(limit), "deg"
        absolute = " (offset applied)" if group == GROUP_KINEMATICS else ""
        raise SimVitroError(f"{where}: {group}/{name} reaches {value:.3g} {unit}{absolute}, beyond "
                            f"{limit:.3g} {unit}: not a knee's motion or load (a wrong scale?)")


def _warn_shifted_edge(time_s: np.ndarray, holds: Sequence[Hold], shift_ms: float, where: str,
                       warnings: list[str]) -> None:
    """After ``--shift-ms``, the last (first, for a negative shift) ``|shift|`` of the kinematics
    repeat the edge sample: a warning if half or more of an end-of-hold window lies there (a
    sliver at a trial's end is harmless: its last hold is held still)."""
    if shift_ms > 0:
        edge = time_s[-1] - shift_ms * MS_TO_S
        inside = [int(np.sum(time_s[h.window_i0:h.i1] > edge)) for h in holds]
    else:
        edge = time_s[0] - shift_ms * MS_TO_S
        inside = [int(np.sum(time_s[h.window_i0:h.i1] < edge)) for h in holds]
    hit = [h for h, k in zip(holds, inside) if 2 * k >= h.i1 - h.window_i0]
    if hit:
        side = "last" if shift_ms > 0 else "first"
        warnings.append(f"{where}: --shift-ms {shift_ms:g}: the {side} {abs(shift_ms) * MS_TO_S:.3g} s "
                        f"of kinematics repeat the trial's {side} sample (nothing was recorded "
                        f"beyond it); {len(hit)} of {len(holds)} end-of-hold windows lie mostly there")


# --------------------------------------------------------------------------------------------
# load/motion synchronisation
# --------------------------------------------------------------------------------------------
def shift_series(time_s: np.ndarray, x: np.ndarray, shift_ms: float) -> np.ndarray:
    """``x(t + shift)`` for columns ``x`` ``(n, c)`` by linear interpolation (ends clamped)."""
    t = np.asarray(time_s, dtype=float)
    tq = t + shift_ms * 1e-3
    return np.column_stack([np.interp(tq, t, x[:, k]) for k in range(x.shape[1])])


LAG_SIGNIFICANCE_SE = 3.0
"""A lag is reported (a warning) only beyond this many standard errors (and above
:data:`DEFAULT_LAG_WARN_MS`)."""
MIN_LAG_SEGMENTS = 3
"""Fewest ramps (segments between hold midpoints) that give the lag a standard error."""


@dataclass(frozen=True, slots=True)
class LagEstimate:
    """The lag of the kinematics behind the loads (ms; positive: motion follows load).

    ``se_ms``: its block-jackknife standard error over the ramps (None with fewer than
    :data:`MIN_LAG_SEGMENTS` of them); ``n_segments``: the ramps used; ``dof``: the
    generalized coordinate it was measured on (:data:`kneerig.jcs.JCS_NAMES`)."""

    lag_ms: float
    se_ms: float | None
    n_segments: int
    dof: str

    def significant(self, *, min_ms: float = DEFAULT_LAG_WARN_MS,
                    n_se: float = LAG_SIGNIFICANCE_SE) -> bool:
        """Above ``min_ms`` and beyond ``n_se`` standard errors (only the first without one)."""
        if not abs(self.lag_ms) > min_ms:
            return False
        return self.se_ms is None or abs(self.lag_ms) > n_se * self.se_ms


def estimate_lag(time_s: np.ndarray, f_gen: np.ndarray, q_gen: np.ndarray, *,
                 holds: Sequence[Hold] | None = None, max_lag_ms: float = DEFAULT_MAX_LAG_MS,
                 smooth_s: float = 0.05, dt_s: float | None = None) -> LagEstimate | None:
    """Lag of the kinematics behind the loads, with its standard error, or None.

    On the force-controlled DOF with the largest load range (per :data:`HOLD_SCALES`), the
    ``smooth_s`` moving means of its load ``x`` and displacement ``y`` (at >= 5 ms spacing)
    are cut into segments from the middle of one hold to the middle of the next (each holds
    one ramp; ``holds``: the trial's, else detected from the loads). In every segment ``y = a
    + g x(t - lag)`` with its own ``a`` and ``g`` (hysteresis and creep change a ramp's
    offset and gain, not its timing); the lag minimises the total residual sum of squares over
    whole-sample shifts up to ``max_lag_ms``, refined by a parabola through its neighbours.
    The standard error is the delete-one-segment jackknife of that estimate (the segments'
    sums of squares add, so each is left out exactly), which keeps noise that is correlated
    within a ramp. Assumes near-uniform sampling (the median dt; ``dt_s``: that median when the
    caller has it). None when the loads do not vary or the motion is constant.
    """
    t = np.asarray(time_s, dtype=float)
    if t.size < 8:
        return None
    dt = float(np.median(np.diff(t))) if dt_s is None else float(dt_s)
    # the range of each column (a column at a time: faster than a reduction along axis 0)
    ratio = np.array([np.ptp(f_gen[:, j]) for j in range(f_gen.shape[1])]) / HOLD_SCALES
    ratio[JCS_NAMES.index("flexion")] = 0.0
    k = int(np.argmax(ratio))
    if not np.isfinite(ratio[k]) or ratio[k] < 0.05:
        return None
    if holds is None:
        holds = detect_holds(t, f_gen, commanded=False, dt_s=dt)[0]
    w = max(int(round(smooth_s / dt)), 1)
    step = max(int(DECIMATE_TO_S / dt), 1)  # the smoothed signals carry nothing faster
    x = _moving_mean(f_gen[:, k], w, step=step)
    y = _moving_mean(q_gen[:, k], w, step=step)
    if not (np.all(np.isfinite(y)) and np.ptp(y) > 0):
        return None
    dt *= step
    n = x.size
    m = max(min(int(round(max_lag_ms * 1e-3 / dt)), n // 4), 1)
    mids = sorted({min(((h.i0 + h.i1) // 2) // step, n) for h in holds})
    bounds = [(a, b) for a, b in zip(mids[:-1], mids[1:]) if b - a >= 3]
    if not bounds:
        bounds = [(0, n)]
    # x shifted by L samples (x[i - L]) for |L| <= m: the edges repeat the end values
    xp = np.concatenate([np.full(m, x[0]), x, np.full(m, x[-1])])
    cx = np.concatenate([[0.0], np.cumsum(xp)])
    cxx = np.concatenate([[0.0], np.cumsum(xp * xp)])
    shifts = np.arange(-m, m + 1)
    xrange = float(np.ptp(x))
    rss = []
    for a, b in bounds:
        if np.ptp(x[a:b]) <= 1e-6 * xrange:
            continue  # no load change in it: no timing
        ys = y[a:b]
        ln = b - a
        lo = a + m - shifts  # padded index of x[a - L]
        sx = cx[lo + ln] - cx[lo]
        sxx = cxx[lo + ln] - cxx[lo]
        sxy = np.correlate(xp[a:b + 2 * m], ys, mode="valid")[::-1]  # index L + m
        sy, syy = float(ys.sum()), float(ys @ ys)
        vxx = sxx - sx * sx / ln
        vxy = sxy - sx * sy / ln
        vyy = syy - sy * sy / ln
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(vxx > 0, vyy - vxy * vxy / vxx, vyy)
        rss.append(r)
    if not rss:
        return None
    R = np.array(rss)
    total = R.sum(axis=0)

    def argmin_ms(curve: np.ndarray) -> float:
        i = int(np.argmin(curve))
        frac = 0.0
        if 0 < i < curve.size - 1:
            den = curve[i - 1] - 2 * curve[i] + curve[i + 1]
            if den > 0:
                frac = 0.5 * (curve[i - 1] - curve[i + 1]) / den
        return float((shifts[i] + frac) * dt * 1e3)

    lag = argmin_ms(total)
    K = R.shape[0]
    se = None
    if K >= MIN_LAG_SEGMENTS:
        loo = np.array([argmin_ms(total - R[s]) for s in range(K)])
        se = float(np.sqrt((K - 1) / K * np.sum((loo - loo.mean()) ** 2)))
    return LagEstimate(lag_ms=lag, se_ms=se, n_segments=K, dof=JCS_NAMES[k])


def estimate_lag_ms(time_s: np.ndarray, f_gen: np.ndarray, q_gen: np.ndarray, *,
                    max_lag_ms: float = DEFAULT_MAX_LAG_MS, smooth_s: float = 0.05,
                    dt_s: float | None = None) -> float | None:
    """The lag of :func:`estimate_lag` alone (ms), or None."""
    est = estimate_lag(time_s, f_gen, q_gen, max_lag_ms=max_lag_ms, smooth_s=smooth_s, dt_s=dt_s)
    return None if est is None else est.lag_ms


_FILL_ROWS = 4096  # rows per cache-sized block when interleaving channels into sample rows


def _fill_columns(targets: list[tuple[list[np.ndarray], list[float], list[float]]], *,
                  check: int = 0) -> tuple[list[np.ndarray], bool]:
    """For each target ``(columns, scale, add)``: ``out[:, c] = columns[c] * scale[c] + add[c]``
    as one C-contiguous ``(n, len(columns))`` array. All targets are written together in row
    blocks of :data:`_FILL_ROWS` (the input columns are read from memory once and the blocks
    stay in cache). Returns the arrays and whether the sum of the first ``check`` of them is
    finite (False if any value is not, or a sum overflowed)."""
    n = targets[0][0][0].shape[0]
    outs = [np.empty((n, len(cols))) for cols, _, _ in targets]
    total = 0.0
    for r0 in range(0, n, _FILL_ROWS):
        r1 = min(n, r0 + _FILL_ROWS)
        for t, (columns, scale, add) in enumerate(targets):
            block = outs[t][r0:r1]
            for c in range(len(columns)):
                x = columns[c][r0:r1]
                if scale[c] != 1.0:
                    np.multiply(x, scale[c], out=block[:, c])
                    if add[c]:
                        block[:, c] += add[c]
                elif add[c]:
                    np.add(x, add[c], out=block[:, c])
                else:
                    block[:, c] = x
            if t < check:
                total += float(np.add.reduce(block, axis=None))
    return outs, math.isfinite(total)


def _scaled_columns(columns: list[np.ndarray], scale: list[float], *,
                    out: np.ndarray | None = None) -> np.ndarray:
    """``out[:, c] = columns[c] * scale[c]`` as an ``(n, len(columns))`` array of contiguous
    columns (Fortran order; the transpose of ``out`` ``(len(columns), n)`` when given)."""
    if out is None:
        out = np.empty((len(columns), columns[0].shape[0]))
    for c, (x, k) in enumerate(zip(columns, scale)):
        np.multiply(x, k, out=out[c])
    return out.T


def _same_lengths(tdms: Any, group: str, names: tuple[str, ...], where: str) -> None:
    try:
        g = tdms[group]
    except KeyError:
        raise SimVitroError(f"{where}: no group {group!r}") from None
    lengths = set()
    for name in names:
        try:
            lengths.add(len(g[name]))
        except KeyError:
            raise SimVitroError(f"{where}: group {group!r} has no channel {name!r}") from None
    if len(lengths) != 1:
        raise SimVitroError(f"{where}: the channels of {group!r} have different lengths {sorted(lengths)}")


# --------------------------------------------------------------------------------------------
# holds
# --------------------------------------------------------------------------------------------
def neutral_level(values: np.ndarray, tol: float) -> float:
    """A trial's neutral level of one DOF: the load most of its holds share (``values``
    ``(n_holds,)``, N or N mm): the mean of the largest cluster of :func:`load_clusters` (ties:
    the cluster of the first hold, where a protocol starts). A hold loads a DOF when its load
    differs from this level; a level other than zero is a preload."""
    clusters = load_clusters(values, tol)
    best = max(clusters, key=lambda c: (len(c), 0 in c))
    return float(np.mean(values[best]))


def load_clusters(values: np.ndarray, tol: float) -> list[list[int]]:
    """Indices of ``values`` grouped where sorted neighbours are at most ``tol`` apart (one
    load level)."""
    order = np.argsort(values, kind="stable")
    out: list[list[int]] = []
    for i in order:
        if out and values[i] - values[out[-1][-1]] <= tol:
            out[-1].append(int(i))
        else:
            out.append([int(i)])
    return out


NEUTRAL_FRACTION = 0.05
"""A hold's load within this fraction of the load range (:data:`HOLD_SCALES` for the events,
laxity's small-load range there) of its trial's neutral level does not load that DOF."""

HOLD_SCALES = np.array([55.0, 55.0, 55.0, 3000.0, 3000.0, 3000.0])
"""Load scales (N, N mm) that make the six generalized forces comparable (the paper's magnitudes)."""


def _moving_mean(x: np.ndarray, w: int, *, step: int = 1) -> np.ndarray:
    """Centred moving mean over ``w`` samples (``np.convolve(x, ones(w)/w, "same")``, by cumsum),
    at every ``step``-th sample (``[::step]`` of it)."""
    if w <= 1:
        return np.asarray(x, dtype=float)[::step].copy()
    c = np.concatenate([[0.0], np.cumsum(x, dtype=float)])
    n = x.shape[0]
    # "same" keeps full-convolution index i + (w - 1) // 2: samples i - w//2 .. i + (w-1)//2
    i = np.arange(0, n, step)
    start = np.clip(i - w // 2, 0, n)
    stop = np.clip(i + (w - 1) // 2 + 1, 0, n)
    return (c[stop] - c[start]) / w


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Half-open ``[start, stop)`` runs of True."""
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    d = np.diff(m)
    return list(zip(np.nonzero(d == 1)[0].tolist(), np.nonzero(d == -1)[0].tolist()))


def detect_holds(
    time_s: np.ndarray,
    f: np.ndarray,
    *,
    commanded: bool,
    min_hold_s: float = DEFAULT_MIN_HOLD_S,
    end_window_s: float = DEFAULT_END_WINDOW_S,
    smooth_s: float = 0.2,
    dt_s: float | None = None,
) -> tuple[list[Hold], list[tuple[float, float]]]:
    """Holds (constant load) and the ramps between them.

    ``f`` ``(n, 6)``: generalized loads in ``JCS_NAMES`` order; the flexion moment is ignored
    (flexion is position-controlled). ``commanded``: ``f`` is the commanded load, a hold is a run of samples where it
    does not change (to 1e-6 of its range). Otherwise ``f`` is the measured load: it is smoothed
    by a ``smooth_s`` moving mean and a sample is steady when every component's slope (in units of
    :data:`HOLD_SCALES` per second) is below a tenth of the 99th-percentile slope; the steady
    runs, less ``smooth_s/2`` at each end, are the holds. Runs shorter than ``min_hold_s`` are
    dropped. The end-of-hold window is the last ``end_window_s`` (at most half the hold).
    ``dt_s``: the median sample interval when the caller has it (else computed).
    """
    t = np.asarray(time_s, dtype=float)
    force_controlled = [k for k in range(6) if JCS_NAMES[k] != "flexion"]
    f = np.asarray(f, dtype=float)
    dt = float(np.median(np.diff(t))) if dt_s is None else float(dt_s)
    if commanded:
        # one force-controlled component at a time (contiguous, in cache): step i -> i+1 is
        # still when every |diff| of f / HOLD_SCALES is within 1e-6 of that component's range
        still = np.ones(f.shape[0] - 1, dtype=bool)
        step = np.empty(f.shape[0] - 1)
        ok = np.empty(f.shape[0] - 1, dtype=bool)
        for k in force_controlled:
            x = f[:, k] / HOLD_SCALES[k]
            tol = 1e-6 * max(float(np.ptp(x)), 1e-12)
            np.subtract(x[1:], x[:-1], out=step)
            np.abs(step, out=step)
            np.less_equal(step, tol, out=ok)
            still &= ok
        runs = [(a, b + 1) for a, b in _runs(still)]  # samples a..b are equal
    else:
        f = f[:, force_controlled] / HOLD_SCALES[force_controlled]
        w = max(int(round(smooth_s / dt)), 1)
        sm = np.column_stack([_moving_mean(f[:, k], w) for k in range(f.shape[1])])
        slope = np.abs(np.gradient(sm, t, axis=0))
        ref = np.percentile(slope, 99, axis=0)
        thr = 0.1 * np.max(ref)
        steady = np.all(slope <= max(thr, 1e-12), axis=1)
        trim = w // 2 + 1
        runs = [(a + trim, b - trim) for a, b in _runs(steady) if b - a > 2 * trim]
    min_n = max(int(math.ceil(min_hold_s / dt)), 2)
    runs = [(a, b) for a, b in runs if b - a >= min_n]
    holds = []
    win = max(int(round(end_window_s / dt)), 1)
    for k, (a, b) in enumerate(runs):
        w0 = max(b - min(win, (b - a) // 2 if (b - a) >= 2 else 1), a)
        holds.append(Hold(index=k, i0=a, i1=b, window_i0=w0, start_s=float(t[a]),
                          end_s=float(t[b - 1]), source="commanded" if commanded else "measured"))
    ramps = [(holds[k].end_s, holds[k + 1].start_s) for k in range(len(holds) - 1)]
    return holds, ramps


__all__ = [
    "SimVitroError",
    "GROUP_KINEMATICS", "GROUP_LOADS", "GROUP_DESIRED", "GROUP_FLEXION", "GROUP_TIMING",
    "CHANNEL_FLEXION", "CHANNEL_DT", "KINEMATIC_CHANNELS", "KINEMATIC_UNITS", "LOAD_CHANNELS",
    "LOAD_UNITS", "LAXITY_DOFS", "CONVENTION_FORMAT", "DEFAULT_CONVENTION", "Convention",
    "load_convention", "Hold", "SimVitroTrial", "DERIVED", "ReadBuffer", "ReadAhead", "check_tdms_segments", "parse_position_offset",
    "parse_specimen_side", "read_trial", "detect_holds", "HOLD_SCALES", "shift_series",
    "estimate_lag", "estimate_lag_ms", "LagEstimate", "neutral_level", "load_clusters", "DEFAULT_LAG_WARN_MS",
]
