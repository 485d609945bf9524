"""The model: voxels + deformation family + neural field (``model``: config, presets, the
model file, queries) and the device-resident query engine (``query``)."""
from .model import (FORMAT_VERSION, MAGIC, PRESETS, Model, ModelConfig, ModelFileError,
                    PoseOutsideBoxError, UnrepresentablePoseError, preset)
from .query import QueryEngine

__all__ = ["FORMAT_VERSION", "MAGIC", "PRESETS", "Model", "ModelConfig", "ModelFileError",
           "PoseOutsideBoxError", "UnrepresentablePoseError", "preset", "QueryEngine"]
