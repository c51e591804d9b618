"""SMPL-format body models: numpy data, file loaders, the built-in body, the Taichi-backed model."""

from .data import BodyModelData, ModelFormatError

__all__ = ["BodyModelData", "ModelFormatError"]
