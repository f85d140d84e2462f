"""Reduction end-to-end on small synthetic recordings written here (independent of the simulator).

The writer below builds a recording from first principles (recordings/README.md): a known K per
series, q = K^-1 (f - f_preload) as exact steps, the tibial pose T_eq @ pose(q) turned into
potentiometer volts by the ISL's inverse kinematics, and the wrench turned into load-cell volts by
inverting the load-cell calibration. It lets the tests damage recordings in controlled ways.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest

from acquisition import isl as isl_mod
from recordings import recording_format as rf
from acquisition.rigid import invert, move_wrench, pose_from_q
from kneerig.testing import run
from tests.helpers import REFERENCE_PATH, random_spd

REFERENCE = json.loads(REFERENCE_PATH.read_text())


# --------------------------------------------------------------------------------------------
# synthetic writer
# --------------------------------------------------------------------------------------------
def _loadcell_calibration() -> dict:
    rng = np.random.default_rng(7)
    M = np.diag([200.0, 200.0, 400.0, 20000.0, 20000.0, 15000.0]) @ (np.eye(6) + 0.02 * rng.standard_normal((6, 6)))
    T = pose_from_q(np.array([3.0, -2.0, -40.0, 0.05, -0.03, 0.4]))
    return {"channel_names": [f"bridge_{i + 1}" for i in range(6)], "matrix_wrench_per_V": M.tolist(),
            "zero_V": (0.01 * np.arange(6)).tolist(), "T_tibia_loadcell": T.tolist()}


def loads_for(K: np.ndarray) -> np.ndarray:
    """Diagonal loads giving ~2 mm / ~3 deg diagonal responses."""
    C = np.linalg.inv(K)
    target = np.array([2.0, 2.0, 1.0, 0.05, 0.05, 0.05])
    return target / np.diag(C)


def write_recording(
    path: Path,
    *,
    K: dict[str, np.ndarray],
    F: dict[str, np.ndarray] | None = None,
    rate_hz: float = 20.0,
    repeats: int = 2,
    baseline_s: float = 8.0,
    hold_s: float = 32.0,
    events: bool = True,
    drop_topics: tuple[str, ...] = (),
    calibration: bool = True,
    truncate_fraction: float | None = None,
    load_misalign: float = 0.0,
    series_order: tuple[str, ...] = ("intact", "acl_cut"),
    skip_loads: dict[str, tuple[int, ...]] | None = None,
) -> Path:
    """Write a synthetic kneerig recording; returns ``path``."""
    from mcap.writer import CompressionType, Writer

    geometry = isl_mod.default_isl()
    pots = isl_mod.default_potentiometers()
    isl_cal = isl_mod.ISLCalibration(geometry=geometry, potentiometers=pots).to_calibration()
    lc_cal = _loadcell_calibration()
    M = np.array(lc_cal["matrix_wrench_per_V"])
    zero = np.array(lc_cal["zero_V"])
    T_tl = np.array(lc_cal["T_tibia_loadcell"])
    T_lt = invert(T_tl)
    period_ns = int(round(1e9 / rate_hz))
    block = int(round(0.5 * rate_hz))
    theta_eq = np.radians(isl_mod.DEFAULT_THETA_EQ_DEG)
    preload = np.array([89.0, 0, 0, 0, 0, 0])
    rng = np.random.default_rng(11)
    # timeline: rows (t_ns, q (6), f (6)) sample by sample, with events
    t0_ns = 1_700_000_000_000_000_000
    qs: list[np.ndarray] = []
    fs: list[np.ndarray] = []
    evs: list[rf.ProtocolEvent] = [rf.ProtocolEvent(t_ns=t0_ns, kind="session_start")]
    T_eqs: list[np.ndarray] = []
    n = 0
    for s_index, series in enumerate(series_order):
        Ks = K[series]
        Fs = F[series] if F else loads_for(Ks)
        q_eq = np.array([0.5, -0.3, 0.2, 0.01, -0.02, 0.015]) * (s_index + 1)
        T_eq = pose_from_q(q_eq)
        evs.append(rf.ProtocolEvent(t_ns=t0_ns + n * period_ns, kind="series_start", series=series))
        for j in range(6):
            if skip_loads and j in skip_loads.get(series, ()):
                continue
            for r in range(repeats):
                fj = np.zeros(6)
                fj[j] = Fs[j]
                if load_misalign:
                    fj += load_misalign * Fs * rng.standard_normal(6) * (np.arange(6) != j)
                q_inc = np.linalg.solve(Ks, fj)
                nb = int(baseline_s * rate_hz)
                nh = int(hold_s * rate_hz)
                for k in range(nb):
                    qs.append(np.zeros(6)); fs.append(preload.copy())
                t_app = t0_ns + (n + nb) * period_ns - period_ns // 3  # between samples
                evs.append(rf.ProtocolEvent(t_ns=t_app, kind="load_applied", series=series, load_index=j,
                                            repeat=r, nominal_wrench=tuple(np.eye(6)[j] * Fs[j])))
                for k in range(nh):
                    qs.append(q_inc); fs.append(preload + fj)
                evs.append(rf.ProtocolEvent(t_ns=t0_ns + (n + nb + nh) * period_ns - period_ns // 3,
                                            kind="load_removed", series=series, load_index=j, repeat=r))
                n += nb + nh
        T_eqs.extend([T_eq] * (n - len(T_eqs)))
        evs.append(rf.ProtocolEvent(t_ns=t0_ns + n * period_ns, kind="series_end", series=series))
        if series == "intact" and "acl_cut" in series_order:
            evs.append(rf.ProtocolEvent(t_ns=t0_ns + n * period_ns + 1, kind="acl_cut"))
    pad = (-len(qs)) % block
    for _ in range(pad):
        qs.append(np.zeros(6)); fs.append(preload.copy()); T_eqs.append(T_eqs[-1])
    n = len(qs)
    evs.append(rf.ProtocolEvent(t_ns=t0_ns + n * period_ns, kind="session_end", status="completed"))
    q = np.array(qs)
    f = np.array(fs)
    T_eq_arr = np.array(T_eqs)
    T = T_eq_arr @ pose_from_q(q)
    theta = isl_mod.inverse_kinematics(geometry, T, guess=theta_eq)
    v_isl = pots.volts_from_theta(theta)
    R = pose_from_q(q)[:, :3, :3]
    Rt = np.swapaxes(R, 1, 2)
    w_t = np.concatenate([np.einsum("nij,nj->ni", Rt, f[:, :3]), np.einsum("nij,nj->ni", Rt, f[:, 3:])], axis=1)
    w_lc = move_wrench(w_t, np.broadcast_to(T_lt, (n, 4, 4)))
    v_lc = np.linalg.solve(M, w_lc.T).T + zero
    session = {"format": rf.FORMAT_VERSION, "specimen_id": "synthetic", "knee_side": "right", "flexion_deg": 0.0,
               "operator": "test", "date": "2026-01-01", "software_version": "test", "sample_rate_Hz": rate_hz,
               "block_samples": block, "protocol": {"series": list(series_order)}}
    buf = io.BytesIO()
    w = Writer(buf, compression=CompressionType.ZSTD, chunk_size=64 * 1024)
    w.start(profile="", library="test")
    sid_b = w.register_schema(rf.SAMPLE_BLOCK_SCHEMA, "protobuf", rf.file_descriptor_set_bytes())
    sid_e = w.register_schema(rf.PROTOCOL_EVENT_SCHEMA, "protobuf", rf.file_descriptor_set_bytes())
    ch = {}
    for topic, dev in ((rf.TOPIC_ISL, "isl"), (rf.TOPIC_LOADCELL, "load_cell")):
        if topic not in drop_topics:
            ch[topic] = w.register_channel(topic, "protobuf", sid_b, metadata={"device": dev})
    ch_e = w.register_channel(rf.TOPIC_EVENTS, "protobuf", sid_e, metadata={"device": "protocol"})
    w.add_metadata(rf.METADATA_SESSION, {"json": json.dumps(session)})
    if calibration:
        w.add_metadata(rf.METADATA_CALIBRATION, {"json": json.dumps(
            {"format": "kneerig.calibration.v1", "isl": isl_cal, "load_cell": lc_cal})})
    ev_iter = iter(sorted(evs, key=lambda e: e.t_ns))
    next_ev = next(ev_iter, None)
    for b in range(n // block):
        t_b = t0_ns + b * block * period_ns
        while next_ev is not None and next_ev.t_ns <= t_b:
            if events:
                w.add_message(ch_e, log_time=next_ev.t_ns, data=rf.encode_event(next_ev), publish_time=next_ev.t_ns)
            next_ev = next(ev_iter, None)
        for topic, v in ((rf.TOPIC_ISL, v_isl), (rf.TOPIC_LOADCELL, v_lc)):
            if topic in ch:
                data = rf.encode_sample_block(sequence=b, t0_ns=t_b, period_ns=period_ns, volts=v[b * block:(b + 1) * block])
                w.add_message(ch[topic], log_time=t_b, data=data, publish_time=t_b, sequence=b)
    while next_ev is not None:
        if events:
            w.add_message(ch_e, log_time=next_ev.t_ns, data=rf.encode_event(next_ev), publish_time=next_ev.t_ns)
        next_ev = next(ev_iter, None)
    w.finish()
    data = buf.getvalue()
    if truncate_fraction is not None:
        data = data[: int(len(data) * truncate_fraction)]
    path.write_bytes(data)
    return path


def identify_json(path: Path, *extra: str) -> dict:
    res = run("identify", path, "--json", *extra)
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout)


THRESHOLDS_OFF = ("--threshold-mm", "0", "--threshold-deg", "0", "--assume-diagonal-mm", "0",
                  "--assume-diagonal-deg", "0")


# --------------------------------------------------------------------------------------------
# fixtures
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="session")
def spd_recordings(tmp_path_factory: pytest.TempPathFactory) -> list[tuple[Path, np.ndarray, np.ndarray]]:
    out = []
    d = tmp_path_factory.mktemp("synth_spd")
    for seed in (1, 2, 3):
        K_cut = random_spd(seed)
        K_int = K_cut + random_spd(100 + seed) * 0.3
        out.append((write_recording(d / f"spd{seed}.mcap", K={"acl_cut": K_cut, "intact": K_int}), K_cut, K_int))
    return out


@pytest.fixture(scope="session")
def paper_recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    a = REFERENCE["acl_cut_series"]
    K_cut = np.array(a["K_joint_noacl_from_F_U_rad"])
    K_int = np.array(REFERENCE["K_knee_rad"]) + np.array(REFERENCE["K_layer_rad"]) + np.array(REFERENCE["K_acl_rad"])
    F = {"acl_cut": np.array(a["F_diag"]), "intact": np.array(REFERENCE["intact_series"]["F_diag_inferred"])}
    return write_recording(tmp_path_factory.mktemp("synth_paper") / "paper.mcap",
                           K={"acl_cut": K_cut, "intact": K_int}, F=F)


# --------------------------------------------------------------------------------------------
# tests
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("index", [0, 1, 2])
def test_random_spd_recovered_exactly(spd_recordings, index: int) -> None:
    path, K_cut, K_int = spd_recordings[index]
    doc = identify_json(path, *THRESHOLDS_OFF)
    K = np.array(doc["K_joint_acl_cut"])
    assert np.linalg.norm(K - K_cut) / np.linalg.norm(K_cut) < 1e-3
    Ki = np.array(doc["K_joint_intact_measured"])
    assert np.linalg.norm(Ki - K_int) / np.linalg.norm(K_int) < 1e-3
    lsq = identify_json(path, "--method", "lsq")
    assert np.linalg.norm(np.array(lsq["K_joint_acl_cut"]) - K_cut) / np.linalg.norm(K_cut) < 1e-3


def test_paper_knee_thresholds_off_matches_eq19(paper_recording: Path) -> None:
    doc = identify_json(paper_recording, *THRESHOLDS_OFF)
    K_ref = np.array(REFERENCE["acl_cut_series"]["K_joint_noacl_from_F_U_rad"])
    K = np.array(doc["K_joint_acl_cut"])
    assert np.all(np.abs(np.diag(K) / np.diag(K_ref) - 1) < 1e-3)
    # K_knee = eq 19 - K_layer = the reference K_knee
    assert np.allclose(doc["K_knee_rad"], REFERENCE["K_knee_rad"], rtol=1e-3, atol=0.05)
    assert doc["F"]["acl_cut"] == pytest.approx(REFERENCE["acl_cut_series"]["F_diag"], rel=1e-6)
    # U in mm/deg is the exact response, which rounds to the paper's adjusted U (except U46/U45)
    assert np.allclose(doc["U"]["acl_cut"], REFERENCE["acl_cut_series"]["U_adjusted_mm_deg"], atol=0.01)
    # validation against the exact intact knee: nothing differs
    assert doc["validation"]["significant_differences"] == 0


def test_no_events_detects_steps(tmp_path: Path) -> None:
    K_cut = random_spd(5)
    K_int = K_cut + random_spd(55) * 0.3
    path = write_recording(tmp_path / "noev.mcap", K={"acl_cut": K_cut, "intact": K_int}, events=False)
    doc = identify_json(path, *THRESHOLDS_OFF)
    assert doc["segmentation"] == "detected"
    assert any("detected from the load-cell signal" in w for w in doc["warnings"])
    K = np.array(doc["K_joint_acl_cut"])
    # block-resolution windows on exact steps still give the exact K
    assert np.linalg.norm(K - K_cut) / np.linalg.norm(K_cut) < 1e-3


def test_misaligned_loads_lsq_uses_measured_wrench(tmp_path: Path) -> None:
    K_cut = random_spd(9)
    path = write_recording(tmp_path / "mis.mcap", K={"acl_cut": K_cut, "intact": K_cut * 1.2}, load_misalign=0.08,
                           repeats=3)
    lsq = identify_json(path, "--method", "lsq")
    paper = identify_json(path, *THRESHOLDS_OFF)
    err_lsq = np.linalg.norm(np.array(lsq["K_joint_acl_cut"]) - K_cut) / np.linalg.norm(K_cut)
    err_paper = np.linalg.norm(np.array(paper["K_joint_acl_cut"]) - K_cut) / np.linalg.norm(K_cut)
    assert err_lsq < 1e-3
    assert err_paper > 10 * err_lsq
    assert any("misaligned" in w for w in paper["warnings"])


def test_result_loads_in_model(paper_recording: Path, tmp_path: Path) -> None:
    out = tmp_path / "result.json"
    res = run("identify", paper_recording, *THRESHOLDS_OFF, "--out", out)
    assert res.returncode == 0, res.stderr
    assert "K_joint" in res.stdout and "validation" in res.stdout
    doc = json.loads(out.read_text())
    import hashlib

    assert doc["provenance"]["input_sha256"] == hashlib.sha256(paper_recording.read_bytes()).hexdigest()
    assert doc["provenance"]["parameters"]["threshold_mm"] == 0
    from kneerig import __version__

    assert doc["provenance"]["software_version"] == __version__
    # knee_model loads it (the test may import knee_model; the reduction may not)
    from knee_model.knee import load_knee

    knee = load_knee(out)
    assert np.allclose(knee.K_knee, doc["K_knee_rad"])
    # existing --out without --force is refused, one line, exit 2
    res = run("identify", paper_recording, "--out", out)
    assert res.returncode == 2 and "exists" in res.stderr and "Traceback" not in res.stderr


# ---- bad inputs
def _expect_error(*args: str, match: str) -> str:
    res = run(*args)
    assert res.returncode == 2, (res.returncode, res.stderr)
    assert "Traceback" not in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert match in res.stderr, res.stderr
    return res.stderr


def test_not_an_mcap(tmp_path: Path) -> None:
    p = tmp_path / "x.mcap"
    p.write_text("hello, I am not a recording\n")
    _expect_error("identify", p, match="not an MCAP")
    _expect_error("identify", tmp_path / "missing.mcap", match="does not exist")


def test_missing_channel(tmp_path: Path) -> None:
    K = random_spd(3)
    p = write_recording(tmp_path / "nolc.mcap", K={"acl_cut": K, "intact": K}, drop_topics=(rf.TOPIC_LOADCELL,),
                        repeats=1)
    _expect_error("identify", p, match="/loadcell/bridges")


def test_missing_calibration_and_override(tmp_path: Path) -> None:
    K = random_spd(4)
    p = write_recording(tmp_path / "nocal.mcap", K={"acl_cut": K, "intact": K * 1.1}, calibration=False, repeats=1)
    _expect_error("identify", p, match="calibration")
    # the same calibration given as a file works
    lc = _loadcell_calibration()
    isl_cal = isl_mod.ISLCalibration(geometry=isl_mod.default_isl(),
                                     potentiometers=isl_mod.default_potentiometers()).to_calibration()
    cal = tmp_path / "cal.json"
    cal.write_text(json.dumps({"format": "kneerig.calibration.v1", "isl": isl_cal, "load_cell": lc}))
    doc = identify_json(p, "--calibration", cal, *THRESHOLDS_OFF)
    assert np.linalg.norm(np.array(doc["K_joint_acl_cut"]) - K) / np.linalg.norm(K) < 1e-3
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"isl": isl_cal}))
    _expect_error("identify", p, "--calibration", bad, match="load_cell")


def test_truncated_file(tmp_path: Path) -> None:
    K = random_spd(6)
    # truncated in the ACL-cut series: no K can be given, the message names what is missing
    p = write_recording(tmp_path / "t.mcap", K={"acl_cut": K, "intact": K * 1.1}, repeats=1, truncate_fraction=0.8)
    err = _expect_error("identify", p, match="acl_cut")
    assert "truncated" in err
    # truncated after the ACL-cut series was recorded first: K is identified, validation skipped
    p2 = write_recording(tmp_path / "t2.mcap", K={"acl_cut": K, "intact": K * 1.1}, repeats=1,
                         series_order=("acl_cut", "intact"), truncate_fraction=0.75)
    doc = identify_json(p2, *THRESHOLDS_OFF)
    assert any("truncated" in w for w in doc["warnings"])
    assert doc["validation"].get("skipped")
    assert np.linalg.norm(np.array(doc["K_joint_acl_cut"]) - K) / np.linalg.norm(K) < 1e-3


def test_load_with_no_repeat(tmp_path: Path) -> None:
    K = random_spd(8)
    p = write_recording(tmp_path / "skip.mcap", K={"acl_cut": K, "intact": K * 1.1}, repeats=1,
                        skip_loads={"acl_cut": (4,)})
    _expect_error("identify", p, match="my")


def test_no_events_no_steps(tmp_path: Path) -> None:
    K = random_spd(8)
    F0 = {"acl_cut": np.zeros(6), "intact": np.zeros(6)}
    p = write_recording(tmp_path / "flat.mcap", K={"acl_cut": K, "intact": K}, F=F0, events=False, repeats=1)
    _expect_error("identify", p, match="no load steps")


def test_singular_u(tmp_path: Path) -> None:
    K = random_spd(10)
    F = {"acl_cut": loads_for(K), "intact": loads_for(K)}
    F["acl_cut"][2] = 1e-9  # fz "applied" but nothing measurable: a zero column of U
    p = write_recording(tmp_path / "sing.mcap", K={"acl_cut": K, "intact": K}, F=F, repeats=1)
    _expect_error("identify", p, *THRESHOLDS_OFF, match="singular")
