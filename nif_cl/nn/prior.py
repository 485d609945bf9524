"""The distance prior: a dense scalar grid over the rest cube, read as extra network inputs.

``FieldConfig.prior_resolution = Rp > 0`` (docs/design.md §10) gives the field one more
parameter block, ``"prior"``: ``(Rp+1)^3`` float32 values at the vertices ``i/Rp`` of a
dense grid over ``[0, 1]^3``, indexed ``ix + (Rp+1)·(iy + (Rp+1)·iz)``.  Each encoded point
(the window's points and, with midpoints, the segment midpoints) gets one more input column:
the trilinear interpolation of the grid at that point (cell choice as the hash grid's, §10),
0 for an invalid slot.  The values are *data*: they belong to group ``"prior_grid"``, whose
gradient is never written, so Adam leaves them as set (no weight-decay group lists it) and
the model file stores them with the other parameters.

What a model puts there (:func:`nif_cl.geometry.distance_prior.prior_values`): the rest
mesh's signed distance at the grid's vertices, in voxels, clamped to
``±PRIOR_CLAMP_VOXELS``.  The network then sees, beside the hash features, where the
surface crosses a window's segments to within the grid's trilinear error.

Contract (nif_cl/nn/params.py): ``n_params``, ``param_group``, ``init_params(rng)`` (zeros;
draws nothing from ``rng``, so adding the block after the others leaves their initial values
as they were), ``forward(params, offset, points, valid, inputs, col)``.  Kernel:
``cl/prior.cl: prior_sample``; float64 twin: :func:`nif_cl.reference.encoding.prior_sample`.
"""
from __future__ import annotations

import numpy as np

from .. import runtime
from ..geometry.distance_prior import MAX_PRIOR_RESOLUTION

__all__ = ["DistancePrior", "MAX_PRIOR_RESOLUTION"]


class DistancePrior:
    """The prior grid of resolution ``resolution`` on ``queue``'s device."""

    param_group = "prior_grid"

    def __init__(self, resolution: int, queue=None, local_size: int = 64):
        if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)) or \
                not 1 <= int(resolution) <= MAX_PRIOR_RESOLUTION:
            raise ValueError(f"prior resolution must be an integer in [1, "
                             f"{MAX_PRIOR_RESOLUTION}], got {resolution!r}")
        self.resolution = int(resolution)
        self.queue = runtime.get_queue(queue)
        info = runtime.device_info(self.queue)
        self.program = runtime.build_program(self.queue, "prior.cl")
        self._k = runtime.Launcher(self.program, "prior_sample", self.queue,
                                   local_size=min(int(local_size), info.max_work_group_size))
        self._dummy = None

    @property
    def n_params(self) -> int:
        return (self.resolution + 1) ** 3

    def init_params(self, rng=None) -> np.ndarray:
        """Zeros (the model writes the values); ``rng`` is not drawn from."""
        return np.zeros(self.n_params, np.float32)

    def forward(self, params, offset, points, valid, inputs, col, wait_for=None):
        """Enqueue ``inputs[:, col + p] =`` the grid at ``points (N, P, 3)`` float32 (device
        arrays, or host arrays copied over; ``valid (N, P)`` uint8 or None: every point
        valid; an invalid point gets 0).
        ``params``: the flat float32 buffer (``pyopencl.array.Array``); ``offset``: the
        block's offset in floats.  Returns the event (None when there is nothing to do)."""
        import pyopencl.array as cla

        if not isinstance(points, cla.Array):
            points = cla.to_device(self.queue, np.ascontiguousarray(points, np.float32))
        if valid is not None and not isinstance(valid, cla.Array):
            valid = cla.to_device(self.queue, np.ascontiguousarray(valid, np.uint8))
        n, p = int(points.shape[0]), int(points.shape[1])
        if points.dtype != np.float32 or points.ndim != 3 or points.shape[2] != 3:
            raise ValueError(f"points must be float32 (N, P, 3), got {points.dtype} "
                             f"{points.shape}")
        if inputs.dtype != np.float32 or inputs.ndim != 2 or inputs.shape[0] != n or \
                not 0 <= col <= inputs.shape[1] - p:
            raise ValueError(f"inputs must be float32 ({n}, >= {col + p}), got {inputs.dtype} "
                             f"{inputs.shape}")
        if offset < 0 or offset + self.n_params > params.size:
            raise ValueError(f"the prior block [{offset}, {offset + self.n_params}) exceeds "
                             f"the {params.size} parameters")
        has_v = valid is not None
        if has_v and (valid.dtype != np.uint8 or tuple(valid.shape) != (n, p)):
            raise ValueError(f"valid must be uint8 ({n}, {p}), got {valid.dtype} {valid.shape}")
        if n * p == 0:
            return None
        if not has_v and self._dummy is None:
            self._dummy = cla.zeros(self.queue, 1, np.uint8)
        vb = valid.data if has_v else self._dummy.data
        return self._k(self.queue, n * p, params.data, np.int32(offset),
                       np.int32(self.resolution), points.data, vb, np.int32(has_v),
                       inputs.data, np.int32(inputs.shape[1]), np.int32(col), np.int32(n),
                       np.int32(p), wait_for=wait_for)
