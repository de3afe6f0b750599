"""Checkpoints: ``RUN/ckpt-<step>/`` folders written atomically, the ``latest`` pointer, pruning, loading.

A checkpoint folder holds::

    model.safetensors   the model's state dict (float32 tensors as trained, no pickle)
    state.pt            torch.save of plain containers and tensors only, loaded with weights_only=True:
                        {"format", "step", "stage", "config" (to_dict), "optimizer", "scheduler",
                         "rng" (one entry per rank), "loader" (MixDataset.state_dict()), "world_size",
                         "global_batch", "bad_streak", "run" (the run identity, see gwmodel.train.run)}

It is written into ``RUN/.ckpt-<step>.tmp-<pid>/`` (every file fsynced) and renamed onto ``ckpt-<step>/`` in one
step, and only then does ``latest`` (written atomically) name it: a process killed at any moment leaves the
previous checkpoint and ``latest`` untouched, plus a temporary folder that the next start removes.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
from pathlib import Path

import torch

from gwdata.atomic import write_bytes_atomic
from gwdata.errors import GwdataError

STATE_FORMAT = "gwmodel.train.state/1"
MODEL_FILE = "model.safetensors"
STATE_FILE = "state.pt"
LATEST = "latest"
_CKPT = re.compile(r"^ckpt-(\d+)$")
_TMP = re.compile(r"^\.ckpt-\d+\.(tmp|old)-\d+$")


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):
        _fsync_file(path)


def model_state(model: torch.nn.Module) -> dict:
    """The unwrapped model's state dict as contiguous CPU tensors (safetensors needs both)."""
    model = getattr(model, "module", model)
    return {k: v.detach().to("cpu").contiguous() for k, v in model.state_dict().items()}


def write_checkpoint(run_dir, step: int, model_tensors: dict, state: dict, keep_last: int = 3) -> Path:
    """Write ``ckpt-<step>/`` atomically, point ``latest`` at it and keep the ``keep_last`` newest.

    Args:
        run_dir: the run folder.
        step: completed optimiser steps (the folder's number).
        model_tensors: name -> tensor (see :func:`model_state`).
        state: the state.pt dict (plain containers, numbers, strings and tensors only).
    Returns the checkpoint folder.
    """
    from safetensors.torch import save_file

    run_dir = Path(run_dir)
    final = run_dir / f"ckpt-{int(step)}"
    tmp = run_dir / f".ckpt-{int(step)}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    save_file(model_tensors, str(tmp / MODEL_FILE), metadata={"format": "gwmodel", "step": str(int(step))})
    torch.save(state, tmp / STATE_FILE)
    for name in (MODEL_FILE, STATE_FILE):
        _fsync_file(tmp / name)
    _fsync_dir(tmp)
    if final.exists():  # the same step reached again (a resume from an older checkpoint): replace it whole
        old = run_dir / f".ckpt-{int(step)}.old-{os.getpid()}"
        os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, final)
    _fsync_dir(run_dir)
    write_bytes_atomic(run_dir / LATEST, f"{final.name}\n".encode())
    prune(run_dir, keep_last, protect=final.name)
    return final


def checkpoints(run_dir) -> list:
    """Complete checkpoint folders of a run, oldest first, as (step, path)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        return []
    found = []
    for p in run_dir.iterdir():
        m = _CKPT.match(p.name)
        if m and p.is_dir() and (p / MODEL_FILE).is_file() and (p / STATE_FILE).is_file():
            found.append((int(m.group(1)), p))
    return sorted(found)


def prune(run_dir, keep_last: int, protect=None) -> None:
    """Delete all but the ``keep_last`` newest checkpoints (never the one named ``protect``)."""
    found = checkpoints(run_dir)
    for _, p in found[:max(0, len(found) - int(keep_last))]:
        if p.name != protect:
            shutil.rmtree(p, ignore_errors=True)


def remove_stale_temps(run_dir) -> list:
    """Remove temporary checkpoint folders left by killed writers; returns their names."""
    run_dir = Path(run_dir)
    gone = []
    if run_dir.is_dir():
        for p in run_dir.iterdir():
            if _TMP.match(p.name) and p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
                gone.append(p.name)
    return gone


def resolve_checkpoint(path) -> Path:
    """A checkpoint folder from a checkpoint folder or a run folder (its ``latest``); GwdataError otherwise."""
    p = Path(path)
    if (p / LATEST).is_file():
        name = (p / LATEST).read_text().strip()
        ck = p / name
        if not _CKPT.match(name) or not (ck / MODEL_FILE).is_file() or not (ck / STATE_FILE).is_file():
            raise GwdataError(f"'latest' names {name!r}, which is not a complete checkpoint folder", p / LATEST)
        return ck
    if (p / MODEL_FILE).is_file() and (p / STATE_FILE).is_file():
        return p
    if p.is_dir() and checkpoints(p):
        raise GwdataError("run folder has checkpoints but no 'latest' file; pass a ckpt-<step> folder", p)
    raise GwdataError(f"not a checkpoint folder ({MODEL_FILE} + {STATE_FILE}) or a run folder with 'latest'", p)


def load_state(ckpt) -> dict:
    """state.pt of a checkpoint folder, loaded with ``weights_only=True`` onto the CPU."""
    p = Path(ckpt) / STATE_FILE
    try:
        state = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - a truncated or foreign file is the user's input
        raise GwdataError(f"checkpoint state cannot be loaded ({type(e).__name__}: {str(e).splitlines()[0]})",
                          p) from None
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        raise GwdataError(f"not a {STATE_FORMAT} checkpoint state", p)
    return state


def load_tensors(ckpt) -> dict:
    """model.safetensors of a checkpoint folder as name -> CPU tensor."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    p = Path(ckpt) / MODEL_FILE
    try:
        return load_file(str(p), device="cpu")
    except (SafetensorError, OSError, ValueError) as e:
        raise GwdataError(f"checkpoint weights cannot be loaded ({e})", p) from None


def load_model_from(path, device="cpu"):
    """(model, cfg) of a checkpoint folder or run folder (``latest``): the model built from the checkpoint's
    config with its weights loaded strictly, in eval mode on ``device`` (used by ``gwdata evaluate``)."""
    import gwmodel
    from gwmodel.config import from_dict

    ck = resolve_checkpoint(path)
    state = load_state(ck)
    try:
        cfg = from_dict(state["config"])
    except ValueError as e:
        raise GwdataError(f"checkpoint config is invalid: {e}", ck / STATE_FILE) from None
    model = gwmodel.build_model(cfg)
    tensors = load_tensors(ck)
    try:
        model.load_state_dict(tensors, strict=True)
    except RuntimeError as e:
        raise GwdataError(f"checkpoint weights do not fit its config: {str(e).splitlines()[0]}",
                          ck / MODEL_FILE) from None
    return model.to(device).eval(), cfg
