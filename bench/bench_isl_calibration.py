"""Benchmark the ISL calibration end to end on the paper's full protocol.

Usage::

    python bench/bench_isl_calibration.py [--isl-seeds 7 8 9] [--rate 100] [--cal-rate 1000]
        [--poses 40] [--workdir /tmp/kbench-islcal]

For each physical linkage S (``--isl-seed S``):

1. ``kneerig simulate-calibration --isl-seed S --poses N --rate CAL_RATE`` and ``kneerig
   calibrate``: held-out RMS/worst pose error with the drawing, calibrated, and with the true
   linkage through the same noise (the noise floor; read from ``simulation_truth``).
2. ``kneerig simulate --isl-seed S`` of the held-out knee (cohort seed 4242, never the paper's)
   with the paper's full protocol and noise at ``--rate``; identify (paper and lsq methods) with
   the recording's nominal calibration, with the calibration file, and with the true linkage.
   Reports the scale-balanced relative Frobenius error of K_knee against the true linkage's
   result: the uncalibrated bias and the calibrated error (goal: < 2 %).
3. Time: calibrate's wall time relative to identify's on the same machine in the same run.

Prints one JSON object with the numbers.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def scale_balanced_error(K: np.ndarray, K_true: np.ndarray) -> float:
    from bench.common import scale_balanced_error as sbe  # the one definition

    return sbe(K, K_true)


def metadata(path: Path) -> dict:
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        return {m.name: json.loads(m.metadata["json"]) for m in make_reader(fh).iter_metadata()}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--isl-seeds", type=int, nargs="+", default=[7, 8, 9])
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--cal-rate", type=float, default=1000.0)
    ap.add_argument("--poses", type=int, default=40)
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/kbench-islcal"))
    args = ap.parse_args()
    args.workdir.mkdir(parents=True, exist_ok=True)

    import kneerig
    from acquisition.cohort import draw_cohort
    from acquisition.isl import ISLCalibration
    from kneerig.cli import main

    def cli(argv: list[str]) -> int:  # the command's report goes to stderr, the numbers to stdout
        import contextlib

        with contextlib.redirect_stdout(sys.stderr):
            return main(argv)
    from reduction.isl_calibration import pose_error_summary, pose_residuals, read_calibration_session, split_stations

    spec = args.workdir / "knee4242.json"
    spec.write_text(json.dumps(draw_cohort(1, seed=4242)[0]))
    out: dict = {"rate_Hz": args.rate, "cal_rate_Hz": args.cal_rate, "poses": args.poses, "linkages": []}
    for s in args.isl_seeds:
        cal, cal_json, rec = (args.workdir / f"cal{s}.mcap", args.workdir / f"cal{s}.json",
                              args.workdir / f"knee{s}.mcap")
        assert cli(["simulate-calibration", "--out", str(cal), "--isl-seed", str(s), "--poses",
                    str(args.poses), "--rate", str(args.cal_rate), "--seed", str(s), "--force"]) == 0
        t0 = time.perf_counter()
        assert cli(["calibrate", str(cal), "--out", str(cal_json), "--force"]) == 0
        t_cal = time.perf_counter() - t0
        doc = json.loads(cal_json.read_text())
        cs = read_calibration_session(str(cal))
        st = cs.stations.take(split_stations(cs.stations.n)[1])
        true_isl = ISLCalibration.from_calibration(metadata(cal)["simulation_truth"]["isl"]["calibration"])
        floor = pose_error_summary(pose_residuals(true_isl, st.volts, st.T_fixture))
        assert cli(["simulate", "--out", str(rec), "--specimen", str(spec), "--isl-seed", str(s),
                    "--rate", str(args.rate), "--seed", str(s), "--force"]) == 0
        md = metadata(rec)
        true_doc = args.workdir / f"true{s}.json"
        true_doc.write_text(json.dumps({"format": "kneerig.calibration.v1",
                                        "isl": md["simulation_truth"]["isl"]["calibration"],
                                        "load_cell": md["calibration"]["load_cell"]}))
        row = {"isl_seed": s, "pose_error_held_out": {
            "nominal": doc["fit"]["pose_error"]["held_out"]["nominal"],
            "calibrated": doc["fit"]["pose_error"]["held_out"]["calibrated"], "true_linkage": floor},
            "reduced_chi2": doc["fit"]["reduced_chi2"], "resolution": doc["fit"]["resolution"],
            "K_knee": {}}
        for method in ("paper", "lsq"):
            t0 = time.perf_counter()
            K_true = kneerig.identify(rec, method=method, calibration=true_doc).K_knee
            t_id = time.perf_counter() - t0
            K_nom = kneerig.identify(rec, method=method).K_knee
            K_cal = kneerig.identify(rec, method=method, calibration=cal_json).K_knee
            row["K_knee"][method] = {"uncalibrated_vs_true": scale_balanced_error(K_nom, K_true),
                                     "calibrated_vs_true": scale_balanced_error(K_cal, K_true),
                                     "diag_ratio_uncalibrated": (np.diag(K_nom) / np.diag(K_true)).tolist()}
        row["time_calibrate_over_identify"] = t_cal / t_id
        out["linkages"].append(row)
        print(json.dumps(row), file=sys.stderr)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
