"""The model's rerun scene (``kneerig model ... --rerun``), read back with rerun's own reader.

No viewer and no server: everything goes to ``.rrd`` files in ``tmp_path``.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from kneerig.testing import run
from bench.common import read_rrd
from kneerig.errors import BadInputError




def column(entities, entity, name, *, index=None):
    """All rows of ``name`` on ``entity`` (non-static chunks), sorted by ``index`` if given."""
    rows, keys = [], []
    for static, rb in entities[entity]:
        if static or name not in rb.schema.names:
            continue
        rows += rb.column(name).to_pylist()
        if index is not None:
            keys += rb.column(index).to_pylist()
    if index is not None:
        order = np.argsort(keys)
        return [keys[i] for i in order], [rows[i] for i in order]
    return rows


def rgba(packed: int) -> tuple[int, int, int, int]:
    return ((packed >> 24) & 255, (packed >> 16) & 255, (packed >> 8) & 255, packed & 255)


@pytest.fixture(scope="module")
def cases_rrd(tmp_path_factory):
    path = tmp_path_factory.mktemp("scene") / "cases.rrd"
    assert run("model", "cases", "--rerun", str(path)).returncode == 0
    return path


def test_cases_scene_entities_and_blueprint(cases_rrd):
    from rerun.chunk import RrdReader

    ents = read_rrd(cases_rrd)
    for entity in ("/knee/femur/condyles", "/knee/tibia", "/knee/tibia/plateau", "/knee/graft",
                   "/knee/tibia/contact_forces", "/knee/load", "/plots/forces_N", "/log"):
        assert entity in ents, entity
    steps, _ = column(ents, "/knee/tibia", "Transform3D:translation", index="case")
    assert steps == [1, 2, 3, 4, 5]
    reader = RrdReader(str(cases_rrd))
    assert len(reader.blueprints()) == 1
    bp = {c.entity_path for c in reader.stream(store=reader.blueprints()[0])}
    assert "/viewport" in bp and sum(p.startswith("/view/") for p in bp) >= 3


def test_graft_colour_follows_force(cases_rrd):
    from knee_model.cases import table1_cases
    from knee_model.knee import load_knee

    ents = read_rrd(cases_rrd)
    steps, colors = column(ents, "/knee/graft", "LineStrips3D:colors", index="case")
    forces = {c.id: float(c.predict().graft_force_N[0]) for c in table1_cases(load_knee())}
    red = {s: rgba(c[0])[0] for s, c in zip(steps, colors)}
    green = {s: rgba(c[0])[1] for s, c in zip(steps, colors)}
    # case 2: no ACL -> grey (r == g == b); dashed ghost (several strips)
    r, g, b, _ = rgba(colors[steps.index(2)][0])
    assert r == g == b and len(colors[steps.index(2)]) > 1
    # case 3 carries the largest force and is the reddest (full red of the colormap)
    assert max(forces, key=forces.get) == 3
    assert red[3] == max(red.values()) and green[3] == min(green.values())
    assert rgba(colors[steps.index(3)][0])[:3] == (220, 30, 30)
    # colour ordered by force among the cases with a graft
    with_graft = [s for s in steps if s != 2]
    by_force = sorted(with_graft, key=forces.get)
    assert [green[s] for s in by_force] == sorted((green[s] for s in by_force), reverse=True)


def test_tibia_pose_is_exaggerated_q_and_plots_are_true_values(cases_rrd):
    from knee_model.cases import table1_cases
    from knee_model.knee import load_knee
    from knee_model.scene import DEFAULT_EXAGGERATION

    ents = read_rrd(cases_rrd)
    steps, trans = column(ents, "/knee/tibia", "Transform3D:translation", index="case")
    _, plotted = column(ents, "/plots/motion/translation_mm", "Scalars:scalars", index="case")
    _, forces = column(ents, "/plots/forces_N", "Scalars:scalars", index="case")
    for case, t, p, fr in zip(table1_cases(load_knee()), trans, plotted, forces):
        pred = case.predict()
        np.testing.assert_allclose(np.ravel(t), DEFAULT_EXAGGERATION * pred.q[0, :3], rtol=1e-6)
        np.testing.assert_allclose(p, pred.q[0, :3], rtol=1e-12)
        np.testing.assert_allclose(fr[0], pred.graft_force_N[0], rtol=1e-12)
        np.testing.assert_allclose(fr[1:], pred.contact_forces_N[0], rtol=1e-12)


def test_sweep_scene_one_step_per_value(tmp_path):
    path = tmp_path / "sweep.rrd"
    assert run("model", "sweep", "acl_stiffness", "0", "800", "5", "--rerun", str(path)).returncode == 0
    ents = read_rrd(path)
    steps, values = column(ents, "/plots/sweep/acl_stiffness", "Scalars:scalars",
                           index="sweep_step")
    assert steps == [0, 1, 2, 3, 4]
    np.testing.assert_allclose(np.ravel(values), np.linspace(0, 800, 5))
    _, colors = column(ents, "/knee/graft", "LineStrips3D:colors", index="sweep_step")
    # stiffness 0: no graft (grey ghost); the stiffest graft carries most force: reddest
    assert rgba(colors[0][0])[0] == rgba(colors[0][0])[1]
    assert rgba(colors[-1][0])[:3] == (220, 30, 30)


def test_predict_slack_graft_is_dashed_grey(tmp_path):
    path = tmp_path / "p.rrd"
    assert run("model", "predict", "--fx", "10", "--graft-slack-mm", "5",
                 "--rerun", str(path)).returncode == 0
    ents = read_rrd(path)
    (colors,) = column(ents, "/knee/graft", "LineStrips3D:colors")
    assert len(colors) > 1 and len({rgba(c)[:3] for c in colors}) == 1
    r, g, b, _ = rgba(colors[0])
    assert r == g == b


def test_bad_output_directory_is_one_line_error(tmp_path):
    code, _out, err = run("model", "cases", "--rerun", tmp_path / "missing" / "x.rrd")
    assert code == 2
    err = err.strip()
    assert err.count("\n") == 0 and "does not exist" in err


def test_failure_leaves_nothing_half_written(tmp_path):
    from kneerig import viz

    target = tmp_path / "out.rrd"
    with pytest.raises(RuntimeError):
        with viz.open_stream(str(target)) as rec:
            import rerun as rr

            rec.log("x", rr.TextLog("partial"))
            raise RuntimeError("boom")
    assert os.listdir(tmp_path) == []


def test_exaggeration_must_be_positive(tmp_path):
    from knee_model.cases import table1_cases
    from knee_model.knee import load_knee
    from knee_model.scene import save_cases_scene

    with pytest.raises(BadInputError):
        save_cases_scene(tmp_path / "x.rrd", cases=table1_cases(load_knee()), exaggerate=0)
    assert os.listdir(tmp_path) == []
