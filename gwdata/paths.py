"""Paths read from files: the one check that a stored path stays inside the folder it is relative to.

Raw metadata (nuScenes ``sample_data.filename``, DGP ``scene_splits`` and datum file names, OpenScene blob
paths) and the project's own records (manifest shard paths, done records' ``part``) name files relative to a
root. Downloaded files are untrusted, and a record edited by hand is not ours any more, so every such path goes
through :func:`inside` before it is opened: an absolute path, a path with ``..`` climbing out of the root, an
empty path or one holding a NUL byte is refused with a one-line :class:`~gwdata.errors.GwdataError` that names
the file the path was read from.

The check is lexical (``os.path.normpath``), not ``realpath``: symbolic links inside a root are the user's own
arrangement (e.g. ``samples/`` linked to another disk) and are followed as usual; what is refused is a *stored
name* that points elsewhere. Backslashes count as separators, since some of these files are written on Windows.
"""

from __future__ import annotations

import os
import posixpath
from pathlib import PureWindowsPath

from .errors import GwdataError


def relative(relpath, where, what: str = "stored path", error=GwdataError) -> str:
    """``relpath`` as a normalised relative POSIX path (it may still climb with ``..``); else GwdataError.

    Args:
        relpath: the path as stored (str or os.PathLike).
        where: the file it was read from (named in the error).
        what: what the path is, for the message (e.g. ``"sample_data filename"``).
        error: the GwdataError subclass to raise (sources pass BadInput, so one scene fails, not the job).
    Returns:
        The normalised path with ``/`` separators, never ``"."``.
    """
    if isinstance(relpath, os.PathLike):
        relpath = os.fspath(relpath)
    if not isinstance(relpath, str) or not relpath.strip():
        raise error(f"{what} {relpath!r} is not a non-empty path", where)
    if "\x00" in relpath:
        raise error(f"{what} {relpath!r} holds a NUL byte; refused", where)
    text = relpath.replace("\\", "/")
    win = PureWindowsPath(relpath)
    if text.startswith("/") or win.drive or win.root:
        raise error(f"{what} {relpath!r} is an absolute path; refused (it must be relative)", where)
    norm = posixpath.normpath(text)
    if norm == ".":
        raise error(f"{what} {relpath!r} names no file", where)
    return norm


def inside(root, relpath, where, what: str = "stored path", within=None, error=GwdataError,
           root_name: str = "its folder") -> str:
    """``root`` joined with the stored ``relpath``, refused when that leads out of ``root``.

    Args:
        root: the folder ``relpath`` is relative to.
        relpath: the path as stored in a file (untrusted).
        where: the file ``relpath`` was read from; the error names it.
        what: what the path is, for the message.
        within: folders the result must lie in (default: ``[root]``). A merged manifest's shard paths, for
            example, are relative to its own folder but lie in the folders of the parts it was merged from.
        error: the GwdataError subclass to raise.
        root_name: how the message calls ``root`` (e.g. ``"the scene folder"``).
    Returns:
        The joined, normalised path (str; ``root`` as given, so a relative root gives a relative path).
    Raises:
        ``error`` (GwdataError by default) naming ``where``.
    """
    norm = relative(relpath, where, what, error)
    base = os.path.normpath(os.fspath(root))
    path = os.path.normpath(os.path.join(base, norm))
    folders = [base] if within is None else [os.path.normpath(os.fspath(w)) for w in within]
    full = os.path.abspath(path)
    for folder in folders:
        f = os.path.abspath(folder)
        if full == f:
            continue  # the folder itself is no file in it
        if os.path.commonpath([f, full]) == f:
            return path
    where_to = root_name if within is None else "the folders it may use"
    raise error(f"{what} {relpath!r} leads out of {where_to} ({', '.join(folders)}); refused", where)
