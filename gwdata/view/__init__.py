"""``gwdata view``: converted clips (and a model's predictions for them) as a Rerun recording (``.rrd``).

Rerun is an optional dependency (the ``view`` extra, pinned in requirements-view.txt): only
:mod:`gwdata.view.record` imports it, and :func:`require_rerun` turns its absence into one line saying how to
install it. :mod:`gwdata.view.clips` (choosing and reading clips) and :mod:`gwdata.view.entities` (entity paths and
the pixel convention) need nothing beyond gwdata. Model predictions come from a predictor that a model package
registers under the ``gwdata.view_predictors`` entry-point group (:mod:`gwdata.view.predictor`), so gwdata never
imports gwmodel.
"""

from __future__ import annotations

from ..errors import GwdataError

#: the one rerun-sdk release the recording writer and the tests' .rrd reader are written against
RERUN_VERSION = "0.47.0"
INSTALL_HINT = (f"gwdata view needs the optional Rerun SDK: pip install -r requirements-view.txt "
                f"(or pip install -e .[view]; rerun-sdk=={RERUN_VERSION})")


def require_rerun():
    """The ``rerun`` module, or a GwdataError whose one line says how to install it."""
    try:
        import rerun
    except ImportError:
        raise GwdataError(INSTALL_HINT) from None
    return rerun
