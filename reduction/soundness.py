"""Use only sound data: drop repeats whose baseline or read window touches an unsound span.

Unsound spans (found in one extra streaming pass over the recording, bounded memory):

* ``gap``: a jump in a sample topic's block ``sequence`` (blocks lost), from the end of the last
  block before it to the start of the first block after it;
* ``saturated``: a run of >= ``min_run`` samples of one channel at an ADC rail
  (:func:`acquisition.check.adc_rails`: the calibration's ``adc`` entries, else the rig's
  hardware ADC ranges);
* ``non_finite``: NaN/Inf samples.

:func:`exclude_unsound` marks every usable :class:`~reduction.measure.Segment` whose baseline or
read window overlaps such a span as unusable (its note names the span), re-measures the affected
series from the remaining repeats, and names every span in the warnings. If that leaves a load of
the ACL-cut series (the one K is identified from) without a usable repeat, it raises
:class:`~kneerig.errors.SingularDataError` with a one-line message naming the spans, instead of
letting a quietly wrong K through.

Arrays: block ``volts`` ``(n_samples, 6)``; masks the same shape. Spans are int ns since the
epoch; messages give seconds from the session start.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from acquisition import recording_format as rf
from acquisition.check import DEFAULT_MIN_RUN, RunTracker, adc_rails
from kneerig.conventions import NS_PER_S
from kneerig.errors import SingularDataError

from reduction.measure import LOAD_NAMES, Measurement, MeasureOptions, _measure_series
from reduction.source import ScanStatus, iter_recording


@dataclass(frozen=True, slots=True)
class UnsoundSpan:
    """One unsound interval ``[t_start_ns, t_end_ns)`` of one topic/channel."""

    kind: str  # gap | saturated | non_finite
    topic: str
    channel: str
    t_start_ns: int
    t_end_ns: int
    n: int  # samples (saturated, non_finite) or blocks (gap)

    def describe(self, start_ns: int) -> str:
        a = (self.t_start_ns - start_ns) / NS_PER_S
        b = (self.t_end_ns - start_ns) / NS_PER_S
        what = {"gap": f"{self.n} block(s) missing",
                "saturated": f"{self.channel} at an ADC rail for {self.n} samples",
                "non_finite": f"{self.channel} NaN/Inf for {self.n} samples"}[self.kind]
        return f"{self.kind} on {self.topic} at t={a:.3f}..{b:.3f} s ({what})"


def find_unsound_spans(path: str | Path, *, validate_crcs: bool = False,
                       min_run: int = DEFAULT_MIN_RUN) -> list[UnsoundSpan]:
    """One streaming pass: the gaps, saturated runs and NaN/Inf runs of both sample topics."""
    status = ScanStatus()
    spans: list[UnsoundSpan] = []
    rails = adc_rails(None)
    trackers: dict[str, tuple[RunTracker, RunTracker]] = {}
    last: dict[str, tuple[int, int]] = {}
    period: dict[str, int] = {}

    def names(topic: str) -> list[str]:
        text = status.channels.get(topic, {}).get(rf.CHANNEL_NAMES_KEY, "")
        return [x.strip() for x in text.split(",")] if text else []

    def runs(topic: str, kind: str, found: list[tuple[int, int, int, int]]) -> None:
        labels = names(topic)
        for c, a, b, n in found:
            if kind == "saturated" and n < min_run:
                continue
            label = labels[c] if c < len(labels) else f"column {c + 1}"
            spans.append(UnsoundSpan(kind, topic, label, a, b + period[topic], n))

    for item in iter_recording(path, status, validate_crcs=validate_crcs):
        if item[0] == "metadata" and item[1] == rf.METADATA_CALIBRATION:
            rails = adc_rails(item[2] if isinstance(item[2], dict) else None)
        if item[0] != "block":
            continue
        _, topic, block = item
        t0, per, n = block.t0_ns, block.period_ns, block.n_samples
        period[topic] = per
        if topic in last:
            seq0, end0 = last[topic]
            if block.sequence > seq0 + 1:
                spans.append(UnsoundSpan("gap", topic, "", end0, t0, block.sequence - seq0 - 1))
        last[topic] = (block.sequence, t0 + n * per)
        if topic not in trackers:
            trackers[topic] = (RunTracker(block.n_channels), RunTracker(block.n_channels))
        sat, bad = trackers[topic]
        finite = np.isfinite(block.volts)
        times = block.times_ns()
        runs(topic, "saturated", sat.feed(rails[topic].mask(block.volts) & finite, times, per))
        runs(topic, "non_finite", bad.feed(~finite, times, per))
    for topic, (sat, bad) in trackers.items():
        runs(topic, "saturated", sat.close())
        runs(topic, "non_finite", bad.close())
    return spans


def exclude_unsound(path: str | Path, measurement: Measurement, *, options: MeasureOptions,
                    validate_crcs: bool = False, min_run: int = DEFAULT_MIN_RUN) -> list[UnsoundSpan]:
    """Drop the repeats that touch unsound spans and re-measure; see the module docstring.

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
    spans = find_unsound_spans(path, validate_crcs=validate_crcs, min_run=min_run)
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


__all__ = ["UnsoundSpan", "find_unsound_spans", "exclude_unsound"]
