"""The error type of gwdata.mix."""

from __future__ import annotations

from ..errors import GwdataError


class MixError(GwdataError):
    """A mix cannot be built or loaded (bad ratio, sources that disagree, changed source manifests...)."""
