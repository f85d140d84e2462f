"""The one description of a knee: ``K_knee``, the graft (ACL) and the cartilage layer.

Used by the simulated specimen (acquisition), the identification (reduction, ``--geometry``)
and the model (knee_model re-exports it). Records are validated when built, by
:mod:`kneerig.validate`; the element formulas are those of :mod:`kneerig.elements`
(``K_joint = K_knee + K_layer + K_ACL``, Loch et al. 1992, eq 9, A5-A10). The JSON layout is the
paper's reference file (``K_knee_rad``, ``acl``, ``cartilage``), whose one packaged copy is
``kneerig/data/loch1992.json`` (:func:`paper_reference`).

Arrays
------
``K_knee``: ``(6, 6)``, blocks ``[[N/mm, N/rad], [N mm/mm, N mm/rad]]``.
Points and normals: ``(3,)`` or ``(n_points, 3)``, mm, tibial frame at equilibrium.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from kneerig import elements, validate
from kneerig.errors import BadFileError, BadInputError, BadValueError

MIN_GRAFT_LENGTH_MM = 1.0
"""Graft attachments closer than this are refused (no line of action)."""

PAPER_SOURCE = "Loch et al. 1992 (packaged)"


@dataclass(frozen=True)
class Graft:
    """An ACL or ACL graft: one linear spring that can only pull.

    ``slack_mm`` is how far the graft must elongate from the equilibrium before it carries load
    (0: taut at the equilibrium, as in Table 1 cases 1, 3, 4).
    """

    femur_attachment_mm: np.ndarray
    tibia_attachment_mm: np.ndarray
    stiffness_N_per_mm: float
    slack_mm: float = 0.0

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "femur_attachment_mm", validate.vector(self.femur_attachment_mm, name="acl femur_attachment_mm"))
        set_(self, "tibia_attachment_mm", validate.vector(self.tibia_attachment_mm, name="acl tibia_attachment_mm"))
        set_(self, "stiffness_N_per_mm",
             validate.nonnegative(self.stiffness_N_per_mm, name="acl stiffness_N_per_mm", unit="N/mm"))
        set_(self, "slack_mm", validate.nonnegative(self.slack_mm, name="graft slack_mm", unit="mm"))
        if self.length_mm < MIN_GRAFT_LENGTH_MM:
            raise BadValueError(f"graft femoral and tibial attachments are {self.length_mm:.3g} mm apart "
                                f"(at least {MIN_GRAFT_LENGTH_MM:g} mm needed)")

    @property
    def direction(self) -> np.ndarray:
        """Generalized direction ``g`` (shape ``(6,)``): elongation = ``g . q``."""
        return elements.graft_direction(self.femur_attachment_mm, self.tibia_attachment_mm)

    @property
    def length_mm(self) -> float:
        return float(np.linalg.norm(self.tibia_attachment_mm - self.femur_attachment_mm))

    def stiffness(self) -> np.ndarray:
        """K_ACL, ``(6, 6)`` (eq A5, A6): :func:`kneerig.elements.acl_stiffness`."""
        return elements.acl_stiffness(femur_attachment_mm=self.femur_attachment_mm,
                                      tibia_attachment_mm=self.tibia_attachment_mm,
                                      stiffness_N_per_mm=self.stiffness_N_per_mm)

    def replace(self, **changes: Any) -> "Graft":
        return dataclasses.replace(self, **changes)

    def to_json_dict(self) -> dict[str, Any]:
        """The reference-file ``acl`` object."""
        return {"stiffness_N_per_mm": self.stiffness_N_per_mm,
                "femur_attachment_mm": self.femur_attachment_mm.tolist(),
                "tibia_attachment_mm": self.tibia_attachment_mm.tolist()}


@dataclass(frozen=True)
class Cartilage:
    """The cartilage layer: one linear spring per contact point along its normal (default +z).

    At least one contact point; every normal finite and non-zero.
    """

    contact_points_mm: np.ndarray
    stiffness_N_per_mm: float
    normals: np.ndarray | None = None

    def __post_init__(self) -> None:
        pts = validate.points(self.contact_points_mm, name="cartilage contact_points_tibia_mm", min_count=1)
        object.__setattr__(self, "contact_points_mm", pts)
        object.__setattr__(
            self, "stiffness_N_per_mm",
            validate.nonnegative(self.stiffness_N_per_mm, name="cartilage stiffness_N_per_mm", unit="N/mm"))
        if self.normals is None:
            normals = np.tile([0.0, 0.0, 1.0], (pts.shape[0], 1))
        else:
            normals = validate.points(self.normals, name="cartilage contact_normals", min_count=1)
            if normals.shape != pts.shape:
                raise BadValueError(f"cartilage contact_normals must be one 3-vector per contact point "
                                    f"({pts.shape[0]}), got {normals.shape[0]}")
            zero = np.nonzero(np.linalg.norm(normals, axis=1) == 0)[0]
            if zero.size:
                raise BadValueError(f"cartilage contact_normals[{int(zero[0])}] is the zero vector")
        object.__setattr__(self, "normals", normals)

    @property
    def directions(self) -> np.ndarray:
        """Generalized directions ``(n_points, 6)``: compression at point i = ``g_i . q``."""
        return elements.contact_directions(self.contact_points_mm, self.normals)

    def stiffness(self) -> np.ndarray:
        """K_layer, ``(6, 6)`` (eq A10): :func:`kneerig.elements.layer_stiffness`."""
        return elements.layer_stiffness(contact_points_mm=self.contact_points_mm,
                                        stiffness_N_per_mm=self.stiffness_N_per_mm, normals=self.normals)

    def replace(self, **changes: Any) -> "Cartilage":
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class Knee:
    """A knee: ``K_knee`` (all structures but graft and cartilage), a graft (or none), the layer."""

    K_knee: np.ndarray
    graft: Graft | None
    cartilage: Cartilage
    source: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "K_knee", validate.stiffness_matrix(self.K_knee, name="K_knee"))
        if self.graft is not None and not isinstance(self.graft, Graft):
            raise BadValueError(f"graft must be a Graft or None, got {type(self.graft).__name__}")
        if not isinstance(self.cartilage, Cartilage):
            raise BadValueError(f"cartilage must be a Cartilage, got {type(self.cartilage).__name__}")

    def K_without_graft(self) -> np.ndarray:
        """``K_knee + K_layer`` (the paper's eq 19 joint: ACL cut, cartilage present)."""
        return self.K_knee + self.cartilage.stiffness()

    def K_joint(self) -> np.ndarray:
        """``K_knee + K_layer + K_ACL`` (eq 9); the graft counted as taut."""
        K = self.K_without_graft()
        return K + self.graft.stiffness() if self.graft is not None else K

    def replace(self, **changes: Any) -> "Knee":
        return dataclasses.replace(self, **changes)

    def to_json_dict(self) -> dict[str, Any]:
        """The file layout :func:`load_knee` reads (keys of the reference file)."""
        out: dict[str, Any] = {"K_knee_rad": self.K_knee.tolist()}
        if self.graft is not None:
            out["acl"] = self.graft.to_json_dict()
        out["cartilage"] = {
            "stiffness_N_per_mm": self.cartilage.stiffness_N_per_mm,
            "contact_points_tibia_mm": self.cartilage.contact_points_mm.tolist(),
            "contact_normals": self.cartilage.normals.tolist(),
        }
        return out


# --------------------------------------------------------------------------------------------
# from the reference-file layout
# --------------------------------------------------------------------------------------------
def _prefixed(where: str, build: Any) -> Any:
    try:
        return build()
    except BadInputError as error:
        if where and not str(error).startswith(where):
            raise type(error)(f"{where}{error}") from None
        raise


def _require(doc: Any, keys: tuple[str, ...], *, where: str, prefix: str) -> None:
    if not isinstance(doc, dict):
        raise BadFileError(f"{where}{prefix.rstrip('.') or 'the document'} must be a JSON object")
    for key in keys:
        if key not in doc:
            raise BadFileError(f"{where}missing key '{prefix}{key}'")


def graft_from_dict(acl: Any, *, source: str = "") -> Graft:
    """A :class:`Graft` from the reference file's ``acl`` object."""
    where = f"{source}: " if source else ""
    _require(acl, ("stiffness_N_per_mm", "femur_attachment_mm", "tibia_attachment_mm"), where=where, prefix="acl.")
    return _prefixed(where, lambda: Graft(femur_attachment_mm=acl["femur_attachment_mm"],
                                          tibia_attachment_mm=acl["tibia_attachment_mm"],
                                          stiffness_N_per_mm=acl["stiffness_N_per_mm"]))


def cartilage_from_dict(cart: Any, *, source: str = "") -> Cartilage:
    """A :class:`Cartilage` from the reference file's ``cartilage`` object."""
    where = f"{source}: " if source else ""
    _require(cart, ("stiffness_N_per_mm", "contact_points_tibia_mm"), where=where, prefix="cartilage.")
    return _prefixed(where, lambda: Cartilage(contact_points_mm=cart["contact_points_tibia_mm"],
                                              stiffness_N_per_mm=cart["stiffness_N_per_mm"],
                                              normals=cart.get("contact_normals")))


def knee_from_dict(data: Any, *, source: str = "") -> Knee:
    """Build a :class:`Knee` from the reference-file layout; errors name ``source`` and the key."""
    where = f"{source}: " if source else ""
    if not isinstance(data, dict):
        raise BadFileError(f"{where}expected a JSON object with K_knee_rad, acl, cartilage")
    for key in ("K_knee_rad", "acl", "cartilage"):
        if key not in data:
            raise BadFileError(f"{where}missing key {key!r}")
    if not isinstance(data["acl"], dict) or not isinstance(data["cartilage"], dict):
        raise BadFileError(f"{where}'acl' and 'cartilage' must be JSON objects")
    graft = graft_from_dict(data["acl"], source=source)
    cartilage = cartilage_from_dict(data["cartilage"], source=source)
    return _prefixed(where, lambda: Knee(K_knee=data["K_knee_rad"], graft=graft, cartilage=cartilage,
                                         source=source))


def paper_reference() -> dict[str, Any]:
    """The paper's reference numbers: the one packaged copy, ``kneerig/data/loch1992.json``."""
    return json.loads(resources.files("kneerig").joinpath("data/loch1992.json").read_text("utf-8"))


def load_knee(path: str | Path | None = None, *, what: str = "--stiffness") -> Knee:
    """Read a knee from JSON (reference-file keys); ``None`` gives the paper's knee.

    Examples
    --------
    >>> knee = load_knee()
    >>> round(float(knee.K_joint()[0, 0]), 1)
    95.4
    """
    if path is None:
        return knee_from_dict(paper_reference(), source=PAPER_SOURCE)
    from kneerig.jsonio import load_json_file

    return knee_from_dict(load_json_file(path, what=what), source=f"{what} {str(path)!r}")


__all__ = [
    "MIN_GRAFT_LENGTH_MM",
    "Graft",
    "Cartilage",
    "Knee",
    "graft_from_dict",
    "cartilage_from_dict",
    "knee_from_dict",
    "load_knee",
    "paper_reference",
]
