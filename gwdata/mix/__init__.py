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
so every rank's batch is a contiguous window of the schedule and keeps the mixture. Nothing is dropped: when
``G`` does not divide ``N``, the last global batch is a *tail batch* holding the ``T = N mod G`` remaining
positions, split across the ranks in contiguous pieces of ``T // world_size`` or one more (the larger pieces to
the lower ranks). If ``T < world_size``, ranks ``r >= T`` would get an empty piece; instead their tail batch is
one repeat of position ``r - T`` (the epoch's first positions), flagged ``meta["mix_padding"] = True`` so a
trainer can mask it (every other clip has ``mix_padding = False``). So every rank gets the same number of
batches, ``ceil(N / G)``, and every scheduled position is served exactly once per epoch (padding excepted);
per-rank tail batches may be smaller than ``batch_size``. DataLoader worker ``w`` of ``k`` produces local batches
``w, w+k, ...``; the DataLoader returns worker outputs round-robin, so the stream is the same for every ``k``.
``consumed_samples`` (schedule positions served in the epoch: ``G`` per whole global batch, ``T`` for the tail)
is the whole resumption state; resuming with another world size or batch size cuts the rest of the epoch into
the new global batches from there, with a tail batch of its own.

The package, one module per part: :mod:`~gwdata.mix.ratio` (ratios and the period), :mod:`~gwdata.mix.permutation`
(the keyed permutations), :mod:`~gwdata.mix.manifest` (:class:`Mix`, :func:`load_mix`, :func:`schedule`),
:mod:`~gwdata.mix.build` (:func:`build_mix`, :func:`write_mix`), :mod:`~gwdata.mix.collation` (:func:`collate`) and
:mod:`~gwdata.mix.loader` (:class:`MixDataset`, :class:`MixLoader`).
"""

from __future__ import annotations

from . import loader as _loader
from .build import FORMAT_KEYS, SOFT_FORMAT_KEYS, build_mix, check_formats, write_mix
from .collation import collate
from .errors import MixError
from .loader import STATE_SCHEMA, MixLoader
from .manifest import MIX_SCHEMA, Mix, load_mix, mix_source_paths, named_sources, schedule
from .permutation import FEISTEL_ROUNDS, permute
from .ratio import MAX_PERIOD, build_period, integer_ratio, parse_ratio

__all__ = ["FEISTEL_ROUNDS", "FORMAT_KEYS", "MAX_PERIOD", "MIX_SCHEMA", "SOFT_FORMAT_KEYS", "STATE_SCHEMA", "Mix",
           "MixDataset", "MixError", "MixLoader", "build_mix", "build_period", "check_formats", "collate",
           "integer_ratio", "load_mix", "parse_ratio", "permute", "schedule", "write_mix"]


def __getattr__(name):
    # MixDataset is made by gwdata.mix.loader on first use (it subclasses torch's IterableDataset, and importing
    # gwdata.mix must not import torch); then it is cached here too.
    if name == "MixDataset":
        cls = globals()["MixDataset"] = _loader.MixDataset
        return cls
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
