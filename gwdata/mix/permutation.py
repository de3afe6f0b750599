"""Keyed pseudo-random permutations of ``range(L)`` (vectorised Feistel network with cycle walking) and the
derivation of their keys from the seed, the source position and the pass number."""

from __future__ import annotations

import numpy as np

FEISTEL_ROUNDS = 4

_U64 = np.uint64
_U32 = np.uint32
_M1 = _U64(0xBF58476D1CE4E5B9)
_M2 = _U64(0x94D049BB133111EB)
_GOLDEN = _U64(0x9E3779B97F4A7C15)
_C1 = _U32(0x7FEB352D)
_C2 = _U32(0x846CA68B)
_LOW32 = _U64(0xFFFFFFFF)


def _mix64(x) -> np.ndarray:
    """SplitMix64 finaliser, element-wise on uint64 (wrapping arithmetic)."""
    x = np.array(x, dtype=np.uint64, ndmin=1)
    x ^= x >> _U64(30)
    x *= _M1
    x ^= x >> _U64(27)
    x *= _M2
    x ^= x >> _U64(31)
    return x


def source_key(seed: int, s: int) -> int:
    """The 64-bit key of source position ``s`` under ``seed`` (Python ints: numpy scalars warn on overflow)."""
    g = int(_GOLDEN)
    k = int(_mix64((int(seed) ^ g) % (1 << 64))[0])
    return int(_mix64((k + (s + 1) * g) % (1 << 64))[0])


def round_keys(key: int, passes) -> list:
    """Four uint32 round keys per pass number of the source with ``key`` (arrays shaped like ``passes``)."""
    k1 = _mix64(_U64(key) ^ (np.asarray(passes).astype(np.uint64) * _GOLDEN))
    k2 = _mix64(k1 ^ _M2)
    return [(k1 & _LOW32).astype(_U32), (k1 >> _U64(32)).astype(_U32),
            (k2 & _LOW32).astype(_U32), (k2 >> _U64(32)).astype(_U32)]


_U32_SHIFT = [_U32(i) for i in range(33)]
_U32_MASK = [_U32((1 << i) - 1) for i in range(33)]
_U32_15 = _U32(15)


def _feistel(x: np.ndarray, keys, wl: int, wr: int) -> np.ndarray:
    """A bijection of [0, 2**(wl+wr)) (uint32; high part wl bits, low part wr bits), 4 unbalanced rounds."""
    for k in keys:
        lo = x & _U32_MASK[wr]
        h = lo ^ k
        h *= _C1
        h ^= h >> _U32_15
        h *= _C2
        h >>= _U32_SHIFT[32 - wl]
        h ^= x >> _U32_SHIFT[wr]
        lo <<= _U32_SHIFT[wl]
        lo |= h
        x = lo
        wl, wr = wr, wl
    return x


def _bits(L: int) -> int:
    return max(2, (int(L) - 1).bit_length())


def permute(q, L: int, keys) -> np.ndarray:
    """``perm(q)`` for q in [0, L): the keyed Feistel bijection of ``[0, 2**b)`` with cycle walking.

    ``q``: 1-D, or 2-D (one row per pass). ``keys``: four uint32 round keys, each a scalar or, for 2-D ``q``, a
    column ``(rows, 1)`` (one key set per row). Returns uint32 shaped like ``q``.
    """
    L = int(L)
    q = np.asarray(q, dtype=_U32)
    if L == 1:
        return np.zeros(np.broadcast_shapes(q.shape, *(np.shape(k) for k in keys)), _U32)
    b = _bits(L)
    wl, wr = b // 2, b - b // 2
    if q.ndim == 2 and any(np.ndim(k) for k in keys):
        rows = max(np.shape(k)[0] for k in keys)
        q = np.ascontiguousarray(np.broadcast_to(q, (rows, q.shape[1])))
    y = _feistel(q, keys, wl, wr)
    if L == 1 << b:
        return y
    flat = y.reshape(-1)
    bad = np.flatnonzero(flat >= _U32(L))
    ncols = y.shape[-1] if y.ndim == 2 else 1
    while bad.size:
        if y.ndim == 2:
            row = bad // ncols
            ks = [k if np.ndim(k) == 0 else k[:, 0][row] for k in keys]
        else:
            ks = [k if np.ndim(k) == 0 else k[bad] for k in keys]
        flat[bad] = _feistel(flat[bad], ks, wl, wr)
        bad = bad[flat[bad] >= _U32(L)]
    return y
