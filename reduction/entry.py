"""The one library entry that identifies whatever recording it is given.

``kneerig identify``, :func:`kneerig.identify` and ``kneerig batch identify`` all call
:func:`identify_any`; they differ only in how they print or write its :class:`Reduction`.

What is done follows the recording's declared kind (:func:`recording_kind`, from its ``session``
record): a voltage session is reduced to a stiffness (:func:`reduction.identify.identify_recording`);
a recording written by ``kneerig import simvitro`` (``session.simvitro.format`` is
:data:`recordings.simvitro_import.IMPORT_FORMAT`) to the tangent stiffness per flexion angle
(:func:`reduction.laxity.identify_laxity`). Damaged or cut-off files meet the same warnings and
refusals whichever door they came through, since the doors share this code.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from typing import Any, Literal

from kneerig.errors import BadInputError
from reduction.options import IdentifyOptions

Kind = Literal["stiffness", "laxity"]
KINDS: tuple[str, ...] = ("stiffness", "laxity")

VOLTS_ONLY_FIELDS: tuple[str, ...] = tuple(
    f.name for f in dataclasses.fields(IdentifyOptions) if f.name not in ("calibration_file", "validate_crcs"))
""":class:`IdentifyOptions` fields that set the volts reduction: ignored (and named) on an imported
recording. ``calibration_file`` is refused instead; CRCs are always checked there."""


@dataclass
class Reduction:
    """What :func:`identify_any` found.

    Attributes
    ----------
    kind : {"stiffness", "laxity"}
    document : dict
        The result document (what ``kneerig identify --json`` prints and ``--out`` writes).
    identification : reduction.identify.Identification or None
        The stiffness reduction's full record (``kind == "stiffness"``).
    laxity : reduction.laxity.LaxityResult or None
        The laxity reduction's result (``kind == "laxity"``).
    note : str or None
        What to tell the user about the choice made (an imported recording).
    ignored : list of str
        :class:`IdentifyOptions` fields set away from their defaults that this kind ignores.
    session : dict or None
        The recording's ``session`` record, as the pass read it (None: none readable).
    """

    kind: str
    document: dict[str, Any]
    identification: Any = None
    laxity: Any = None
    note: str | None = None
    ignored: list[str] = field(default_factory=list)
    session: dict[str, Any] | None = None

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {self.kind!r}")
        if (self.kind == "stiffness") != (self.identification is not None):
            raise ValueError("a stiffness reduction carries its identification, and only it")
        if (self.kind == "laxity") != (self.laxity is not None):
            raise ValueError("a laxity reduction carries its laxity result, and only it")

    @property
    def warnings(self) -> list[str]:
        return list(self.document.get("warnings", []))


def kind_of_session(session: Any) -> Kind:
    """The reduction a recording's ``session`` record declares
    (:func:`recordings.kinds.session_kind`)."""
    from recordings.kinds import session_kind

    return session_kind(session)  # type: ignore[return-value]


def read_session(path: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The ``session`` record of the recording at ``path`` (a path or an
    :class:`recordings.walker.OpenedRecording`), read alone: it is the first record of every
    kneerig recording, so a cut-off file whose channels were never written still has it. None
    when the file has no readable session record (its reader then refuses it with the reader's
    own message)."""
    from kneerig.errors import KneerigError
    from recordings import recording_format as rf
    from recordings.reader import RecordingReader

    # only the first records are read (whole_file=False: a chunk reached is checked by its own
    # CRC, the data section is not proven up front); the pass that reduces the file checks
    # every byte
    reader = RecordingReader(path, skip_undecodable=True, whole_file=False)
    it = iter(reader)
    try:
        for item in it:
            if rf.METADATA_SESSION in reader.metadata or type(item) is tuple:
                break
    except (KneerigError, OSError, ValueError):
        return None
    finally:
        close = getattr(it, "close", None)
        if close is not None:
            close()
    session = reader.metadata.get(rf.METADATA_SESSION)
    return session if isinstance(session, dict) else None


def recording_kind(path: str | os.PathLike[str]) -> Kind:
    """:func:`kind_of_session` of :func:`read_session`: a file without a readable session record
    is a ``stiffness`` one."""
    return kind_of_session(read_session(path))


def identify_any(path: str | os.PathLike[str], *, options: IdentifyOptions | None = None) -> Reduction:
    """Identify the recording at ``path`` by the reduction its kind declares.

    The file is opened once (:class:`recordings.walker.OpenedRecording`): its kind, the
    reduction and its SHA-256 all read that one mapping.

    Parameters
    ----------
    path : str or os.PathLike
    options : IdentifyOptions, optional
        Default: every field at its default. On an imported recording ``calibration_file`` is
        refused and the other volts-reduction fields are ignored (listed in ``Reduction.ignored``).

    Returns
    -------
    Reduction

    Raises
    ------
    kneerig.errors.KneerigError
        A user-caused failure (bad or damaged file, missing data, a singular U), one line.
    """
    from recordings.walker import OpenedRecording

    if options is None:
        options = IdentifyOptions()
    with OpenedRecording(path) as recording:
        session = read_session(recording)
        if kind_of_session(session) == "laxity":
            return _identify_imported(recording, options, session)
        from reduction.identify import identify_recording, result_to_dict

        identification = identify_recording(recording, options=options)
    return Reduction(kind="stiffness", document=result_to_dict(identification),
                     identification=identification, session=session)


def _identify_imported(recording: Any, options: IdentifyOptions,
                       session: dict[str, Any] | None) -> Reduction:
    from kneerig.version import __version__
    from reduction.laxity_recording import IDENTIFY_NOTE, laxity_recording

    if options.calibration_file is not None:
        raise BadInputError("a calibration file does not apply to an imported simVITRO recording (its "
                            "joint coordinates are not volts); use `kneerig laxity` / `kneerig replay`")
    default = IdentifyOptions()
    ignored = [name for name in VOLTS_ONLY_FIELDS
               if _plain(getattr(options, name)) != _plain(getattr(default, name))]
    result = laxity_recording(recording)  # a trial cut off in the file: left out, named in its warnings
    doc = {"reduction": "laxity", "note": IDENTIFY_NOTE, **result.to_dict()}
    # what the stiffness document's provenance records too (a batch keys its cache on the hash)
    doc["provenance"] = {"input_file": str(recording), "input_sha256": recording.sha256(),
                         "reduction": "laxity", "software": "kneerig", "software_version": __version__}
    return Reduction(kind="laxity", document=doc, laxity=result, note=IDENTIFY_NOTE, ignored=ignored,
                     session=session)


def _plain(value: Any) -> Any:
    return [float(v) for v in value] if isinstance(value, (list, tuple)) else value


__all__ = ["identify_any", "Reduction", "read_session", "recording_kind", "kind_of_session", "KINDS", "VOLTS_ONLY_FIELDS"]
