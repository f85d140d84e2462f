"""The model's 3D scene in rerun (Loch et al. 1992, Fig. 1): one timeline step per case or sweep value.

What is drawn (entity paths under ``/knee``; femoral frame = world, mm)
-----------------------------------------------------------------------
- ``knee/femur``: the femoral frame (axes :data:`AXIS_LENGTH_MM`) with the femoral condyles as
  spheres of radius :data:`CONDYLE_RADIUS_MM`, each centred above its contact point by the radius
  plus the cartilage layer thickness :data:`LAYER_THICKNESS_MM` (along the contact normal), and
  the femoral graft attachment.
- ``knee/reference_plateau``: the tibial plateau at the equilibrium (grey outline, static).
- ``knee/tibia``: the displaced tibia: its frame moved by ``exaggerate * q`` (``q`` of the step;
  the factor is stated in the log and defaults to :data:`DEFAULT_EXAGGERATION`), carrying the
  tibial plateau (a thin box through the contact points, normal z), the tibial graft attachment
  and the contact-force arrows at the contact points (:data:`CONTACT_MM_PER_N` mm per N along the
  contact normal; negative = more compression, drawn pointing into the tibia).
- ``knee/graft``: the ACL/graft, a line from the femoral to the (displaced) tibial attachment,
  coloured by its force: grey at 0 N to red at the largest graft force of the set (linear).
  A slack graft is drawn dashed grey; an absent graft (ACL removed) as a thin dashed grey ghost
  labelled "no graft".
- ``knee/load``: the applied load increment at the displaced tibial origin: the force
  (:data:`LOAD_MM_PER_N` mm per N) and, if non-zero, the moment vector
  (:data:`MOMENT_MM_PER_NMM` mm per N mm).
- ``plots/...``: the true (not exaggerated) motion (mm, deg), graft and contact forces (N) and,
  for a sweep, the swept value, as scalars on the same timeline: the discrete Table 1 cases
  (and a single prediction) as points, a sweep as lines; ``log``: one text line per step.

Timelines: ``case`` (sequence = Table 1 case number, or 1 for a single prediction) or
``sweep_step`` (0 .. n_values-1).

Arrays
------
``q``: ``(n_steps, 6)`` (mm, rad); graft force ``(n_steps,)`` N; contact forces
``(n_steps, n_points)`` N; attachments ``(n_steps, 3)`` mm.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from kneerig.conventions import DEG_PER_RAD
from kneerig.errors import BadInputError

CONDYLE_RADIUS_MM = 20.0
"""Radius of the femoral condyle spheres (illustrative; the model needs only the contact points)."""
LAYER_THICKNESS_MM = 2.0
"""Cartilage layer thickness (the paper's 2 mm) between sphere and plateau."""
DEFAULT_EXAGGERATION = 5.0
"""Tibial motion drawn ``exaggerate * q`` (Table 1 motions are ~2 mm and ~2 deg)."""
CONTACT_MM_PER_N = 2.0
LOAD_MM_PER_N = 1.0
MOMENT_MM_PER_NMM = 0.05
AXIS_LENGTH_MM = 30.0
PLATEAU_HALF_SIZE_MM = (30.0, 45.0, 0.5)
DASHES = 8

_GREY = (150, 150, 150, 255)
_GHOST = (150, 150, 150, 120)
_LOAD_COLOR = (40, 120, 230, 255)
_MOMENT_COLOR = (150, 60, 200, 255)
_CONTACT_COLOR = (230, 150, 20, 255)


@dataclass(frozen=True)
class _Steps:
    """Everything drawn, one row per step."""

    steps: np.ndarray  # (n,) int
    labels: list[str]
    q: np.ndarray  # (n, 6)
    f: np.ndarray  # (n, 6)
    has_graft: np.ndarray  # (n,) bool
    femur_att: np.ndarray  # (n, 3)
    tibia_att: np.ndarray  # (n, 3)
    graft_force: np.ndarray  # (n,)
    engaged: np.ndarray  # (n,) bool
    slack_mm: np.ndarray  # (n,)
    contact_points: np.ndarray  # (p, 3)
    normals: np.ndarray  # (p, 3)
    contact_forces: np.ndarray  # (n, p)


def graft_colors(graft_force_N: np.ndarray, *, engaged: np.ndarray | None = None,
                 vmax_N: float | None = None) -> np.ndarray:
    """Graft line colours ``(n, 4)`` uint8: grey at 0 N to red at ``vmax_N`` (default: the max).

    Slack (not engaged) grafts are grey whatever their (zero) force.
    """
    from kneerig.viz import GREY, RED, lerp_colors

    force = np.asarray(graft_force_N, dtype=float).reshape(-1)
    vmax = float(np.max(force, initial=0.0)) if vmax_N is None else float(vmax_N)
    colors = lerp_colors(force, vmax=vmax, low=GREY, high=RED)
    if engaged is not None:
        colors[~np.asarray(engaged, dtype=bool)] = np.array(GREY, dtype=np.uint8)
    return colors


def _dashed(a: np.ndarray, b: np.ndarray, n: int = DASHES) -> list[np.ndarray]:
    """``n`` dashes (each a 2-point strip) along the segment a -> b."""
    s = np.linspace(0.0, 1.0, 2 * n)
    pts = a[None, :] + s[:, None] * (b - a)[None, :]
    return [pts[2 * i: 2 * i + 2] for i in range(n)]


def _pose(q: np.ndarray, exaggerate: float) -> tuple[np.ndarray, np.ndarray]:
    """Displayed tibial poses ``(R (n,3,3), t (n,3))`` for ``exaggerate * q``."""
    from kneerig.jcs import rotation_from_rotvec

    qe = np.asarray(q, dtype=float) * exaggerate
    return rotation_from_rotvec(qe[:, 3:]), qe[:, :3]


def _log_scene(rec: Any, data: _Steps, *, timeline: str, exaggerate: float,
               sweep: tuple[str, np.ndarray] | None) -> None:
    """The knee at each step (static parts, displaced tibia, contacts, graft, load), the plots
    of the true values and the step log."""
    import rerun as rr

    idx = [rr.TimeColumn(timeline, sequence=data.steps)]
    _log_static(rec, data)
    R, t = _pose(data.q, exaggerate)
    _log_tibia(rec, data, idx, R, t)
    vmax = _log_graft(rec, data, idx, R, t)
    _log_load(rec, data, idx, t)
    _log_plots(rec, data, timeline=timeline, sweep=sweep)
    _log_steps_text(rec, data, timeline=timeline, exaggerate=exaggerate, vmax=vmax)


def _log_static(rec: Any, data: _Steps) -> None:
    """Femur, condyles, reference plateau, tibial axes and plateau (static)."""
    import rerun as rr

    pts, normals = data.contact_points, data.normals
    n_pts = pts.shape[0]
    rec.log("knee", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log("knee/femur", rr.TransformAxes3D(AXIS_LENGTH_MM), static=True)
    centres = pts + (CONDYLE_RADIUS_MM + LAYER_THICKNESS_MM) * normals
    rec.log("knee/femur/condyles",
            rr.Ellipsoids3D(centers=centres, half_sizes=np.full((n_pts, 3), CONDYLE_RADIUS_MM),
                            colors=[(235, 225, 200, 90)] * n_pts,
                            labels=[f"condyle {j + 1} (R {CONDYLE_RADIUS_MM:g} mm)"
                                    for j in range(n_pts)]),
            static=True)
    centre = pts.mean(axis=0)
    half = np.array(PLATEAU_HALF_SIZE_MM)
    rec.log("knee/reference_plateau",
            rr.Boxes3D(centers=[centre - [0, 0, half[2]]], half_sizes=[half], colors=[_GHOST],
                       labels=["plateau at equilibrium"]), static=True)
    rec.log("knee/tibia", rr.TransformAxes3D(AXIS_LENGTH_MM), static=True)
    rec.log("knee/tibia/plateau",
            rr.Boxes3D(centers=[centre - [0, 0, half[2]]], half_sizes=[half],
                       colors=[(120, 170, 120, 255)], fill_mode="solid",
                       labels=["tibial plateau"]), static=True)


def _log_tibia(rec: Any, data: _Steps, idx: list[Any], R: np.ndarray, t: np.ndarray) -> None:
    """Per step: the displaced tibia, its contact-force arrows and the graft's two attachments."""
    import rerun as rr

    from kneerig.jcs import quaternion_from_rotation

    n = data.steps.shape[0]
    pts, normals = data.contact_points, data.normals
    n_pts = pts.shape[0]
    quat = quaternion_from_rotation(R)  # (x, y, z, w)
    rec.send_columns("knee/tibia", indexes=idx,
                     columns=rr.Transform3D.columns(translation=t, quaternion=quat))
    # contact-force arrows in the tibial frame
    origins = np.tile(pts, (n, 1))
    vectors = (data.contact_forces[:, :, None] * CONTACT_MM_PER_N * normals[None]).reshape(-1, 3)
    labels = [f"contact {j + 1}: {data.contact_forces[i, j]:.1f} N"
              for i in range(n) for j in range(n_pts)]
    rec.send_columns("knee/tibia/contact_forces", indexes=idx,
                     columns=rr.Arrows3D.columns(origins=origins, vectors=vectors, labels=labels,
                                                 colors=[_CONTACT_COLOR] * (n * n_pts))
                     .partition([n_pts] * n))
    rec.send_columns("knee/tibia/graft_attachment", indexes=idx,
                     columns=rr.Points3D.columns(positions=data.tibia_att, radii=[1.0] * n))
    rec.send_columns("knee/femur/graft_attachment", indexes=idx,
                     columns=rr.Points3D.columns(positions=data.femur_att, radii=[1.0] * n))


def _log_graft(rec: Any, data: _Steps, idx: list[Any], R: np.ndarray, t: np.ndarray) -> float:
    """Per step: the graft line in the femoral (world) frame, solid when engaged, dashed when
    slack or absent; returns the largest graft force (the top of its colour scale)."""
    import rerun as rr

    n = data.steps.shape[0]
    tib_world = np.einsum("nij,nj->ni", R, data.tibia_att) + t
    colors = graft_colors(data.graft_force, engaged=data.engaged)
    strips: list[np.ndarray] = []
    strip_colors: list[np.ndarray] = []
    strip_radii: list[float] = []
    lengths: list[int] = []
    graft_labels: list[str] = []
    for i in range(n):
        a, b = data.femur_att[i], tib_world[i]
        if not data.has_graft[i]:
            pieces = _dashed(a, b)
            strips += pieces
            strip_colors += [np.array(_GHOST, dtype=np.uint8)] * len(pieces)
            strip_radii += [0.3] * len(pieces)
            graft_labels += ["no graft (0 N)"] + [""] * (len(pieces) - 1)
        elif not data.engaged[i]:
            pieces = _dashed(a, b)
            strips += pieces
            strip_colors += [colors[i]] * len(pieces)
            strip_radii += [0.6] * len(pieces)
            graft_labels += [f"graft slack ({data.slack_mm[i]:.2f} mm), 0 N"] + [""] * (len(pieces) - 1)
        else:
            pieces = [np.stack([a, b])]
            strips += pieces
            strip_colors.append(colors[i])
            strip_radii.append(1.0)
            graft_labels.append(f"graft {data.graft_force[i]:.1f} N")
        lengths.append(len(pieces))
    rec.send_columns("knee/graft", indexes=idx,
                     columns=rr.LineStrips3D.columns(strips=strips, colors=np.array(strip_colors),
                                                     radii=strip_radii, labels=graft_labels)
                     .partition(lengths))
    return float(np.max(data.graft_force, initial=0.0))


def _log_load(rec: Any, data: _Steps, idx: list[Any], t: np.ndarray) -> None:
    """Per step: the applied force (and moment, if any) at the displaced tibial origin."""
    import rerun as rr

    force = data.f[:, :3]
    moment = data.f[:, 3:]
    has_m = np.linalg.norm(moment, axis=1) > 0
    a_orig, a_vec, a_col, a_lab, a_len = [], [], [], [], []
    for i in range(data.steps.shape[0]):
        a_orig.append(t[i])
        a_vec.append(force[i] * LOAD_MM_PER_N)
        a_col.append(_LOAD_COLOR)
        a_lab.append(f"load {np.linalg.norm(force[i]):.1f} N")
        k = 1
        if has_m[i]:
            a_orig.append(t[i])
            a_vec.append(moment[i] * MOMENT_MM_PER_NMM)
            a_col.append(_MOMENT_COLOR)
            a_lab.append(f"moment {np.linalg.norm(moment[i]):.0f} N mm")
            k = 2
        a_len.append(k)
    rec.send_columns("knee/load", indexes=idx,
                     columns=rr.Arrows3D.columns(origins=np.array(a_orig), vectors=np.array(a_vec),
                                                 colors=a_col, labels=a_lab).partition(a_len))


def _log_plots(rec: Any, data: _Steps, *, timeline: str,
               sweep: tuple[str, np.ndarray] | None) -> None:
    """The true values: discrete cases as unjoined points, a sweep as lines."""
    from kneerig import viz

    points = sweep is None
    viz.send_sequence_scalars(rec, "plots/motion/translation_mm", data.steps, data.q[:, :3],
                              timeline=timeline, names=["ux (mm)", "uy (mm)", "uz (mm)"],
                              points=points)
    viz.send_sequence_scalars(rec, "plots/motion/rotation_deg", data.steps,
                              data.q[:, 3:] * DEG_PER_RAD, timeline=timeline,
                              names=["thx (deg)", "thy (deg)", "thz (deg)"], points=points)
    forces = np.column_stack([data.graft_force, data.contact_forces])
    viz.send_sequence_scalars(rec, "plots/forces_N", data.steps, forces, timeline=timeline,
                              names=["graft force (N)"]
                              + [f"contact force {j + 1} (N)"
                                 for j in range(data.contact_points.shape[0])],
                              points=points)
    if sweep is not None:
        key, values = sweep
        viz.send_sequence_scalars(rec, f"plots/sweep/{key}", data.steps,
                                  np.asarray(values, dtype=float), timeline=timeline,
                                  names=[key])


def _log_steps_text(rec: Any, data: _Steps, *, timeline: str, exaggerate: float,
                    vmax: float) -> None:
    """The step log: the drawing's legend, then each step's motion and forces."""
    from kneerig import viz

    legend = (f"tibial motion drawn x{exaggerate:g}; load {LOAD_MM_PER_N:g} mm/N, moment "
              f"{MOMENT_MM_PER_NMM:g} mm/(N mm), contact forces {CONTACT_MM_PER_N:g} mm/N; graft "
              f"colour grey at 0 N to red at {vmax:.1f} N (max of this set); dashed = slack/absent")
    texts = []
    for i in range(data.steps.shape[0]):
        qd = data.q[i]
        text = (f"{data.labels[i]}: ux {qd[0]:.3f} mm, uy {qd[1]:.3f} mm, uz {qd[2]:.3f} mm, "
                f"thx {qd[3] * DEG_PER_RAD:.3f} deg, thy {qd[4] * DEG_PER_RAD:.3f} deg, "
                f"thz {qd[5] * DEG_PER_RAD:.3f} deg; graft {data.graft_force[i]:.1f} N; contacts "
                + ", ".join(f"{c:.1f}" for c in data.contact_forces[i]) + " N")
        texts.append(text if i else legend + "\n" + text)
    viz.send_text_log(rec, "log", data.steps, texts, timeline=timeline, sequence=True)


def _blueprint(timeline: str, sweep: bool, steps: np.ndarray) -> Any:
    """The scene beside the plots; discrete cases get one empty step of margin on each side
    (their points are not cut by the plot's edges)."""
    import rerun.blueprint as rrb

    from kneerig import viz

    axis = None
    if not sweep and steps.size:
        axis = rrb.TimeAxis(view_range=rrb.TimeRange(
            start=rrb.TimeRangeBoundary.absolute(seq=int(steps.min()) - 1),
            end=rrb.TimeRangeBoundary.absolute(seq=int(steps.max()) + 1)))

    plots = [("/plots/motion", "motion (true, mm / deg)"), ("/plots/forces_N", "forces (N)")]
    if sweep:
        plots.append(("/plots/sweep", "swept value"))
    return viz.scene_blueprint(scene_origin="/knee", plot_origins=plots, log_origin="/log",
                               timeline=timeline, time_axis=axis)


def _check_exaggeration(exaggerate: float) -> float:
    x = float(exaggerate)
    if not np.isfinite(x) or x <= 0:
        raise BadInputError(f"exaggeration factor must be a positive number, got {exaggerate!r}")
    return x


def _write(path: Any, data: _Steps, *, timeline: str, exaggerate: float,
           sweep: tuple[str, np.ndarray] | None, name: str) -> None:
    from kneerig import viz

    exaggerate = _check_exaggeration(exaggerate)
    with viz.open_stream(path, blueprint=_blueprint(timeline, sweep is not None, data.steps),
                         name=name) as rec:
        _log_scene(rec, data, timeline=timeline, exaggerate=exaggerate, sweep=sweep)


def _graft_geometry(knee: Any, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if knee.graft is None:
        # the ghost of the removed ACL: the paper's attachment sites are unknown here, so draw
        # a vertical stub from the plateau centre (clearly labelled "no graft")
        centre = knee.cartilage.contact_points_mm.mean(axis=0)
        return (np.zeros(n, dtype=bool), np.tile(centre + [0, 0, 30.0], (n, 1)),
                np.tile(centre, (n, 1)))
    return (np.ones(n, dtype=bool), np.tile(knee.graft.femur_attachment_mm, (n, 1)),
            np.tile(knee.graft.tibia_attachment_mm, (n, 1)))


def save_cases_scene(path: Any, *, cases: Sequence[Any],
                     exaggerate: float = DEFAULT_EXAGGERATION) -> None:
    """Write the Table 1 cases (``knee_model.cases.Case`` list) as one step each on ``case``.

    Parameters
    ----------
    path : str or kneerig.viz.Target
        Output ``.rrd`` (written atomically) or a viewer target.
    cases : sequence of Case
    exaggerate : float
        Factor applied to the drawn tibial motion.
    """
    if not cases:
        raise BadInputError("no cases to draw")
    preds = [c.predict() for c in cases]
    ref = next((c.knee for c in cases if c.knee.graft is not None), cases[0].knee)
    has, fa, ta = [], [], []
    for c in cases:
        knee = c.knee
        if knee.graft is None and ref.graft is not None:
            # ACL removed: ghost at the intact knee's attachment sites
            h, a, b = np.zeros(1, bool), ref.graft.femur_attachment_mm[None], ref.graft.tibia_attachment_mm[None]
        else:
            h, a, b = _graft_geometry(knee, 1)
        has.append(h)
        fa.append(a)
        ta.append(b)
    cart = cases[0].knee.cartilage
    data = _Steps(
        steps=np.array([c.id for c in cases], dtype=np.int64),
        labels=[f"case {c.id} {c.name}" for c in cases],
        q=np.concatenate([p.q for p in preds]),
        f=np.concatenate([p.f for p in preds]),
        has_graft=np.concatenate(has),
        femur_att=np.concatenate(fa),
        tibia_att=np.concatenate(ta),
        graft_force=np.concatenate([p.graft_force_N for p in preds]),
        engaged=np.concatenate([p.graft_engaged for p in preds]),
        slack_mm=np.concatenate([p.slack_mm for p in preds]),
        contact_points=cart.contact_points_mm,
        normals=cart.normals,
        contact_forces=np.concatenate([p.contact_forces_N for p in preds]),
    )
    _write(path, data, timeline="case", exaggerate=exaggerate, sweep=None,
           name=f"model: Table 1 cases ({getattr(ref, 'source', '') or 'knee'})")


def save_prediction_scene(path: Any, *, knee: Any, predictions: Any, labels: Sequence[str],
                          sweep: tuple[str, Sequence[float]] | None = None,
                          exaggerate: float = DEFAULT_EXAGGERATION) -> None:
    """Write ``predictions`` of ``knee`` (one step per case) on ``case`` or, for a sweep, ``sweep_step``.

    Parameters
    ----------
    path : str or kneerig.viz.Target
    knee : Knee
        The knee the predictions were made with (geometry of graft and contacts).
    predictions : Predictions
        ``n`` cases.
    labels : sequence of str
        ``n`` labels (one per case), shown in the log.
    sweep : (str, array of shape (n,)), optional
        The swept parameter and its values; attachment offsets move the drawn attachments.
    exaggerate : float
    """
    n = len(predictions)
    if len(labels) != n:
        raise BadInputError(f"{len(labels)} labels for {n} predictions")
    has, fa, ta = _graft_geometry(knee, n)
    if sweep is not None:
        key, values = sweep
        values = np.asarray(values, dtype=float).reshape(-1)
        if values.shape[0] != n:
            raise BadInputError(f"{values.shape[0]} sweep values for {n} predictions")
        if key.startswith(("tibia_", "femur_")) and key.endswith("_mm") and knee.graft is not None:
            axis = "xyz".index(key.split("_")[1])
            (ta if key.startswith("tibia") else fa)[:, axis] += values
        if key == "acl_stiffness":
            has = has & (values > 0)
        sweep = (key, values)
    steps = np.arange(n, dtype=np.int64) if sweep is not None else np.arange(1, n + 1, dtype=np.int64)
    data = _Steps(
        steps=steps, labels=list(labels), q=predictions.q, f=predictions.f, has_graft=has,
        femur_att=fa, tibia_att=ta, graft_force=predictions.graft_force_N,
        engaged=np.asarray(predictions.graft_engaged, dtype=bool) & has,
        slack_mm=predictions.slack_mm, contact_points=knee.cartilage.contact_points_mm,
        normals=knee.cartilage.normals, contact_forces=predictions.contact_forces_N,
    )
    _write(path, data, timeline="sweep_step" if sweep is not None else "case",
           exaggerate=exaggerate, sweep=sweep,
           name=f"model: sweep of {sweep[0]}" if sweep is not None else "model: prediction")


__all__ = ["save_cases_scene", "save_prediction_scene", "graft_colors", "CONDYLE_RADIUS_MM",
           "LAYER_THICKNESS_MM", "DEFAULT_EXAGGERATION", "CONTACT_MM_PER_N", "LOAD_MM_PER_N",
           "MOMENT_MM_PER_NMM"]
