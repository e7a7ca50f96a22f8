"""Baselines the method is compared with: `engine.baselines.tsdf` (object-level TSDF fusion)."""
