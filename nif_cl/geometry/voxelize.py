"""Voxelization of a rest-cube mesh: exact triangle–box overlap, occupancy and CSR lists.

A voxel ``(x, y, z)`` of a resolution-``R`` grid covers the closed box
``[x h, (x+1) h] × [y h, (y+1) h] × [z h, (z+1) h]`` with ``h = 1/R`` (CONVENTIONS.md).
It is *occupied* when that closed box, grown by ``eps`` on every side, intersects a
triangle of the mesh (docs/design.md §2).

Choices made here where the paper and docs/design.md are silent:

* **Exact test.** Triangle–box overlap is decided by the separating-axis theorem with
  Akenine-Möller's 13 axes (3 box normals, the triangle normal, 9 edge × box-axis cross
  products), evaluated in float64 in *grid units* (rest coordinates times ``R``), relative
  to each box centre.  Degenerate triangles (zero area: segments or points) need no special
  case: the 13 axes still contain every separating axis of a segment or point against a box,
  so they are voxelized exactly as the segment/point they are.
* **Closed, conservative boxes.** ``eps`` (default ``1e-9``, in rest-cube units; it becomes
  ``eps * R`` in grid units) grows every box, so a triangle lying exactly on a voxel face,
  edge or corner counts for *every* voxel that shares it, whatever the rounding of the
  input coordinates.  The traversal relies on this: a surface on a voxel boundary is found
  from either side.  ``eps = 0`` gives the plain closed-box test.
* **Candidates.** Each triangle is tested against the voxels of its (grown) AABB only; the
  triangle–voxel candidate pairs of all triangles are enumerated in chunks of at most
  ``chunk_pairs`` pairs (default ``2**16``), so memory stays bounded even for a triangle
  that spans the whole grid.  The plane test runs first and the 9 edge axes only on the
  survivors.
* **Input.** ``mesh`` is anything with ``.vertices`` ``(V,3)`` and ``.faces`` ``(F,3)``
  (a :class:`nif_cl.geometry.mesh.Mesh`, a ``trimesh.Trimesh``) or a ``(vertices, faces)`` tuple,
  already in the rest cube: vertices outside ``[0,1]^3`` (beyond a round-off tolerance of
  ``1e-12``), non-finite vertices, face indices out of range, an empty mesh and
  ``resolution < 1`` raise :class:`ValueError`.
* **Inside/outside (libigl).** ``inside=True`` stores :attr:`VoxelGrid.corner_inside`, the
  ``(R+1)^3`` corner labels ``igl.fast_winding_number > 0.5`` (meaningful for closed,
  consistently oriented meshes).  ``solid=True`` additionally marks as occupied every voxel
  whose *centre* has winding number > 0.5 (the interior); such voxels carry empty triangle
  lists.  Both default to ``False``: the default grid is a surface shell.
* **Memory bound.** Before allocating anything, :func:`voxelize` and :func:`corner_inside`
  estimate the memory of their arrays that grow with ``R^3`` (:func:`memory_estimate`:
  about 6 bytes a voxel for the occupancy and the index map, 48 more a voxel with
  ``solid`` and 48 a corner with ``inside`` for the winding-number queries; measured
  within 10 % on the default scene at ``R = 256``) and raise
  :class:`VoxelizeMemoryError` (a ``MemoryError`` and a ``ValueError``) naming the
  estimate and the limit in GiB when it exceeds :data:`MEMORY_FRACTION` (0.8) of the
  physical memory (or of the cgroup memory limit, when lower).  At the largest
  resolution, ``R = 2048``, a surface grid needs about 48 GiB.
"""
from __future__ import annotations

import numpy as np

__all__ = ["VoxelGrid", "voxelize", "as_vertices_faces", "triangle_box_overlap",
           "winding_number", "corner_inside", "memory_estimate", "VoxelizeMemoryError",
           "MEMORY_FRACTION"]

DEFAULT_EPS = 1e-9
DEFAULT_CHUNK_PAIRS = 1 << 16
_BOUNDS_TOL = 1e-12
#: :func:`voxelize` refuses a grid whose estimated arrays exceed this fraction of memory.
MEMORY_FRACTION = 0.8


class VoxelizeMemoryError(MemoryError, ValueError):
    """The grid asked for would not fit in memory (raised before allocating it)."""


def _physical_memory():
    """Bytes of physical memory (the cgroup v2 limit when it is lower); None if unknown."""
    import os

    total = None
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        pass
    try:
        with open("/sys/fs/cgroup/memory.max") as f:
            v = f.read().strip()
        if v.isdigit():
            total = int(v) if total is None else min(total, int(v))
    except OSError:
        pass
    return total


def memory_estimate(resolution, *, solid=False, inside=False) -> int:
    """Estimated peak bytes of :func:`voxelize`'s arrays that grow with ``R^3`` (module
    docstring; the triangle lists, which grow with the surface, come on top)."""
    R = int(resolution)
    cells, corners = R ** 3, (R + 1) ** 3
    b = 6 * cells                         # occupancy (bool) + index_of (int32) + slack
    if solid and inside:
        b += 24 * cells + 48 * corners    # kept voxel-centre queries + corner queries
    elif solid:
        b += 48 * cells                   # meshgrid + stacked queries + winding numbers
    elif inside:
        b += 48 * corners
    return b


def _check_memory(nbytes, what):
    total = _physical_memory()
    if total is None:
        return
    limit = MEMORY_FRACTION * total
    if nbytes > limit:
        raise VoxelizeMemoryError(
            f"{what} needs about {nbytes / 2**30:.1f} GiB, more than the limit of "
            f"{limit / 2**30:.1f} GiB ({MEMORY_FRACTION:g} of {total / 2**30:.1f} GiB of "
            "memory); use a lower resolution")


# --------------------------------------------------------------------------- input checks

def as_vertices_faces(mesh):
    """``(vertices float64 (V,3) C-contiguous, faces int64 (F,3) C-contiguous)`` of ``mesh``.

    Accepts an object with ``.vertices``/``.faces`` or a ``(vertices, faces)`` pair.  Raises
    :class:`ValueError` for wrong shapes, non-finite vertices, out-of-range indices or an
    empty mesh; :class:`TypeError` for something that is not a mesh.
    """
    if hasattr(mesh, "vertices") and hasattr(mesh, "faces"):
        V, F = mesh.vertices, mesh.faces
    elif isinstance(mesh, (tuple, list)) and len(mesh) == 2:
        V, F = mesh
    else:
        raise TypeError(
            "expected a mesh with .vertices and .faces, or a (vertices, faces) tuple, got "
            f"{type(mesh).__name__}")
    V = np.ascontiguousarray(np.asarray(V, dtype=np.float64))
    F = np.asarray(F)
    if V.ndim != 2 or V.shape[1] != 3:
        raise ValueError(f"vertices must have shape (V, 3), got {V.shape}")
    if F.ndim != 2 or F.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3) (triangles), got {F.shape}")
    if V.shape[0] == 0 or F.shape[0] == 0:
        raise ValueError(
            f"the mesh is empty ({V.shape[0]} vertices, {F.shape[0]} faces): nothing to voxelize")
    if F.dtype.kind not in "iu":
        if not np.all(np.equal(np.mod(F, 1), 0)):
            raise ValueError("faces must hold integer vertex indices")
    F = np.ascontiguousarray(F, dtype=np.int64)
    bad = ~np.isfinite(V).all(axis=1)
    if bad.any():
        raise ValueError(f"{int(bad.sum())} vertices are not finite (first index "
                         f"{int(np.flatnonzero(bad)[0])})")
    if F.min() < 0 or F.max() >= V.shape[0]:
        raise ValueError(f"face indices must lie in [0, {V.shape[0]}), got range "
                         f"[{int(F.min())}, {int(F.max())}]")
    return V, F


def _check_resolution(resolution) -> int:
    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)):
        raise TypeError(f"resolution must be an int, got {type(resolution).__name__}")
    r = int(resolution)
    if r < 1:
        raise ValueError(f"resolution must be >= 1, got {r}")
    if r > 2048:
        raise ValueError(f"resolution {r} is too large (max 2048: linear ids must fit int32 "
                         "on the device)")
    return r


def _check_in_rest_cube(V):
    lo, hi = V.min(axis=0), V.max(axis=0)
    if (lo < -_BOUNDS_TOL).any() or (hi > 1.0 + _BOUNDS_TOL).any():
        outside = ((V < -_BOUNDS_TOL) | (V > 1.0 + _BOUNDS_TOL)).any(axis=1)
        i = int(np.flatnonzero(outside)[0])
        raise ValueError(
            f"{int(outside.sum())} vertices lie outside the rest cube [0,1]^3 (bounds "
            f"{lo.tolist()} .. {hi.tolist()}; first vertex {i} = {V[i].tolist()}); "
            "normalize the mesh first (Mesh.normalized(resolution))")


# --------------------------------------------------------------------------- SAT

def triangle_box_overlap(tri, centers, half):
    """Separating-axis triangle–box test, vectorized over pairs.

    ``tri`` ``(M,3,3)`` triangle vertices, ``centers`` ``(M,3)`` box centres, ``half`` the
    (scalar) half edge length of the cubic boxes.  Returns an ``(M,)`` bool mask: True when
    the closed box and the closed triangle intersect (touching counts).
    """
    tri = np.asarray(tri, dtype=np.float64)
    centers = np.asarray(centers, dtype=np.float64)
    M = tri.shape[0]
    out = np.zeros(M, dtype=bool)
    if M == 0:
        return out
    v = tri - centers[:, None, :]
    h = float(half)
    # 1) box normals: the triangle's AABB against the box.
    keep = ((v.min(axis=1) <= h) & (v.max(axis=1) >= -h)).all(axis=1)
    idx = np.flatnonzero(keep)
    v = v[idx]
    # 2) the triangle's plane.
    e0 = v[:, 1] - v[:, 0]
    e1 = v[:, 2] - v[:, 1]
    n = np.cross(e0, e1)
    d = np.abs(np.einsum("ij,ij->i", n, v[:, 0]))
    r = h * np.abs(n).sum(axis=1)
    keep = d <= r
    idx, v, e0, e1 = idx[keep], v[keep], e0[keep], e1[keep]
    # 3) nine axes a = unit_k x e_j.
    e2 = v[:, 0] - v[:, 2]
    ok = np.ones(idx.size, dtype=bool)
    vx, vy, vz = v[..., 0], v[..., 1], v[..., 2]  # (m, 3) each: per vertex
    for e in (e0, e1, e2):
        ex, ey, ez = e[:, 0:1], e[:, 1:2], e[:, 2:3]
        # x × e = (0, -ez, ey)
        p = vz * ey - vy * ez
        rr = h * (np.abs(ey) + np.abs(ez))[:, 0]
        ok &= (p.min(axis=1) <= rr) & (p.max(axis=1) >= -rr)
        # y × e = (ez, 0, -ex)
        p = vx * ez - vz * ex
        rr = h * (np.abs(ex) + np.abs(ez))[:, 0]
        ok &= (p.min(axis=1) <= rr) & (p.max(axis=1) >= -rr)
        # z × e = (-ey, ex, 0)
        p = vy * ex - vx * ey
        rr = h * (np.abs(ex) + np.abs(ey))[:, 0]
        ok &= (p.min(axis=1) <= rr) & (p.max(axis=1) >= -rr)
    out[idx[ok]] = True
    return out


def _candidate_ranges(P, R, e):
    """Per triangle (grid units ``P (F,3,3)``), the inclusive voxel index range of its AABB
    against boxes grown by ``e``, clipped to the grid."""
    lo = np.ceil(P.min(axis=1) - 1.0 - e).astype(np.int64)
    hi = np.floor(P.max(axis=1) + e).astype(np.int64)
    np.clip(lo, 0, R - 1, out=lo)
    np.clip(hi, 0, R - 1, out=hi)
    ext = np.maximum(hi - lo + 1, 0)
    return lo, ext


def _overlap_pairs(P, R, e, chunk_pairs):
    """All (linear voxel id, triangle id) pairs that overlap, as one sorted int64 key
    ``vid * F + tid``."""
    F = P.shape[0]
    lo, ext = _candidate_ranges(P, R, e)
    counts = ext.prod(axis=1)
    cum = np.zeros(F + 1, dtype=np.int64)
    np.cumsum(counts, out=cum[1:])
    total = int(cum[-1])
    keys = []
    chunk = max(1, int(chunk_pairs))
    half = 0.5 + e
    for start in range(0, total, chunk):
        g = np.arange(start, min(total, start + chunk), dtype=np.int64)
        t = np.searchsorted(cum, g, side="right") - 1
        local = g - cum[t]
        ey, ez = ext[t, 1], ext[t, 2]
        z = lo[t, 2] + local % ez
        q = local // ez
        y = lo[t, 1] + q % ey
        x = lo[t, 0] + q // ey
        centers = np.stack([x, y, z], axis=1).astype(np.float64) + 0.5
        hit = triangle_box_overlap(P[t], centers, half)
        vid = (x[hit] * R + y[hit]) * R + z[hit]
        keys.append(vid * F + t[hit])
    if not keys:
        return np.zeros(0, dtype=np.int64)
    key = np.concatenate(keys)
    key.sort()
    return key


# --------------------------------------------------------------------------- libigl helpers

def winding_number(mesh, points):
    """``igl.fast_winding_number`` of ``mesh`` at ``points (n,3)`` (float64)."""
    import igl

    V, F = as_vertices_faces(mesh)
    Q = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
    return np.asarray(igl.fast_winding_number(V, F, Q), dtype=np.float64)


def corner_inside(mesh, resolution):
    """``(R+1,R+1,R+1)`` bool: grid corner ``(i,j,k)/R`` has winding number > 0.5."""
    R = _check_resolution(resolution)
    _check_memory(48 * (R + 1) ** 3, f"corner_inside at resolution {R}")
    g = np.arange(R + 1, dtype=np.float64) / R
    Q = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    return (winding_number(mesh, Q) > 0.5).reshape(R + 1, R + 1, R + 1)


# --------------------------------------------------------------------------- the grid

class VoxelGrid:
    """Occupancy of a resolution-``R`` rest grid and per-voxel triangle lists (CSR).

    Fields (CONVENTIONS.md): ``resolution``, ``voxel_size``, ``occupancy (R,R,R) bool``
    indexed ``[x, y, z]``, ``occupied (N,3) int32`` sorted by linear id
    ``(x*R + y)*R + z``, ``occupied_ids (N,) int64``, ``tri_offsets (N+1,) int64`` and
    ``tri_ids int64`` (triangle ids of occupied voxel ``i`` are
    ``tri_ids[tri_offsets[i]:tri_offsets[i+1]]``, ascending), ``index_of (R^3,) int32``
    (linear id → occupied index or −1).  Also ``eps`` (rest units), ``solid``,
    ``n_triangles`` and ``corner_inside`` (``(R+1)^3`` bool or ``None``).

    A grid rebuilt by :meth:`from_dict` from a dict written without triangle lists has
    ``tri_offsets = tri_ids = None``.
    """

    def __init__(self, resolution, occupancy, tri_offsets=None, tri_ids=None, *,
                 eps=DEFAULT_EPS, solid=False, n_triangles=None, corner_inside=None):
        R = _check_resolution(resolution)
        occ = np.asarray(occupancy)
        if occ.shape != (R, R, R):
            raise ValueError(f"occupancy must have shape {(R, R, R)}, got {occ.shape}")
        self.resolution = R
        self.voxel_size = 1.0 / R
        self.occupancy = np.ascontiguousarray(occ, dtype=bool)
        self.occupied_ids = np.flatnonzero(self.occupancy.ravel()).astype(np.int64)
        vid = self.occupied_ids
        self.occupied = np.stack([vid // (R * R), (vid // R) % R, vid % R],
                                 axis=1).astype(np.int32)
        self.index_of = np.full(R ** 3, -1, dtype=np.int32)
        self.index_of[vid] = np.arange(vid.size, dtype=np.int32)
        N = vid.size
        if (tri_offsets is None) != (tri_ids is None):
            raise ValueError("give both tri_offsets and tri_ids, or neither")
        if tri_offsets is not None:
            tri_offsets = np.ascontiguousarray(tri_offsets, dtype=np.int64)
            tri_ids = np.ascontiguousarray(tri_ids, dtype=np.int64)
            if tri_offsets.shape != (N + 1,):
                raise ValueError(f"tri_offsets must have shape {(N + 1,)}, got "
                                 f"{tri_offsets.shape}")
            if tri_offsets[0] != 0 or tri_offsets[-1] != tri_ids.size or \
                    (np.diff(tri_offsets) < 0).any():
                raise ValueError("tri_offsets must start at 0, be non-decreasing and end at "
                                 "len(tri_ids)")
        self.tri_offsets = tri_offsets
        self.tri_ids = tri_ids
        self.eps = float(eps)
        self.solid = bool(solid)
        self.n_triangles = None if n_triangles is None else int(n_triangles)
        if corner_inside is not None:
            corner_inside = np.ascontiguousarray(corner_inside, dtype=bool)
            if corner_inside.shape != (R + 1,) * 3:
                raise ValueError(f"corner_inside must have shape {(R + 1,) * 3}, got "
                                 f"{corner_inside.shape}")
        self.corner_inside = corner_inside

    # ----------------------------------------------------------------- queries
    @property
    def n_occupied(self) -> int:
        return int(self.occupied_ids.size)

    def __len__(self):
        return self.n_occupied

    def __repr__(self):
        return (f"VoxelGrid(resolution={self.resolution}, occupied={self.n_occupied}, "
                f"pairs={None if self.tri_ids is None else self.tri_ids.size}, "
                f"solid={self.solid})")

    def triangles_of(self, occ_index: int) -> np.ndarray:
        """Triangle ids (ascending) overlapping occupied voxel ``occ_index``."""
        if self.tri_offsets is None:
            raise ValueError("this VoxelGrid has no triangle lists (loaded without them)")
        i = int(occ_index)
        if not 0 <= i < self.n_occupied:
            raise IndexError(f"occupied index {i} out of range [0, {self.n_occupied})")
        return self.tri_ids[self.tri_offsets[i]:self.tri_offsets[i + 1]]

    def voxel_corner_ids(self) -> np.ndarray:
        """``(N,8) int64`` global corner ids of each occupied voxel, local corner
        ``c = dx + 2*dy + 4*dz``, global ``(i*(R+1) + j)*(R+1) + k``."""
        R1 = self.resolution + 1
        o = self.occupied.astype(np.int64)
        c = np.arange(8)
        dx, dy, dz = c & 1, (c >> 1) & 1, (c >> 2) & 1
        i = o[:, 0:1] + dx
        j = o[:, 1:2] + dy
        k = o[:, 2:3] + dz
        return (i * R1 + j) * R1 + k

    def rest_bounds(self):
        """``(lowers, uppers)`` ``(N,3)`` float64 rest-space boxes of the occupied voxels."""
        lo = self.occupied.astype(np.float64) / self.resolution
        return lo, (self.occupied.astype(np.float64) + 1.0) / self.resolution

    @property
    def nbytes(self) -> int:
        """Bytes held by the arrays of this grid."""
        arrs = [self.occupancy, self.occupied, self.occupied_ids, self.index_of]
        for a in (self.tri_offsets, self.tri_ids, self.corner_inside):
            if a is not None:
                arrs.append(a)
        return int(sum(a.nbytes for a in arrs))

    # ----------------------------------------------------------------- (de)serialization
    def to_dict(self, include_triangles: bool = True) -> dict:
        """Plain dict for model files: ``resolution``, ``eps``, ``solid``, ``n_triangles``,
        ``occupancy_bits`` (``np.packbits`` of ``occupancy.ravel()``, C order, big-endian
        bit order, uint8), and with ``include_triangles`` the CSR ``tri_offsets`` /
        ``tri_ids`` (int64), plus ``corner_inside_bits`` when present.  Values are Python
        scalars or NumPy arrays (``np.savez``-ready)."""
        d = {
            "format": "nif_cl.VoxelGrid/1",
            "resolution": self.resolution,
            "eps": self.eps,
            "solid": self.solid,
            "n_triangles": -1 if self.n_triangles is None else self.n_triangles,
            "occupancy_bits": np.packbits(self.occupancy.ravel()),
        }
        if include_triangles and self.tri_offsets is not None:
            d["tri_offsets"] = self.tri_offsets.copy()
            d["tri_ids"] = self.tri_ids.copy()
        if self.corner_inside is not None:
            d["corner_inside_bits"] = np.packbits(self.corner_inside.ravel())
        return d

    @classmethod
    def from_dict(cls, d) -> "VoxelGrid":
        """Inverse of :meth:`to_dict` (accepts arrays or lists, e.g. from ``np.load``)."""
        fmt = str(np.asarray(d.get("format", "nif_cl.VoxelGrid/1")))
        if fmt != "nif_cl.VoxelGrid/1":
            raise ValueError(f"unknown VoxelGrid format {fmt!r}")
        R = _check_resolution(int(np.asarray(d["resolution"])))
        bits = np.asarray(d["occupancy_bits"], dtype=np.uint8)
        if bits.size != (R ** 3 + 7) // 8:
            raise ValueError(f"occupancy_bits has {bits.size} bytes, expected "
                             f"{(R ** 3 + 7) // 8} for resolution {R}")
        occ = np.unpackbits(bits, count=R ** 3).astype(bool).reshape(R, R, R)
        ci = None
        if "corner_inside_bits" in d:
            n = (R + 1) ** 3
            ci = np.unpackbits(np.asarray(d["corner_inside_bits"], dtype=np.uint8),
                               count=n).astype(bool).reshape(R + 1, R + 1, R + 1)
        nt = int(np.asarray(d.get("n_triangles", -1)))
        return cls(R, occ, d.get("tri_offsets"), d.get("tri_ids"),
                   eps=float(np.asarray(d.get("eps", DEFAULT_EPS))),
                   solid=bool(np.asarray(d.get("solid", False))),
                   n_triangles=None if nt < 0 else nt, corner_inside=ci)


# --------------------------------------------------------------------------- entry point

def voxelize(mesh, resolution, *, eps: float = DEFAULT_EPS, solid: bool = False,
             inside: bool = False, chunk_pairs: int = DEFAULT_CHUNK_PAIRS) -> VoxelGrid:
    """Voxelize a rest-cube mesh at ``resolution`` (see the module docstring).

    ``eps`` grows each voxel box (rest units, default ``1e-9``); ``solid`` also occupies
    interior voxels (winding number of the centre > 0.5, empty triangle lists);
    ``inside`` stores ``corner_inside``; ``chunk_pairs`` bounds the number of
    triangle–voxel candidate pairs tested at once (temporaries ≈ 450 bytes a pair, about
    30 MB at the default).  A grid whose
    estimated memory is too large raises :class:`VoxelizeMemoryError` before anything is
    allocated (module docstring, "Memory bound").
    """
    R = _check_resolution(resolution)
    V, F = as_vertices_faces(mesh)
    _check_in_rest_cube(V)
    eps = float(eps)
    if not np.isfinite(eps) or eps < 0 or eps * R >= 0.5:
        raise ValueError(f"eps must be finite, >= 0 and well below a voxel, got {eps}")
    if int(chunk_pairs) < 1:
        raise ValueError(f"chunk_pairs must be >= 1, got {chunk_pairs}")
    _check_memory(memory_estimate(R, solid=solid, inside=inside),
                  f"voxelize at resolution {R}" + (" (solid)" if solid else "")
                  + (" (inside)" if inside else ""))
    P = V[F] * R  # (F,3,3) grid units
    key = _overlap_pairs(P, R, eps * R, chunk_pairs)
    nF = F.shape[0]
    vid = key // nF
    tid = key % nF
    occ = np.zeros(R ** 3, dtype=bool)
    occ[vid] = True
    if solid:
        g = (np.arange(R, dtype=np.float64) + 0.5) / R
        Q = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
        occ |= winding_number((V, F), Q) > 0.5
    occ_ids = np.flatnonzero(occ)
    # CSR: vid is sorted, so each occupied voxel's pairs are a contiguous run.
    offsets = np.searchsorted(vid, occ_ids, side="left").astype(np.int64)
    offsets = np.append(offsets, vid.size).astype(np.int64)
    ci = corner_inside((V, F), R) if inside else None
    return VoxelGrid(R, occ.reshape(R, R, R), offsets, tid, eps=eps, solid=solid,
                     n_triangles=nF, corner_inside=ci)
