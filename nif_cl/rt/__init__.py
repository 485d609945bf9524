"""Ray tracing on the device: the BVH (``bvh``), the traversal of the deformed voxels into
segments (``traverse``), the exact triangle tracer (``trace``), the ground truth of the
segments' rest chords (``ground_truth``), the windows of K segments (``windows``), the one
ray validation and far-origin rule (``rays``), the hit record every query returns
(``hits``) and the run-parity hit rule's cell labels (``parity``)."""
from .bvh import Bvh, BvhStackOverflowError
from .ground_truth import GroundTruth
from .hits import HitRecord
from .parity import cell_labels
from .trace import TriangleTracer, trace_reference
from .traverse import Segments, Traverser
from .windows import Windows

__all__ = ["Bvh", "BvhStackOverflowError", "GroundTruth", "HitRecord", "TriangleTracer",
           "trace_reference", "Segments", "Traverser", "Windows", "cell_labels"]
