"""Reading a saved .rrd back with rerun's own reader (``rerun.chunk.RrdReader`` + pyarrow)."""

from __future__ import annotations

from collections import defaultdict


def read_rrd(path):
    """entity path -> list of (static, pyarrow.RecordBatch), via ``rerun.chunk.RrdReader``."""
    from rerun.chunk import RrdReader

    out = defaultdict(list)
    for chunk in RrdReader(str(path)).stream():
        out[chunk.entity_path].append((chunk.is_static, chunk.to_record_batch()))
    return out
