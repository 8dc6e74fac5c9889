"""Backends that turn images into supervision: segmenters, image-text encoders, dense feature extractors."""
