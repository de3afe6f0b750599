"""``gwdata.open_dataset``: random access, stored-order iteration and segment iteration over a dataset folder.

Every member read is checked against the CRC32 the index stores for it, so a flipped byte in a shard is refused
with the shard, the clip and the member named instead of being served.
"""

from __future__ import annotations

import json
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import cv2

import numpy as np
import pyarrow.compute as pc

from . import clip as clipfmt
from .errors import CorruptClip, GwdataError
from .manifest import load_index, load_manifest
from .segment import SEGMENT_MEMBER, clip_member
from .shards import RangeReader


@dataclass
class SegmentFrames:
    """One segment as :meth:`ClipDataset.iter_segments` yields it: its frames decoded once, and its clips.

    Attributes:
        key: segment key (the shard sample's key). meta: the segment's ``segment.json`` (scene, camera, source,
            split, ``frame_tokens[L]``, ``timestamps_us[L]``, ``image_hw``, availability, its clips).
        indices: dataset indices (``ds[i]``) of the clips inside, in stored order.
        images: uint8 (L, H, W, 3) RGB of every segment frame (zeros where unavailable), or None when the
            fields do not include images. depth: float32 (L, H, W) metres, 0 = unknown, or None when the fields
            include neither depth nor points.
        image_available, depth_available: bool (L,).
    """
    key: str
    shard: str
    meta: dict
    indices: list
    images: object = None
    depth: object = None
    image_available: object = None
    depth_available: object = None
    _dataset: object = field(default=None, repr=False)
    _members: dict = field(default_factory=dict, repr=False)
    _cache: dict = field(default_factory=dict, repr=False)

    def clips(self):
        """Yield (dataset index, clip dict) for the clips of this segment; each clip equals ``ds[i]`` (same
        fields and frames) and is built from the frames already decoded here."""
        ds = self._dataset
        for i in self.indices:
            yield i, ds._decode(i, self._members[i], cache=self._cache)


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
        seg_wanted = clipfmt.member_filter(self.fields, None, counts) if self.index.num_rows else bool
        self._segment_codes = np.array([seg_wanted(n) for n in self._vocab], dtype=bool)
        self._offsets = self.index.column("member_offsets").combine_chunks().values.to_numpy()
        self._sizes = self.index.column("member_sizes").combine_chunks().values.to_numpy()
        self._crc = self.index.column("member_crc32").combine_chunks().values.to_numpy()
        self.keys = self.index.column("key").to_pylist()

    def __len__(self) -> int:
        return len(self.keys)

    def _checked(self, path: str, i: int, name: str, offset: int, size: int, crc: int) -> bytes:
        data = self._reader.read(path, offset, size)
        if zlib.crc32(data) != crc:
            raise self.corrupt_error(i, name, "fails its CRC32 check (the shard is corrupt)")
        return data

    def tar_member(self, i: int, name: str, position=None) -> tuple:
        """(the member's name inside the tar, the clip's frame index or None) of clip ``i``'s member ``name``
        (a clip-local name such as ``f2.jpg``, or ``segment.json``): what a user finds with ``tar tf``.
        ``position``: clip ``i``'s place among its segment's clips, when the caller knows it."""
        seg = self.index.column("segment")[i].as_py()
        if name == SEGMENT_MEMBER:
            return f"{seg}.{name}", None
        frame = clipfmt.frame_index(name)
        if frame is not None:
            a = int(self.index.column("segment_start")[i].as_py())
            stored = clipfmt.image_member(a + frame) if name.endswith(".jpg") else clipfmt.depth_member(a + frame)
            return f"{seg}.{stored}", frame
        # a clip's own members are c<n>.*, n its place among the clips of its segment (contiguous index rows)
        if position is None:
            col, code, first = self.index.column("segment"), self._shard_codes[i], i
            while first > 0 and self._shard_codes[first - 1] == code and col[first - 1].as_py() == seg:
                first -= 1
            position = i - first
        return f"{seg}.{clip_member(position, name)}", None

    def corrupt_error(self, i: int, name, reason: str) -> CorruptClip:
        """The one-line error for clip ``i`` whose member ``name`` (clip-local; None: not located) is damaged."""
        path = self._shard_paths[self._shard_codes[i]]
        if name is None:
            member, frame, where = None, None, ""
        else:
            member, frame = self.tar_member(i, name)
            where = (f" frame {frame}" if frame is not None else "") + f": tar member {member}"
        return CorruptClip(f"clip {self.keys[i]}{where} {reason}; run gwdata manifest verify {self.folder}", path,
                           clip=self.keys[i], member=member, frame=frame, reason=reason)

    def read_members(self, i: int, _wanted=None, _shared=None) -> dict:
        """Raw bytes of the members clip ``i``'s decode needs, keyed by the clip's member names, each one
        checked against its CRC32 (a mismatch raises GwdataError naming the shard, the clip and the member)."""
        if not 0 <= i < len(self):
            raise IndexError(i)
        wanted = self._wanted_codes if _wanted is None else _wanted
        path = self._shard_paths[self._shard_codes[i]]
        out = {}
        for j in range(self._row_start[i], self._row_start[i + 1]):
            code = self._name_codes[j]
            if wanted[code]:
                off, size, crc = int(self._offsets[j]), int(self._sizes[j]), int(self._crc[j])
                # bytes already checked against this very entry (offset, size and CRC: a clip whose index entry
                # disagrees with another's is read and checked on its own)
                data = _shared.get((off, size, crc)) if _shared is not None else None
                if data is None:
                    data = self._checked(path, i, self._vocab[code], off, size, crc)
                    if _shared is not None:
                        _shared[(off, size, crc)] = data
                out[self._vocab[code]] = data
        return out

    def _decode(self, i: int, members: dict, cache=None) -> dict:
        try:
            return clipfmt.decode_clip(members, fields=self.fields, frames=self.frames, cache=cache)
        except (ValueError, KeyError, OSError, zipfile.BadZipFile, cv2.error) as e:
            raise self.corrupt_error(i, clipfmt.undecodable_member(members),
                                f"cannot be decoded ({type(e).__name__}: {' '.join(str(e).split())})") from None

    def __getitem__(self, i: int) -> dict:
        i = int(i)
        if i < 0:
            i += len(self)
        return self._decode(i, self.read_members(i))

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]

    def iter_segments(self):
        """Yield the dataset segment by segment, in stored order, as :class:`SegmentFrames`.

        Each segment's frames are read and decoded once (images if the fields hold ``images``, depth if they
        hold ``depth`` or ``points``), every read is CRC-checked, and ``seg.clips()`` builds each clip from
        them, equal to ``ds[i]``. Suits whole-dataset passes (validation, statistics) that would otherwise
        decode every frame once per clip holding it.
        """
        segs = self.index.column("segment").to_pylist()
        starts = self.index.column("segment_start").to_numpy()
        seg_off = self.index.column("segment_offset").to_numpy()
        seg_size = self.index.column("segment_size").to_numpy()
        seg_crc = self.index.column("segment_crc32").to_numpy()
        want_images = "images" in self.fields
        want_depth = "depth" in self.fields or "points" in self.fields
        i, n = 0, len(self)
        while i < n:
            end = i + 1
            while end < n and segs[end] == segs[i] and self._shard_codes[end] == self._shard_codes[i]:
                end += 1
            path = self._shard_paths[self._shard_codes[i]]
            meta = json.loads(self._checked(path, i, SEGMENT_MEMBER, int(seg_off[i]), int(seg_size[i]),
                                            int(seg_crc[i])))
            shared, members, cache = {}, {}, {}
            for k in range(i, end):
                members[k] = self.read_members(k, _wanted=self._segment_codes, _shared=shared)
            L = len(meta["frame_tokens"])
            H, W = meta["image_hw"]
            seg = SegmentFrames(key=segs[i], shard=self._shard_names[self._shard_codes[i]], meta=meta,
                                indices=list(range(i, end)), _dataset=self, _members=members, _cache=cache,
                                image_available=np.array(meta["image_available"], bool),
                                depth_available=np.array(meta["depth_available"], bool))
            if want_images:
                seg.images = np.zeros((L, H, W, 3), np.uint8)
            if want_depth:
                seg.depth = np.zeros((L, H, W), np.float32)
            try:
                for k in range(i, end):
                    a = int(starts[k])
                    for name, data in members[k].items():
                        if want_images and name.endswith(".jpg"):
                            seg.images[a + int(name[1:-4])] = clipfmt.cached(cache, "jpg", data, clipfmt.decode_jpeg)
                        elif want_depth and name.endswith(".depth.png"):
                            seg.depth[a + int(name[1:-10])] = clipfmt.cached(cache, "png", data,
                                                                            clipfmt.decode_depth_png)
            except (ValueError, cv2.error) as e:
                raise GwdataError(f"segment {segs[i]} cannot be decoded ({type(e).__name__}: {e}); "
                                  f"run gwdata manifest verify {self.folder}", path) from None
            yield seg
            i = end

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
