"""``kneerig model cases|predict|sweep``: the linear model from the command line.

Import-light: numpy and the model are imported inside the handlers.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from kneerig.argtypes import (bounded_float, bounded_int, example, finite_float, input_path,
                              nonnegative_float, output_path, positive_int)
from kneerig.conventions import WRENCH_NAMES, WRENCH_UNITS
from kneerig.errors import BadInputError
from knee_model.sweep_parameters import MAX_SLACK_MM, MAX_STIFFNESS_N_PER_MM

MAX_SWEEP_POINTS = 1_000_000
"""Most values one ``model sweep`` takes (10 M used 6.9 GB and wrote 2.1 GB)."""
BYTES_PER_SWEEP_POINT = 4_000
"""Peak memory per swept value: measured about 1 kB (the table and its JSON records) at
200,000 values and 5 kB at 10,000; rounded up."""
CSV_BYTES_PER_POINT = 256
"""CSV bytes per swept value: measured 218."""
RRD_BYTES_PER_POINT = 512
"""``--rerun`` bytes per swept value: measured 360 at 20,000 values."""
MEMORY_FRACTION = 0.25
DISK_FRACTION = 0.9


def _add_knee_options(p: argparse.ArgumentParser) -> None:
    input_path(p, "--stiffness", content="stiffness", metavar="FILE",
               help="knee JSON (keys K_knee_rad, acl, cartilage; e.g. an `identify --out` "
                    "result); default: the paper's knee")
    output_path(p, "--rerun", metavar="OUT.rrd", help="also write a rerun recording of the 3D scene")
    p.add_argument("--force", action="store_true", help="overwrite existing output files")


def _add_load_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("load increment (added to the equilibrium)")
    for name, unit in (("fx", "N"), ("fy", "N"), ("fz", "N"), ("mx", "Nmm"), ("my", "Nmm"), ("mz", "Nmm")):
        g.add_argument(f"--{name}", type=finite_float, default=0.0, metavar=unit,
                       help=f"{name} ({unit.replace('Nmm', 'N mm')}) in femoral axes")
    g.add_argument("--at", nargs=3, type=finite_float, default=[0.0, 0.0, 0.0],
                   metavar=("X", "Y", "Z"),
                   help="point of application of the force, mm in the tibial frame (default: origin)")


class _HelpWithPaperDefault(str):
    """A help text that states the paper's value of ``knee_key.stiffness_N_per_mm`` (the one
    definition: the packaged reference data), read only when the help is shown (start-up stays
    numpy-free)."""

    knee_key: str

    def __new__(cls, text: str, knee_key: str) -> _HelpWithPaperDefault:  # noqa: PYI034
        obj = super().__new__(cls, text)
        obj.knee_key = knee_key
        return obj

    def __mod__(self, params: Any) -> str:
        from kneerig.knee import paper_reference

        value = paper_reference()[self.knee_key]["stiffness_N_per_mm"]
        return str.__mod__(str(self), params) + (f"; default: the knee's own (--stiffness FILE; "
                                                 f"the paper's knee: {value:g} N/mm)")


def _add_graft_options(p: argparse.ArgumentParser) -> None:
    stiffness = bounded_float(0.0, MAX_STIFFNESS_N_PER_MM, unit="N/mm")
    p.add_argument("--acl-stiffness", type=stiffness, metavar="N_per_mm",
                   help=_HelpWithPaperDefault(f"graft stiffness (N/mm, 0 to {MAX_STIFFNESS_N_PER_MM:g}; "
                                              "0 = no graft)", "acl"))
    p.add_argument("--cartilage-stiffness", type=stiffness, metavar="N_per_mm",
                   help=_HelpWithPaperDefault(f"cartilage layer stiffness per contact point (N/mm, 0 to "
                                              f"{MAX_STIFFNESS_N_PER_MM:g})", "cartilage"))
    slack = p.add_mutually_exclusive_group()
    slack.add_argument("--graft-slack-mm", type=bounded_float(0.0, MAX_SLACK_MM, unit="mm"),
                       metavar="S", help="the graft carries load only after elongating S mm "
                                         f"(0 to {MAX_SLACK_MM:g})")
    slack.add_argument("--graft-engage-N", type=nonnegative_float, metavar="F",
                       help="the graft engages when the applied force reaches F N")


def _nonnegative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return value


def _add_draw_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("uncertainty (Monte Carlo over K_knee; knee_model/draws.py)")
    g.add_argument("--draws", type=positive_int, metavar="N",
                   help="propagate the knee file's K_knee_cov (identify --method lsq) and/or "
                        "K_knee_spread_cov through the model with N draws (SPD by a Cholesky "
                        "parametrization): mean, SD, 2.5/97.5 percentiles of every quantity")
    g.add_argument("--seed", type=_nonnegative_int, default=0, metavar="S", help="seed of the draws (default 0)")


def _draws_info(args: argparse.Namespace) -> dict[str, Any]:
    return {"n": args.draws, "seed": args.seed, "source": args.stiffness,
            "spd": "K = (L + dL)(L + dL)^T, L = cholesky(K_knee), dL Gaussian (first-order covariance "
                   "= K_knee_cov [+ K_knee_spread_cov])"}


def _k_draws(args: argparse.Namespace, knee, *, n_values: int = 1):
    """The (n, 6, 6) draws of K_knee for ``--draws`` (checked before any output)."""
    from knee_model import draws

    draws.check_draws(args.draws, n_values=n_values)
    cov = draws.load_covariance(args.stiffness)
    for line in draws.covariance_warnings(knee.K_knee, cov):
        print(f"kneerig: warning: {line}", file=sys.stderr)
    return draws.draw_stiffness(knee.K_knee, cov, args.draws, seed=args.seed)


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``model`` with its subcommands to the ``kneerig`` parser."""
    model = sub.add_parser("model", help="the linear knee-ACL-cartilage model (Loch et al. 1992)",
                           description="Predict motion, graft force and contact forces.")
    msub = model.add_subparsers(dest="model_command", metavar="SUBCOMMAND")
    msub.required = True

    cases = msub.add_parser("cases", help="the five Table 1 cases",
                            description="Table 1 of Loch et al. (1992): +55 N anterior drawer "
                                        "on five knee states.")
    _add_knee_options(cases)
    _add_draw_options(cases)
    cases.add_argument("--json", action="store_true", help="print JSON")
    cases.set_defaults(handler=run_cases)

    pred = msub.add_parser("predict", help="one load increment",
                           description="Solve the model for one load increment.")
    _add_load_options(pred)
    _add_graft_options(pred)
    _add_knee_options(pred)
    _add_draw_options(pred)
    pred.add_argument("--json", action="store_true", help="print JSON")
    pred.set_defaults(handler=run_predict)
    example(pred, "--fx", "10")

    from knee_model.sweep_parameters import SWEEP_LIMITS, SWEEP_PARAMETERS  # plain dicts: no numpy

    sw = msub.add_parser("sweep", help="sweep one parameter",
                         description="Sweep one parameter from START to STOP in N evenly spaced "
                                     "values (the ends included) and print one row per value. "
                                     "Default load: +55 N fx.")
    sw.add_argument("param", metavar="PARAM",
                    help="the parameter (unit, allowed START/STOP range): "
                         + "; ".join(f"{k}: {SWEEP_PARAMETERS[k]}, {lo:g} to {hi:g}"
                                     for k, (lo, hi) in SWEEP_LIMITS.items()))
    sw.add_argument("start", type=finite_float, metavar="START",
                    help="the first value, in PARAM's unit")
    sw.add_argument("stop", type=finite_float, metavar="STOP",
                    help="the last value, in PARAM's unit (may be below START)")
    sw.add_argument("n", type=bounded_int(1, MAX_SWEEP_POINTS), metavar="N",
                    help=f"number of values from START to STOP (both included; N = 1: START "
                         f"only), 1 to {MAX_SWEEP_POINTS}; also N x "
                         f"{BYTES_PER_SWEEP_POINT // 1000} kB must fit in {MEMORY_FRACTION * 100:.0f}%% of "
                         "the available memory (/proc/meminfo MemAvailable), and the --csv/--rerun "
                         "outputs (about 256 and 512 bytes per value) in the free disk space")
    _add_load_options(sw)
    _add_graft_options(sw)
    _add_knee_options(sw)
    _add_draw_options(sw)
    output_path(sw, "--csv", metavar="FILE", help="write the table as CSV")
    sw.add_argument("--json", action="store_true", help="print JSON records")
    sw.set_defaults(handler=run_sweep)
    example(sw, "acl_stiffness", "0", "10", "3")


# ---------------------------------------------------------------------------------------------
def _knee(args: argparse.Namespace):
    from knee_model.knee import load_knee

    knee = load_knee(args.stiffness)
    if getattr(args, "cartilage_stiffness", None) is not None:
        knee = knee.replace(cartilage=knee.cartilage.replace(stiffness_N_per_mm=args.cartilage_stiffness))
    k = getattr(args, "acl_stiffness", None)
    if k is not None:
        if k == 0:
            knee = knee.replace(graft=None)
        elif knee.graft is None:
            raise BadInputError("the knee file has no graft geometry to give a stiffness to")
        else:
            knee = knee.replace(graft=knee.graft.replace(stiffness_N_per_mm=k))
    return knee


def _load(args: argparse.Namespace, *, default_fx: float = 0.0):
    from knee_model.predict import generalized_force

    fx = args.fx if (args.fx or args.fy or args.fz or args.mx or args.my or args.mz) else default_fx
    force = [fx, args.fy, args.fz]
    return force, generalized_force(force_N=force, moment_Nmm=[args.mx, args.my, args.mz],
                                    point_mm=args.at)


def _slack(args: argparse.Namespace, knee, force, f) -> tuple[float | None, float | None]:
    """(slack_mm, engage_N) from the options; None where not given."""

    from knee_model.predict import slack_for_engagement

    if args.graft_slack_mm is not None:
        if knee.graft is None:
            raise BadInputError("--graft-slack-mm needs a graft (the knee has none)")
        return args.graft_slack_mm, None
    if args.graft_engage_N is not None:
        if knee.graft is None:
            raise BadInputError("--graft-engage-N needs a graft (the knee has none)")
        magnitude = _magnitude(force)
        if magnitude == 0:
            raise BadInputError("--graft-engage-N needs an applied force (give --fx/--fy/--fz)")
        if args.graft_engage_N > magnitude:
            raise BadInputError(
                f"--graft-engage-N {args.graft_engage_N:g} exceeds the applied force {magnitude:g} N"
            )
        return slack_for_engagement(knee, f, engage_fraction=args.graft_engage_N / magnitude), args.graft_engage_N
    return None, None


def _outputs(args: argparse.Namespace):
    """The command's :class:`kneerig.outputs.OutputTransaction` (input: ``--stiffness``)."""
    from kneerig.outputs import transaction

    return transaction(inputs=[("--stiffness", getattr(args, "stiffness", None))],
                       force=getattr(args, "force", False))


def _magnitude(force) -> float:
    """|force| (N), or the one-line overflow error."""
    import math

    from knee_model.predict import too_large

    magnitude = math.hypot(*(float(x) for x in force))  # no overflow in the squares
    if not math.isfinite(magnitude):
        raise too_large("the magnitude of the force overflows")
    return magnitude


def _dump_json(obj: Any) -> None:
    import json

    json.dump(obj, sys.stdout, indent=2, allow_nan=False)
    sys.stdout.write("\n")


def _engagement(pred, i: int, force_magnitude: float) -> dict[str, Any]:
    import math as _m

    frac = float(pred.engage_fraction[i])
    engaged = bool(pred.graft_engaged[i])
    return {
        "graft_slack_mm": float(pred.slack_mm[i]),
        "graft_engaged": engaged,
        "graft_engages_at_fraction": frac if engaged else None,
        "graft_engages_at_force_N": frac * force_magnitude if engaged and not _m.isnan(frac) else None,
    }


def run_cases(args: argparse.Namespace) -> int:
    import numpy as np

    from knee_model.cases import table1_cases

    knee = _knee(args)
    cases = table1_cases(knee)
    out = []
    for case in cases:
        pred = case.predict()
        row = {"id": case.id, "name": case.name, "description": case.description, **pred.case(0)}
        if case.slack_mm:
            row.update(_engagement(pred, 0, float(np.linalg.norm(case.f[:3]))))
        out.append(row)
    if args.draws:
        from knee_model.draws import case_draws

        for row, summary in zip(out, case_draws(cases, _k_draws(args, knee))):
            row["draws"] = summary
    with _outputs(args) as tx:
        if args.rerun:
            from knee_model import scene

            scene.save_cases_scene(tx.path("--rerun", args.rerun), cases=cases)
    if args.json:
        doc = {"knee": knee.source, "load": "fx = 55 N at the tibial origin", "cases": out}
        if args.draws:
            doc["draws"] = _draws_info(args)
        _dump_json(doc)
    else:
        print(_cases_table(out, source=knee.source))
        if args.draws:
            from knee_model.draws import stats_text

            for row in out:
                print(f"\ncase {row['id']} {row['name']}\n" + stats_text(row["draws"], n=args.draws))
    return 0


def _fmt(value: float, digits: int) -> str:
    """Fixed-point text without a negative zero ("-0.000")."""
    return f"{round(value, digits) + 0.0:.{digits}f}"


def _cases_table(rows: list[dict[str, Any]], *, source: str) -> str:
    lines = [f"Table 1: +55 N anterior drawer at the tibial origin (knee: {source})", ""]
    lines.append(f"{'':22}" + "".join(f"{'case ' + str(r['id']):>20}" for r in rows))
    lines.append(f"{'':22}" + "".join(f"{r['name']:>20}" for r in rows))
    spec = [("ux (mm)", "ux_mm", 3), ("uy (mm)", "uy_mm", 3), ("uz (mm)", "uz_mm", 3),
            ("thx (deg)", "thx_deg", 3), ("thy (deg)", "thy_deg", 3), ("thz (deg)", "thz_deg", 3),
            ("graft force (N)", "graft_force_N", 1)]
    for label, key, d in spec:
        lines.append(f"{label:22}" + "".join(f"{_fmt(r[key], d):>20}" for r in rows))
    n_points = len(rows[0]["contact_forces_N"])
    for j in range(n_points):
        lines.append(f"{'contact force ' + str(j + 1) + ' (N)':22}"
                     + "".join(f"{_fmt(r['contact_forces_N'][j], 1):>20}" for r in rows))
    lines.append("")
    lines.append("contact force < 0: more compression than at the equilibrium")
    return "\n".join(lines)


def run_predict(args: argparse.Namespace) -> int:

    from knee_model.predict import predict

    knee = _knee(args)
    force, f = _load(args)
    slack, engage_N = _slack(args, knee, force, f)
    pred = predict(knee, f, slack_mm=slack)
    row: dict[str, Any] = {"load": {"force_N": force, "moment_Nmm": [args.mx, args.my, args.mz],
                                    "at_mm": list(args.at), "f_origin": f.tolist()},
                           **pred.case(0)}
    if knee.graft is not None:
        row.update(_engagement(pred, 0, _magnitude(force)))
        if engage_N is not None:
            row["graft_engage_N_requested"] = engage_N
    if args.draws:
        from knee_model.draws import predict_draws, summarize

        row["draws"] = summarize(predict_draws(knee, _k_draws(args, knee), f, slack_mm=slack))
        row["draws_info"] = _draws_info(args)
    with _outputs(args) as tx:
        if args.rerun:
            from knee_model import scene

            scene.save_prediction_scene(tx.path("--rerun", args.rerun), knee=knee,
                                        predictions=pred, labels=["predict"])
    if args.json:
        _dump_json(row)
    else:
        print(_predict_text(row))
        if args.draws:
            from knee_model.draws import stats_text

            print(stats_text(row["draws"], n=args.draws))
    return 0


def _load_text(f: Any) -> str:
    """``fx = 55 N, ..., mz = 0 N mm`` (the generalized force at the tibial origin)."""
    return ", ".join(f"{n} = {float(v) + 0.0:.4g} {u}" for n, v, u in zip(WRENCH_NAMES, f, WRENCH_UNITS))


def _predict_text(row: dict[str, Any]) -> str:
    f = row["load"]["f_origin"]
    lines = ["load at the tibial origin: " + _load_text(f), ""]
    for key, label in (("ux_mm", "ux (mm)"), ("uy_mm", "uy (mm)"), ("uz_mm", "uz (mm)"),
                       ("thx_deg", "thx (deg)"), ("thy_deg", "thy (deg)"), ("thz_deg", "thz (deg)")):
        lines.append(f"  {label:22}{_fmt(row[key], 4):>10}")
    lines.append(f"  {'graft force (N)':22}{_fmt(row['graft_force_N'], 2):>10}")
    for j, c in enumerate(row["contact_forces_N"]):
        lines.append(f"  {'contact force ' + str(j + 1) + ' (N)':22}{_fmt(c, 2):>10}")
    if row.get("graft_slack_mm"):
        if row["graft_engaged"]:
            at = row["graft_engages_at_force_N"]
            where = f"{at:.2f} N of applied force" if at is not None else \
                f"{100 * row['graft_engages_at_fraction']:.1f}% of the load"
            lines.append(f"  graft slack {row['graft_slack_mm']:.3f} mm: engages at {where}")
        else:
            lines.append(f"  graft slack {row['graft_slack_mm']:.3f} mm: never engages under this load")
    return "\n".join(lines)


def check_sweep_bounds(args: argparse.Namespace) -> None:
    """N against memory and the outputs against free disk space (one line, before any work)."""
    import os
    import shutil

    from kneerig.argtypes import available_memory_bytes, human_bytes

    from knee_model.sweep import normalize_parameter
    from knee_model.sweep_parameters import SWEEP_LIMITS

    key = normalize_parameter(args.param)
    lo, hi = SWEEP_LIMITS[key]
    for name, value in (("START", args.start), ("STOP", args.stop)):
        if not lo <= value <= hi:
            raise BadInputError(f"{key} {name} {value:g}: allowed {lo:g} to {hi:g}")
    n = int(args.n)
    need = n * BYTES_PER_SWEEP_POINT
    allowed = MEMORY_FRACTION * available_memory_bytes()
    if need > allowed:
        raise BadInputError(f"sweep of {n} values would need about {human_bytes(need)} of memory; "
                            f"allowed {human_bytes(allowed)} ({MEMORY_FRACTION:.0%} of the available "
                            f"memory: at most {int(allowed // BYTES_PER_SWEEP_POINT)} values)")
    for option, path, per_point in (("--csv", getattr(args, "csv", None), CSV_BYTES_PER_POINT),
                                    ("--rerun", getattr(args, "rerun", None), RRD_BYTES_PER_POINT)):
        if not path:
            continue
        try:
            free = shutil.disk_usage(os.path.dirname(os.path.abspath(path)) or ".").free
        except OSError:
            continue  # the output's own checks name a missing directory
        need = n * per_point
        if need > DISK_FRACTION * free:
            raise BadInputError(f"{option} {path!r}: {n} values would take about {human_bytes(need)}; "
                                f"allowed {human_bytes(DISK_FRACTION * free)} ({DISK_FRACTION:.0%} of "
                                "the free disk space)")


def run_sweep(args: argparse.Namespace) -> int:
    import numpy as np

    from knee_model.sweep import normalize_parameter, sweep
    from knee_model.sweep_parameters import SWEEP_PARAMETERS

    check_sweep_bounds(args)
    key = normalize_parameter(args.param)
    knee = _knee(args)
    force, f = _load(args, default_fx=55.0)
    slack, _ = _slack(args, knee, force, f)
    values = np.linspace(args.start, args.stop, args.n)
    table = sweep(knee, key, values, f, slack_mm=slack)
    draw_rows = None
    if args.draws:
        from knee_model.draws import sweep_draws

        draw_rows = sweep_draws(knee, key, values, _k_draws(args, knee, n_values=len(values)), f,
                                slack_mm=slack)
    with _outputs(args) as tx:  # both outputs or neither
        if args.csv:
            tx.path("--csv", args.csv)
        if args.rerun:
            from knee_model import scene
            from knee_model.sweep import sweep_predictions

            rerun_tmp = tx.path("--rerun", args.rerun)
            pred = sweep_predictions(knee, key, values, f, slack_mm=slack)
            scene.save_prediction_scene(rerun_tmp, knee=knee, predictions=pred,
                                        labels=[f"{key}={v:g}" for v in values],
                                        sweep=(key, values))
        if args.csv:
            tx.write_text("--csv", args.csv, table.to_csv(index=False, lineterminator="\n"),
                          newline="")
    header = (f"sweep of {key} ({SWEEP_PARAMETERS[key]}), load at the tibial origin: {_load_text(f)}; "
              f"knee: {knee.source}")
    if args.csv:
        print(f"wrote {len(table)} rows to {args.csv} ({header})", file=sys.stderr)
    if args.json:
        records = table.to_dict(orient="records")
        doc: dict[str, Any] = {"parameter": key, "knee": knee.source,
                               "load_f_origin": [float(x) for x in f], "rows": records}
        if draw_rows is not None:
            for rec, summary in zip(records, draw_rows):
                rec["draws"] = summary
            doc["draws"] = _draws_info(args)
        _dump_json(doc)
    elif not args.csv:
        print(header)
        print(table.to_string(index=False, float_format=lambda x: _fmt(x, 4)))
    if draw_rows is not None and not args.json:
        print(f"over {args.draws} draws of K_knee (mean, SD, [2.5%, 97.5%]):")
        for v, summary in zip(values, draw_rows):
            ux, gf = summary["ux_mm"], summary["graft_force_N"]
            print(f"  {key} = {v:g}: ux_mm {ux['mean']:.4f} +- {ux['sd']:.4f} [{ux['p2_5']:.4f}, "
                  f"{ux['p97_5']:.4f}]; graft_force_N {gf['mean']:.3f} +- {gf['sd']:.3f} "
                  f"[{gf['p2_5']:.3f}, {gf['p97_5']:.3f}]")
    return 0
