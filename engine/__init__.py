"""priormap engine: configs, datasets, state, mapper, meshing, library, evaluation, baselines."""
