"""Registry of dataset sources: one module per dataset, one entry here.

Entries are imported lazily so `gwdata --help` does not import a dataset's devkit.
"""

from __future__ import annotations

import importlib
import importlib.util

from ..errors import GwdataError
from .base import Source

BUILTIN = {
    "openscene": "gwdata.sources.openscene:OpenSceneSource",
    "nuscenes": "gwdata.sources.nuscenes:NuScenesSource",
    "paralleldomain": "gwdata.sources.paralleldomain:ParallelDomainSource",
    "realdrivesim": "gwdata.sources.realdrivesim:RealDriveSimSource",
}
_extra: dict = {}


def register(cls):
    """Register a Source subclass under ``cls.info.name`` (for plugins and tests); usable as a decorator."""
    if not (isinstance(cls, type) and issubclass(cls, Source)):
        raise TypeError("register() takes a Source subclass")
    _extra[cls.info.name] = cls
    return cls


def source_names() -> list:
    names = [n for n in BUILTIN if _available(n)]
    return names + [n for n in _extra if n not in names]


def _available(name: str) -> bool:
    module = BUILTIN[name].split(":")[0]
    return importlib.util.find_spec(module) is not None


def get_source(name: str):
    if name in _extra:
        return _extra[name]
    if name not in BUILTIN or not _available(name):
        raise GwdataError(f"unknown source {name!r}; known: {', '.join(source_names())}")
    module, cls = BUILTIN[name].split(":")
    return getattr(importlib.import_module(module), cls)
