"""Typed configuration of GeoWorldAD: dataclasses, three presets, validation, dict/YAML round trips, overrides.

Nothing here is ever evaluated: files are read with ``json`` or ``yaml.safe_load``, overrides are parsed as
YAML scalars/lists and type-checked against the field they set. Torch is not imported.

Sections: ``backbone`` (EgoStreamVGGT aggregator, VGGT's argument names), ``heads`` (camera + DPT heads),
``world`` (geometry world model), ``action`` (planner and scorer, and the shared ego-status MLP), ``loss``,
``optim``, ``train``.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

PATCH_EMBEDS = ("conv", "dinov2_vitl14_reg")
# The DINOv2 ViT-L/14 patch embed fixes the token width (VGGT: only the conv embed respects embed_dim).
VIT_WIDTH = {"dinov2_vitl14_reg": 1024}
STAGES = ("1", "2-world", "2-plan", "3")
STAGE3_BACKBONES = ("plan", "world")


@dataclass
class BackboneConfig:
    """EgoStreamVGGT aggregator (names as VGGT's ``Aggregator``).

    ``window_frames``: optional sliding window of the block-causal global attention, in frames (a frame sees
    itself and the ``window_frames - 1`` frames before it); None = every earlier frame. The same window applies
    to the batch forward and the streaming cache, so both stay equal.
    ``scale_normalize``: StreamVGGT's normalisation of predicted and target geometry by their mean point norm
    inside the depth/point losses. Off by default: clips are metric and planning needs metric geometry.
    ``grad_checkpointing``: recompute each aggregator block (frame and global) in backward.
    ``patch_embed_checkpointing``: recompute each block of a DINOv2 patch embed in backward whenever it trains
    (StreamVGGT's ViT ``use_checkpoint``); a frozen patch embed keeps no activations either way, and the conv
    embed has no blocks.
    """

    img_size: int = 518
    patch_size: int = 14
    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    patch_embed: str = "dinov2_vitl14_reg"
    intermediate_layer_idx: list = field(default_factory=lambda: [4, 11, 17, 23])
    qk_norm: bool = True
    rope_freq: float = 100.0
    init_values: float = 0.01
    grad_checkpointing: bool = False
    patch_embed_checkpointing: bool = True
    scale_normalize: bool = False
    window_frames: Optional[int] = None


@dataclass
class HeadsConfig:
    """Camera head (trunk of ``camera_trunk_depth`` blocks, ``camera_iters`` refinements, adaLN) and the DPT
    depth/point heads. ``dpt_down_ratio`` > 1 predicts at 1/ratio of the input resolution and upsamples the
    raw maps bilinearly to full size before the activations (cheap heads for CPU tests); 1 = VGGT.

    ``geometry_scale``: the one place metric units are scaled (DVGT's gt_scale_factor). Heads predict depth,
    points and camera translations in units of 1/geometry_scale metres (0.1: decametres, so typical driving
    depths sit near the activations' unit range); the model returns metres and the losses compare in the
    heads' units.

    ``fp32``: the camera, depth and point heads run with autocast disabled on fp32 inputs (VGGT and StreamVGGT
    do the same): under bf16 the depth's ``exp`` activation would move in steps of about 0.8 %."""

    dpt_features: int = 256
    dpt_out_channels: list = field(default_factory=lambda: [256, 512, 1024, 1024])
    dpt_down_ratio: int = 1
    dpt_frames_chunk: int = 8
    camera_trunk_depth: int = 4
    camera_iters: int = 4
    camera_num_heads: int = 16
    geometry_scale: float = 0.1
    fp32: bool = True


@dataclass
class WorldConfig:
    """Geometry world model: ``num_chunks`` K future chunks x ``num_latents`` M latent tokens of ``width``.
    ``width`` must equal ``action.width``: the ego-status MLP is shared. ``decoder_num_heads`` splits the
    2*embed_dim geometry width in the future-token decoders Ĝ = CrossAttn(G, Q_fut^k)."""

    enabled: bool = True
    num_chunks: int = 4
    num_latents: int = 64
    width: int = 1024
    num_heads: int = 16
    mlp_ratio: float = 4.0
    decoder_num_heads: int = 16
    decoder_mlp_ratio: float = 2.0


@dataclass
class ActionConfig:
    """Planner: ``num_proposals`` R x ``num_waypoints`` T_p trajectory queries of ``width`` d, one present stage
    per selected backbone layer, plus one zero-initialised future stage when the world model is enabled.
    ``ego_tokens``/``ego_hidden`` size the shared ego-status MLP. ``score_reads_trajectory``: the scorer adds a
    linear embedding of each final proposal's own waypoints (detached, in the heads' geometry unit) to its pooled
    features (false: pooled features only, as the paper writes it; docs/training.md, "The scorer")."""

    enabled: bool = True
    num_proposals: int = 64
    num_waypoints: int = 8
    width: int = 1024
    num_heads: int = 16
    mlp_ratio: float = 4.0
    ego_tokens: int = 1
    ego_hidden: int = 256
    score_reads_trajectory: bool = True



@dataclass
class LossConfig:
    """Loss weights and numerics (see gwmodel/losses.py).

    camera: Huber (``huber_delta``) on the 9-D encoding with ``camera_component_weights`` for (t, quat, fov),
    refinement iteration i of n weighted ``camera_gamma ** (n - 1 - i)`` and averaged (VGGT).
    depth/points/wm: confidence-weighted L1 + ``grad_weight`` x gradient term (over ``grad_scales`` scales)
    - ``alpha`` log(conf); frames with fewer than ``min_valid_pixels`` valid pixels contribute 0.
    traj: per planner stage min over proposals of the mean L1 on (x, y, heading), stage j of N weighted
    ``traj_decay ** (N - 1 - j)``; x and y differences are multiplied by ``traj_xy_scale`` (1.0: metres against
    radians, as the paper writes the L1); score: BCE with logits.
    """

    camera_weight: float = 1.0
    depth_weight: float = 1.0
    points_weight: float = 1.0
    wm_weight: float = 1.0
    traj_weight: float = 1.0
    score_weight: float = 1.0
    huber_delta: float = 0.1
    camera_gamma: float = 0.6
    camera_component_weights: list = field(default_factory=lambda: [1.0, 1.0, 0.5])
    alpha: float = 0.1
    grad_weight: float = 1.0
    grad_scales: int = 1
    min_valid_pixels: int = 100
    traj_decay: float = 0.5
    traj_xy_scale: float = 1.0


@dataclass
class OptimConfig:
    """AdamW with warmup + cosine decay. ``lr`` None = the stage's default. ``score_lr_scale``: the proposal
    scorer's parameters train at that multiple of the schedule's rate (docs/training.md, "The scorer")."""

    lr: Optional[float] = None
    lr_stage1: float = 1e-4
    lr_stage2: float = 1e-4
    lr_stage3: float = 1e-5
    weight_decay: float = 0.05
    betas: list = field(default_factory=lambda: [0.9, 0.999])
    warmup_steps: int = 1000
    min_lr_ratio: float = 0.01
    grad_clip: float = 1.0
    score_lr_scale: float = 10.0


@dataclass
class TrainConfig:
    """Step counts of the paper's stages, what a run trains, and the loop's bookkeeping.

    ``freeze``: freeze the patch embed and the camera and register tokens (StreamVGGT's src/train.py). None =
    automatic: frozen when the weights come from an official checkpoint (``--pretrained``, or an ``--init`` run
    that froze them), trained from random weights.
    ``stage3_backbone``: which stage-2 run gives stage 3 its aggregator, camera/DPT heads and ego MLP ("plan" or
    "world"); the planner always comes from 2-plan and the world model from 2-world (docs/training.md).
    """

    steps_stage1: int = 23000
    steps_world: int = 47000
    steps_plan: int = 32000
    steps_stage3: int = 64000
    batch_size: int = 2
    grad_accum: int = 1
    log_every: int = 50
    ckpt_every: int = 1000
    keep_last: int = 3
    freeze: Optional[bool] = None
    stage3_backbone: str = "plan"


@dataclass
class GeoWorldADConfig:
    """The whole model + training configuration. GeoAD = ``world.enabled = False``."""

    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    heads: HeadsConfig = field(default_factory=HeadsConfig)
    world: WorldConfig = field(default_factory=WorldConfig)
    action: ActionConfig = field(default_factory=ActionConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    @property
    def variant(self) -> str:
        """"GeoWorldAD" when the world model is on, else "GeoAD"."""
        return "GeoWorldAD" if self.world.enabled else "GeoAD"

    @property
    def token_width(self) -> int:
        """Width C of the aggregator tokens (the ViT's width with a DINOv2 patch embed)."""
        return VIT_WIDTH.get(self.backbone.patch_embed, self.backbone.embed_dim)

    def validate(self) -> "GeoWorldADConfig":
        """Raise ValueError with a one-line message on the first inconsistent setting; returns self."""
        _check_types(self)
        b, h, w, a = self.backbone, self.heads, self.world, self.action
        _require(b.patch_embed in PATCH_EMBEDS, f"backbone.patch_embed must be one of {list(PATCH_EMBEDS)}, "
                                                f"got {b.patch_embed!r}")
        if b.patch_embed in VIT_WIDTH:
            _require(b.embed_dim == VIT_WIDTH[b.patch_embed],
                     f"backbone.embed_dim must be {VIT_WIDTH[b.patch_embed]} with patch_embed={b.patch_embed!r} "
                     f"(the ViT fixes the width), got {b.embed_dim}")
            _require(b.patch_size == 14, f"backbone.patch_size must be 14 with {b.patch_embed!r}")
        for name in ("img_size", "patch_size", "embed_dim", "depth", "num_heads"):
            _require(getattr(b, name) > 0, f"backbone.{name} must be positive, got {getattr(b, name)}")
        _require(b.num_register_tokens >= 0, "backbone.num_register_tokens must be >= 0")
        _require(b.embed_dim % b.num_heads == 0,
                 f"backbone.embed_dim {b.embed_dim} must be divisible by backbone.num_heads {b.num_heads}")
        head_dim = b.embed_dim // b.num_heads
        if b.rope_freq > 0:
            _require(head_dim % 4 == 0, f"2-D RoPE needs a head dimension divisible by 4, got {head_dim}")
        idx = list(b.intermediate_layer_idx)
        _require(len(idx) == 4, f"backbone.intermediate_layer_idx needs 4 layers (one per DPT scale), got {idx}")
        _require(all(isinstance(i, int) and 0 <= i < b.depth for i in idx),
                 f"backbone.intermediate_layer_idx {idx} must lie within depth {b.depth} (0..{b.depth - 1})")
        _require(idx == sorted(set(idx)), f"backbone.intermediate_layer_idx {idx} must be strictly increasing")
        _require(b.mlp_ratio > 0 and b.init_values >= 0, "backbone.mlp_ratio must be > 0 and init_values >= 0")
        _require(b.window_frames is None or b.window_frames >= 1,
                 f"backbone.window_frames must be None or >= 1, got {b.window_frames}")
        _require(len(h.dpt_out_channels) == 4 and all(c > 0 for c in h.dpt_out_channels),
                 f"heads.dpt_out_channels needs 4 positive sizes, got {h.dpt_out_channels}")
        _require(h.dpt_features > 0 and h.dpt_features % 2 == 0, "heads.dpt_features must be positive and even")
        _require(h.dpt_down_ratio >= 1 and h.dpt_frames_chunk >= 1, "heads.dpt_down_ratio and "
                                                                    "heads.dpt_frames_chunk must be >= 1")
        _require(math.isfinite(h.geometry_scale) and h.geometry_scale > 0,
                 f"heads.geometry_scale must be > 0, got {h.geometry_scale}")
        _require(h.camera_trunk_depth >= 1 and h.camera_iters >= 1, "heads.camera_trunk_depth and "
                                                                    "heads.camera_iters must be >= 1")
        two_c = 2 * self.token_width
        _require(two_c % h.camera_num_heads == 0,
                 f"camera head width {two_c} must be divisible by heads.camera_num_heads {h.camera_num_heads}")
        if w.enabled:
            _require(w.num_chunks >= 1 and w.num_latents >= 1, "world.num_chunks and world.num_latents must be >= 1")
            _require(w.width % w.num_heads == 0, f"world.width {w.width} must be divisible by world.num_heads "
                                                 f"{w.num_heads}")
            _require(two_c % w.decoder_num_heads == 0, f"geometry width {two_c} must be divisible by "
                                                       f"world.decoder_num_heads {w.decoder_num_heads}")
            _require(w.width == a.width, f"world.width ({w.width}) must equal action.width ({a.width}): the "
                                         f"ego-status MLP is shared by the world model and the planner")
        if a.enabled:
            _require(a.num_proposals >= 1 and a.num_waypoints >= 1,
                     "action.num_proposals and action.num_waypoints must be >= 1")
            _require(a.width % a.num_heads == 0, f"action.width {a.width} must be divisible by action.num_heads "
                                                 f"{a.num_heads}")
        _require(a.ego_tokens >= 1 and a.ego_hidden >= 1, "action.ego_tokens and action.ego_hidden must be >= 1")
        lo = self.loss
        for name in ("camera_weight", "depth_weight", "points_weight", "wm_weight", "traj_weight", "score_weight",
                     "alpha", "grad_weight"):
            v = getattr(lo, name)
            _require(math.isfinite(v) and v >= 0, f"loss.{name} must be finite and >= 0, got {v}")
        _require(lo.huber_delta > 0, f"loss.huber_delta must be > 0, got {lo.huber_delta}")
        _require(0 < lo.camera_gamma <= 1 and 0 < lo.traj_decay <= 1, "loss.camera_gamma and loss.traj_decay "
                                                                      "must lie in (0, 1]")
        _require(len(lo.camera_component_weights) == 3, "loss.camera_component_weights needs 3 values (t, quat, fov)")
        _require(math.isfinite(lo.traj_xy_scale) and lo.traj_xy_scale > 0,
                 f"loss.traj_xy_scale must be > 0, got {lo.traj_xy_scale}")
        _require(lo.grad_scales >= 1 and lo.min_valid_pixels >= 1, "loss.grad_scales and loss.min_valid_pixels "
                                                                   "must be >= 1")
        o = self.optim
        _require(o.lr is None or o.lr > 0, f"optim.lr must be None or > 0, got {o.lr}")
        _require(min(o.lr_stage1, o.lr_stage2, o.lr_stage3) > 0, "optim.lr_stage* must be > 0")
        _require(len(o.betas) == 2 and all(0 <= x < 1 for x in o.betas), f"optim.betas must be two values in "
                                                                        f"[0, 1), got {o.betas}")
        _require(o.weight_decay >= 0 and o.warmup_steps >= 0 and 0 <= o.min_lr_ratio <= 1 and o.grad_clip >= 0,
                 "optim.weight_decay, warmup_steps, grad_clip must be >= 0 and min_lr_ratio in [0, 1]")
        _require(math.isfinite(o.score_lr_scale) and o.score_lr_scale > 0,
                 f"optim.score_lr_scale must be > 0, got {o.score_lr_scale}")
        t = self.train
        for name in ("steps_stage1", "steps_world", "steps_plan", "steps_stage3"):
            _require(getattr(t, name) >= 0, f"train.{name} must be >= 0")
        for name in ("batch_size", "grad_accum", "log_every", "ckpt_every", "keep_last"):
            _require(getattr(t, name) >= 1, f"train.{name} must be >= 1")
        _require(t.stage3_backbone in STAGE3_BACKBONES, f"train.stage3_backbone must be one of "
                                                        f"{list(STAGE3_BACKBONES)}, got {t.stage3_backbone!r}")
        return self


# ----------------------------------------------------------------------------------------------------------------
# presets


def _tiny() -> GeoWorldADConfig:
    """CPU tests: conv patch embed, width 64, 4 rounds (8 attention blocks), narrow heads at half resolution."""
    return GeoWorldADConfig(
        backbone=BackboneConfig(img_size=224, patch_size=14, embed_dim=64, depth=4, num_heads=4, mlp_ratio=4.0,
                                num_register_tokens=4, patch_embed="conv", intermediate_layer_idx=[0, 1, 2, 3]),
        heads=HeadsConfig(dpt_features=32, dpt_out_channels=[16, 32, 64, 64], dpt_down_ratio=2,
                          camera_trunk_depth=2, camera_iters=4, camera_num_heads=4),
        world=WorldConfig(num_chunks=4, num_latents=16, width=64, num_heads=4, mlp_ratio=2.0, decoder_num_heads=4,
                          decoder_mlp_ratio=1.0),
        action=ActionConfig(num_proposals=16, num_waypoints=8, width=64, num_heads=4, mlp_ratio=2.0,
                                 ego_tokens=1, ego_hidden=64),
        optim=OptimConfig(lr_stage1=1e-3, lr_stage2=1e-3, lr_stage3=3e-4, weight_decay=0.0, warmup_steps=10,
                          grad_clip=1.0),
        train=TrainConfig(steps_stage1=40, steps_world=40, steps_plan=40, steps_stage3=40, batch_size=2,
                          log_every=1, ckpt_every=20, keep_last=3),
    )


def _small() -> GeoWorldADConfig:
    """A single-GPU development size: conv patch embed, width 384, 12 rounds, VGGT-shaped but narrower heads."""
    return GeoWorldADConfig(
        backbone=BackboneConfig(img_size=518, patch_size=14, embed_dim=384, depth=12, num_heads=6,
                                patch_embed="conv", intermediate_layer_idx=[2, 5, 8, 11]),
        heads=HeadsConfig(dpt_features=128, dpt_out_channels=[96, 192, 384, 384], camera_trunk_depth=2,
                          camera_num_heads=12),
        world=WorldConfig(num_chunks=4, num_latents=32, width=384, num_heads=6, decoder_num_heads=12),
        action=ActionConfig(num_proposals=64, num_waypoints=8, width=384, num_heads=6, ego_hidden=256),
        train=TrainConfig(steps_stage1=5000, steps_world=10000, steps_plan=8000, steps_stage3=16000, batch_size=4),
    )


def _paper() -> GeoWorldADConfig:
    """The paper's size: VGGT/StreamVGGT backbone and heads, K=4 x M=64 latents, R=64 x T_p=8 queries, d=1024."""
    return GeoWorldADConfig(train=TrainConfig(batch_size=2))


PRESETS = {"tiny": _tiny, "small": _small, "paper": _paper}


def preset(name: str) -> GeoWorldADConfig:
    """A fresh, validated copy of a named preset ("tiny", "small" or "paper")."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name]().validate()


# ----------------------------------------------------------------------------------------------------------------
# dicts, files, overrides


def to_dict(cfg: GeoWorldADConfig) -> dict:
    """Plain nested dict (JSON/YAML-safe) of a config."""
    return dataclasses.asdict(cfg)


def from_dict(d: dict) -> GeoWorldADConfig:
    """Build and validate a config from a (possibly partial) nested dict; unknown sections/keys are refused.
    Missing keys take the defaults of the *paper* dataclasses; start from a preset dict for partial files."""
    if not isinstance(d, dict):
        raise ValueError(f"a config must be a mapping, got {type(d).__name__}")
    sections = {f.name: f for f in dataclasses.fields(GeoWorldADConfig)}
    unknown = sorted(set(d) - set(sections))
    if unknown:
        raise ValueError(f"unknown config section(s) {unknown}; known: {sorted(sections)}")
    kwargs = {}
    for name, f in sections.items():
        cls = f.default_factory().__class__
        sub = d.get(name, {})
        if not isinstance(sub, dict):
            raise ValueError(f"config section {name!r} must be a mapping, got {type(sub).__name__}")
        known = {g.name for g in dataclasses.fields(cls)}
        bad = sorted(set(sub) - known)
        if bad:
            raise ValueError(f"unknown key(s) {bad} in config section {name!r}; known: {sorted(known)}")
        kwargs[name] = cls(**{k: copy.deepcopy(v) for k, v in sub.items()})
    return GeoWorldADConfig(**kwargs).validate()


def load_config(path_or_preset) -> GeoWorldADConfig:
    """A preset name, or a JSON/YAML file. A file may name ``preset: <name>`` as its base; its sections then
    override that preset's values key by key."""
    s = str(path_or_preset)
    if s in PRESETS:
        return preset(s)
    p = Path(s)
    if not p.is_file():
        raise _config_error(f"no such config file or preset (presets: {sorted(PRESETS)})", p)
    text = p.read_text()
    try:
        if p.suffix.lower() == ".json":
            d = json.loads(text)
        else:
            import yaml

            d = yaml.safe_load(text)
    except Exception as e:  # noqa: BLE001 - any parser failure is the user's file
        raise _config_error(f"cannot parse config: {str(e).splitlines()[0]}", p) from None
    if d is None:
        d = {}
    if not isinstance(d, dict):
        raise _config_error("a config file must hold a mapping", p)
    try:
        base = d.pop("preset", None)
        if base is not None:
            merged = to_dict(preset(str(base)))
            for sec, vals in d.items():
                if isinstance(vals, dict) and isinstance(merged.get(sec), dict):
                    merged[sec].update(vals)
                else:
                    merged[sec] = vals
            d = merged
        return from_dict(d)
    except ValueError as e:
        raise _config_error(str(e), p) from None


def apply_overrides(cfg: GeoWorldADConfig, overrides) -> GeoWorldADConfig:
    """Return a new, validated config with ``["section.key=value", ...]`` applied. Values are parsed as YAML
    scalars or lists (``1e-4``, ``true``, ``null``, ``[4, 11, 17, 23]``) and must fit the field's type."""
    import yaml

    cfg = copy.deepcopy(cfg)
    for item in overrides or ():
        if "=" not in item:
            raise ValueError(f"override {item!r} must look like section.key=value")
        path, raw = item.split("=", 1)
        parts = path.strip().split(".")
        if len(parts) != 2:
            raise ValueError(f"override {item!r}: the key must be section.key (e.g. optim.lr)")
        sec_name, key = parts
        section = getattr(cfg, sec_name, None)
        if section is None or not dataclasses.is_dataclass(section):
            raise ValueError(f"override {item!r}: unknown section {sec_name!r}")
        fields = {f.name: f for f in dataclasses.fields(section)}
        if key not in fields:
            raise ValueError(f"override {item!r}: unknown key {key!r} in {sec_name!r}; known: {sorted(fields)}")
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError:
            raise ValueError(f"override {item!r}: cannot parse the value") from None
        hint = typing.get_type_hints(type(section))[key]
        setattr(section, key, _coerce(value, hint, f"{sec_name}.{key}"))
    return cfg.validate()


# ----------------------------------------------------------------------------------------------------------------
# helpers


def _require(ok: bool, message: str) -> None:
    if not ok:
        raise ValueError(message)


def _config_error(message, path):
    from gwdata.errors import GwdataError

    return GwdataError(message, path)


def _coerce(value, hint, where):
    """Check ``value`` against a field's annotation; ints are accepted where floats are expected."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin is typing.Union:
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)][0]
        return _coerce(value, inner, where)
    if hint is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{where} must be true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{where} must be an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, str):  # YAML 1.1 reads "1e-4" (no dot) as a string
            try:
                value = float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{where} must be a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ValueError(f"{where} must be a string, got {value!r}")
        return value
    if hint is list or origin is list:
        if not isinstance(value, list):
            raise ValueError(f"{where} must be a list, got {value!r}")
        return value
    return value


def _check_types(cfg: GeoWorldADConfig) -> None:
    """Type-check every field (files and dicts bypass ``apply_overrides``' parsing)."""
    for sec in dataclasses.fields(cfg):
        section = getattr(cfg, sec.name)
        hints = typing.get_type_hints(type(section))
        for f in dataclasses.fields(section):
            v = getattr(section, f.name)
            coerced = _coerce(v, hints[f.name], f"{sec.name}.{f.name}")
            if isinstance(coerced, list):
                for x in coerced:
                    if isinstance(x, bool) or not isinstance(x, (int, float)):
                        raise ValueError(f"{sec.name}.{f.name} must be a list of numbers, got {v!r}")
            setattr(section, f.name, coerced)
