"""The mix manifest as loaded: :class:`Mix` (counts, schedule, plan), :func:`load_mix` and :func:`schedule`."""

from __future__ import annotations

import hashlib
import json
import os
import posixpath
from fractions import Fraction
from pathlib import Path

import numpy as np

from ..errors import GwdataError
from ..paths import relative
from ..shards import file_sha256
from .errors import MixError
from .permutation import permute, round_keys, source_key
from .ratio import MAX_PERIOD, build_period

MIX_SCHEMA = "gwdata.mix/1"
_CHUNK = 1 << 16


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
        self._keys = [source_key(self.seed, s) for s in range(self.k)]
        self.per_epoch = [self.count(s, self.epoch_clips) for s in range(self.k)]
        self.weights = [Fraction(r, self.period) for r in self.ratio]
        if self.path is not None:
            self.source_paths()  # refuse bad stored paths when the file is read, not when a worker opens them

    # -- counting ------------------------------------------------------------------------------------------
    def count(self, s: int, n: int) -> int:
        """Occurrences of source ``s`` among the first ``n`` positions of an epoch."""
        m, t = divmod(int(n), self.period)
        return m * self.ratio[s] + int(np.searchsorted(self._pos[s], t))

    def source_paths(self) -> list:
        """Each source's manifest.json, from the paths stored relative to the mix file.

        A mix file usually sits beside its datasets, not above them (``manifests/x.mix.json`` naming
        ``../out/nuscenes/manifest.json``), so a stored path may climb with ``..``; it must be relative and name a
        ``manifest.json``, whose own shard paths :func:`gwdata.manifest.load_manifest` confines to its folder, and
        whose sha256 :meth:`verify_sources` checks. Anything else is a MixError naming the mix file.
        """
        base = self.path.parent if self.path is not None else Path(".")
        out = []
        for src in self.sources:
            rel = relative(src.get("manifest"), self.path, f"source {src.get('name')!r} manifest", error=MixError)
            if posixpath.basename(rel) != "manifest.json":
                raise MixError(f"source {src.get('name')!r} manifest {rel!r} is not a manifest.json", self.path)
            out.append(Path(os.path.normpath(base / rel)))
        return out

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
            keys = cache[(s, p)] = [t[0] for t in round_keys(self._keys[s], [p])]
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
                table = round_keys(key, np.arange(p, p + P, dtype=np.int64))
                cols = [t[:, None] for t in table]
                parts.append(permute(np.arange(L, dtype=np.uint32)[None, :], L, cols).reshape(-1))
                a += P * L
            else:  # (part of) one pass
                q1 = min(L, q0 + a1 - a)
                keys = self._pass_keys(s, p)
                parts.append(permute(np.arange(q0, q1, dtype=np.uint32), L, keys))
                a += q1 - q0
        if not parts:
            return np.zeros(0, np.int64)
        return (parts[0] if len(parts) == 1 else np.concatenate(parts)).astype(np.int64)

    def global_batches(self, global_batch: int, consumed: int = 0) -> int:
        """Global batches left in an epoch after ``consumed`` positions: the whole ones, plus one tail batch when
        ``global_batch`` does not divide the positions left (nothing is dropped)."""
        left = max(0, self.epoch_clips - int(consumed))
        return -(-left // int(global_batch))

    def tail_size(self, global_batch: int, consumed: int = 0) -> int:
        """Positions in the epoch's tail batch after ``consumed`` (0: no tail batch, every batch is whole)."""
        return max(0, self.epoch_clips - int(consumed)) % int(global_batch)

    def batch_positions(self, world_size: int, batch_size: int, rank: int, b: int, consumed: int = 0):
        """Epoch positions of rank ``rank``'s ``b``-th batch counted from ``consumed``, and whether it is padding.

        Whole global batches of ``G = world_size * batch_size`` positions give rank r the slice
        ``[r * batch_size, (r + 1) * batch_size)``. The tail batch (the ``T = (N - consumed) % G`` last positions)
        is split into contiguous pieces of ``T // world_size`` or one more (the larger ones to the lower ranks).
        When ``T < world_size`` the ranks ``r >= T`` would get nothing: their tail batch is one repeat of
        position ``(r - T) % N``, the epoch's first positions, returned with ``padding=True``.
        """
        W, B, r, b, c = int(world_size), int(batch_size), int(rank), int(b), int(consumed)
        G = W * B
        if not 0 <= r < W or B < 1:
            raise ValueError(f"rank {r} outside world size {W}, or batch size {B} < 1")
        n_batches = self.global_batches(G, c)
        if not 0 <= b < n_batches:
            raise IndexError(f"batch {b} outside the {n_batches} batches left after position {c}")
        full = (self.epoch_clips - c) // G
        if b < full:
            start = c + b * G + r * B
            return np.arange(start, start + B, dtype=np.int64), False
        T = self.tail_size(G, c)
        q, m = divmod(T, W)
        size = q + (r < m)
        if size == 0:
            p = (r - T) % self.epoch_clips
            return np.arange(p, p + 1, dtype=np.int64), True
        start = self.epoch_clips - T + r * q + min(r, m)
        return np.arange(start, start + size, dtype=np.int64), False

    def loader_lines(self, world_size=None, batch_size=None) -> list:
        """Plan lines on how the loader cuts an epoch (for one world size and batch size, when given)."""
        N = self.epoch_clips
        if world_size is None or batch_size is None:
            return [f"  loader: an epoch is ceil({N} / G) batches per rank, G = world_size x batch_size, and nothing",
                    f"          is dropped: when G does not divide {N}, the last is a tail batch of the {N} mod G "
                    f"positions left,",
                    "          split over the ranks (a rank left without one gets 1 padding clip, meta mix_padding)"]
        W, B = int(world_size), int(batch_size)
        G = W * B
        T = self.tail_size(G)
        n = self.global_batches(G)

        def ranks(a, b):
            return f"rank {a}" if a == b else f"ranks {a}-{b}"

        head = f"  loader: world size {W} x batch {B} = {G}: {n} batch{'es' if n != 1 else ''} per rank per epoch, "
        if T == 0:
            return [head + f"no tail batch ({N} is a multiple of {G})"]
        q, m = divmod(T, W)
        if T < W:
            split = f"1 position on {ranks(0, T - 1)}, 1 padding clip (mix_padding) on {ranks(T, W - 1)}"
        elif m == 0:
            split = f"{q} positions per rank"
        else:
            split = f"{q + 1} positions on {ranks(0, m - 1)}, {q} on {ranks(m, W - 1)}"
        return [head + f"the last a tail batch of {T} positions ({split})"]

    def plan_lines(self, world_size=None, batch_size=None) -> list:
        """Human-readable plan: clips per source per epoch, repeats, weights, and how the loader cuts an epoch
        (for ``world_size`` x ``batch_size`` when given: whether there is a tail batch and its size)."""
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
        lines.extend(self.loader_lines(world_size, batch_size))
        return lines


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


def mix_source_paths(path):
    """``[(source name, verified source manifest path)]`` when ``path`` is a mix manifest (told by its
    ``schema_version``), None for anything else (a dataset folder or manifest.json, unreadable or other JSON), so
    that commands taking "a dataset folder or a mix manifest" tell them apart one way."""
    p = Path(path)
    if not p.is_file():
        return None
    try:
        doc = json.loads(p.read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    if not (isinstance(doc, dict) and doc.get("schema_version") == MIX_SCHEMA):
        return None
    mix = load_mix(p)
    return [(n, Path(q)) for n, q in zip(mix.names, mix.verify_sources())]


def named_sources(path) -> list:
    """A command's "dataset folder or mix manifest" argument -> ``[(source name, path)]``: the mix's verified
    sources, or the one dataset named by its manifest's ``source`` (else the folder's name). A missing or unreadable
    path raises one line."""
    from ..dataset import open_dataset

    p = Path(path)
    if not p.exists():
        raise GwdataError("no such dataset folder or mix manifest", p)
    mixed = mix_source_paths(p)
    if mixed is not None:
        return mixed
    return [(str(open_dataset(p, fields=["meta"]).manifest.get("source", p.name)), p)]


def schedule(mix_path, epoch: int, start: int, stop: int):
    """Global epoch positions ``[start, stop)`` -> (source position in the mix manifest, clip index) int64 arrays.

    A pure function of the mix manifest, the epoch and the positions (see the :mod:`gwdata.mix` docstring).
    """
    mix = mix_path if isinstance(mix_path, Mix) else load_mix(mix_path)
    return mix.schedule(epoch, start, stop)
