"""kneerig.inputs: the one opener of a user's input files (recordings, JSON inputs, TDMS trials).

Adversarial inputs: a FIFO given as a recording would block ``identify`` for ever (nothing
writes to it); a device never ends; a directory, a missing file and an unreadable file each
give one line. Each case runs through the commands a lab runs, not only the function."""

from __future__ import annotations

import hashlib
import os
import stat

import pytest

from kneerig.errors import BadFileError, BadInputError, RecordingError
from kneerig.inputs import file_kind, open_input, sha256_file
from kneerig.testing import run


def test_sha256_file_equals_hashlib_on_the_whole_bytes(tmp_path):
    data = os.urandom(3 * (1 << 20) + 12345)  # spans several 1 MiB blocks and a partial one
    p = tmp_path / "x.bin"
    p.write_bytes(data)
    assert sha256_file(p) == hashlib.sha256(data).hexdigest()


@pytest.mark.parametrize("make, why", [
    (lambda p: None, "it does not exist"),
    (lambda p: p.mkdir(), "it is a directory"),
    (lambda p: os.mkfifo(p), "it is a FIFO, not a regular file"),
])
def test_open_input_refuses_in_one_line(tmp_path, make, why):
    p = tmp_path / "in"
    make(p)
    with pytest.raises(RecordingError) as info:
        open_input(p, label=f"{p}: cannot open recording", error=RecordingError)
    assert str(info.value) == f"{p}: cannot open recording: {why}"


def test_open_input_reports_an_unreadable_file(tmp_path):
    if os.geteuid() == 0:
        pytest.skip("root reads a mode-000 file")
    p = tmp_path / "secret"
    p.write_bytes(b"x")
    p.chmod(0)
    with pytest.raises(BadInputError, match="it cannot be read"):
        open_input(p, label=str(p))


def test_file_kind_names_each_non_regular_mode():
    assert file_kind(stat.S_IFIFO | 0o644) == "a FIFO"
    assert file_kind(stat.S_IFCHR | 0o644) == "a character device"
    assert file_kind(stat.S_IFDIR | 0o755) == "a directory"


def test_the_opened_file_reads_blocking_and_whole(tmp_path):
    p = tmp_path / "x"
    p.write_bytes(b"abc" * 1000)
    with open_input(p, label="x") as fh:
        assert os.get_blocking(fh.fileno()) and fh.read() == b"abc" * 1000


@pytest.mark.parametrize("argv_of", [
    lambda fifo, tmp: ["identify", fifo],
    lambda fifo, tmp: ["info", fifo],
    lambda fifo, tmp: ["check", fifo],
    lambda fifo, tmp: ["replay", fifo, "--save", tmp / "o.rrd"],
    lambda fifo, tmp: ["model", "predict", "--stiffness", fifo, "--fx", "10"],
])
def test_a_fifo_as_input_is_refused_not_read(tmp_path, argv_of):
    """Nothing writes to the FIFO: reading it would block for ever. Each command exits 2 at once."""
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    code, _out, err = run(*argv_of(fifo, tmp_path))
    err = err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "FIFO, not a regular file" in err[0], err
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode) and sorted(os.listdir(tmp_path)) == ["pipe"]


def test_a_json_input_that_is_a_fifo_names_the_option(tmp_path):
    from kneerig.jsonio import load_json_file

    fifo = tmp_path / "g.json"
    os.mkfifo(fifo)
    with pytest.raises(BadFileError, match=r"^--geometry '.*g\.json': it is a FIFO, not a regular file$"):
        load_json_file(fifo, what="--geometry")
