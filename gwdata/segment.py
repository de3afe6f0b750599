"""Clip format v2 storage: a webdataset sample is a *segment*, and clips are windows into it.

A segment is a run of consecutive frames of one (scene, camera, phase chain) with each frame's image and depth
stored once, plus the small members of every clip that lies inside it. A clip of F frames starting at segment
frame ``a`` reads frames ``a .. a+F-1``. Long chains are cut into overlapping segments (at most
:data:`MAX_SEGMENT_FRAMES` frames, and within the shard limits) so that a clip always lies inside one segment
and a segment never spans two shards.

Members of one segment sample (key = ``segment.json``'s ``key``)::

    segment.json         the segment meta (canonical JSON): frames, availability, and the clips inside
    f<j>.jpg             segment frame j's RGB image (JPEG q95); absent when unavailable
    f<j>.depth.png       segment frame j's depth (16-bit PNG, 1/256 m); absent when unavailable
    c<n>.meta.json       clip n's meta (the decoded clip's ``meta``)
    c<n>.geom.npz        clip n's small arrays (as in :func:`gwdata.clip.assemble_members`)
    c<n>.map.npz         clip n's drivable area, only for clips that have one (its ``clips`` entry says
                         ``"map": true``)

A clip's member names as the clip decoder sees them (``meta.json``, ``geom.npz``, ``f<i>.jpg``,
``f<i>.depth.png`` with i counted inside the clip) map onto these: :meth:`Segment.clip_members`.
"""

from __future__ import annotations

import json
import zlib
from dataclasses import dataclass, field

from . import clip as clipfmt
from .errors import CorruptClip, GwdataError

SEGMENT_MEMBER = "segment.json"
MAX_SEGMENT_FRAMES = 128  # decoded, a 518x294 segment is ~140 MB; overlap costs (F-1)/128 of a long chain
MEMBER_OVERHEAD = 1024     # tar header plus worst-case padding, for the segment size limit


def _json(obj) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def clip_member(n: int, name: str) -> str:
    return f"c{n}.{name}"


@dataclass
class Segment:
    """One finished segment: its meta, its members in stored order, and its clips' metas."""
    key: str
    meta: dict
    members: dict
    clip_metas: list = field(default_factory=list)

    @property
    def n_clips(self) -> int:
        return len(self.clip_metas)

    def clip_members(self, n: int) -> dict:
        """{clip-local member name: segment member name} of clip n, in the clip decoder's member order."""
        return clip_member_map(self.meta, n)


def clip_member_map(segment_meta: dict, n: int) -> dict:
    """{clip-local member name: segment member name} of clip n of a segment (from its ``segment.json``)."""
    c = segment_meta["clips"][n]
    a, F = c["start"], segment_meta["n_obs"] + segment_meta["n_fut"]
    out = {"meta.json": clip_member(n, "meta.json"), "geom.npz": clip_member(n, "geom.npz")}
    if c.get("map"):
        out[clipfmt.MAP_MEMBER] = clip_member(n, clipfmt.MAP_MEMBER)
    for i in range(F):
        if segment_meta["image_available"][a + i]:
            out[clipfmt.image_member(i)] = clipfmt.image_member(a + i)
    for i in range(F):
        if segment_meta["depth_available"][a + i]:
            out[clipfmt.depth_member(i)] = clipfmt.depth_member(a + i)
    return out


def _same(x, y) -> bool:
    return x is y or x == y


class SegmentBuilder:
    """Group encoded clips (member dicts of :func:`gwdata.clip.assemble_members`) into segments.

    A clip joins the open segment when it continues it: same source, split, scene, camera, size and frame
    counts, its first frame is a frame of the segment, and every frame it shares with the segment has the same
    token, timestamp and stored bytes. Otherwise (or when the segment would exceed ``max_frames`` frames,
    ``max_clips`` clips or about ``max_bytes`` bytes) the open segment is finished and the clip starts a new one,
    so consecutive clips of a chain overlap the new segment by up to F - 1 frames. Deterministic.
    """

    def __init__(self, max_frames: int = MAX_SEGMENT_FRAMES, max_clips: int = 1 << 62, max_bytes: int = 1 << 62):
        self.max_frames = max_frames
        self.max_clips = max_clips
        self.max_bytes = max_bytes
        self._open = None

    def add(self, members: dict) -> list:
        """Add one clip; returns the segments this finished (zero or one)."""
        meta = json.loads(members["meta.json"])
        F = meta["n_obs"] + meta["n_fut"]
        frames = [(members.get(clipfmt.image_member(i)), members.get(clipfmt.depth_member(i))) for i in range(F)]
        small = {k: members[k] for k in ("meta.json", "geom.npz", clipfmt.MAP_MEMBER) if k in members}
        done = []
        s = self._open
        if s is not None and not s.accepts(meta, frames, small, self):
            done.append(s.finish())
            s = self._open = None
        if s is None:
            s = self._open = _OpenSegment(meta)
        s.append(meta, frames, small)
        return done

    def close(self) -> list:
        """Finish the open segment; returns it as a one-element list (empty when nothing is open)."""
        s, self._open = self._open, None
        return [s.finish()] if s is not None else []


class _OpenSegment:
    IDENT = ("source", "split", "scene", "camera", "image_hw", "n_obs", "n_fut", "step_s")

    def __init__(self, first_meta: dict):
        self.key = clipfmt.sanitize_key(f"seg_{first_meta['key']}")
        self.ident = {k: first_meta[k] for k in self.IDENT}
        self.tokens, self.times, self.frames, self.pos = [], [], [], {}
        self.clips = []  # (clip meta, start, its small members)
        self.bytes = 0

    def _start_of(self, meta, frames):
        """The segment frame the clip starts at when it continues this segment, else None."""
        if any(meta[k] != v for k, v in self.ident.items()):
            return None
        a = self.pos.get(str(meta["frame_tokens"][0]))
        if a is None:
            return None
        for i in range(min(len(self.tokens) - a, len(frames))):
            if self.tokens[a + i] != str(meta["frame_tokens"][i]) or self.times[a + i] != meta["timestamps_us"][i] \
                    or not all(_same(x, y) for x, y in zip(self.frames[a + i], frames[i])):
                return None
        return a

    def _new_bytes(self, a, frames, small) -> int:
        new = frames[len(self.tokens) - a:] if a is not None else frames
        return sum(len(d) + MEMBER_OVERHEAD for f in new for d in f if d is not None) + \
            sum(len(d) + MEMBER_OVERHEAD for d in small.values())

    def accepts(self, meta, frames, small, limits: SegmentBuilder) -> bool:
        a = self._start_of(meta, frames)
        if a is None:
            return False
        return (max(len(self.tokens), a + len(frames)) <= limits.max_frames and len(self.clips) < limits.max_clips
                and self.bytes + self._new_bytes(a, frames, small) <= limits.max_bytes)

    def append(self, meta, frames, small):
        a = self._start_of(meta, frames) if self.tokens else 0
        self.bytes += self._new_bytes(a, frames, small)
        for i in range(len(self.tokens) - a, len(frames)):
            tok = str(meta["frame_tokens"][i])
            if tok in self.pos:  # a token twice in one chain: no continuation is well defined
                raise ValueError(f"clip {meta['key']}: frame token {tok!r} appears twice in one segment")
            self.pos[tok] = len(self.tokens)
            self.tokens.append(tok)
            self.times.append(int(meta["timestamps_us"][i]))
            self.frames.append(frames[i])
        self.clips.append((meta, a, small))

    def finish(self) -> Segment:
        clips_meta, stored = [], []
        for n, (meta, a, small) in enumerate(self.clips):
            meta = dict(meta, schema_version=clipfmt.SCHEMA_VERSION, segment=self.key, segment_start=a)
            clips_meta.append(meta)
            stored.append((n, _json(meta), small))
        seg_meta = {
            "schema_version": clipfmt.SCHEMA_VERSION, "kind": "segment", "key": self.key, **self.ident,
            "frame_tokens": list(self.tokens), "timestamps_us": list(self.times),
            "image_available": [f[0] is not None for f in self.frames],
            "depth_available": [f[1] is not None for f in self.frames],
            # "map" only where a clip has one: segments without maps keep their bytes
            "clips": [dict({"key": m["key"], "start": a, "member": f"c{n}"},
                           **({"map": True} if clipfmt.MAP_MEMBER in small else {}))
                      for n, (m, a, small) in enumerate(self.clips)],
        }
        members = {SEGMENT_MEMBER: _json(seg_meta)}
        for j, (jpg, png) in enumerate(self.frames):
            if jpg is not None:
                members[clipfmt.image_member(j)] = jpg
            if png is not None:
                members[clipfmt.depth_member(j)] = png
        for n, meta_bytes, small in stored:
            members[clip_member(n, "meta.json")] = meta_bytes
            members[clip_member(n, "geom.npz")] = small["geom.npz"]
            if clipfmt.MAP_MEMBER in small:
                members[clip_member(n, clipfmt.MAP_MEMBER)] = small[clipfmt.MAP_MEMBER]
        return Segment(self.key, seg_meta, members, clips_meta)


# --------------------------------------------------------------------------------------------------------------
# Plain webdataset


def is_segment_sample(sample: dict) -> bool:
    return SEGMENT_MEMBER in sample


def _refuse_decoded(sample: dict) -> None:
    for name, value in sample.items():
        if not name.startswith("__") and not isinstance(value, (bytes, bytearray, memoryview)):
            raise GwdataError(f"sample {sample.get('__key__')!r}: member {name} was already decoded by webdataset "
                              f"(a {type(value).__name__}); give expand_segment the raw samples, with no .decode() "
                              "before it: decode(\"rgb8\") turns each 16-bit depth PNG (1/256 m) into an 8-bit "
                              "(H, W, 3) image, destroying the depth", sample.get("__url__"))


class _IndexCRCs:
    """The CRC32 a dataset's index stores for every tar member of a segment, looked up by the sample's key."""

    def __init__(self, ds):
        self.ds = ds
        self.rows = {}  # segment key -> [(shard basename, first row, end row)]
        segs = ds.index.column("segment").to_pylist()
        i, n = 0, len(segs)
        while i < n:
            end = i + 1
            while end < n and segs[end] == segs[i] and ds._shard_codes[end] == ds._shard_codes[i]:
                end += 1
            shard = ds._shard_names[ds._shard_codes[i]].rsplit("/", 1)[-1]
            self.rows.setdefault(segs[i], []).append((shard, i, end))
            i = end

    def expected(self, key: str, url) -> dict:
        """{tar member name after the key: (crc32, clip key, clip frame or None)} of one segment."""
        found = self.rows.get(key)
        if not found:
            raise GwdataError(f"sample {key!r} is not a segment of {self.ds} (its index has no such key): "
                              "pass the index of the dataset these shards belong to", url)
        if len(found) > 1 and url is not None:
            found = [f for f in found if str(url).rsplit("/", 1)[-1] == f[0]] or found
        _, first, end = found[0]
        ds = self.ds
        out = {SEGMENT_MEMBER: (int(ds.index.column("segment_crc32")[first].as_py()), None, None)}
        for k in range(first, end):
            for j in range(ds._row_start[k], ds._row_start[k + 1]):
                stored, frame = ds.tar_member(k, ds._vocab[ds._name_codes[j]], position=k - first)
                out.setdefault(stored.split(".", 1)[1], (int(ds._crc[j]), ds.keys[k], frame))
        return out

    def check(self, sample: dict) -> None:
        key, url = sample.get("__key__"), sample.get("__url__")
        for name, (crc, clip, frame) in self.expected(key, url).items():
            data = sample.get(name)
            reason = ("is missing from the sample" if data is None else
                      "fails its CRC32 check against the index (the shard is corrupt)"
                      if zlib.crc32(data) != crc else None)
            if reason is not None:
                where = f"clip {clip}" + (f" frame {frame}" if frame is not None else "") if clip else \
                    f"segment {key}"
                raise CorruptClip(f"{where}: tar member {key}.{name} {reason}", url, clip=clip or key,
                                  member=f"{key}.{name}", frame=frame, reason=reason)


def _index_of(index) -> _IndexCRCs:
    from .dataset import ClipDataset, open_dataset

    ds = index if isinstance(index, ClipDataset) else open_dataset(index, fields=["meta"])
    crcs = getattr(ds, "_segment_crcs", None)
    if crcs is None:
        crcs = ds._segment_crcs = _IndexCRCs(ds)
    return crcs


def expand_segment(sample: dict, fields=None, frames=None, index=None):
    """Yield the clip dicts of one plain ``webdataset.WebDataset`` sample (a segment), in stored order.

    Args:
        sample: a raw sample (member bytes, as ``wds.WebDataset(...)`` yields it before any ``.decode()``; an
            already-decoded sample is refused: ``decode("rgb8")`` would have turned the 16-bit depth PNGs into
            8-bit images).
        fields, frames: as in :func:`gwdata.open_dataset`.
        index: the dataset the shards belong to (``gwdata.open_dataset(folder)``, or its folder). Given, every
            member of the sample is checked against the CRC32 its index stores before anything is decoded, and a
            mismatch raises :class:`gwdata.errors.CorruptClip` naming the tar member, the clip and its frame.
            Without it nothing is checked (``gwdata manifest verify`` checks whole shards).
    Depth decodes to float32 metres, the geometry npz without pickles, the meta JSON to a dict; each frame is
    decoded once however many clips hold it. The clips equal ``open_dataset(...)[i]`` for the same fields.
    """
    _refuse_decoded(sample)
    if not is_segment_sample(sample):
        raise ValueError(f"sample {sample.get('__key__')!r} has no {SEGMENT_MEMBER}: not a gwdata.clip/2 segment "
                         "(a gwdata.clip/1 dataset must be reconverted)")
    if index is not None:
        _index_of(index).check(sample)
    seg_meta = json.loads(sample[SEGMENT_MEMBER])
    cache = {}
    for n in range(len(seg_meta["clips"])):
        members = {local: bytes(sample[stored]) for local, stored in clip_member_map(seg_meta, n).items()}
        yield clipfmt.decode_clip(members, fields=fields, frames=frames, cache=cache)


def expand_segments(index, fields=None, frames=None):
    """The webdataset pipeline stage of :func:`expand_segment`, CRC-checked against ``index``::

        ds = gwdata.open_dataset(folder)
        clips = wds.WebDataset(ds.shard_paths(), shardshuffle=False).compose(expand_segments(ds))

    Returns a function from an iterator of raw samples to an iterator of clip dicts.
    """
    ds = _index_of(index).ds  # opened once (a wrong path fails here, before the pipeline runs)

    def stage(samples):
        for sample in samples:
            yield from expand_segment(sample, fields=fields, frames=frames, index=ds)

    return stage
