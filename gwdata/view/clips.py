"""Which clips ``gwdata view`` shows, and each one read with its stored image and depth bytes kept.

PATH is a dataset folder (or its manifest.json) or a mix manifest; a mix shows clips of each of its sources. By
default each source gives ``per_source`` clips evenly spaced through its index (a prefix would show the first
scene only); ``keys`` picks clips by key instead and ``sources`` keeps only the named sources.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .. import clip as clipfmt
from ..errors import GwdataError

#: what the recording needs decoded; images and depth are taken from their stored bytes instead
GEOMETRY_FIELDS = ("meta", "intrinsics", "T_ego_cam", "rel_pose", "T_cur_ego", "trajectory", "ego_status",
                   "ego_status_valid", "agents")


@dataclass
class ViewSource:
    """One source of PATH: its name, its dataset (``gwdata.open_dataset``) and the indices chosen in it."""

    name: str
    path: Path
    dataset: object = None
    indices: list = field(default_factory=list)


@dataclass
class ViewClip:
    """One clip as the recording logs it.

    Attributes:
        clip: the decoded geometry fields (:data:`GEOMETRY_FIELDS`; no images, depth or points).
        jpegs: {frame index: the stored JPEG bytes} of the frames whose image is available.
        depth_raw: {frame index: uint16 (H, W) stored depth in 1/DEPTH_SCALE m, 0 = unknown} of the frames whose
            depth is available (the PNG decoded once, not converted to float).
    """

    source: str
    index: int
    clip: dict
    jpegs: dict
    depth_raw: dict

    @property
    def key(self) -> str:
        return self.clip["meta"]["key"]


def view_name(path) -> str:
    """The default recording name of PATH: the mix manifest's stem (``demo.mix.json`` -> ``demo``) or the dataset
    folder's name."""
    p = Path(path)
    if p.is_file():
        if p.name == "manifest.json":
            return p.parent.name
        return p.name.split(".")[0]
    return p.name


def resolve_sources(path) -> list:
    """PATH -> [ViewSource] (datasets opened, nothing chosen yet); a missing or unreadable PATH raises one line."""
    from .. import open_dataset
    from ..mix import named_sources

    return [ViewSource(n, q, open_dataset(q)) for n, q in named_sources(path)]


def evenly_spaced(n_total: int, n: int) -> list:
    """At most ``n`` indices of ``range(n_total)``, evenly spaced from the first to the last, ascending."""
    if n >= n_total:
        return list(range(n_total))
    return sorted({int(i) for i in np.round(np.linspace(0, n_total - 1, n))})


def choose(sources: list, per_source: int = 4, keys=(), only_sources=()) -> list:
    """Fill each source's ``indices`` and return the sources that keep any clip.

    ``only_sources`` keeps the named sources (an unknown name raises); ``keys`` selects clips by key across the
    kept sources (a key found in none raises), otherwise ``per_source`` evenly spaced clips are taken.
    """
    if only_sources:
        names = [s.name for s in sources]
        unknown = [n for n in only_sources if n not in names]
        if unknown:
            raise GwdataError(f"--source {', '.join(unknown)}: not in this data (sources: {', '.join(names)})")
        sources = [s for s in sources if s.name in only_sources]
    if keys:
        wanted, found = list(dict.fromkeys(keys)), set()
        for s in sources:
            lookup = {k: i for i, k in enumerate(s.dataset.keys)}
            s.indices = sorted(lookup[k] for k in wanted if k in lookup)
            found.update(k for k in wanted if k in lookup)
        missing = [k for k in wanted if k not in found]
        if missing:
            raise GwdataError(f"--clip {', '.join(missing)}: no such clip key "
                              f"(gwdata inspect PATH --clip N prints clip N's key)")
    else:
        for s in sources:
            s.indices = evenly_spaced(len(s.dataset), per_source)
    return [s for s in sources if s.indices]


def read_view_clip(source: ViewSource, i: int) -> ViewClip:
    """Clip ``i`` of ``source``: geometry decoded, JPEG bytes kept as stored, depth PNGs decoded to uint16 once.

    Every member read is CRC-checked by the dataset; a member that does not decode raises the dataset's one-line
    CorruptClip naming the shard, the clip and the tar member."""
    ds = source.dataset
    members = ds.read_members(i)
    try:
        clip = clipfmt.decode_clip(members, fields=GEOMETRY_FIELDS)
    except (ValueError, KeyError, OSError) as e:
        raise ds.corrupt_error(i, clipfmt.undecodable_member(members),
                               f"cannot be decoded ({type(e).__name__}: {' '.join(str(e).split())})") from None
    F = len(clip["meta"]["frame_tokens"])
    jpegs, depth_raw = {}, {}
    for t in range(F):
        jpg = members.get(clipfmt.image_member(t))
        if jpg is not None:
            jpegs[t] = jpg
        png = members.get(clipfmt.depth_member(t))
        if png is not None:
            q = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
            if q is None or q.dtype != np.uint16 or q.ndim != 2:
                raise GwdataError(f"clip {ds.keys[i]}: member {clipfmt.depth_member(t)} is not a 16-bit "
                                  f"single-channel PNG", source.path)
            depth_raw[t] = q
    return ViewClip(source.name, i, clip, jpegs, depth_raw)
