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


class CorruptClip(GwdataError):
    """A clip whose stored bytes fail their CRC32 check or cannot be decoded (the shard is damaged).

    ``record`` names it as a user can find it: {"shard": the shard file, "member": the tar member's name as it
    appears in the tar, "clip": the clip key, "frame": the clip's frame index (None for a non-frame member),
    "reason": what is wrong}. Readers that survive damage (training, evaluation) skip the clip and log the record.
    """

    def __init__(self, message: str, path=None, clip=None, member=None, frame=None, reason: str = ""):
        super().__init__(message, path)
        self.record = {"shard": self.path, "member": member, "clip": clip, "frame": frame, "reason": reason}

    def __reduce__(self):  # picklable with its record (DataLoader workers, spawn)
        return _rebuild_corrupt, (str(self), self.record)


def _rebuild_corrupt(line: str, record: dict) -> CorruptClip:
    e = CorruptClip(line)
    e.path = record.get("shard")
    e.record = dict(record)
    return e
