"""Exact, deterministic, resumable mixing of several converted datasets, and the training loader.

A *mix manifest* (``gwdata mix ... --out NAME.mix.json``) names the source manifests (paths relative to the mix
file, with the sha256 of each), the integer ratio, the seed and the epoch length. Everything else is a pure
function of it:

**The schedule.** The ratio is reduced to integers ``r_s`` with period ``R = sum r_s``. One period of source
labels is built once with Tijdeman's chairman-assignment rule, which keeps every source's count within
``1 - 1/(2k-2)`` of ``w_s * n`` at every prefix (checked in code; :class:`MixError` if ever violated). The
period is tiled; because the counts are exact at period ends, the bound holds for every prefix of every epoch.
Each epoch restarts the tiling at position 0, so epoch ``e`` holds source ``s`` exactly ``c_s(N)`` times.

**The clips.** The ``j``-th occurrence of source ``s`` in epoch ``e`` has the absolute occurrence number
``a = e * c_s(N) + j`` (continuous across epochs). Pass ``p = a // L_s`` and position ``q = a % L_s`` give the
clip ``perm_{seed,s,p}(q)``, a keyed pseudo-random permutation of ``range(L_s)`` (a 4-round unbalanced Feistel
network on ``ceil(log2 L_s)`` bits with cycle walking), evaluated per element and vectorised. A small source
therefore repeats with a fresh order each pass, and a large source's epochs take successive slices of one
permutation until it is used up, then a fresh one: over E epochs the large sources are covered as evenly as
possible, and no clip repeats before all of its source's clips have been seen.

**The loader.** :class:`MixDataset` cuts each epoch into global batches of ``G = world_size * batch_size``
consecutive schedule positions; rank ``r`` takes positions ``[b*G + r*B, b*G + (r+1)*B)`` of global batch ``b``,
so every rank's batch is a contiguous window of the schedule and keeps the mixture. The epoch is truncated to a
multiple of ``G`` (at most ``G - 1`` positions dropped at its end), so all ranks get the same number of batches.
DataLoader worker ``w`` of ``k`` produces local batches ``w, w+k, ...``; the DataLoader returns worker outputs
round-robin, so the stream is the same for every ``k``. ``consumed_samples`` (global positions consumed in the
epoch) is the whole resumption state.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
from fractions import Fraction
from pathlib import Path

import numpy as np

from . import clip as clipfmt
from .atomic import write_json_atomic
from .errors import GwdataError
from .manifest import load_manifest, resolve_manifest_path
from .shards import file_sha256

MIX_SCHEMA = "gwdata.mix/1"
STATE_SCHEMA = "gwdata.mixstate/1"
#: longest schedule period (sum of the integer ratio); ratios needing more are approximated (and reported).
MAX_PERIOD = 1_000_000
#: clip-format fields every source of a mix must share.
FORMAT_KEYS = ("schema_version", "n_obs", "n_fut", "step_s", "image_hw")
#: clip-format fields that may differ between sources (reported in the plan).
SOFT_FORMAT_KEYS = ("depth_kind", "ego_origin")
FEISTEL_ROUNDS = 4
_CHUNK = 1 << 16


class MixError(GwdataError):
    """A mix cannot be built or loaded (bad ratio, sources that disagree, changed source manifests...)."""


# --------------------------------------------------------------------------------------------------------------
# Ratios


def parse_ratio(text: str, names) -> list:
    """``"10:10:1:1"`` (positional) or ``"openscene=10,nuscenes=10,..."`` (named) -> one Fraction per source.

    Parts may be integers, decimals or fractions (``1.5``, ``3/2``); they must be positive. Named parts are
    matched to ``names`` (the manifests' ``source`` fields) case-insensitively; every source needs one.
    """
    names = [str(n) for n in names]
    text = str(text).strip()
    if not text:
        raise MixError("--ratio is empty")

    def num(part, what):
        try:
            v = Fraction(part.strip())
        except (ValueError, ZeroDivisionError):
            raise MixError(f"--ratio part {what!r} is not a number") from None
        if v <= 0:
            raise MixError(f"--ratio part {what!r} must be positive (leave a source out instead of giving it 0)")
        return v

    if "=" not in text:
        parts = text.split(":")
        if len(parts) != len(names):
            raise MixError(f"--ratio {text!r} has {len(parts)} part(s) but {len(names)} manifest(s) were given")
        return [num(p, p) for p in parts]
    folded = [n.casefold() for n in names]
    dupes = sorted({n for n in folded if folded.count(n) > 1})
    if dupes:
        raise MixError(f"named --ratio is ambiguous: several manifests have source {dupes[0]!r}; "
                       f"use the positional form")
    out = [None] * len(names)
    for item in text.split(","):
        if not item.strip():
            continue
        if "=" not in item:
            raise MixError(f"--ratio part {item.strip()!r} is not NAME=WEIGHT (do not mix named and positional)")
        name, value = item.split("=", 1)
        key = name.strip().casefold()
        if key not in folded:
            raise MixError(f"--ratio names {name.strip()!r}, which is not a source here "
                           f"(sources: {', '.join(names)})")
        i = folded.index(key)
        if out[i] is not None:
            raise MixError(f"--ratio names {name.strip()!r} twice")
        out[i] = num(value, item.strip())
    missing = [n for n, v in zip(names, out) if v is None]
    if missing:
        raise MixError(f"--ratio gives no weight for {', '.join(missing)}")
    return out


def integer_ratio(fracs, max_period=None):
    """Positive Fractions -> (integer ratio reduced by its gcd, exact: bool).

    When the exact integer ratio's sum exceeds ``max_period`` it is approximated by a largest-remainder
    apportionment of ``max_period`` (every source keeps at least 1); ``exact`` is then False.
    """
    max_period = MAX_PERIOD if max_period is None else int(max_period)
    fracs = [Fraction(f) for f in fracs]
    if not fracs or any(f <= 0 for f in fracs):
        raise MixError("ratio parts must be positive")
    if len(fracs) > max_period:
        raise MixError(f"more than {max_period} sources")
    den = math.lcm(*(f.denominator for f in fracs))
    ints = [int(f * den) for f in fracs]
    g = math.gcd(*ints)
    ints = [v // g for v in ints]
    if sum(ints) <= max_period:
        return ints, True
    total = sum(fracs)
    ideal = [f / total * max_period for f in fracs]
    out = [max(1, math.floor(x)) for x in ideal]
    left = max_period - sum(out)
    # hand the remaining units to the largest remainders (ties: earlier source); take back from the largest
    # parts if the floors of 1 overshot
    order = sorted(range(len(out)), key=lambda i: (-(ideal[i] - math.floor(ideal[i])), i))
    i = 0
    while left > 0:
        out[order[i % len(order)]] += 1
        left -= 1
        i += 1
    while left < 0:
        j = max(range(len(out)), key=lambda i: (out[i] - ideal[i], -i))
        out[j] -= 1
        left += 1
    g = math.gcd(*out)
    return [v // g for v in out], False


@functools.lru_cache(maxsize=32)
def _period_cached(ratio: tuple) -> np.ndarray:
    labels = _tijdeman(ratio)
    _check_period(ratio, labels)
    labels.setflags(write=False)
    return labels


def build_period(ratio) -> np.ndarray:
    """One period (length ``sum(ratio)``) of source labels, by Tijdeman's chairman-assignment rule.

    At step n (1-based) the candidates are the sources whose deficit ``w_s n - c_s`` is at least ``1/(2k-2)``;
    of those the one with the earliest deadline ``(c_s + 1 - 1/(2k-2)) / w_s`` wins (ties: lower index). All
    arithmetic is exact (integers). The result is verified: ``|c_s(n) - w_s n| < 1`` for every n of the period.
    """
    ratio = tuple(int(r) for r in ratio)
    if not ratio or any(r <= 0 for r in ratio):
        raise MixError("ratio parts must be positive integers")
    if sum(ratio) > MAX_PERIOD:
        raise MixError(f"ratio period {sum(ratio)} exceeds {MAX_PERIOD}")
    return _period_cached(ratio)


def _tijdeman(ratio: tuple) -> np.ndarray:
    k, R = len(ratio), sum(ratio)
    dtype = np.int8 if k < 128 else (np.int16 if k < 32768 else np.int32)
    if k == 1:
        return np.zeros(R, dtype)
    D = 2 * k - 2
    counts = [0] * k
    out = np.empty(R, dtype)
    rng = range(k)
    for n in range(1, R + 1):
        best, bnum, brat = -1, 0, 1
        for s in rng:
            r = ratio[s]
            c = counts[s]
            # deficit r/R*n - c >= 1/D  <=>  D*(r*n - c*R) >= R
            if D * (r * n - c * R) >= R:
                num = (c + 1) * D - 1  # deadline (c + 1 - 1/D) * R / r, up to the common factor R/D
                if best < 0 or num * brat < bnum * r:
                    best, bnum, brat = s, num, r
        if best < 0:  # impossible: the deficits sum to 1, so the largest is >= 1/k >= 1/D
            raise MixError(f"internal error: no source eligible at step {n} of ratio {ratio}")
        out[n - 1] = best
        counts[best] += 1
    return out


def _check_period(ratio: tuple, labels: np.ndarray) -> None:
    R = sum(ratio)
    n = np.arange(1, R + 1, dtype=np.int64)
    for s, r in enumerate(ratio):
        c = np.cumsum(labels == s, dtype=np.int64)
        dev = np.abs(c * R - r * n)  # = R * |c_s(n) - w_s n|
        if dev.max(initial=0) >= R or c[-1] != r:
            raise MixError(f"internal error: the schedule for ratio {ratio} breaks the prefix bound for source "
                           f"{s} (max deviation {dev.max() / R:.3f})")


# --------------------------------------------------------------------------------------------------------------
# Keyed permutations (vectorised)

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


def _source_key(seed: int, s: int) -> int:
    """The 64-bit key of source position ``s`` under ``seed`` (Python ints: numpy scalars warn on overflow)."""
    g = int(_GOLDEN)
    k = int(_mix64((int(seed) ^ g) % (1 << 64))[0])
    return int(_mix64((k + (s + 1) * g) % (1 << 64))[0])


def _round_keys(source_key: int, passes) -> list:
    """Four uint32 round keys per pass number (arrays shaped like ``passes``)."""
    k1 = _mix64(_U64(source_key) ^ (np.asarray(passes).astype(np.uint64) * _GOLDEN))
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


# --------------------------------------------------------------------------------------------------------------
# The mix


class Mix:
    """A loaded mix manifest with its schedule.

    Attributes: ``path``, ``sha256`` (of the mix file), ``doc`` (the JSON), ``names``, ``ratio``, ``period``
    (``R``), ``epoch_clips`` (``N``), ``clips`` (``L_s``), ``per_epoch`` (``c_s(N)``), ``seed``.
    """

    def __init__(self, doc: dict, path=None, sha256=None):
        self.doc = doc
        self.path = None if path is None else Path(path)
        self.sha256 = sha256
        where = self.path
        if not isinstance(doc, dict) or doc.get("schema_version") != MIX_SCHEMA:
            raise MixError(f"not a {MIX_SCHEMA} mix manifest", where)
        try:
            self.sources = list(doc["sources"])
            self.names = [str(s["name"]) for s in self.sources]
            self.clips = [int(s["clips"]) for s in self.sources]
            self.ratio = [int(r) for r in doc["ratio"]]
            self.seed = int(doc["seed"])
            self.epoch_clips = int(doc["epoch"]["clips"])
        except (KeyError, TypeError, ValueError) as e:
            raise MixError(f"mix manifest is malformed ({type(e).__name__}: {e})", where) from None
        if not self.sources or len(self.ratio) != len(self.sources):
            raise MixError("mix manifest needs one ratio part per source", where)
        if any(r <= 0 for r in self.ratio) or sum(self.ratio) > MAX_PERIOD:
            raise MixError(f"mix ratio must be positive integers summing to at most {MAX_PERIOD}", where)
        if any(c <= 0 or c >= 1 << 32 for c in self.clips):
            raise MixError("every source needs between 1 and 2**32-1 clips", where)
        if self.epoch_clips <= 0 or self.seed < 0:
            raise MixError("epoch clips must be positive and the seed non-negative", where)
        self.k = len(self.sources)
        self.period = sum(self.ratio)
        self.labels = build_period(self.ratio)
        self._pos = [np.flatnonzero(self.labels == s).astype(np.int64) for s in range(self.k)]
        self._keys = [_source_key(self.seed, s) for s in range(self.k)]
        self.per_epoch = [self.count(s, self.epoch_clips) for s in range(self.k)]
        self.weights = [Fraction(r, self.period) for r in self.ratio]

    # -- counting ------------------------------------------------------------------------------------------
    def count(self, s: int, n: int) -> int:
        """Occurrences of source ``s`` among the first ``n`` positions of an epoch."""
        m, t = divmod(int(n), self.period)
        return m * self.ratio[s] + int(np.searchsorted(self._pos[s], t))

    def source_paths(self) -> list:
        base = self.path.parent if self.path is not None else Path(".")
        return [base / s["manifest"] for s in self.sources]

    def verify_sources(self) -> list:
        """Check each source manifest still exists with the recorded sha256; returns their resolved paths."""
        out = []
        for src, p in zip(self.sources, self.source_paths()):
            try:
                got = file_sha256(p)
            except GwdataError:
                raise MixError(f"source {src['name']!r}: manifest {src['manifest']} is missing", self.path) \
                    from None
            if got != src.get("sha256"):
                raise MixError(f"source {src['name']!r}: manifest {src['manifest']} changed since the mix was "
                               f"written (sha256 {got[:12]}... != {str(src.get('sha256'))[:12]}...); "
                               f"rerun gwdata mix", self.path)
            out.append(p)
        return out

    # -- the schedule --------------------------------------------------------------------------------------
    def schedule(self, epoch: int, start: int, stop: int):
        """(source position, clip index) int64 arrays for epoch positions ``[start, stop)``."""
        epoch, start, stop = int(epoch), int(start), int(stop)
        if epoch < 0:
            raise ValueError("epoch must be >= 0")
        if not 0 <= start <= stop <= self.epoch_clips:
            raise ValueError(f"positions [{start}, {stop}) outside the epoch [0, {self.epoch_clips})")
        n = stop - start
        R = self.period
        t0 = start % R
        if t0 + n <= R:
            src = self.labels[t0:t0 + n].astype(np.int64)
        elif n < 4 * R:
            src = self.labels[np.arange(start, stop, dtype=np.int64) % R].astype(np.int64)
        else:  # tile one rotated period by doubling copies
            src = np.empty(n, np.int64)
            src[:R] = np.roll(self.labels, -t0)
            done = R
            while done < n:
                m = min(done, n - done)
                src[done:done + m] = src[:m]
                done += m
        clip = np.empty(n, np.int64)
        for s in range(self.k):
            j0, j1 = self.count(s, start), self.count(s, stop)
            r, pos = self.ratio[s], self._pos[s]
            base = epoch * self.per_epoch[s]
            for c0 in range(j0, j1, _CHUNK):
                c1 = min(j1, c0 + _CHUNK)
                vals = self.clips_of(s, base + c0, base + c1)
                if r == R:  # a single source: every position is its
                    clip[c0 - start:c1 - start] = vals
                    continue
                # positions of occurrences c0..c1-1 of s: period m, offset pos[i] within it
                j = np.arange(c0, c1, dtype=np.int64)
                m = j // r
                clip[m * R + pos[j - m * r] - start] = vals
        return src, clip

    def _pass_keys(self, s: int, p: int) -> list:
        cache = self.__dict__.setdefault("_key_cache", {})
        keys = cache.get((s, p))
        if keys is None:
            if len(cache) > 4096:
                cache.clear()
            keys = cache[(s, p)] = [t[0] for t in _round_keys(self._keys[s], [p])]
        return keys

    def clips_of(self, s: int, a0: int, a1: int) -> np.ndarray:
        """Clip indices of source ``s``'s absolute occurrences ``[a0, a1)`` (pass a // L, slot a % L)."""
        L, key = self.clips[s], self._keys[s]
        parts = []
        a = a0
        while a < a1:
            p, q0 = divmod(a, L)
            if q0 == 0 and a1 - a >= 2 * L:  # whole passes: one row each, one key set per row
                P = (a1 - a) // L
                table = _round_keys(key, np.arange(p, p + P, dtype=np.int64))
                cols = [t[:, None] for t in table]
                parts.append(permute(np.arange(L, dtype=_U32)[None, :], L, cols).reshape(-1))
                a += P * L
            else:  # (part of) one pass
                q1 = min(L, q0 + a1 - a)
                keys = self._pass_keys(s, p)
                parts.append(permute(np.arange(q0, q1, dtype=_U32), L, keys))
                a += q1 - q0
        if not parts:
            return np.zeros(0, np.int64)
        return (parts[0] if len(parts) == 1 else np.concatenate(parts)).astype(np.int64)

    def global_batches(self, global_batch: int, consumed: int = 0) -> int:
        """Whole global batches left in an epoch after ``consumed`` positions (the tail is dropped)."""
        return max(0, (self.epoch_clips - int(consumed)) // int(global_batch))

    def plan_lines(self) -> list:
        """Human-readable plan: clips per source per epoch, repeats, weights."""
        N = self.epoch_clips
        lines = [f"ratio {':'.join(map(str, self.ratio))} (period {self.period}), seed {self.seed}, "
                 f"epoch {N} clips ({self.doc['epoch'].get('defined_by', '?')})"]
        w = max(8, max(len(n) for n in self.names))
        we = max(5, max(len(str(x)) for x in self.weights))
        lines.append(f"  {'source':<{w}} {'clips':>10} {'weight':>8} {'exact':>{we}} {'per epoch':>10}  use per epoch")
        for s, name in enumerate(self.names):
            L, c = self.clips[s], self.per_epoch[s]
            passes = c / L
            if c == 0:
                use = "not drawn in this epoch (weight x epoch clips < 1)"
            elif c == L:
                use = "exactly one pass"
            elif c > L:
                use = f"repeats {passes:.2f}x (a fresh order each pass)"
            else:
                use = f"{100 * passes:.1f}% of it (a full pass every {1 / passes:.2f} epochs)"
            lines.append(f"  {name:<{w}} {L:>10} {float(self.weights[s]):>8.4g} {str(self.weights[s]):>{we}} "
                         f"{c:>10}  {use}")
        req = self.doc.get("requested_weights")
        if req and any(Fraction(a) != b for a, b in zip(req, self.weights)):
            err = max(abs(float(Fraction(a)) - float(b)) for a, b in zip(req, self.weights))
            lines.append(f"  note: the requested ratio needs a period over {MAX_PERIOD}; effective weights above "
                         f"differ from the requested ones by at most {err:.2e}")
        soft = self.doc.get("format_notes") or []
        lines.extend(f"  note: {n}" for n in soft)
        return lines


def _resolve_source(path, split=None) -> Path:
    p = Path(path)
    if split and p.is_dir() and not (p / "manifest.json").exists() and (p / split / "manifest.json").exists():
        p = p / split
    return resolve_manifest_path(p)


def _size_text(hw) -> str:
    return f"{hw[1]}x{hw[0]}"


def check_formats(manifests, names) -> list:
    """Raise MixError naming every clip-format field the sources disagree on; return notes on soft fields."""
    fmts = [m.get("clip_format") or {} for m in manifests]
    problems = []
    for name, f in zip(names, fmts):
        bad = [k for k in FORMAT_KEYS if f.get(k) in (None, "mixed")]
        if "mixed" in f or bad:
            problems.append(f"{name} has no single clip format ({', '.join(bad) or 'mixed'}); "
                            f"reconvert it with one setting")
    if problems:
        raise MixError("; ".join(problems))
    for k in FORMAT_KEYS:
        vals = [f[k] for f in fmts]
        if k == "step_s":
            same = all(abs(float(v) - float(vals[0])) < 1e-9 for v in vals)
        else:
            same = all(json.dumps(v) == json.dumps(vals[0]) for v in vals)
        if same:
            continue
        listing = ", ".join(f"{n} {json.dumps(v) if k != 'image_hw' else _size_text(v)}"
                            for n, v in zip(names, vals))
        msg = f"{k} differs{' (as WxH)' if k == 'image_hw' else ''}: {listing}"
        if k == "image_hw":
            # suggest the size most sources already have (ties: the first source's)
            keyed = [json.dumps(v) for v in vals]
            target = max(keyed, key=lambda v: (keyed.count(v), -keyed.index(v)))
            others = [n for n, v in zip(names, keyed) if v != target]
            msg += (f" (reconvert {', '.join(others)} with `gwdata convert --size "
                    f"{_size_text(json.loads(target))}` to match)")
        problems.append(msg)
    if problems:
        raise MixError("sources disagree on the clip format: " + "; ".join(problems))
    notes = []
    for k in SOFT_FORMAT_KEYS:
        vals = [f.get(k) for f in fmts]
        if len({json.dumps(v) for v in vals}) > 1:
            notes.append(f"{k} differs between sources ({', '.join(f'{n} {v}' for n, v in zip(names, vals))})")
    return notes


def build_mix(manifests, ratio, out, seed: int = 0, epoch_clips=None, epoch_source=None, split=None) -> dict:
    """The mix manifest dict for ``manifests`` (dataset folders or manifest.json paths) mixed at ``ratio``.

    Args:
        manifests: source datasets, in the order of a positional ratio.
        ratio: ``"10:10:1:1"``, ``"openscene=10,..."`` or a list of numbers / Fractions.
        out: where the mix file will be written (source paths are stored relative to its folder).
        seed: permutation seed (non-negative integer).
        epoch_clips: epoch length in clips; or ``epoch_source``: one epoch = one pass over that source;
            neither: the total clips of all sources.
        split: required split of every source (a folder given as source may hold ``<split>/manifest.json``).
    """
    if epoch_clips is not None and epoch_source is not None:
        raise MixError("give --epoch-clips or --epoch-source, not both")
    if not manifests:
        raise MixError("no source manifests given")
    seed = int(seed)
    if not 0 <= seed < 1 << 63:
        raise MixError("--seed must be between 0 and 2**63-1")
    out = Path(out).absolute()
    paths = [_resolve_source(p, split).absolute() for p in manifests]
    seen = {}
    for p in paths:
        rp = p.resolve()
        if rp in seen:
            raise MixError(f"manifest given twice ({seen[rp]} and {p})")
        seen[rp] = p
    loaded = [load_manifest(p) for p in paths]
    names = [str(m["source"]) for m in loaded]
    splits = [str(m["split"]) for m in loaded]
    if split is not None:
        wrong = [f"{n} ({p}) is {s}" for n, p, s in zip(names, paths, splits) if s != split]
        if wrong:
            raise MixError(f"not split {split!r}: " + "; ".join(wrong))
    elif len(set(splits)) > 1:
        raise MixError("sources come from different splits (" + ", ".join(f"{n} {s}" for n, s in
                                                                           zip(names, splits)) +
                       "); pass --split to say which one is meant")
    clips = []
    for m, p in zip(loaded, paths):
        n = int(m["index"]["rows"])
        if n <= 0:
            raise MixError("dataset has no clips", p)
        clips.append(n)
    notes = check_formats(loaded, names)
    fracs = parse_ratio(ratio, names) if isinstance(ratio, str) else [Fraction(r) for r in ratio]
    if len(fracs) != len(names):
        raise MixError(f"{len(fracs)} ratio parts for {len(names)} sources")
    if any(f <= 0 for f in fracs):
        raise MixError("ratio parts must be positive")
    ints, exact = integer_ratio(fracs)
    R = sum(ints)
    labels = build_period(ints)
    if epoch_source is not None:
        key = str(epoch_source).casefold()
        hits = [i for i, n in enumerate(names) if n.casefold() == key]
        if len(hits) != 1:
            raise MixError(f"--epoch-source {epoch_source!r} " + ("matches several sources" if hits else
                           f"is not a source here (sources: {', '.join(names)})"))
        s = hits[0]
        # the shortest epoch holding every clip of s once: the position after the L_s-th occurrence of s
        m, i = divmod(clips[s] - 1, ints[s])
        N = m * R + int(np.flatnonzero(labels == s)[i]) + 1
        defined_by = f"source:{names[s]}"
    elif epoch_clips is not None:
        N = int(epoch_clips)
        if N <= 0:
            raise MixError("--epoch-clips must be positive")
        defined_by = "clips"
    else:
        N = sum(clips)
        defined_by = "all_clips"
    total = sum(fracs)
    base = out.parent
    fmt0 = dict(loaded[0]["clip_format"])
    clip_format = {k: fmt0.get(k) for k in FORMAT_KEYS}
    for k in SOFT_FORMAT_KEYS:
        vals = {json.dumps(m["clip_format"].get(k)) for m in loaded}
        clip_format[k] = json.loads(vals.pop()) if len(vals) == 1 else "mixed"
    doc = {
        "schema_version": MIX_SCHEMA,
        "sources": [{"name": n, "manifest": Path(os.path.relpath(p, base)).as_posix(), "sha256": file_sha256(p),
                     "clips": c, "split": sp, "depth_kind": m["clip_format"].get("depth_kind"),
                     "ego_origin": m["clip_format"].get("ego_origin")}
                    for n, p, c, sp, m in zip(names, paths, clips, splits, loaded)],
        "ratio": ints,
        "period": R,
        "weights": [r / R for r in ints],
        "weights_exact": [str(Fraction(r, R)) for r in ints],
        "requested_weights": [str(f / total) for f in fracs],
        "ratio_exact": exact,
        "seed": seed,
        "epoch": {"clips": N, "defined_by": defined_by},
        "clip_format": clip_format,
        "split": splits[0],
    }
    if notes:
        doc["format_notes"] = notes
    mix = Mix(doc)
    doc["epoch"]["per_source"] = mix.per_epoch
    doc["epoch"]["passes"] = [round(c / L, 6) for c, L in zip(mix.per_epoch, clips)]
    return doc


def write_mix(manifests, ratio, out, **kwargs) -> "Mix":
    """Build the mix manifest (see :func:`build_mix`), write it atomically to ``out``, return the loaded Mix."""
    doc = build_mix(manifests, ratio, out, **kwargs)
    write_json_atomic(out, doc)
    return load_mix(out)


def load_mix(path, verify: bool = False) -> Mix:
    """Read a mix manifest. ``verify``: also check every source manifest's sha256 (raises MixError)."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise MixError(f"cannot read mix manifest ({e.strerror or e})", p) from None
    try:
        doc = json.loads(data)
    except ValueError as e:
        raise MixError(f"mix manifest is not valid JSON ({e})", p) from None
    mix = Mix(doc, path=p, sha256=hashlib.sha256(data).hexdigest())
    if verify:
        mix.verify_sources()
    return mix


def schedule(mix_path, epoch: int, start: int, stop: int):
    """Global epoch positions ``[start, stop)`` -> (source position in the mix manifest, clip index) int64 arrays.

    A pure function of the mix manifest, the epoch and the positions (see the module docstring).
    """
    mix = mix_path if isinstance(mix_path, Mix) else load_mix(mix_path)
    return mix.schedule(epoch, start, stop)


# --------------------------------------------------------------------------------------------------------------
# Collation


def _batch_tensor(arrays):
    """Stack numpy arrays into one torch tensor; inside a DataLoader worker, straight into shared memory (so
    handing the batch to the main process needs no further copy)."""
    import torch
    from torch.utils.data import get_worker_info

    first = arrays[0]
    shape = (len(arrays),) + first.shape
    if get_worker_info() is not None:
        try:
            proto = torch.from_numpy(np.ascontiguousarray(first).reshape(-1)[:0])
            storage = proto._typed_storage()._new_shared(int(np.prod(shape)))
            out = proto.new(storage).resize_(shape)
            np.stack(arrays, out=out.numpy())
            return out
        except (AttributeError, RuntimeError, TypeError):  # private torch API moved: fall back to a copy
            pass
    return torch.from_numpy(np.stack(arrays))


def collate(clips):
    """List of clip dicts -> one dict of batched torch tensors.

    Arrays are stacked along a new first axis (dtypes kept); ``meta`` becomes a list of dicts; ``agents``
    becomes {"boxes": (B, 9, Nmax, 7), "valid": (B, 9, Nmax) with False padding, "track_ids": list of lists}.
    """
    import torch

    clips = list(clips)
    if not clips:
        raise ValueError("cannot collate an empty batch")
    out = {"meta": [c["meta"] for c in clips]}
    for k in clipfmt.CLIP_KEYS:
        if k in ("meta", "agents") or k not in clips[0]:
            continue
        arrays = [np.asarray(c[k]) for c in clips]
        shapes = {a.shape for a in arrays}
        if len(shapes) > 1:
            raise ValueError(f"cannot collate {k!r}: shapes differ {sorted(shapes)}")
        out[k] = _batch_tensor(arrays)
    if "agents" in clips[0]:
        ag = [c["agents"] for c in clips]
        n = max((a["boxes"].shape[1] for a in ag), default=0)
        T = ag[0]["boxes"].shape[0]
        boxes = np.zeros((len(ag), T, n, 7), np.float32)
        valid = np.zeros((len(ag), T, n), bool)
        for i, a in enumerate(ag):
            m = a["boxes"].shape[1]
            boxes[i, :, :m] = a["boxes"]
            valid[i, :, :m] = a["valid"]
        out["agents"] = {"boxes": torch.from_numpy(boxes), "valid": torch.from_numpy(valid),  # small
                         "track_ids": [[str(t) for t in a["track_ids"]] for a in ag]}
    return out


# --------------------------------------------------------------------------------------------------------------
# The loader


def _dist_rank_world():
    try:
        import torch.distributed as dist

        if dist.is_available() and dist.is_initialized():
            return dist.get_rank(), dist.get_world_size()
    except ImportError:  # pragma: no cover
        pass
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))


class _MixDatasetBase:
    """The mix as a torch IterableDataset of per-rank collated batches.

    Use ``ds.dataloader(num_workers=k)`` (or ``DataLoader(ds, batch_size=None, num_workers=k)``, but then the
    consumed counter is not advanced). Every rank gets ``(N - consumed) // (world_size * batch_size)`` batches.

    Args:
        mix_path: a mix manifest written by ``gwdata mix``.
        epoch: the epoch to iterate (``set_epoch`` changes it).
        rank, world_size: default from torch.distributed when initialised, else RANK / WORLD_SIZE, else 0 / 1.
        fields, frames: what to decode, as in :func:`gwdata.open_dataset` (e.g. ``fields=["meta", "depth",
            "rel_pose"], frames={"depth": "obs"}``).
        batch_size: clips per rank and batch.
        collate_fn: applied to each batch's list of clip dicts (default :func:`collate`; None: yield the list).
    Each clip's ``meta`` gains ``mix_source`` (source name), ``mix_epoch`` and ``mix_position`` (its global
    position in the epoch); ``meta["key"]`` and ``meta["source"]`` name the clip.
    """

    def __init__(self, mix_path, epoch: int = 0, rank=None, world_size=None, fields=None, frames=None,
                 batch_size: int = 32, collate_fn=collate, verify: bool = True):
        from .dataset import open_dataset

        super().__init__()
        self.mix = load_mix(mix_path)
        paths = self.mix.verify_sources() if verify else self.mix.source_paths()
        drank, dworld = _dist_rank_world()
        self.rank = drank if rank is None else int(rank)
        self.world_size = dworld if world_size is None else int(world_size)
        if self.world_size < 1 or not 0 <= self.rank < self.world_size:
            raise ValueError(f"rank {self.rank} outside world size {self.world_size}")
        self.batch_size = int(batch_size)
        if self.batch_size < 1:
            raise ValueError("batch_size must be positive")
        self.global_batch = self.world_size * self.batch_size
        if self.mix.epoch_clips < self.global_batch:
            raise ValueError(f"the epoch ({self.mix.epoch_clips} clips) is shorter than one global batch "
                             f"({self.world_size} x {self.batch_size})")
        self.fields, self.frames = fields, frames
        self.collate_fn = collate_fn
        self.datasets = [open_dataset(p, fields=fields, frames=frames) for p in paths]
        for ds, src, n in zip(self.datasets, self.mix.sources, self.mix.clips):
            if len(ds) != n:
                raise MixError(f"source {src['name']!r} has {len(ds)} clips, the mix says {n}", self.mix.path)
        self.epoch = int(epoch)
        self.consumed_samples = 0

    # -- sizes and state ---------------------------------------------------------------------------------
    @property
    def batches_per_epoch(self) -> int:
        return self.mix.global_batches(self.global_batch)

    def __len__(self) -> int:
        """Batches left in the current epoch on this rank."""
        return self.mix.global_batches(self.global_batch, self.consumed_samples)

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch; switching to a different epoch restarts it at position 0 (same epoch: no-op)."""
        if int(epoch) != self.epoch:
            self.epoch = int(epoch)
            self.consumed_samples = 0

    def state_dict(self) -> dict:
        return {"schema_version": STATE_SCHEMA, "mix_sha256": self.mix.sha256, "epoch": self.epoch,
                "consumed_samples": self.consumed_samples, "world_size": self.world_size,
                "batch_size": self.batch_size}

    def load_state_dict(self, state: dict) -> None:
        """Resume where ``state`` stopped. Refuses a state of a different mix manifest.

        World size / batch size may differ from the saved run: the rest of the epoch is then cut into the new
        global batches starting at ``consumed_samples``.
        """
        if state.get("schema_version") != STATE_SCHEMA:
            raise ValueError(f"not a {STATE_SCHEMA} state")
        if state.get("mix_sha256") != self.mix.sha256:
            raise ValueError(f"this state belongs to another mix manifest (sha256 {str(state.get('mix_sha256'))[:12]}"
                             f"... vs {self.mix.sha256[:12]}...)")
        consumed = int(state["consumed_samples"])
        if not 0 <= consumed <= self.mix.epoch_clips:
            raise ValueError(f"consumed_samples {consumed} outside the epoch (0..{self.mix.epoch_clips})")
        self.epoch = int(state["epoch"])
        self.consumed_samples = consumed

    # -- reading -------------------------------------------------------------------------------------------
    def local_positions(self, b: int, consumed=None) -> np.ndarray:
        """Epoch positions of this rank's ``b``-th batch counted from ``consumed`` (default: the current)."""
        start = (self.consumed_samples if consumed is None else int(consumed)) + int(b) * self.global_batch \
            + self.rank * self.batch_size
        return np.arange(start, start + self.batch_size, dtype=np.int64)

    def _read(self, epoch: int, positions: np.ndarray) -> list:
        src, idx = self.mix.schedule(epoch, int(positions[0]), int(positions[-1]) + 1)
        out = []
        for pos, s, i in zip(positions.tolist(), src.tolist(), idx.tolist()):
            c = self.datasets[s][i]
            c["meta"]["mix_source"] = self.mix.names[s]
            c["meta"]["mix_epoch"] = epoch
            c["meta"]["mix_position"] = pos
            out.append(c)
        return out

    def clip_at(self, position: int, epoch=None) -> dict:
        """Map-style access: the decoded clip at global ``position`` of ``epoch`` (default: the current)."""
        e = self.epoch if epoch is None else int(epoch)
        return self._read(e, np.array([int(position)], np.int64))[0]

    def batch_at(self, b: int, epoch=None, consumed: int = 0):
        """This rank's ``b``-th batch of ``epoch`` counted from ``consumed`` (collated with collate_fn)."""
        e = self.epoch if epoch is None else int(epoch)
        clips = self._read(e, self.local_positions(b, consumed))
        return self.collate_fn(clips) if self.collate_fn is not None else clips

    def __iter__(self):
        from torch.utils.data import get_worker_info

        info = get_worker_info()
        wid, nw = (0, 1) if info is None else (info.id, info.num_workers)
        epoch, consumed = self.epoch, self.consumed_samples
        for b in range(wid, self.mix.global_batches(self.global_batch, consumed), nw):
            yield self.batch_at(b, epoch, consumed)

    def dataloader(self, num_workers: int = 0, **kwargs) -> "MixLoader":
        """A DataLoader over this dataset that keeps ``consumed_samples`` right in the calling process."""
        return MixLoader(self, num_workers=num_workers, **kwargs)

    def __repr__(self):
        return (f"MixDataset({', '.join(self.mix.names)}; rank {self.rank}/{self.world_size}, batch "
                f"{self.batch_size}, epoch {self.epoch}, consumed {self.consumed_samples})")


def _make_mix_dataset():
    from torch.utils.data import IterableDataset

    return type("MixDataset", (_MixDatasetBase, IterableDataset),
                {"__doc__": _MixDatasetBase.__doc__, "__module__": __name__, "__qualname__": "MixDataset"})


def __getattr__(name):
    # MixDataset subclasses torch's IterableDataset; it is made on first use so that importing gwdata.mix (and
    # running `gwdata mix`) does not import torch.
    if name == "MixDataset":
        cls = globals()["MixDataset"] = _make_mix_dataset()
        return cls
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class MixLoader:
    """DataLoader wrapper: iterating yields the remaining batches of the current epoch, counting each batch as
    consumed when it is handed out; after the last batch the dataset moves to the next epoch (position 0).

    ``state_dict()`` / ``load_state_dict()`` / ``set_epoch()`` / ``len()`` forward to the dataset. Not
    persistent workers (their dataset copies would not see the new epoch or position), always in order.
    """

    def __init__(self, dataset: "MixDataset", num_workers: int = 0, **kwargs):
        from torch.utils.data import DataLoader

        if kwargs.pop("persistent_workers", False):
            raise ValueError("MixLoader does not support persistent_workers (workers would keep a stale epoch)")
        if kwargs.get("batch_size", None) is not None or "sampler" in kwargs or "shuffle" in kwargs:
            raise ValueError("MixDataset batches itself: leave batch_size/sampler/shuffle unset")
        if kwargs.get("in_order", True) is not True:
            raise ValueError("MixLoader needs in_order=True (the stream order is the resumption state)")
        kwargs.pop("batch_size", None)
        self.dataset = dataset
        self.num_workers = int(num_workers)
        self._loader_kwargs = dict(kwargs)
        self._DataLoader = DataLoader

    def __iter__(self):
        ds = self.dataset
        loader = self._DataLoader(ds, batch_size=None, num_workers=self.num_workers, **self._loader_kwargs)
        epoch = ds.epoch
        for batch in loader:
            ds.consumed_samples += ds.global_batch
            yield batch
        if ds.epoch == epoch:
            ds.epoch = epoch + 1
            ds.consumed_samples = 0

    def __len__(self) -> int:
        return len(self.dataset)

    def set_epoch(self, epoch: int) -> None:
        self.dataset.set_epoch(epoch)

    def state_dict(self) -> dict:
        return self.dataset.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.dataset.load_state_dict(state)
