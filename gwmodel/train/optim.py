"""AdamW and its learning-rate schedule: linear warmup, then cosine decay to ``min_lr_ratio`` x the peak.

The schedule is a pure function of the step, so a resumed run (and any world size) gets the same rate at the
same step; its only state is the step it has reached.
"""

from __future__ import annotations

import math

import torch

from gwmodel.config import GeoWorldADConfig

# stage -> the OptimConfig field holding its default peak learning rate (the paper: 1e-4, 1e-4, 1e-5)
_STAGE_LR = {"1": "lr_stage1", "2-world": "lr_stage2", "2-plan": "lr_stage2", "3": "lr_stage3"}
# stage -> the TrainConfig field holding its step count (the paper: 23K, 47K, 32K, 64K)
STAGE_STEPS = {"1": "steps_stage1", "2-world": "steps_world", "2-plan": "steps_plan", "3": "steps_stage3"}


def stage_lr(cfg: GeoWorldADConfig, stage: str) -> float:
    """Peak learning rate of ``stage``: ``optim.lr`` when set, else the stage's preset default."""
    return float(cfg.optim.lr) if cfg.optim.lr is not None else float(getattr(cfg.optim, _STAGE_LR[stage]))


def stage_steps(cfg: GeoWorldADConfig, stage: str) -> int:
    """Total optimiser steps of ``stage`` (``train.steps_*``)."""
    return int(getattr(cfg.train, STAGE_STEPS[stage]))


def lr_factor(step: int, total: int, warmup: int, min_ratio: float) -> float:
    """Multiplier of the peak rate for the 0-based optimiser ``step`` of ``total``.

    Warmup ramps linearly over steps 0..warmup-1 to 1 (step 0 already gets 1/warmup, so no step is wasted at
    lr 0); afterwards cosine decay from 1 at step ``warmup`` to ``min_ratio`` at step ``total - 1``. A warmup
    longer than the run is cut to the run.
    """
    warmup = min(int(warmup), max(int(total) - 1, 0))
    if step < warmup:
        return (step + 1) / warmup
    span = max(int(total) - 1 - warmup, 1)
    t = min(max(step - warmup, 0) / span, 1.0)
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * t))


class WarmupCosine:
    """Sets every parameter group's ``lr`` to ``peak * lr_factor(step)``; ``step()`` moves to the next step.

    ``state_dict()`` is ``{"step": int, "peak": float, "total": int, "warmup": int, "min_ratio": float}``
    (plain numbers, safe for ``torch.load(weights_only=True)``).
    """

    def __init__(self, optimizer: torch.optim.Optimizer, peak: float, total: int, warmup: int, min_ratio: float):
        self.optimizer = optimizer
        self.peak, self.total, self.warmup, self.min_ratio = float(peak), int(total), int(warmup), float(min_ratio)
        self.last_step = 0
        self._apply()

    def lr_at(self, step: int) -> float:
        return self.peak * lr_factor(step, self.total, self.warmup, self.min_ratio)

    def _apply(self) -> None:
        lr = self.lr_at(self.last_step)
        for g in self.optimizer.param_groups:  # lr_scale: the scorer's groups (optim.score_lr_scale)
            g["lr"] = lr * g.get("lr_scale", 1.0)

    @property
    def lr(self) -> float:
        """The rate the next optimiser step uses."""
        return self.lr_at(self.last_step)

    def step(self) -> None:
        self.last_step += 1
        self._apply()

    def state_dict(self) -> dict:
        return {"step": self.last_step, "peak": self.peak, "total": self.total, "warmup": self.warmup,
                "min_ratio": self.min_ratio}

    def load_state_dict(self, state: dict) -> None:
        self.last_step = int(state["step"])
        self.peak, self.total = float(state["peak"]), int(state["total"])
        self.warmup, self.min_ratio = int(state["warmup"]), float(state["min_ratio"])
        self._apply()


def _decayed(model: torch.nn.Module) -> set:
    # only the weight matrices / kernels of linear and convolution layers are decayed (the usual ViT recipe):
    # biases, norm scales, LayerScale gammas and standalone learned tokens, queries and embeddings are not, since
    # pulling them towards 0 only hurts
    kinds = (torch.nn.Linear, torch.nn.modules.conv._ConvNd)
    return {id(m.weight) for m in model.modules() if isinstance(m, kinds) and m.weight is not None}


def build_optimizer(model: torch.nn.Module, cfg: GeoWorldADConfig, stage: str):
    """(AdamW, WarmupCosine) for ``model``'s trainable parameters at ``stage``'s peak rate.

    Linear/conv weights with ``optim.weight_decay``, the rest (biases, norms, tokens) without; the proposal
    scorer's parameters (the planner's ``score_*`` modules) in groups of their own at ``optim.score_lr_scale`` x
    the rate (their ``lr_scale``).
    """
    o = cfg.optim
    decayed = _decayed(model)
    scale = float(o.score_lr_scale)
    scorer = {id(p) for n, p in model.named_parameters() if ".score_" in n or n.startswith("score_")}
    groups = {}
    for p in model.parameters():
        if p.requires_grad:
            key = (id(p) in decayed, scale != 1.0 and id(p) in scorer)
            groups.setdefault(key, []).append(p)
    # with the scale at 1 the groups are the plain two, in their former order
    order = [(True, False), (False, False), (True, True), (False, True)]
    groups = [{"params": groups[k], "weight_decay": float(o.weight_decay) if k[0] else 0.0,
               **({"lr_scale": scale} if k[1] else {})} for k in order if groups.get(k)]
    peak = stage_lr(cfg, stage)
    opt = torch.optim.AdamW(groups, lr=peak, betas=tuple(o.betas))
    sched = WarmupCosine(opt, peak, stage_steps(cfg, stage), o.warmup_steps, o.min_lr_ratio)
    return opt, sched
