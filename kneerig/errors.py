"""The one exception hierarchy of kneerig.

Every error a user can cause (bad file, bad option, damaged recording, singular data) is a
:class:`KneerigError`. The console script prints ``str(error)`` as one line on stderr and exits
with :attr:`KneerigError.exit_code` (2 for bad input). Messages name the offending value.

Stages may subclass these for their own failures; they never raise bare ``ValueError`` at a
user's input.
"""

from __future__ import annotations


class KneerigError(Exception):
    """Base class of every error kneerig raises on purpose."""

    exit_code: int = 2

    def __init__(self, message: str) -> None:
        # one line, always: a message is printed as-is on stderr
        super().__init__(" ".join(str(message).split()))


class BadInputError(KneerigError):
    """An option, argument or input value is out of its domain."""


class OptionError(BadInputError):
    """An option's value is out of its domain. The message names the option by its field name
    (``window_s must be ...``: the API's keyword); the command line names it by its flag
    (:meth:`shown`, with the flag of the field's ``dest``): the one mapping of field to flag."""

    def __init__(self, field: str, problem: str) -> None:
        self.field, self.problem = field, " ".join(str(problem).split())
        super().__init__(f"{field} {self.problem}")

    def shown(self, name: str) -> str:
        """The message with the option named ``name`` (e.g. its flag)."""
        return f"{name} {self.problem}"


class BadValueError(BadInputError):
    """A value (number, vector, point list) is not what it must be: a bool or a string where a
    number belongs, non-finite, negative, the wrong length (:mod:`kneerig.validate`)."""


class BadFileError(BadInputError):
    """A file cannot be read, parsed, or lacks what it must contain."""


class StiffnessError(BadInputError):
    """A stiffness matrix is not 6x6, not finite, not symmetric or not positive definite."""


class SingularDataError(BadInputError):
    """Measured data do not determine the quantity asked for (e.g. a singular U)."""


class RecordingError(BadFileError):
    """A recording is not a kneerig MCAP file, or is missing a channel, record or event."""


class DamagedRecordingError(RecordingError):
    """A recording is damaged (truncated, bad CRC, garbage); ``recovered`` tells what survived."""


class CalibrationError(BadFileError):
    """An ISL calibration session or calibration file cannot be used (too few poses, a pose
    outside the workspace, a saturated potentiometer, a malformed file)."""


class LinkageMismatchError(CalibrationError):
    """A calibration file is for another linkage (serial or drawing hash differ)."""


class OutputExistsError(BadInputError):
    """An output path exists and ``--force`` was not given."""


class OutputError(KneerigError):
    """An output cannot be written (unwritable, disk full, vanished directory)."""


class OutputBusyError(OutputError):
    """Another kneerig process is writing the same output."""


class ViewerError(KneerigError):
    """The rerun viewer could not be started, or closed before the stream was sent."""

    exit_code = 1


class AcquisitionError(KneerigError):
    """Acquisition had to stop (a lost sink, a failing disk write). Not the user's input."""

    exit_code = 1


__all__ = [
    "KneerigError",
    "BadInputError",
    "BadValueError",
    "BadFileError",
    "StiffnessError",
    "SingularDataError",
    "RecordingError",
    "DamagedRecordingError",
    "CalibrationError",
    "LinkageMismatchError",
    "OutputExistsError",
    "OutputError",
    "OutputBusyError",
    "ViewerError",
    "AcquisitionError",
]
