"""``gwdata.open_dataset``: random access and stored-order iteration over a converted dataset folder."""

from __future__ import annotations

import zipfile
from pathlib import Path

import cv2

import numpy as np
import pyarrow.compute as pc

from . import clip as clipfmt
from .errors import GwdataError
from .manifest import load_index, load_manifest
from .shards import RangeReader


class ClipDataset:
    """A converted dataset: ``len(ds)``, ``ds[i]`` (clip dict), iteration in stored order, ``ds.index``.

    Reads go straight to each member's byte range through the per-clip index, so a reader pays only for the
    members its ``fields`` and ``frames`` need (e.g. ``fields=["meta"]`` reads one small JSON per clip).
    Safe to use from DataLoader workers: file handles are per process.
    """

    def __init__(self, path, fields=None, frames=None):
        self.manifest = load_manifest(path)
        self.folder = Path(self.manifest["_path"]).parent
        self.fields = clipfmt.normalize_fields(fields)
        self.frames = clipfmt.check_frames(frames)
        self.index = load_index(self.manifest)
        self._reader = RangeReader()
        shard_col = self.index.column("shard").to_pylist()
        self._shard_names = sorted(set(shard_col))
        lookup = {s: k for k, s in enumerate(self._shard_names)}
        self._shard_codes = np.array([lookup[s] for s in shard_col], dtype=np.int32)
        self._shard_paths = [str(self.folder / s) for s in self._shard_names]
        names = self.index.column("member_names").combine_chunks()
        self._row_start = names.offsets.to_numpy()
        # member names repeat in every clip: keep one small vocabulary and an int code per member, so a
        # million-clip index costs a few arrays instead of millions of Python strings in every worker
        coded = pc.dictionary_encode(names.values)
        self._vocab = coded.dictionary.to_pylist()
        self._name_codes = coded.indices.to_numpy()
        fmt = self.manifest["clip_format"]
        counts = {"n_obs": fmt.get("n_obs"), "n_fut": fmt.get("n_fut")}
        if self.index.num_rows and not all(isinstance(v, int) for v in counts.values()):
            raise GwdataError("manifest clip_format lacks n_obs/n_fut (mixed frame counts)", self.manifest["_path"])
        wanted = clipfmt.member_filter(self.fields, self.frames, counts) if self.index.num_rows else bool
        self._wanted_codes = np.array([wanted(n) for n in self._vocab], dtype=bool)
        self._offsets = self.index.column("member_offsets").combine_chunks().values.to_numpy()
        self._sizes = self.index.column("member_sizes").combine_chunks().values.to_numpy()
        self.keys = self.index.column("key").to_pylist()

    def __len__(self) -> int:
        return len(self.keys)

    def read_members(self, i: int) -> dict:
        """Raw bytes of the members clip ``i``'s decode needs, keyed by member name."""
        if not 0 <= i < len(self):
            raise IndexError(i)
        path = self._shard_paths[self._shard_codes[i]]
        out = {}
        for j in range(self._row_start[i], self._row_start[i + 1]):
            code = self._name_codes[j]
            if self._wanted_codes[code]:
                out[self._vocab[code]] = self._reader.read(path, int(self._offsets[j]), int(self._sizes[j]))
        return out

    def __getitem__(self, i: int) -> dict:
        i = int(i)
        if i < 0:
            i += len(self)
        members = self.read_members(i)
        try:
            return clipfmt.decode_clip(members, fields=self.fields, frames=self.frames)
        except (ValueError, KeyError, OSError, zipfile.BadZipFile, cv2.error) as e:
            raise GwdataError(f"clip {self.keys[i]} cannot be decoded ({type(e).__name__}: {e}); "
                              "run gwdata manifest verify on this dataset",
                              self._shard_paths[self._shard_codes[i]]) from None

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]

    def shard_paths(self) -> list:
        """Absolute shard paths in manifest order (e.g. for plain ``webdataset.WebDataset``)."""
        return [str(self.folder / s["path"]) for s in self.manifest["shards"]]

    def __repr__(self):
        m = self.manifest
        return f"ClipDataset({m['source']}/{m['split']}, {len(self)} clips, {len(m['shards'])} shards)"


def open_dataset(path, fields=None, frames=None) -> ClipDataset:
    """Open a converted dataset folder (or its manifest.json).

    Args:
        path: dataset folder or path of its ``manifest.json``.
        fields: clip keys to decode (default: all of :data:`gwdata.clip.CLIP_KEYS`); ``meta`` is always included.
        frames: optional {"images"|"depth"|"points": "all"|"obs"|"fut"|[indices]} to decode only some frames of
            the per-frame fields (the arrays then hold just those frames).
    Returns:
        A :class:`ClipDataset`.
    """
    return ClipDataset(path, fields=fields, frames=frames)
