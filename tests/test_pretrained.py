"""Official StreamVGGT / VGGT checkpoints -> GeoWorldAD.

The mapping is tested against the official key-and-shape list (gwmodel/official_layout, transcribed from the
official classes), never against our own names: the list is shrunk to a reduced width and depth by rules that
follow the official classes' constructor arithmetic, a checkpoint is built from it, and every aggregator,
camera-head, depth-head and point-head tensor must land in the model.
"""

import re

import pytest
import torch

import gwmodel
from gwdata.errors import GwdataError
from gwmodel import config as config_mod
from gwmodel.model import patch_embed as patch_embed_mod
from gwmodel.pretrained import map_state_dict, read_official_layout, load_pretrained

C, HEADS, DEPTH, VIT_DEPTH, TRUNK = 64, 4, 4, 2, 2
FEAT, OC = 32, [16, 32, 64, 64]
FULL_OC = [256, 512, 1024, 1024]


def _sub(shape, table):
    return tuple(table.get(d, d) for d in shape)


def reduce_shape(name, shape):
    """Shape of an official tensor at the reduced configuration, or None when the tensor is dropped."""
    m = re.match(r"aggregator\.(frame_blocks|global_blocks|patch_embed\.blocks)\.(\d+)\.", name)
    if m and int(m.group(2)) >= (VIT_DEPTH if m.group(1) == "patch_embed.blocks" else DEPTH):
        return None
    m = re.match(r"camera_head\.trunk\.(\d+)\.", name)
    if m and int(m.group(1)) >= TRUNK:
        return None
    if name.startswith("aggregator."):  # width 1024 (ViT-L and aggregator alike), 16 heads of 64
        return _sub(shape, {1024: C, 3072: 3 * C, 4096: 4 * C, 64: C // HEADS})
    if name.startswith("camera_head."):  # dim_in = 2C, qkv 3 x dim_in, mlp 4 x dim_in, pose branch dim_in / 2
        return _sub(shape, {2048: 2 * C, 6144: 6 * C, 8192: 8 * C, 1024: C})
    if name.startswith(("depth_head.", "point_head.")):
        key = name.split(".", 1)[1]
        if key.startswith("norm."):
            return (2 * C,)
        m = re.match(r"projects\.(\d)\.(weight|bias)", key)
        if m:
            oc = OC[int(m.group(1))]
            return (oc, 2 * C, 1, 1) if m.group(2) == "weight" else (oc,)
        m = re.match(r"resize_layers\.(\d)\.(weight|bias)", key)
        if m:
            oc = OC[int(m.group(1))]
            return (oc, oc) + shape[2:] if m.group(2) == "weight" else (oc,)
        m = re.match(r"scratch\.layer(\d)_rn\.weight", key)
        if m:
            return (FEAT, OC[int(m.group(1)) - 1], 3, 3)
        if key.startswith("scratch.refinenet"):
            return _sub(shape, {256: FEAT})
        if key.startswith("scratch.output_conv1"):
            return _sub(shape, {256: FEAT, 128: FEAT // 2})
        if key.startswith("scratch.output_conv2.0"):
            return _sub(shape, {128: FEAT // 2})
        return shape
    return (1,)  # track head: unused, any shape


@pytest.fixture()
def reduced_vit(monkeypatch):
    """Shrink the DINOv2 ViT-L/14 variant to width C and VIT_DEPTH blocks for the reduced layout."""
    monkeypatch.setitem(patch_embed_mod.DINOV2_VARIANTS, "dinov2_vitl14_reg", (C, VIT_DEPTH, HEADS))
    monkeypatch.setitem(config_mod.VIT_WIDTH, "dinov2_vitl14_reg", C)
    cfg = config_mod.PRESETS["paper"]()  # validated below, once shrunk
    cfg.backbone.embed_dim, cfg.backbone.depth, cfg.backbone.num_heads = C, DEPTH, HEADS
    cfg.backbone.intermediate_layer_idx = [0, 1, 2, 3]
    cfg.heads.dpt_features, cfg.heads.dpt_out_channels = FEAT, OC
    cfg.heads.camera_trunk_depth, cfg.heads.camera_num_heads = TRUNK, HEADS
    cfg.world.width = cfg.action.width = 32
    cfg.world.num_heads = cfg.action.num_heads = cfg.world.decoder_num_heads = 4
    cfg.world.num_latents, cfg.action.num_proposals = 4, 4
    return cfg.validate()


@pytest.fixture(scope="module")
def layout():
    return read_official_layout()


def test_official_layout_counts(layout):
    assert len(layout) == 1797
    core = {k: v for k, v in layout.items() if not k.startswith("track_head.")}
    assert len(core) == 1403
    n = sum(torch.Size(s).numel() for s in layout.values())
    assert n == 1_256_537_516
    assert sum(torch.Size(s).numel() for s in core.values()) == 1_190_596_120


def test_reduced_official_checkpoint_loads_completely(tmp_path, layout, reduced_vit):
    torch.manual_seed(0)
    model = gwmodel.build_model(reduced_vit)
    g = torch.Generator().manual_seed(1)
    ckpt = {}
    for name, shape in layout.items():
        s = reduce_shape(name, shape)
        if s is not None:
            ckpt[name] = torch.randn(s, generator=g)
    core = [k for k in ckpt if not k.startswith("track_head.")]
    path = tmp_path / "streamvggt.pth"
    torch.save(ckpt, path)
    report = load_pretrained(model, path, strict=True)
    assert sorted(report.loaded) == sorted(core)
    assert not report.missing and not report.unexpected and not report.mismatched
    assert report.ignored and all(k.startswith("track_head.") for k in report.ignored)
    assert report.new and all(k.startswith(("world_model.", "action_model.", "ego_encoder.")) for k in report.new)
    state = model.state_dict()
    for k in core:
        assert torch.equal(state[k], ckpt[k]), k
    # every backbone/head tensor of the model came from the checkpoint
    assert {k for k in state if k.split(".")[0] in ("aggregator", "camera_head", "depth_head", "point_head")} \
        == set(core)


def test_wrapped_checkpoint_and_mismatch_reporting(tmp_path, layout, reduced_vit):
    model = gwmodel.build_model(reduced_vit)
    ckpt = {}
    for name, shape in layout.items():
        s = reduce_shape(name, shape)
        if s is not None and not name.startswith("track_head."):
            ckpt["module." + name] = torch.zeros(s)
    ckpt["module.aggregator.camera_token"] = torch.zeros(1, 2, 1, C + 1)  # wrong width
    ckpt["module.something_else.weight"] = torch.zeros(3)
    path = tmp_path / "wrapped.pt"
    torch.save({"model": ckpt}, path)
    report = load_pretrained(model, path)
    assert report.mismatched == [("aggregator.camera_token", (1, 2, 1, C + 1), (1, 2, 1, C))]
    assert report.unexpected == ["module.something_else.weight"]
    assert len(report.loaded) == len(ckpt) - 2
    with pytest.raises(GwdataError, match="does not match"):
        load_pretrained(model, path, strict=True)
    with pytest.raises(GwdataError, match="no such checkpoint"):
        load_pretrained(model, tmp_path / "missing.pth")
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(GwdataError, match="cannot read checkpoint"):
        load_pretrained(model, tmp_path / "junk.pth")


def test_paper_preset_maps_the_full_official_layout(layout):
    with torch.device("meta"):
        model = gwmodel.build_model(gwmodel.preset("paper"))
    mapped, report = map_state_dict(layout, model.state_dict())
    assert len(report.loaded) == 1403 and report.n_params == 1_190_596_120
    assert not report.missing and not report.unexpected and not report.mismatched
    assert len(report.ignored) == 1797 - 1403
