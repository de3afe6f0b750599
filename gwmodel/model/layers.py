"""Transformer building blocks with VGGT's parameter names (``norm1``, ``attn.qkv``, ``attn.q_norm``, ``ls1.gamma``,
``mlp.fc1`` ...), so official checkpoints load by name.

Attention runs through ``torch.nn.functional.scaled_dot_product_attention`` (flash / memory-efficient kernels on
GPUs). Masks are boolean, True = may attend. Self-attention can take the keys/values of earlier tokens
(``past_kv``, already normalised and rotated) and hands back its own, which is how the streaming caches work.
"""

from __future__ import annotations

from typing import Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class Mlp(nn.Module):
    """fc1 -> GELU -> fc2 (DINOv2 / VGGT ``Mlp``)."""

    def __init__(self, in_features: int, hidden_features: Optional[int] = None, out_features: Optional[int] = None,
                 bias: bool = True):
        super().__init__()
        hidden_features = hidden_features or in_features
        self.fc1 = nn.Linear(in_features, hidden_features, bias=bias)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_features, out_features or in_features, bias=bias)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class LayerScale(nn.Module):
    """Per-channel residual scale ``gamma`` (CaiT), initialised to ``init_values``."""

    def __init__(self, dim: int, init_values: float):
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init_values)))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class RotaryPositionEmbedding2D(nn.Module):
    """2-D RoPE: the first half of each head's channels rotates with the row index, the second half with the
    column index; within a half, channel i pairs with i + d/2 (rotate-half) at frequency base^(-2i/d).

    Positions (N, 2) are integer (row, col); VGGT puts special tokens at (0, 0) and patches at (r + 1, c + 1).
    """

    def __init__(self, frequency: float = 100.0):
        super().__init__()
        self.base = float(frequency)
        self._cache: dict = {}

    def _cos_sin(self, dim: int, n_pos: int, device, dtype) -> Tuple[Tensor, Tensor]:
        key = (dim, n_pos, device, dtype)
        if key not in self._cache:
            inv_freq = 1.0 / (self.base ** (torch.arange(0, dim, 2, device=device).float() / dim))
            ang = torch.arange(n_pos, device=device, dtype=inv_freq.dtype)[:, None] * inv_freq[None]
            ang = torch.cat([ang, ang], dim=-1)
            self._cache[key] = (ang.cos().to(dtype), ang.sin().to(dtype))
        return self._cache[key]

    @staticmethod
    def _rotate_half(x: Tensor) -> Tensor:
        a, b = x.chunk(2, dim=-1)
        return torch.cat([-b, a], dim=-1)

    def _rope_1d(self, x: Tensor, pos: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
        c = F.embedding(pos, cos)[:, None]  # (B, 1, N, d)
        s = F.embedding(pos, sin)[:, None]
        return x * c + self._rotate_half(x) * s

    def forward(self, x: Tensor, pos: Tensor) -> Tensor:
        """x: (B, heads, N, head_dim); pos: (B, N, 2) long. Returns x rotated, same shape."""
        d = x.shape[-1] // 2
        n_pos = int(pos.max()) + 1 if pos.numel() else 1
        cos, sin = self._cos_sin(d, n_pos, x.device, x.dtype)
        y, xx = x.chunk(2, dim=-1)
        return torch.cat([self._rope_1d(y, pos[..., 0], cos, sin), self._rope_1d(xx, pos[..., 1], cos, sin)], -1)


def patch_positions(batch: int, h: int, w: int, n_special: int, device) -> Tensor:
    """(batch, n_special + h*w, 2) long (row, col) positions: special tokens at 0, patch (r, c) at (r+1, c+1)."""
    rows = torch.arange(h, device=device).repeat_interleave(w)
    cols = torch.arange(w, device=device).repeat(h)
    grid = torch.stack([rows, cols], dim=-1) + 1
    pos = torch.cat([torch.zeros(n_special, 2, dtype=grid.dtype, device=device), grid], dim=0)
    return pos[None].expand(batch, -1, -1)


class Attention(nn.Module):
    """Multi-head self-attention (VGGT names: ``qkv``, ``q_norm``, ``k_norm``, ``proj``).

    qk-norm (LayerNorm over head_dim) comes before RoPE, as in VGGT. Keys handed back for a cache are taken
    after both, so cached keys never need re-normalising or re-rotating (positions do not depend on time).
    """

    def __init__(self, dim: int, num_heads: int, qkv_bias: bool = True, proj_bias: bool = True,
                 qk_norm: bool = False, rope: Optional[RotaryPositionEmbedding2D] = None, norm_eps: float = 1e-5):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"attention width {dim} is not divisible by {num_heads} heads")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, dim * 3, bias=qkv_bias)
        self.q_norm = nn.LayerNorm(self.head_dim, eps=norm_eps) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim, eps=norm_eps) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim, bias=proj_bias)
        self.rope = rope

    def forward(self, x: Tensor, pos: Optional[Tensor] = None, attn_mask: Optional[Tensor] = None,
                past_kv: Optional[Tuple[Tensor, Tensor]] = None, return_kv: bool = False):
        """x: (B, N, C); pos: (B, N, 2); attn_mask: bool (N, N_past + N) or broadcastable, True = attend.
        past_kv: (k, v) each (B, heads, N_past, head_dim). Returns (B, N, C) [, (k_new, v_new)]."""
        B, N, C = x.shape
        q, k, v = self.qkv(x).reshape(B, N, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4).unbind(0)
        q, k = self.q_norm(q), self.k_norm(k)
        if self.rope is not None and pos is not None:
            q, k = self.rope(q, pos), self.rope(k, pos)
        k_all, v_all = (k, v) if past_kv is None else (torch.cat([past_kv[0], k], 2), torch.cat([past_kv[1], v], 2))
        out = F.scaled_dot_product_attention(q, k_all, v_all, attn_mask=attn_mask)
        out = self.proj(out.transpose(1, 2).reshape(B, N, C))
        return (out, (k, v)) if return_kv else out


class Block(nn.Module):
    """Pre-norm transformer block: x + ls1(attn(norm1 x)); x + ls2(mlp(norm2 x)) (VGGT / DINOv2 ``Block``)."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0, qkv_bias: bool = True,
                 proj_bias: bool = True, ffn_bias: bool = True, init_values: Optional[float] = None,
                 qk_norm: bool = False, rope: Optional[RotaryPositionEmbedding2D] = None, norm_eps: float = 1e-5):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=norm_eps)
        self.attn = Attention(dim, num_heads, qkv_bias=qkv_bias, proj_bias=proj_bias, qk_norm=qk_norm, rope=rope)
        self.ls1 = LayerScale(dim, init_values) if init_values else nn.Identity()
        self.norm2 = nn.LayerNorm(dim, eps=norm_eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), bias=ffn_bias)
        self.ls2 = LayerScale(dim, init_values) if init_values else nn.Identity()

    def forward(self, x: Tensor, pos: Optional[Tensor] = None, attn_mask: Optional[Tensor] = None,
                past_kv: Optional[Tuple[Tensor, Tensor]] = None, return_kv: bool = False):
        a = self.attn(self.norm1(x), pos=pos, attn_mask=attn_mask, past_kv=past_kv, return_kv=return_kv)
        if return_kv:
            a, kv = a
        x = x + self.ls1(a)
        x = x + self.ls2(self.mlp(self.norm2(x)))
        return (x, kv) if return_kv else x


class CrossAttention(nn.Module):
    """Queries of width ``dim`` attend to a context of width ``context_dim`` (``q``, ``kv``, ``proj``)."""

    def __init__(self, dim: int, context_dim: int, num_heads: int):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"attention width {dim} is not divisible by {num_heads} heads")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(context_dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor, context: Tensor, attn_mask: Optional[Tensor] = None) -> Tensor:
        """x: (B, N, dim); context: (B, M, context_dim) -> (B, N, dim)."""
        B, N, C = x.shape
        M = context.shape[1]
        q = self.q(x).reshape(B, N, self.num_heads, self.head_dim).transpose(1, 2)
        k, v = self.kv(context).reshape(B, M, 2, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4).unbind(0)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)
        return self.proj(out.transpose(1, 2).reshape(B, N, C))


class QueryBlock(nn.Module):
    """Decoder block for query tokens: optional (masked) self-attention, cross-attention to a context, FFN;
    all pre-norm residual. ``zero_init`` zeroes every branch's output projection, so the block starts as the
    identity (the future stage of the planner)."""

    def __init__(self, dim: int, context_dim: int, num_heads: int, mlp_ratio: float = 4.0,
                 self_attn: bool = True, zero_init: bool = False):
        super().__init__()
        self.norm_self = nn.LayerNorm(dim) if self_attn else None
        self.self_attn = Attention(dim, num_heads) if self_attn else None
        self.norm_q = nn.LayerNorm(dim)
        self.norm_ctx = nn.LayerNorm(context_dim)
        self.cross_attn = CrossAttention(dim, context_dim, num_heads)
        self.norm_mlp = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        if zero_init:
            branches = [self.cross_attn.proj, self.mlp.fc2] + ([self.self_attn.proj] if self_attn else [])
            for lin in branches:
                nn.init.zeros_(lin.weight)
                nn.init.zeros_(lin.bias)

    def forward(self, x: Tensor, context: Tensor, self_mask: Optional[Tensor] = None) -> Tensor:
        """x: (B, N, dim); context: (B, M, context_dim); self_mask: bool (N, N), True = attend."""
        if self.self_attn is not None:
            x = x + self.self_attn(self.norm_self(x), attn_mask=self_mask)
        x = x + self.cross_attn(self.norm_q(x), self.norm_ctx(context))
        return x + self.mlp(self.norm_mlp(x))


def frame_mask(q_frames: Tensor, k_frames: Tensor, window: Optional[int]) -> Tensor:
    """Block-causal visibility over frames: bool (Nq, Nk), True where key frame <= query frame and, with a
    sliding ``window``, key frame > query frame - window."""
    q = q_frames[:, None]
    k = k_frames[None, :]
    allowed = k <= q
    if window is not None:
        allowed &= k > q - window
    return allowed
