"""Imported by the forkserver of :class:`tests.helpers.Forked` before it forks any command: the
modules a command would import on its own (its stage, the CLI registrars, mcap's writer and
compressors, the protobuf runtime), so that each forked command starts with them loaded.

Only modules that start no thread on import (numpy's BLAS pool excepted, which handles fork):
rerun stays with the commands that need it (its runtime's threads start on import). pandas and
pyarrow are here (rerun's first string column imports pandas through pyarrow: 0.2-0.4 s in every
command that opens a rerun stream) with pyarrow's jemalloc told to start no background thread;
the last lines check that no thread but the BLAS pool's was started.
"""

from __future__ import annotations

import os

_ARROW_CONF = "JE_ARROW_MALLOC_CONF"
_conf_before = os.environ.get(_ARROW_CONF)
# read once, when pyarrow loads jemalloc; the user's own settings kept (the last value of an
# option wins)
os.environ[_ARROW_CONF] = ",".join(filter(None, (_conf_before, "background_thread:false")))
import pandas  # noqa: E402, F401
import pyarrow  # noqa: E402, F401

if _conf_before is None:
    del os.environ[_ARROW_CONF]
else:
    os.environ[_ARROW_CONF] = _conf_before

import lz4.frame  # noqa: E402, F401
import mcap.writer  # noqa: E402, F401
import zstandard  # noqa: E402, F401

import acquisition.simulate  # noqa: E402, F401
import kneerig.outputs  # noqa: E402, F401
import recordings.check  # noqa: E402, F401
import recordings.recover  # noqa: E402, F401
import reduction.identify  # noqa: E402, F401
import reduction.report  # noqa: E402, F401
from kneerig.cli import shared_parser  # noqa: E402
from recordings.recording_format import message_classes  # noqa: E402

shared_parser()  # imports every command's registrar module; main's parser, built once here
message_classes()  # the protobuf runtime and kneerig's message classes


import threading  # noqa: E402

from tests.helpers import threads_of  # noqa: E402

if threading.active_count() != 1:  # a Python thread started by an import
    raise RuntimeError("the test forkserver must start no thread before it forks: "
                       f"{[t.name for t in threading.enumerate()]}")
if os.path.isdir("/proc/self/task"):
    # native threads: the BLAS pool's workers carry the interpreter's name, and numpy's pool
    # (OPENBLAS_NUM_THREADS, at most one per core) is the only one allowed; a named one
    # (jemalloc_bg_thd, a tokio-rt-worker) would be missing in every forked command
    with open("/proc/self/comm") as _f:
        _main_name = _f.read().strip()
    _names = [name for name, _state in threads_of("self")]
    _others = [n for n in _names if n != _main_name]
    if _others or len(_names) > (os.cpu_count() or 1):
        raise RuntimeError(f"the test forkserver must start no thread before it forks: {_names}")
