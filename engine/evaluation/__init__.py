"""Reconstruction metrics (accuracy, completion, completion ratio) on seen parts and whole meshes.

Import the pieces from their modules; the names below are the public API:

- `engine.evaluation.config.EvaluationConfig`
- `engine.evaluation.metrics`: `mesh_metrics`, `surface_metrics`, `vertex_metrics`, `mean_metrics`,
  `PreparedGT`, `EvaluationError`
- `engine.evaluation.visibility.SeenOracle` (seen-part culling over a video)
- `engine.evaluation.run.evaluate_run`, `engine.evaluation.report.write_outputs`
"""
from engine.evaluation.config import EvaluationConfig
from engine.evaluation.metrics import EvaluationError, mean_metrics, mesh_metrics

__all__ = ["EvaluationConfig", "EvaluationError", "mean_metrics", "mesh_metrics"]
