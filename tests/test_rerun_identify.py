"""``save_identification`` (the ``identify --rerun`` output), read back with rerun's own reader
(the session-scoped ``identified`` of conftest.py, which test_views.py reads too)."""

from __future__ import annotations


import numpy as np
import pytest


NS = 1_000_000_000




def tensor(entities, entity):
    """The (static) tensor logged on ``entity`` as a numpy array."""
    for static, rb in entities[entity]:
        if "Tensor:data" in rb.schema.names:
            data = rb.column("Tensor:data").to_pylist()[0][0]
            shape = [d for d in data["shape"]]
            return np.array(data["buffer"]).reshape(shape)
    raise KeyError(entity)


def test_u_and_k_tensors(identified):
    result, _, ents = identified
    scale = np.array([1, 1, 1, 180 / np.pi, 180 / np.pi, 180 / np.pi])[:, None]
    for name, s in result.measurement.series.items():
        np.testing.assert_allclose(tensor(ents, f"/identify/U/{name}"), s.U * scale, rtol=1e-12)
        np.testing.assert_allclose(tensor(ents, f"/identify/U_sd/{name}"), s.U_sd * scale, rtol=1e-12)
    np.testing.assert_allclose(tensor(ents, "/identify/K/K_knee"), result.K_knee, rtol=1e-12)
    np.testing.assert_allclose(tensor(ents, "/identify/K/K_joint_acl_cut"), result.K_joint_acl_cut,
                               rtol=1e-12)


def test_windows_of_every_repeat_on_the_timeline(identified):
    result, _, ents = identified
    m = result.measurement
    t0 = m.session["start_ns"] / NS
    assert len(m.segments) == 24
    for series in m.series:
        segs = sorted((seg for seg in m.segments if seg.series == series), key=lambda g: g.t_applied_s)
        for kind in ("baseline", "read"):
            rows = [rb for static, rb in ents[f"/identify/series/translation_mm/windows/{series}/{kind}"]
                    if not static]
            t = np.concatenate([rb.column("time").cast("int64").to_numpy() for rb in rows]) / NS
            v = np.concatenate([np.ravel(rb.column("Scalars:scalars").to_pylist()) for rb in rows])
            order = np.argsort(t, kind="stable")
            t, v = t[order].reshape(-1, 3), v[order].reshape(-1, 3)  # (start, end, NaN) per window
            assert t.shape[0] == len(segs)
            for (ta, tb, tgap), (va, vb, vgap), seg in zip(t, v, segs):
                a, b = seg.baseline_s if kind == "baseline" else seg.window_s
                np.testing.assert_allclose([ta, tb], [a - t0, b - t0], atol=1e-6)
                assert np.isnan(vgap) and tgap > tb  # the line ends with its window
                level = seg.dq[0] if kind == "read" else 0.0
                assert va == pytest.approx(level) and vb == pytest.approx(level)


def test_warnings_logged(identified):
    result, _, ents = identified
    texts = [x for static, rb in ents["/identify/warnings"] if not static
             for row in rb.column("TextLog:text").to_pylist() for x in row]
    for w in result.warnings:
        assert w in texts
    assert sum("read" in t and "baseline" in t for t in texts) == len(result.measurement.segments)


def test_history_series_calibrated_with_t_eq(identified):
    from reduction.calibration import compute_q_f

    result, _, ents = identified
    m = result.measurement
    rows = [rb for static, rb in ents["/identify/series/translation_mm"] if not static]
    vals = np.concatenate([np.array(rb.column("Scalars:scalars").to_pylist()) for rb in rows])
    assert vals.shape == (m.history_t_s.size, 3)
    # a block inside the ACL-cut series' first read window: the ACL-cut T_eq
    seg = m.series["acl_cut"].segments[0]
    i = int(np.searchsorted(m.history_t_s, 0.5 * sum(seg.window_s)))
    q, _ = compute_q_f(m.history_v_isl[i:i + 1], m.history_v_lc[i:i + 1], m.calibration,
                       m.series["acl_cut"].T_eq)
    np.testing.assert_allclose(vals[i], q[0, :3], atol=1e-12)


def test_blueprint_has_heat_map_views(identified):
    from rerun.chunk import RrdReader

    _, out, _ = identified
    reader = RrdReader(str(out))
    kinds = []
    for chunk in reader.stream(store=reader.blueprints()[0]):
        rb = chunk.to_record_batch()
        if "ViewBlueprint:class_identifier" in rb.schema.names:
            kinds += [x[0] for x in rb.column("ViewBlueprint:class_identifier").to_pylist()]
    assert kinds.count("2D") == 8 and "TimeSeries" in kinds and "TextLog" in kinds
