"""What a recording is, from its ``session`` record alone (standard library only: the command
line's parser imports it).

``IMPORT_FORMAT`` is ``session.simvitro.format`` of a recording written by ``kneerig import
simvitro``; :func:`session_kind` is the one rule every door and view dispatches on.
"""

from __future__ import annotations

from typing import Any

IMPORT_FORMAT = "kneerig.simvitro_import.v1"
"""``session.simvitro.format`` of a recording written by ``kneerig import simvitro``."""


def session_kind(session: Any) -> str:
    """``"laxity"`` for a session record written by ``kneerig import simvitro`` (its
    ``simvitro.format``), else ``"stiffness"``."""
    sv = session.get("simvitro") if isinstance(session, dict) else None
    if isinstance(sv, dict) and sv.get("format") == IMPORT_FORMAT:
        return "laxity"
    return "stiffness"


__all__ = ["IMPORT_FORMAT", "session_kind"]
