"""recordings/recover.py: the repaired file is written by the project's record writer
(:func:`recordings.writer.mcap_records`); its bytes are those mcap's own ``Writer`` writes for
the same calls, and mcap's reader, CRCs checked, reads every message of it."""

from __future__ import annotations

import pytest

from kneerig.testing import run


def _damaged(source, tmp_path, damage):
    data = bytearray(source.read_bytes())
    if damage == "a flipped byte in a chunk":  # the middle of the second chunk's compressed records
        import struct

        pos, chunks = 8, []
        while pos + 9 <= len(data) and len(chunks) < 2:
            op, length = struct.unpack_from("<BQ", data, pos)
            if op == 0x06:
                chunks.append((pos, length))
            pos += 9 + length
        at, length = chunks[1]
        data[at + 9 + length // 2] ^= 0x10
    elif damage == "cut off":
        data = data[: len(data) * 3 // 4]
    path = tmp_path / "in.mcap"
    path.write_bytes(bytes(data))
    return path


@pytest.mark.parametrize("damage", ["none", "a flipped byte in a chunk", "cut off"])
def test_recover_writes_the_bytes_mcaps_own_writer_writes(small_recording, tmp_path, monkeypatch,
                                                         damage):
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    from recordings import writer
    from recordings.writer import DEFAULT_CHUNK_BYTES

    src = _damaged(small_recording, tmp_path, damage)
    ours, ref = tmp_path / "ours.mcap", tmp_path / "ref.mcap"
    code = run("recover", src, "--out", ours).returncode
    monkeypatch.setattr(writer, "mcap_records", lambda f: Writer(
        f, chunk_size=DEFAULT_CHUNK_BYTES, compression=CompressionType.ZSTD, enable_crcs=True,
        enable_data_crcs=True))
    assert run("recover", src, "--out", ref).returncode == code
    assert code == (0 if damage == "none" else 3)
    assert ours.read_bytes() == ref.read_bytes()
    with open(ours, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        n = sum(1 for _ in reader.iter_messages())
        assert n == reader.get_summary().statistics.message_count > 0
