"""``kneerig simulate-calibration --out CAL.mcap [--poses N] [--seed S] [--isl-seed S] ...``
(import-light: numpy and the writer are imported by the handler)."""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``simulate-calibration`` to the kneerig parser."""
    from acquisition.calibration_options import CalibrationSessionOptions
    from kneerig.argtypes import example, input_path, output_path
    from kneerig.options import add_options

    p = sub.add_parser(
        "simulate-calibration",
        help="simulate an ISL calibration session (the linkage docked at known fixture poses)",
        description="Move the ISL's tibial end to the known stations of a calibration fixture (a "
                    "jig of CMM-certified docking stations: full 6-dof poses) and record the "
                    "potentiometer volts as an MCAP recording, with the same ADC noise as "
                    "simulate. `kneerig calibrate` fits the linkage to it.")
    output_path(p, "--out", required=True, metavar="CAL.mcap",
                help="output recording (moved into place when finished)")
    add_options(p, CalibrationSessionOptions,
                ("poses", "seed", "isl_seed", "rate_hz", "noise", "station_s", "move_s", "block_s"))
    input_path(p, "--fixture", content="fixture", metavar="FILE",
               help="a fixture file (kneerig.isl_fixture.v1: name, poses as 4x4 mm) instead "
                        "of the standard jig; --poses is ignored")
    p.add_argument("--force", action="store_true", help="replace an existing --out")
    p.set_defaults(handler=run_simulate_calibration)
    example(p, "--rate", "20", "--station-s", "0.5", "--move-s", "0.2", "--isl-seed", "7")


def run_simulate_calibration(args: argparse.Namespace) -> int:
    from acquisition.calibration_options import CalibrationSessionOptions
    from kneerig.errors import AcquisitionError
    from kneerig.options import options_from_args
    from kneerig.outputs import transaction

    extra = {}
    if args.fixture:
        from acquisition.isl_calibration_file import load_fixture_file

        name, poses = load_fixture_file(args.fixture)
        extra = {"fixture_name": name, "fixture": poses}
    opts = options_from_args(CalibrationSessionOptions, args, **extra)
    with transaction(inputs=[("--fixture", args.fixture)], force=args.force) as tx:
        tmp = tx.path("--out", args.out)
        result = write_calibration_session(tmp, opts, overwrite=True)
        if result.status != "completed":
            raise AcquisitionError(f"simulate-calibration {result.status}: {result.reason}")
    n = len(opts.fixture) if opts.fixture is not None else opts.poses
    print(f"wrote {args.out}: {n} fixture stations, {result.n_samples} samples per stream, "
          f"{os.path.getsize(args.out) / 1e6:.2f} MB", file=sys.stderr)
    return 0


def write_calibration_session(path: str, opts: Any, *, true_isl: Any = None,
                              overwrite: bool = False) -> Any:
    """Simulate the session of ``opts`` into ``path`` (in place); returns the engine's result."""
    from acquisition.calibration_session import prepare_calibration_session
    from acquisition.engine import RunEngine
    from recordings.writer import RecordingWriter, rig_channels

    prep = prepare_calibration_session(opts, true_isl=true_isl)
    rig = prep.rig
    writer = RecordingWriter(path, channels=rig_channels(rig),
                             software=prep.session["software_version"])
    writer.open(session=prep.session, calibration=prep.calibration, simulation_truth=prep.truth,
                overwrite=overwrite)
    engine = RunEngine(rig, writer, rate_hz=prep.rate_hz, block_samples=prep.block_samples,
                       start_ns=prep.start_ns)
    return engine.run(prep.plan())
