"""Trajectory models, training, fine-tuning and the model registry (built in the models issue)."""
