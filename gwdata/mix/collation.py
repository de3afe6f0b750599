"""Collation: a list of decoded clips -> one dict of batched torch tensors (torch is imported on call)."""

from __future__ import annotations

import numpy as np

from .. import clip as clipfmt


def _batch_tensor(arrays):
    """Stack numpy arrays into one torch tensor; inside a DataLoader worker, straight into shared memory (so
    handing the batch to the main process needs no further copy)."""
    import torch
    from torch.utils.data import get_worker_info

    first = arrays[0]
    shape = (len(arrays),) + first.shape
    if get_worker_info() is not None:
        try:
            proto = torch.from_numpy(np.ascontiguousarray(first).reshape(-1)[:0])
            storage = proto._typed_storage()._new_shared(int(np.prod(shape)))
            out = proto.new(storage).resize_(shape)
            np.stack(arrays, out=out.numpy())
            return out
        except (AttributeError, RuntimeError, TypeError):  # private torch API moved: fall back to a copy
            pass
    return torch.from_numpy(np.stack(arrays))


def collate(clips):
    """List of clip dicts -> one dict of batched torch tensors.

    Arrays are stacked along a new first axis (dtypes kept); ``meta`` becomes a list of dicts, and so does
    ``map`` (each clip's packed drivable area as numpy arrays, or None); ``agents``
    becomes {"boxes": (B, 9, Nmax, 7), "valid": (B, 9, Nmax) with False padding, "track_ids"/"categories": lists of lists}.
    """
    import torch

    clips = list(clips)
    if not clips:
        raise ValueError("cannot collate an empty batch")
    out = {"meta": [c["meta"] for c in clips]}
    if "map" in clips[0]:  # variable-size polygons: one packed dict (or None: no map) per clip
        out["map"] = [c.get("map") for c in clips]
    for k in clipfmt.CLIP_KEYS:
        if k in ("meta", "agents", "map") or k not in clips[0]:
            continue
        arrays = [np.asarray(c[k]) for c in clips]
        shapes = {a.shape for a in arrays}
        if len(shapes) > 1:
            raise ValueError(f"cannot collate {k!r}: shapes differ {sorted(shapes)}")
        out[k] = _batch_tensor(arrays)
    if "agents" in clips[0]:
        ag = [c["agents"] for c in clips]
        n = max((a["boxes"].shape[1] for a in ag), default=0)
        T = ag[0]["boxes"].shape[0]
        boxes = np.zeros((len(ag), T, n, 7), np.float32)
        valid = np.zeros((len(ag), T, n), bool)
        for i, a in enumerate(ag):
            m = a["boxes"].shape[1]
            boxes[i, :, :m] = a["boxes"]
            valid[i, :, :m] = a["valid"]
        out["agents"] = {"boxes": torch.from_numpy(boxes), "valid": torch.from_numpy(valid),  # small
                         "track_ids": [[str(t) for t in a["track_ids"]] for a in ag],
                         "categories": [[str(t) for t in a.get("categories", ())] for a in ag]}
    return out
