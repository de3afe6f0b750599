"""``gwdata evaluate`` and its metrics (docs/evaluation.md).

Modules: :mod:`~gwmodel.evaluate.depth` (video and future depth, per-sequence alignment),
:mod:`~gwmodel.evaluate.pose` (Umeyama Sim(3), ATE, RPE), :mod:`~gwmodel.evaluate.planning` (L2, collision rate,
PDM sub-scores, the constant-velocity planner), :mod:`~gwmodel.evaluate.baselines` (scene-blind depth,
static camera), :mod:`~gwmodel.evaluate.runner` (reading clips, running the model, pooling per source),
:mod:`~gwmodel.evaluate.report` (metrics.json, metrics.md) and :mod:`~gwmodel.evaluate.command` (the CLI).
"""
