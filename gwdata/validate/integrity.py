"""Level 1, integrity: shard sha256 and clip counts against the manifest, the index's own checksum, the index
pointing at the right bytes (the tar header before each member names it and gives its size), member checksums
where the index carries them, and every checked clip decoding.

Hashing streams each shard in 4 MiB blocks (bounded memory) and reports bytes done through ``progress``.
"""

from __future__ import annotations

import hashlib
import os
from collections import Counter
from pathlib import Path

from .findings import FAIL, PASS

BLOCK = 1 << 22


def sha256_file(path, progress=None) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            block = f.read(BLOCK)
            if not block:
                break
            h.update(block)
            if progress is not None:
                progress(len(block))
    return h.hexdigest()


def check_shards(manifest: dict, index, shard_paths, checks: dict, progress=None):
    """Hash the shards in ``shard_paths`` (manifest-relative paths) and compare sha256, size and clip count."""
    folder = Path(manifest["_path"]).parent
    per_shard = Counter(index.column("shard").to_pylist()) if index is not None else Counter()
    by_path = {s["path"]: s for s in manifest["shards"]}
    chk = checks["integrity.shards"]
    for rel in shard_paths:
        s = by_path[rel]
        p = folder / rel
        try:
            size = os.path.getsize(p)
            got = sha256_file(p, progress)
        except OSError as e:
            chk.add(rel, FAIL, reason=f"{p}: cannot be read ({e.strerror or e})")
            continue
        problems = []
        if size != s["bytes"]:
            problems.append(f"{size} bytes, the manifest says {s['bytes']}")
        if got != s["sha256"]:
            problems.append(f"sha256 {got[:12]}... does not match the manifest's {s['sha256'][:12]}...")
        clips = s.get("clips", s.get("samples"))
        if index is not None and clips is not None and per_shard.get(rel, 0) != clips and \
                not s.get("segments"):
            problems.append(f"the index lists {per_shard.get(rel, 0)} clips, the manifest {clips}")
        chk.add(rel, FAIL if problems else PASS, reason=f"{p}: " + "; ".join(problems))
    ix = manifest["index"]
    p = folder / ix["path"]
    try:
        got = sha256_file(p)
        chk.add(ix["path"], PASS if got == ix["sha256"] else FAIL,
                reason=f"{p}: sha256 {got[:12]}... does not match the manifest's {ix['sha256'][:12]}...")
    except OSError as e:
        chk.add(ix["path"], FAIL, reason=f"{p}: cannot be read ({e.strerror or e})")


def header_problem(path: str, fd_read, offset: int, size: int, name: str, sample_key: str):
    """None when the 512-byte tar header before ``offset`` names member ``name`` of sample ``sample_key`` (a
    segment's ``c<n>.meta.json`` counts for a clip's ``meta.json``) with ``size`` bytes; else the problem."""
    if offset < 512:
        return f"member {name} at offset {offset} has no tar header before it"
    hdr = fd_read(path, offset - 512, 512)
    # ustar/GNU header fields: name [0, 100), size [124, 136) in octal; the checksum [148, 156) covers the block
    try:
        stored = hdr[:100].split(b"\0", 1)[0].decode("utf-8", "surrogateescape")
        hsize = int(hdr[124:136].split(b"\0", 1)[0].strip() or b"0", 8)
        chksum = int(hdr[148:156].split(b"\0", 1)[0].strip() or b"-1", 8)
    except ValueError:
        return f"no tar header before member {name} at offset {offset}"
    if chksum != sum(hdr[:148]) + 8 * 32 + sum(hdr[156:]):
        return f"no tar header before member {name} at offset {offset} (header checksum mismatch)"
    if hsize != size:
        return f"tar header of {name} says {hsize} bytes, the index {size}"
    full = f"{sample_key}.{name}"
    # a GNU long name leaves only its first 100 characters in this header: compare what is there
    ok = stored.startswith(sample_key + ".") and (stored.endswith("." + name) or len(stored) >= 99)
    if not ok and len(stored) >= 99:
        ok = full.startswith(stored) or stored.startswith(full[:99])
    if not ok:
        return f"tar header before offset {offset} names {stored!r}, not {full!r}"
    return None
