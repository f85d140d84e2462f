"""The live view's settled marker against the true creep crossing.

A small session in-process (1 kHz, the paper's magnitudes and noise, two loads): ``simulate``,
then ``follow --save``; the markers are read back from the .rrd and compared with the time the
loaded dof's TRUE creep rate falls below the reduction's threshold, from ``simulation_truth``
alone (:func:`tests.helpers.true_creep_crossings`, independent of :mod:`reduction.live`).
"""

from __future__ import annotations

from tests.helpers import settled_vs_truth

BLOCK_S = 0.5  # simulate's default --block-s: "within one block"
HOLD_S = 6.0


def test_settled_marker_within_one_block_of_the_true_crossing_at_paper_magnitudes(tmp_path):
    """Loads fx then fz (fz: a 0.4 mm step whose creep rate crosses 0.01 mm/s 1.7 s after the
    load; fx: the session's first load, 4.5 s). Each marker comes from the creep model shared
    by all dofs and steps, within one block of the truth (seeds 1-7 all pass). The per-load fit
    before it put no fx marker within the 6 s hold (this test fails on it), and was late by
    0.85-1.9 s for fz on all 12 seeds of ``bench/bench_live.py --cues-seeds 12 --cues-only``."""
    rows = settled_vs_truth(tmp_path, "0,2", 5, hold_s=HOLD_S)  # one marker per load
    assert [d for d, _t0, _m, _c in rows] == [0, 2]
    for d, t0, m, crossing in rows:
        assert crossing - t0 > 1.5  # a real wait, not an instant
        assert abs(m - crossing) <= BLOCK_S, (d, m - t0, crossing - t0)
