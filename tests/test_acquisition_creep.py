"""The simulator's creep advanced block by block equals one long advance and the closed form.

The closed form is computed here: after steps ``dq_j`` of the static target at times ``t_j``,
``q(t) = q_s(t) - sum_j sum_i a_i dq_j exp(-(t - t_j) / tau_i)`` (``recordings/README.md`` and
:mod:`acquisition.specimen`). Block lengths are chosen not to divide the hold.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from recordings import recording_format as rf
from acquisition.engine import RunEngine
from acquisition.protocol import ProtocolPlan, generate_plan
from acquisition.simulate import SimulationOptions, prepare_simulation
from acquisition.specimen import CreepModel, ViscoelasticKnee

DT = 0.01  # s (100 Hz)
# steps of the static target (sample index, target q): load, hold, removal, a second load
STEPS = [(0, np.array([2.0, -0.4, 0.1, 0.01, -0.003, 0.02])), (150, np.zeros(6)),
         (200, np.array([-1.0, 0.7, 0.0, -0.02, 0.0, 0.005])), (350, np.zeros(6))]
N_TOTAL = 420


def closed_form(creep: CreepModel, steps, n_total: int, dt: float) -> np.ndarray:
    """``q`` at samples ``0 .. n_total - 1`` ``(n_total, 6)`` by superposition of the steps."""
    a, tau = np.array(creep.amplitudes), np.array(creep.time_constants_s)
    t = np.arange(n_total) * dt
    q = np.zeros((n_total, 6))
    previous = np.zeros(6)
    for k0, target in steps:
        dq = target - previous
        after = t >= t[k0]
        lag = (a[None, :] * np.exp(-(t[after, None] - t[k0]) / tau)).sum(axis=1)
        q[after] += np.outer(1.0 - lag, dq)
        previous = target
    return q


def advance_in_pieces(creep: CreepModel, steps, n_total: int, dt: float, piece) -> np.ndarray:
    """The specimen stepped at ``steps``, advanced in pieces of ``piece(k)`` samples."""
    knee = ViscoelasticKnee(creep=creep)
    bounds = [k for k, _ in steps] + [n_total]
    out = []
    for (k0, target), k1 in zip(steps, bounds[1:]):
        knee.set_target(target)
        k = k0
        while k < k1:
            n = min(piece(k), k1 - k)
            out.append(knee.advance(n, dt))
            k += n
    return np.concatenate(out)


@pytest.mark.parametrize("block", [1, 7, 13, 40, 149, 151, 1000])
def test_creep_in_blocks_equals_one_long_advance_and_the_closed_form(block):
    creep = CreepModel()
    assert 150 % block or block == 1  # the hold (150 samples) is not a multiple of the block
    whole = advance_in_pieces(creep, STEPS, N_TOTAL, DT, lambda k: 10**9)  # one call per step
    blocks = advance_in_pieces(creep, STEPS, N_TOTAL, DT, lambda k: block)
    expected = closed_form(creep, STEPS, N_TOTAL, DT)
    scale = np.abs(expected).max(axis=0)
    np.testing.assert_allclose(whole, expected, rtol=0, atol=1e-13 * scale.max())
    np.testing.assert_allclose(blocks, whole, rtol=0, atol=1e-13 * scale.max())
    # the creep is there to be checked: the response lags the step by the creep share
    assert whole[0, 0] == pytest.approx(2.0 * (1 - sum(creep.amplitudes)))


@settings(max_examples=60, deadline=None)
@given(amplitudes=st.lists(st.floats(0.0, 0.3), min_size=1, max_size=3),
       taus=st.lists(st.floats(0.005, 20.0), min_size=3, max_size=3),
       pieces=st.lists(st.integers(1, 97), min_size=1, max_size=12),
       dt=st.sampled_from([1e-3, 0.01, 0.05]))
def test_creep_in_random_pieces_equals_the_closed_form(amplitudes, taus, pieces, dt):
    creep = CreepModel(amplitudes=tuple(amplitudes), time_constants_s=tuple(taus[:len(amplitudes)]))
    got = advance_in_pieces(creep, STEPS, N_TOTAL, dt, lambda k: pieces[k % len(pieces)])
    expected = closed_form(creep, STEPS, N_TOTAL, dt)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12 * np.abs(expected).max())


class _Sink:
    """Stands in for the recording writer: keeps the blocks the engine writes, in memory."""

    broken = False

    def __init__(self) -> None:
        self.volts: dict[str, list[np.ndarray]] = {t: [] for t in rf.SAMPLE_TOPICS}

    def write_block(self, topic, *, sequence, t0_ns, period_ns, volts) -> None:
        self.volts[topic].append(np.array(volts))

    def write_event(self, event) -> None:
        pass

    def maybe_flush(self, t_ns) -> None:
        pass

    def flush(self, t_ns) -> None:
        pass

    def close(self) -> None:
        pass

    def abandon(self) -> None:
        pass


def _session(max_piece: int, block: int) -> dict[str, np.ndarray]:
    plan = ProtocolPlan(load_order=(0, 4), repeats=1, settle_s=1.0, baseline_s=0.5, hold_s=1.5,
                        recovery_s=0.53)
    prep = prepare_simulation(SimulationOptions(seed=4, rate_hz=100.0, noise="paper", plan=plan))
    # creep, misalignment and compliance scatter as in the paper model, no ADC (so that the
    # comparison is to rounding, not to a quantization step)
    prep.rig.noise = replace(prep.rig.noise, pot_adc=None, bridge_adc=None)
    sink = _Sink()
    engine = RunEngine(prep.rig, sink, rate_hz=100.0, block_samples=block, start_ns=prep.start_ns,
                       max_piece=max_piece)
    assert engine.run(generate_plan(plan)).status == "completed"
    return {t: np.concatenate(v) for t, v in sink.volts.items()}


def test_simulated_session_in_block_sized_pieces_equals_one_piece_per_step():
    """The whole rig (creep, ISL inverse kinematics, load cell) advanced in pieces of 37
    samples (as in realtime mode, where each rig call is one block) gives the samples of one
    call per protocol step, both series, to rounding."""
    block = 37  # the hold (150), baseline (50), recovery (53) and settle (100) are not multiples
    pieces = _session(max_piece=block, block=block)
    whole = _session(max_piece=10**6, block=block)
    for topic in rf.SAMPLE_TOPICS:
        assert pieces[topic].shape == whole[topic].shape
        np.testing.assert_allclose(pieces[topic], whole[topic], rtol=0, atol=1e-9)
    # and the pot voltages do creep during a hold (the comparison is not of constants)
    pot = whole[rf.TOPIC_ISL]
    hold = pot[150:300, 0]
    assert np.ptp(np.diff(hold)) > 1e-6
