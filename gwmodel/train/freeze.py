"""Which parameters a run freezes: StreamVGGT's rule for fine-tuning from official weights.

StreamVGGT (src/train.py at 3e28c5c) starts from a pretrained checkpoint and freezes the patch embed (the DINOv2
ViT) and the aggregator's camera and register tokens. Here that applies when the weights descend from an official
checkpoint: a stage-1 run with ``--pretrained``, or a run initialised (``--init``) from a run that froze them. From
random weights nothing is frozen: a random patch embed that never trains would cap what the model can learn.
``train.freeze`` (true / false) overrides the rule either way.
"""

from __future__ import annotations

from typing import Iterable, List, Optional

import torch

# parameter-name prefixes frozen with official weights (gwmodel.model.aggregator names them as StreamVGGT does)
FROZEN_PREFIXES = ("aggregator.patch_embed.", "aggregator.camera_token", "aggregator.register_token")


def resolve_freeze(setting: Optional[bool], pretrained: bool, init_frozen: Iterable[bool] = ()) -> bool:
    """True when the run freezes: ``setting`` (train.freeze) when given, else whether the weights come from an
    official checkpoint (``pretrained``, or any ``--init`` checkpoint that recorded ``frozen``)."""
    if setting is not None:
        return bool(setting)
    return bool(pretrained) or any(bool(f) for f in init_frozen)


def freeze_parameters(model: torch.nn.Module) -> List[str]:
    """Set ``requires_grad = False`` on the parameters under FROZEN_PREFIXES; returns their names."""
    names = []
    for name, p in model.named_parameters():
        if name.startswith(FROZEN_PREFIXES):
            p.requires_grad_(False)
            names.append(name)
    return names


def freeze_line(frozen: bool, names: List[str], model: torch.nn.Module) -> str:
    """One plan line saying what the run freezes and why it may change."""
    if not frozen:
        return "freeze: nothing (weights not from an official checkpoint, or train.freeze=false; train.freeze=true " \
               "freezes the patch embed and camera/register tokens)"
    n = sum(p.numel() for name, p in model.named_parameters() if name in set(names))
    return (f"freeze: patch embed and camera/register tokens ({len(names)} tensors, {n / 1e6:.2f}M parameters; "
            "train.freeze=false trains them)")
