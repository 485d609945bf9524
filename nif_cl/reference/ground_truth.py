"""Float64 NumPy twin of ``cl/ground_truth.cl``: linearized ground truth along segments.

For each ray, the segments ``window_start .. window_start+K-1`` (clipped to the ray's
``count``) are taken in order.  Inside segment ``k`` the rest-space path is the straight
chord ``r0 → r1`` (docs/design.md §7); it is intersected with the rest-space triangles of that
voxel's CSR list (``VoxelGrid.tri_offsets/tri_ids``) by the watertight test (Woop, Benthin,
Wald 2013, as :func:`nif_cl.reference.hexahedron.ray_triangles`, zeros accepted) with the
chord as the ray ``r0 + s (r1 - r0)``, keeping hits with ``-δ <= s <= 1 + δ``, ``δ =``
:data:`CHORD_SLACK` ``/ |r1 - r0|`` (``CHORD_SLACK = 1e-6`` rest-cube units), and reporting
``s`` clamped to ``[0, 1]``.  The slack closes the joints of the piecewise-linear path:
consecutive chords share their end point but not their direction, so a surface through a
joint is otherwise decided by two roundings of two different lines and can slip between
them; with it, a crossing at a joint is found on the first of the two segments.  The
first segment with a hit gives the result (docs/design.md §8):

* ``k`` (relative to the window), ``s`` (the smallest; ties: the smaller triangle id),
  ``tri``, ``bary`` (weights of the triangle's vertices 0, 1, 2);
* ``t = t0_k + s (t1_k - t0_k)`` (absolute deformed ray parameter),
  ``D = t - t0_first`` (from the window's first entry), ``D_rest = Σ_{j<k} |r1_j - r0_j| +
  s |r1_k - r0_k|`` (along the window's rest chords);
* ``n_rest``: the shading normal, the mesh's vertex normals interpolated with ``bary`` and
  normalized (the triangle's geometric normal ``(v1-v0)×(v2-v0)`` when that interpolation
  is zero); not flipped toward the ray;
* ``n_def = normalize(J^{-T} n_rest)`` with ``J`` the trilinear Jacobian (rest → deformed) of
  the voxel in the ray's pose at the hit's local coordinates ``uvw = R r_hit - (x,y,z)``
  clamped to ``[0,1]^3``; ``J^{-T} n`` is evaluated as ``(n_u (J_v×J_w) + n_v (J_w×J_u) +
  n_w (J_u×J_v)) · sign(det J)``, which is ``det J · J^{-T} n`` (same direction);
* ``material`` (the triangle's material id), ``albedo`` (``mesh.albedo_at(tri, bary)``, on
  the host for every albedo kind).

Chords of zero length (``r0 == r1``) cannot be intersected and are skipped; they still count
as segments of the window.  A miss has ``hit = False``, ``k = -1``, ``tri = -1``, ``s = t =
D = D_rest = inf``, zero normals, bary and albedo, ``material = -1``.
"""
from __future__ import annotations

import numpy as np

from ..geometry.grid import trilinear_weight_grads

__all__ = ["chord_triangles", "ground_truth_reference", "GT_FIELDS", "CHORD_SLACK"]

CHORD_SLACK = 1e-6

GT_FIELDS = ("hit", "k", "s", "tri", "bary", "t", "D", "D_rest", "n_rest", "n_def",
             "material", "albedo")


def chord_triangles(o, d, A, B, C):
    """Watertight hits of rays ``o + s d`` with one triangle each (all ``(m,3)``): returns
    ``s (m,)`` (``inf`` where missed, no interval applied) and ``bary (m,3)``."""
    kz = np.argmax(np.abs(d), axis=1)
    kx = (kz + 1) % 3
    ky = (kx + 1) % 3
    rows = np.arange(d.shape[0])
    neg = d[rows, kz] < 0
    kx, ky = np.where(neg, ky, kx), np.where(neg, kx, ky)
    dz = d[rows, kz]
    Sx, Sy, Sz = d[rows, kx] / dz, d[rows, ky] / dz, 1.0 / dz

    def sh(P):
        rel = P - o
        rz = rel[rows, kz]
        return rel[rows, kx] - Sx * rz, rel[rows, ky] - Sy * rz, Sz * rz

    Ax, Ay, Az = sh(A)
    Bx, By, Bz = sh(B)
    Cx, Cy, Cz = sh(C)
    U = Cx * By - Cy * Bx
    V = Ax * Cy - Ay * Cx
    W = Bx * Ay - By * Ax
    det = U + V + W
    ok = (((U >= 0) & (V >= 0) & (W >= 0)) | ((U <= 0) & (V <= 0) & (W <= 0))) & (det != 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        ds = np.where(ok, det, 1.0)
        s = np.where(ok, (U * Az + V * Bz + W * Cz) / ds, np.inf)
        bary = np.stack([U, V, W], axis=1) / ds[:, None]
    return s, bary


def _windows(count, window_start, K, n):
    ws = np.broadcast_to(np.asarray(window_start, dtype=np.int64), (n,)).copy()
    if (ws < 0).any():
        raise ValueError(f"{int((ws < 0).sum())} window starts are negative (first index "
                         f"{int(np.flatnonzero(ws < 0)[0])})")
    if K is None:
        kend = np.asarray(count, dtype=np.int64).copy()
    else:
        K = int(K)
        if K < 1:
            raise ValueError(f"K must be >= 1 (or None for all segments), got {K}")
        kend = np.minimum(np.asarray(count, dtype=np.int64), ws + K)
    return ws, kend


def ground_truth_reference(voxel, t0, t1, r0, r1, count, pose_ids, voxel_corners, voxels,
                           mesh, window_start=0, K=None):
    """The twin on host arrays.

    ``voxel, t0, t1 (n,S)``, ``r0, r1 (n,S,3)``, ``count (n,)``, ``pose_ids (n,)``;
    ``voxel_corners (B,N,8,3)`` deformed corners of every voxel per pose (float64); ``voxels``
    the VoxelGrid (CSR lists, resolution, occupied coordinates); ``mesh`` the rest-cube mesh
    (vertices, faces, vertex_normals, material_ids, albedo_at).  Returns a dict of
    :data:`GT_FIELDS` arrays."""
    voxel = np.asarray(voxel)
    n = voxel.shape[0]
    t0 = np.asarray(t0, dtype=np.float64)
    t1 = np.asarray(t1, dtype=np.float64)
    r0 = np.asarray(r0, dtype=np.float64)
    r1 = np.asarray(r1, dtype=np.float64)
    pose_ids = np.broadcast_to(np.asarray(pose_ids, dtype=np.int64), (n,))
    ws, kend = _windows(count, window_start, K, n)
    R = int(voxels.resolution)
    offs = np.asarray(voxels.tri_offsets, dtype=np.int64)
    tids = np.asarray(voxels.tri_ids, dtype=np.int64)
    Vt = np.asarray(mesh.vertices, dtype=np.float64)
    Ft = np.asarray(mesh.faces, dtype=np.int64)
    VN = np.asarray(mesh.vertex_normals, dtype=np.float64)
    mat = np.asarray(mesh.material_ids, dtype=np.int64)
    occ = np.asarray(voxels.occupied, dtype=np.float64)
    VC = np.asarray(voxel_corners, dtype=np.float64)

    hit = np.zeros(n, bool)
    kk = np.full(n, -1, np.int64)
    ss = np.full(n, np.inf)
    tri = np.full(n, -1, np.int64)
    bary = np.zeros((n, 3))
    drest = np.zeros(n)
    hit_v = np.full(n, -1, np.int64)
    hit_slot = np.full(n, -1, np.int64)
    active = ws < kend
    Kmax = int((kend - ws).max()) if n else 0
    for step in range(Kmax):
        rows = np.flatnonzero(active & (ws + step < kend))
        if rows.size == 0:
            break
        slot = ws[rows] + step
        v = voxel[rows, slot]
        a, b = r0[rows, slot], r1[rows, slot]
        dvec = b - a
        L = np.linalg.norm(dvec, axis=1)
        nz = L > 0
        lens = np.where(nz, offs[v + 1] - offs[v], 0)
        pr = np.repeat(np.arange(rows.size), lens)
        pk = np.arange(lens.sum()) - np.repeat(np.cumsum(lens) - lens, lens)
        ptri = tids[np.repeat(offs[v], lens) + pk]
        found = np.zeros(rows.size, bool)
        if pr.size:
            F3 = Ft[ptri]
            s, bc = chord_triangles(a[pr], dvec[pr], Vt[F3[:, 0]], Vt[F3[:, 1]], Vt[F3[:, 2]])
            dl = CHORD_SLACK / L[pr]
            ok = (s >= -dl) & (s <= 1 + dl)
            sel = np.flatnonzero(ok)
            if sel.size:
                order = np.lexsort((ptri[sel], s[sel], pr[sel]))
                s2 = sel[order]
                first = np.ones(s2.size, bool)
                first[1:] = pr[s2[1:]] != pr[s2[:-1]]
                w = s2[first]
                lr = pr[w]
                rr = rows[lr]
                found[lr] = True
                hit[rr] = True
                kk[rr] = step
                ss[rr] = np.clip(s[w], 0.0, 1.0)
                tri[rr] = ptri[w]
                bary[rr] = bc[w]
                hit_v[rr] = v[lr]
                hit_slot[rr] = slot[lr]
                drest[rr] += ss[rr] * L[lr]
        miss = rows[~found]
        drest[miss] += L[~found]
        active[rows[found]] = False
    out = {k: None for k in GT_FIELDS}
    h = np.flatnonzero(hit)
    tt = np.full(n, np.inf)
    D = np.full(n, np.inf)
    DR = np.full(n, np.inf)
    n_rest = np.zeros((n, 3))
    n_def = np.zeros((n, 3))
    material = np.full(n, -1, np.int64)
    if h.size:
        sl = hit_slot[h]
        tt[h] = t0[h, sl] + ss[h] * (t1[h, sl] - t0[h, sl])
        D[h] = tt[h] - t0[h, ws[h]]
        DR[h] = drest[h]
        F3 = Ft[tri[h]]
        nr = np.einsum("nk,nkd->nd", bary[h], VN[F3])
        ln = np.linalg.norm(nr, axis=1)
        g = np.cross(Vt[F3[:, 1]] - Vt[F3[:, 0]], Vt[F3[:, 2]] - Vt[F3[:, 0]])
        nr = np.where((ln > 0)[:, None], nr, g)
        nr = nr / np.linalg.norm(nr, axis=1, keepdims=True)
        n_rest[h] = nr
        p = r0[h, sl] + ss[h][:, None] * (r1[h, sl] - r0[h, sl])
        uvw = np.clip(p * R - occ[hit_v[h]], 0.0, 1.0)
        C8 = VC[pose_ids[h], hit_v[h]]  # (m,8,3)
        G = trilinear_weight_grads(uvw)  # (m,8,3)
        J = np.einsum("ncd,nca->nda", C8, G)  # columns J_u, J_v, J_w (up to the factor R)
        Ju, Jv, Jw = J[:, :, 0], J[:, :, 1], J[:, :, 2]
        detJ = np.einsum("nd,nd->n", Ju, np.cross(Jv, Jw))
        m = (nr[:, 0:1] * np.cross(Jv, Jw) + nr[:, 1:2] * np.cross(Jw, Ju)
             + nr[:, 2:3] * np.cross(Ju, Jv)) * np.sign(detJ)[:, None]
        n_def[h] = m / np.linalg.norm(m, axis=1, keepdims=True)
        material[h] = mat[tri[h]]
    out.update(hit=hit, k=kk, s=ss, tri=tri, bary=bary, t=tt, D=D, D_rest=DR, n_rest=n_rest,
               n_def=n_def, material=material,
               albedo=mesh.albedo_at(tri, bary))
    return out
