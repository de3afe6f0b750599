"""``gwdata train``: GeoWorldAD's three training stages from shard manifests (docs/training.md).

Modules: :mod:`~gwmodel.train.data` (``--data`` -> the stage's mix, clip filters, the data plan),
:mod:`~gwmodel.train.optim` (AdamW, warmup + cosine), :mod:`~gwmodel.train.initialise` (how each stage starts),
:mod:`~gwmodel.train.checkpoint` (atomic ``ckpt-<step>/`` folders, ``latest``, :func:`load_model_from`),
:mod:`~gwmodel.train.run` (run folder, metrics, resume rules), :mod:`~gwmodel.train.distributed` (torchrun,
collectives, RNG states), :mod:`~gwmodel.train.trainer` (the run itself) and :mod:`~gwmodel.train.command`
(the click command).
"""

from .checkpoint import load_model_from, resolve_checkpoint

__all__ = ["load_model_from", "resolve_checkpoint"]
