"""Training, evaluation and baselines: the shared metric and scorer, template planners, datasets, trainer."""
