"""The topology of a voxel grid's occupied voxels as hexahedra, built once (issue 12).

A :class:`VoxelTopology` is everything about the occupied voxels of a
:class:`~nif_cl.geometry.voxelize.VoxelGrid` that does not depend on a pose: which lattice
corners they use, their local corner tables, the neighbour across each face, the face
triangles and the rest positions.  A pose adds deformed corners on top of it
(:class:`~nif_cl.geometry.grid.DeformedGrid` on the host, :class:`~nif_cl.rt.traverse.Traverser`
on the device); both get their topology from :meth:`VoxelTopology.of`, so the two describe
the same hexahedra with the same arrays.

The one corner-determinant rule lives here too: :func:`corner_dets` (the trilinear
Jacobian determinant ``det(R·[e_u e_v e_w])`` at each of a voxel's 8 corners, closed form)
and :func:`inverted_mask` (a voxel is inverted when that determinant is ``<= 0`` at any of
its corners, docs/design.md §3).

Indexing (CONVENTIONS "Coordinates and indexing"): global corner id
``(i*(R+1) + j)*(R+1) + k`` of lattice corner ``(i, j, k)``; local corner
``c = dx + 2*dy + 4*dz``; faces ``0:-x 1:+x 2:-y 3:+y 4:-z 5:+z``, face ``f`` of a voxel is
face ``f^1`` of its neighbour.

Choices made here where docs/design.md and the issue are silent:

* **Two corner numberings.**  ``corner_ids`` index the full ``(R+1)^3`` lattice
  (``rest_corners``: what :class:`DeformedGrid` deforms and exposes); ``cids`` index the
  compact table of the ``M`` corners used by occupied voxels (``used_rest_corners``, in
  increasing global id: what the traverser deforms and uploads).  The compact ids keep the
  order of the global ids, so "the face corner of smallest global id" is also the one of
  smallest compact id.
* **Shared and read-only.**  :meth:`VoxelTopology.of` keeps one topology per VoxelGrid
  object (a weak-key cache: it does not keep the grid alive) and checks on every hit that
  the grid's resolution and ``occupied`` voxels still equal the snapshot it was built from
  (O(N); a mismatch rebuilds).  Because one topology serves many grids and traversers, all
  its arrays are read-only.
* **Lazy lattice arrays.**  ``rest_corners`` (``(R+1)^3 × 3`` float64) and
  ``face_corner_ids`` (``N × 12 × 3`` int64) are made on first use, so a traverser, which
  needs neither, does not pay for them.
"""
from __future__ import annotations

import threading
import weakref

import numpy as np

__all__ = ["VoxelTopology", "corner_dets", "inverted_mask", "FACE_QUADS", "FACE_NORMALS",
           "CORNER_OFFSETS"]

# Local corner c = dx + 2*dy + 4*dz; quads counter-clockwise seen from outside.
FACE_QUADS = np.array([
    [0, 4, 6, 2],  # 0: -x
    [1, 3, 7, 5],  # 1: +x
    [0, 1, 5, 4],  # 2: -y
    [2, 6, 7, 3],  # 3: +y
    [0, 2, 3, 1],  # 4: -z
    [4, 5, 7, 6],  # 5: +z
], dtype=np.int64)
FACE_NORMALS = np.array([[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1],
                         [0, 0, 1]], dtype=np.float64)
#: ``(8,3)`` offsets ``(dx, dy, dz)`` of local corner ``c``
CORNER_OFFSETS = np.array([[c & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)],
                          dtype=np.int64)
for _a in (FACE_QUADS, FACE_NORMALS, CORNER_OFFSETS):
    _a.setflags(write=False)


def corner_dets(C8, R):
    """``(..., 8)`` determinants of ``R·[e_u e_v e_w]`` at each local corner of voxels with
    corners ``C8 (..., 8, 3)`` (the edges leaving the corner; DeformedGrid.corner_det)."""
    # closed-form 3x3 determinant u . (v x w), vectorized over every voxel and corner at once
    # (np.linalg.det on millions of 3x3 blocks dominated set_pose at large R); the same
    # value up to rounding.  The edge along axis a at corner c is hi - lo of the corner pair
    # {c, c ^ 2^a}, whichever of the two c is.
    C8 = np.asarray(C8, dtype=np.float64)
    X = np.moveaxis(C8, -1, 0).reshape((3,) + C8.shape[:-2] + (2, 2, 2)) * R  # [.., dz, dy, dx]
    u = X[..., :, :, 1:] - X[..., :, :, :1]      # broadcast over dx: (3, ..., 2, 2, 1)
    v = X[..., :, 1:, :] - X[..., :, :1, :]
    w = X[..., 1:, :, :] - X[..., :1, :, :]
    det = (u[0] * (v[1] * w[2] - v[2] * w[1]) - v[0] * (u[1] * w[2] - u[2] * w[1])
           + w[0] * (u[1] * v[2] - u[2] * v[1]))
    return det.reshape(C8.shape[:-2] + (8,))


def inverted_mask(det):
    """``(...)`` bool: inverted voxels from their ``(..., 8)`` corner determinants (``<= 0``
    at any corner; a NaN determinant is not ``<= 0``, as before)."""
    return (np.asarray(det) <= 0).any(axis=-1)


def _readonly(a):
    a.setflags(write=False)
    return a


def _face_corner_ids(corner_ids):
    """``(N,12,3)`` corner ids of the face triangles from ``(N,8)`` corner ids: face ``f``'s
    quad rotated to start at its smallest id ``q0``, triangles ``(q0,q1,q2)``,
    ``(q0,q2,q3)`` (DeformedGrid's module docstring)."""
    N = corner_ids.shape[0]
    quads = corner_ids[:, FACE_QUADS]  # (N,6,4)
    start = np.argmin(quads, axis=2)  # (N,6): smallest id
    rot = (start[..., None] + np.arange(4)) % 4
    q = np.take_along_axis(quads, rot, axis=2)
    tris = np.empty((N, 6, 2, 3), dtype=corner_ids.dtype)
    tris[:, :, 0] = q[:, :, [0, 1, 2]]
    tris[:, :, 1] = q[:, :, [0, 2, 3]]
    return tris.reshape(N, 12, 3)


class VoxelTopology:
    """Pose-independent hexahedron topology of the occupied voxels of a VoxelGrid.

    Make one with :meth:`of` (shared per VoxelGrid) or ``VoxelTopology(voxels)`` (a fresh
    one).  Attributes (all read-only arrays):

    * ``resolution`` ``R``, ``n_occupied`` ``N``, ``n_corners`` ``M`` (corners used by
      occupied voxels), ``occupied (N,3) int64`` (snapshot of ``voxels.occupied``);
    * ``corner_ids (N,8) int64`` global corner ids (local order ``c = dx + 2dy + 4dz``);
    * ``used_corner_ids (M,) int64`` the sorted global ids in use, ``cids (N,8) int32``
      compact ids into them (``used_corner_ids[cids] == corner_ids``),
      ``used_rest_corners (M,3) float64`` their rest positions;
    * ``face_neighbors (N,6) int32`` occupied index across each face, or −1;
    * ``occ4 (N,4) int32`` the voxel coordinates padded to 4 (the traverser's upload);
    * lazily: ``rest_corners ((R+1)^3,3) float64`` every lattice corner by global id, and
      ``face_corner_ids (N,12,3) int64`` global ids of the 12 face triangles.
    """

    _cache = weakref.WeakKeyDictionary()
    _cache_lock = threading.Lock()

    def __init__(self, voxels):
        for name in ("resolution", "occupied", "index_of"):
            if not hasattr(voxels, name):
                raise TypeError(f"voxels must be a VoxelGrid (missing .{name})")
        self.resolution = R = int(voxels.resolution)
        occ = np.array(voxels.occupied, dtype=np.int64).reshape(-1, 3)
        self.occupied = _readonly(occ)
        self.n_occupied = N = occ.shape[0]
        R1 = R + 1
        dx, dy, dz = CORNER_OFFSETS.T
        gids = ((occ[:, 0:1] + dx) * R1 + (occ[:, 1:2] + dy)) * R1 + (occ[:, 2:3] + dz)
        self.corner_ids = _readonly(gids)
        used, inv = np.unique(gids, return_inverse=True)
        self.used_corner_ids = _readonly(used)
        self.cids = _readonly(inv.reshape(N, 8).astype(np.int32))
        self.n_corners = int(used.size)
        ijk = np.stack([used // (R1 * R1), (used // R1) % R1, used % R1], axis=1)
        self.used_rest_corners = _readonly(ijk.astype(np.float64) / R)
        index_of = np.asarray(voxels.index_of)
        nbr = np.full((N, 6), -1, dtype=np.int32)
        for f in range(6):
            axis, step = f // 2, (-1 if f % 2 == 0 else 1)
            q = occ.copy()
            q[:, axis] += step
            ok = (q[:, axis] >= 0) & (q[:, axis] < R)
            nbr[ok, f] = index_of[(q[ok, 0] * R + q[ok, 1]) * R + q[ok, 2]]
        self.face_neighbors = _readonly(nbr)
        occ4 = np.zeros((N, 4), dtype=np.int32)
        occ4[:, :3] = occ
        self.occ4 = _readonly(occ4)
        self._lazy_lock = threading.Lock()
        self._rest_corners = None
        self._face_corner_ids = None

    @classmethod
    def of(cls, voxels) -> "VoxelTopology":
        """The shared topology of VoxelGrid ``voxels`` (built on first use; rebuilt when the
        grid's resolution or occupied voxels no longer match it)."""
        try:
            with cls._cache_lock:
                topo = cls._cache.get(voxels)
        except TypeError:       # not weak-referenceable / hashable: no cache
            return cls(voxels)
        if topo is not None and topo.matches(voxels):
            return topo
        topo = cls(voxels)
        with cls._cache_lock:
            cls._cache[voxels] = topo
        return topo

    def matches(self, voxels) -> bool:
        """Whether this topology is that of ``voxels`` (same resolution and occupied voxels)."""
        occ = np.asarray(voxels.occupied)
        return (int(voxels.resolution) == self.resolution and occ.shape == self.occupied.shape
                and np.array_equal(occ, self.occupied))

    # ----------------------------------------------------------------- lazy lattice arrays
    @property
    def rest_corners(self) -> np.ndarray:
        """``((R+1)^3,3) float64`` rest positions ``(i,j,k)/R`` of every lattice corner."""
        if self._rest_corners is None:
            with self._lazy_lock:
                if self._rest_corners is None:
                    R = self.resolution
                    g = np.arange(R + 1, dtype=np.float64) / R
                    rest = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
                    self._rest_corners = _readonly(rest)
        return self._rest_corners

    @property
    def face_corner_ids(self) -> np.ndarray:
        """``(N,12,3) int64`` global corner ids of the face triangles ``2f``, ``2f+1``."""
        if self._face_corner_ids is None:
            with self._lazy_lock:
                if self._face_corner_ids is None:
                    self._face_corner_ids = _readonly(_face_corner_ids(self.corner_ids))
        return self._face_corner_ids

    # ----------------------------------------------------------------- poses
    def voxel_corners(self, X) -> np.ndarray:
        """``(..., N, 8, 3)`` corners of each occupied voxel from deformed corners ``X``:
        ``(..., M, 3)`` (the compact table, ``used_rest_corners`` deformed) or
        ``(..., (R+1)^3, 3)`` (the lattice, ``rest_corners`` deformed).  When both sizes
        agree (every voxel occupied) the two tables are the same."""
        X = np.asarray(X)
        if X.ndim < 2 or X.shape[-1] != 3:
            raise ValueError(f"deformed corners must be (..., n, 3), got shape {X.shape}")
        n = X.shape[-2]
        if n == self.n_corners:
            return X[..., self.cids, :]
        if n == (self.resolution + 1) ** 3:
            return X[..., self.corner_ids, :]
        raise ValueError(f"deformed corners must number {self.n_corners} (used) or "
                         f"{(self.resolution + 1) ** 3} (lattice), got {n}")

    def corner_dets(self, X) -> np.ndarray:
        """``(..., N, 8)`` :func:`corner_dets` of the voxels for deformed corners ``X``
        (see :meth:`voxel_corners`)."""
        return corner_dets(self.voxel_corners(X), self.resolution)

    def inverted(self, X) -> np.ndarray:
        """``(..., N)`` bool inverted mask (:func:`inverted_mask`) for deformed corners ``X``."""
        return inverted_mask(self.corner_dets(X))

    # ----------------------------------------------------------------- misc
    def __len__(self):
        return self.n_occupied

    def __repr__(self):
        return (f"VoxelTopology(resolution={self.resolution}, occupied={self.n_occupied}, "
                f"corners={self.n_corners})")

    @property
    def nbytes(self) -> int:
        """Bytes of the arrays made so far (the lazy ones only once made)."""
        arrs = [self.occupied, self.corner_ids, self.used_corner_ids, self.cids,
                self.used_rest_corners, self.face_neighbors, self.occ4]
        arrs += [a for a in (self._rest_corners, self._face_corner_ids) if a is not None]
        return int(sum(a.nbytes for a in arrs))
