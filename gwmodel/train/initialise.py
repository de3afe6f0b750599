"""How each stage's model starts (GeoWorldAD, "Training Details"):

- ``1``: from an official StreamVGGT / VGGT checkpoint (``--pretrained``, through :func:`gwmodel.load_pretrained`,
  whose report is printed), or from scratch;
- ``2-world`` / ``2-plan``: from the stage-1 checkpoint (``--init``): every tensor both models have;
- ``3``: from both stage-2 checkpoints (``--init WORLD --init PLAN``): the planner from PLAN, the world model
  from WORLD, the backbone (aggregator, camera head, DPT heads, ego MLP) from the run ``train.stage3_backbone``
  names (PLAN by default, chosen by measurement: docs/training.md), and the planner's future stage
  zero-initialised (it starts as the identity, so with PLAN's backbone stage 3 at step 0 plans exactly like GeoAD).

A tensor whose shape differs between checkpoint and model is an error (another config), never silently skipped.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import torch

from gwdata.errors import GwdataError

from .checkpoint import MODEL_FILE, load_state, load_tensors, resolve_checkpoint

# parameter-name prefixes of the GeoWorldAD modules (gwmodel.model.geoworldad)
BACKBONE = ("aggregator.", "camera_head.", "depth_head.", "point_head.", "ego_encoder.")
FROM_PLAN = ("action_model.",)
FROM_WORLD = ("world_model.",)
FUTURE_STAGE = "action_model.future_stage."


def _prefixes(keys) -> str:
    groups = Counter(k.split(".", 1)[0] for k in keys)
    return ", ".join(f"{g} ({n})" for g, n in sorted(groups.items()))


def _take(model_sd: dict, tensors: dict, keys, where: Path) -> dict:
    bad = [k for k in keys if tuple(tensors[k].shape) != tuple(model_sd[k].shape)]
    if bad:
        k = bad[0]
        raise GwdataError(f"checkpoint tensor {k} has shape {tuple(tensors[k].shape)}, the model "
                          f"{tuple(model_sd[k].shape)} ({len(bad)} such tensors): the checkpoint was trained with "
                          "another model config; pass the same --config and --set options", where)
    return {k: tensors[k] for k in keys}


def load_init(model: torch.nn.Module, path) -> list:
    """Copy every tensor of checkpoint ``path`` (folder or run folder) that ``model`` has; returns report lines."""
    ck = resolve_checkpoint(path)
    tensors = load_tensors(ck)
    state = load_state(ck)
    sd = model.state_dict()
    common = [k for k in tensors if k in sd]
    if not common:
        raise GwdataError("checkpoint shares no tensor with this model", ck / MODEL_FILE)
    model.load_state_dict(_take(sd, tensors, common, ck / MODEL_FILE), strict=False)
    lines = [f"init: {len(common)} tensors from {ck} (stage {state.get('stage')}, step {state.get('step')})"]
    fresh = [k for k in sd if k not in tensors]
    unused = [k for k in tensors if k not in sd]
    if fresh:
        lines.append(f"  left at initialisation: {_prefixes(fresh)}")
    if unused:
        lines.append(f"  in the checkpoint but not in this model (ignored): {_prefixes(unused)}")
    return lines


def load_stage3(model: torch.nn.Module, world_path, plan_path, backbone_from: str = "plan") -> list:
    """Assemble GeoWorldAD from the 2-world (WORLD) and 2-plan (PLAN) checkpoints; returns report lines.
    ``backbone_from`` ("plan" or "world"): the run whose backbone, heads and ego MLP are taken.

    The future stage keeps the model's own zero initialisation (whatever PLAN holds for it is ignored: GeoAD
    never trained it).
    """
    if getattr(model, "world_model", None) is None or getattr(model, "action_model", None) is None:
        raise GwdataError("stage 3 needs world.enabled and action.enabled in the config")
    if getattr(model.action_model, "future_stage", None) is None:
        raise GwdataError("stage 3 needs the planner's future stage (world.enabled)")
    sd = model.state_dict()
    lines = []
    picked = {}
    if backbone_from not in ("plan", "world"):
        raise ValueError(f"backbone_from must be 'plan' or 'world', got {backbone_from!r}")
    world_prefixes = FROM_WORLD + (BACKBONE if backbone_from == "world" else ())
    plan_prefixes = FROM_PLAN + (BACKBONE if backbone_from == "plan" else ())
    for label, path, prefixes, stage in (("WORLD", world_path, world_prefixes, "2-world"),
                                         ("PLAN", plan_path, plan_prefixes, "2-plan")):
        ck = resolve_checkpoint(path)
        state = load_state(ck)
        if state.get("stage") != stage:
            raise GwdataError(f"stage 3 takes --init WORLD --init PLAN (a stage 2-world then a stage 2-plan "
                              f"checkpoint); the {label} checkpoint is of stage {state.get('stage')}", ck)
        tensors = load_tensors(ck)
        want = [k for k in sd if k.startswith(prefixes) and not k.startswith(FUTURE_STAGE)]
        missing = [k for k in want if k not in tensors]
        if missing:
            raise GwdataError(f"the {label} checkpoint lacks {len(missing)} tensors this model needs (e.g. "
                              f"{missing[0]}); was it trained with another config?", ck / MODEL_FILE)
        picked.update(_take(sd, tensors, want, ck / MODEL_FILE))
        lines.append(f"init: {_prefixes(want)} from {label} {ck} (step {state.get('step')})")
    model.load_state_dict(picked, strict=False)
    rest = [k for k in sd if k not in picked]
    future = [k for k in rest if k.startswith(FUTURE_STAGE)]
    other = [k for k in rest if not k.startswith(FUTURE_STAGE)]
    lines.append(f"  future stage zero-initialised ({len(future)} tensors: every residual branch starts at 0)")
    if other:
        lines.append(f"  left at initialisation: {_prefixes(other)}")
    return lines


def load_pretrained(model: torch.nn.Module, path) -> list:
    """The official checkpoint through :func:`gwmodel.load_pretrained`; returns its report as lines.

    Refused (GwdataError) when a backbone/head tensor has another shape (another config: the official weights fit
    ``--config paper``) or when nothing at all was loaded.
    """
    import gwmodel

    p = Path(path)
    if not p.is_file():
        raise GwdataError("--pretrained file does not exist", p)
    report = gwmodel.load_pretrained(model, p)
    if report.mismatched:
        key, got, want = report.mismatched[0]
        raise GwdataError(f"--pretrained tensor {key} has shape {tuple(got)}, the model {tuple(want)} "
                          f"({len(report.mismatched)} such tensors): official weights fit --config paper", p)
    if not report.loaded:
        raise GwdataError("--pretrained holds no aggregator/camera/depth/point tensor of this model", p)
    lines = [f"pretrained: {p}", f"  {report.summary()}"]
    if report.missing:
        lines.append(f"  not in the checkpoint (left at initialisation): {_prefixes(report.missing)}")
    return lines
