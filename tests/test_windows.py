"""reduction.windows: window sums against the mean of the samples selected by their times."""

from __future__ import annotations

import numpy as np
import pytest

from reduction.windows import RecentBlocks, WindowSum


def _blocks(rng, *, n_blocks=12, n=50, period=1_000_000, t0=5_000_123):
    out = []
    for k in range(n_blocks):
        out.append((k, t0 + k * n * period, period, rng.normal(size=(n, 6)), rng.normal(size=(n, 6))))
    return out


def _brute(blocks, a, b, stream):
    t = np.concatenate([b0[1] + b0[2] * np.arange(b0[3].shape[0]) for b0 in blocks])
    v = np.concatenate([b0[3 + stream] for b0 in blocks])
    sel = (t >= a) & (t < b)
    return v[sel].mean(0), int(sel.sum())


@pytest.mark.parametrize("a_off,b_off", [(0, 1), (123_456, 387_654_321), (49_999_999, 50_000_001)])
def test_streamed_window_is_the_mean_of_the_samples_inside(a_off, b_off):
    rng = np.random.default_rng(a_off)
    blocks = _blocks(rng)
    a = blocks[2][1] + a_off
    b = a + b_off
    recent = RecentBlocks(keep_ns=10**12)
    for blk in blocks[:4]:
        recent.add(*blk)
    w = recent.open(WindowSum(a, b, keep_pieces=True))  # opened late: the ring feeds it
    for blk in blocks[3:]:  # block 3 again (counted once), then live
        recent.add(*blk)
    for stream in (0, 1):
        mean, n = _brute(blocks, a, b, stream)
        assert w.n == n
        np.testing.assert_allclose(w.mean()[stream], mean, rtol=1e-12, atol=1e-12)
    assert sum(p[-1] for p in w.pieces) == w.n
    np.testing.assert_allclose(sum(p[1] * p[-1] for p in w.pieces) / w.n, w.mean()[0], rtol=1e-12)
    assert w.complete


def test_over_takes_each_block_once_in_any_order():
    rng = np.random.default_rng(7)
    blocks = _blocks(rng)
    a, b = blocks[1][1] + 10, blocks[6][1] + 3_000_000
    w = WindowSum.over(list(reversed(blocks)) + blocks[2:5], a, b)
    mean, n = _brute(blocks, a, b, 0)
    assert w.n == n and len(w.sums) == 1
    np.testing.assert_allclose(w.mean()[0], mean, rtol=1e-12)


def test_a_window_the_ring_has_dropped_is_incomplete():
    rng = np.random.default_rng(3)
    blocks = _blocks(rng)
    recent = RecentBlocks(keep_ns=60_000_000)  # a little more than one block
    for blk in blocks[:8]:
        recent.add(*blk)
    w = recent.open(WindowSum(blocks[2][1], blocks[3][1]))
    assert w.n == 0 and not w.complete
    with pytest.raises(ValueError):
        w.mean()


def test_negative_sequence_numbers_count():
    """Live previews are numbered -1, -2, ...: each is a block of its own."""
    rng = np.random.default_rng(11)
    blocks = [(-(k + 1), *b[1:]) for k, b in enumerate(_blocks(rng))]
    a, b = blocks[0][1], blocks[-1][1] + 1
    w = WindowSum.over(blocks, a, b)
    mean, n = _brute(blocks, a, b, 0)
    assert w.n == n > 0
    np.testing.assert_allclose(w.mean()[0], mean, rtol=1e-12)
