"""Training and baselines: datasets, the trainer, teacher-forced predictions, template planners, ViT pre-training."""
