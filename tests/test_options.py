"""The options and option files of identify, simulate and model (reduction/options.py,
kneerig.inputs, kneerig.validate): options that cannot mislead, one knee for specimen,
reduction and model.

Expected numbers come from the paper's reference file, the recording's own protocol plan and
``simulation_truth`` (read with mcap's reader, not kneerig's), or closed forms.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from kneerig.testing import run

REPO = Path(__file__).resolve().parents[1]
REC = REPO / "recordings" / "loch1992_reference.mcap"


def _metadata() -> dict:
    with open(REC, "rb") as fh:
        return {m.name: json.loads(m.metadata["json"]) for m in make_reader(fh).iter_metadata()}


@pytest.fixture(scope="module")
def meta() -> dict:
    return _metadata()


def _one_line_exit2(argv, *fragments: str) -> str:
    code, _out, err = run(*argv)
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    return lines[0]


# --------------------------------------------------------------------------------------------
# default options: K unchanged, no creep warning
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def default_result():
    from reduction.identify import IdentifyOptions, identify_recording

    return identify_recording(REC, options=IdentifyOptions())


def test_default_options_give_the_papers_knee_and_no_creep_warning(default_result, reference):
    r = default_result
    np.testing.assert_allclose(r.K_layer, reference["K_layer_rad"], atol=1e-9)
    np.testing.assert_allclose(r.K_acl, reference["K_acl_rad"], rtol=1e-5, atol=1e-3)
    # K33 = F3 / u33 - K_layer33 with the paper's assumed u33 = 0.5 mm: 50.6 N/mm
    assert r.K_knee[2, 2] == pytest.approx(reference["K_knee_rad"][2][2], rel=2e-3)
    assert r.measurement.segmentation == "events"
    assert not [w for w in r.warnings if "creep" in w]
    assert not any(s.creeping for s in r.measurement.segments)


# --------------------------------------------------------------------------------------------
# creep on a short window, against the simulator's truth
# --------------------------------------------------------------------------------------------
def _true_drift_share(creep: dict, *, window_s, rate_hz: float, block_samples: int) -> float:
    """Drift (least-squares slope of the block means x window length) / window mean of the
    simulator's creep response ``1 - sum a_i exp(-t / tau_i)`` after a step at t = 0."""
    a = np.array(creep["amplitudes"])
    tau = np.array(creep["time_constants_s"])
    k0, k1 = round(window_s[0] * rate_hz), round(window_s[1] * rate_hz)
    t = np.arange(k0, k1) / rate_hz
    shape = 1.0 - (a * np.exp(-t[:, None] / tau)).sum(axis=1)
    blocks = np.arange(k0, k1) // block_samples
    ids = np.unique(blocks)
    means = np.array([shape[blocks == b].mean() for b in ids])
    mids = np.array([t[blocks == b].mean() for b in ids])
    slope = np.polyfit(mids, means, 1)[0]
    return slope * (window_s[1] - window_s[0]) / shape.mean()


def test_short_read_window_is_named_as_creeping_as_the_truth_says(meta, default_result):
    from reduction.measure import MeasureOptions, measure_recording

    creep = meta["simulation_truth"]["noise"]["creep"]
    rate, block = meta["session"]["sample_rate_Hz"], meta["session"]["block_samples"]
    truth = _true_drift_share(creep, window_s=(0.0, 1.0), rate_hz=rate, block_samples=block)
    settled = _true_drift_share(creep, window_s=(20.0, 30.0), rate_hz=rate, block_samples=block)
    assert truth > 0.05 and abs(settled) < 1e-3  # the truth: 0-1 s creeps, 20-30 s has settled

    m = measure_recording(REC, options=MeasureOptions(window_s=(0.0, 1.0)))
    pooled = [w for w in m.warnings if "read windows 0-1 s are still creeping" in w]
    assert [w.split(":")[0] for w in pooled] == ["intact", "acl_cut"]
    for w in pooled:
        share = float(re.search(r"moved ([+-][\d.]+)% of its increment", w).group(1)) / 100
        assert share == pytest.approx(truth, abs=0.015), w
    # windows named one by one: load, repeat, how much it moved
    named = [w for w in m.warnings if re.match(r"(intact|acl_cut) (fx|fy|fz|mx|my|mz) repeat \d: read "
                                               r"window 0-1 s still creeping: \w+ moved [+-]", w)]
    flagged = [s for s in m.segments if s.creeping]
    assert len(named) == len(flagged) >= 12
    # the rotations (large, precisely measured increments) are each flagged and move as the truth
    for seg in (s for s in m.segments if s.load_index >= 4):
        j = seg.load_index
        assert seg.creeping, (seg.series, j, seg.repeat)
        assert seg.slope[j] * 1.0 / seg.dq[j] == pytest.approx(truth, abs=0.03)


# --------------------------------------------------------------------------------------------
# baselines and windows that overlap another action: one line naming the option and overlap
# --------------------------------------------------------------------------------------------
def test_baseline_reaching_into_the_previous_load_is_refused(meta):
    plan = meta["session"]["protocol"]
    removed = plan["settle_s"] + plan["baseline_s"] + plan["hold_s"]  # intact fx repeat 0
    applied_next = removed + plan["recovery_s"] + plan["baseline_s"]
    for baseline in (16, 20):
        before = baseline - (applied_next - removed)
        _one_line_exit2(["identify", REC, "--baseline-s", baseline],
                        f"--baseline-s {baseline}: the baseline of intact fx repeat 2 starts "
                        f"{before:.1f} s before the load of intact fx repeat 1 was removed (at {removed:.1f} s)")


def test_baseline_before_the_series_start_is_refused_not_switched_to_detection():
    # a baseline within the option's range (a day) that still reaches before the series start
    line = _one_line_exit2(["identify", REC, "--baseline-s", "80000"], "--baseline-s 80000",
                           "the intact series started (at 0.0 s)")
    assert "detected" not in line and "damaged" not in line
    # beyond the range it is refused at the option, before the recording is read
    line = _one_line_exit2(["identify", REC, "--baseline-s", "1e9"], "--baseline-s",
                           "<= 86400 s")
    assert "detected" not in line and "damaged" not in line


def test_read_window_past_the_hold_is_refused(meta):
    plan = meta["session"]["protocol"]
    hold = plan["hold_s"]
    _one_line_exit2(["identify", REC, "--window-s", "20", hold + 1],
                    f"--window-s 20 {hold + 1:g}: the read window of intact fx repeat 1 ends 1.0 s after "
                    f"the load was removed (at {plan['settle_s'] + plan['baseline_s'] + hold:.1f} s, "
                    f"after a {hold:.1f} s hold)")


# --------------------------------------------------------------------------------------------
# geometry and stiffness inputs: one validator, the model's
# --------------------------------------------------------------------------------------------
def _geometry(tmp_path, reference, name, *, acl=None, cartilage=None, raw: str | None = None) -> Path:
    path = tmp_path / name
    if raw is not None:
        path.write_bytes(raw.encode() if isinstance(raw, str) else raw)
        return path
    doc = {"acl": {**reference["acl"], **(acl or {})}, "cartilage": {**reference["cartilage"], **(cartilage or {})}}
    path.write_text(json.dumps(doc))
    return path


@pytest.mark.parametrize("change, fragment", [
    ({"cartilage": {"contact_points_tibia_mm": []}}, "contact_points_tibia_mm must hold at least one point"),
    ({"cartilage": {"stiffness_N_per_mm": True}}, "cartilage stiffness_N_per_mm must be a finite number, got True"),
    ({"acl": {"stiffness_N_per_mm": "23.4"}}, "acl stiffness_N_per_mm must be a finite number, got '23.4'"),
    ({"cartilage": {"contact_normals": [[0, 0, 1], [0, 0, 0]]}}, "contact_normals[1] is the zero vector"),
    ({"acl": {"tibia_attachment_mm": [16, 11.5, True]}}, "must be a finite number, got True"),
])
def test_bad_geometry_is_refused_by_identify_and_the_model_alike(tmp_path, reference, change, fragment):
    path = _geometry(tmp_path, reference, "g.json", **change)
    _one_line_exit2(["identify", REC, "--geometry", path], f"--geometry '{path}'", fragment)
    knee = {**json.loads(path.read_text()), "K_knee_rad": reference["K_knee_rad"]}
    stiff = tmp_path / "knee.json"
    stiff.write_text(json.dumps(knee))
    _one_line_exit2(["model", "cases", "--stiffness", stiff], f"--stiffness '{stiff}'", fragment)


def test_stiffness_matrix_entries_must_be_numbers(tmp_path, reference):
    K = [list(row) for row in reference["K_knee_rad"]]
    K[1][1] = "33.2494"
    path = tmp_path / "knee.json"
    path.write_text(json.dumps({"K_knee_rad": K, "acl": reference["acl"], "cartilage": reference["cartilage"]}))
    _one_line_exit2(["model", "cases", "--stiffness", path], "K_knee[1][1] is '33.2494', not a number")


# --------------------------------------------------------------------------------------------
# one JSON reader for every JSON option
# --------------------------------------------------------------------------------------------
FAULTS = {
    "deep": ("[" * 100_000 + "]" * 100_000, "nested too deeply"),
    "utf8": (b'{"acl": "\xff\xfe"}', "not UTF-8 text"),
    "notjson": ("{ not json", "not valid JSON"),
    "list": ("[1, 2]", "must hold a JSON object"),
    "nan": ('{"x": NaN}', "NaN is not a finite number"),
    "missing": (None, "does not exist"),
    "directory": (None, "is a directory"),
}


def _fault_file(tmp_path: Path, kind: str) -> Path:
    raw = FAULTS[kind][0]
    if kind == "missing":
        return tmp_path / "nowhere.json"
    if kind == "directory":
        return tmp_path
    path = tmp_path / f"{kind}.json"
    path.write_bytes(raw if isinstance(raw, bytes) else raw.encode())
    return path


@pytest.mark.parametrize("kind", sorted(FAULTS))
@pytest.mark.parametrize("option", ["--geometry", "--calibration", "--stiffness", "--specimen"])
def test_every_json_option_refuses_every_bad_file_in_one_line(tmp_path, option, kind):
    path = _fault_file(tmp_path, kind)
    argv = {"--geometry": ["identify", REC, "--geometry", path],
            "--calibration": ["identify", REC, "--calibration", path],
            "--stiffness": ["model", "cases", "--stiffness", path],
            "--specimen": ["simulate", "--out", tmp_path / "x.mcap", "--specimen", path]}[option]
    _one_line_exit2(argv, f"{option} '{path}'", FAULTS[kind][1])
    assert not (tmp_path / "x.mcap").exists()


def test_json_larger_than_the_limit_is_refused_unread(tmp_path):
    from kneerig.jsonio import MAX_JSON_BYTES

    path = tmp_path / "huge.json"
    with open(path, "wb") as fh:  # sparse: costs no disk
        fh.truncate(MAX_JSON_BYTES + 1)
    _one_line_exit2(["identify", REC, "--geometry", path], "at most 64 MiB")


# --------------------------------------------------------------------------------------------
# one knee, one copy of the paper's data, one validator
# --------------------------------------------------------------------------------------------
def test_one_knee_for_specimen_reduction_and_model(reference):
    import kneerig.knee as kk
    import knee_model.knee as mk
    from acquisition.specimen import SpecimenProperties

    assert mk.Knee is kk.Knee and mk.Graft is kk.Graft and mk.Cartilage is kk.Cartilage
    spec = SpecimenProperties.paper()
    assert isinstance(spec.knee, kk.Knee)
    # K_joint = K_knee + K_layer + K_ACL with the reference file's printed element matrices
    expected = np.array(reference["K_knee_rad"]) + np.array(reference["K_layer_rad"]) + np.array(reference["K_acl_rad"])
    np.testing.assert_allclose(spec.stiffness("intact"), expected, rtol=1e-6, atol=2e-3)
    np.testing.assert_array_equal(spec.stiffness("intact"), kk.load_knee().K_joint())
    # the project's files, not what `pip install .` (the README's first command) builds from
    # them: build/lib/ holds a copy of the package data
    copies = [p for p in REPO.rglob("loch1992.json")
              if ".git" not in p.parts and p.relative_to(REPO).parts[0] not in ("build", "dist")]
    assert copies == [REPO / "kneerig" / "data" / "loch1992.json"]
    assert (REPO / "kneerig" / "data" / "loch1992.json").read_bytes() == \
        (REPO.parent / "shared" / "reference" / "loch1992.json").read_bytes()
    for src in (REPO / "reduction").glob("*.py"):
        assert "find_spec" not in src.read_text(), src


@pytest.mark.parametrize("value", [True, False, "23.4", None, math.nan, math.inf, [1.0]])
def test_a_number_is_not_a_bool_a_string_or_non_finite(value):
    from kneerig import validate
    from kneerig.errors import BadValueError

    with pytest.raises(BadValueError, match="must be a finite number"):
        validate.number(value, name="k")


def test_numbers_of_every_numeric_type_pass():
    from kneerig import validate

    assert validate.number(np.float32(2.5), name="k") == 2.5
    assert validate.number(3, name="k") == 3.0
    assert validate.vector(np.arange(3), name="p").tolist() == [0.0, 1.0, 2.0]
