"""Error types: every user-facing failure is one line that names the file and what is wrong."""

from __future__ import annotations


class GwdataError(Exception):
    """A user-facing error. ``str(e)`` is the one line the CLI prints."""

    def __init__(self, message: str, path=None):
        self.path = None if path is None else str(path)
        super().__init__(f"{self.path}: {message}" if self.path else message)


class BadInput(GwdataError):
    """A raw input file is missing, truncated or malformed."""


class SkipScene(GwdataError):
    """An expected reason not to convert a scene (too short, sensor missing); recorded as a skip, not an error."""
