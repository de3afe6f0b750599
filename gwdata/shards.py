"""Webdataset tar shards: deterministic, atomic writing and random-access reading.

A sample is a group of members sharing a key (in clip format v2, one segment of frames with the clips inside
it). Every member gets mtime 0, mode 0644, uid/gid 0 and empty owner names, so identical samples give identical
bytes, and the writer records each member's data offset, size and zlib CRC32 for the index. A shard is written
under a temporary name and renamed only when complete; an empty shard is never written.
"""

from __future__ import annotations

import hashlib
import os
import tarfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

from .atomic import atomic_open
from .errors import GwdataError

BLOCK = 512
DEFAULT_MAX_CLIPS = 1000
DEFAULT_MAX_BYTES = 1 << 30


def _tarfile_header(name: str, size: int) -> bytes:
    info = tarfile.TarInfo(name)
    info.size = size
    info.mtime = 0
    info.mode = 0o644
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    info.type = tarfile.REGTYPE
    return info.tobuf(format=tarfile.GNU_FORMAT, encoding="utf-8", errors="strict")


# Every member header differs from this one only in its name, size and checksum fields: patching them is ~20x
# cheaper than building a TarInfo per member (7 members per frame on the conversion hot path), byte for byte the
# same (tests/test_shards.py compares the two).
_TEMPLATE = bytearray(_tarfile_header("x", 0))
_MAX_OCTAL_SIZE = 8 ** 11 - 1  # 11 octal digits; larger members take tarfile's GNU base-256 size field


def tar_header(name: str, size: int) -> bytes:
    """A deterministic GNU tar header for a regular file (mtime 0, mode 0644, uid/gid 0, no owner names)."""
    raw = name.encode("utf-8")
    if len(raw) > 100 or size > _MAX_OCTAL_SIZE or not raw or 0 in raw:
        return _tarfile_header(name, size)  # long names (GNU longname records) and huge sizes: tarfile's rules
    buf = bytearray(_TEMPLATE)
    buf[0:100] = raw.ljust(100, b"\0")
    buf[124:136] = b"%011o\0" % size
    buf[148:156] = b" " * 8
    buf[148:156] = b"%06o\0 " % sum(buf)
    return bytes(buf)


def _pad(n: int) -> bytes:
    return b"\0" * ((-n) % BLOCK)


@dataclass
class SampleEntry:
    """Where one sample's members sit inside a tar: data offsets, sizes, CRC32s, and the sample's byte span."""
    key: str
    names: list = field(default_factory=list)
    offsets: list = field(default_factory=list)
    sizes: list = field(default_factory=list)
    crc32: list = field(default_factory=list)
    start: int = 0
    end: int = 0

    def member(self, name: str) -> tuple:
        """(offset, size, crc32) of one member."""
        j = self.names.index(name)
        return self.offsets[j], self.sizes[j], self.crc32[j]


def sample_bytes(key: str, members: dict) -> int:
    """Bytes a sample takes in a tar (headers, data and padding)."""
    return sum(len(tar_header(f"{key}.{n}", len(d))) + len(d) + len(_pad(len(d))) for n, d in members.items())


class TarSampleWriter:
    """Append samples (groups of members sharing a key) to one tar file, atomically published on close."""

    def __init__(self, path):
        self.path = Path(path)
        self._ctx = atomic_open(self.path, "wb")
        self._f = self._ctx.__enter__()
        self._hash = hashlib.sha256()
        self.pos = 0
        self.samples = 0
        self.clips = 0

    def _write(self, data: bytes):
        self._f.write(data)
        self._hash.update(data)
        self.pos += len(data)

    def add_sample(self, key: str, members: dict, clips: int = 1) -> SampleEntry:
        """Write one sample; ``clips`` is how many clips it holds (for the shard's clip count)."""
        entry = SampleEntry(key=key, start=self.pos)
        for name, data in members.items():
            hdr = tar_header(f"{key}.{name}", len(data))
            self._write(hdr)
            entry.names.append(name)
            entry.offsets.append(self.pos)
            entry.sizes.append(len(data))
            entry.crc32.append(zlib.crc32(data))
            self._write(data)
            self._write(_pad(len(data)))
        entry.end = self.pos
        self.samples += 1
        self.clips += clips
        return entry

    def close(self) -> str:
        """Write the end-of-archive blocks, publish the file, return its sha256."""
        self._write(b"\0" * (2 * BLOCK))
        self._ctx.__exit__(None, None, None)
        return self._hash.hexdigest()

    def abort(self):
        try:
            raise RuntimeError("aborted")
        except RuntimeError as e:
            self._ctx.__exit__(type(e), e, e.__traceback__)


@dataclass
class ShardInfo:
    path: str  # relative to the dataset folder
    clips: int
    bytes: int
    sha256: str


class ShardSetWriter:
    """Write samples into numbered shards ``<subdir>/<prefix>-000000.tar`` of at most ``max_clips`` clips and
    about ``max_bytes`` bytes (a sample larger than that still gets a shard of its own; a sample never spans two).

    ``add_sample`` returns (shard path relative to ``folder``, SampleEntry); ``close`` returns the ShardInfo list.
    """

    def __init__(self, folder, prefix: str, max_clips: int = DEFAULT_MAX_CLIPS, max_bytes: int = DEFAULT_MAX_BYTES,
                 subdir: str = "shards"):
        if max_clips < 1 or max_bytes < 1:
            raise ValueError("shard limits must be positive")
        self.folder = Path(folder)
        self.prefix = prefix
        self.subdir = subdir
        self.max_clips = max_clips
        self.max_bytes = max_bytes
        self.shards: list = []
        self._writer = None

    def _rel(self, k: int) -> str:
        return f"{self.subdir}/{self.prefix}-{k:06d}.tar"

    def add_sample(self, key: str, members: dict, clips: int = 1):
        size = sample_bytes(key, members)
        w = self._writer
        if w is not None and w.samples > 0 and (w.clips + clips > self.max_clips or w.pos + size > self.max_bytes):
            self._finish()
            w = None
        if w is None:
            self._writer = TarSampleWriter(self.folder / self._rel(len(self.shards)))
        entry = self._writer.add_sample(key, members, clips)
        return self._rel(len(self.shards)), entry

    def _finish(self):
        w = self._writer
        digest = w.close()
        self.shards.append(ShardInfo(self._rel(len(self.shards)), w.clips, w.pos, digest))
        self._writer = None

    def close(self) -> list:
        if self._writer is not None:
            self._finish()
        return list(self.shards)

    def abort(self):
        if self._writer is not None:
            self._writer.abort()
            self._writer = None


def read_tar_members(path) -> list:
    """Sequentially list (member name, data offset, size) of a tar, for checking and index rebuilding."""
    out = []
    with tarfile.open(path, "r:") as tf:
        for m in tf:
            if m.isfile():
                out.append((m.name, m.offset_data, m.size))
    return out


def file_sha256(path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(chunk), b""):
                h.update(block)
    except FileNotFoundError:
        raise GwdataError("file is missing", path) from None
    return h.hexdigest()


class RangeReader:
    """Random-access reads of byte ranges from shard files, one open handle per file and process.

    Handles are reopened after a fork so DataLoader workers never share a file offset.
    """

    def __init__(self):
        self._pid = os.getpid()
        self._files = {}

    def read(self, path, offset: int, size: int) -> bytes:
        if os.getpid() != self._pid:
            self._files = {}
            self._pid = os.getpid()
        f = self._files.get(path)
        if f is None:
            try:
                f = self._files[path] = open(path, "rb")
            except FileNotFoundError:
                raise GwdataError("shard is missing", path) from None
        data = os.pread(f.fileno(), size, offset)
        if len(data) != size:
            raise GwdataError(f"shard is truncated (wanted {size} bytes at {offset})", path)
        return data

    def close(self):
        for f in self._files.values():
            f.close()
        self._files = {}

    def __getstate__(self):
        return {}

    def __setstate__(self, state):
        self.__init__()
