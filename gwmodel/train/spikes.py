"""The loss-spike rule the demo's and the learning benchmark's runs are held to.

From the first step after warm-up, no step's total loss exceeds ``factor`` (5) x the median of the (up to
``window`` = 20) logged steps before it. Skipped steps (non-finite loss) are reported separately by the trainer and
do not enter the medians.
"""

from __future__ import annotations

import json
import statistics
from pathlib import Path
from typing import List, Tuple


def spikes(records: List[dict], warmup: int, factor: float = 5.0, window: int = 20,
           key: str = "loss") -> List[Tuple[int, float, float]]:
    """(step, loss, median of the steps before) for every step after ``warmup`` that breaks the rule.

    ``records``: metrics.jsonl rows (``step``, ``key``), in step order; rows without a finite value are ignored.
    """
    seen: List[float] = []
    bad = []
    for r in records:
        v = r.get(key)
        if not isinstance(v, (int, float)):
            continue
        if int(r["step"]) > warmup and seen:
            med = statistics.median(seen[-window:])
            if v > factor * med:
                bad.append((int(r["step"]), float(v), float(med)))
        seen.append(float(v))
    return bad


def run_spikes(run: Path, warmup: int, **kw) -> List[Tuple[int, float, float]]:
    """:func:`spikes` over a run folder's metrics.jsonl."""
    rows = [json.loads(x) for x in (Path(run) / "metrics.jsonl").read_text().splitlines() if x.strip()]
    return spikes(rows, warmup, **kw)
