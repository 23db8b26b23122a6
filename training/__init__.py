"""Datasets, augmentation, the training engine and the evaluator of the Light_L SSD (planned)."""

__all__: list[str] = []
