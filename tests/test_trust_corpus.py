"""The user-mistakes and damage corpus, one test per entry (see ``bench/trust_corpus.py``).

Each entry runs in this process (``kneerig.testing.run``, no display, a deadline), or in real
processes of the console script where it is about signals or two commands at once, on a private
copy of the
reference recording and is judged by :func:`trust_corpus.judge`: the exit code and
the one stderr line, every input's SHA-256 unchanged, every pre-existing output unchanged unless
the command succeeded with ``--force``, no temporary file left behind, and for damaged
recordings a K equal to ``identify`` on ``recover``'s output (or a refusal).
"""

from __future__ import annotations

import pytest

from bench.trust_corpus import CORPUS, run_entry


@pytest.mark.parametrize("entry", CORPUS, ids=[e.name for e in CORPUS])
def test_corpus_entry(entry, tmp_path):
    case, res, verdict = run_entry(entry, tmp_path / "ws")
    assert verdict.ok, (f"{entry.name}: exit {res.code}, line {verdict.line!r}\n  "
                        + "\n  ".join(verdict.problems))
