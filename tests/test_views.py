"""What the rerun views show, read back from the .rrd with rerun's own reader: the plots open on
the whole recording, the repeats are on the timeline the time panel shows, the heat maps are
labelled images, every recording has a name, the model's cases are points, and replay's default
exaggeration stays within the ISL's reach on the bundled recording."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from kneerig.cli import main
from tests.helpers import read_rrd

REC = Path(__file__).resolve().parents[1] / "recordings" / "loch1992_reference.mcap"
NS = 1_000_000_000
LOADS = ("fx", "fy", "fz", "mx", "my", "mz")


def blueprint(path):
    """entity path -> {component: first value} of the .rrd's embedded blueprint."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    (bp,) = reader.blueprints()
    out: dict[str, dict] = {}
    for chunk in reader.stream(store=bp):
        rb = chunk.to_record_batch()
        for name in rb.schema.names:
            if ":" in name:
                out.setdefault(chunk.entity_path, {})[name] = rb.column(name).to_pylist()[0]
    return out


def views(bp, kind=None):
    """(view entity, class, origin, name) of every view (of class ``kind``)."""
    out = []
    for entity, comps in bp.items():
        cls = comps.get("ViewBlueprint:class_identifier")
        if cls is None or (kind is not None and cls[0] != kind):
            continue
        out.append((entity, cls[0], comps["ViewBlueprint:space_origin"][0],
                    comps["ViewBlueprint:display_name"][0]))
    return out


def recording_name(entities):
    (rows,) = [[rb for static, rb in entities["/__properties"] if "RecordingInfo:name" in rb.schema.names]]
    return rows[0].column("RecordingInfo:name").to_pylist()[0][0]


def timelines_under(entities, origin):
    """The non-static timelines of every entity at or under ``origin``."""
    found = set()
    for entity, rows in entities.items():
        if entity == origin or entity.startswith(origin + "/"):
            for static, rb in rows:
                if not static:
                    found |= {n for n in rb.schema.names if ":" not in n and not n.startswith("rerun.")}
    return found


# ------------------------------------------------------------------------- identification
def test_repeats_are_on_the_time_panels_timeline(identified):
    _, out, ents = identified
    bp = blueprint(out)
    panel = bp["/time_panel"]["TimePanelBlueprint:timeline"][0]
    repeat_views = [v for v in views(bp, "TimeSeries") if v[3].startswith("repeats per load")]
    assert len(repeat_views) == 2
    for _, _, origin, _ in repeat_views:
        assert timelines_under(ents, origin) == {panel}, origin  # data there, on that timeline


def test_repeats_average_to_u_and_sit_in_their_read_windows(identified):
    result, _, ents = identified
    m = result.measurement
    t0 = m.session["start_ns"] / NS
    for name, s in m.series.items():
        segs = [seg for seg in s.segments if seg.dq is not None]
        mids = {round(0.5 * (seg.window_s[0] + seg.window_s[1]) - t0, 6): seg for seg in segs}
        for group, cols, scale in (("translation_mm", slice(0, 3), 1.0),
                                   ("rotation_deg", slice(3, 6), 180 / math.pi)):
            rows = [rb for static, rb in ents[f"/identify/repeats/{group}/{name}"] if not static]
            t = np.concatenate([rb.column("time").cast("int64").to_numpy() for rb in rows]) / NS
            vals = np.concatenate([np.array(rb.column("Scalars:scalars").to_pylist()) for rb in rows])
            assert vals.shape == (len(segs), 3)
            loads = np.array([mids[round(x, 6)].load_index for x in t])  # each at a read window
            (mean_rows,) = [rb for static, rb in ents[f"/identify/repeats/{group}/mean/{name}"]
                            if not static]
            t_mean = mean_rows.column("time").cast("int64").to_numpy() / NS
            mv = np.array(mean_rows.column("Scalars:scalars").to_pylist())
            for j in range(6):
                np.testing.assert_allclose(vals[loads == j].mean(axis=0), s.U[cols, j] * scale,
                                           rtol=1e-12, atol=1e-12)
                np.testing.assert_allclose(mv[j], s.U[cols, j] * scale, rtol=1e-12, atol=1e-12)
                assert t_mean[j] == pytest.approx(t[loads == j].mean(), abs=1e-6)


def test_heat_maps_are_images_the_blueprint_shows(identified):
    _, out, ents = identified
    shown = {v[2] for v in views(blueprint(out), "2D")}
    assert {"/identify/heatmaps/K/K_knee", "/identify/heatmaps/U/acl_cut",
            "/identify/heatmaps/U/intact_sd"} <= shown
    for origin in shown:
        if origin not in ents:  # K_joint intact measured: absent when not identified
            continue
        (rb,) = [rb for static, rb in ents[origin] if static and "EncodedImage:blob" in rb.schema.names]
        blob = bytes(np.asarray(rb.column("EncodedImage:blob").to_pylist()[0][0], dtype=np.uint8))
        assert blob[:8] == b"\x89PNG\r\n\x1a\n", origin


def test_identification_has_a_name(identified):
    result, _, ents = identified
    assert recording_name(ents) == f"identification {Path(result.input_path).name}"


# ------------------------------------------------------------------------- heat-map figure
def test_stiffness_heat_map_is_labelled_and_unit_balanced():
    from kneerig import figures

    rng = np.random.default_rng(5)
    A = rng.normal(size=(6, 6))
    K = A @ A.T * 10 + np.diag([20, 30, 50, 3e5, 4e4, 4e4])
    # independent: moments N mm -> N m (rows 3..5 / 1000), per rad -> per deg (cols 3..5 * pi/180)
    expected = K.copy()
    expected[3:, :] /= 1000.0
    expected[:, 3:] *= math.pi / 180.0
    np.testing.assert_allclose(figures.balanced_stiffness(K), expected, rtol=1e-14)
    fig = figures.stiffness_figure(K, title="K_knee")
    ax = fig.axes[0]
    assert [t.get_text() for t in ax.get_yticklabels()] == ["fx (N)", "fy (N)", "fz (N)",
                                                           "mx (N m)", "my (N m)", "mz (N m)"]
    assert [t.get_text() for t in ax.get_xticklabels()][3] == "per thx (deg)"
    cells = np.array([float(t.get_text()) for t in ax.texts]).reshape(6, 6)
    np.testing.assert_allclose(cells, expected, rtol=5e-3)  # three significant digits
    assert "log" in fig.axes[1].get_ylabel() and "unit-balanced" in fig.axes[1].get_ylabel()
    # the colour bar: labelled ticks at 0 and every second decade from the largest entry's, down
    # LOG_DECADES decades, unlabelled ones at each decade between and at the last
    top = math.floor(math.log10(np.abs(expected).max()))
    labelled = [10.0 ** (top - k) for k in range(0, figures.LOG_DECADES, 2)]
    between = [10.0 ** (top - k) for k in range(1, figures.LOG_DECADES + 1, 2)] + [
        10.0 ** (top - figures.LOG_DECADES)]
    bar = fig.axes[1].yaxis
    np.testing.assert_allclose(bar.get_majorticklocs(), sorted([-x for x in labelled] + [0.0] + labelled))
    np.testing.assert_allclose(bar.get_minorticklocs(),
                               sorted({-x for x in between} | set(between)), rtol=1e-12)
    assert [t.get_text() for t in bar.get_majorticklabels()] == [
        f"{x:g}" for x in sorted([-x for x in labelled] + [0.0] + labelled)]
    # the translational block is not washed out: its colours differ from the colour of 0
    image = ax.images[0]
    rgba = image.to_rgba(image.get_array())
    zero = image.to_rgba(np.array([[0.0]]))[0, 0]
    assert np.all(np.abs(rgba[:3, :3][np.eye(3, dtype=bool)] - zero).max(axis=-1) > 0.2)


def test_displacement_heat_map_cells_are_the_values():
    from kneerig import figures

    U = np.array([[2.8, 0.02, 0, 0, -1.36, 0], [0, 1.59, 0, 0, 0, 0], [0, 0, 0.5, 0, 0, 0],
                  [0, 0, 0, 0.55, -0.26, -0.23], [-1.52, 0, 0, -0.29, 4.51, 0.62],
                  [0, 0, 0, -0.26, 0.61, 4.33]])
    fig = figures.displacement_figure(U, title="U")
    ax = fig.axes[0]
    assert [t.get_text() for t in ax.get_yticklabels()][3] == "thx (deg)"
    assert [t.get_text() for t in ax.get_xticklabels()] == [f"{n} load" for n in LOADS]
    np.testing.assert_allclose(np.array([float(t.get_text()) for t in ax.texts]).reshape(6, 6), U,
                               rtol=5e-3)


# ------------------------------------------------------------------------- replay
@pytest.fixture(scope="module")
def replayed(tmp_path_factory):
    from reduction.replay import replay_recording

    out = tmp_path_factory.mktemp("views_replay") / "replay.rrd"
    summary = replay_recording(REC, str(out), series_rate_Hz=10.0, scene_rate_Hz=2.0)
    return summary, out


def test_replay_default_exaggeration_stays_within_reach(replayed):
    summary, _ = replayed
    assert summary.scene_frames > 1000
    assert summary.scene_unreached == 0
    assert not any("ISL's reach" in n for n in summary.notes), summary.notes


def test_replay_plots_open_on_the_whole_session(replayed):
    _, out = replayed
    bp = blueprint(out)
    plots = views(bp, "TimeSeries")
    assert len(plots) >= 9
    for entity, _, origin, _ in plots:
        axis = bp.get(f"{entity}/TimeAxis", {}).get("TimeAxis:view_range")
        assert axis == [{"start": None, "end": None}], (origin, axis)  # both ends unbounded


def test_replay_has_a_name(replayed):
    _, out = replayed
    assert recording_name(read_rrd(out)) == f"replay {REC.name}"


# ------------------------------------------------------------------------- model
def test_model_cases_are_points_and_named(tmp_path):
    out = tmp_path / "cases.rrd"
    assert main(["model", "cases", "--rerun", str(out)]) == 0
    ents = read_rrd(out)
    assert recording_name(ents).startswith("model: Table 1 cases")
    for entity in ("/plots/motion/translation_mm", "/plots/motion/rotation_deg", "/plots/forces_N"):
        static = [rb.schema.names for st, rb in ents[entity] if st]
        assert any(any(n.startswith("SeriesPoints:") for n in names) for names in static), entity
        assert not any(any(n.startswith("SeriesLines:") for n in names) for names in static), entity


def test_model_sweep_stays_lines(tmp_path):
    out = tmp_path / "sweep.rrd"
    assert main(["model", "sweep", "slack_mm", "0", "1", "5", "--rerun", str(out)]) == 0
    ents = read_rrd(out)
    static = [rb.schema.names for st, rb in ents["/plots/forces_N"] if st]
    assert any(any(n.startswith("SeriesLines:") for n in names) for names in static)
    assert recording_name(ents) == "model: sweep of slack_mm"


def test_model_cases_plots_have_a_step_of_margin(tmp_path):
    out = tmp_path / "cases.rrd"
    assert main(["model", "cases", "--rerun", str(out)]) == 0
    bp = blueprint(out)
    for entity, _, origin, _ in views(bp, "TimeSeries"):
        (rng,) = bp[f"{entity}/TimeAxis"]["TimeAxis:view_range"]
        assert rng == {"start": 0, "end": 6}, origin  # case 1 - 1 to case 5 + 1


# ------------------------------------------------------------------------- simVITRO replay
def test_imported_replay_shows_one_laxity_figure_per_angle(tmp_path):
    from bench import simvitro_fixture as fx

    knee = fx.FixtureKnee()
    folders = [fx.write_trial(tmp_path / "trials", f"{k:03d}_{prot}_{int(flex)}", knee, flex, prot,
                              hold_s=0.8, ramp_s=0.2)[0]
               for k, (flex, prot) in enumerate(((30.0, "AP"), (60.0, "AP")))]
    rec = tmp_path / "imp.mcap"
    assert main(["import", "simvitro", *map(str, folders), "--out", str(rec)]) == 0
    out = tmp_path / "imp.rrd"
    assert main(["replay", str(rec), "--save", str(out)]) == 0
    ents = read_rrd(out)
    assert recording_name(ents) == "replay (simVITRO import) imp.mcap"
    shown = sorted(v[2] for v in views(blueprint(out), "2D"))
    assert shown == ["/laxity/figures/flexion_30deg", "/laxity/figures/flexion_60deg"]
    for origin in shown:
        (rb,) = [rb for static, rb in ents[origin] if static and "EncodedImage:blob" in rb.schema.names]
        blob = bytes(np.asarray(rb.column("EncodedImage:blob").to_pylist()[0][0], dtype=np.uint8))
        assert blob[:8] == b"\x89PNG\r\n\x1a\n"
    bp = blueprint(out)
    for entity, _, origin, _ in views(bp, "TimeSeries"):
        assert bp[f"{entity}/TimeAxis"]["TimeAxis:view_range"] == [{"start": None, "end": None}]
