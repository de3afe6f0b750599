"""torch.distributed for the trainer: process group from torchrun's environment, small collectives, RNG states.

Under ``torchrun`` (``WORLD_SIZE`` > 1 in the environment) the group is made with nccl when CUDA is available
(one GPU per local rank) and gloo otherwise. A plain process is rank 0 of 1 and every collective is a no-op.
"""

from __future__ import annotations

import os
import random
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist


@dataclass
class DistInfo:
    rank: int
    world_size: int
    local_rank: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def init_distributed() -> DistInfo:
    """Join torchrun's process group (if any) and pick this rank's device."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    cuda = torch.cuda.is_available()
    device = torch.device("cuda", local) if cuda else torch.device("cpu")
    if cuda:
        torch.cuda.set_device(device)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if cuda else "gloo")
    rank = dist.get_rank() if dist.is_initialized() else 0
    world = dist.get_world_size() if dist.is_initialized() else 1
    return DistInfo(rank, world, local, device)


def shutdown() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


def barrier(info: DistInfo) -> None:
    if info.distributed:
        dist.barrier()


def all_max(info: DistInfo, values) -> list:
    """Element-wise maximum over ranks of a few numbers (flags: bad step, stop requested)."""
    t = torch.tensor([float(v) for v in values], dtype=torch.float64, device=_coll_device(info))
    if info.distributed:
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return t.tolist()


def all_sum(info: DistInfo, values) -> list:
    """Element-wise sum over ranks of a few numbers (the step's clip counts after loading)."""
    t = torch.tensor([float(v) for v in values], dtype=torch.float64, device=_coll_device(info))
    if info.distributed:
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return t.tolist()


def all_mean(info: DistInfo, values) -> list:
    """Element-wise mean over ranks of a few numbers (logged losses and errors; NaN where any rank had NaN)."""
    t = torch.tensor([float(v) for v in values], dtype=torch.float64, device=_coll_device(info))
    if info.distributed:
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
        t /= info.world_size
    return t.tolist()


def gather_objects(info: DistInfo, obj) -> list:
    """Every rank's ``obj`` (picklable), in rank order, on every rank."""
    if not info.distributed:
        return [obj]
    out = [None] * info.world_size
    dist.all_gather_object(out, obj)
    return out


def broadcast_object(info: DistInfo, obj):
    """Rank 0's ``obj`` on every rank."""
    if not info.distributed:
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def _coll_device(info: DistInfo):
    # nccl collectives need CUDA tensors, gloo CPU ones
    return info.device if info.distributed and dist.get_backend() == "nccl" else torch.device("cpu")


# ----------------------------------------------------------------------------------------------------------------
# RNG states as weights_only-safe containers (tensors, ints, lists)


def rng_state() -> dict:
    """This process's RNG states: torch CPU (and CUDA), numpy's MT19937 and Python's ``random``."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    py = random.getstate()
    state = {"torch": torch.get_rng_state(),
             "numpy": {"keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                       "has_gauss": int(has_gauss), "cached": float(cached)},
             "python": {"version": int(py[0]), "internal": list(py[1]), "gauss": py[2]}}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state()
    return state


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["internal"]), p["gauss"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state(state["cuda"])


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (1 << 32))
    torch.manual_seed(seed)
