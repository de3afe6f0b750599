"""Load official StreamVGGT / VGGT checkpoints into EgoStreamVGGT.

Official checkpoints are flat state dicts without a prefix, in the layout listed (names and shapes) in
``official_layout/streamvggt_3e28c5c.tsv``: ``aggregator.*``, ``camera_head.*``, ``depth_head.*``, ``point_head.*``
and ``track_head.*``. GeoWorldAD keeps the first four under the same names, so the mapping is the identity on
them after stripping a training wrapper's prefix (``module.``, ``model.``); the track head is not used. The world
model, the planner and the ego MLP are new and never come from an official checkpoint.

The checkpoint is read with ``torch.load(weights_only=True, mmap=True)`` (no pickled code runs; tensors are
paged in on demand) or, for ``.safetensors``, with safetensors.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Mapping, Optional, Tuple

OFFICIAL_LAYOUT = Path(__file__).with_name("official_layout") / "streamvggt_3e28c5c.tsv"
CORE_PREFIXES = ("aggregator.", "camera_head.", "depth_head.", "point_head.")
IGNORED_PREFIXES = ("track_head.",)
WRAPPER_PREFIXES = ("module.", "model.", "_orig_mod.")


def read_official_layout(path=OFFICIAL_LAYOUT) -> Dict[str, Tuple[int, ...]]:
    """name -> shape of every tensor of the official layout, in file order ('#' lines are comments)."""
    out: Dict[str, Tuple[int, ...]] = {}
    for line in Path(path).read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        name, shape = line.split("\t")
        out[name] = tuple(int(x) for x in shape.split(",") if x)
    return out


def official_to_model_key(key: str) -> Optional[str]:
    """The GeoWorldAD name of an official tensor, or None when it has no counterpart (track head, others)."""
    key = _strip(key)
    return key if key.startswith(CORE_PREFIXES) else None


@dataclass
class MappingReport:
    """loaded: model keys filled from the checkpoint; missing: official-layout model keys (backbone and heads)
    the checkpoint lacks; unexpected: checkpoint keys with no counterpart; ignored: official keys deliberately
    unused (track head); mismatched: (key, checkpoint shape, model shape); new: model keys outside the official
    layout (world model, planner, ego MLP); n_params: parameters in ``loaded``."""

    loaded: List[str] = field(default_factory=list)
    missing: List[str] = field(default_factory=list)
    unexpected: List[str] = field(default_factory=list)
    ignored: List[str] = field(default_factory=list)
    mismatched: List[Tuple[str, tuple, tuple]] = field(default_factory=list)
    new: List[str] = field(default_factory=list)
    n_params: int = 0

    def summary(self) -> str:
        return (f"loaded {len(self.loaded)} tensors ({self.n_params / 1e9:.3f} B params); missing {len(self.missing)}, "
                f"unexpected {len(self.unexpected)}, shape mismatches {len(self.mismatched)}, ignored "
                f"{len(self.ignored)} (track head), new {len(self.new)} (world model, planner, ego MLP)")


def _shape(x) -> tuple:
    return tuple(x.shape) if hasattr(x, "shape") else tuple(x)


def map_state_dict(official: Mapping, model_state: Mapping) -> Tuple[Dict[str, object], MappingReport]:
    """Map an official state dict (name -> tensor, or name -> shape for a dry run) onto a model state dict.
    Returns ({model_key: official value}, report). Shapes must match exactly; mismatches are reported, not
    loaded."""
    report = MappingReport()
    mapped: Dict[str, object] = {}
    for key, value in official.items():
        target = official_to_model_key(key)
        if target is None:
            (report.ignored if _strip(key).startswith(IGNORED_PREFIXES) else report.unexpected).append(key)
            continue
        if target not in model_state:
            report.unexpected.append(key)
            continue
        cs, ms = _shape(value), tuple(model_state[target].shape)
        if cs != ms:
            report.mismatched.append((target, cs, ms))
            continue
        mapped[target] = value
        report.loaded.append(target)
        n = 1
        for d in cs:
            n *= d
        report.n_params += n
    for key in model_state:
        if key.startswith(CORE_PREFIXES):
            if key not in mapped and not any(m[0] == key for m in report.mismatched):
                report.missing.append(key)
        else:
            report.new.append(key)
    return mapped, report


def _strip(key: str) -> str:
    for p in WRAPPER_PREFIXES:
        while key.startswith(p):
            key = key[len(p):]
    return key


def read_checkpoint(path) -> Mapping:
    """A flat name -> tensor mapping from an official checkpoint (.pth/.pt/.bin via torch, or .safetensors).
    Checkpoints that wrap the weights under "model" or "state_dict" are unwrapped."""
    from gwdata.errors import GwdataError

    p = Path(path)
    if not p.is_file():
        raise GwdataError("no such checkpoint file", p)
    try:
        if p.suffix == ".safetensors":
            from safetensors.torch import load_file

            sd = load_file(str(p))
        else:
            import torch

            sd = torch.load(str(p), map_location="cpu", weights_only=True, mmap=True)
    except Exception as e:  # noqa: BLE001 - any failure to read is the file's fault
        raise GwdataError(f"cannot read checkpoint: {str(e).splitlines()[0] if str(e) else type(e).__name__}",
                          p) from None
    for wrapper in ("model", "state_dict"):
        if isinstance(sd, dict) and wrapper in sd and isinstance(sd[wrapper], dict):
            sd = sd[wrapper]
    if not isinstance(sd, dict):
        raise GwdataError("checkpoint is not a state dict", p)
    return sd


def load_pretrained(model, checkpoint_path, strict: bool = False) -> MappingReport:
    """Copy an official StreamVGGT / VGGT checkpoint's aggregator and camera/depth/point heads into ``model``
    (built at the matching config, e.g. ``preset("paper")``). Returns the :class:`MappingReport`. ``strict``
    raises GwdataError when any backbone/head tensor is missing, unexpected or of another shape."""
    from gwdata.errors import GwdataError

    sd = read_checkpoint(checkpoint_path)
    mapped, report = map_state_dict(sd, model.state_dict())
    if strict and (report.missing or report.unexpected or report.mismatched):
        first = (report.missing + report.unexpected + [m[0] for m in report.mismatched])[0]
        raise GwdataError(f"checkpoint does not match the model: {report.summary()} (first: {first})",
                          checkpoint_path)
    model.load_state_dict(mapped, strict=False)
    return report
