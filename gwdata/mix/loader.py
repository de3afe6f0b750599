"""The training loader: :class:`MixDataset` (a torch IterableDataset of per-rank batches, made on first use so that
importing this module does not import torch) and :class:`MixLoader` (a DataLoader keeping the resumption state)."""

from __future__ import annotations

import os

import numpy as np

from ..errors import CorruptClip, GwdataError
from .collation import collate
from .errors import MixError
from .manifest import load_mix

STATE_SCHEMA = "gwdata.mixstate/1"
FILLER_TRIES = 64  # neighbouring clips tried for a batch whose every clip is corrupt


class _WorkerFailure:
    """What a DataLoader worker hands :class:`MixLoader` instead of raising: the error's one line (raised again in
    the main process as GwdataError, so the console shows that line, not a worker traceback)."""

    def __init__(self, line: str):
        self.line = line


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
    consumed counter is not advanced). Every rank gets ``ceil((N - consumed) / (world_size * batch_size))``
    batches and every epoch position is served exactly once: the last batch of an epoch is a tail batch that may
    be smaller than ``batch_size`` (see :meth:`Mix.batch_positions`); where it holds fewer positions than there
    are ranks, the ranks left over get one padding clip each, flagged ``meta["mix_padding"]`` (mask it out of the
    loss).

    Args:
        mix_path: a mix manifest written by ``gwdata mix``.
        epoch: the epoch to iterate (``set_epoch`` changes it).
        rank, world_size: default from torch.distributed when initialised, else RANK / WORLD_SIZE, else 0 / 1.
        fields, frames: what to decode, as in :func:`gwdata.open_dataset` (e.g. ``fields=["meta", "depth",
            "rel_pose"], frames={"depth": "obs"}``).
        batch_size: clips per rank and batch.
        collate_fn: applied to each batch's list of clip dicts (default :func:`collate`; None: yield the list).
        skip_corrupt: a clip that fails its CRC32 check or decode (:class:`gwdata.errors.CorruptClip`) is
            skipped instead of raising: its slot holds a copy of another clip of the batch (or of a neighbouring
            clip of its source) flagged ``mix_padding`` (weight 0, like tail padding) with ``meta["mix_skipped"]``
            = the error's record (shard, tar member, clip, frame, reason, plus ``line``, ``source``, ``index``,
            ``epoch``, ``position`` and ``padding``). The schedule and every other clip are unchanged.
    Each clip's ``meta`` gains ``mix_source`` (source name), ``mix_epoch``, ``mix_position`` (its global
    position in the epoch) and ``mix_padding`` (True only for tail padding, a repeat of an epoch position
    served elsewhere); ``meta["key"]`` and ``meta["source"]`` name the clip.
    """

    def __init__(self, mix_path, epoch: int = 0, rank=None, world_size=None, fields=None, frames=None,
                 batch_size: int = 32, collate_fn=collate, verify: bool = True, skip_corrupt: bool = False):
        from ..dataset import open_dataset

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
        self.fields, self.frames = fields, frames
        self.collate_fn = collate_fn
        self.skip_corrupt = bool(skip_corrupt)
        self._one_line_errors = False  # set by MixLoader: worker errors travel as their one line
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
        """Batches left in the current epoch on this rank (the same on every rank; a tail batch counts as one)."""
        return self.mix.global_batches(self.global_batch, self.consumed_samples)

    def batch_samples(self, consumed=None) -> int:
        """Epoch positions one global batch starting at ``consumed`` (default: the current) serves: ``G``, or
        the tail's size for the epoch's last batch (what ``consumed_samples`` advances by)."""
        c = self.consumed_samples if consumed is None else int(consumed)
        return max(0, min(self.global_batch, self.mix.epoch_clips - c))

    def plan_lines(self) -> list:
        """The mix plan for this world size and batch size (batches per epoch, the tail batch)."""
        return self.mix.plan_lines(self.world_size, self.batch_size)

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
        """Epoch positions of this rank's ``b``-th batch counted from ``consumed`` (default: the current);
        see :meth:`local_batch` for whether they are padding."""
        return self.local_batch(b, consumed)[0]

    def local_batch(self, b: int, consumed=None):
        """(positions, padding) of this rank's ``b``-th batch counted from ``consumed`` (default: the current)."""
        c = self.consumed_samples if consumed is None else int(consumed)
        return self.mix.batch_positions(self.world_size, self.batch_size, self.rank, b, c)

    def _read(self, epoch: int, positions: np.ndarray, padding: bool = False) -> list:
        # positions are always one contiguous range
        src, idx = self.mix.schedule(epoch, int(positions[0]), int(positions[-1]) + 1)
        out, bad = [], []
        for pos, s, i in zip(positions.tolist(), src.tolist(), idx.tolist()):
            try:
                c = self.datasets[s][i]
            except CorruptClip as e:
                if not self.skip_corrupt:
                    raise
                bad.append((len(out), dict(e.record, line=str(e), source=self.mix.names[s], index=i, epoch=epoch,
                                           position=pos, padding=padding)))
                out.append(None)
                continue
            c["meta"]["mix_source"] = self.mix.names[s]
            c["meta"]["mix_epoch"] = epoch
            c["meta"]["mix_position"] = pos
            c["meta"]["mix_padding"] = padding
            out.append(c)
        if bad:
            filler = next((c for c in out if c is not None), None) or self._neighbour(epoch, int(src[0]),
                                                                                      int(idx[0]))
            for j, rec in bad:
                out[j] = dict(filler, meta=dict(filler["meta"], mix_padding=True, mix_position=rec["position"],
                                                mix_skipped=rec))
        return out

    def _neighbour(self, epoch: int, s: int, i: int) -> dict:
        """A readable clip near clip ``i`` of source ``s`` (the filler of a batch whose every clip is corrupt)."""
        ds = self.datasets[s]
        for k in range(1, min(len(ds), FILLER_TRIES + 1)):
            try:
                c = ds[(i + k) % len(ds)]
            except CorruptClip:
                continue
            c["meta"].update(mix_source=self.mix.names[s], mix_epoch=epoch)
            return c
        raise GwdataError(f"clip {ds.keys[i]} and the {min(len(ds) - 1, FILLER_TRIES)} clips after it are all "
                          f"corrupt; run gwdata manifest verify {ds.folder}", self.mix.path)

    def clip_at(self, position: int, epoch=None) -> dict:
        """Map-style access: the decoded clip at global ``position`` of ``epoch`` (default: the current)."""
        e = self.epoch if epoch is None else int(epoch)
        return self._read(e, np.array([int(position)], np.int64))[0]

    def batch_at(self, b: int, epoch=None, consumed: int = 0):
        """This rank's ``b``-th batch of ``epoch`` counted from ``consumed`` (collated with collate_fn)."""
        e = self.epoch if epoch is None else int(epoch)
        clips = self._read(e, *self.local_batch(b, consumed))
        return self.collate_fn(clips) if self.collate_fn is not None else clips

    def __iter__(self):
        from torch.utils.data import get_worker_info

        info = get_worker_info()
        wid, nw = (0, 1) if info is None else (info.id, info.num_workers)
        epoch, consumed = self.epoch, self.consumed_samples
        for b in range(wid, self.mix.global_batches(self.global_batch, consumed), nw):
            try:
                batch = self.batch_at(b, epoch, consumed)
            except (GwdataError, OSError) as e:
                if info is None or not self._one_line_errors:
                    raise
                yield _WorkerFailure(str(e))  # a worker's raise would reach the console as a traceback
                return
            yield batch

    def dataloader(self, num_workers: int = 0, **kwargs) -> "MixLoader":
        """A DataLoader over this dataset that keeps ``consumed_samples`` right in the calling process."""
        return MixLoader(self, num_workers=num_workers, **kwargs)

    def __repr__(self):
        return (f"MixDataset({', '.join(self.mix.names)}; rank {self.rank}/{self.world_size}, batch "
                f"{self.batch_size}, epoch {self.epoch}, consumed {self.consumed_samples})")


def _make_mix_dataset():
    from torch.utils.data import IterableDataset

    return type("MixDataset", (_MixDatasetBase, IterableDataset),
                {"__doc__": _MixDatasetBase.__doc__, "__module__": __package__, "__qualname__": "MixDataset"})


def __getattr__(name):
    # MixDataset subclasses torch's IterableDataset; it is made on first use so that importing gwdata.mix (and
    # running `gwdata mix`) does not import torch. Its __module__ is the package, gwdata.mix, whose __getattr__
    # forwards here: its repr and pickled name (spawn workers) stay gwdata.mix.MixDataset.
    if name == "MixDataset":
        cls = globals()["MixDataset"] = _make_mix_dataset()
        return cls
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class MixLoader:
    """DataLoader wrapper: iterating yields the remaining batches of the current epoch, counting each batch's
    global positions (``G``, or the tail's size) as consumed when it is handed out; after the last batch the
    dataset moves to the next epoch (position 0).

    An error in a worker (a GwdataError or OSError, e.g. a corrupt clip without ``skip_corrupt``) is raised
    here as a GwdataError with the error's one line, as with ``num_workers=0``, not as a worker traceback.

    ``state_dict()`` / ``load_state_dict()`` / ``set_epoch()`` / ``len()`` forward to the dataset. Not
    persistent workers (their dataset copies would not see the new epoch or position), always in order.
    """

    def __init__(self, dataset: _MixDatasetBase, num_workers: int = 0, **kwargs):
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
        ds._one_line_errors = True
        loader = self._DataLoader(ds, batch_size=None, num_workers=self.num_workers, **self._loader_kwargs)
        epoch = ds.epoch
        for batch in loader:
            if isinstance(batch, _WorkerFailure):
                raise GwdataError(batch.line)
            ds.consumed_samples += ds.batch_samples()  # G, or the tail's size for the last batch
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
