"""Use only sound data: drop repeats whose baseline or read window touches an unsound span.

Unsound spans are recorded during the one streaming pass of :func:`reduction.measure.scan_recording`
(``Measurement.unsound_spans``, by :class:`acquisition.check.UnsoundTracker`, the rules of
``kneerig check``):

* ``gap``: a jump in a sample topic's block ``sequence`` (blocks lost), from the end of the last
  block before it to the start of the first block after it;
* ``saturated``: a run of >= ``min_run`` samples of one channel at an ADC rail
  (:func:`acquisition.check.adc_rails`: the calibration's ``adc`` entries, else the rig's
  hardware ADC ranges);
* ``non_finite``: NaN/Inf samples.

:func:`exclude_unsound` marks every usable :class:`~reduction.measure.Segment` whose baseline or
read window overlaps such a span as unusable (its note names the span), re-measures the affected
series from the remaining repeats (from the per-window data the scan kept; the file is not read
again), and names every span in the warnings. If that leaves a load of the ACL-cut series (the one
K is identified from) without a usable repeat, it raises
:class:`~kneerig.errors.SingularDataError` with a one-line message naming the spans, instead of
letting a quietly wrong K through.

Spans are int ns since the epoch; messages give seconds from the session start.
"""

from __future__ import annotations

import numpy as np

from acquisition.check import UnsoundSpan
from kneerig.conventions import NS_PER_S
from kneerig.errors import SingularDataError

from reduction.measure import LOAD_NAMES, Measurement, MeasureOptions, _measure_series


def exclude_unsound(measurement: Measurement, *, options: MeasureOptions) -> list[UnsoundSpan]:
    """Drop the repeats that touch ``measurement.unsound_spans`` and re-measure; see the module docstring.

    ``measurement`` is updated in place (segments' ``usable``/``note``, ``series``, ``warnings``).

    Returns
    -------
    list of UnsoundSpan
        Every span found (also named in ``measurement.warnings``).

    Raises
    ------
    SingularDataError
        A load of the ACL-cut series had usable repeats and has none left.
    """
    spans = measurement.unsound_spans
    if not spans:
        return spans
    session = measurement.session or {}
    try:
        start_ns = int(session["start_ns"])
    except (KeyError, TypeError, ValueError):
        start_ns = int(measurement.history_t_s[0] * NS_PER_S) if measurement.history_t_s.size else 0
    shown = spans[:20]
    measurement.warnings.extend(f"unsound data excluded: {s.describe(start_ns)}" for s in shown)
    if len(spans) > len(shown):
        measurement.warnings.append(f"unsound data excluded: ... and {len(spans) - len(shown)} more spans")
    before = {name: s.n_repeats.copy() for name, s in measurement.series.items()}
    touched: set[str] = set()
    why: dict[tuple[str, int], list[str]] = {}
    for seg in measurement.segments:
        for label, (a_s, b_s) in (("baseline", seg.baseline_s), ("read window", seg.window_s)):
            a, b = int(round(a_s * NS_PER_S)), int(round(b_s * NS_PER_S))
            hit = next((s for s in spans if s.t_start_ns < b and s.t_end_ns > a), None)
            if hit is not None and not seg.usable:  # already dropped (e.g. incomplete): say why
                measurement.warnings.append(
                    f"{seg.series} {LOAD_NAMES[seg.load_index]} repeat {seg.repeat}: {label} "
                    f"overlaps {hit.describe(start_ns)} (dropped: {seg.note or 'unusable'})")
                break
            if hit is not None:
                seg.usable = False
                seg.note = f"{label} overlaps {hit.describe(start_ns)}; repeat dropped"
                measurement.warnings.append(
                    f"{seg.series} {LOAD_NAMES[seg.load_index]} repeat {seg.repeat}: {seg.note}")
                why.setdefault((seg.series, seg.load_index), []).append(
                    f"repeat {seg.repeat}: {label} overlaps {hit.describe(start_ns)}")
                touched.add(seg.series)
                break
    for name in touched:
        segs = [s for s in measurement.segments if s.series == name and s.usable]
        if segs:
            measurement.series[name] = _measure_series(name, segs, measurement.calibration, options,
                                                       measurement.warnings)
        else:
            measurement.series.pop(name, None)
    cut_before = before.get("acl_cut")
    if cut_before is not None:
        now = measurement.series.get("acl_cut")
        n_now = now.n_repeats if now is not None else np.zeros(6, dtype=int)
        lost = [j for j in range(6) if cut_before[j] > 0 and n_now[j] == 0]
        if lost:
            parts = "; ".join(f"{LOAD_NAMES[j]} " + ", ".join(why.get(("acl_cut", j), ["unusable"]))
                              for j in lost)
            raise SingularDataError(
                f"series acl_cut: every repeat of load(s) {', '.join(LOAD_NAMES[j] for j in lost)} "
                f"touches unsound data ({parts}); K cannot be identified soundly")
    return spans


__all__ = ["UnsoundSpan", "exclude_unsound"]
