"""Data in: RGB-D frames, annotated samples, dataset formats, synthetic scenes, transforms."""
