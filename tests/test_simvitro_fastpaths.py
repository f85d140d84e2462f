"""The import's fast paths give what the plain ones give: block splitting, parallel reading,
the sign convention's identity/negation shortcuts, the FFT lag correlation."""

from __future__ import annotations

import numpy as np
import pytest

from bench import simvitro_fixture as fx
from recordings import simvitro as sv
from recordings.simvitro_import import TIME_TOLERANCE_NS, _uniform_blocks, read_trials


def _blocks_by_definition(t_ns, max_samples):
    """Greedy runs: each block starts at the first sample not on its predecessor's grid."""
    out, i, n = [], 0, len(t_ns)
    while i < n:
        if i == n - 1:
            out.append((i, n, out[-1][2] if out else 1_000_000))
            break
        per = int(t_ns[i + 1] - t_ns[i])
        j = i + 1
        while j < min(n, i + max_samples) and abs(int(t_ns[j]) - (int(t_ns[i]) + (j - i) * per)) <= TIME_TOLERANCE_NS:
            j += 1
        out.append((i, j, per))
        i = j
    return out


@pytest.mark.parametrize("case", ["uniform", "jitter below tolerance", "one late sample", "rate change"])
def test_uniform_blocks_match_the_definition(case):
    n = 2345
    t = np.arange(n, dtype=np.int64) * 1_000_000
    if case == "jitter below tolerance":
        t = t + np.random.default_rng(1).integers(-400, 400, n)
    elif case == "one late sample":
        t[1000:] += 5_000
    elif case == "rate change":
        t[1500:] = t[1500] + np.arange(n - 1500) * 2_000_000
    got = _uniform_blocks(t, 500)
    assert got == _blocks_by_definition(t, 500)
    assert got[0][0] == 0 and got[-1][1] == n
    assert all(a[1] == b[0] for a, b in zip(got[:-1], got[1:]))


def test_parallel_read_equals_sequential_and_raises_the_first_error(tmp_path):
    knee = fx.FixtureKnee()
    folders = [fx.write_trial(tmp_path, f"t{k}", knee, flex, "AP", hold_s=0.8, ramp_s=0.2)[0]
               for k, flex in enumerate((0.0, 30.0, 60.0))]
    seq = [sv.read_trial(f) for f in folders]
    par = read_trials([str(f) for f in folders], workers=3)
    assert [t.name for t in par] == [t.name for t in seq]
    for a, b in zip(seq, par):
        np.testing.assert_array_equal(a.jcs, b.jcs)
        np.testing.assert_array_equal(a.f_gen, b.f_gen)
        assert a.holds == b.holds
    with pytest.raises(sv.SimVitroError, match="no such file"):
        read_trials([str(folders[0]), str(tmp_path / "missing"), str(folders[1])], workers=3)


def test_convention_shortcuts_equal_the_general_formula():
    x = np.random.default_rng(2).normal(size=(50, 6))
    for doc in (sv.DEFAULT_CONVENTION,
                {**sv.DEFAULT_CONVENTION, "coordinates": {k: [v[0], -1] for k, v in
                                                          sv.DEFAULT_CONVENTION["coordinates"].items()}}):
        conv = sv.Convention.from_dict(doc)
        for idx, signs, fn in ((conv.coordinate_channels, conv.coordinate_signs, conv.coordinates),
                               (conv.load_channels, conv.load_signs, conv.forces)):
            expected = np.column_stack([signs[k] * x[:, idx[k]] for k in range(6)])
            np.testing.assert_array_equal(fn(x), expected)


def test_fft_lag_correlation_finds_a_known_delay():
    """estimate_lag_ms finds a known delay of the motion behind the load (trapezoid ramps)."""
    rate = 1000.0
    t = np.arange(6000) / rate
    load = np.interp(t, [0, 1, 1.5, 2.5, 3, 4, 4.5, 5.5, 6], [0, 0, 50, 50, 0, 0, -50, -50, 0])
    f = np.zeros((t.size, 6))
    f[:, 1] = load
    for lag_ms in (0.0, 23.0, -37.0):
        q = np.zeros((t.size, 6))
        q[:, 1] = np.interp(t - lag_ms * 1e-3, t, load) / 30.0
        got = sv.estimate_lag_ms(t, f, q)
        assert abs(got - lag_ms) <= 5.0, (lag_ms, got)  # the tolerance


@pytest.mark.parametrize("w, step", [(1, 1), (5, 1), (6, 3), (50, 5)])
def test_moving_mean_is_the_same_mode_convolution(w, step):
    x = np.random.default_rng(3).normal(size=1003)
    want = np.convolve(x, np.ones(w) / w, mode="same")[::step]
    np.testing.assert_allclose(sv._moving_mean(x, w, step=step), want, rtol=0, atol=1e-12)


# --------------------------------------------------------------------------------------------
# the import's writer and reader fast paths
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def three_trials(tmp_path_factory):
    root = tmp_path_factory.mktemp("fastwrite")
    knee = fx.FixtureKnee()
    folders = [fx.write_trial(root, f"t{k}", knee, flex, "AP", hold_s=0.8, ramp_s=0.2)[0]
               for k, flex in enumerate((0.0, 30.0, 60.0))]
    return read_trials([str(f) for f in folders], workers=1)


def _chunks(path):
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    with open(path, "rb") as f:
        return [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]


def _mcap_library_records(monkeypatch, RecordingWriter):
    """``RecordingWriter`` with its records written by the mcap library's own ``Writer``
    (level-3 zstd chunks, chunk and data CRCs): the reference for the bytes kneerig writes."""
    from mcap.writer import CompressionType, Writer

    def library_records(self, file):
        return Writer(file, chunk_size=self.chunk_bytes, compression=CompressionType.ZSTD,
                      enable_crcs=True, enable_data_crcs=True)

    monkeypatch.setattr(RecordingWriter, "_new_records", library_records)


def test_parallel_chunk_writer_writes_the_mcap_librarys_bytes(three_trials, tmp_path, monkeypatch):
    """With level-3 zstd (zstandard.compress) the import's parallel mode writes the bytes mcap's
    own ``Writer`` writes for the same records: several chunks, two workers."""
    import zstandard

    from recordings import simvitro_import, writer

    kw = dict(overwrite=True, chunk_bytes=4096, block_samples=40)
    fast = tmp_path / "fast.mcap"
    simvitro_import.write_simvitro_recording(three_trials, fast, compress=zstandard.compress, workers=2, **kw)

    live = writer.RecordingWriter

    def recording_writer(path, *, parallel, compress, workers, **options):
        assert parallel  # the import writes in the parallel mode
        return live(path, **options)

    ref = tmp_path / "ref.mcap"
    with monkeypatch.context() as m:
        _mcap_library_records(m, live)
        m.setattr(writer, "RecordingWriter", recording_writer)
        simvitro_import.write_simvitro_recording(three_trials, ref, **kw)
    assert len(_chunks(ref)) > 5
    assert fast.read_bytes() == ref.read_bytes()


def test_live_writer_writes_the_mcap_librarys_bytes(tmp_path, monkeypatch):
    """A simulated session, whose writer closes a chunk at every flush (each 2 s of the session)
    and when a chunk is full (a small chunk size here), is byte for byte the file mcap's own
    ``Writer`` makes of the same calls."""
    from kneerig.testing import run

    args = ["--rate", "200", "--repeats", "1", "--seed", "5", "--start", "2026-01-02T03:04:05Z"]
    ours, ref = tmp_path / "ours.mcap", tmp_path / "ref.mcap"
    from recordings import writer

    real = writer.RecordingWriter
    monkeypatch.setattr(writer, "RecordingWriter",
                        lambda *a, **kw: real(*a, **{**kw, "chunk_bytes": 20_000}))
    assert run("simulate", "--out", ours, *args).returncode == 0
    with monkeypatch.context() as m:
        _mcap_library_records(m, real)
        assert run("simulate", "--out", ref, *args).returncode == 0
    chunks = _chunks(ref)
    assert len(chunks) > 100 and max(c.uncompressed_size for c in chunks) > 20_000
    assert ours.read_bytes() == ref.read_bytes()


def test_default_compression_changes_only_the_compressed_bytes(three_trials, tmp_path):
    """The import's default zstd level: every chunk decompresses (zstandard) to the bytes of the
    level-3 chunk and matches its CRC (zlib); the summary's counts are the same."""
    import zlib

    import zstandard
    from mcap.reader import make_reader

    from recordings.simvitro_import import write_simvitro_recording

    a, b = tmp_path / "default.mcap", tmp_path / "level3.mcap"
    write_simvitro_recording(three_trials, a, overwrite=True, chunk_bytes=8192, workers=2)
    write_simvitro_recording(three_trials, b, overwrite=True, chunk_bytes=8192,
                             compress=zstandard.compress, workers=1)
    assert a.read_bytes() != b.read_bytes()
    ca, cb = _chunks(a), _chunks(b)
    assert len(ca) == len(cb) > 2
    d = zstandard.ZstdDecompressor()
    for x, y in zip(ca, cb):
        assert x.compression == y.compression == "zstd"
        raw = d.decompress(x.data, max_output_size=x.uncompressed_size)
        assert raw == d.decompress(y.data, max_output_size=y.uncompressed_size)
        assert zlib.crc32(raw) == x.uncompressed_crc == y.uncompressed_crc
    sa, sb = (make_reader(open(p, "rb")).get_summary() for p in (a, b))
    assert sa.statistics == sb.statistics


@pytest.mark.parametrize("n1,n2", [(0, 0), (0, 9), (9, 0), (1, 1), (4097, 3), (70_000, 1_234_567)])
def test_crc32_combine_is_the_crc_of_the_concatenation(n1, n2):
    import zlib

    from recordings.writer import crc32_combine

    rng = np.random.default_rng(n1 + n2)
    a, b = rng.bytes(n1), rng.bytes(n2)
    assert crc32_combine(zlib.crc32(a), zlib.crc32(b), n2) == zlib.crc32(a + b)


def test_streamed_import_writes_the_same_bytes(three_trials, tmp_path):
    """SimVitroImport (chunks built and compressed as each trial is given, the file written at
    the end) writes write_simvitro_recording's bytes and summary for the same trials."""
    from recordings.simvitro_import import SimVitroImport, write_simvitro_recording

    kw = dict(chunk_bytes=4096, block_samples=40, workers=2)
    a, b = tmp_path / "whole.mcap", tmp_path / "streamed.mcap"
    sa = write_simvitro_recording(three_trials, a, overwrite=True, **kw)
    build = SimVitroImport(**kw)
    assert all(build.add(t) for t in three_trials)
    assert build.sources == [s for t in three_trials for s in t.sources]
    sb = build.finish(b, overwrite=True)
    assert len(_chunks(a)) > 5 and a.read_bytes() == b.read_bytes()
    assert {**sa, "path": None} == {**sb, "path": None}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["streamed.mcap", "whole.mcap"]


@pytest.mark.parametrize("first_commanded", [True, False])
def test_commanded_loads_in_some_trials_only(tmp_path, first_commanded):
    """A set where only some trials have Kinetics.JCS.Desired: the CLI (streaming, or after the
    first trial's columns proved wrong, the whole set again) writes write_simvitro_recording's
    bytes: measured loads only, with its warning."""
    from kneerig.testing import run
    from recordings.simvitro_import import write_simvitro_recording

    knee = fx.FixtureKnee()
    folders = [fx.write_trial(tmp_path, f"t{k}", knee, 10.0 * k, "AP", hold_s=0.6, ramp_s=0.2,
                              commanded=(k == 0) == first_commanded)[0] for k in range(3)]
    # (three angles: the same content twice would be imported once)
    out, ref = tmp_path / "cli.mcap", tmp_path / "ref.mcap"
    res = run("import", "simvitro", *map(str, folders), "--out", str(out))
    assert res.returncode == 0, res.stderr
    assert "commanded loads not written for any" in res.stderr
    write_simvitro_recording(read_trials([str(f) for f in folders], workers=1), ref, overwrite=True)
    assert out.read_bytes() == ref.read_bytes()


def test_read_buffer_and_the_file_over_it(tmp_path, monkeypatch):
    """ReadBuffer gives each file's bytes (growing, then reused for a smaller file);
    the file npTDMS reads from it reads, reads into, seeks and tells as io.BytesIO does."""
    import io

    rng = np.random.default_rng(4)
    big, small = tmp_path / "big.bin", tmp_path / "small.bin"
    big.write_bytes(rng.bytes(100_000))
    small.write_bytes(rng.bytes(1234))
    buf = sv.ReadBuffer()
    for p in (small, big, small):
        assert bytes(buf.read(p)) == p.read_bytes()
    with pytest.raises(sv.SimVitroError, match="missing.bin: it does not exist"):
        buf.read(tmp_path / "missing.bin")
    real_fstat = sv.os.fstat

    class Shorter:  # the file grew after its size was taken: every byte is still read
        def __init__(self, st):
            self.st_size, self.st_mode = st.st_size - 1000, st.st_mode

    with monkeypatch.context() as m:
        m.setattr(sv.os, "fstat", lambda fd: Shorter(real_fstat(fd)))
        assert bytes(sv.ReadBuffer().read(big)) == big.read_bytes()
    data = rng.bytes(3000)
    a, b = sv._buffer_file(memoryview(data)), io.BytesIO(data)
    for _ in range(500):
        op = int(rng.integers(0, 3))
        if op == 0:
            n = int(rng.integers(-1, 400))
            assert a.read(n) == b.read(n)
        elif op == 1:
            n = int(rng.integers(0, 400))
            x, y = np.zeros(n, np.uint8), bytearray(n)
            assert a.readinto(x) == b.readinto(y) and x.tobytes() == bytes(y)
        else:
            offset, whence = int(rng.integers(0, 3200)), int(rng.integers(0, 3))
            offset -= {0: 0, 1: min(b.tell(), 1500), 2: 1500}[whence]
            assert a.seek(offset, whence) == b.seek(offset, whence)
        assert a.tell() == b.tell()


def test_read_ahead_gives_each_files_bytes_and_hash_in_turn(tmp_path, monkeypatch):
    """ReadAhead: a prefetched trial's bytes and SHA-256 (hashlib over the file) in its turn,
    for trial folders and bare TDMS files; a prefetch of another path is not used; a missing
    file is reported in its own turn, and a failed read ahead is read again then."""
    import hashlib
    import threading

    knee = fx.FixtureKnee()
    folders = [fx.write_trial(tmp_path, f"t{k}", knee, 0.0, "AP", hold_s=0.6, ramp_s=0.2)[0]
               for k in range(3)]
    tdms = [next((f / "Data").glob("*.tdms")) for f in folders]
    want = [(p.read_bytes(), hashlib.sha256(p.read_bytes()).hexdigest()) for p in tdms]
    ahead = sv.ReadAhead()
    for k in range(3):
        if k + 1 < 3:
            ahead.prefetch(folders[k + 1])
        raw, digest = ahead.read_hashed(tdms[k])
        assert (bytes(raw), digest.result()) == want[k]
    for order in ((0, 2, 1), (1, 0, 1)):  # prefetched: another path, then the same (bare file)
        ahead.prefetch(tdms[order[0]], state_cfg=tmp_path / "State.cfg")
        for k in order[1:]:
            raw, digest = ahead.read_hashed(tdms[k])
            assert (bytes(raw), digest.result()) == want[k]
    ahead.prefetch(tmp_path / "missing.tdms", state_cfg=tmp_path / "State.cfg")  # not started
    ahead.read_hashed(tdms[2])
    with pytest.raises(sv.SimVitroError, match="missing.tdms: it does not exist"):
        ahead.read_hashed(tmp_path / "missing.tdms")
    real_read = sv.ReadBuffer.read

    def fails_ahead(self, path):  # the read ahead fails; the plain read in its turn does not
        if threading.current_thread().name == "kneerig-read-ahead":
            raise sv.SimVitroError("read ahead failed")
        return real_read(self, path)

    with monkeypatch.context() as m:
        m.setattr(sv.ReadBuffer, "read", fails_ahead)
        ahead.prefetch(folders[1])
        ahead.read_hashed(tdms[0])
        raw, digest = ahead.read_hashed(tdms[1])
        assert (bytes(raw), digest.result()) == want[1]
    ahead.close()
    for k, folder in enumerate(folders):  # read_trial with it: the trial read_trial reads alone
        if k + 1 < 3:
            ahead.prefetch(folders[k + 1])
        a, b = sv.read_trial(folder, scratch=ahead), sv.read_trial(folder)
        assert a.sources == b.sources and np.array_equal(a.jcs, b.jcs)
        assert a.holds == b.holds and a.lag_ms == b.lag_ms  # its reused temporaries too


@pytest.mark.parametrize("shift_ms", [0.0, 30.0])
def test_a_non_finite_kinematic_sample_is_refused_with_or_without_shift(tmp_path, shift_ms):
    """A NaN in the first sample of a kinematic channel: the one-pass check (no shift) and the
    check before the interpolation (which never reads that sample when shifted) both refuse it."""
    from nptdms import TdmsFile

    folder, arrays = fx.write_trial(tmp_path, "nan", fx.FixtureKnee(), 0.0, "AP", hold_s=0.6, ramp_s=0.2)
    p = folder / "Data" / "nan_main_processed.tdms"
    arrays = dict(arrays)
    arrays["kin_channels"] = arrays["kin_channels"].copy()
    arrays["kin_channels"][0, 1] = np.nan
    fx.write_tdms(p, arrays)
    assert np.isnan(TdmsFile.read(str(p))["State.Knee JCS"]["Knee JCS Posterior"][0])
    with pytest.raises(sv.SimVitroError, match="Knee JCS Posterior has 1 non-finite"):
        sv.read_trial(folder, shift_ms=shift_ms)


def test_a_failed_write_is_one_line_and_leaves_nothing(tmp_path, monkeypatch):
    """The disk fills while the recording is written: one line naming the cause, no output and
    no temporary file left behind."""
    import errno
    import os

    from kneerig.testing import run
    from recordings import writer

    folder, _ = fx.write_trial(tmp_path, "t", fx.FixtureKnee(), 0.0, "AP", hold_s=0.6, ramp_s=0.2)
    out_dir = tmp_path / "out"
    out_dir.mkdir()

    class FillsUp:  # a file that takes the magic, header and metadata, then is full
        def __init__(self, f):
            self.f, self.n = f, 0

        def write(self, data):
            self.n += 1
            if self.n > 4:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            return self.f.write(data)

        def __getattr__(self, name):
            return getattr(self.f, name)

    monkeypatch.setattr(writer, "open", lambda path, mode: FillsUp(open(path, mode)), raising=False)
    res = run("import", "simvitro", str(folder), "--out", str(out_dir / "x.mcap"))
    code = res.returncode
    err = res.stderr.strip().splitlines()
    assert code not in (0, None) and len(err) == 1 and "no space left on device" in err[0], err
    assert os.listdir(out_dir) == []


def test_derived_forces_equal_the_stored_ones(tmp_path):
    """read_trial leaves f_gen / f_gen_commanded to be derived when used: they then equal the
    convention applied to the load channels, and hold_means (which uses only the window before
    they exist) gives bit for bit what a trial holding the full arrays gives."""
    import dataclasses

    folder, _ = fx.write_trial(tmp_path, "t", fx.FixtureKnee(), 30.0, "IE", hold_s=0.8, ramp_s=0.2)
    tr = sv.read_trial(folder)
    assert tr._stored("f_gen") is sv.DERIVED and tr._stored("f_gen_commanded") is sv.DERIVED
    means = [tr.hold_means(h) for h in tr.holds]
    assert tr._stored("f_gen") is sv.DERIVED  # not built by hold_means
    explicit = dataclasses.replace(tr, f_gen=-tr.loads, f_gen_commanded=-tr.commanded)
    assert explicit._stored("f_gen") is not sv.DERIVED
    np.testing.assert_array_equal(tr.f_gen, -tr.loads)
    np.testing.assert_array_equal(tr.f_gen_commanded, -tr.commanded)
    for h, m in zip(tr.holds, means):
        for key, value in explicit.hold_means(h).items():
            assert np.array_equal(m[key], value), key
    with pytest.raises(ValueError, match="cannot be derived"):
        dataclasses.replace(tr, commanded=None, f_gen_commanded=sv.DERIVED)
