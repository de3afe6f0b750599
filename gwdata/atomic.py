"""Atomic file writes: temporary name in the same folder, flush and fsync, then rename.

A killed writer leaves at most a ``<name>.tmp-<pid>`` file behind, never a partial file under the final name;
:func:`remove_stale_temps` deletes exactly such leftovers, nothing else.
"""

from __future__ import annotations

import contextlib
import fnmatch
import json
import os
import re
from pathlib import Path


_TEMP = re.compile(r"^(?P<final>.+)\.tmp-(?P<pid>[0-9]+)$")


def temp_path(path) -> Path:
    """The temporary sibling this process writes ``path`` under."""
    path = Path(path)
    return path.with_name(f"{path.name}.tmp-{os.getpid()}")


@contextlib.contextmanager
def atomic_open(path, mode: str = "wb"):
    """Open a temporary sibling of ``path`` for writing; on success fsync and rename it onto ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path)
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


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return False  # a temp of ours from before is stale: this process writes each file once at a time
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temps(folder, names) -> list:
    """Delete the leftovers of killed writers: files ``<final>.tmp-<pid>`` directly in ``folder`` (not below
    it) whose ``<final>`` matches one of the glob patterns ``names`` and whose writer process is gone.

    Only the temp names :func:`atomic_open` itself produces, in a folder the caller writes to, for file names
    the caller writes: a user's own ``*.tmp-*`` files elsewhere (or of other names) are never touched.
    Returns the deleted paths.
    """
    folder = Path(folder)
    removed = []
    if not folder.is_dir():
        return removed
    for p in folder.iterdir():
        m = _TEMP.match(p.name)
        if m is None or not any(fnmatch.fnmatchcase(m["final"], n) for n in names) or not p.is_file() \
                or p.is_symlink() or _alive(int(m["pid"])):
            continue
        with contextlib.suppress(FileNotFoundError):
            p.unlink()
            removed.append(p)
    return removed
