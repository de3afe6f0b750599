"""DPT head (VGGT ``DPTHead`` layout and names): four token layers -> a dense map with a confidence.

Per selected layer: LayerNorm, 1x1 projection to ``out_channels[i]``, a sin/cos UV position embedding (x 0.1),
and resizing by 4x, 2x, 1x and 1/2x of the patch grid; RefineNet-style fusion from coarse to fine; a 3x3 conv
to features/2; bilinear resize to the output size; the position embedding again; conv 3x3 -> 32 -> ReLU -> 1x1
to ``output_dim`` channels. The last channel is the confidence ``1 + exp(.)`` ("expp1"), the others the
prediction: depth uses ``exp`` (metres), points ``inv_log`` = sign(y)(exp|y| - 1) (metres, camera frame, OpenCV).

``down_ratio`` > 1 predicts at H/ratio x W/ratio and upsamples the raw maps to H x W before the activations.
Frames go through in chunks of ``frames_chunk`` to bound memory.
"""

from __future__ import annotations

from typing import List, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def uv_grid(w: int, h: int, aspect: float, dtype, device) -> Tensor:
    """(h, w, 2) UV coordinates spanning the image plane, normalised by its diagonal (aspect = W/H)."""
    diag = (aspect ** 2 + 1.0) ** 0.5
    sx, sy = aspect / diag, 1.0 / diag
    xs = torch.linspace(-sx * (w - 1) / w, sx * (w - 1) / w, w, dtype=dtype, device=device)
    ys = torch.linspace(-sy * (h - 1) / h, sy * (h - 1) / h, h, dtype=dtype, device=device)
    uu, vv = torch.meshgrid(xs, ys, indexing="xy")
    return torch.stack([uu, vv], dim=-1)


def sincos_embed(uv: Tensor, dim: int, omega_0: float = 100.0) -> Tensor:
    """(h, w, 2) -> (h, w, dim): sin/cos features of u (first half) and v (second half)."""
    h, w, _ = uv.shape
    flat = uv.reshape(-1, 2)

    def one(p, d):
        omega = torch.arange(d // 2, dtype=torch.float64, device=p.device) / (d / 2.0)
        omega = 1.0 / omega_0 ** omega
        ang = p.double()[:, None] * omega[None]
        return torch.cat([ang.sin(), ang.cos()], dim=1).float()

    return torch.cat([one(flat[:, 0], dim // 2), one(flat[:, 1], dim // 2)], dim=-1).reshape(h, w, dim)


class ResidualConvUnit(nn.Module):
    """relu -> conv3x3 -> relu -> conv3x3, plus the skip. The skip is relu(x): the official unit applies an
    in-place ReLU to its input before adding it back, and pretrained weights expect exactly that."""

    def __init__(self, features: int):
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        x = F.relu(x)
        return self.conv2(F.relu(self.conv1(x))) + x


class FeatureFusionBlock(nn.Module):
    """out = up(RCU2(x + RCU1(skip))) -> 1x1 conv; up to ``size`` or 2x (align_corners=True, as DPT)."""

    def __init__(self, features: int, has_residual: bool = True):
        super().__init__()
        self.out_conv = nn.Conv2d(features, features, 1)
        if has_residual:
            self.resConfUnit1 = ResidualConvUnit(features)
        self.has_residual = has_residual
        self.resConfUnit2 = ResidualConvUnit(features)

    def forward(self, x: Tensor, skip: Tensor = None, size=None) -> Tensor:
        if self.has_residual:
            x = x + self.resConfUnit1(skip)
        x = self.resConfUnit2(x)
        if size is None:
            size = (x.shape[-2] * 2, x.shape[-1] * 2)
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=True)
        return self.out_conv(x)


class DPTHead(nn.Module):
    def __init__(self, dim_in: int, patch_size: int = 14, output_dim: int = 2, activation: str = "exp",
                 features: int = 256, out_channels: Sequence[int] = (256, 512, 1024, 1024),
                 intermediate_layer_idx: Sequence[int] = (4, 11, 17, 23), down_ratio: int = 1,
                 frames_chunk: int = 8):
        super().__init__()
        if activation not in ("exp", "inv_log"):
            raise ValueError(f"unknown DPT activation {activation!r}")
        self.patch_size = patch_size
        self.activation = activation
        self.intermediate_layer_idx = list(intermediate_layer_idx)
        self.down_ratio = down_ratio
        self.frames_chunk = frames_chunk
        oc = list(out_channels)
        self.norm = nn.LayerNorm(dim_in)
        self.projects = nn.ModuleList([nn.Conv2d(dim_in, c, 1) for c in oc])
        self.resize_layers = nn.ModuleList([
            nn.ConvTranspose2d(oc[0], oc[0], kernel_size=4, stride=4),
            nn.ConvTranspose2d(oc[1], oc[1], kernel_size=2, stride=2),
            nn.Identity(),
            nn.Conv2d(oc[3], oc[3], kernel_size=3, stride=2, padding=1),
        ])
        self.scratch = nn.Module()
        for i, c in enumerate(oc):
            setattr(self.scratch, f"layer{i + 1}_rn", nn.Conv2d(c, features, 3, padding=1, bias=False))
        self.scratch.refinenet1 = FeatureFusionBlock(features)
        self.scratch.refinenet2 = FeatureFusionBlock(features)
        self.scratch.refinenet3 = FeatureFusionBlock(features)
        self.scratch.refinenet4 = FeatureFusionBlock(features, has_residual=False)
        self.scratch.output_conv1 = nn.Conv2d(features, features // 2, 3, padding=1)
        self.scratch.output_conv2 = nn.Sequential(nn.Conv2d(features // 2, 32, 3, padding=1), nn.ReLU(inplace=True),
                                                  nn.Conv2d(32, output_dim, 1))

    @staticmethod
    def _pos(x: Tensor, W: int, H: int, ratio: float = 0.1) -> Tensor:
        emb = sincos_embed(uv_grid(x.shape[-1], x.shape[-2], W / H, x.dtype, x.device), x.shape[1])
        return x + ratio * emb.permute(2, 0, 1)[None].to(x.dtype)

    def _raw(self, feats: List[Tensor], H: int, W: int) -> Tensor:
        """feats: 4 x (N, P_patch, dim_in) -> raw maps (N, output_dim, H, W)."""
        ph, pw = H // self.patch_size, W // self.patch_size
        outs = []
        for i, x in enumerate(feats):
            x = self.norm(x).permute(0, 2, 1).reshape(x.shape[0], -1, ph, pw)
            x = self._pos(self.projects[i](x), W, H)
            outs.append(self.resize_layers[i](x))
        s = self.scratch
        l1, l2, l3, l4 = (getattr(s, f"layer{i + 1}_rn")(o) for i, o in enumerate(outs))
        x = s.refinenet4(l4, size=l3.shape[-2:])
        x = s.refinenet3(x, l3, size=l2.shape[-2:])
        x = s.refinenet2(x, l2, size=l1.shape[-2:])
        x = s.output_conv1(s.refinenet1(x, l1))
        size = (ph * self.patch_size // self.down_ratio, pw * self.patch_size // self.down_ratio)
        x = self._pos(F.interpolate(x, size=size, mode="bilinear", align_corners=True), W, H)
        x = s.output_conv2(x)
        if x.shape[-2:] != (H, W):
            x = F.interpolate(x, size=(H, W), mode="bilinear", align_corners=False)
        return x

    def activate(self, raw: Tensor) -> Tuple[Tensor, Tensor]:
        """raw (N, D, H, W) -> (pred (N, H, W, D-1), conf (N, H, W)), conf = 1 + exp(last channel)."""
        x = raw.permute(0, 2, 3, 1)
        pred, conf = x[..., :-1], 1 + x[..., -1].exp()
        if self.activation == "exp":
            pred = pred.exp()
        else:
            pred = torch.sign(pred) * torch.expm1(pred.abs())
        return pred, conf

    def forward(self, layer_tokens: List[Tensor], image_hw: Tuple[int, int]) -> Tuple[Tensor, Tensor]:
        """layer_tokens: the 4 selected layers' **patch** tokens, each (B, S, P_patch, dim_in).
        Returns pred (B, S, H, W, output_dim - 1), conf (B, S, H, W)."""
        H, W = image_hw
        B, S = layer_tokens[0].shape[:2]
        preds, confs = [], []
        for a in range(0, S, self.frames_chunk):
            b = min(S, a + self.frames_chunk)
            feats = [t[:, a:b].reshape(B * (b - a), *t.shape[2:]) for t in layer_tokens]
            p, c = self.activate(self._raw(feats, H, W))
            preds.append(p.reshape(B, b - a, *p.shape[1:]))
            confs.append(c.reshape(B, b - a, *c.shape[1:]))
        return torch.cat(preds, 1), torch.cat(confs, 1)
