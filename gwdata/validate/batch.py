"""Helpers of the per-clip checks vectorised over many clips: grouping by layout, stacking, masked reductions,
recording."""

from __future__ import annotations

import numpy as np

from .findings import FAIL, PASS, status_of


def layout_of(meta: dict) -> tuple:
    """(n_obs, n_fut, step_s, image_hw) of a clip: clips of one layout stack into one array per field."""
    return meta["n_obs"], meta["n_fut"], float(meta["step_s"]), tuple(meta["image_hw"])


def by_layout(clips: list) -> list:
    """The clips grouped by :func:`layout_of`, each group in the given order."""
    groups = {}
    for c in clips:
        groups.setdefault(layout_of(c["meta"]), []).append(c)
    return list(groups.values())


def stacked(clips: list, name: str, dtype=None) -> np.ndarray:
    """(C, ...) array of field ``name`` of each clip."""
    return np.stack([c[name] for c in clips]).astype(dtype, copy=False) if dtype else np.stack([c[name] for c in clips])


def masked_max(x, mask, empty: float = -np.inf) -> np.ndarray:
    """Max over the last axis of ``x`` where ``mask`` holds, per row; ``empty`` for rows without any."""
    out = np.where(mask, x, -np.inf).max(axis=-1, initial=-np.inf)
    return np.where(np.asarray(mask).any(axis=-1), out, empty)


def add_max_pairs(check, keys, rows, first, first_max, second, second_max, near, reason):
    """Record each clip of ``rows``: ``first`` (C,) judged against its maximum (warning near it), failing too when
    ``second`` exceeds ``second_max``; ``reason(row)`` words it (formatted only for warnings and failures)."""
    for r in rows:
        value = float(first[r])
        st = status_of(value, first_max, "max", near)
        if second[r] > second_max:
            st = FAIL
        check.add(keys[r], st, value, reason(r) if st != PASS else "")
