"""Reconstruction metrics (accuracy, completion, completion ratio) on seen parts and whole meshes.

Seen parts follow ESLAM's culling (supplementary "Evaluation metrics"): the ground truth *and* the
reconstruction are culled with the input frames by one rule and tolerance, so surfaces the video
never saw count neither for nor against the seen-part numbers (`engine.evaluation.metrics`).

Import the pieces from their modules; the names below are the public API:

- `engine.evaluation.config.EvaluationConfig`
- `engine.evaluation.metrics`: `mesh_metrics`, `all_metrics`, `surface_metrics`, `vertex_metrics`,
  `mean_metrics`, `PreparedMesh` (alias `PreparedGT`), `MeshVisibility`, `EvaluationError`
- `engine.evaluation.visibility.SeenOracle` (seen-part culling over a video; `first_seen_groups`
  for "seen up to frame n")
- `engine.evaluation.run.evaluate_run`, `engine.evaluation.report.write_outputs`
- `engine.evaluation.ablation`: evaluation of the grid-interpolation ablation's runs
  (`evaluate_ablation`, `GrowthAblationConfig`; the runs: `engine.benchmarks.growth_ablation`)
"""
from engine.evaluation.config import EvaluationConfig
from engine.evaluation.metrics import EvaluationError, mean_metrics, mesh_metrics

__all__ = ["EvaluationConfig", "EvaluationError", "mean_metrics", "mesh_metrics"]
