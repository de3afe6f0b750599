"""The model's predictions for ``gwdata view --checkpoint`` (registered under the ``gwdata.view_predictors``
entry-point group in pyproject.toml; the output contract is in :mod:`gwdata.view.predictor`).

The checkpoint is loaded as ``gwdata evaluate`` loads it and run at the stage it was trained for: stage ``1`` sees
all F frames, the others the n_obs observed ones, world stages add future depth and planner stages the scored
trajectory proposals.
"""

from __future__ import annotations

import numpy as np

from gwdata.errors import GwdataError

from .evaluate.pose import decode_relative
from .evaluate.runner import PLAN_STAGES, WORLD_STAGES, _numpy, _to_device, check_clip_shape
from .train.checkpoint import load_model_from, load_state, resolve_checkpoint


class CheckpointPredictor:
    """A ``gwdata train`` checkpoint in eval mode on ``device``; :meth:`predict` runs it on decoded clips."""

    def __init__(self, checkpoint, device=None):
        import torch

        ck = resolve_checkpoint(checkpoint)
        state = load_state(ck)
        device = device or "cpu"
        try:
            self.device = torch.device(device)
        except RuntimeError as e:
            raise GwdataError(f"--device {device!r}: {e}") from None
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise GwdataError(f"--device {device!r}: CUDA is not available on this machine")
        self.model, self.cfg = load_model_from(ck, device=self.device)
        self.stage = str(state.get("stage", "1"))
        self.description = f"model: {ck} (step {state.get('step')}, stage {self.stage} forward) on {self.device}"

    def predict(self, clips: list) -> list:
        import torch

        from gwdata.mix import collate

        for c in clips:
            check_clip_shape(c["meta"], self.cfg.backbone.patch_size, c["meta"]["key"])
        with torch.no_grad():
            out = self.model(_to_device(collate(clips), self.device), self.stage)
        depth, points = _numpy(out["depth"]), _numpy(out["points"])
        enc = _numpy(out["pose_enc"]).astype(np.float64)
        res = []
        for b, c in enumerate(clips):
            S = depth.shape[1]
            p = {"frames": S, "depth": depth[b], "points": points[b],
                 "rel_pose": decode_relative(enc[b], tuple(c["meta"]["image_hw"]))}
            if self.stage in WORLD_STAGES and "future_depth" in out:
                p["future_depth"] = _numpy(out["future_depth"])[b]
            if self.stage in PLAN_STAGES and "trajectory" in out:
                p["trajectories"] = _numpy(out["trajectory"])[b]
                p["scores"] = torch.softmax(out["scores"][b].float(), dim=-1).cpu().numpy()
            res.append(p)
        return res
