"""nif_cl — a deformation-aware neural intersection function as an OpenCL compute library.

Data flows one way, and the subpackages follow it:
``geometry`` (mesh → voxels → deformed grid) → ``rt`` (segments, ground truth, exact tracer)
→ ``nn`` (encoding, network, loss, optimizer, field) → ``model`` (the model, its file, the
query engine) → ``training`` (samples, trainer, autosize) and ``evaluation`` (metrics,
camera, render, images).  ``runtime`` owns the OpenCL context and the kernel cache,
``reference`` the float64 NumPy twin of every kernel in ``cl/``, ``data`` the bundled scenes.

This module only re-exports the public API.  The flat module paths of earlier versions
(``nif_cl.mesh``, ``nif_cl.model``'s neighbours, …) still import, with a
DeprecationWarning (:mod:`nif_cl._compat`).
"""
from . import _compat
from .runtime import (  # noqa: F401
    KernelBuildError,
    NoOpenCLPlatformError,
    build_program,
    default_queue,
    get_context,
    get_queue,
    info,
)
from .geometry import (  # noqa: F401
    Bend,
    Compose,
    Deformation,
    DeformationInverseError,
    DeformedGrid,
    Identity,
    InvertedVoxelsError,
    LinearBlendSkinning,
    Mesh,
    NormalizeTransform,
    Parameter,
    SineWave,
    Stretch,
    Taper,
    Twist,
    VoxelGrid,
    deform,
    deformation_from_json,
    load_mesh,
)
from .geometry.voxelize import voxelize  # noqa: F401  (the function; nif_cl._compat)
from .rt import Bvh, HitRecord, TriangleTracer, trace_reference  # noqa: F401
from .nn import (  # noqa: F401
    Adam,
    Encoding,
    EncodingConfig,
    FieldConfig,
    Loss,
    LossConfig,
    Network,
    NetworkConfig,
    NeuralField,
    OptimizerConfig,
)
from .model import (  # noqa: F401
    PRESETS,
    Model,
    ModelConfig,
    ModelFileError,
    PoseOutsideBoxError,
    QueryEngine,
    UnrepresentablePoseError,
    preset,
)
from .training import (  # noqa: F401
    DatasetConfig,
    SampleGenerator,
    TrainConfig,
    TrainingDivergedError,
    TrainReport,
    train,
)
from .evaluation import Camera, compare  # noqa: F401

__version__ = "0.1.0"


def __getattr__(name):
    # nif_cl.autosize is the module nif_cl.training.autosize, and callable:
    # nif_cl.autosize(mesh, deformation, ...); imported on first use (nif_cl.training)
    if name in ("autosize", "AutosizeResult"):
        from . import training
        return getattr(training, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

_compat.install(__name__)
