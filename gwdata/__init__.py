"""gwdata: convert driving datasets into geometry-checked webdataset clips, mix them, and feed training.

Stable entry points: :func:`open_dataset` (a converted dataset folder) and the clip format in
:mod:`gwdata.clip` (documented in docs/clip-format.md).
"""

from .dataset import ClipDataset, open_dataset

__version__ = "0.1.0"
__all__ = ["ClipDataset", "open_dataset", "__version__"]
