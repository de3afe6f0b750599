"""gwmodel: the GeoWorldAD model, losses, trainer and metrics (EgoStreamVGGT, geometry world model, action model).

It reads data only through :mod:`gwdata.mix` / :func:`gwdata.open_dataset`; nothing in the data pipeline imports
it. Entry points: :func:`preset`, :func:`build_model`, :func:`load_pretrained`, :mod:`gwmodel.losses`.
"""

from .config import GeoWorldADConfig, load_config, preset


def build_model(cfg):
    """Build GeoWorldAD (GeoAD when ``cfg.world.enabled`` is false) from a config (torch is imported here)."""
    from .model import build_model as _build

    return _build(cfg)


def load_pretrained(model, checkpoint_path, **kwargs):
    """Map an official StreamVGGT / VGGT checkpoint onto ``model``; see :func:`gwmodel.pretrained.load_pretrained`."""
    from .pretrained import load_pretrained as _load

    return _load(model, checkpoint_path, **kwargs)


__all__ = ["GeoWorldADConfig", "build_model", "load_config", "load_pretrained", "preset"]
