"""Bounded accumulators of check outcomes: what every check module reports into, and what workers merge.

A :class:`Check` counts items (clips, transitions, frames, shards, scenes) that passed, warned or failed, keeps
the worst figure with its item, a fixed-size deterministic sample of figures (for the median and the margin on
clean data) and at most :data:`MAX_OFFENDERS` offending items with a one-line reason each. Memory per check is
constant, so a dataset of any size validates in bounded memory.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field

import numpy as np

MAX_OFFENDERS = 50
SAMPLE_SIZE = 512

PASS, WARN, FAIL, SKIP = "pass", "warn", "fail", "skip"
LEVELS = ("integrity", "schema", "values", "geometry")


@dataclass
class Check:
    """Outcome of one check over one source.

    ``sense`` says how ``figure`` compares with ``threshold``: ``"max"`` (the figure must stay at or below it),
    ``"min"`` (at or above it) or ``None`` (pass/fail only).
    """
    name: str
    level: str
    what: str
    figure: str = ""
    threshold: float = None
    sense: str = None
    counts: dict = field(default_factory=lambda: {PASS: 0, WARN: 0, FAIL: 0, SKIP: 0})
    worst: float = None
    worst_item: str = None
    sample: list = field(default_factory=list)   # (hash, value): the SAMPLE_SIZE smallest hashes are kept
    offenders: list = field(default_factory=list)  # (item, reason), fails first
    notes: list = field(default_factory=list)

    def _worse(self, a, b) -> bool:
        return (a > b) if self.sense == "max" else (a < b)

    def add(self, item: str, status: str, value=None, reason: str = ""):
        """Record one item. ``value`` is its figure (None when not measurable); ``reason`` why it warned/failed."""
        self.counts[status] += 1
        if value is not None and math.isfinite(float(value)) and self.sense:
            v = float(value)
            if self.worst is None or self._worse(v, self.worst):
                self.worst, self.worst_item = v, item
            h = zlib.crc32(item.encode())
            self._keep(h, v)
        if status in (WARN, FAIL):
            self._offend(item, status, reason)

    def _keep(self, h, v):
        self.sample.append((h, v))
        if len(self.sample) > 2 * SAMPLE_SIZE:
            self.sample.sort()
            del self.sample[SAMPLE_SIZE:]

    def _offend(self, item, status, reason):
        entry = (status, item, reason)
        if len(self.offenders) < MAX_OFFENDERS:
            self.offenders.append(entry)
        elif status == FAIL:  # fails displace warnings once the list is full
            for k in range(len(self.offenders) - 1, -1, -1):
                if self.offenders[k][0] == WARN:
                    self.offenders[k] = entry
                    break

    def note(self, text: str):
        if text not in self.notes and len(self.notes) < 10:
            self.notes.append(text)

    def merge(self, other: "Check"):
        for k, v in other.counts.items():
            self.counts[k] += v
        if other.worst is not None and (self.worst is None or self._worse(other.worst, self.worst)):
            self.worst, self.worst_item = other.worst, other.worst_item
        for h, v in other.sample:
            self._keep(h, v)
        for st, item, reason in other.offenders:
            self._offend(item, st, reason)
        for n in other.notes:
            self.note(n)

    # ------------------------------------------------------------------ verdict and figures
    @property
    def status(self) -> str:
        if self.counts[FAIL]:
            return FAIL
        if self.counts[WARN]:
            return WARN
        if self.counts[PASS]:
            return PASS
        return SKIP

    def values(self) -> np.ndarray:
        s = sorted(self.sample)[:SAMPLE_SIZE]
        return np.array([v for _, v in s], dtype=np.float64)

    def margin(self):
        """How far the worst figure stays from the threshold: threshold / worst for a maximum, worst /
        threshold for a minimum (> 1 passes; 2.0 = a factor of two to spare). None when not measurable."""
        if self.worst is None or self.threshold is None or not self.sense:
            return None
        w, t = abs(self.worst), abs(self.threshold)
        if self.sense == "max":
            return math.inf if w == 0 else t / w
        return math.inf if t == 0 else w / t

    def to_dict(self) -> dict:
        vals = self.values()
        return {
            "level": self.level, "what": self.what, "status": self.status, "counts": dict(self.counts),
            "figure": self.figure or None, "threshold": _num(self.threshold), "sense": self.sense,
            "worst": _num(self.worst), "worst_item": self.worst_item,
            "median": _num(float(np.median(vals))) if vals.size else None, "margin": _num(self.margin()),
            "offending": [{"status": s, "item": i, "reason": r} for s, i, r in self.offenders],
            "n_offending": self.counts[FAIL] + self.counts[WARN], "notes": list(self.notes),
        }


def _num(x):
    """A JSON-safe number: NaN -> None, infinities -> "inf" / "-inf"."""
    if x is None:
        return None
    x = float(x)
    if math.isnan(x):
        return None
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return x


def status_of(value, threshold, sense, near: float):
    """PASS, WARN (within ``near`` x the threshold: e.g. above 0.8 x a maximum) or FAIL for one figure."""
    if value is None or not math.isfinite(value):
        return FAIL
    if sense == "max":
        if value > threshold:
            return FAIL
        return WARN if value > near * threshold else PASS
    if value < threshold:
        return FAIL
    return WARN if value < threshold / near else PASS


class Histogram:
    """A fixed-bin histogram (bins given once), mergeable across workers."""

    def __init__(self, edges):
        self.edges = np.asarray(edges, dtype=np.float64)
        self.counts = np.zeros(len(self.edges) - 1, dtype=np.int64)

    def add(self, values):
        v = np.asarray(values, dtype=np.float64).reshape(-1)
        if v.size:  # searchsorted + bincount: np.histogram would sort every value for uneven bins
            k = np.clip(np.searchsorted(self.edges, v, side="right") - 1, 0, len(self.counts) - 1)
            self.counts += np.bincount(k, minlength=len(self.counts))

    def merge(self, other: "Histogram"):
        self.counts += other.counts

    def to_dict(self) -> dict:
        return {"edges": self.edges.tolist(), "counts": self.counts.tolist()}
