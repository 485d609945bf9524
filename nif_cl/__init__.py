"""nif_cl — a deformation-aware neural intersection function as an OpenCL compute library.

Data flows one way: mesh → voxels → deformed grid → segments → samples → model → images.
This module only re-exports the public API of the modules named after those concepts.
"""
from .runtime import (  # noqa: F401
    KernelBuildError,
    NoOpenCLPlatformError,
    build_program,
    default_queue,
    get_context,
    get_queue,
    info,
)

__version__ = "0.1.0"


def _reexport(modname, names):
    import importlib

    try:
        mod = importlib.import_module(f"{__name__}.{modname}")
    except ModuleNotFoundError as exc:  # module not written yet in this checkout
        if exc.name != f"{__name__}.{modname}":
            raise
        return
    for n in names:
        globals()[n] = getattr(mod, n)


_reexport("mesh", ["Mesh", "load_mesh", "NormalizeTransform"])
_reexport("voxelize", ["VoxelGrid", "voxelize"])
_reexport("deform", ["Deformation", "Identity", "Twist", "Bend", "Taper", "Stretch",
                     "SineWave", "LinearBlendSkinning", "Compose", "Parameter",
                     "DeformationInverseError", "deformation_from_json"])
_reexport("grid", ["DeformedGrid", "InvertedVoxelsError"])
_reexport("bvh", ["Bvh"])
_reexport("trace", ["TriangleTracer", "trace_reference"])
_reexport("encoding", ["EncodingConfig", "Encoding"])
_reexport("network", ["NetworkConfig", "Network"])
_reexport("loss", ["LossConfig", "Loss"])
_reexport("optim", ["OptimizerConfig", "Adam"])
_reexport("camera", ["Camera"])
_reexport("metrics", ["compare"])
_reexport("field", ["FieldConfig", "NeuralField"])
_reexport("model", ["Model", "ModelConfig", "ModelFileError", "PoseOutsideBoxError",
                    "UnrepresentablePoseError", "preset", "PRESETS"])
_reexport("query", ["QueryEngine"])
_reexport("dataset", ["DatasetConfig", "SampleGenerator"])
_reexport("train", ["TrainConfig", "TrainReport", "train", "TrainingDivergedError"])
# nif_cl.autosize is the module, and callable: nif_cl.autosize(mesh, deformation, ...)
_reexport("autosize", ["AutosizeResult"])
