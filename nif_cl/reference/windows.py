"""Float64 reference of the query normals: :func:`rest_to_deformed_normal` in the plain
``einsum`` / ``np.cross`` form, against which :func:`nif_cl.rt.windows.rest_to_deformed_normal`
(and through it the query engine's ``J^{-T}`` in ``cl/query.cl``) is checked bit for bit.
"""
from __future__ import annotations

import numpy as np


def rest_to_deformed_normal(n_rest, voxel, rest_point, voxel_corners, occupied, resolution):
    """``normalize(J^{-T} n_rest)`` written plainly (``einsum`` over the trilinear weight
    gradients, ``np.cross``): the formula :func:`nif_cl.rt.windows.rest_to_deformed_normal`
    evaluates faster, with the same products in the same order.  Arguments as there
    (``voxel (m,)`` into ``voxel_corners (N,8,3)``)."""
    from ..geometry.grid import trilinear_weight_grads

    C8 = np.asarray(voxel_corners, dtype=np.float64)[np.asarray(voxel, dtype=np.int64)]
    n = np.asarray(n_rest, dtype=np.float64).reshape(-1, 3)
    p = np.asarray(rest_point, dtype=np.float64).reshape(-1, 3)
    occ = np.asarray(occupied, dtype=np.float64)[np.asarray(voxel, dtype=np.int64)]
    uvw = np.clip(p * int(resolution) - occ, 0.0, 1.0)
    J = np.einsum("ncd,nca->nda", C8, trilinear_weight_grads(uvw))
    Ju, Jv, Jw = J[:, :, 0], J[:, :, 1], J[:, :, 2]
    cvw, cwu, cuv = np.cross(Jv, Jw), np.cross(Jw, Ju), np.cross(Ju, Jv)
    det = np.einsum("nd,nd->n", Ju, cvw)
    m = (n[:, 0:1] * cvw + n[:, 1:2] * cwu + n[:, 2:3] * cuv) * np.sign(det)[:, None]
    ln = np.linalg.norm(m, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(ln > 0, m / np.where(ln > 0, ln, 1.0), 0.0)
