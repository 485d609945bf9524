"""Watertightness of the deformed-voxel traversal on SHELL grids of real meshes, with rays
aimed exactly at deformed grid features on the outer boundary (and inside), steep and
grazing.

bench/bench_traversal.py's watertightness test aims rays only at interior points of a solid
grid; this harness covers the case the reliability issue reported: grazing rays entering the
boundary of a deformed shell grid exactly at corners, quad edges or split diagonals.

* **Grids**: the bundled meshes (``--meshes``, default bunny, teapot, dragon) normalized with
  ``mesh.normalized(R)`` (as ``nif_cl.Model`` does) and voxelized at ``--resolution`` (default
  32) with the default surface voxelization (occupied voxels form a shell).
* **Poses**: several per family (:func:`pose_table`): twist (up to 3 and 6 rad), bend, linear
  blend skinning.  Each pose is a ``DeformedGrid`` (float64 corners; the twin and the brute force
  use it) given to ``Traverser.set_grids`` (the kernel gets its float32 corners bit for bit).
  Poses with inverted voxels are skipped and reported.
* **Targets** (computed from the float32 corners the kernel uses): on faces between an
  occupied and an empty voxel (``boundary``, 70 %) or between two occupied voxels
  (``interior``, 30 %): a deformed corner of the face, a point on one of its 4 quad edges,
  or a point on its split diagonal (from the face corner of smallest global id to the
  opposite one; CONVENTIONS, nif_cl/grid.py), thirds each.
* **Directions**, relative to the plane of one of the face's two triangles that contains the
  target (outward normal ``n``): ``steep`` (within 30 degrees of the normal) or
  ``grazing`` (elevation 0.1--5 degrees above the plane, log-uniform), halves each; the
  in-plane part random, along the feature line (edge, diagonal, or an edge at a corner) or
  across it; 75 % entering the voxel through that triangle (``d.n < 0``), 25 % leaving.
* **Origins**: 75 % outside the deformed grid's bounds, 1--4 voxels beyond them along the
  ray; 25 % inside, 0.25--3 voxels before the target (in empty or occupied voxels).

Every ray is traced by ``Traverser.traverse`` (float32, PoCL).  **Cheap checks on every
ray** (device results only) flag it for the float64 comparison: a status bit (overflow,
guard, stack), a *seam break* (a segment leaves through a face whose neighbour is occupied
and the next segment is not that neighbour starting exactly at ``t1``), a *break* (the next
segment starts later than the previous ended, by less than ``--flag-gap`` voxels, or
earlier), and *near-target miss* (no segment within 2 voxels of the target, which lies on a
face of an occupied voxel).  The flagged rays, plus a random sample of ``--sample`` rays
(the estimate of what the flags miss; ``--check-all`` checks every ray), are traced again
by the float64 brute force (``reference.traverse.brute_force_batch``) on exactly the rays
the device traced (float32 origins and unit directions), and the measure of (brute-force
union of ``[t0, t1]``) minus (kernel union) is computed for all of them at once.  Rays
missing more than ``1e-3 h`` there, rays with a status bit and the sample (the
*candidates*) also get the float64 twin (``reference.traverse.traverse_reference``) and a
per-ray comparison: the pieces of (twin union or brute-force union) the kernel misses, and
for each piece its depth (largest distance, over 7 points along it, from the surface of the
occupied set, i.e. its faces towards empty voxels).

A **gap ray**: the kernel misses more than ``tol`` at points deeper than ``eps`` inside the
occupied set, ``tol = max(1e-3 h, 2 SNAP eps)`` with ``eps = EPS_REL (1 + |o|_inf + t_end)``
(the rules drop crossings shorter than eps and snap gaps shorter than SNAP eps, and float32
and float64 may disagree at those thresholds); or a ray with a status bit (overflow, guard,
stack: the rest of the ray is lost).  Not counted as gaps but reported: ``on_surface`` (the
kernel misses more than tol, but only where the ray runs within eps of the surface, e.g. a
ray lying in the plane of a boundary face, where inside/outside is a rounding decision
for float32 and float64 alike), ``strict`` (misses above ``1e-3 h`` at all), kernel breaks
where the twin is contiguous, and ``twin_gap`` (the twin misses more than tol of the brute
force: a rule, not a float32, problem).

Prints one line per mesh/family/pose, a table per ray kind (feature/angle), the gap
reproducers' geometry, and last ``gaps_per_million=<x>`` (confirmed gap rays among the
checked rays plus the sample's rate of unflagged gap rays extrapolated to all unflagged
rays, per million rays traced).  Writes JSON (``--out``, default
bench/results/watertight_shell.json, with ``--quick`` watertight_shell_quick.json; atomically)
with up to ``--max-repro`` reproducers
(mesh, family, theta, origin, direction as float64 reprs of the traced float32 values).

    python bench/watertight_shell.py [--quick] [--rays N] [--seed S] [--resolution R]
                                     [--meshes bunny,teapot,dragon] [--sample N] [--out PATH]

``--quick``: 50 k rays, 3000-ray sample (about 25 s on the 2-core development machine).
Default 1 M rays (about 5.5 min there: the float64 brute force of the ~63 % flagged rays is
most of it); ``--rays 10000000`` for the 10 M target run (chunked, memory stays bounded;
about an hour there).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from nif_cl import data, runtime  # noqa: E402
from nif_cl.geometry import deform  # noqa: E402
from nif_cl.geometry.grid import DeformedGrid, InvertedVoxelsError  # noqa: E402
from nif_cl.evaluation.images import atomic_path  # noqa: E402
from nif_cl.reference import traverse as rt  # noqa: E402
from nif_cl.rt.traverse import Traverser  # noqa: E402
from nif_cl.geometry.voxelize import voxelize  # noqa: E402

FEATURES = ("corner", "edge", "diagonal")
ANGLES = ("steep", "grazing")
KINDS = tuple(f"{f}/{a}" for f in FEATURES for a in ANGLES)
MODES = ("random", "along", "across")
MESHES = ("bunny", "teapot", "dragon")
FLAG_NAMES = ("status", "seam", "break", "near_miss")


def pose_table():
    """(family name, Deformation, list of poses): several per family, large angles
    included (twist 3 and 6 rad are inside its box of +-2 pi)."""
    return [
        ("twist", deform.Twist(), [[0.5], [1.5], [3.0], [6.0]]),
        ("bend", deform.Bend(), [[0.8], [1.2], [1.6], [2.8]]),
        ("lbs", deform.LinearBlendSkinning(), [[0.3, 0.6, -0.7], [-0.9, 0.9, 0.9],
                                               [1.0, -1.0, 1.0]]),
    ]


# --------------------------------------------------------------------------- rays

def face_quads(grid):
    """``(N, 6, 4)`` global corner ids ``q0..q3`` of every face quad of every occupied voxel:
    triangle ``2f`` is ``(q0, q1, q2)``, ``2f+1`` is ``(q0, q2, q3)``; the split diagonal is
    ``q0 -> q2`` (q0 the face corner of smallest global id)."""
    fc = np.asarray(grid.face_corner_ids)
    return np.concatenate([fc[:, 0::2, :], fc[:, 1::2, 2:3]], axis=2)


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def make_rays(grid, X, n, rng, h, lo, hi):
    """``n`` rays aimed exactly at deformed grid features (see the module docstring).

    ``X`` the deformed corners the kernel uses (float32 values, as float64), ``lo, hi`` the
    deformed grid's bounds.  Returns ``(o, d, meta)``; ``meta`` a dict of per-ray arrays:
    ``feature`` (0 corner, 1 edge, 2 diagonal), ``angle`` (0 steep, 1 grazing),
    ``boundary``, ``mode`` (0 random, 1 along the feature line, 2 across it), ``elev_deg``
    (angle between the ray and the triangle's plane), ``entering``, ``outside`` (origin
    outside the bounds), ``T`` (ray parameter of the target), ``voxel, face, tri``
    (occupied index, face, triangle 0/1 of the face whose plane the angle refers to),
    ``target``."""
    Q = face_quads(grid)
    nbr = np.asarray(grid.face_neighbors)
    bnd = np.argwhere(nbr < 0)
    inn = np.argwhere(nbr >= 0)
    boundary = rng.uniform(size=n) < (0.7 if inn.size else 1.1)
    if not bnd.size:
        boundary[:] = False
    pick = np.empty((n, 2), np.int64)
    nb_ = int(boundary.sum())
    pick[boundary] = bnd[rng.integers(0, len(bnd), nb_)]
    if n - nb_:
        pick[~boundary] = inn[rng.integers(0, len(inn), n - nb_)]
    vox, face = pick[:, 0], pick[:, 1]
    q = Q[vox, face]                         # (n,4)
    P = X[q]                                 # (n,4,3)
    rows = np.arange(n)
    feature = rng.integers(0, 3, n)
    angle = rng.integers(0, 2, n)
    tri = rng.integers(0, 2, n)
    p = np.empty((n, 3))
    line = np.empty((n, 3))
    # corners: corner k of the quad; triangle A holds q0, q1, q2; B holds q0, q2, q3
    m = feature == 0
    k = rng.integers(0, 4, n)
    tri = np.where(m & (k == 1), 0, np.where(m & (k == 3), 1, tri))
    kn = (k + np.where(rng.uniform(size=n) < 0.5, 1, 3)) % 4     # an edge leaving the corner
    p[m] = P[rows[m], k[m]]
    line[m] = P[rows[m], kn[m]] - P[rows[m], k[m]]
    # edges: (0,1), (1,2) in triangle A; (2,3), (3,0) in B
    m = feature == 1
    e = rng.integers(0, 4, n)
    s = rng.uniform(0.02, 0.98, n)
    a, b = e, (e + 1) % 4
    pa, pb = P[rows, a], P[rows, b]
    p[m] = pa[m] + s[m, None] * (pb[m] - pa[m])
    line[m] = pb[m] - pa[m]
    tri = np.where(m, np.where(e <= 1, 0, 1), tri)
    # split diagonal q0 -> q2 (in both triangles)
    m = feature == 2
    p[m] = P[m, 0] + s[m, None] * (P[m, 2] - P[m, 0])
    line[m] = P[m, 2] - P[m, 0]
    # the chosen triangle's outward normal (rest-space orientation, kept: no inversion)
    nA = np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])
    nB = np.cross(P[:, 2] - P[:, 0], P[:, 3] - P[:, 0])
    nrm = _unit(np.where(tri[:, None] == 0, nA, nB))
    mode = rng.integers(0, 3, n)
    rnd = rng.normal(size=(n, 3))
    along = _unit(line)
    tang = np.where(mode[:, None] == 0, rnd, np.where(mode[:, None] == 1, along,
                                                      np.cross(nrm, along)))
    tang = tang - (tang * nrm).sum(axis=1, keepdims=True) * nrm
    tang = _unit(tang) * np.where(rng.uniform(size=n) < 0.5, 1.0, -1.0)[:, None]
    steep_el = 90.0 - rng.uniform(0.0, 30.0, n)
    graze_el = np.exp(rng.uniform(math.log(0.1), math.log(5.0), n))
    elev = np.where(angle == 0, steep_el, graze_el)
    entering = rng.uniform(size=n) < 0.75
    el = np.radians(elev)
    d = np.cos(el)[:, None] * tang + (np.sin(el) * np.where(entering, -1.0, 1.0))[:, None] * nrm
    d = _unit(d)
    # origins: outside the bounds 1..4 voxels beyond them, or inside 0.25..3 voxels back
    outside = rng.uniform(size=n) < 0.75
    with np.errstate(divide="ignore", invalid="ignore"):
        sa = (lo - p) / -d
        sb = (hi - p) / -d
    s_exit = np.where(d != 0, np.maximum(sa, sb), np.inf).min(axis=1)
    s_exit = np.maximum(s_exit, 0.0)
    T = np.where(outside, s_exit + rng.uniform(1.0, 4.0, n) * h, rng.uniform(0.25, 3.0, n) * h)
    o = p - T[:, None] * d
    meta = dict(feature=feature, angle=angle, boundary=boundary, mode=mode, elev_deg=elev,
                entering=entering, outside=outside, T=T, voxel=vox, face=face, tri=tri,
                target=p)
    return o, d, meta


# --------------------------------------------------------------------------- cheap checks

def cheap_flags(count, status, voxel, t0, t1, exit_face, nbr, T, h, flag_gap):
    """Per ray, bool arrays (name -> (n,)) of the device-only checks (module docstring)."""
    n, S = voxel.shape
    valid = np.arange(S)[None, :] < count[:, None]
    f = exit_face.astype(np.int64)
    ok = valid & (f >= 0) & (voxel >= 0)
    nb = np.full((n, S), -1, np.int64)
    nb[ok] = nbr[voxel[ok], f[ok] // 2]
    has_next = np.zeros((n, S), bool)
    has_next[:, :-1] = valid[:, 1:]
    nv = np.full((n, S), -2, np.int64)
    nv[:, :-1] = voxel[:, 1:]
    nt0 = np.full((n, S), np.nan, np.float32)
    nt0[:, :-1] = t0[:, 1:]
    with np.errstate(invalid="ignore"):
        seam = (nb >= 0) & ~(has_next & (nv == nb) & (nt0 == t1))
        # the last segment leaving into an occupied neighbour is a seam break only when
        # the ray was not stopped by its capacity (the overflow flag covers that)
        dt = nt0 - t1
        brk = has_next & ((dt < 0) | ((dt > 0) & (dt < flag_gap * h)))
        near = valid & (t1 >= (T - 2 * h)[:, None]) & (t0 <= (T + 2 * h)[:, None])
    return {"status": status != 0, "seam": seam.any(axis=1), "break": brk.any(axis=1),
            "near_miss": ~near.any(axis=1)}


# --------------------------------------------------------------------------- intervals

def union(t0, t1, merge=0.0):
    """Union of intervals ``[t0_i, t1_i]`` as a sorted list of disjoint ``[a, b]`` (float64);
    intervals closer than ``merge`` are joined."""
    t0 = np.asarray(t0, np.float64)
    t1 = np.asarray(t1, np.float64)
    keep = np.isfinite(t0) & np.isfinite(t1) & (t1 >= t0)
    t0, t1 = t0[keep], t1[keep]
    if t0.size == 0:
        return []
    o = np.argsort(t0, kind="stable")
    out = []
    for a, b in zip(t0[o], t1[o]):
        if out and a <= out[-1][1] + merge:
            if b > out[-1][1]:
                out[-1][1] = b
        else:
            out.append([float(a), float(b)])
    return out


def minus(A, B):
    """``A \\ B`` for sorted disjoint interval lists: the list of pieces."""
    out = []
    j = 0
    for a, b in A:
        cur = a
        while j < len(B) and B[j][1] <= cur:
            j += 1
        k = j
        while k < len(B) and B[k][0] < b:
            if B[k][0] > cur:
                out.append([cur, B[k][0]])
            cur = max(cur, B[k][1])
            if cur >= b:
                break
            k += 1
        if cur < b:
            out.append([cur, b])
    return out


def measure(L):
    return float(sum(b - a for a, b in L))


def missing_measure(count, t0, t1, bf):
    """Per ray, the measure of (union of the brute force's segments) minus (union of the
    kernel's segments): one sorted sweep over all endpoints of all rays at once.  ``count,
    t0, t1`` the kernel's (n rays, S slots), ``bf`` a flat ``brute_force_batch`` result of
    the same n rays."""
    n, S = t0.shape
    valid = np.arange(S)[None, :] < count[:, None]
    kr = np.nonzero(valid)[0]
    k0 = t0[valid].astype(np.float64)
    k1 = t1[valid].astype(np.float64)
    br = np.asarray(bf["ray"], np.int64)
    b0 = np.asarray(bf["t0"], np.float64)
    b1 = np.asarray(bf["t1"], np.float64)
    ray = np.concatenate([kr, kr, br, br])
    t = np.concatenate([k0, k1, b0, b1])
    dk = np.concatenate([np.ones(k0.size), -np.ones(k0.size), np.zeros(2 * b0.size)])
    db = np.concatenate([np.zeros(2 * k0.size), np.ones(b0.size), -np.ones(b0.size)])
    o = np.lexsort((t, ray))
    ray, t, dk, db = ray[o], t[o], dk[o], db[o]
    ck = np.cumsum(dk)      # each ray's events sum to zero: the sums restart at 0 per ray
    cb = np.cumsum(db)
    if t.size < 2:
        return np.zeros(n)
    dt = np.where(ray[1:] == ray[:-1], t[1:] - t[:-1], 0.0)
    gap = (cb[:-1] > 0.5) & (ck[:-1] < 0.5)
    return np.bincount(ray[:-1], weights=dt * gap, minlength=n)


# --------------------------------------------------------------------------- depth

def point_triangle_distance(p, A, B, C):
    """Distances ``(m, k)`` from points ``p (m,3)`` to triangles ``A, B, C (k,3)``
    (Ericson, Real-Time Collision Detection 5.1.5, vectorized)."""
    p = p[:, None, :]
    ab, ac = (B - A)[None], (C - A)[None]
    ap = p - A[None]
    d1 = (ab * ap).sum(-1)
    d2 = (ac * ap).sum(-1)
    bp = p - B[None]
    d3 = (ab * bp).sum(-1)
    d4 = (ac * bp).sum(-1)
    cp = p - C[None]
    d5 = (ab * cp).sum(-1)
    d6 = (ac * cp).sum(-1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        den = va + vb + vc
        v = vb / den
        w = vc / den
        q = A[None] + v[..., None] * ab + w[..., None] * ac      # interior
        # edges and vertices
        t_ab = np.clip(d1 / (d1 - d3), 0, 1)
        t_ac = np.clip(d2 / (d2 - d6), 0, 1)
        t_bc = np.clip((d4 - d3) / ((d4 - d3) + (d5 - d6)), 0, 1)
    cands = [np.where(((va >= 0) & (vb >= 0) & (vc >= 0) & (den > 0))[..., None], q, np.nan)]
    for a0, e, t in ((A, ab, t_ab), (A, ac, t_ac), (B, (C - B)[None], t_bc)):
        t = np.nan_to_num(t, nan=0.0)
        cands.append(a0[None] + t[..., None] * e)
    dist = np.stack([np.linalg.norm(p - c, axis=-1) for c in cands])
    return np.nanmin(dist, axis=0)


def boundary_triangles(grid, nbr):
    """Deformed corners ``(A, B, C)`` of the face triangles of every face between an occupied
    and an empty (or outside) voxel: the surface of the occupied set."""
    occ, f = np.nonzero(np.asarray(nbr) < 0)
    fc = np.asarray(grid.face_corner_ids)
    tri = np.concatenate([fc[occ, 2 * f], fc[occ, 2 * f + 1]])
    X = np.asarray(grid.corners, np.float64)
    return X[tri[:, 0]], X[tri[:, 1]], X[tri[:, 2]]


def surface_depth(points, tris, block=64):
    """Distance of each point to the nearest boundary triangle."""
    A, B, C = tris
    out = np.empty(points.shape[0])
    for s in range(0, points.shape[0], block):
        out[s:s + block] = point_triangle_distance(points[s:s + block], A, B, C).min(axis=1)
    return out


DEPTH_FRACTIONS = np.array([0.02, 0.1, 0.25, 0.5, 0.75, 0.9, 0.98])


def deep_missing(pieces, o, d, tris, eps, min_len):
    """Of the missing pieces longer than ``min_len``, those whose deepest sample point
    (:data:`DEPTH_FRACTIONS` along the piece) lies farther than ``eps`` from the surface of
    the occupied set (the others run within the rules' tolerance of a boundary face: the ray
    lies on the surface, where inside/outside is decided by rounding).  Returns (total length
    of deep pieces, [(a, b, max depth)] for all pieces considered)."""
    recs = []
    deep = 0.0
    for a, b in pieces:
        if b - a <= min_len:
            continue
        ts = a + DEPTH_FRACTIONS * (b - a)
        dep = float(surface_depth(o[None] + ts[:, None] * d[None], tris).max())
        recs.append((a, b, dep))
        if dep > eps:
            deep += b - a
    return deep, recs


def covered(A, a, b, tol):
    """Is ``[a, b]`` inside the union ``A`` (up to ``tol`` at either end)?"""
    return measure(minus([[a, b]], A)) <= tol


# --------------------------------------------------------------------------- comparison

def compare(ker, twin, bf, T, h, omax, idx, O, D, tris):
    """Compare, for the rays ``idx`` (local indices into ker/twin/bf arrays), the unions of
    the kernel's, the twin's and the brute force's segments.  ``ker``: dict of host arrays
    (count, t0, t1, voxel, exit_face, status) of the device traversal on these rays;
    ``twin``: RefSegments; ``bf``: flat brute_force_batch; ``O, D`` the rays (float64 of the
    traced float32 values); ``tris`` :func:`boundary_triangles`.  Returns a list of per-ray
    dicts."""
    out = []
    off = bf["offsets"]
    for i in idx:
        kc = int(ker["count"][i])
        kt0 = ker["t0"][i, :kc].astype(np.float64)
        kt1 = ker["t1"][i, :kc].astype(np.float64)
        tc = int(twin.count[i])
        U_k = union(kt0, kt1)
        U_t = union(twin.t0[i, :tc], twin.t1[i, :tc])
        s, e = off[i], off[i + 1]
        U_b = union(bf["t0"][s:e], bf["t1"][s:e], merge=1e-9)
        t_end = max([abs(x) for x in kt1] + [abs(x[1]) for x in U_b] + [abs(T[i])])
        eps = rt.EPS_REL * (1.0 + omax[i] + t_end)
        tol = max(1e-3 * h, 2 * rt.SNAP * eps)
        m_twin = minus(U_t, U_k)
        m_bf = minus(U_b, U_k)
        tw_bf = minus(U_b, U_t)
        # kernel breaks where the twin is contiguous
        breaks = 0
        for k in range(kc - 1):
            a, b = kt1[k], kt0[k + 1]
            if b > a and covered(U_t, a, b, 1e-3 * h):
                breaks += 1
        pieces = minus(union([x[0] for x in U_t + U_b], [x[1] for x in U_t + U_b]), U_k)
        deep, drecs = 0.0, []
        if measure(pieces) > 1e-3 * h:
            deep, drecs = deep_missing(pieces, O[i], D[i], tris, eps, 1e-4 * h)
        big = max(pieces, key=lambda x: x[1] - x[0], default=None)
        bf_vox = []
        if big is not None:
            sel = (bf["t0"][s:e] <= big[1]) & (bf["t1"][s:e] >= big[0])
            bf_vox = [int(v) for v in bf["voxel"][s:e][sel]]
        out.append(dict(
            i=int(i), tol=tol, eps=eps, miss_twin=measure(m_twin), miss_bf=measure(m_bf),
            miss_deep=deep, pieces=[[float(a), float(b), float(dp)] for a, b, dp in drecs],
            extra_twin=measure(minus(U_k, U_t)), twin_miss_bf=measure(tw_bf),
            breaks_vs_twin=breaks, status=int(ker["status"][i]),
            twin_status=int(twin.status[i]),
            largest=None if big is None else [float(big[0]), float(big[1])],
            bf_voxels=bf_vox, kernel_count=kc, twin_count=tc))
    return out


def classify(r):
    """(gap, strict, on_surface, twin_gap) for one compare() record: ``gap`` the kernel
    misses more than tol of the reference's coverage at points deeper than eps inside the
    occupied set (or has a status bit); ``strict`` it misses more than 1e-3 h at all;
    ``on_surface`` it misses more than tol, but only where the ray runs within eps of the
    surface (not counted as a gap: there inside/outside is a rounding decision for float32
    and float64 alike); ``twin_gap`` the twin misses more than tol of the brute force."""
    miss = max(r["miss_twin"], r["miss_bf"])
    gap = r["miss_deep"] > r["tol"] or r["status"] != 0
    return (gap, miss > 1e-3 * r["h"], (miss > r["tol"]) and not gap,
            r["twin_miss_bf"] > r["tol"])


# --------------------------------------------------------------------------- one pose

def run_pose(tr, grid, X, n, rng, h, args, sample_frac, mesh_name, fam_name, theta, q):
    """Trace ``n`` rays of one pose, flag, compare flagged + sampled rays.  Returns (summary,
    per-kind counts, gap records)."""
    lo = grid.lowers.min(axis=0)
    hi = grid.uppers.max(axis=0)
    nbr = np.asarray(tr.face_neighbors, np.int64)
    t_gen = t_trav = t_ref = t_bf = 0.0
    kinds = {k: dict(rays=0, flagged=0, checked=0, gaps=0, strict=0, on_surface=0,
                     twin_gaps=0, breaks_vs_twin=0) for k in KINDS}
    tris = boundary_triangles(grid, nbr)
    flags_tot = {k: 0 for k in FLAG_NAMES}
    gaps = []
    sum_ = dict(rays=0, flagged=0, checked=0, sampled=0, sampled_unflagged=0,
                sample_gaps_unflagged=0, gaps=0, strict=0, on_surface=0, twin_gaps=0,
                breaks_vs_twin=0, overflow=0, guard=0, segments=0, kernel_ms=0.0,
                candidates=0)
    for c0 in range(0, n, args.chunk):
        m = min(args.chunk, n - c0)
        tt = time.perf_counter()
        o, d, meta = make_rays(grid, X, m, rng, h, lo, hi)
        t_gen += time.perf_counter() - tt
        tt = time.perf_counter()
        seg = tr.traverse(o, d)
        ker = {k: getattr(seg, k) for k in ("count", "status", "voxel", "t0", "t1",
                                             "exit_face")}
        O = seg.origins.astype(np.float64)
        D = seg.directions.astype(np.float64)
        sum_["kernel_ms"] += seg.timing["traverse_ms"]
        del seg
        fl = cheap_flags(ker["count"], ker["status"], ker["voxel"], ker["t0"], ker["t1"],
                         ker["exit_face"], nbr, meta["T"], h, args.flag_gap)
        t_trav += time.perf_counter() - tt
        flagged = np.zeros(m, bool)
        for k in FLAG_NAMES:
            flags_tot[k] += int(fl[k].sum())
            flagged |= fl[k]
        sampled = rng.uniform(size=m) < sample_frac
        check = np.arange(m) if args.check_all else np.flatnonzero(flagged | sampled)
        kind_id = meta["feature"] * 2 + meta["angle"]
        for ki, kname in enumerate(KINDS):
            sel = kind_id == ki
            kinds[kname]["rays"] += int(sel.sum())
            kinds[kname]["flagged"] += int((sel & flagged).sum())
            kinds[kname]["checked"] += int((sel & (flagged | sampled | args.check_all)).sum())
        sum_["rays"] += m
        sum_["flagged"] += int(flagged.sum())
        sum_["checked"] += int(check.size)
        sum_["sampled"] += int(sampled.sum())
        sum_["sampled_unflagged"] += int((sampled & ~flagged).sum())
        sum_["overflow"] += int(((ker["status"] & rt.STATUS_OVERFLOW) != 0).sum())
        sum_["guard"] += int(((ker["status"] & rt.STATUS_GUARD) != 0).sum())
        sum_["segments"] += int(ker["count"].sum())
        if check.size == 0:
            continue
        if check.size > args.max_check:
            print(f"  warning: {check.size} rays to check, only the first {args.max_check}",
                  flush=True)
            check = check[:args.max_check]
        tt = time.perf_counter()
        # 1. every checked ray against the brute force (vectorized coverage difference)
        miss_bf = np.zeros(m)
        for b0 in range(0, check.size, args.bf_chunk):
            cb = check[b0:b0 + args.bf_chunk]
            bf = rt.brute_force_batch(grid, O[cb], D[cb], 0.0, np.inf, flat=True)
            miss_bf[cb] = missing_measure(ker["count"][cb], ker["t0"][cb], ker["t1"][cb], bf)
        t_bf += time.perf_counter() - tt
        # 2. the twin and the full comparison on the candidates (and the sample)
        cand = check[(miss_bf[check] > 1e-3 * h) | (ker["status"][check] != 0)
                     | sampled[check]]
        sum_["candidates"] += int(cand.size)
        if cand.size == 0:
            t_ref += time.perf_counter() - tt
            continue
        Oc, Dc = O[cand], D[cand]
        twin = rt.traverse_reference(grid, Oc, Dc, 0.0, np.inf, max_segments=tr.max_segments,
                                     max_steps=tr.max_steps)
        bf = rt.brute_force_batch(grid, Oc, Dc, 0.0, np.inf, flat=True)
        sub = {k: v[cand] for k, v in ker.items()}
        recs = compare(sub, twin, bf, meta["T"][cand], h, np.abs(Oc).max(axis=1),
                       range(cand.size), Oc, Dc, tris)
        t_ref += time.perf_counter() - tt
        for r in recs:
            r["h"] = h
            g, strict, surf, twg = classify(r)
            li = int(cand[r["i"]])
            kname = KINDS[int(kind_id[li])]
            kinds[kname]["gaps"] += int(g)
            kinds[kname]["strict"] += int(strict)
            kinds[kname]["on_surface"] += int(surf)
            kinds[kname]["twin_gaps"] += int(twg)
            kinds[kname]["breaks_vs_twin"] += int(r["breaks_vs_twin"] > 0)
            sum_["gaps"] += int(g)
            sum_["strict"] += int(strict)
            sum_["on_surface"] += int(surf)
            sum_["twin_gaps"] += int(twg)
            sum_["breaks_vs_twin"] += int(r["breaks_vs_twin"] > 0)
            if sampled[li] and not flagged[li] and g:
                sum_["sample_gaps_unflagged"] += 1
            if g or strict:
                T = float(meta["T"][li])
                lg = r["largest"]
                gaps.append(dict(
                    mesh=mesh_name, family=fam_name, theta=[float(x) for x in theta],
                    resolution=int(tr.resolution),
                    origin=[repr(float(x)) for x in O[li]],
                    direction=[repr(float(x)) for x in D[li]],
                    kind=kname, feature=FEATURES[int(meta["feature"][li])],
                    angle=ANGLES[int(meta["angle"][li])],
                    boundary=bool(meta["boundary"][li]), mode=MODES[int(meta["mode"][li])],
                    elev_deg=float(meta["elev_deg"][li]), entering=bool(meta["entering"][li]),
                    origin_outside=bool(meta["outside"][li]), t_target=T,
                    target=[float(x) for x in meta["target"][li]],
                    target_voxel=int(meta["voxel"][li]), target_face=int(meta["face"][li]),
                    target_tri=int(meta["tri"][li]), gap=bool(g), strict=bool(strict),
                    on_surface=bool(surf), miss_deep_vox=r["miss_deep"] / h,
                    pieces_vox=[[(a - T) / h, (b - T) / h, dp / h] for a, b, dp in r["pieces"]],
                    eps_vox=r["eps"] / h,
                    flagged=[k for k in FLAG_NAMES if fl[k][li]], sampled=bool(sampled[li]),
                    miss_twin_vox=r["miss_twin"] / h, miss_bf_vox=r["miss_bf"] / h,
                    extra_twin_vox=r["extra_twin"] / h,
                    twin_miss_bf_vox=r["twin_miss_bf"] / h, tol_vox=r["tol"] / h,
                    largest_piece_vox=None if lg is None else (lg[1] - lg[0]) / h,
                    largest_piece_from_target_vox=None if lg is None else (lg[0] - T) / h,
                    largest_piece_bf_voxels=r["bf_voxels"], status=r["status"],
                    twin_status=r["twin_status"], breaks_vs_twin=r["breaks_vs_twin"],
                    kernel_segments=r["kernel_count"], twin_segments=r["twin_count"]))
        del twin, bf
    sum_.update(flags=flags_tot, gen_s=t_gen, traverse_s=t_trav, reference_s=t_ref,
                brute_force_s=t_bf)
    return sum_, kinds, gaps


# --------------------------------------------------------------------------- main

def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rays", type=int, default=1_000_000)
    ap.add_argument("--quick", action="store_true", help="50 k rays, 3000-ray sample")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--resolution", type=int, default=32)
    ap.add_argument("--meshes", default=",".join(MESHES))
    ap.add_argument("--families", default="twist,bend,lbs")
    ap.add_argument("--sample", type=int, default=20_000,
                    help="random rays compared with the float64 twin and brute force in "
                         "addition to every flagged ray")
    ap.add_argument("--flag-gap", type=float, default=3.0,
                    help="breaks shorter than this (voxels) flag a ray")
    ap.add_argument("--chunk", type=int, default=100_000)
    ap.add_argument("--max-check", type=int, default=200_000,
                    help="most rays per chunk sent to the float64 comparison")
    ap.add_argument("--max-segments", type=int, default=128)
    ap.add_argument("--check-all", action="store_true",
                    help="compare every ray (not only flagged + sampled) with the brute force")
    ap.add_argument("--bf-chunk", type=int, default=20_000)
    ap.add_argument("--max-repro", type=int, default=50)
    ap.add_argument("--out", default=None,
                    help="default bench/results/watertight_shell.json (--quick: "
                         "watertight_shell_quick.json, so a quick run keeps the full one)")
    args = ap.parse_args(argv)
    if args.quick:
        args.rays = min(args.rays, 50_000)
        args.sample = min(args.sample, 3000)
    if args.out is None:
        args.out = str(HERE / "results" / ("watertight_shell_quick.json" if args.quick
                                           else "watertight_shell.json"))
    if args.rays < 1:
        raise SystemExit("--rays must be >= 1")
    meshes = [m for m in args.meshes.split(",") if m]
    fams = [f for f in args.families.split(",") if f]
    t_start = time.perf_counter()
    q = runtime.default_queue()
    dev = runtime.device_name(q)
    print(f"device: {dev}", flush=True)
    R = int(args.resolution)
    h = 1.0 / R
    rng = np.random.default_rng(args.seed)
    table = [row for row in pose_table() if row[0] in fams]
    n_poses = sum(len(p) for _, _, p in table) * len(meshes)
    sample_frac = min(1.0, args.sample / max(1, args.rays))
    poses_out = []
    skipped = []
    kinds_tot = {k: dict(rays=0, flagged=0, checked=0, gaps=0, strict=0, on_surface=0,
                         twin_gaps=0, breaks_vs_twin=0) for k in KINDS}
    all_gaps = []
    tot = dict(rays=0, flagged=0, checked=0, sampled=0, sampled_unflagged=0,
               sample_gaps_unflagged=0, gaps=0, strict=0, on_surface=0, twin_gaps=0,
               breaks_vs_twin=0, overflow=0, guard=0)
    print(f"R={R}, {len(meshes)} meshes x {n_poses // len(meshes)} poses, {args.rays} rays "
          f"spread over the usable poses, sample {args.sample} rays", flush=True)
    for mname in meshes:
        tt = time.perf_counter()
        mesh, _ = data.load(mname).normalized(R)
        vox = voxelize(mesh, R)
        tr = Traverser(vox, queue=q, max_segments=args.max_segments)
        n_bnd = None
        print(f"{mname}: {vox.n_occupied} occupied voxels (shell), voxelized + Traverser in "
              f"{time.perf_counter() - tt:.1f} s", flush=True)
        good = []
        for fname, fam, thetas in table:
            for th in thetas:
                th = np.asarray(th, np.float64)
                try:
                    good.append((fname, th, DeformedGrid(vox, fam, th)))
                except InvertedVoxelsError as exc:
                    skipped.append(dict(mesh=mname, family=fname, theta=th.tolist(),
                                        inverted=int(exc.count)))
                    print(f"  {mname} {fname} {th.tolist()}: SKIPPED, {exc.count} inverted "
                          f"voxels", flush=True)
        # this mesh's share of the rays, spread over its usable poses
        mi = meshes.index(mname)
        share = args.rays * (mi + 1) // len(meshes) - args.rays * mi // len(meshes)
        for pi, (fname, th, grid) in enumerate(good):
            per_pose = share * (pi + 1) // len(good) - share * pi // len(good)
            tr.set_grids([grid])
            if n_bnd is None:
                n_bnd = int((np.asarray(grid.face_neighbors) < 0).sum())
            X = np.asarray(grid.corners_f32, np.float64)
            tp = time.perf_counter()
            s, kd, gaps = run_pose(tr, grid, X, per_pose, rng, h, args, sample_frac,
                                   mname, fname, th, q)
            wall_p = time.perf_counter() - tp
            for k in KINDS:
                for key in kinds_tot[k]:
                    kinds_tot[k][key] += kd[k][key]
            for key in tot:
                tot[key] += s[key]
            all_gaps += gaps
            gk = ", ".join(f"{k} {kd[k]['gaps']}" for k in KINDS if kd[k]["gaps"])
            fl = " ".join(f"{k} {v}" for k, v in s["flags"].items())
            print(f"  {mname} {fname} {th.tolist()}: {s['rays']} rays, flagged "
                  f"{s['flagged']} ({fl}), checked {s['checked']}: gaps {s['gaps']}"
                  f"{' (' + gk + ')' if gk else ''}, on-surface {s['on_surface']}, strict "
                  f"{s['strict']}, twin gaps "
                  f"{s['twin_gaps']}, breaks vs twin {s['breaks_vs_twin']}; overflow "
                  f"{s['overflow']}, guard {s['guard']}; {s['segments'] / s['rays']:.1f} "
                  f"segments/ray; {wall_p:.1f} s (kernel {s['kernel_ms'] / 1e3:.2f} s, "
                  f"float64 {s['reference_s']:.1f} s: brute force of the checked rays "
                  f"{s['brute_force_s']:.1f} s, twin on {s['candidates']} candidates)",
                  flush=True)
            poses_out.append(dict(mesh=mname, family=fname, theta=th.tolist(),
                                  n_occupied=int(vox.n_occupied), boundary_faces=n_bnd,
                                  kinds=kd, wall_s=wall_p, **s))
    print("per ray kind (all meshes and poses):")
    print(f"  {'kind':18s} {'rays':>9s} {'flagged':>8s} {'checked':>8s} {'gaps':>5s} "
          f"{'strict':>6s} {'surf':>5s} {'twin':>5s} {'brk':>4s}")
    for k in KINDS:
        v = kinds_tot[k]
        print(f"  {k:18s} {v['rays']:9d} {v['flagged']:8d} {v['checked']:8d} {v['gaps']:5d} "
              f"{v['strict']:6d} {v['on_surface']:5d} {v['twin_gaps']:5d} "
              f"{v['breaks_vs_twin']:4d}")
    # estimate: confirmed gaps + the sample's unflagged gap rate over all unflagged rays
    n_unflagged = tot["rays"] - tot["flagged"]
    extra = (tot["sample_gaps_unflagged"] * n_unflagged / tot["sampled_unflagged"]
             if tot["sampled_unflagged"] else 0.0)
    confirmed = tot["gaps"] - tot["sample_gaps_unflagged"]   # among flagged rays (all checked)
    est = confirmed + extra
    gpm = est / max(1, tot["rays"]) * 1e6
    real = [g for g in all_gaps if g["gap"]]
    # misses above 1e-3 h that are not gaps (within tol, or on the surface): their sizes, the
    # deepest first, so a change of the tolerance can be judged
    near = sorted((g for g in all_gaps if not g["gap"]),
                  key=lambda g: -max([p[2] for p in g["pieces_vox"]] + [0.0]))
    near_stats = {}
    for name, sel in (("on_surface", [g for g in near if g["on_surface"]]),
                      ("within_tol", [g for g in near if not g["on_surface"]])):
        miss = np.array([max(g["miss_twin_vox"], g["miss_bf_vox"]) for g in sel] or [0.0])
        dep = np.array([max([p[2] for p in g["pieces_vox"]] + [0.0]) for g in sel] or [0.0])
        near_stats[name] = dict(
            rays=len(sel), miss_vox_max=float(miss.max()),
            miss_vox_quantiles=[float(x) for x in np.quantile(miss, [0.5, 0.9, 0.99])],
            depth_vox_max=float(dep.max()),
            depth_vox_quantiles=[float(x) for x in np.quantile(dep, [0.5, 0.9, 0.99])],
            by_kind={k: sum(1 for g in sel if g["kind"] == k) for k in KINDS},
            by_mode={k: sum(1 for g in sel if g["mode"] == k) for k in MODES},
            by_family={f: sum(1 for g in sel if g["family"] == f) for f in fams})
    for name, st in near_stats.items():
        print(f"near misses {name}: {st['rays']} rays, miss max {st['miss_vox_max']:.4f} vox "
              f"(median {st['miss_vox_quantiles'][0]:.4f}), depth median "
              f"{st['depth_vox_quantiles'][0]:.1e} max {st['depth_vox_max']:.1e} "
              f"vox; by mode {st['by_mode']}; by family {st['by_family']}")
    if real:
        print(f"gap rays ({len(real)}):")
        for g in real[:args.max_repro]:
            print(f"  {g['mesh']} {g['family']} {g['theta']} {g['kind']} "
                  f"{'boundary' if g['boundary'] else 'interior'} {g['mode']} "
                  f"elev {g['elev_deg']:.3f} deg {'in' if g['entering'] else 'out'} "
                  f"origin {'outside' if g['origin_outside'] else 'inside'}: deep miss "
                  f"{g['miss_deep_vox']:.4f}, miss twin "
                  f"{g['miss_twin_vox']:.4f} / bf {g['miss_bf_vox']:.4f} vox (twin vs bf "
                  f"{g['twin_miss_bf_vox']:.4f}), largest piece {g['largest_piece_vox']} vox at "
                  f"{g['largest_piece_from_target_vox']} vox from target, status {g['status']}, "
                  f"flags {g['flagged']}")
    summary = dict(
        rays=tot["rays"], flagged=tot["flagged"], checked=tot["checked"],
        sampled=tot["sampled"], sampled_unflagged=tot["sampled_unflagged"],
        sample_gaps_unflagged=tot["sample_gaps_unflagged"], gap_rays=tot["gaps"],
        strict_rays=tot["strict"], on_surface_rays=tot["on_surface"],
        twin_gap_rays=tot["twin_gaps"],
        breaks_vs_twin_rays=tot["breaks_vs_twin"], overflow=tot["overflow"],
        guard=tot["guard"], gaps_estimated=est, gaps_per_million=gpm)
    result = dict(
        device=dev, args=vars(args), resolution=R, meshes=meshes, families=fams,
        definitions=dict(
            gap=("kernel union of [t0,t1] misses more than tol of the float64 twin's or the "
                 "brute force's union, tol = max(1e-3 h, 2 SNAP eps), eps = EPS_REL (1 + "
                 "|o|_inf + t_end); or any status bit"),
            strict="missing measure > 1e-3 h", twin_gap="the twin misses > tol of the brute force",
            gaps_per_million=("(gap rays among flagged rays + sample rate of unflagged gap rays "
                              "x unflagged rays) / rays x 1e6")),
        summary=summary, kinds=kinds_tot, poses=poses_out, skipped_poses=skipped,
        gaps=real[:args.max_repro], n_gap_rays=len(real),
        near_misses=near[:4 * args.max_repro], n_near_misses=len(near),
        near_miss_stats=near_stats,
        wall_s=time.perf_counter() - t_start, time=time.strftime("%Y-%m-%d %H:%M:%S"),
        load_average_end=os.getloadavg())
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:
        tmp.write_text(json.dumps(result, indent=2))
    print(f"skipped poses: {len(skipped)}; total {tot['rays']} rays, flagged {tot['flagged']}, "
          f"checked {tot['checked']} (sample {tot['sampled']}); gap rays {tot['gaps']} "
          f"(strict {tot['strict']}, on-surface {tot['on_surface']}, twin "
          f"{tot['twin_gaps']}, breaks vs twin "
          f"{tot['breaks_vs_twin']}); unflagged sample gaps {tot['sample_gaps_unflagged']} of "
          f"{tot['sampled_unflagged']}")
    print(f"wrote {out} ({result['wall_s']:.1f} s)")
    print(f"gaps_per_million={gpm:.3f}")
    return result


if __name__ == "__main__":
    main()
