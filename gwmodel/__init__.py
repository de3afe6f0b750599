"""gwmodel: the GeoWorldAD model, losses, trainer and metrics (EgoStreamVGGT, geometry world model, action model).

It reads data only through :mod:`gwdata.mix` / :func:`gwdata.open_dataset`. The model issues build it; nothing in
the data pipeline imports it.
"""
