"""How ``gwdata view --checkpoint`` gets a model's predictions without gwdata importing a model package.

A model package registers a factory under the ``gwdata.view_predictors`` entry-point group (gwmodel does, in
pyproject.toml). ``factory(checkpoint, device)`` returns an object with

- ``description``: one line naming the checkpoint, its step and the stage it runs;
- ``predict(clips) -> [dict]``: for a list of decoded clip dicts (``gwdata.open_dataset`` with every field), one
  dict per clip holding numpy arrays:

  ========================  =====================================================================================
  ``frames``                int S: the predictions cover clip frames 0 .. S-1 (the frames the model saw)
  ``depth``                 float32 (S, H, W) metres along camera z
  ``points``                float32 (S, H, W, 3) each frame's point map in its own camera coordinates (OpenCV)
  ``rel_pose``              float64 (S, 4, 4) predicted T_cam_t <- cam_{t-1} (index 0 unused)
  ``future_depth``          float32 (K, H, W) depth of frames n_obs .. n_obs+K-1 (world stages only)
  ``trajectories``          float32 (R, T, 3) proposals (x, y, heading) in the current ego frame (planner only)
  ``scores``                float32 (R,) the proposals' probabilities (planner only)
  ========================  =====================================================================================

  keys a stage does not produce are absent.
"""

from __future__ import annotations

from importlib.metadata import entry_points

from ..errors import GwdataError

PREDICTOR_GROUP = "gwdata.view_predictors"


def load_predictor(checkpoint, device=None):
    """The predictor of the first model package registered under :data:`PREDICTOR_GROUP` (by name)."""
    eps = sorted(entry_points(group=PREDICTOR_GROUP), key=lambda ep: ep.name)
    if not eps:
        raise GwdataError(f"--checkpoint needs a model package registering a {PREDICTOR_GROUP!r} entry point "
                          f"(gwmodel, installed with gwdata by pip install -e .)")
    return eps[0].load()(checkpoint, device)
