"""Imported by the forkserver of :class:`tests.helpers.Forked` before it forks any command: the
modules a command would import on its own (its stage, the CLI registrars, mcap's writer and
compressors, the protobuf runtime), so that each forked command starts with them loaded.

Only modules that start no thread on import (numpy's BLAS pool excepted, which handles fork):
rerun and pandas/pyarrow stay with the commands that need them.
"""

from __future__ import annotations

import lz4.frame  # noqa: F401
import mcap.writer  # noqa: F401
import zstandard  # noqa: F401

import acquisition.simulate  # noqa: F401
import kneerig.outputs  # noqa: F401
import recordings.check  # noqa: F401
import recordings.recover  # noqa: F401
import reduction.identify  # noqa: F401
import reduction.report  # noqa: F401
import tests.helpers  # noqa: F401
from kneerig.cli import build_parser
from recordings.recording_format import message_classes

build_parser()  # imports every command's registrar module
message_classes()  # the protobuf runtime and kneerig's message classes
