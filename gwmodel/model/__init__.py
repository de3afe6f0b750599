"""GeoWorldAD model modules: aggregator, heads, world model, action model, and the top-level module."""

from .geoworldad import GeoWorldAD, StreamState, build_model

__all__ = ["GeoWorldAD", "StreamState", "build_model"]
