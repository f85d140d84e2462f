"""Test helper: WRITE simVITRO trial folders (npTDMS) from a known knee, in the Open Knee(s) layout.

``<root>/<trial>/Data/<trial>_main_processed.tdms`` and ``<root>/<trial>/Configuration/Project.sVprj``
(a zip with ``State.cfg`` and ``Setup.cfg``). The knee's five force-controlled degrees of freedom
(medial, posterior, superior, valgus, internal_rotation; N, mm, rad) have a stiffness that
depends on flexion; a trial holds one flexion angle and ramps/holds one degree of freedom's load.
Everything here is written from the truth with its own arithmetic (it imports nothing from the
code under test but channel names that the issue fixes).
"""

from __future__ import annotations

import io
import math
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from nptdms import ChannelObject, TdmsWriter

DOFS = ("medial", "posterior", "superior", "valgus", "internal_rotation")
KIN = ("Knee JCS Medial", "Knee JCS Posterior", "Knee JCS Superior", "Knee JCS Flexion",
       "Knee JCS Valgus", "Knee JCS Internal Rotation")
LOADS = ("JCS Load Lateral Drawer", "JCS Load Anterior Drawer", "JCS Load Distraction",
         "JCS Load Extension Torque", "JCS Load Varus Torque", "JCS Load External Rotation Torque")
# generalized force in the sense of each coordinate = -(oppositely named load channel)
_LOAD_INDEX = {"medial": 0, "posterior": 1, "superior": 2, "valgus": 4, "internal_rotation": 5}
_KIN_INDEX = {"medial": 0, "posterior": 1, "superior": 2, "valgus": 4, "internal_rotation": 5}

PROTOCOL = {  # loaded dof -> hold levels (N or N mm); +-90 N / +-6, 5 N m lie outside 55 N / 3 N m
    "AP": ("posterior", (25.0, 50.0, -25.0, -50.0, 90.0, -90.0)),
    "VV": ("valgus", (1500.0, 3000.0, -1500.0, -3000.0, 6000.0, -6000.0)),
    "IE": ("internal_rotation", (1500.0, 3000.0, -1500.0, -3000.0, 5000.0, -5000.0)),
}
FLEXIONS_DEG = (0.0, 30.0, 60.0, 90.0)
HOLD_SCATTER = np.array([0.05, 0.08, 0.03, math.radians(0.05), math.radians(0.15)])
"""SD of the hold-to-hold scatter of the displacements (mm, rad) with noise on."""


@dataclass
class FixtureKnee:
    """The known knee. ``stiffness(flexion_deg)`` is the 5x5 K over :data:`DOFS` (N, mm, rad)."""

    offset_m_rad: tuple[float, ...] = (0.0021, -0.0034, 0.0105, 0.052, 0.011, -0.023)
    nonlinearity: float = 0.0
    coupling: dict = field(default_factory=lambda: {
        ("posterior", "internal_rotation"): 0.30, ("medial", "valgus"): -0.25,
        ("superior", "posterior"): 0.10, ("valgus", "internal_rotation"): 0.15,
        ("medial", "posterior"): 0.10})

    def stiffness(self, flexion_deg: float) -> np.ndarray:
        s = math.sin(math.radians(flexion_deg))
        s2 = math.sin(math.radians(2 * flexion_deg))
        k = np.array([60.0, 30.0 * (1 - 0.35 * s2), 400.0, 150000.0 * (1 - 0.3 * s),
                      20000.0 * (1 + 0.5 * s)])
        R = np.eye(5)
        for (a, b), r in self.coupling.items():
            i, j = DOFS.index(a), DOFS.index(b)
            R[i, j] = R[j, i] = r * (1 + 0.2 * s)
        d = np.sqrt(k)
        return R * np.outer(d, d)

    def neutral(self, flexion_deg: float) -> np.ndarray:
        """Absolute JCS at zero load (mm, rad), simVITRO channel order."""
        f = math.radians(flexion_deg)
        return np.array([0.4 * math.sin(f), -2.5 * math.sin(f), -0.3 * (1 - math.cos(f)), f,
                         math.radians(1.5) * math.sin(f), math.radians(12.0) * math.sin(f)])

    def response(self, flexion_deg: float, f5: np.ndarray) -> np.ndarray:
        """Displacements ``(n, 5)`` for generalized loads ``(n, 5)``: ``C f`` (plus cubic if nonlinear)."""
        C = np.linalg.inv(self.stiffness(flexion_deg))
        d = f5 @ C.T
        if self.nonlinearity:
            ref = np.array([2.0, 2.0, 0.5, math.radians(3), math.radians(8)])
            d = d * (1 + self.nonlinearity * (d / ref) ** 2)
        return d


def load_profile(levels, *, rate_hz: float, hold_s: float, ramp_s: float) -> np.ndarray:
    """0, L1, 0, L2, ..., 0 with linear ramps: the commanded load ``(n,)``."""
    pts = [0.0]
    for lv in levels:
        pts += [lv, 0.0]
    n_hold = int(round(hold_s * rate_hz))
    n_ramp = int(round(ramp_s * rate_hz))
    out = [np.full(n_hold, pts[0])]
    for a, b in zip(pts[:-1], pts[1:]):
        out.append(a + (b - a) * np.arange(1, n_ramp + 1) / n_ramp)
        out.append(np.full(n_hold, b))
    return np.concatenate(out)


def state_cfg_text(offset_m_rad) -> str:
    vals = " ".join(repr(float(v)) for v in offset_m_rad)
    return (
        "[Knee JCS]\n"
        'Channel Names 0 = "Medial"\nChannel Names 1 = "Posterior"\nChannel Names 2 = "Superior"\n'
        'Channel Names 3 = "Flexion"\nChannel Names 4 = "Valgus"\nChannel Names 5 = "Internal Rotation"\n'
        f'Position Offset (m,rad) = "<size(s)=6> {vals}"\n'
        'T_Sensor1_RB1 = "<size(s)=4 4> 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1"\n'
        'T_Sensor2_RB2 = "<size(s)=4 4> 1 0 0 0 0 1 0 0 0 0 1 0.01 0 0 0 1"\n'
        "\n[Knee PTFJ]\n"
        'Position Offset (m,rad) = "<size(s)=6> 0 0 0 0 0 0"\n'
    )


def setup_cfg_text(side: str) -> str:
    return ("[Setup]\nRecordSpecimenInfo.Specimen_ID = \"oks-fixture\"\n"
            f"RecordSpecimenInfo.Specimen_Side = \"{side.capitalize()}\"\n")


def write_project(path: Path, *, state: str | None, setup: str | None) -> None:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("Project.xml", "<Project/>")
        if state is not None:
            z.writestr("State.cfg", state.encode("latin-1"))
        if setup is not None:
            z.writestr("Setup.cfg", setup.encode("latin-1"))
    path.write_bytes(buf.getvalue())


def trial_arrays(knee: FixtureKnee, flexion_deg: float, dof: str, levels, *, rate_hz: float = 100.0,
                 hold_s: float = 1.5, ramp_s: float = 0.5, noise: bool = False,
                 rng: np.random.Generator | None = None, lag_ms: float = 0.0,
                 preload: dict | None = None, combined: dict | None = None,
                 scatter: float = 1.0) -> dict:
    """The true and measured series of one trial (channel units: mm, deg, N, N m, ms).

    ``preload``: ``{dof: load}`` held constant through the trial (N, N mm; the commanded load
    includes it); ``combined``: ``{dof: factor}`` loads commanded together with ``dof``'s, at
    ``factor`` times its profile (N mm per N, ...); ``scatter``: the hold-to-hold scatter in
    units of :data:`HOLD_SCATTER` (with ``noise``)."""
    rng = rng or np.random.default_rng(0)
    cmd_1 = load_profile(levels, rate_hz=rate_hz, hold_s=hold_s, ramp_s=ramp_s)
    n = cmd_1.size
    f5 = np.zeros((n, 5))
    f5[:, DOFS.index(dof)] = cmd_1
    for other, factor in (combined or {}).items():
        f5[:, DOFS.index(other)] += factor * cmd_1
    for other, value in (preload or {}).items():
        f5[:, DOFS.index(other)] += value
    d5 = knee.response(flexion_deg, f5)
    jcs_abs = np.tile(knee.neutral(flexion_deg), (n, 1))  # mm, rad
    for k, name in enumerate(DOFS):
        jcs_abs[:, _KIN_INDEX[name]] += d5[:, k]
    # channels
    cmd_channels = np.zeros((n, 6))  # N, N m
    for k, name in enumerate(DOFS):
        scale = 1.0 if k < 3 else 1e-3
        cmd_channels[:, _LOAD_INDEX[name]] = -f5[:, k] * scale
    meas = cmd_channels.copy()
    meas[:, 3] = 0.4  # extension torque while flexion is held (N m)
    if noise:
        # hold-to-hold scatter (hysteresis): a random offset per hold, taken up during the ramp
        # into it (no step: it moves with the load)
        n_hold, n_ramp = int(round(hold_s * rate_hz)), int(round(ramp_s * rate_hz))
        scatter = rng.normal(size=(2 * len(levels) + 1, 5)) * HOLD_SCATTER * scatter
        knots = [0.0]
        for h in range(1, 2 * len(levels) + 1):
            knots += [h * (n_hold + n_ramp) - n_ramp - 1, h * (n_hold + n_ramp) - 1]
        values = np.vstack([scatter[0]] + [scatter[(j + 1) // 2] for j in range(len(knots) - 1)])
        for k, name in enumerate(DOFS):
            jcs_abs[:, _KIN_INDEX[name]] += np.interp(np.arange(n), knots, values[:, k])
        meas += rng.normal(size=(n, 6)) * np.array([0.5, 0.5, 0.5, 0.03, 0.03, 0.03])
        jcs_abs = jcs_abs + rng.normal(size=(n, 6)) * np.array(
            [0.03, 0.03, 0.03, math.radians(0.03), math.radians(0.03), math.radians(0.03)])
    if lag_ms:  # the kinematic channels lag the loads: x_written(t) = x(t - lag)
        t = np.arange(n) / rate_hz
        jcs_abs = np.column_stack([np.interp(t - lag_ms * 1e-3, t, jcs_abs[:, c]) for c in range(6)])
    off = np.asarray(knee.offset_m_rad, dtype=float)
    rel = jcs_abs - np.concatenate([off[:3] * 1000.0, off[3:]])
    rel_ch = rel.copy()
    rel_ch[:, 3:] = np.degrees(rel[:, 3:])
    return {"n": n, "f5": f5, "d5": d5, "jcs_abs": jcs_abs, "kin_channels": rel_ch,
            "load_channels": meas, "cmd_channels": cmd_channels,
            "flexion_angle_deg": np.degrees(jcs_abs[:, 3]), "dt_ms": np.full(n, 1000.0 / rate_hz)}


def write_tdms(path: Path, arrays: dict, *, commanded: bool = True, segments: int = 2,
               drop: tuple[str, str] | None = None, units: dict | None = None,
               unit_property: str = "unit_string") -> None:
    """``unit_property``: the channel property that carries the unit (``NI_UnitDescription``:
    what the public Open Knee(s) processing code reads)."""
    units = dict(units or {})
    spec = [("State.Knee JCS", KIN, arrays["kin_channels"], ("mm",) * 3 + ("deg",) * 3),
            ("State.JCS Load", LOADS, arrays["load_channels"], ("N",) * 3 + ("Nm",) * 3)]
    if commanded:
        spec.append(("Kinetics.JCS.Desired", LOADS, arrays["cmd_channels"], ("N",) * 3 + ("Nm",) * 3))
    spec.append(("Kinematics.JCS.Actual", ("Flexion Angle",), arrays["flexion_angle_deg"][:, None], ("deg",)))
    spec.append(("Timing.Control Loop Actual dt", ("Actual dt",), arrays["dt_ms"][:, None], ("ms",)))
    n = arrays["n"]
    bounds = np.linspace(0, n, segments + 1).astype(int)
    with TdmsWriter(str(path)) as w:
        for s in range(segments):
            objs = []
            for group, names, data, unit in spec:
                for c, name in enumerate(names):
                    if drop == (group, name):
                        continue
                    props = {unit_property: units.get((group, name), unit[c])}
                    objs.append(ChannelObject(group, name, data[bounds[s]:bounds[s + 1], c].copy(),
                                              properties=props))
            w.write_segment(objs)


def write_trial(root: Path, name: str, knee: FixtureKnee, flexion_deg: float, protocol: str, *,
                side: str = "right", noise: bool = False, seed: int = 0, commanded: bool = True,
                rate_hz: float = 100.0, hold_s: float = 1.5, ramp_s: float = 0.5, lag_ms: float = 0.0,
                drop: tuple[str, str] | None = None, units: dict | None = None,
                state: str | None = "default", setup: str | None = "default",
                preload: dict | None = None, combined: dict | None = None,
                unit_property: str = "unit_string", edit=None, scatter: float = 1.0) -> tuple[Path, dict]:
    """Write one trial folder; returns (folder, arrays). ``edit(arrays)``: changes the channel
    arrays before they are written (a dead sensor, a first dt of 0, ...)."""
    dof, levels = PROTOCOL[protocol]
    rng = np.random.default_rng(seed)
    arrays = trial_arrays(knee, flexion_deg, dof, levels, rate_hz=rate_hz, hold_s=hold_s,
                          ramp_s=ramp_s, noise=noise, rng=rng, lag_ms=lag_ms, preload=preload,
                          combined=combined, scatter=scatter)
    if edit is not None:
        edit(arrays)
    folder = root / name
    (folder / "Data").mkdir(parents=True, exist_ok=True)
    (folder / "Configuration").mkdir(parents=True, exist_ok=True)
    write_tdms(folder / "Data" / f"{name}_main_processed.tdms", arrays, commanded=commanded,
               drop=drop, units=units, unit_property=unit_property)
    write_project(folder / "Configuration" / "Project.sVprj",
                  state=state_cfg_text(knee.offset_m_rad) if state == "default" else state,
                  setup=setup_cfg_text(side) if setup == "default" else setup)
    return folder, arrays


def write_trial_set(root: Path, knee: FixtureKnee, *, side: str = "right", noise: bool = False,
                    seed: int = 0, commanded: bool = True, **kw) -> list[Path]:
    """The Open Knee(s) laxity set: AP, VV, IE at 0, 30, 60, 90 degrees (12 trial folders)."""
    folders = []
    k = 0
    for flex in FLEXIONS_DEG:
        for protocol in PROTOCOL:
            k += 1
            name = f"{k:03d}_{protocol} laxity_{int(flex)}degrees"
            folder, _ = write_trial(root, name, knee, flex, protocol, side=side, noise=noise,
                                    seed=seed * 1000 + k, commanded=commanded, **kw)
            folders.append(folder)
    return folders


# --------------------------------------------------------------------------------------------
# bad trials: case -> (write_trial keyword arguments, damage applied to the folder after, message)
# --------------------------------------------------------------------------------------------
def _truncate(folder: Path) -> None:
    p = folder / "Data" / f"{folder.name}_main_processed.tdms"
    data = p.read_bytes()
    p.write_bytes(data[: int(len(data) * 0.8)])  # inside the second of two segments


def _nan_load(folder: Path) -> None:
    from nptdms import TdmsFile

    p = folder / "Data" / f"{folder.name}_main_processed.tdms"
    f = TdmsFile.read(str(p))
    arrays = {"n": len(f["State.Knee JCS"]["Knee JCS Medial"])}
    arrays["kin_channels"] = np.column_stack([f["State.Knee JCS"][c][:] for c in KIN])
    arrays["load_channels"] = np.column_stack([f["State.JCS Load"][c][:] for c in LOADS])
    arrays["cmd_channels"] = np.column_stack([f["Kinetics.JCS.Desired"][c][:] for c in LOADS])
    arrays["flexion_angle_deg"] = f["Kinematics.JCS.Actual"]["Flexion Angle"][:]
    arrays["dt_ms"] = f["Timing.Control Loop Actual dt"]["Actual dt"][:]
    arrays["load_channels"][7, 1] = np.nan
    write_tdms(p, arrays)


def _write_not_zip(folder: Path) -> None:
    (folder / "Configuration" / "Project.sVprj").write_bytes(b"this is not a zip")


BAD_TRIALS = {
    "missing channel": (dict(drop=("State.JCS Load", "JCS Load Varus Torque")), None,
                        "no channel 'JCS Load Varus Torque'"),
    "missing group": (dict(drop=("Timing.Control Loop Actual dt", "Actual dt")), None,
                      "no group 'Timing.Control Loop Actual dt'"),
    "wrong unit": (dict(units={("State.Knee JCS", "Knee JCS Medial"): "cm"}), None,
                   "unit 'cm', expected 'mm'"),
    "wrong moment unit": (dict(units={("State.JCS Load", "JCS Load Varus Torque"): "N"}), None,
                          "expected 'Nm'"),
    "malformed State.cfg": (dict(state="[Knee JCS\nPosition Offset = 1\n"), None,
                            "malformed configuration"),
    "offset not six values": (dict(state='[Knee JCS]\nPosition Offset (m,rad) = "<size(s)=5> 1 2 3 4 5"\n'),
                              None, "6 values"),
    "offset not numeric": (dict(state='[Knee JCS]\nPosition Offset (m,rad) = "<size(s)=6> 1 2 x 4 5 6"\n'),
                           None, "non-numeric"),
    "no Knee JCS section": (dict(state="[Knee PTFJ]\nx = 1\n"), None, r"no \[Knee JCS\]"),
    "zip without State.cfg": (dict(state=None), None, "no State.cfg"),
    "project not a zip": ({}, _write_not_zip, "not a readable zip"),
    "truncated TDMS": ({}, _truncate, "truncated TDMS"),
    "NaN in a load channel": ({}, lambda folder: _nan_load(folder), "non-finite"),
    "bad side": (dict(setup='[Setup]\nRecordSpecimenInfo.Specimen_Side = "Middle"\n'), None,
                 "Specimen_Side"),
}
