"""Paper-noise recordings of a held-out knee, reduced to repeat-level observations (bench helper).

Each seed: ``kneerig simulate`` in-process (the CLI's own handler, ``--noise paper``, a low
``--rate``: the measured windows average fewer samples than at 1 kHz, so the ISL noise per
observation is larger than a 1 kHz recording's), then :func:`reduction.measure.measure_recording`
with the identify defaults. Cached as one ``.npz`` per (rate, seed) under ``--cache``.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

HELD_OUT_SEED = 4242
"""The held-out knee: specimen 0 of ``draw_cohort(1, seed=HELD_OUT_SEED)`` (not the paper's knee)."""


def held_out_doc() -> dict:
    from acquisition.cohort import draw_cohort

    return draw_cohort(1, seed=HELD_OUT_SEED)[0]


def observations(seed: int, *, rate: float, cache: Path) -> dict[str, np.ndarray]:
    cache.mkdir(parents=True, exist_ok=True)
    f = cache / f"v2_r{rate:g}_s{seed}.npz"
    if f.exists():
        return dict(np.load(f))
    from kneerig.cli import main
    from reduction.identify import IdentifyOptions
    from reduction.measure import measure_recording

    with tempfile.TemporaryDirectory() as tmp:
        spec = os.path.join(tmp, "knee.json")
        Path(spec).write_text(json.dumps(held_out_doc()))
        rec = os.path.join(tmp, "rec.mcap")
        code = main(["simulate", "--out", rec, "--specimen", spec, "--seed", str(seed), "--rate", str(rate),
                     "--noise", "paper", "--settle-s", "10"])
        assert code == 0
        from mcap.reader import make_reader

        with open(rec, "rb") as fh:
            truth = next(json.loads(m.metadata["json"]) for m in make_reader(fh).iter_metadata()
                         if m.name == "simulation_truth")
        m = measure_recording(rec, options=IdentifyOptions(method="lsq").measure_options())
        from reduction.observations import series_observations

        out: dict[str, np.ndarray] = {}
        for name in ("intact", "acl_cut"):
            s = m.series[name]
            for base in ("segment", "series"):
                o = series_observations(s, m.calibration, baseline=base)
                assert o.baseline == base, o.warnings
                out[f"{name}_{base}_dq"], out[f"{name}_df"] = o.dq, o.df
                out[f"{name}_{base}_noise"] = o.noise_cov
            out[f"{name}_load"] = o.load
            out[f"{name}_K"] = np.array(truth["K_joint_rad"][name])
    out["K_layer"] = np.array(truth["K_layer_rad"])
    out["K_acl"] = np.array(truth["K_acl_rad"])
    np.savez(f, **out)
    return out
