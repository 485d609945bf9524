"""The deformed voxel grid: deformed corners, face triangles, AABBs, Jacobians, inversion.

A :class:`DeformedGrid` is a :class:`~nif_cl.geometry.voxelize.VoxelGrid` (the rest voxels) plus a
deformation ``f(x; θ)`` and one pose ``θ``.  The ``(R+1)^3`` rest corners ``(i,j,k)/R``
are deformed with ``deformation.forward``; a deformed voxel is the hexahedron of its 8
deformed corners (docs/design.md §3–4).  What does not depend on the pose (corner tables, face
triangles, face neighbours, rest corners) is the grid's
:class:`~nif_cl.geometry.topology.VoxelTopology`, shared with the traverser; a DeformedGrid is
that topology plus one pose.

Choices made here where the paper and docs/design.md are silent:

* **Face triangles.**  Face ``f`` (``0:-x 1:+x 2:-y 3:+y 4:-z 5:+z``) is the quad of its 4
  corners in the cyclic order that is counter-clockwise seen from *outside* the voxel in
  rest space, rotated to start at the face corner of smallest global corner id ``q0``;
  triangle ``2f`` is ``(q0, q1, q2)`` and ``2f+1`` is ``(q0, q2, q3)``.  So both
  triangles of every face are oriented outward for the owning voxel in rest space (right
  hand rule: ``(b-a)×(c-a)`` points out), and the neighbour across the face produces the same
  two triangles (same global corner ids; opposite orientation, and possibly swapped ``t``
  indices ``2f``/``2f+1``).  Because the global corner id is increasing in each of
  ``i, j, k``, ``q0`` is always the face corner with the smaller coordinates on both free
  axes, and the diagonal runs from it to the opposite corner.
* **Trilinear map and Jacobian.**  Inside voxel ``(x,y,z)`` at local ``(u,v,w) ∈ [0,1]^3``
  the deformed point is ``Σ_c w_c(u,v,w) X_c`` (CONVENTIONS weights).  :meth:`jacobian`
  is its derivative with respect to the *rest* position, ``∂X/∂r = R · ∂X/∂(u,v,w)``.
  At a corner the columns are ``R`` times the three voxel edges leaving that corner, so
  :attr:`corner_det` is ``R^3 · det(edges)``.
* **Inversion.**  A voxel is inverted when ``corner_det ≤ 0`` at any of its 8 corners
  (docs/design.md §3), with ``corner_det`` in closed form
  (:func:`~nif_cl.geometry.topology.corner_dets`, the one determinant rule the traverser
  uses too).  This is the standard corner test; it does not prove the trilinear map is
  injective inside the voxel.  Construction raises :class:`InvertedVoxelsError` unless
  ``allow_inverted=True``; :attr:`inverted` is the mask either way.
* **Corners.**  All ``(R+1)^3`` corners are deformed (not only those of occupied voxels),
  so ``corners`` is indexed by global corner id.  Non-finite deformed corners raise
  :class:`ValueError`.
* **Rest point of an interior deformed point** (:meth:`rest_point`): Newton's method on the
  trilinear map of the voxel, started at the voxel centre; raises :class:`ValueError` when
  it does not converge.  (On face triangles the exact rest point is the barycentric one,
  docs/design.md §4; see :mod:`nif_cl.reference.hexahedron`.)
"""
from __future__ import annotations

import numpy as np

from .topology import FACE_NORMALS, FACE_QUADS, VoxelTopology, corner_dets, inverted_mask

__all__ = ["DeformedGrid", "InvertedVoxelsError", "FACE_QUADS", "FACE_NORMALS",
           "trilinear_weights", "trilinear_weight_grads"]

_LOCAL = np.array([[c & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], dtype=np.float64)


class InvertedVoxelsError(ValueError):
    """Occupied voxels whose trilinear Jacobian determinant is ≤ 0 at some corner.

    Attributes: ``count``, ``voxels`` (``(count,3)`` voxel coordinates), ``occ_indices``,
    ``theta`` (the pose), ``min_det``.
    """

    def __init__(self, count, voxels, occ_indices, theta, min_det, n_total):
        self.count = int(count)
        self.voxels = np.asarray(voxels)
        self.occ_indices = np.asarray(occ_indices)
        self.theta = np.asarray(theta)
        self.min_det = float(min_det)
        first = ", ".join(str(tuple(int(a) for a in v)) for v in self.voxels[:5])
        more = "" if self.count <= 5 else f" and {self.count - 5} more"
        super().__init__(
            f"{self.count} of {n_total} occupied voxels are inverted (trilinear Jacobian "
            f"det <= 0 at a corner; smallest det {self.min_det:.4g}) at pose theta="
            f"{np.array2string(self.theta, precision=6, separator=', ')}: voxels (x, y, z) "
            f"{first}{more}. Use a milder pose or DeformedGrid(..., allow_inverted=True) "
            "to inspect grid.inverted.")


def trilinear_weights(uvw):
    """``(n,8)`` trilinear weights ``w_c`` at local coordinates ``uvw (n,3)``."""
    uvw = np.asarray(uvw, dtype=np.float64)
    u, v, w = uvw[:, 0:1], uvw[:, 1:2], uvw[:, 2:3]
    dx, dy, dz = _LOCAL[:, 0], _LOCAL[:, 1], _LOCAL[:, 2]
    return (np.where(dx, u, 1 - u) * np.where(dy, v, 1 - v) * np.where(dz, w, 1 - w))


def trilinear_weight_grads(uvw):
    """``(n,8,3)`` derivatives ``∂w_c/∂(u,v,w)``."""
    uvw = np.asarray(uvw, dtype=np.float64)
    u, v, w = uvw[:, 0:1], uvw[:, 1:2], uvw[:, 2:3]
    dx, dy, dz = _LOCAL[:, 0], _LOCAL[:, 1], _LOCAL[:, 2]
    fu, fv, fw = np.where(dx, u, 1 - u), np.where(dy, v, 1 - v), np.where(dz, w, 1 - w)
    su, sv, sw = np.where(dx, 1.0, -1.0), np.where(dy, 1.0, -1.0), np.where(dz, 1.0, -1.0)
    su, sv, sw = (np.broadcast_to(s, fu.shape) for s in (su, sv, sw))
    return np.stack([su * fv * fw, fu * sv * fw, fu * fv * sw], axis=-1)


def _as_theta(theta, deformation):
    th = np.asarray(theta, dtype=np.float64)
    if th.ndim == 0:
        th = th.reshape(1)
    if th.ndim != 1:
        raise ValueError(f"theta must be a 1-D pose vector, got shape {th.shape}")
    if not np.isfinite(th).all():
        raise ValueError(f"theta has non-finite entries: {th}")
    params = getattr(deformation, "parameters", None)
    if params is not None and len(params) != th.size:
        raise ValueError(f"theta has {th.size} entries but the deformation "
                         f"{getattr(deformation, 'name', type(deformation).__name__)!r} has "
                         f"{len(params)} parameters")
    return th


class DeformedGrid:
    """Occupied voxels of ``voxels`` deformed by ``deformation`` at pose ``theta``.

    Attributes: ``voxels``, ``deformation``, ``theta``, ``resolution``, ``topology`` (the
    :class:`~nif_cl.geometry.topology.VoxelTopology` of ``voxels``, shared: by default
    ``VoxelTopology.of(voxels)``), from it ``rest_corners ((R+1)^3,3)``, ``corner_ids
    (N,8)``, ``face_corner_ids (N,12,3) int64``, ``face_neighbors (N,6) int32`` (occupied
    index across each face or −1; all read-only); and of the pose ``corners ((R+1)^3,3)
    float64``, ``corners_f32`` (C-contiguous float32 copy for the device), ``lowers/uppers
    (N,3)`` AABBs of the deformed hexahedra, ``corner_det (N,8)``
    (:func:`~nif_cl.geometry.topology.corner_dets`), ``inverted (N,) bool``
    (:func:`~nif_cl.geometry.topology.inverted_mask`).
    """

    def __init__(self, voxels, deformation, theta, allow_inverted: bool = False, *,
                 topology=None):
        if not hasattr(deformation, "forward") or not hasattr(deformation, "jacobian"):
            raise TypeError("deformation must have forward(x, theta) and jacobian(x, theta)")
        for name in ("resolution", "occupied"):
            if not hasattr(voxels, name):
                raise TypeError(f"voxels must be a VoxelGrid (missing .{name})")
        self.voxels = voxels
        self.deformation = deformation
        self.resolution = int(voxels.resolution)
        self.allow_inverted = bool(allow_inverted)
        if topology is None:
            topology = VoxelTopology.of(voxels)
        elif not isinstance(topology, VoxelTopology) or not topology.matches(voxels):
            raise ValueError("topology must be the VoxelTopology of these voxels")
        self.topology = topology
        self.rest_corners = topology.rest_corners
        self.corner_ids = topology.corner_ids
        self.face_corner_ids = topology.face_corner_ids
        self.face_neighbors = topology.face_neighbors
        if self.n_occupied == 0:
            raise ValueError("the voxel grid has no occupied voxels")
        self._set_pose(theta)

    # ----------------------------------------------------------------- construction
    def _deform(self, theta):
        X = np.asarray(self.deformation.forward(self.rest_corners, theta), dtype=np.float64)
        if X.shape != self.rest_corners.shape:
            raise ValueError(f"deformation.forward returned shape {X.shape} for "
                             f"{self.rest_corners.shape} rest corners")
        bad = ~np.isfinite(X).all(axis=1)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(f"the deformation gave {int(bad.sum())} non-finite corners at "
                             f"theta={theta.tolist()} (first: rest corner "
                             f"{self.rest_corners[i].tolist()})")
        return X

    def _set_pose(self, theta):
        th = _as_theta(theta, self.deformation)
        X = self._deform(th)
        C = X[self.corner_ids]  # (N,8,3)
        lowers, uppers = C.min(axis=1), C.max(axis=1)
        det = corner_dets(C, self.resolution)
        inv = inverted_mask(det)
        if inv.any() and not self.allow_inverted:
            occ_idx = np.flatnonzero(inv)
            raise InvertedVoxelsError(inv.sum(), np.asarray(self.voxels.occupied)[occ_idx],
                                      occ_idx, th, det.min(), self.n_occupied)
        self.theta = th
        self.corners = X
        self.corners_f32 = np.ascontiguousarray(X, dtype=np.float32)
        self.lowers, self.uppers = lowers, uppers
        self.corner_det = det
        self.inverted = inv

    # ----------------------------------------------------------------- poses
    def with_pose(self, theta, allow_inverted=None) -> "DeformedGrid":
        """A new grid at pose ``theta`` sharing this grid's voxels and topology."""
        return DeformedGrid(self.voxels, self.deformation, theta,
                            self.allow_inverted if allow_inverted is None else allow_inverted,
                            topology=self.topology)

    def refit(self, theta) -> "DeformedGrid":
        """Move this grid to pose ``theta`` in place (same voxels); returns ``self``.
        On :class:`InvertedVoxelsError` the grid keeps its previous pose."""
        self._set_pose(theta)
        return self

    def corners_for_poses(self, thetas) -> np.ndarray:
        """``(B, (R+1)^3, 3)`` float64 deformed corners for a batch of poses ``(B,P)``
        (no inversion check)."""
        th = np.asarray(thetas, dtype=np.float64)
        if th.ndim == 1:
            th = th[None]
        if th.ndim != 2:
            raise ValueError(f"thetas must be (B, P), got shape {th.shape}")
        out = np.empty((th.shape[0],) + self.rest_corners.shape, dtype=np.float64)
        for b in range(th.shape[0]):
            out[b] = self._deform(_as_theta(th[b], self.deformation))
        return out

    # ----------------------------------------------------------------- geometry
    @property
    def n_occupied(self) -> int:
        return int(self.corner_ids.shape[0])

    def __len__(self):
        return self.n_occupied

    def __repr__(self):
        return (f"DeformedGrid(resolution={self.resolution}, occupied={self.n_occupied}, "
                f"theta={self.theta.tolist()}, inverted={int(self.inverted.sum())})")

    @property
    def voxel_corners(self) -> np.ndarray:
        """``(N,8,3)`` deformed corners of each occupied voxel (local corner order)."""
        return self.corners[self.corner_ids]

    @property
    def rest_face_triangles(self) -> np.ndarray:
        """``(N,12,3,3)`` float64 face triangles in rest space."""
        return self.rest_corners[self.face_corner_ids]

    def face_triangles(self, dtype=np.float64) -> np.ndarray:
        """``(N,12,3,3)`` face triangles in deformed space (float32: from
        ``corners_f32``, bit-identical to what the device sees)."""
        src = self.corners_f32 if np.dtype(dtype) == np.float32 else self.corners
        return src[self.face_corner_ids]

    def _check_query(self, occ_index, uvw):
        occ = np.atleast_1d(np.asarray(occ_index, dtype=np.int64))
        uvw = np.asarray(uvw, dtype=np.float64).reshape(-1, 3)
        if occ.size == 1 and uvw.shape[0] > 1:
            occ = np.repeat(occ, uvw.shape[0])
        if occ.shape[0] != uvw.shape[0]:
            raise ValueError(f"occ_index has {occ.shape[0]} entries but uvw has "
                             f"{uvw.shape[0]} rows")
        if occ.size and (occ.min() < 0 or occ.max() >= self.n_occupied):
            raise IndexError(f"occupied index out of range [0, {self.n_occupied})")
        return occ, uvw

    def point(self, occ_index, uvw) -> np.ndarray:
        """``(n,3)`` deformed point of the trilinear map at local ``uvw``."""
        occ, uvw = self._check_query(occ_index, uvw)
        C = self.corners[self.corner_ids[occ]]  # (n,8,3)
        return np.einsum("nc,ncd->nd", trilinear_weights(uvw), C)

    def jacobian(self, occ_index, uvw) -> np.ndarray:
        """``(n,3,3)`` trilinear Jacobian ``∂(deformed)/∂(rest)`` (includes ``R = 1/h``)."""
        occ, uvw = self._check_query(occ_index, uvw)
        C = self.corners[self.corner_ids[occ]]
        G = trilinear_weight_grads(uvw)  # (n,8,3)
        return np.einsum("ncd,nca->nda", C, G) * self.resolution

    def inverse_transpose_normal(self, occ_index, uvw, n_rest) -> np.ndarray:
        """``(n,3)`` normalized ``J^{-T} n_rest`` (rest normal → deformed normal)."""
        J = self.jacobian(occ_index, uvw)
        n = np.asarray(n_rest, dtype=np.float64).reshape(-1, 3)
        if n.shape[0] == 1 and J.shape[0] > 1:
            n = np.repeat(n, J.shape[0], axis=0)
        if n.shape[0] != J.shape[0]:
            raise ValueError(f"n_rest has {n.shape[0]} rows, expected {J.shape[0]}")
        m = np.linalg.solve(np.swapaxes(J, 1, 2), n[..., None])[..., 0]
        return m / np.linalg.norm(m, axis=1, keepdims=True)

    def rest_point(self, occ_index, x, tol=1e-12, max_iter=50):
        """Rest point(s) of deformed point(s) ``x (n,3)`` by inverting voxel ``occ_index``'s
        trilinear map with Newton's method; returns ``(rest (n,3), uvw (n,3))``."""
        x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
        occ, uvw = self._check_query(occ_index, np.full_like(x, 0.5))
        C = self.corners[self.corner_ids[occ]]
        scale = np.abs(C - C.mean(axis=1, keepdims=True)).max(axis=(1, 2)) + 1e-300
        for _ in range(max_iter):
            X = np.einsum("nc,ncd->nd", trilinear_weights(uvw), C)
            r = X - x
            if (np.abs(r).max(axis=1) <= tol * scale).all():
                break
            Jl = np.einsum("ncd,nca->nda", C, trilinear_weight_grads(uvw))
            uvw = uvw - np.linalg.solve(Jl, r[..., None])[..., 0]
        else:
            X = np.einsum("nc,ncd->nd", trilinear_weights(uvw), C)
            if not (np.abs(X - x).max(axis=1) <= tol * scale * 1e3).all():
                raise ValueError("rest_point: Newton on the trilinear map did not converge")
        vox = np.asarray(self.voxels.occupied, dtype=np.float64)[occ]
        return (vox + uvw) / self.resolution, uvw

    @property
    def nbytes(self) -> int:
        """Bytes of the per-pose and topology arrays held here (not the VoxelGrid)."""
        arrs = [self.rest_corners, self.corners, self.corners_f32, self.corner_ids,
                self.face_corner_ids, self.face_neighbors, self.lowers, self.uppers,
                self.corner_det, self.inverted]
        return int(sum(a.nbytes for a in arrs))
