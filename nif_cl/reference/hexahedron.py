"""Float64 reference for ray–triangle, ray–hexahedron and brute-force ray–grid segments.

This is the ground truth the traversal kernels are tested against, so it is written to be
obviously right rather than fast (every occupied voxel's 12 face triangles are tested).

Choices made here where the paper and docs/design.md are silent:

* **Watertight ray–triangle test** (Woop, Benthin, Wald 2013): the ray is sheared so that
  it becomes the ``+z`` axis of a ray space (``kz`` = axis of largest ``|d|``; ``kx, ky``
  the next two, swapped when ``d[kz] < 0`` to keep the winding), each vertex is transformed
  once, and the three 2-D edge functions ``U, V, W`` are evaluated as
  ``E(P, Q) = Q.x*P.y - Q.y*P.x``.  Two triangles sharing an edge evaluate that edge's
  function on the same transformed vertices with the operands swapped, so the values are
  exact negatives (IEEE subtraction is antisymmetric, products commute).  A hit needs
  ``U, V, W`` all ``≥ 0`` or all ``≤ 0`` (zeros allowed) and ``det = U+V+W ≠ 0``; hence a
  ray through a shared edge or vertex hits *at least one* of the triangles sharing it
  (both, when it lies exactly on the edge), never neither.  ``t = (U z_A + V z_B +
  W z_C)/det`` with ``z = S_z * (vertex - origin)[kz]``; barycentrics ``(U, V, W)/det`` are
  the weights of vertices 0, 1, 2.  A hit needs ``tmin ≤ t ≤ tmax`` (closed interval).
  Rays parallel to the triangle's plane (``det == 0``) miss it.
* **Entry or exit.**  For an outward-oriented triangle (as :mod:`nif_cl.geometry.grid` builds them)
  the ray *enters* when ``d · n < 0`` with ``n = (v1-v0)×(v2-v0)``, and *exits* when
  ``d · n > 0``.  The sign is read from ``det`` of the same watertight test (``det > 0``
  exactly when ``d · n < 0``: the shear keeps the winding), so the hit test and the
  entry/exit label can never disagree.
* **Segments** (:func:`brute_force_segments`), per voxel: the hits with
  ``tmin ≤ t ≤ tmax`` are sorted by ``(t, triangle id)`` and hits closer than
  ``t_merge·(1+|t|)`` (default ``1e-12``) are merged into one *breakpoint* (the same
  crossing found on the two or more triangles of an edge or vertex); ``tmin`` and a finite
  ``tmax`` are breakpoints too.  Each interval between consecutive breakpoints is inside
  or outside the hexahedron by the generalized winding number of its 12 triangles at the
  interval's midpoint (robust: the midpoint is off the surface); the beyond-last interval
  of an infinite ray is outside.  Runs of inside intervals become segments.  The entry
  triangle is the smallest id among the entering hits of the opening breakpoint (exit:
  exiting hits of the closing one), and ``t0``/``t1`` are that hit's ``t``.  A segment
  that opens at ``tmin`` without a hit there (the ray starts inside) has entry triangle −1
  and ``t0 = tmin``; one that closes at a finite ``tmax`` without a hit has exit −1 and
  ``t1 = tmax``; their rest points invert the voxel's trilinear map
  (:meth:`~nif_cl.geometry.grid.DeformedGrid.rest_point`).  So grazing touches through an edge or
  vertex (entry and exit at the same breakpoint) yield no segment, and segments shorter
  than ``min_length`` (default ``1e-12``) are dropped.  A voxel may yield several
  segments if the ray leaves and re-enters a non-convex hexahedron.  All segments are
  sorted by ``(t0, t1, voxel)``.
* Rest points on a face triangle use the same barycentric weights on the *rest* face
  triangle (docs/design.md §4), which inverts the piecewise-linear map on voxel boundaries exactly.
* Inverted voxels (``grid.inverted``) have inside-out faces: by default they raise
  :class:`ValueError` (``inverted="raise"``); ``inverted="skip"`` ignores them.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..rt.rays import unit_directions, validate_rays

__all__ = ["ray_triangles", "ray_hexahedron", "brute_force_segments",
           "brute_force_segments_many", "Segments", "normalize_directions"]


def normalize_directions(d):
    """Unit directions ``(n,3)``; zero or non-finite rows raise :class:`ValueError` (the
    package's one ray check, :func:`nif_cl.rt.rays.validate_rays`)."""
    d = np.asarray(d, dtype=np.float64)
    d2 = d.reshape(-1, 3)
    _, _, ss, _ = validate_rays(np.zeros_like(d2), d2)
    return unit_directions(d2, ss).reshape(d.shape)


def ray_triangles(o, d, tris, tmin=0.0, tmax=np.inf, return_det=False):
    """All hits of rays ``o + t d`` with triangles, watertight, float64.

    ``o, d``: ``(n,3)`` or ``(3,)`` (``d`` need not be unit; ``t`` is in units of ``|d|``).
    ``tris``: ``(m,3,3)``.  Returns ``(t, bary, hit)`` of shapes ``(n,m)``, ``(n,m,3)``,
    ``(n,m)``; ``t = inf`` and ``bary = nan`` where ``hit`` is False.  For one ray
    (``o, d`` of shape ``(3,)``) the leading ``n`` axis is dropped.  With ``return_det``
    also ``det (n,m)`` = ``U+V+W``: positive when the ray meets the triangle's front side
    (``d · ((v1-v0)×(v2-v0)) < 0``), negative from behind.
    """
    o = np.asarray(o, dtype=np.float64)
    d = np.asarray(d, dtype=np.float64)
    single = o.ndim == 1 and d.ndim == 1
    o = np.atleast_2d(o)
    d = np.atleast_2d(d)
    o, d = np.broadcast_arrays(o, d)
    tris = np.asarray(tris, dtype=np.float64).reshape(-1, 3, 3)
    if not (np.abs(d).max(axis=1) > 0).all():
        raise ValueError("ray_triangles: zero ray direction")
    n = o.shape[0]
    kz = np.argmax(np.abs(d), axis=1)
    kx = (kz + 1) % 3
    ky = (kx + 1) % 3
    neg = np.take_along_axis(d, kz[:, None], axis=1)[:, 0] < 0
    kx, ky = np.where(neg, ky, kx), np.where(neg, kx, ky)
    rows = np.arange(n)
    dz = d[rows, kz]
    Sx = d[rows, kx] / dz
    Sy = d[rows, ky] / dz
    Sz = 1.0 / dz
    # vertices relative to the origins: (n, m, 3 verts, 3 coords)
    rel = tris[None, :, :, :] - o[:, None, None, :]
    def comp(k):
        return np.take_along_axis(rel, k[:, None, None, None], axis=3)[..., 0]  # (n,m,3)
    rz = comp(kz)
    X = comp(kx) - Sx[:, None, None] * rz
    Y = comp(ky) - Sy[:, None, None] * rz
    Z = Sz[:, None, None] * rz
    Ax, Bx, Cx = X[..., 0], X[..., 1], X[..., 2]
    Ay, By, Cy = Y[..., 0], Y[..., 1], Y[..., 2]
    # E(P,Q) = Q.x*P.y - Q.y*P.x
    U = Cx * By - Cy * Bx  # E(B, C)
    V = Ax * Cy - Ay * Cx  # E(C, A)
    W = Bx * Ay - By * Ax  # E(A, B)
    det = U + V + W
    inside = (((U >= 0) & (V >= 0) & (W >= 0)) | ((U <= 0) & (V <= 0) & (W <= 0))) & (det != 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        T = U * Z[..., 0] + V * Z[..., 1] + W * Z[..., 2]
        t = T / det
        hit = inside & (t >= tmin) & (t <= tmax)
        bary = np.stack([U, V, W], axis=-1) / det[..., None]
    t = np.where(hit, t, np.inf)
    bary = np.where(hit[..., None], bary, np.nan)
    if single:
        out = (t[0], bary[0], hit[0], det[0])
    else:
        out = (t, bary, hit, det)
    return out if return_det else out[:3]


def ray_hexahedron(o, d, tris12, tmin=0.0, tmax=np.inf):
    """Hits of ONE ray with the 12 face triangles of one deformed voxel.

    Returns ``(t (k,), tri (k,) int64 in [0,12), bary (k,3), entering (k,) bool)`` sorted by
    ``(t, tri)``; ``entering`` is ``det > 0``, i.e. ``d · n < 0`` for the (outward) triangle
    normal ``n = (v1-v0)×(v2-v0)``.
    """
    tris12 = np.asarray(tris12, dtype=np.float64).reshape(-1, 3, 3)
    t, bary, hit, det = ray_triangles(np.asarray(o, float).reshape(3),
                                      np.asarray(d, float).reshape(3), tris12, tmin, tmax,
                                      return_det=True)
    idx = np.flatnonzero(hit)
    order = np.lexsort((idx, t[idx]))
    idx = idx[order]
    return t[idx], idx.astype(np.int64), bary[idx], det[idx] > 0


@dataclass
class Segments:
    """Segments of one ray through occupied deformed voxels, in ray order.

    ``voxel`` (k,) occupied index; ``t0, t1`` (k,); ``entry_tri, exit_tri`` (k,) global face
    triangle ids ``12*voxel + 2f + t`` or −1 (ray starts/ends inside); ``x0, x1`` (k,3)
    deformed points ``o + t d``; ``r0, r1`` (k,3) rest points.
    """

    voxel: np.ndarray
    t0: np.ndarray
    t1: np.ndarray
    entry_tri: np.ndarray
    exit_tri: np.ndarray
    x0: np.ndarray
    x1: np.ndarray
    r0: np.ndarray
    r1: np.ndarray

    def __len__(self):
        return int(self.voxel.size)

    def __iter__(self):
        for i in range(len(self)):
            yield (int(self.voxel[i]), float(self.t0[i]), float(self.t1[i]),
                   int(self.entry_tri[i]), int(self.exit_tri[i]), self.x0[i], self.x1[i],
                   self.r0[i], self.r1[i])

    @property
    def entry_face(self):
        """Face ``0..5`` of the entry triangle, −1 when the ray started inside."""
        return np.where(self.entry_tri >= 0, (self.entry_tri % 12) // 2, -1)

    @property
    def exit_face(self):
        return np.where(self.exit_tri >= 0, (self.exit_tri % 12) // 2, -1)


def _winding_numbers(points, tris):
    """Generalized winding number of the closed triangle set ``tris (m,3,3)`` at
    ``points (k,3)`` (Van Oosterom–Strackee solid angles / 4π): 1 inside an outward
    oriented closed surface, 0 outside."""
    a = tris[None, :, 0, :] - points[:, None, :]
    b = tris[None, :, 1, :] - points[:, None, :]
    c = tris[None, :, 2, :] - points[:, None, :]
    la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
    num = np.einsum("kmi,kmi->km", a, np.cross(b, c))
    den = (la * lb * lc + np.einsum("kmi,kmi->km", a, b) * lc
           + np.einsum("kmi,kmi->km", b, c) * la + np.einsum("kmi,kmi->km", c, a) * lb)
    return (2.0 * np.arctan2(num, den)).sum(axis=1) / (4.0 * np.pi)


def _pick(group, entering, want_entry):
    """The hit of a breakpoint group that opens (closes) a segment: the smallest triangle
    id among the group's entering (exiting) hits, else the group's smallest id, else −1."""
    if not group:
        return -1
    good = [k for k in group if bool(entering[k]) == want_entry]
    return int(min(good if good else group))


def brute_force_segments(grid, o, d, tmin=0.0, tmax=np.inf, *, min_length=1e-12,
                         t_merge=1e-12, inverted="raise") -> Segments:
    """Segments of ONE ray ``o + t d`` (``d`` normalized here) through the occupied voxels
    of ``grid`` (a :class:`~nif_cl.geometry.grid.DeformedGrid`), by brute force over every voxel's 12
    face triangles (see the module docstring for the rules)."""
    o = np.asarray(o, dtype=np.float64).reshape(3)
    d = normalize_directions(np.asarray(d, dtype=np.float64).reshape(1, 3))[0]
    if not np.isfinite(o).all():
        raise ValueError(f"ray origin is not finite: {o}")
    tmin, tmax = float(tmin), float(tmax)
    if not (tmin <= tmax) or not np.isfinite(tmin):
        raise ValueError(f"need finite tmin <= tmax, got [{tmin}, {tmax}]")
    if inverted not in ("raise", "skip"):
        raise ValueError(f"inverted must be 'raise' or 'skip', got {inverted!r}")
    inv = np.asarray(grid.inverted, dtype=bool)
    if inv.any() and inverted == "raise":
        raise ValueError(f"the grid has {int(inv.sum())} inverted voxels; tracing through "
                         "them is undefined (pass inverted='skip' to ignore them)")
    # AABB cull: boxes grown by a relative 1e-9 pad make this a safe superset of the voxels
    # whose triangles the ray can hit (every face triangle lies in its voxel's corner box).
    pad = 1e-9 * (1.0 + max(np.abs(grid.lowers).max(), np.abs(grid.uppers).max(),
                            np.abs(o).max()))
    lo, hi = grid.lowers - pad, grid.uppers + pad
    with np.errstate(divide="ignore", invalid="ignore"):
        ta = (lo - o) / d
        tb = (hi - o) / d
    zero = d == 0  # a slab parallel to the ray: all of the line or none of it
    if zero.any():
        in_slab = (o >= lo) & (o <= hi)
        ta = np.where(zero, np.where(in_slab, -np.inf, np.inf), ta)
        tb = np.where(zero, np.where(in_slab, np.inf, -np.inf), tb)
    tn = np.minimum(ta, tb).max(axis=1)
    tf = np.maximum(ta, tb).min(axis=1)
    cand = np.flatnonzero((tn <= tf) & (tf >= tmin) & (tn <= tmax) & ~inv)
    tris = grid.corners[grid.face_corner_ids[cand]]  # (c,12,3,3) deformed, float64
    t_all, bary_all, hit_all, det_all = ray_triangles(o, d, tris.reshape(-1, 3, 3),
                                                      tmin, tmax, return_det=True)
    t_all = t_all.reshape(cand.size, 12)
    bary_all = bary_all.reshape(cand.size, 12, 3)
    hit_all = hit_all.reshape(cand.size, 12)
    entering = det_all.reshape(cand.size, 12) > 0
    segs = []  # (t0, t1, voxel, entry k or -1, exit k or -1, candidate row)
    for ci, v in enumerate(cand):
        hs = np.flatnonzero(hit_all[ci])
        if hs.size == 0 and not np.isfinite(tmax):
            continue
        hs = hs[np.lexsort((hs, t_all[ci, hs]))]
        # Breakpoints: tmin, each group of (nearly) equal hit t, tmax.
        bps, groups = [tmin], [[]]
        for k in hs:
            tk = t_all[ci, k]
            if tk - bps[-1] <= t_merge * (1.0 + abs(bps[-1])):
                groups[-1].append(k)
            else:
                bps.append(tk)
                groups.append([k])
        if np.isfinite(tmax) and tmax - bps[-1] > t_merge * (1.0 + abs(bps[-1])):
            bps.append(tmax)
            groups.append([])
        if len(bps) < 2:
            continue
        mids = 0.5 * (np.asarray(bps[:-1]) + np.asarray(bps[1:]))
        wn = _winding_numbers(o + mids[:, None] * d, tris[ci])
        inside = wn > 0.5
        i = 0
        while i < inside.size:
            if not inside[i]:
                i += 1
                continue
            j = i
            while j + 1 < inside.size and inside[j + 1]:
                j += 1
            ke = _pick(groups[i], entering[ci], True)
            kx = _pick(groups[j + 1], entering[ci], False)
            t0 = t_all[ci, ke] if ke >= 0 else bps[i]
            t1 = t_all[ci, kx] if kx >= 0 else bps[j + 1]
            segs.append((t0, t1, v, ke, kx, ci))
            i = j + 1
    segs = [s for s in segs if s[1] - s[0] > min_length]
    segs.sort(key=lambda s: (s[0], s[1], s[2]))
    k = len(segs)
    out = dict(voxel=np.zeros(k, np.int64), t0=np.zeros(k), t1=np.zeros(k),
               entry_tri=np.full(k, -1, np.int64), exit_tri=np.full(k, -1, np.int64),
               x0=np.zeros((k, 3)), x1=np.zeros((k, 3)), r0=np.zeros((k, 3)),
               r1=np.zeros((k, 3)))
    for i, (t0, t1, v, ke, kx, ci) in enumerate(segs):
        out["voxel"][i] = v
        out["t0"][i], out["t1"][i] = t0, t1
        out["x0"][i] = o + t0 * d
        out["x1"][i] = o + t1 * d
        for side, kk, x in (("0", ke, out["x0"][i]), ("1", kx, out["x1"][i])):
            if kk >= 0:
                out["entry_tri" if side == "0" else "exit_tri"][i] = 12 * v + kk
                rest_tri = grid.rest_corners[grid.face_corner_ids[v, kk]]  # (3,3)
                out["r" + side][i] = bary_all[ci, kk] @ rest_tri
            else:
                out["r" + side][i] = grid.rest_point(v, x)[0][0]
    return Segments(**out)


def brute_force_segments_many(grid, origins, directions, tmin=0.0, tmax=np.inf, **kw):
    """:func:`brute_force_segments` for each of many rays (a list of :class:`Segments`);
    ``tmin``/``tmax`` scalars or ``(n,)``."""
    O = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    D = normalize_directions(np.asarray(directions, dtype=np.float64).reshape(-1, 3))
    n = O.shape[0]
    if D.shape[0] != n:
        raise ValueError(f"{n} origins but {D.shape[0]} directions")
    t0 = np.broadcast_to(np.asarray(tmin, dtype=np.float64), (n,))
    t1 = np.broadcast_to(np.asarray(tmax, dtype=np.float64), (n,))
    return [brute_force_segments(grid, O[i], D[i], t0[i], t1[i], **kw) for i in range(n)]
