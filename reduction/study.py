"""Study tables: the identified terms of many recordings, their spread across specimens, and
paired differences between two series of the same specimen.

Input: a ``kneerig batch identify`` directory (``<stem>.json`` results; specimen, flexion and
condition from its ``.cache.json``, else from the recording's session record). A stem with a
``<stem>.error`` file is skipped (its ``.json``, if any, is from an older input).

Tables (pandas DataFrames, tidy: one value per row):

- ``recordings``: ``stem, specimen, side, condition, flexion_deg, method, series, term, value``.
  Terms per series: ``K_joint[i,j]`` (the upper triangle, N mm rad: ``K_joint_acl_cut`` for
  ``acl_cut``, ``K_joint_intact_measured`` for ``intact``), ``U[r,c]`` (all 36, mm and deg by
  row ``ux_mm..thz_deg``, column = load ``fx..mz``), ``n_repeats`` (used repeats, all loads);
  on ``acl_cut`` (the series it is identified from) ``K_knee[i,j]`` (upper triangle); on
  ``intact`` (the series it validates on) ``validation_significant_differences``.
- ``summary``: per group (``by`` keys) and term: ``n`` (specimens: recordings of one specimen
  are averaged first; with ``specimen`` among the keys: its recordings), ``mean``, ``sd`` (ddof 1), ``sem``,
  ``ci_low``, ``ci_high``: the t-based 95% interval ``mean -/+ t(0.975, n-1) sem``.
- ``paired``: per group (``by`` keys but ``series``) and term present in both series of a
  specimen: the same statistics of the per-specimen differences ``A - B`` (of the specimen's
  mean per series; with ``specimen`` among the keys: per recording holding both series).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from kneerig.conventions import DOF_NAMES, DOF_REPORT_NAMES, WRENCH_NAMES
from kneerig.errors import BadInputError

BY_KEYS = {"specimen": "specimen", "side": "side", "condition": "condition", "series": "series",
           "flexion": "flexion_deg", "method": "method"}
"""``--by`` names -> columns of the ``recordings`` table."""
DEFAULT_BY = ("series", "flexion")
DEFAULT_PAIR = ("intact", "acl_cut")
CONFIDENCE = 0.95
STAT_COLUMNS = ("n", "mean", "sd", "sem", "ci_low", "ci_high")
_ID_COLUMNS = ("stem", "specimen", "side", "condition", "flexion_deg", "method")


def parse_by(text: str | tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """``"specimen,series"`` -> ``("specimen", "series")``, each one of :data:`BY_KEYS`."""
    keys = tuple(k.strip() for k in (text.split(",") if isinstance(text, str) else text) if k.strip())
    bad = [k for k in keys if k not in BY_KEYS]
    if bad:
        raise BadInputError(f"--by {','.join(keys)}: unknown key(s) {', '.join(bad)}; "
                            f"choose among {', '.join(BY_KEYS)}")
    if len(set(keys)) != len(keys):
        raise BadInputError(f"--by {','.join(keys)}: a key is repeated")
    return keys


def parse_pair(text: str | tuple[str, str] | list[str]) -> tuple[str, str]:
    """``"intact,acl_cut"`` -> ``("intact", "acl_cut")`` (two different series)."""
    parts = tuple(k.strip() for k in (text.split(",") if isinstance(text, str) else text))
    if len(parts) != 2 or not all(parts) or parts[0] == parts[1]:
        raise BadInputError(f"--pair {','.join(parts)}: give two different series, A,B")
    return parts  # type: ignore[return-value]


def _upper(name: str, K: Any, out: list[tuple[str, float]]) -> None:
    for i in range(6):
        for j in range(i, 6):
            out.append((f"{name}[{DOF_NAMES[i]},{DOF_NAMES[j]}]", K[i][j]))


def result_terms(doc: dict[str, Any]) -> dict[str, list[tuple[str, float]]]:
    """``{series: [(term, value), ...]}`` of one ``identify --json`` document (module docstring)."""
    joints = {"acl_cut": doc.get("K_joint_acl_cut"), "intact": doc.get("K_joint_intact_measured")}
    terms: dict[str, list[tuple[str, float]]] = {}
    for series, U in (doc.get("U") or {}).items():
        rows: list[tuple[str, float]] = []
        if joints.get(series) is not None:
            _upper("K_joint", joints[series], rows)
        for r in range(6):
            for c in range(6):
                rows.append((f"U[{DOF_REPORT_NAMES[r]},{WRENCH_NAMES[c]}]", U[r][c]))
        n_rep = (doc.get("n_repeats") or {}).get(series)
        if n_rep is not None:
            rows.append(("n_repeats", float(sum(n_rep))))
        terms[series] = rows
    if doc.get("K_knee") is not None:
        _upper("K_knee", doc["K_knee"], terms.setdefault("acl_cut", []))
    v = doc.get("validation") or {}
    if v.get("significant_differences") is not None:
        terms.setdefault("intact", []).append(
            ("validation_significant_differences", float(v["significant_differences"])))
    return terms


def _session(stem: str, doc: dict[str, Any], cache: dict[str, Any]) -> dict[str, Any]:
    entry = cache.get(stem, {})
    prov = doc.get("provenance") or {}
    if isinstance(entry.get("session"), dict) and entry.get("input_sha256") == prov.get("input_sha256"):
        return entry["session"]
    path = prov.get("input_file")
    if path and os.path.isfile(path):
        from recordings.catalog import catalog_recording

        return catalog_recording(path, sha256=False)
    from recordings.catalog import specimen_sha256

    session = dict(prov.get("recording_session") or {})
    return {**session, "specimen_sha256": specimen_sha256(session)}


def _check_specimens(seen: dict[str, list[tuple[str, Any, Any]]]) -> None:
    """Refuse recordings that carry one specimen id but are different specimens (another knee
    side, or other recorded specimen properties: e.g. two simulated cohorts' ``specimen_000``):
    averaged as one specimen they would make a knee that does not exist."""
    for specimen, recs in seen.items():
        sides = {side for _stem, side, _sha in recs if side is not None}
        shas = {sha for _stem, _side, sha in recs if sha is not None}
        if len(sides) > 1 or len(shas) > 1:
            what = "knee sides " + "/".join(sorted(map(str, sides))) if len(sides) > 1 else \
                "specimen properties"
            a, b = recs[0][0], next(stem for stem, side, sha in recs
                                   if (side, sha) != (recs[0][1], recs[0][2]))
            raise BadInputError(f"specimen {specimen!r}: {a} and {b} carry this id but are different "
                                f"specimens (different {what}); study them in separate result "
                                "directories, or give the specimens distinct ids")


@dataclass
class StudyTables:
    """The three tables of a study (see the module docstring) and what was skipped."""

    recordings: Any
    summary: Any
    paired: Any
    by: tuple[str, ...]
    pair: tuple[str, str]
    warnings: list[str] = field(default_factory=list)

    def statistics(self) -> Any:
        """``summary`` and ``paired`` in one table (column ``table``), for ``--csv``/``--parquet``."""
        import pandas as pd

        a = self.summary.assign(table="summary")
        b = self.paired.assign(table="paired", series=f"{self.pair[0]} - {self.pair[1]}")
        cols = ["table", *[c for c in a.columns if c not in ("table",)]]
        return pd.concat([a, b], ignore_index=True)[cols + [c for c in b.columns if c not in cols]]

    def to_dict(self) -> dict[str, Any]:
        def rows(frame: Any) -> list[dict[str, Any]]:
            return json.loads(frame.to_json(orient="records"))

        return {"by": list(self.by), "pair": list(self.pair), "warnings": list(self.warnings),
                "recordings": rows(self.recordings), "summary": rows(self.summary),
                "paired": rows(self.paired)}

    def format(self) -> str:
        """A short text report: diagonal terms, mean ± SD [95% CI]."""
        lines = [f"study: {self.recordings['stem'].nunique()} recording(s), "
                 f"{self.recordings['specimen'].nunique()} specimen(s); by {','.join(self.by)}"]
        lines += [f"warning: {w}" for w in self.warnings]

        def diag(term: str) -> bool:
            if term.startswith("U["):
                r, c = term[2:-1].split(",")
                return DOF_REPORT_NAMES.index(r) == WRENCH_NAMES.index(c)
            if term.startswith("K_"):
                i, j = term[term.index("[") + 1:-1].split(",")
                return i == j
            return True

        for title, frame, keys in (("mean across specimens", self.summary, self.by),
                                   (f"paired {self.pair[0]} - {self.pair[1]}", self.paired,
                                    tuple(k for k in self.by if k != "series"))):
            lines.append(f"== {title}")
            for _, r in frame[frame["term"].map(diag)].iterrows():
                group = " ".join(f"{k}={r[BY_KEYS[k]]}" for k in keys)
                lines.append(f"{group:30s} {r['term']:28s} n={int(r['n']):3d} {r['mean']:11.5g} ± "
                             f"{r['sd']:<10.4g} [{r['ci_low']:.5g}, {r['ci_high']:.5g}]")
        return "\n".join(lines)


def load_study(directory: str | os.PathLike[str]) -> tuple[Any, list[str]]:
    """The ``recordings`` table of a batch directory and the warnings (skipped files)."""
    import pandas as pd

    from reduction.batch import load_cache
    from reduction.identify import RESULT_FORMAT

    d = Path(directory)
    if not d.is_dir():
        raise BadInputError(f"{os.fspath(directory)} is not a directory")
    cache = load_cache(d)
    warnings: list[str] = []
    rows: list[dict[str, Any]] = []
    seen: dict[str, list[tuple[str, Any, Any]]] = {}
    for path in sorted(d.glob("*.json")):
        if path.name.startswith("."):
            continue
        stem = path.stem
        if (d / f"{stem}.error").exists():
            warnings.append(f"{stem}: skipped ({stem}.error: its last batch failed)")
            continue
        try:
            data = path.read_bytes()  # read once: parsed, and hashed against the cache
            doc = json.loads(data.decode("utf-8"))
        except (OSError, ValueError) as error:
            warnings.append(f"{path.name}: skipped (not readable JSON: {error})")
            continue
        if not isinstance(doc, dict) or doc.get("format") != RESULT_FORMAT:
            warnings.append(f"{path.name}: skipped (not an identify result)")
            continue
        written = (cache.get(stem) or {}).get("result_sha256")
        if isinstance(written, str) and written != hashlib.sha256(data).hexdigest():
            warnings.append(f"{path.name}: skipped (changed since the batch wrote it: its SHA-256 "
                            "is not the one the batch's cache records)")
            continue
        s = _session(stem, doc, cache)
        seen.setdefault(str(s.get("specimen_id")), []).append(
            (stem, s.get("knee_side"), s.get("specimen_sha256")))
        ident = {"stem": stem, "specimen": s.get("specimen_id"), "side": s.get("knee_side"),
                 "condition": s.get("condition"), "flexion_deg": s.get("flexion_deg"),
                 "method": doc.get("method")}
        for series, terms in result_terms(doc).items():
            for term, value in terms:
                rows.append({**ident, "series": series, "term": term,
                             "value": float("nan") if value is None else float(value)})
    if not rows:
        raise BadInputError(f"{os.fspath(directory)}: no identify result (*.json) to study")
    _check_specimens(seen)
    frame = pd.DataFrame(rows, columns=[*_ID_COLUMNS, "series", "term", "value"])
    frame["flexion_deg"] = frame["flexion_deg"].astype("float64")
    return frame, warnings


def describe(values: Any) -> dict[str, float]:
    """n, mean, sd (ddof 1), sem and the t-based 95% interval of the finite ``values``."""
    import numpy as np
    from scipy import stats

    x = np.asarray(values, dtype=float)
    x = x[np.isfinite(x)]
    n = int(x.size)
    mean = float(x.mean()) if n else float("nan")
    sd = float(x.std(ddof=1)) if n > 1 else float("nan")
    sem = sd / np.sqrt(n) if n > 1 else float("nan")
    half = float(stats.t.ppf(0.5 + CONFIDENCE / 2, n - 1)) * sem if n > 1 else float("nan")
    return {"n": n, "mean": mean, "sd": sd, "sem": sem, "ci_low": mean - half, "ci_high": mean + half}


def _stats(frame: Any, keys: list[str]) -> Any:
    import pandas as pd

    out = []
    for group, part in frame.groupby(keys, dropna=False, sort=True):
        group = group if isinstance(group, tuple) else (group,)
        out.append({**dict(zip(keys, group)), **describe(part["value"])})
    return pd.DataFrame(out, columns=[*keys, *STAT_COLUMNS])


def summary_table(recordings: Any, *, by: tuple[str, ...] = DEFAULT_BY) -> Any:
    """Mean, SD and 95% CI of every term per group (module docstring)."""
    cols = [BY_KEYS[k] for k in by]
    if "specimen" in by:  # statistics across the recordings of each specimen
        return _stats(recordings, [*cols, "term"])
    # across specimens: the recordings of one specimen in one group are one observation (their mean)
    per = (recordings.groupby(["specimen", *cols, "term"], dropna=False, sort=False)["value"]
           .mean().reset_index().drop(columns="specimen"))
    return _stats(per, [*cols, "term"])


def paired_table(recordings: Any, *, by: tuple[str, ...] = DEFAULT_BY,
                 pair: tuple[str, str] = DEFAULT_PAIR) -> Any:
    """Statistics of the per-specimen differences ``pair[0] - pair[1]`` of every common term."""
    cols = [BY_KEYS[k] for k in by if k != "series"]
    # by specimen: one difference per recording holding both series; else one per specimen
    unit = list(dict.fromkeys(["specimen", *cols, *(["stem"] if "specimen" in by else [])]))
    per = (recordings[recordings["series"].isin(pair)]
           .groupby([*unit, "series", "term"], dropna=False, sort=False)["value"].mean())
    wide = per.unstack("series")
    for s in pair:
        if s not in wide.columns:
            wide[s] = float("nan")
    diff = (wide[pair[0]] - wide[pair[1]]).dropna().rename("value").reset_index()
    table = _stats(diff, [*cols, "term"])
    table.insert(len(cols), "series_a", pair[0])
    table.insert(len(cols) + 1, "series_b", pair[1])
    return table


def study_tables(directory: str | os.PathLike[str], *, by: tuple[str, ...] = DEFAULT_BY,
                 pair: tuple[str, str] | None = None) -> StudyTables:
    """The study of a batch result directory (``kneerig study``).

    ``pair``: the two series of the paired table; a series that no result holds is refused
    (one line). None: :data:`DEFAULT_PAIR`, with a warning instead when a series is absent.
    """
    given = pair is not None
    by, pair = parse_by(by), parse_pair(pair if given else DEFAULT_PAIR)
    recordings, warnings = load_study(directory)
    found = sorted(set(recordings["series"].dropna()))
    missing = [s for s in pair if s not in found]
    if missing and not given:
        warnings.append(f"no paired table: no result of series {', '.join(missing)}")
    elif missing:
        raise BadInputError(f"--pair {','.join(pair)}: no result of series {', '.join(missing)} "
                            f"in {os.fspath(directory)} (its series: {', '.join(found)})")
    return StudyTables(recordings=recordings, summary=summary_table(recordings, by=by),
                       paired=paired_table(recordings, by=by, pair=pair), by=by, pair=pair,
                       warnings=warnings)


__all__ = ["BY_KEYS", "CONFIDENCE", "StudyTables", "describe", "load_study", "paired_table",
           "parse_by", "parse_pair", "result_terms", "study_tables", "summary_table"]
