"""Training the Light_L SSD: datasets, augmentation, the training engine, hard-example mining, evaluation, export."""

__all__: list[str] = []
