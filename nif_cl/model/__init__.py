"""The model: voxels + deformation family + neural field (``model``: the model and its
queries), its configuration and presets (``config``), the model file (``fileformat``) and the
device-resident query engine (``query``)."""
from .config import PRESET_VERSIONS, PRESETS, ModelConfig, half_tables, preset
from .fileformat import FORMAT_VERSION, MAGIC, ModelFileError
from .model import Model, PoseOutsideBoxError, UnrepresentablePoseError
from .query import QueryEngine

__all__ = ["FORMAT_VERSION", "MAGIC", "PRESETS", "PRESET_VERSIONS", "Model", "ModelConfig", "ModelFileError",
           "PoseOutsideBoxError", "UnrepresentablePoseError", "half_tables", "preset",
           "QueryEngine"]
