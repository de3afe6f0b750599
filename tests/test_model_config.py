"""gwmodel.config: presets, validation, typed overrides, dict and file round trips (no torch needed)."""

import json

import pytest

import gwmodel
from gwdata.errors import GwdataError
from gwmodel import config as C


def test_presets_validate_and_differ():
    sizes = {n: gwmodel.preset(n).backbone.embed_dim for n in ("tiny", "small", "paper")}
    assert sizes == {"tiny": 64, "small": 384, "paper": 1024}
    paper = gwmodel.preset("paper")
    assert paper.backbone.patch_embed == "dinov2_vitl14_reg"
    assert paper.backbone.intermediate_layer_idx == [4, 11, 17, 23]
    assert (paper.heads.dpt_features, paper.heads.dpt_out_channels, paper.heads.camera_trunk_depth) == \
        (256, [256, 512, 1024, 1024], 4)
    assert (paper.world.num_chunks, paper.world.num_latents) == (4, 64)
    assert (paper.action.num_proposals, paper.action.num_waypoints, paper.action.width) == (64, 8, 1024)
    assert gwmodel.preset("tiny").backbone.patch_embed == "conv"
    with pytest.raises(ValueError, match="unknown preset"):
        gwmodel.preset("huge")


@pytest.mark.parametrize("override,message", [
    ("backbone.depth=12", r"intermediate_layer_idx \[4, 11, 17, 23\] must lie within depth 12"),
    ("backbone.embed_dim=768", "must be 1024 with patch_embed='dinov2_vitl14_reg'"),
    ("backbone.patch_embed=vit", "patch_embed must be one of"),
    ("world.width=512", "must equal action.width"),
    ("heads.camera_num_heads=7", "divisible"),
    ("optim.betas=[0.9]", "optim.betas"),
    ("backbone.window_frames=0", "window_frames"),
])
def test_validation_refuses_inconsistent_settings(override, message):
    with pytest.raises(ValueError, match=message):
        C.apply_overrides(gwmodel.preset("paper"), [override])


def test_overrides_are_typed_and_never_evaluated():
    cfg = C.apply_overrides(gwmodel.preset("tiny"), ["optim.lr=1e-4", "backbone.window_frames=3",
                                                     "world.enabled=false", "loss.alpha=0.2"])
    assert cfg.optim.lr == 1e-4 and cfg.backbone.window_frames == 3 and not cfg.world.enabled
    assert cfg.variant == "GeoAD"
    for bad, msg in (("optim.lr=fast", "must be a number"), ("backbone.depth=4.5", "must be an integer"),
                     ("world.enabled=1", "true or false"), ("optim.nope=1", "unknown key"),
                     ("nope.lr=1", "unknown section"), ("optim.lr", "section.key=value"),
                     ("backbone.depth=__import__('os')", "must be an integer")):
        with pytest.raises(ValueError, match=msg):
            C.apply_overrides(gwmodel.preset("tiny"), [bad])


def test_dict_round_trip_and_unknown_keys():
    cfg = gwmodel.preset("small")
    d = C.to_dict(cfg)
    assert json.loads(json.dumps(d)) == d
    assert C.from_dict(d) == cfg
    d["optim"]["momentum"] = 0.9
    with pytest.raises(ValueError, match="unknown key"):
        C.from_dict(d)
    with pytest.raises(ValueError, match="unknown config section"):
        C.from_dict({"trainer": {}})


def test_load_config_files(tmp_path):
    y = tmp_path / "run.yaml"
    y.write_text("preset: tiny\noptim:\n  lr: 3.0e-4\ntrain:\n  batch_size: 4\n")
    cfg = C.load_config(y)
    assert cfg.backbone.embed_dim == 64 and cfg.optim.lr == 3e-4 and cfg.train.batch_size == 4
    j = tmp_path / "run.json"
    j.write_text(json.dumps(C.to_dict(gwmodel.preset("tiny"))))
    assert C.load_config(j) == gwmodel.preset("tiny")
    assert C.load_config("paper") == gwmodel.preset("paper")
    bad = tmp_path / "bad.yaml"
    bad.write_text("preset: tiny\nbackbone:\n  depth: 2\n")
    with pytest.raises(GwdataError, match="bad.yaml: .*within depth 2"):
        C.load_config(bad)
    with pytest.raises(GwdataError, match="no such config file"):
        C.load_config(tmp_path / "missing.yaml")
    (tmp_path / "broken.yaml").write_text("optim: [1, 2\n")
    with pytest.raises(GwdataError, match="cannot parse"):
        C.load_config(tmp_path / "broken.yaml")
