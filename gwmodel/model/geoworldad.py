"""GeoWorldAD: EgoStreamVGGT (aggregator + camera/depth/point heads), geometry world model, action model.

One class serves both variants: GeoAD (``world.enabled = False``) and GeoWorldAD. Parameter names of the
backbone and heads equal the official StreamVGGT / VGGT layout (``aggregator.*``, ``camera_head.*``,
``depth_head.*``, ``point_head.*``), so official checkpoints map almost by identity (gwmodel.pretrained).
"""

from __future__ import annotations

from contextlib import nullcontext
from dataclasses import dataclass
from typing import List, Optional

import torch
from torch import Tensor, nn

from ..config import STAGES, GeoWorldADConfig
from .action_model import ActionModel
from .aggregator import Aggregator
from .camera_head import CameraHead
from .dpt_head import DPTHead
from .world_model import EgoEncoder, GeometryWorldModel


@dataclass
class StreamState:
    """What ``GeoWorldAD.stream`` carries between calls: per-block key/value caches of the global attention
    blocks and of the camera trunk (one per refinement iteration), the absolute indices of the cached frames
    and how many frames the stream has seen. With ``window`` set only the last ``window - 1`` frames are kept."""

    window: Optional[int] = None
    n_frames: int = 0
    key_frames: Optional[Tensor] = None
    global_kv: Optional[list] = None
    camera_kv: Optional[list] = None

    @property
    def cached_frames(self) -> int:
        return 0 if self.key_frames is None else int(self.key_frames.numel())


def _cat_kv(old, new):
    return new if old is None else (torch.cat([old[0], new[0]], 2), torch.cat([old[1], new[1]], 2))


def _drop_kv(kv, n: int):
    return kv[0][:, :, n:], kv[1][:, :, n:]


class GeoWorldAD(nn.Module):
    def __init__(self, cfg: GeoWorldADConfig):
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        b, h, w, a = cfg.backbone, cfg.heads, cfg.world, cfg.action
        C = cfg.token_width
        self.layer_idx = list(b.intermediate_layer_idx)
        self.aggregator = Aggregator(img_size=b.img_size, patch_size=b.patch_size, embed_dim=C, depth=b.depth,
                                     num_heads=b.num_heads, mlp_ratio=b.mlp_ratio,
                                     num_register_tokens=b.num_register_tokens, patch_embed=b.patch_embed,
                                     qk_norm=b.qk_norm, rope_freq=b.rope_freq, init_values=b.init_values,
                                     keep_layers=set(self.layer_idx) | {b.depth - 1}, window_frames=b.window_frames,
                                     grad_checkpointing=b.grad_checkpointing,
                                     patch_embed_checkpointing=b.patch_embed_checkpointing)
        self.camera_head = CameraHead(2 * C, trunk_depth=h.camera_trunk_depth, num_heads=h.camera_num_heads,
                                      mlp_ratio=b.mlp_ratio, init_values=b.init_values, num_iterations=h.camera_iters,
                                      window_frames=b.window_frames)
        dpt = dict(patch_size=b.patch_size, features=h.dpt_features, out_channels=h.dpt_out_channels,
                   intermediate_layer_idx=self.layer_idx, down_ratio=h.dpt_down_ratio, frames_chunk=h.dpt_frames_chunk)
        self.point_head = DPTHead(2 * C, output_dim=4, activation="inv_log", **dpt)
        self.depth_head = DPTHead(2 * C, output_dim=2, activation="exp", **dpt)
        self.ego_encoder = EgoEncoder(a.width, a.ego_tokens, a.ego_hidden) if (w.enabled or a.enabled) else None
        self.world_model = GeometryWorldModel(2 * C, w.width, w.num_chunks, w.num_latents, w.num_heads, w.mlp_ratio,
                                              w.decoder_num_heads, w.decoder_mlp_ratio,
                                              num_stages=len(self.layer_idx)) if w.enabled else None
        self.action_model = ActionModel(2 * C, a.width, a.num_proposals, a.num_waypoints, a.num_heads, a.mlp_ratio,
                                        num_stages=len(self.layer_idx),
                                        future_stage=w.enabled,
                                        xy_unit=1.0 / h.geometry_scale,
                                        score_reads_trajectory=a.score_reads_trajectory) if a.enabled else None

    # ------------------------------------------------------------------------------------------------------------
    @staticmethod
    def _images(images: Tensor, patch_size: int) -> Tensor:
        """uint8 (B, S, H, W, 3) RGB -> float (B, S, 3, H, W) in [0, 1]."""
        if images.ndim != 5 or images.shape[-1] != 3:
            raise ValueError(f"images must be (B, S, H, W, 3), got {tuple(images.shape)}")
        H, W = images.shape[2:4]
        if H % patch_size or W % patch_size:
            raise ValueError(f"image size {H}x{W} is not a multiple of the patch size {patch_size}")
        x = images.permute(0, 1, 4, 2, 3)
        return x.float() / 255.0 if images.dtype == torch.uint8 else x.float()

    def _head_precision(self, device: torch.device):
        """The context the camera/depth/point heads run in: autocast off with ``heads.fp32`` (VGGT, StreamVGGT)."""
        return torch.autocast(device.type, enabled=False) if self.cfg.heads.fp32 else nullcontext()

    def _head_inputs(self, layers):
        """The aggregator outputs the heads read, in fp32 with ``heads.fp32`` (None entries stay None)."""
        if not self.cfg.heads.fp32:
            return layers
        return [None if t is None else t.float() for t in layers]

    def _to_metres(self, x: Tensor) -> Tensor:
        return x / self.cfg.heads.geometry_scale

    def _poses(self, pose_list: List[Tensor]) -> dict:
        """Camera head encodings with translations converted from the heads' units to metres."""
        s = self.cfg.heads.geometry_scale
        pose_list = [torch.cat([p[..., :3] / s, p[..., 3:]], dim=-1) for p in pose_list]
        return {"pose_enc_list": pose_list, "pose_enc": pose_list[-1]}

    def _camera(self, layers, **kw):
        """The camera head (see ``_head_precision``); returns what CameraHead returns."""
        with self._head_precision(layers[-1].device):
            return self.camera_head(self._head_inputs(layers[-1:]), **kw)

    def _geometry_heads(self, layers, psi: int, hw) -> dict:
        toks = self._head_inputs([layers[i][:, :, psi:] for i in self.layer_idx])
        with self._head_precision(toks[0].device):
            depth, depth_conf = self.depth_head(toks, hw)
            points, points_conf = self.point_head(toks, hw)
        return {"depth": self._to_metres(depth[..., 0]), "depth_conf": depth_conf,
                "points": self._to_metres(points), "points_conf": points_conf}

    def _future(self, layers, psi: int, hw, ego: Tensor) -> dict:
        """World model on the newest frame; future depth decoded by the depth head with detached weights, so the
        future-depth loss trains the world model and everything upstream but never the head itself."""
        geo = [layers[i][:, -1] for i in self.layer_idx]
        q_fut, fut_tokens = self.world_model(geo, ego, psi)
        frozen = {n: p.detach() for n, p in self.depth_head.named_parameters()}
        frozen.update(dict(self.depth_head.named_buffers()))
        with self._head_precision(fut_tokens[0].device):
            fd, fc = torch.func.functional_call(self.depth_head, frozen, (self._head_inputs(fut_tokens), hw))
        return {"q_fut": q_fut, "future_depth": self._to_metres(fd[..., 0]), "future_depth_conf": fc}

    def _plan(self, layers, ego: Tensor, q_fut: Optional[Tensor]) -> dict:
        geo = [layers[i][:, -1] for i in self.layer_idx]
        p = self.action_model(geo, ego, q_fut)
        return {"trajectories": p["trajectories"], "trajectory": p["trajectories"][-1], "scores": p["scores"]}

    # ------------------------------------------------------------------------------------------------------------
    def forward(self, batch: dict, stage: str = "3") -> dict:
        """Causal batch forward over a collated batch (gwdata.mix.collate).

        stage "1": all frames of ``images`` are the input video; camera/depth/point heads on every frame.
        Other stages: frames [:n_obs] are the input (n_obs from batch["meta"]); "2-world" and "3" add the world
        model (future depth of the n_fut = K frames after the current one), "2-plan" and "3" the planner
        ("3" with the future stage when the world model is enabled).

        Returns float32 tensors: pose_enc_list (list of (B, S, 9)), pose_enc (B, S, 9) relative poses
        T_cam_t <- cam_{t-1} (absT_quaR_FoV, XYZW); depth, depth_conf (B, S, H, W) metres; points (B, S, H, W, 3)
        per-frame camera coordinates (OpenCV), points_conf (B, S, H, W); world stages: future_depth,
        future_depth_conf (B, K, H, W), q_fut (B, K, M, d); planner stages: trajectories (list of
        (B, R, T_p, 3) (x, y, heading), current ego frame), trajectory (last), scores (B, R) logits.
        """
        if stage not in STAGES:
            raise ValueError(f"unknown stage {stage!r}; expected one of {list(STAGES)}")
        wants_world = stage in ("2-world", "3")
        wants_plan = stage in ("2-plan", "3")
        if stage == "2-world" and self.world_model is None:
            raise ValueError("stage '2-world' needs the world model (world.enabled is false)")
        if wants_plan and self.action_model is None:
            raise ValueError(f"stage {stage!r} needs the planner (action.enabled is false)")
        images = batch["images"]
        if stage != "1":
            n_obs = {int(m["n_obs"]) for m in batch["meta"]}
            if len(n_obs) != 1:
                raise ValueError(f"clips of one batch must share n_obs, got {sorted(n_obs)}")
            images = images[:, :n_obs.pop()]
        x = self._images(images, self.cfg.backbone.patch_size)
        hw = tuple(x.shape[-2:])
        layers, psi = self.aggregator(x)
        pose_list = self._camera(layers)
        out = self._poses(pose_list)
        out.update(self._geometry_heads(layers, psi, hw))
        if stage == "1":
            return out
        ego = self.ego_encoder(batch["ego_status"].to(x.device), batch["ego_status_valid"].to(x.device))
        q_fut = None
        if wants_world and self.world_model is not None:
            fut = self._future(layers, psi, hw, ego)
            q_fut = fut["q_fut"]
            out.update(fut)
        if wants_plan:
            out.update(self._plan(layers, ego, q_fut if stage == "3" else None))
        return out

    # ------------------------------------------------------------------------------------------------------------
    def init_stream(self, window: Optional[int] = "config") -> StreamState:
        """A fresh stream. ``window`` (frames) defaults to backbone.window_frames, under which streaming equals
        the batch forward; None keeps every frame."""
        return StreamState(window=self.cfg.backbone.window_frames if window == "config" else window)

    def stream(self, images: Tensor, state: Optional[StreamState] = None, ego_status: Optional[Tensor] = None,
               ego_status_valid: Optional[Tensor] = None, plan: bool = True):
        """Feed the next n >= 1 frames of a stream: images uint8 (B, n, H, W, 3).

        Each new frame attends to the cached frames and to the new frames up to itself, exactly as in the causal
        batch forward (to float tolerance). Returns (out, state): pose_enc_list, pose_enc, depth, depth_conf,
        points, points_conf for the n new frames; with ``ego_status`` (B, 10) and its mask, also the world model's
        future depth and (``plan``) the planner's outputs for the newest frame.
        """
        state = self.init_stream() if state is None else state
        x = self._images(images, self.cfg.backbone.patch_size)
        hw = tuple(x.shape[-2:])
        S = x.shape[1]
        W = state.window
        agg_past = None if state.key_frames is None else (state.key_frames, state.global_kv)
        layers, psi, g_kv = self.aggregator(x, past=agg_past, frame_offset=state.n_frames, return_kv=True, window=W)
        cam_past = None if state.key_frames is None else {"key_frames": state.key_frames, "kv": state.camera_kv}
        pose_list, c_kv = self._camera(layers, frame_offset=state.n_frames, past=cam_past, return_kv=True, window=W)
        out = self._poses(pose_list)
        out.update(self._geometry_heads(layers, psi, hw))
        if ego_status is not None and (self.world_model is not None or (plan and self.action_model is not None)):
            if ego_status_valid is None:
                ego_status_valid = torch.isfinite(ego_status)
            ego = self.ego_encoder(ego_status.to(x.device), ego_status_valid.to(x.device))
            q_fut = None
            if self.world_model is not None:
                fut = self._future(layers, psi, hw, ego)
                q_fut = fut["q_fut"]
                out.update(fut)
            if plan and self.action_model is not None:
                out.update(self._plan(layers, ego, q_fut))

        new_frames = torch.arange(state.n_frames, state.n_frames + S, device=x.device)
        P = layers[-1].shape[2]
        if state.key_frames is None:
            state.global_kv, state.camera_kv = g_kv, c_kv
            state.key_frames = new_frames
        else:
            state.global_kv = [_cat_kv(o, n) for o, n in zip(state.global_kv, g_kv)]
            state.camera_kv = [[_cat_kv(o, n) for o, n in zip(oi, ni)] for oi, ni in zip(state.camera_kv, c_kv)]
            state.key_frames = torch.cat([state.key_frames.to(x.device), new_frames])
        state.n_frames += S
        if W is not None:
            keep_from = state.n_frames - (W - 1)  # the next frame sees frames > n_frames - W
            n_drop = int((state.key_frames < keep_from).sum())
            if n_drop:
                state.key_frames = state.key_frames[n_drop:]
                state.global_kv = [_drop_kv(kv, n_drop * P) for kv in state.global_kv]
                state.camera_kv = [[_drop_kv(kv, n_drop) for kv in it] for it in state.camera_kv]
        return out, state


def build_model(cfg: GeoWorldADConfig) -> GeoWorldAD:
    """Build GeoWorldAD (or GeoAD when ``cfg.world.enabled`` is false) from a validated config."""
    return GeoWorldAD(cfg)
