"""Trajectory models, training, fine-tuning, evaluation, flight-log import and the model registry."""
