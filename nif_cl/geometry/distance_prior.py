"""The rest mesh's signed distance at the vertices of a dense grid: the field's distance prior.

``prior_values(mesh, Rp)`` is what a model with ``ModelConfig.distance_prior`` writes into
its field's ``"prior"`` block (:mod:`nif_cl.nn.prior`, docs/design.md §10): at each vertex
``(i, j, k)/Rp`` of the rest cube, the signed distance to the rest mesh (libigl's
``signed_distance`` with the winding-number sign: negative inside, positive outside; for an
open or non-watertight mesh the generalized winding number decides, ``> 0.5`` inside) in
units of the grid's cell ``1/Rp``, clamped to ``±PRIOR_CLAMP_VOXELS``.  The rest mesh is
pose-independent, and the network sees rest points only, so one grid serves every pose.

Cost: one closest-point and one winding-number query per vertex, ``(Rp+1)^3`` of them
(35 937 at ``Rp = 32``); a bound on ``Rp`` (:data:`MAX_PRIOR_RESOLUTION`) bounds the
memory.
"""
from __future__ import annotations

import numpy as np

from .voxelize import as_vertices_faces

__all__ = ["MAX_PRIOR_RESOLUTION", "PRIOR_CLAMP_VOXELS", "prior_values", "signed_distance"]

#: the prior's values are clamped to this many grid cells either side of the surface
PRIOR_CLAMP_VOXELS = 2.0
#: largest prior resolution (513^3 floats = 540 MB would be the next step up)
MAX_PRIOR_RESOLUTION = 512


def signed_distance(mesh, points) -> np.ndarray:
    """``(n,)`` float64: signed distance from ``points (n, 3)`` to ``mesh`` (negative inside,
    by the winding number)."""
    import igl

    V, F = as_vertices_faces(mesh)
    P = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
    if P.shape[0] == 0:
        return np.zeros(0)
    S = igl.signed_distance(P, V, F, sign_type=igl.SIGNED_DISTANCE_TYPE_WINDING_NUMBER)[0]
    return np.asarray(S, dtype=np.float64)


def prior_values(mesh, resolution: int, clamp: float = PRIOR_CLAMP_VOXELS) -> np.ndarray:
    """``(Rp+1, Rp+1, Rp+1)`` float64 indexed ``[x, y, z]``: the clamped signed distance of
    ``mesh`` (rest-cube coordinates) at the grid vertices ``(i, j, k)/Rp``, in cells."""
    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)) or \
            not 1 <= int(resolution) <= MAX_PRIOR_RESOLUTION:
        raise ValueError(f"prior resolution must be an integer in [1, {MAX_PRIOR_RESOLUTION}],"
                         f" got {resolution!r}")
    if not (isinstance(clamp, (int, float, np.integer, np.floating)) and
            np.isfinite(clamp) and clamp > 0):
        raise ValueError(f"clamp must be a positive finite number, got {clamp!r}")
    R = int(resolution)
    g = np.arange(R + 1, dtype=np.float64) / R
    Q = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    s = signed_distance(mesh, Q) * R
    return np.clip(s, -float(clamp), float(clamp)).reshape(R + 1, R + 1, R + 1)
