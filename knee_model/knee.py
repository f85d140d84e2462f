"""The model's parameters: the knee stiffness, the graft and the cartilage layer.

``K_joint = K_knee + K_layer + K_ACL`` (Loch et al. 1992, eq 9). A :class:`Knee` is read from
JSON with the keys of the paper's reference file (``K_knee_rad``, ``acl``, ``cartilage``); the
default is the paper's knee (``knee_model/data/loch1992.json``, a verbatim copy of
``shared/reference/loch1992.json``).

Arrays
------
``K_knee``: ``(6, 6)``, blocks ``[[N/mm, N/rad], [N mm/mm, N mm/rad]]``.
Points: ``(3,)`` or ``(n_points, 3)``, mm, tibial frame at equilibrium.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from kneerig import elements
from kneerig.elements import validate_stiffness
from kneerig.errors import BadFileError, BadInputError

def _vector(value: Any, *, name: str, size: int = 3) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise BadInputError(f"{name} must be {size} numbers, got {value!r}") from None
    if arr.shape != (size,) or not np.all(np.isfinite(arr)):
        raise BadInputError(f"{name} must be {size} finite numbers, got {value!r}")
    return arr


def _stiffness_value(value: Any, *, name: str, allow_zero: bool = True) -> float:
    try:
        k = float(value)
    except (TypeError, ValueError):
        raise BadInputError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(k) or k < 0 or (k == 0 and not allow_zero):
        raise BadInputError(f"{name} must be a finite non-negative stiffness in N/mm, got {value!r}")
    return k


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
        object.__setattr__(
            self, "femur_attachment_mm", _vector(self.femur_attachment_mm, name="femur attachment")
        )
        object.__setattr__(
            self, "tibia_attachment_mm", _vector(self.tibia_attachment_mm, name="tibia attachment")
        )
        object.__setattr__(
            self, "stiffness_N_per_mm", _stiffness_value(self.stiffness_N_per_mm, name="graft stiffness")
        )
        slack = float(self.slack_mm)
        if not math.isfinite(slack) or slack < 0:
            raise BadInputError(f"graft slack must be a finite length >= 0 mm, got {self.slack_mm!r}")
        object.__setattr__(self, "slack_mm", slack)
        if np.allclose(self.femur_attachment_mm, self.tibia_attachment_mm):
            raise BadInputError("graft femoral and tibial attachments coincide")

    @property
    def direction(self) -> np.ndarray:
        """Generalized direction ``g`` (shape ``(6,)``): elongation = ``g . q``."""
        return elements.graft_direction(self.femur_attachment_mm, self.tibia_attachment_mm)

    @property
    def length_mm(self) -> float:
        return float(np.linalg.norm(self.tibia_attachment_mm - self.femur_attachment_mm))

    def stiffness(self) -> np.ndarray:
        """K_ACL, ``(6, 6)`` (eq A5, A6)."""
        return elements.spring_stiffness(self.direction, self.stiffness_N_per_mm)

    def replace(self, **changes: Any) -> "Graft":
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class Cartilage:
    """The cartilage layer: one linear spring per contact point along the plateau normal."""

    contact_points_mm: np.ndarray
    stiffness_N_per_mm: float
    normals: np.ndarray | None = None

    def __post_init__(self) -> None:
        try:
            pts = np.array(self.contact_points_mm, dtype=float)
        except (TypeError, ValueError):
            raise BadInputError("contact points must be (n, 3) numbers in mm") from None
        if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 1 or not np.all(np.isfinite(pts)):
            raise BadInputError(f"contact points must be (n, 3) finite numbers in mm, got shape {pts.shape}")
        object.__setattr__(self, "contact_points_mm", pts)
        object.__setattr__(
            self,
            "stiffness_N_per_mm",
            _stiffness_value(self.stiffness_N_per_mm, name="cartilage stiffness"),
        )
        if self.normals is None:
            normals = np.tile([0.0, 0.0, 1.0], (pts.shape[0], 1))
        else:
            normals = np.array(self.normals, dtype=float)
            if normals.shape != pts.shape or not np.all(np.isfinite(normals)):
                raise BadInputError(f"contact normals must be {pts.shape} finite numbers")
        object.__setattr__(self, "normals", normals)

    @property
    def directions(self) -> np.ndarray:
        """Generalized directions ``(n_points, 6)``: compression at point i = ``g_i . q``."""
        return elements.contact_directions(self.contact_points_mm, self.normals)

    def stiffness(self) -> np.ndarray:
        """K_layer, ``(6, 6)`` (eq A10)."""
        return elements.spring_stiffness(self.directions, self.stiffness_N_per_mm).sum(axis=0)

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
        object.__setattr__(self, "K_knee", validate_stiffness(self.K_knee, name="K_knee"))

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
            out["acl"] = {
                "stiffness_N_per_mm": self.graft.stiffness_N_per_mm,
                "femur_attachment_mm": self.graft.femur_attachment_mm.tolist(),
                "tibia_attachment_mm": self.graft.tibia_attachment_mm.tolist(),
            }
        out["cartilage"] = {
            "stiffness_N_per_mm": self.cartilage.stiffness_N_per_mm,
            "contact_points_tibia_mm": self.cartilage.contact_points_mm.tolist(),
            "contact_normals": self.cartilage.normals.tolist(),
        }
        return out


def knee_from_dict(data: Any, *, source: str = "") -> Knee:
    """Build a :class:`Knee` from the reference-file layout; errors name ``source`` and the key."""
    where = f"{source}: " if source else ""
    if not isinstance(data, dict):
        raise BadFileError(f"{where}expected a JSON object with K_knee_rad, acl, cartilage")
    for key in ("K_knee_rad", "acl", "cartilage"):
        if key not in data:
            raise BadFileError(f"{where}missing key {key!r}")
    try:
        acl = data["acl"]
        cart = data["cartilage"]
        if not isinstance(acl, dict) or not isinstance(cart, dict):
            raise BadFileError(f"{where}'acl' and 'cartilage' must be JSON objects")
        for key in ("stiffness_N_per_mm", "femur_attachment_mm", "tibia_attachment_mm"):
            if key not in acl:
                raise BadFileError(f"{where}missing key 'acl.{key}'")
        for key in ("stiffness_N_per_mm", "contact_points_tibia_mm"):
            if key not in cart:
                raise BadFileError(f"{where}missing key 'cartilage.{key}'")
        graft = Graft(
            femur_attachment_mm=acl["femur_attachment_mm"],
            tibia_attachment_mm=acl["tibia_attachment_mm"],
            stiffness_N_per_mm=acl["stiffness_N_per_mm"],
        )
        cartilage = Cartilage(
            contact_points_mm=cart["contact_points_tibia_mm"],
            stiffness_N_per_mm=cart["stiffness_N_per_mm"],
            normals=cart.get("contact_normals"),
        )
        return Knee(K_knee=data["K_knee_rad"], graft=graft, cartilage=cartilage, source=source)
    except BadInputError as error:
        if source and not str(error).startswith(where):
            raise type(error)(f"{where}{error}") from None
        raise


def load_knee(path: str | Path | None = None) -> Knee:
    """Read a knee from JSON (reference-file keys); ``None`` gives the paper's knee.

    Examples
    --------
    >>> knee = load_knee()
    >>> round(float(knee.K_joint()[0, 0]), 1)
    95.4
    """
    if path is None:
        text = resources.files("knee_model").joinpath("data/loch1992.json").read_text()
        return knee_from_dict(json.loads(text), source="Loch et al. 1992 (packaged)")
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise BadFileError(f"stiffness file {str(p)!r} does not exist") from None
    except (OSError, UnicodeDecodeError) as error:
        raise BadFileError(f"cannot read stiffness file {str(p)!r}: {error}") from None
    try:
        data = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as error:
        raise BadFileError(f"{p}: not valid JSON ({error.msg} at line {error.lineno})") from None
    except ValueError as error:
        raise BadFileError(f"{p}: {error}") from None
    return knee_from_dict(data, source=str(p))


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not a finite number")


def paper_reference() -> dict[str, Any]:
    """The packaged copy of the paper's reference numbers (``loch1992.json``)."""
    return json.loads(resources.files("knee_model").joinpath("data/loch1992.json").read_text())
