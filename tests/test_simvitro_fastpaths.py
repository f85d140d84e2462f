"""The import's fast paths give what the plain ones give: block splitting, parallel reading,
the sign convention's identity/negation shortcuts, the FFT lag correlation."""

from __future__ import annotations

import numpy as np
import pytest

from tests import simvitro_fixture as fx
from recordings import simvitro as sv
from recordings.import_cli import TIME_TOLERANCE_NS, _uniform_blocks, read_trials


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
