"""Every third-party package the code imports is declared in pyproject.toml's dependencies.

Independent of the code: the imports are read with ``ast`` from every module of the four
packages (also imports inside functions), the standard library is Python's own
``sys.stdlib_module_names``, and import names map to distributions through the installed
metadata (``importlib.metadata.packages_distributions``).
"""

from __future__ import annotations

import re
import sys
import tomllib
from importlib import metadata

from tests.helpers import REPO, SOURCE_PACKAGES as PACKAGES, imports_in


def _canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def imported_top_levels() -> dict[str, str]:
    """Top-level module name -> one file importing it (absolute imports only)."""
    found: dict[str, str] = {}
    for package in PACKAGES:
        for path in sorted((REPO / package).rglob("*.py")):
            for name, _line, _top in imports_in(path):
                found.setdefault(name, str(path.relative_to(REPO)))
    return found


def test_third_party_imports_are_declared():
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    # the optional extra "cluster" (distributed) counts: it is imported only inside the dask executor
    deps = [*project["dependencies"], *project.get("optional-dependencies", {}).get("cluster", [])]
    declared = {_canonical(re.split(r"[<>=!~;\[ ]", dep, maxsplit=1)[0]) for dep in deps}
    distributions = metadata.packages_distributions()
    imports = imported_top_levels()
    assert {"numpy", "scipy", "mcap"} <= set(imports)  # the walk sees what it must
    missing = []
    for name, where in sorted(imports.items()):
        if name in sys.stdlib_module_names or name in PACKAGES or name == "__future__":
            continue
        dists = {_canonical(d) for d in distributions.get(name, [])}
        if not dists & declared:
            missing.append(f"{name} (imported in {where}; distributions {sorted(dists) or '?'})")
    assert not missing, "imported but not declared in pyproject.toml: " + "; ".join(missing)
