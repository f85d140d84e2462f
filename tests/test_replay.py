"""``kneerig replay``: the saved .rrd read back with rerun's own reader (no viewer, no server)."""

from __future__ import annotations

import functools
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from bench.common import read_rrd
from bench.common import rrd_timed as _rrd_timed
from kneerig.testing import run
from tests.helpers import refused

REC = Path(__file__).resolve().parents[1] / "recordings" / "loch1992_reference.mcap"

NS = 1_000_000_000
_TIMED: dict[int, tuple[object, dict]] = {}


def rrd_timed(ents, entity, name="Scalars:scalars"):
    """:func:`tests.helpers.rrd_timed`, converted once per (rrd, entity, component): the module's
    tests read the same columns of the two fixtures' .rrd files (each entry keeps its rrd alive,
    so an id is never reused)."""
    _, done = _TIMED.setdefault(id(ents), (ents, {}))
    if (entity, name) not in done:
        done[entity, name] = _rrd_timed(ents, entity, name)
    t, vals = done[entity, name]
    return t, list(vals)


@functools.lru_cache(maxsize=None)
def samples(rec):
    """``(session start ns, t_ns, v_isl, v_lc)`` of a fixture's recording, read once (read-only)."""
    from recordings.reader import read_all_samples, read_header

    t_ns, v_isl = read_all_samples(rec, "/isl/potentiometers")
    t_lc, v_lc = read_all_samples(rec, "/loadcell/bridges")
    np.testing.assert_array_equal(t_ns, t_lc)
    for a in (t_ns, v_isl, v_lc):
        a.flags.writeable = False
    return read_header(rec).session_start_ns, t_ns, v_isl, v_lc


@functools.lru_cache(maxsize=None)
def measured(rec):
    """The reduction's measurement of a fixture's recording (default options), made once."""
    from reduction.measure import MeasureOptions, measure_recording

    return measure_recording(rec, options=MeasureOptions())


@pytest.fixture(scope="module", autouse=True)
def _forget_at_the_end():
    """The caches above hold the fixtures' .rrd contents (some 10^5 Python lists): they go with
    this module, so that every later garbage collection of the worker need not walk them."""
    yield
    _TIMED.clear()
    samples.cache_clear()
    measured.cache_clear()


@pytest.fixture(scope="module")
def replayed(tmp_path_factory):
    d = tmp_path_factory.mktemp("replay")
    rec = d / "rec.mcap"
    # 2 s blocks (the samples of 0.5 s blocks, fewer messages); the block-boundary binning is
    # checked on the decimated fixture's 0.5 s blocks
    assert run("simulate", "--out", str(rec), "--rate", "50", "--noise", "none", "--repeats", "2",
                 "--settle-s", "10", "--recovery-s", "5", "--block-s", "2").returncode == 0
    out = d / "rec.rrd"
    assert run("replay", str(rec), "--save", str(out), "--exaggerate", "15", "--full-rate").returncode == 0
    return rec, out, read_rrd(out)


DECIMATED_HZ = 10.0  # 5 samples per bin on the 50 Hz recording


@pytest.fixture(scope="module")
def decimated(tmp_path_factory):
    """A noisy ("paper") 50 Hz recording replayed at the display rate DECIMATED_HZ (bin means)."""
    d = tmp_path_factory.mktemp("replay_dec")
    rec = d / "noisy.mcap"
    assert run("simulate", "--out", str(rec), "--rate", "50", "--noise", "paper", "--repeats", "2",
                 "--settle-s", "10", "--recovery-s", "5", "--seed", "4").returncode == 0
    out = d / "dec.rrd"
    assert run("replay", str(rec), "--save", str(out), "--exaggerate", "15",
                 "--series-rate-hz", f"{DECIMATED_HZ:g}").returncode == 0
    return rec, out, read_rrd(out)


@functools.lru_cache(maxsize=None)
def bin_means(rec, rate_hz):
    """Independent bin means: (t_s, v_isl, v_lc, series name) per (bin, series) of the raw samples.

    Bin k = [start + k/rate, start + (k+1)/rate) on the session timeline, split at series_start;
    samples before the first series_start belong to the first series. Made once per
    (recording, rate); read-only.
    """
    from recordings.reader import read_events as scan_events

    start, t_ns, v_isl, v_lc = samples(rec)
    _, events = scan_events(rec)
    starts = [(e.t_ns, e.series) for e in events if e.kind == "series_start"]
    slot = np.maximum(np.searchsorted([t for t, _ in starts], t_ns, side="right"), 1) - 1
    bins = (t_ns - start) // int(round(NS / rate_hz))
    # (bin, series) keys grow with time: each key's samples are one contiguous run
    key = np.stack([bins, slot], axis=1)
    assert np.all(np.diff(bins) >= 0) and np.all(np.diff(slot) >= 0)
    first = np.flatnonzero(np.r_[True, np.any(key[1:] != key[:-1], axis=1)])
    edges = np.r_[first, t_ns.shape[0]]
    rows = []
    for a, b in zip(edges[:-1], edges[1:]):
        rows.append(((t_ns[a:b] - start).mean() / NS, v_isl[a:b].mean(axis=0), v_lc[a:b].mean(axis=0),
                     starts[slot[a]][1]))
    return tuple(rows)


def test_entities_and_channel_names(replayed):
    _, _, ents = replayed
    for e in ("/timeseries/volts/isl", "/timeseries/volts/load_cell", "/timeseries/q/translation_mm",
              "/timeseries/q/rotation_deg", "/timeseries/wrench/force_N",
              "/timeseries/wrench/moment_Nmm", "/events", "/rig/tibia", "/rig/isl/linkage",
              "/rig/measured_force", "/rig/tibia/loading_ring", "/rig/tibia/applied_load"):
        assert e in ents, e
    names = [rb.column("SeriesLines:names").to_pylist()[0]
             for static, rb in ents["/timeseries/volts/isl"] if static]
    assert names == [[f"pot_{j} (V)" for j in range(1, 7)]]
    names = [rb.column("SeriesLines:names").to_pylist()[0]
             for static, rb in ents["/timeseries/q/rotation_deg"] if static]
    assert names == [["thx (deg)", "thy (deg)", "thz (deg)"]]


def test_every_sample_on_the_session_timeline(replayed):
    rec, _, ents = replayed
    start, t_ns, volts, _ = samples(rec)
    t, vals = rrd_timed(ents, "/timeseries/volts/isl", "Scalars:scalars")
    assert t.shape[0] == t_ns.shape[0]
    np.testing.assert_allclose(t, (t_ns - start) / NS, atol=1e-9)
    np.testing.assert_array_equal(np.array(vals), volts)


def test_replayed_q_equals_the_reductions(replayed):
    """ux (and the rest of q) at given times = the reduction's calibration with the reduction's T_eq."""
    from reduction.calibration import compute_q_f

    rec, _, ents = replayed
    m = measured(rec)
    start, t_ns, v_isl, v_lc = samples(rec)
    t_rr, q_trans = rrd_timed(ents, "/timeseries/q/translation_mm", "Scalars:scalars")
    _, q_rot = rrd_timed(ents, "/timeseries/q/rotation_deg", "Scalars:scalars")
    q_trans, q_rot = np.array(q_trans), np.array(q_rot)
    checked = 0
    for name, series in m.series.items():
        for seg in series.segments[:4]:
            # mid read window and mid baseline of this load/repeat, as session times
            for t_abs in (0.5 * sum(seg.window_s), 0.5 * sum(seg.baseline_s)):
                i = int(np.argmin(np.abs(t_ns / NS - t_abs)))
                q, _ = compute_q_f(v_isl[i:i + 1], v_lc[i:i + 1], m.calibration, series.T_eq)
                j = int(np.argmin(np.abs(t_rr - (t_ns[i] - start) / NS)))
                assert abs(t_rr[j] - (t_ns[i] - start) / NS) < 1e-9
                np.testing.assert_allclose(q_trans[j], q[0, :3], atol=1e-9)
                np.testing.assert_allclose(q_rot[j], np.degrees(q[0, 3:]), atol=1e-9)
                checked += 1
            # the window-minus-baseline increment of the replayed ux is the reduction's dq
            w = (t_rr >= seg.window_s[0] - start / NS) & (t_rr < seg.window_s[1] - start / NS)
            b = (t_rr >= seg.baseline_s[0] - start / NS) & (t_rr < seg.baseline_s[1] - start / NS)
            dux = q_trans[w, 0].mean() - q_trans[b, 0].mean()
            assert dux == pytest.approx(seg.dq[0], abs=2e-4)
    assert checked >= 8 and set(m.series) == {"intact", "acl_cut"}


def test_events_log_and_markers(replayed):
    from recordings.reader import read_events

    rec, _, ents = replayed
    _, events = read_events(rec)
    t, rows = rrd_timed(ents, "/events", "TextLog:text")
    texts = [x for row in rows for x in row]
    kinds = [e.kind for e in events]
    assert sum("load_applied" in x for x in texts) == kinds.count("load_applied")
    assert any("acl_cut" in x for x in texts) and any("session_end" in x for x in texts)
    t_mark, _ = rrd_timed(ents, "/timeseries/q/translation_mm/load_applied", "Scalars:scalars")
    assert t_mark.shape[0] == kinds.count("load_applied")
    _, active = rrd_timed(ents, "/timeseries/protocol/active_load", "Scalars:scalars")
    assert sorted({int(a[0]) for a in active}) == [0, 1, 2, 3, 4, 5, 6]


def test_applied_loads_and_markers_at_the_events_times(replayed):
    """Every load_applied event draws point forces whose wrench at the tibial origin (sum of
    the forces, sum of r x F, computed here) is its nominal load, at its time; every
    load_removed clears them (a non-recursive Clear) at its time; each marker entity and
    active_load has a row at each of its events' times. Times from the recording's events
    (the mcap library's reader)."""
    from mcap.reader import make_reader

    from recordings import recording_format as rf

    rec, _, ents = replayed
    with open(rec, "rb") as fh:
        reader = make_reader(fh)
        start = next(json.loads(m.metadata["json"]) for m in reader.iter_metadata()
                     if m.name == rf.METADATA_SESSION)["start_ns"]
        events = [rf.decode_event(m.data) for _s, ch, m in reader.iter_messages()
                  if ch.topic == rf.TOPIC_EVENTS]
    applied = [e for e in events if e.kind == "load_applied"]
    removed = [e for e in events if e.kind == "load_removed"]
    assert len(applied) >= 12 and len(removed) >= 12

    def times(evs):
        return np.array([(e.t_ns - start) / NS for e in evs])

    t, origins = rrd_timed(ents, "/rig/tibia/applied_load", "Arrows3D:origins")
    t_v, vectors = rrd_timed(ents, "/rig/tibia/applied_load", "Arrows3D:vectors")
    np.testing.assert_array_equal(t, t_v)
    np.testing.assert_allclose(t, times(applied), rtol=0, atol=1e-9)
    for e, p, f in zip(applied, origins, vectors):
        p, f = np.array(p, dtype=float), np.array(f, dtype=float)  # mm, 1 mm per N
        wrench = np.r_[f.sum(axis=0), np.cross(p, f).sum(axis=0)]
        expected = np.zeros(6)
        expected[e.load_index] = e.nominal_wrench[e.load_index]
        np.testing.assert_allclose(wrench, expected, rtol=1e-5, atol=1e-3 * max(1.0, abs(expected).max()))
    t_clear, clears = rrd_timed(ents, "/rig/tibia/applied_load", "Clear:is_recursive")
    np.testing.assert_allclose(t_clear, times(removed), rtol=0, atol=1e-9)
    assert clears and not any(x for row in clears for x in row)
    for kind, evs in (("load_applied", applied), ("load_removed", removed)):
        for group in ("q/translation_mm", "q/rotation_deg", "wrench/force_N", "wrench/moment_Nmm"):
            t_mark, _ = rrd_timed(ents, f"/timeseries/{group}/{kind}")
            np.testing.assert_allclose(t_mark, times(evs), rtol=0, atol=1e-9)
    t_active, active = rrd_timed(ents, "/timeseries/protocol/active_load")
    np.testing.assert_allclose(t_active, np.sort(times(applied + removed)), rtol=0, atol=1e-9)
    expected_active = [e.load_index + 1 if e.kind == "load_applied" else 0
                       for e in sorted(applied + removed, key=lambda e: e.t_ns)]
    assert [a[0] for a in active] == expected_active


def test_rig_scene_decimated_and_exaggerated(replayed):
    rec, _, ents = replayed
    t_q, q_trans = rrd_timed(ents, "/timeseries/q/translation_mm", "Scalars:scalars")
    t3, trans = rrd_timed(ents, "/rig/tibia", "Transform3D:translation")
    _, strips = rrd_timed(ents, "/rig/isl/linkage", "LineStrips3D:strips")
    rate = 1.0 / np.median(np.diff(t3))
    assert 9.5 <= rate <= 10.5  # the default 10 Hz: 50 Hz rows / round(50/10)
    # the linkage ends at the drawn tibial origin
    ends = np.array([s[0][-1] for s in strips])
    trans = np.array(trans).reshape(-1, 3)
    np.testing.assert_allclose(ends, trans, atol=1e-3)
    # the tibia is drawn at T_eq @ pose(15 q): its origin at p_eq + 15 R_eq u
    m = measured(rec)
    T_eq = m.series["intact"].T_eq
    seg = m.series["intact"].segments[0]  # fx: the largest ux
    t_mid = 0.5 * sum(seg.window_s) - samples(rec)[0] / NS
    i3 = int(np.argmin(np.abs(t3 - t_mid)))
    iq = int(np.argmin(np.abs(t_q - t3[i3])))
    drawn = np.array(trans[i3]) - T_eq[:3, 3]
    expected = 15.0 * (T_eq[:3, :3] @ np.array(q_trans[iq]))
    assert np.linalg.norm(expected) > 10.0
    np.testing.assert_allclose(drawn, expected, rtol=1e-5, atol=1e-3)


def test_blueprint_embedded(replayed):
    from rerun.chunk import RrdReader

    _, out, _ = replayed
    reader = RrdReader(str(out))
    (bp,) = reader.blueprints()
    kinds = []
    for chunk in reader.stream(store=bp):
        rb = chunk.to_record_batch()
        if "ViewBlueprint:class_identifier" in rb.schema.names:
            kinds += [x[0] for x in rb.column("ViewBlueprint:class_identifier").to_pylist()]
    assert kinds.count("3D") == 1 and "TextLog" in kinds and kinds.count("TimeSeries") >= 4


def test_replay_errors_are_one_line(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    errors = []
    for rec in (bad, tmp_path / "missing.mcap"):
        res = run("replay", rec, "--save", tmp_path / "x.rrd")
        assert res.returncode == 2, res.stderr
        errors += res.stderr.strip().splitlines()
    assert len(errors) == 2 and all(line.startswith("kneerig: error:") for line in errors), errors
    assert not (tmp_path / "x.rrd").exists()
    assert run("replay", str(bad)).returncode == 2  # no output chosen: argparse error


def test_exaggeration_must_be_positive(replayed, tmp_path):
    from kneerig.errors import BadInputError
    from reduction.replay import replay_recording

    rec, _, _ = replayed
    with pytest.raises(BadInputError):
        replay_recording(rec, str(tmp_path / "x.rrd"), exaggerate=-1.0)
    with pytest.raises(BadInputError):
        replay_recording(rec, str(tmp_path / "x.rrd"), exaggerate=math.nan)


# ------------------------------------------------------------------------------------ decimation
def test_default_rate_keeps_every_sample_below_100_hz(replayed, tmp_path):
    """The 50 Hz recording at the default 100 Hz display rate: one sample per bin, nothing averaged."""
    rec, _, ents = replayed
    out = tmp_path / "default.rrd"
    assert run("replay", str(rec), "--save", str(out)).returncode == 0
    default = read_rrd(out)
    for entity in ("/timeseries/volts/isl", "/timeseries/q/translation_mm", "/timeseries/wrench/force_N"):
        t_full, v_full = rrd_timed(ents, entity, "Scalars:scalars")
        t_def, v_def = rrd_timed(default, entity, "Scalars:scalars")
        np.testing.assert_array_equal(t_def, t_full)
        np.testing.assert_array_equal(np.array(v_def), np.array(v_full))


def test_decimated_volts_are_bin_means(decimated):
    rec, _, ents = decimated
    rows = bin_means(rec, DECIMATED_HZ)
    for entity, k in (("/timeseries/volts/isl", 1), ("/timeseries/volts/load_cell", 2)):
        t, vals = rrd_timed(ents, entity, "Scalars:scalars")
        assert t.shape[0] == len(rows)
        np.testing.assert_allclose(t, [r[0] for r in rows], rtol=0, atol=1e-9)
        np.testing.assert_allclose(np.array(vals), np.array([r[k] for r in rows]), rtol=1e-13, atol=1e-13)
    # a 1/10 s bin of a 50 Hz recording holds 5 samples: 5x fewer rows than samples
    start, t_ns, v, _ = samples(rec)
    assert abs(len(rows) - t_ns.shape[0] / 5) <= 4
    # the noise varies within a bin: the means are not any one sample of it
    k = (t_ns - start) // (NS // 10)
    first = v[np.flatnonzero(np.r_[True, k[1:] != k[:-1]])]
    _, vals = rrd_timed(ents, "/timeseries/volts/isl", "Scalars:scalars")
    assert first.shape == np.array(vals).shape and np.mean(np.abs(first - np.array(vals)) > 1e-6) > 0.5


def test_decimated_q_and_wrench_from_bin_mean_volts(decimated):
    """q and f of each row = compute_q_f of the bin-mean volts with the reduction's T_eq of its series."""
    from reduction.calibration import compute_q_f

    rec, _, ents = decimated
    m = measured(rec)
    rows = bin_means(rec, DECIMATED_HZ)
    names = np.array([r[3] for r in rows])
    vi, vl = np.array([r[1] for r in rows]), np.array([r[2] for r in rows])
    expected_q, expected_f = np.empty((len(rows), 6)), np.empty((len(rows), 6))
    for name in set(names):  # each row with the T_eq of its own series
        sel = names == name
        expected_q[sel], expected_f[sel] = compute_q_f(vi[sel], vl[sel], m.calibration, m.series[name].T_eq)
    got = {e: np.array(rrd_timed(ents, f"/timeseries/{e}", "Scalars:scalars")[1])
           for e in ("q/translation_mm", "q/rotation_deg", "wrench/force_N", "wrench/moment_Nmm")}
    assert np.abs(expected_q[:, 0]).max() > 1.0  # the loads move the tibia by millimetres
    np.testing.assert_allclose(got["q/translation_mm"], expected_q[:, :3], rtol=0, atol=1e-9)
    np.testing.assert_allclose(got["q/rotation_deg"], np.degrees(expected_q[:, 3:]), rtol=0, atol=1e-9)
    np.testing.assert_allclose(got["wrench/force_N"], expected_f[:, :3], rtol=0, atol=1e-9)
    np.testing.assert_allclose(got["wrench/moment_Nmm"], expected_f[:, 3:], rtol=0, atol=1e-7)


def test_decimation_stated_in_the_log_and_scene_from_rows(decimated):
    rec, _, ents = decimated
    _, rows = rrd_timed(ents, "/events", "TextLog:text")
    texts = [x for row in rows for x in row]
    stated = [x for x in texts if x.startswith("Time series decimated to 10 Hz")]
    assert len(stated) == 1 and "mean over a 100 ms bin" in stated[0] and "--full-rate" in stated[0]
    # the scene is drawn from the logged rows (here every row: 10 Hz < the 20 Hz asked for)
    t_q, q_trans = rrd_timed(ents, "/timeseries/q/translation_mm", "Scalars:scalars")
    t3, trans = rrd_timed(ents, "/rig/tibia", "Transform3D:translation")
    assert t3.shape[0] == t_q.shape[0]
    np.testing.assert_allclose(t3, t_q, atol=1e-9)
    m = measured(rec)
    T_eq = m.series["intact"].T_eq
    seg = m.series["intact"].segments[0]
    t_mid = 0.5 * sum(seg.window_s) - samples(rec)[0] / NS
    i = int(np.argmin(np.abs(t3 - t_mid)))
    drawn = np.array(trans[i]).reshape(3) - T_eq[:3, 3]
    np.testing.assert_allclose(drawn, 15.0 * (T_eq[:3, :3] @ np.array(q_trans[i])), rtol=1e-5, atol=1e-3)


def test_full_rate_log_says_every_sample(replayed):
    _, _, ents = replayed
    _, rows = rrd_timed(ents, "/events", "TextLog:text")
    texts = [x for row in rows for x in row]
    assert any(x.startswith("Time series: every sample (50 Hz") for x in texts)
    assert not any("decimated to" in x for x in texts)


def test_rate_options_errors(replayed, tmp_path):
    rec, _, _ = replayed
    out = tmp_path / "x.rrd"
    res = run("replay", str(rec), "--save", str(out), "--series-rate-hz", "0")
    assert res.returncode == 2, res.stderr
    err = res.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("kneerig replay: error:") and "--series-rate-hz" in err[0]
    for option, value in (("--series-rate-hz", "1e-300"), ("--scene-rate-hz", "1e-300"),
                          ("--series-rate-hz", "inf")):
        res = run("replay", str(rec), "--save", str(out), option, value)
        assert res.returncode == 2, res.stderr
        err = res.stderr.strip().splitlines()
        # out of range: refused by replay; not finite or not > 0: by the option's type
        assert len(err) == 1 and err[0].startswith(("kneerig: error:", "kneerig replay: error:"))
        assert option in err[0]
    assert not out.exists()
    # argparse: the two are mutually exclusive
    res = run("replay", str(rec), "--save", str(out), "--full-rate", "--series-rate-hz", "50")
    assert res.returncode == 2, res.stderr
    assert "not allowed with argument" in res.stderr
    assert not out.exists()


@pytest.mark.parametrize("rate_hz", [3.0, 7.0])
def test_bins_across_block_boundaries_are_bin_means(decimated, tmp_path, rate_hz):
    """Display rates whose bins do not fill whole 0.5 s blocks (the general binning path, not
    the whole-block fast path) give the same independent bin means."""
    rec, _, _ = decimated
    out = tmp_path / f"dec{rate_hz:g}.rrd"
    assert run("replay", str(rec), "--save", str(out), "--series-rate-hz", f"{rate_hz:g}").returncode == 0
    ents = read_rrd(out)
    rows = bin_means(rec, rate_hz)
    for entity, k in (("/timeseries/volts/isl", 1), ("/timeseries/volts/load_cell", 2)):
        t, vals = rrd_timed(ents, entity, "Scalars:scalars")
        assert t.shape[0] == len(rows)
        np.testing.assert_allclose(t, [r[0] for r in rows], rtol=0, atol=1e-9)
        np.testing.assert_allclose(np.array(vals), np.array([r[k] for r in rows]), rtol=1e-13, atol=1e-13)


def test_replay_notes_are_one_short_line_each(tmp_path):
    out = tmp_path / "r.rrd"
    code, _out, err = run("replay", REC, "--save", out, "--series-rate-hz", "10", "--exaggerate", "20")
    assert code == 0
    lines = err.strip().splitlines()
    notes = [x for x in lines if x.startswith("note: ")]
    assert any("10 Hz bin means of the 100 Hz recording" in n and "--full-rate" in n for n in notes), lines
    reach = [n for n in notes if "ISL's reach" in n]
    assert len(reach) == 1 and re.search(r"at x20, [\d.]+% of the drawn poses", reach[0]), notes
    assert "--exaggerate 10" in reach[0]
    assert all(len(n) <= 160 for n in notes), [len(n) for n in notes]
    code, text, _err = run("replay", "--help")
    assert code == 0
    full = " ".join(text.split())
    assert "beyond the ISL's reach" in full and "does not meet the drawn tibia" in full


# ---------------------------------------------------------------------------- replay options
@pytest.mark.parametrize("extra,fragments", [
    (["--exaggerate", "1e308"], ["--exaggerate", "<= 1000"]),
    (["--baseline-s", "1e308"], ["--baseline-s", "<= 86400 s"]),
    (["--series-rate-hz", "nan"], ["--series-rate-hz", "not a finite number"]),
    (["--scene-rate-hz", "1e308"], ["--scene-rate-hz", "between"]),
    (["--series-rate-hz", ""], ["--series-rate-hz", "not a number"]),
])
def test_replay_options_bounded(small_recording, tmp_path, extra, fragments):
    out = tmp_path / "r.rrd"
    refused(["replay", str(small_recording), "--save", str(out), *extra], *fragments)
    assert list(tmp_path.iterdir()) == []


def test_port_bounded(small_recording):
    refused(["replay", str(small_recording), "--serve", "--port", "70000"],
             "--port", "allowed 0 to 65535")


# ---------------------------------------------------------------------------- the drawing thread
def _draw_threads():
    import threading

    return [t for t in threading.enumerate() if t.name == "kneerig-replay-draw"]


@pytest.mark.parametrize("rate", [[], ["--series-rate-hz", "20"], ["--series-rate-hz", "30"]],
                         ids=["every sample", "aligned bins", "bins across blocks"])
def test_drawn_on_a_thread_the_same_rows_as_drawn_at_once(small_recording, tmp_path, monkeypatch,
                                                          rate):
    """Replay draws each batch on a thread of its own; drawing at once (as the live view does)
    logs the same rows: every scalar entity's times and values equal, for every sample, for
    20 Hz bin means of the 100 Hz recording (5 samples a bin: whole blocks bin alone) and for
    30 Hz ones (bins that span blocks)."""
    from reduction import replay as rp

    monkeypatch.setattr(rp, "BATCH_ROWS", 50)  # many batches, and scene rows across them
    code, _o, err = run("replay", small_recording, "--save", tmp_path / "thread.rrd", *rate)
    assert code == 0, err
    assert _draw_threads() == []
    monkeypatch.setattr(rp._Replayer, "emit", rp._Replayer._draw)
    code, _o, err = run("replay", small_recording, "--save", tmp_path / "at_once.rrd", *rate)
    assert code == 0, err
    a, b = read_rrd(tmp_path / "thread.rrd"), read_rrd(tmp_path / "at_once.rrd")
    scalars = sorted(e for e in a if e.startswith("/timeseries/") and any(
        not s and "Scalars:scalars" in rb.schema.names for s, rb in a[e]))
    assert len(scalars) >= 8 and set(scalars) <= set(b)
    for e in scalars + ["/rig/tibia"]:
        name = "Transform3D:translation" if e == "/rig/tibia" else "Scalars:scalars"
        t_a, v_a = _rrd_timed(a, e, name)
        t_b, v_b = _rrd_timed(b, e, name)
        np.testing.assert_array_equal(t_a, t_b)
        np.testing.assert_array_equal(np.array(v_a, dtype=float), np.array(v_b, dtype=float))
    assert _draw_threads() == []


def test_an_error_while_drawing_is_raised_by_replay_and_ends_the_thread(small_recording,
                                                                        tmp_path, monkeypatch):
    """An error in the drawing thread is raised by replay_recording itself, and the batches
    waiting behind it are not drawn; no drawing thread is left running."""
    from reduction import replay as rp

    calls = []
    original = rp._Replayer._draw

    def failing(self, *args):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("drawing failed")
        return original(self, *args)

    monkeypatch.setattr(rp._Replayer, "_draw", failing)
    monkeypatch.setattr(rp, "BATCH_ROWS", 50)  # several batches from the small recording
    with pytest.raises(RuntimeError, match="drawing failed"):
        rp.replay_recording(small_recording, str(tmp_path / "r.rrd"))
    assert len(calls) == 2
    assert _draw_threads() == []


def test_an_interrupt_while_reading_stops_the_drawing_thread(small_recording, tmp_path,
                                                             monkeypatch):
    """Ctrl-C in the reading thread while the drawing thread runs: the interrupt propagates and
    the drawing thread has ended before the stream closes."""
    from reduction import replay as rp

    seen = []
    original = rp._Replayer.event

    def interrupted(self, ev):
        if self._drawing is not None and self._drawing._thread.is_alive():
            seen.append(ev.kind)
            raise KeyboardInterrupt
        return original(self, ev)

    monkeypatch.setattr(rp._Replayer, "event", interrupted)
    monkeypatch.setattr(rp, "BATCH_ROWS", 50)
    with pytest.raises(KeyboardInterrupt):
        rp.replay_recording(small_recording, str(tmp_path / "r.rrd"))
    assert len(seen) == 1
    assert _draw_threads() == []


def test_ctrl_c_while_waiting_for_the_last_batches_ends_the_drawing_thread(small_recording,
                                                                           tmp_path, monkeypatch):
    """A real SIGINT while replay waits for the drawing thread to finish (slow batches queued
    behind it): the interrupt propagates, nothing is drawn after replay_recording has returned,
    and the thread has ended."""
    import signal
    import threading
    import time

    from reduction import replay as rp

    drawn = []
    closing = threading.Event()
    main = threading.main_thread().ident
    original = rp._Replayer._draw

    def slow(self, *args):  # slower than reading: batches wait when replay closes
        if closing.is_set() and "signalled" not in drawn:
            drawn.append("signalled")  # the first batch drawn while replay waits: Ctrl-C
            signal.pthread_kill(main, signal.SIGINT)
        time.sleep(0.03)
        original(self, *args)
        drawn.append(time.monotonic())

    def close_interrupted(self, _close=rp._DrawThread.close):
        closing.set()
        _close(self)

    ended = []  # when the drawing thread's loop returned

    def run(self, _run=rp._DrawThread._run):
        try:
            _run(self)
        finally:
            ended.append(time.monotonic())

    monkeypatch.setattr(rp._Replayer, "_draw", slow)
    monkeypatch.setattr(rp._DrawThread, "close", close_interrupted)
    monkeypatch.setattr(rp._DrawThread, "_run", run)
    monkeypatch.setattr(rp, "BATCH_ROWS", 50)
    with pytest.raises(KeyboardInterrupt):
        rp.replay_recording(small_recording, str(tmp_path / "r.rrd"))
    returned = time.monotonic()
    time.sleep(0.2)  # longer than the batches that waited would take to draw
    assert "signalled" in drawn
    assert all(t <= returned for t in drawn if t != "signalled"), (drawn, returned)
    assert len(ended) == 1 and ended[0] <= returned, (ended, returned)
    assert _draw_threads() == []


def test_a_reading_error_after_a_drawing_error_names_both(small_recording, tmp_path,
                                                          monkeypatch):
    """The drawing thread fails, then the reading fails before it would have raised that: the
    reading's error propagates and carries a note naming the drawing's."""
    import time

    from reduction import replay as rp

    def failing_draw(self, *args):
        raise ValueError("drawing failed")

    def submit_then_fail(self, *args, _submit=rp._DrawThread.submit):
        _submit(self, *args)
        deadline = time.monotonic() + 10
        while self._error is None and time.monotonic() < deadline:
            time.sleep(0.005)
        raise RuntimeError("reading failed")

    monkeypatch.setattr(rp._Replayer, "_draw", failing_draw)
    monkeypatch.setattr(rp._DrawThread, "submit", submit_then_fail)
    with pytest.raises(RuntimeError, match="reading failed") as info:
        rp.replay_recording(small_recording, str(tmp_path / "r.rrd"))
    assert any("drawing failed" in n for n in getattr(info.value, "__notes__", [])), info.value
    assert _draw_threads() == []
