"""Use only sound data: decide which repeats count before anything is measured.

Unsound spans are recorded during the one streaming pass of :func:`reduction.measure.measure_recording`
(``Measurement.unsound_spans``, by :class:`recordings.check.UnsoundTracker`, the rules of
``kneerig check``, plus the damage the record walker skipped):

* ``gap``: a jump in a sample topic's block ``sequence`` (blocks lost), from the end of the last
  block before it to the start of the first block after it;
* ``saturated``: a run of >= ``min_run`` samples of one channel at an ADC rail
  (:func:`recordings.check.adc_rails`: the calibration's ``adc`` entries, else the rig's
  hardware ADC ranges);
* ``non_finite``: NaN/Inf samples;
* ``damaged``: a chunk skipped because it failed its CRC, did not decompress or did not parse,
  or garbage (from the end of the last block read before it to the start of the first after it,
  widened to the chunk header's time range).

:func:`select_sound` (called by ``measure_recording`` once, before the series are measured) returns
the repeats whose baseline or read window overlaps such a span, with the reason; the scan marks
them unusable, measures each series once from the rest, and names every span once in the
warnings. :func:`exclude_unsound` mutates nothing: it raises
:class:`~kneerig.errors.SingularDataError` with a one-line message naming the spans when they
left a load of the ACL-cut series (the one K is identified from) without a usable repeat,
instead of letting a quietly wrong K through.

Spans are int ns since the epoch; messages give seconds from the session start.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from recordings.check import UnsoundSpan
from kneerig.conventions import NS_PER_S, WRENCH_NAMES
from kneerig.errors import SingularDataError

MAX_SPANS_NAMED = 20


@dataclass(frozen=True, slots=True)
class Exclusion:
    """One repeat that touches an unsound span: ``segment`` (a measure.Segment), why."""

    segment: Any
    label: str  # "baseline" or "read window"
    span: UnsoundSpan
    already_unusable: bool  # dropped for another reason before (its note says which)

    def reason(self, start_ns: int) -> str:
        return f"{self.label} overlaps {self.span.describe(start_ns)}"


def select_sound(segments: list[Any], spans: list[UnsoundSpan], start_ns: int
                 ) -> tuple[list[Exclusion], list[str]]:
    """The repeats to exclude and the warnings naming the spans (each once).

    Parameters
    ----------
    segments
        ``reduction.measure.Segment`` objects (only read).
    spans
        Unsound spans, int ns since the epoch.
    start_ns
        Session start, for the messages.

    Returns
    -------
    (list of Exclusion, list of str)
        The first overlap of each touched segment (baseline checked first), and the warnings
        "unsound data excluded: ..." (at most :data:`MAX_SPANS_NAMED` spans, then a count).
        The scan names each excluded repeat once, in its note.
    """
    if not spans:
        return [], []
    unique: list[UnsoundSpan] = list(dict.fromkeys(spans))
    shown = unique[:MAX_SPANS_NAMED]
    warnings = [f"unsound data excluded: {s.describe(start_ns)}" for s in shown]
    if len(unique) > len(shown):
        warnings.append(f"unsound data excluded: ... and {len(unique) - len(shown)} more spans")
    out: list[Exclusion] = []
    for seg in segments:
        for label, (a_s, b_s) in (("baseline", seg.baseline_s), ("read window", seg.window_s)):
            a, b = int(round(a_s * NS_PER_S)), int(round(b_s * NS_PER_S))
            hit = next((s for s in unique if s.t_start_ns < b and s.t_end_ns > a), None)
            if hit is None:
                continue
            out.append(Exclusion(seg, label, hit, already_unusable=not seg.usable))
            break
    return out, warnings


def exclude_unsound(measurement: Any, *, options: Any = None
                    ) -> list[UnsoundSpan]:
    """Refuse a K that unsound data left without a usable repeat; see the module docstring.

    The repeats were already excluded by the scan (:func:`select_sound`); nothing is mutated
    and nothing is re-measured here. ``options`` is accepted for compatibility.

    Returns
    -------
    list of UnsoundSpan
        Every span found (named in ``measurement.warnings``).

    Raises
    ------
    SingularDataError
        A load of the ACL-cut series had repeats and unsound data left none of them usable.
    """
    del options
    spans = measurement.unsound_spans
    start_ns = measurement.session_start_ns()
    cut = measurement.series.get("acl_cut")
    why: dict[int, list[str]] = {}
    for ex in measurement.exclusions:
        seg = ex.segment
        if seg.series == "acl_cut" and not ex.already_unusable:
            why.setdefault(seg.load_index, []).append(f"repeat {seg.repeat + 1}: {ex.reason(start_ns)}")
    lost = [j for j in sorted(why) if cut is None or cut.n_repeats[j] == 0]
    if lost:
        parts = "; ".join(f"{WRENCH_NAMES[j]} " + ", ".join(why[j]) for j in lost)
        raise SingularDataError(
            f"series acl_cut: every repeat of load(s) {', '.join(WRENCH_NAMES[j] for j in lost)} "
            f"touches unsound data ({parts}); K cannot be identified soundly")
    return spans


__all__ = ["UnsoundSpan", "Exclusion", "select_sound", "exclude_unsound", "MAX_SPANS_NAMED"]
