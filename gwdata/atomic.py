"""Atomic file writes: temporary name in the same folder, flush and fsync, then rename.

A killed writer leaves at most a ``*.tmp-<pid>`` file behind, never a partial file under the final name.
"""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path


@contextlib.contextmanager
def atomic_open(path, mode: str = "wb"):
    """Open a temporary sibling of ``path`` for writing; on success fsync and rename it onto ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    f = open(tmp, mode)
    try:
        yield f
        f.flush()
        os.fsync(f.fileno())
        f.close()
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except BaseException:
        f.close()
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def _fsync_dir(folder: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def write_bytes_atomic(path, data: bytes) -> None:
    with atomic_open(path, "wb") as f:
        f.write(data)


def canonical_json(obj) -> bytes:
    """Deterministic JSON bytes: sorted keys, fixed separators, trailing newline."""
    return (json.dumps(obj, sort_keys=True, indent=1, ensure_ascii=True, allow_nan=False) + "\n").encode()


def write_json_atomic(path, obj) -> None:
    write_bytes_atomic(path, canonical_json(obj))


def remove_stale_temps(folder) -> None:
    """Delete ``*.tmp-*`` leftovers of killed writers below ``folder``."""
    folder = Path(folder)
    if folder.exists():
        for p in folder.rglob("*.tmp-*"):
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
