"""Data flows one way: acquisition -> recordings -> reduction -> knee_model; a stage imports only
from the stages before it and from the foundation ``kneerig``. The foundation imports no stage at
module level; only its front door (``kneerig.cli``, ``kneerig.api``, ``kneerig.viewer``) reaches
into the stages, inside functions. Every ``import`` statement is read with ``ast``, function-level
ones included, so a lazy import cannot hide a backwards dependency."""

from __future__ import annotations

import pytest

from tests.helpers import REPO, STAGES, imports_in

FRONT_DOOR = {"kneerig/cli.py", "kneerig/api.py", "kneerig/viewer.py"}


def _modules(package: str) -> list:
    return sorted((REPO / package).glob("*.py"))


@pytest.mark.parametrize("stage", STAGES)
def test_a_stage_imports_only_earlier_stages(stage):
    allowed = {"kneerig", *STAGES[:STAGES.index(stage) + 1]}
    later = set(STAGES) - allowed
    bad = [f"{p.relative_to(REPO)}:{line} imports {name}"
           for p in _modules(stage) for name, line, _top in imports_in(p) if name in later]
    assert not bad, bad


def test_the_foundation_imports_no_stage_except_lazily_at_the_front_door():
    bad = []
    for p in _modules("kneerig"):
        rel = str(p.relative_to(REPO))
        for name, line, top in imports_in(p):
            if name in STAGES and (top or rel not in FRONT_DOOR):
                bad.append(f"{rel}:{line} imports {name}")
    assert not bad, bad


def test_the_checker_sees_a_lazy_backwards_import(tmp_path):
    """The walker above finds an import inside a function (the form a backwards dependency hides in)."""
    src = tmp_path / "m.py"
    src.write_text("import os\n\ndef f():\n    from reduction.identify import x\n    return x\n")
    assert ("reduction", 4, False) in imports_in(src) and ("os", 1, True) in imports_in(src)
