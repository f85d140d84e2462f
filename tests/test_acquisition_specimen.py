"""Specimen stiffness formulas against the paper's reference numbers; specimen validation."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from acquisition.specimen import (CreepModel, SpecimenProperties, ViscoelasticKnee,
                                  validate_stiffness)
from kneerig.errors import BadFileError, BadValueError, StiffnessError
from tests.helpers import REFERENCE_PATH

REPO = Path(__file__).resolve().parents[1]
REF = json.loads(REFERENCE_PATH.read_text())


def test_shipped_copy_equals_shared_reference():
    shipped = json.loads((REPO / "kneerig" / "data" / "loch1992.json").read_text())
    assert shipped == REF


def test_k_acl_and_k_layer_match_reference():
    spec = SpecimenProperties.paper()
    np.testing.assert_allclose(spec.k_acl(), np.array(REF["K_acl_rad"]), atol=2e-4, rtol=1e-6)
    np.testing.assert_allclose(spec.k_layer(), np.array(REF["K_layer_rad"]), atol=1e-9)


def test_series_stiffness_matches_paper_equations():
    spec = SpecimenProperties.paper()
    # eq 19 (no ACL, with cartilage) as printed, 3 significant figures
    K19 = np.array(REF["acl_cut_series"]["K_joint_noacl_printed_eq19"])
    np.testing.assert_allclose(spec.stiffness("acl_cut"), K19, rtol=0.01, atol=1.0)
    # the cartilage layer's share of K33: 100.6 = 50.3 N / 0.5 mm (the paper's assumed u33)
    F = REF["acl_cut_series"]["F_diag"]
    assert spec.stiffness("acl_cut")[2, 2] == pytest.approx(F[2] / REF["experiment"]["u33_assumed_mm"])
    # eq 20 (intact) as printed, 3 significant figures
    K20 = np.array(REF["intact_series"]["K_joint_acl_printed_eq20"])
    # tolerance: 1 % of the entry plus the rounding of the printed summands (0.15 % of each),
    # which matters where eq 19 and K_ACL nearly cancel (K45 = 46900 - 43748)
    tol = 0.01 * np.abs(K20) + 0.0015 * (np.abs(K19) + np.abs(spec.k_acl())) + 0.5
    assert np.all(np.abs(spec.stiffness("intact") - K20) <= tol)


def _write(tmp_path: Path, doc) -> Path:
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(doc))
    return path


def test_specimen_file_round_trip(tmp_path):
    doc = {k: REF[k] for k in ("K_knee_rad", "acl", "cartilage")}
    spec = SpecimenProperties.from_file(_write(tmp_path, doc))
    np.testing.assert_array_equal(spec.K_knee, np.array(REF["K_knee_rad"]))
    assert spec.specimen_id == "spec"


@pytest.mark.parametrize("mutate, error, match", [
    (lambda d: d.pop("acl"), BadFileError, "missing key 'acl'"),
    (lambda d: d.__setitem__("K_knee_rad", [[1.0] * 6] * 5), StiffnessError, "6x6"),
    (lambda d: d["K_knee_rad"][0].__setitem__(1, 5.0), StiffnessError, "not symmetric"),
    (lambda d: d.__setitem__("K_knee_rad", (-np.eye(6)).tolist()), StiffnessError, "positive definite"),
    (lambda d: d["acl"].__setitem__("stiffness_N_per_mm", "stiff"), BadValueError, "finite number"),
])
def test_bad_specimen_one_line_error(tmp_path, mutate, error, match):
    doc = json.loads(json.dumps({k: REF[k] for k in ("K_knee_rad", "acl", "cartilage")}))
    mutate(doc)
    with pytest.raises(error, match=match) as info:
        SpecimenProperties.from_file(_write(tmp_path, doc))
    assert "\n" not in str(info.value)


def test_unreadable_specimen(tmp_path):
    with pytest.raises(BadFileError, match="does not exist"):
        SpecimenProperties.from_file(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(BadFileError, match="not valid JSON"):
        SpecimenProperties.from_file(bad)


def test_validate_stiffness_nan():
    K = np.eye(6)
    K[2, 2] = np.nan
    with pytest.raises(StiffnessError, match="non-finite"):
        validate_stiffness(K, "K")


def test_creep_settles_as_the_paper_relied_on():
    """20-30 s after a step the response is within 0.1 % of the static value."""
    knee = ViscoelasticKnee(creep=CreepModel())
    target = np.array([2.0, 0, 0, 0.01, 0, 0])
    knee.set_target(target)
    dt = 0.01
    q = knee.advance(3001, dt)
    a, tau = np.array(CreepModel().amplitudes), np.array(CreepModel().time_constants_s)
    t = np.arange(3001) * dt
    expected = np.outer(1 - (a[None, :] * np.exp(-t[:, None] / tau)).sum(axis=1), target)
    np.testing.assert_allclose(q, expected, atol=1e-12)
    assert q[0, 0] == pytest.approx(2.0 * (1 - a.sum()))
    window = q[2000:3001, 0]
    assert np.abs(window / 2.0 - 1).max() < 1e-3
