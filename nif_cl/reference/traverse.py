"""Float64 NumPy twin of ``cl/traverse.cl``: exit-face traversal of deformed voxels.

The algorithm (docs/design.md §6) and every rule the kernel follows are stated here once; the kernel
(:mod:`nif_cl.rt.traverse`) implements the same rules in float32.

Geometry
--------
* A deformed voxel is the closed surface of its 12 face triangles (local corner table
  :data:`LOCAL_TRIS`, the same triangles as ``DeformedGrid.face_corner_ids``: face ``f``'s
  quad from ``grid.FACE_QUADS`` split into ``(q0,q1,q2)``, ``(q0,q2,q3)``; all outward in
  rest space).
* Ray/triangle: the watertight test of :func:`nif_cl.reference.hexahedron.ray_triangles`
  (Woop, Benthin, Wald 2013; edge functions ``E(P,Q) = Q.x*P.y - Q.y*P.x``; zeros
  accepted, so a ray through a shared edge or vertex hits at least one of the triangles
  sharing it).  The 8 corners of a voxel are transformed into ray space once and shared by
  its 12 triangles.  A hit with ``det = U+V+W > 0`` *enters* the voxel (outward triangle
  seen from the front), ``det < 0`` *leaves* it.  Hits are computed on the whole line (any
  ``t``); the rules below pick from them.
* ``eps(t) = eps_rel * (1 + |o|_inf + |t|)`` (``eps_rel`` default :data:`EPS_REL`): the
  tolerance, in ray units, with which crossings found on different triangles at (almost)
  the same point are treated as one point (edges, vertices, float32 rounding of ``t``).

Per ray (``o + t d``, ``|d| = 1``, ``tmin <= t <= tmax``)
---------------------------------------------------------
* **Query** (the BVH's job in the kernel; here every voxel whose AABB meets the ray) at a
  cursor ``c`` (``c = tmin`` first): for each usable voxel ``w`` let ``t_out`` be its first
  leaving hit with ``t >= c + eps(c)`` and ``t_in`` its last entering hit with
  ``c - eps(c) < t < t_out``.  If ``t_in`` exists (and ``t_in <= tmax``) ``w`` is *entered*
  at key ``max(t_in, c)`` through triangle ``argmax``; if no entering hit lies in
  ``(c - eps, t_out)`` the ray is *inside* ``w`` at ``c`` (key ``c``; this is how rays that
  start inside a voxel — secondary and shadow rays — are found).  The event with the
  smallest ``(key, w)`` wins.  Voxels whose inside interval ends before ``c + eps`` are
  ignored, so a voxel just left is never found again at its own exit, yet a voxel entered
  a rounding error before ``c`` (a diagonal neighbour at an edge) is.
* **Segment start**: entered at ``t0 = key`` through a triangle: ``r0`` is the barycentric
  map of the hit on that face triangle (docs/design.md §4) with the face-plane coordinate set
  exactly; inside: ``t0 = c``, entry triangle −1, ``r0`` from :func:`newton_rest` at
  ``x(c)``.
* **Exit**: the leaving hit with the smallest ``t >= t0 - eps(t0)`` (for an inside start,
  ``t >= c + eps(c)``); among leaving hits within ``eps`` of that smallest ``t`` (a ray
  through an edge or vertex of the voxel) the lowest-numbered one whose neighbour across
  the face is occupied (and usable) is preferred, else the lowest-numbered.  ``t1 =
  max(t_exit, t0)``; ``r1`` by the barycentric map.  If ``t_exit > tmax`` the segment ends
  at ``tmax`` (exit −1, ``r1`` by :func:`newton_rest`) and the ray is done.  No leaving hit
  at all: :data:`STATUS_NO_EXIT`, the ray stops (a numerical failure; never seen on the
  tests' grids).
* **Step**: the neighbour across the exit face (``face_neighbors``) when it is occupied
  and usable: the next segment starts there at ``t0 = t1``, ``r0 = r1`` exactly, through
  the twin triangle (:data:`TWIN_TRI`).  Otherwise a query at ``c = t1``.
* **Capacity**: at most ``max_segments`` segments; when one more segment would start, the
  ray gets :data:`STATUS_OVERFLOW` and its start (voxel, entry triangle, ``t0``, ``r0``) is
  kept as the *resume state*, so a later call continues exactly where this one stopped.
* **Guard**: every voxel step and every query counts one step; a ray about to take step
  ``max_steps + 1`` stops with :data:`STATUS_GUARD`.
* Unusable voxels (``skip``, by default the grid's inverted voxels when it was built with
  ``allow_inverted=True``) are treated as empty, as
  :func:`~nif_cl.reference.hexahedron.brute_force_segments` with ``inverted="skip"`` does.

Where deformed voxels overlap in space (a self-intersecting pose) the walk reports the
voxels of the layer it is walking; a voxel of another layer is found only from a query.

:func:`brute_force_batch` is a vectorized twin of
:func:`nif_cl.reference.hexahedron.brute_force_segments` (same rules, every voxel whose box
meets the ray) for checking many rays; the tests check it against the per-ray original.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..rt.rays import check_interval, unit_directions, validate_rays

from ..geometry.grid import FACE_QUADS

__all__ = ["EPS_REL", "NEWTON_ITERS", "STATUS_OVERFLOW", "STATUS_GUARD", "STATUS_NO_EXIT",
           "STATUS_STACK", "LOCAL_TRIS", "TWIN_TRI", "CORNER_OFFSETS", "default_max_steps",
           "woop_setup", "hex_hits", "newton_rest", "rest_on_face", "RefSegments",
           "traverse_reference", "candidate_pairs", "brute_force_batch", "check_rays",
           "drop_short", "ray_list"]

EPS_REL = 1e-5
SNAP = 8
NEWTON_ITERS = 8
STATUS_OVERFLOW = 1
STATUS_GUARD = 2
STATUS_NO_EXIT = 4
STATUS_STACK = 8

CORNER_OFFSETS = np.array([[c & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)],
                          dtype=np.int64)


def _local_tris():
    t = np.empty((12, 3), dtype=np.int64)
    for f in range(6):
        q = FACE_QUADS[f]
        t[2 * f] = q[[0, 1, 2]]
        t[2 * f + 1] = q[[0, 2, 3]]
    return t


LOCAL_TRIS = _local_tris()


def _twin_tris():
    """For local triangle j (face f) of a voxel, the local triangle of the neighbour across
    f (on face f^1) with the same three corners."""
    tw = np.empty(12, dtype=np.int64)
    for j in range(12):
        f = j // 2
        bit = 1 << (f // 2)
        want = set(int(c) ^ bit for c in LOCAL_TRIS[j])
        g = f ^ 1
        for jj in (2 * g, 2 * g + 1):
            if set(int(c) for c in LOCAL_TRIS[jj]) == want:
                tw[j] = jj
    return tw


TWIN_TRI = _twin_tris()


def default_max_steps(resolution: int) -> int:
    """Default step guard: ``16 R + 64`` voxel steps and queries per ray (a straight ray
    crosses at most ``3 R`` voxels of an undeformed grid; the margin covers folds, re-entry
    queries and grazing edge walks)."""
    return 16 * int(resolution) + 64


# --------------------------------------------------------------------------- ray/hexahedron

def woop_setup(d):
    """Per-ray shear constants ``(kx, ky, kz, Sx, Sy, Sz)`` of the watertight test."""
    d = np.asarray(d, dtype=np.float64).reshape(-1, 3)
    kz = np.argmax(np.abs(d), axis=1)
    kx = (kz + 1) % 3
    ky = (kx + 1) % 3
    rows = np.arange(d.shape[0])
    neg = d[rows, kz] < 0
    kx, ky = np.where(neg, ky, kx), np.where(neg, kx, ky)
    dz = d[rows, kz]
    return kx, ky, kz, d[rows, kx] / dz, d[rows, ky] / dz, 1.0 / dz


def hex_hits(o, setup, C8):
    """Hits of rays with the 12 face triangles of one voxel each.

    ``o (n,3)``, ``setup`` from :func:`woop_setup` (n rays), ``C8 (n,8,3)`` deformed corners
    (local order).  Returns ``t (n,12)`` (``inf`` where missed), ``det (n,12)`` and
    ``uvw (n,12,3)`` (unnormalized barycentric numerators ``U, V, W``)."""
    kx, ky, kz, Sx, Sy, Sz = setup
    n = C8.shape[0]
    rel = C8 - o[:, None, :]
    r8 = np.arange(n)[:, None]
    c8 = np.arange(8)[None, :]
    rz = rel[r8, c8, kz[:, None]]
    rx = rel[r8, c8, kx[:, None]]
    ry = rel[r8, c8, ky[:, None]]
    X = rx - Sx[:, None] * rz
    Y = ry - Sy[:, None] * rz
    Z = Sz[:, None] * rz
    a, b, c = LOCAL_TRIS[:, 0], LOCAL_TRIS[:, 1], LOCAL_TRIS[:, 2]
    Ax, Bx, Cx = X[:, a], X[:, b], X[:, c]
    Ay, By, Cy = Y[:, a], Y[:, b], Y[:, c]
    U = Cx * By - Cy * Bx
    V = Ax * Cy - Ay * Cx
    W = Bx * Ay - By * Ax
    det = U + V + W
    inside = (((U >= 0) & (V >= 0) & (W >= 0)) | ((U <= 0) & (V <= 0) & (W <= 0))) & (det != 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        T = U * Z[:, a] + V * Z[:, b] + W * Z[:, c]
        t = np.where(inside, T / np.where(det != 0, det, 1.0), np.inf)
    return t, det, np.stack([U, V, W], axis=-1)


def rest_on_face(occ, j, uvw, det, R):
    """Rest point of a hit on local face triangle ``j`` of voxels ``occ (n,3)``: the hit's
    barycentric weights applied to the rest triangle, the face-plane coordinate set exactly,
    the others clamped to the voxel (docs/design.md §4)."""
    bary = uvw / det[:, None]
    loc = np.einsum("nk,nkd->nd", bary, CORNER_OFFSETS[LOCAL_TRIS[j]].astype(np.float64))
    f = j // 2
    axis, side = f // 2, f % 2
    loc = np.clip(loc, 0.0, 1.0)
    loc[np.arange(len(j)), axis] = side
    return (np.asarray(occ, dtype=np.float64) + loc) / R


def newton_rest(C8, p, occ, R, iters=NEWTON_ITERS):
    """Rest point of deformed points ``p (n,3)`` inside voxels with corners ``C8 (n,8,3)``:
    ``iters`` Newton steps on the trilinear map from the voxel centre, ``uvw`` clamped to
    ``[0,1]^3`` after each step (so the result is always a point of the voxel's rest box),
    then ``(occ + uvw) / R``."""
    n = p.shape[0]
    uvw = np.full((n, 3), 0.5)
    off = CORNER_OFFSETS.astype(np.float64)
    for _ in range(int(iters)):
        u, v, w = uvw[:, 0:1], uvw[:, 1:2], uvw[:, 2:3]
        fu = np.where(off[:, 0] > 0, u, 1 - u)
        fv = np.where(off[:, 1] > 0, v, 1 - v)
        fw = np.where(off[:, 2] > 0, w, 1 - w)
        su = np.where(off[:, 0] > 0, 1.0, -1.0)
        sv = np.where(off[:, 1] > 0, 1.0, -1.0)
        sw = np.where(off[:, 2] > 0, 1.0, -1.0)
        wts = fu * fv * fw
        G = np.stack([su * fv * fw, fu * sv * fw, fu * fv * sw], axis=-1)  # (n,8,3)
        X = np.einsum("nc,ncd->nd", wts, C8)
        J = np.einsum("ncd,nca->nda", C8, G)
        r = X - p
        detJ = np.linalg.det(J)
        ok = np.abs(detJ) > 1e-300
        Js = np.where(ok[:, None, None], J, np.eye(3))
        step = np.linalg.solve(Js, r[..., None])[..., 0]
        step[~ok] = 0.0
        uvw = np.clip(uvw - step, 0.0, 1.0)
    return (np.asarray(occ, dtype=np.float64) + uvw) / R


# --------------------------------------------------------------------------- inputs

def check_rays(origins, directions, tmin=0.0, tmax=np.inf):
    """Validated float64 ``(o, d_unit, tmin, tmax)``: the package's one ray check and
    interval rule (:func:`nif_cl.rt.rays.validate_rays`, :func:`~nif_cl.rt.rays.check_interval`;
    bad input raises ``ValueError`` naming how many rays and the first index)."""
    o, d, ss, _ = validate_rays(origins, directions)
    n = o.shape[0]
    t0, t1 = check_interval(tmin, tmax, n)
    d = unit_directions(d, ss)
    t0 = np.broadcast_to(t0, (n,)).copy()
    t1 = np.broadcast_to(t1, (n,)).copy()
    return o, d, t0, t1


def _grid_arrays(grid, skip):
    N = grid.n_occupied
    if skip is None:
        skip = np.asarray(grid.inverted, dtype=bool).copy()
    skip = np.asarray(skip, dtype=bool).reshape(N)
    return (np.asarray(grid.corners, dtype=np.float64), np.asarray(grid.corner_ids),
            np.asarray(grid.face_neighbors, dtype=np.int64),
            np.asarray(grid.voxels.occupied, dtype=np.int64), int(grid.resolution), skip)


# --------------------------------------------------------------------------- candidates

def candidate_pairs(lowers, uppers, o, d, t_lo, t_hi, skip=None, cells=None):
    """``(ray, voxel)`` pairs whose boxes (grown by a relative 1e-9) meet ``o + t d`` for
    some ``t`` in ``[t_lo, t_hi]``, sorted by ray then voxel.

    A uniform grid of cells over the boxes (``cells`` per axis, default about one box size)
    is walked by a vectorized 3-D DDA; every box overlapping a visited cell (boxes binned
    with an extra relative margin of 1e-7, so rays through cell corners and rounding in the
    DDA cannot lose one) is then tested exactly by the slab test."""
    lowers = np.asarray(lowers, dtype=np.float64)
    uppers = np.asarray(uppers, dtype=np.float64)
    o = np.asarray(o, dtype=np.float64)
    d = np.asarray(d, dtype=np.float64)
    N = lowers.shape[0]
    n = o.shape[0]
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    keep = np.ones(N, dtype=bool) if skip is None else ~np.asarray(skip, dtype=bool)
    vids = np.flatnonzero(keep)
    if vids.size == 0 or n == 0:
        return empty
    scale = 1.0 + max(np.abs(lowers).max(), np.abs(uppers).max())
    pad = 1e-9 * scale
    lo, hi = lowers[vids] - pad, uppers[vids] + pad
    glo = lo.min(axis=0) - 1e-6 * scale
    ghi = hi.max(axis=0) + 1e-6 * scale
    ext = ghi - glo
    if cells is None:
        size = np.median(hi - lo, axis=0).max()
        cells = np.clip(np.ceil(ext / size), 1, 256).astype(np.int64)
    else:
        cells = np.broadcast_to(np.asarray(cells, dtype=np.int64), (3,)).copy()
    cs = ext / cells
    # bin the boxes
    m = 1e-7 * scale
    c0 = np.clip(np.floor((lo - m - glo) / cs).astype(np.int64), 0, cells - 1)
    c1 = np.clip(np.floor((hi + m - glo) / cs).astype(np.int64), 0, cells - 1)
    span = c1 - c0 + 1
    cnt = span.prod(axis=1)
    bv = np.repeat(np.arange(vids.size), cnt)
    k = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    sx, sy = span[bv, 0], span[bv, 1]
    ix = c0[bv, 0] + k % sx
    iy = c0[bv, 1] + (k // sx) % sy
    iz = c0[bv, 2] + k // (sx * sy)
    cell = (ix * cells[1] + iy) * cells[2] + iz
    order = np.argsort(cell, kind="stable")
    cell_sorted = cell[order]
    box_sorted = bv[order]
    ncell = int(cells.prod())
    cstart = np.searchsorted(cell_sorted, np.arange(ncell + 1))
    # clip rays to the grid box
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        ta = (glo - o) * inv
        tb = (ghi - o) * inv
    zero = d == 0
    ins = (o >= glo) & (o <= ghi)
    ta = np.where(zero, np.where(ins, -np.inf, np.inf), ta)  # out of a slab: no overlap
    tb = np.where(zero, np.inf, tb)
    tn = np.maximum(np.minimum(ta, tb).max(axis=1), t_lo)
    tf = np.minimum(np.maximum(ta, tb).min(axis=1), t_hi)
    act = np.flatnonzero(tn <= tf)
    if act.size == 0:
        return empty
    oa, da, tna, tfa = o[act], d[act], tn[act], tf[act]
    p = oa + tna[:, None] * da
    ci = np.clip(np.floor((p - glo) / cs).astype(np.int64), 0, cells - 1)
    step = np.where(da > 0, 1, -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        bound = glo + (ci + (step > 0)) * cs
        tnext = np.where(da != 0, (bound - oa) / da, np.inf)
        tdelta = np.where(da != 0, cs / np.abs(da), np.inf)
    rec_r, rec_c = [], []
    alive = np.arange(act.size)
    while alive.size:
        c = ci[alive]
        rec_r.append(act[alive])
        rec_c.append((c[:, 0] * cells[1] + c[:, 1]) * cells[2] + c[:, 2])
        tnx = tnext[alive]
        ax = np.argmin(tnx, axis=1)
        rows = np.arange(alive.size)
        tm = tnx[rows, ax]
        go = tm <= tfa[alive]
        nci = c[rows, ax] + step[alive, ax]
        go &= (nci >= 0) & (nci < cells[ax])
        a2 = alive[go]
        ax2 = ax[go]
        ci[a2, ax2] = nci[go]
        tnext[a2, ax2] += tdelta[a2, ax2]
        alive = a2
    rr = np.concatenate(rec_r)
    cc = np.concatenate(rec_c)
    nb = cstart[cc + 1] - cstart[cc]
    pr = np.repeat(rr, nb)
    kk = np.arange(nb.sum()) - np.repeat(np.cumsum(nb) - nb, nb)
    pb = box_sorted[np.repeat(cstart[cc], nb) + kk]
    # dedupe (a box spans several cells) with a bitmap per range of rays: sorted, unique
    key = pr * vids.size + pb
    total = n * vids.size
    nchunk = max(1, -(-total // (1 << 26)))
    edges = np.linspace(0, total, nchunk + 1).astype(np.int64)
    keys = []
    for c in range(nchunk):
        lo_k, hi_k = edges[c], edges[c + 1]
        kc = key[(key >= lo_k) & (key < hi_k)] if nchunk > 1 else key
        mark = np.zeros(hi_k - lo_k, bool)
        mark[kc - lo_k] = True
        keys.append(np.flatnonzero(mark) + lo_k)
    key = np.concatenate(keys)
    pr, pb = key // vids.size, key % vids.size
    # exact slab test on the pairs
    with np.errstate(divide="ignore", invalid="ignore"):
        ta = (lo[pb] - o[pr]) * inv[pr]
        tb = (hi[pb] - o[pr]) * inv[pr]
    zero = d[pr] == 0
    if zero.any():
        ins = (o[pr] >= lo[pb]) & (o[pr] <= hi[pb])
        ta = np.where(zero, np.where(ins, -np.inf, np.inf), ta)
        tb = np.where(zero, np.inf, tb)
    tn = np.minimum(ta, tb).max(axis=1)
    tf = np.maximum(ta, tb).min(axis=1)
    ok = (tn <= tf) & (tf >= t_lo[pr]) & (tn <= t_hi[pr])
    return pr[ok].astype(np.int64), vids[pb[ok]].astype(np.int64)


# --------------------------------------------------------------------------- results

@dataclass
class RefSegments:
    """Traversal result, the same fields as :class:`nif_cl.rt.traverse.Segments` (float64).

    ``count (n,)``, ``status (n,)`` (bits :data:`STATUS_OVERFLOW`, :data:`STATUS_GUARD`,
    :data:`STATUS_NO_EXIT`), ``voxel (n,S)`` (−1 past ``count``), ``t0, t1 (n,S)``,
    ``r0, r1 (n,S,3)``, ``entry_face, exit_face (n,S)`` local face-triangle ids ``2f+t``
    (−1: starts / ends inside), resume state ``state_voxel, state_tri, state_t,
    state_r``, and counters ``n_queries, n_steps``."""

    origins: np.ndarray
    directions: np.ndarray
    count: np.ndarray
    status: np.ndarray
    voxel: np.ndarray
    t0: np.ndarray
    t1: np.ndarray
    r0: np.ndarray
    r1: np.ndarray
    entry_face: np.ndarray
    exit_face: np.ndarray
    state_voxel: np.ndarray
    state_tri: np.ndarray
    state_t: np.ndarray
    state_r: np.ndarray
    n_queries: np.ndarray
    n_steps: np.ndarray
    extra: dict = field(default_factory=dict)

    @property
    def overflow(self):
        return (self.status & STATUS_OVERFLOW) != 0

    @property
    def x0(self):
        return self.origins[:, None, :] + self.t0[..., None] * self.directions[:, None, :]

    @property
    def x1(self):
        return self.origins[:, None, :] + self.t1[..., None] * self.directions[:, None, :]


def ray_list(segs, i):
    """Ray ``i`` of a (Ref)Segments as a dict of arrays of length ``count[i]``."""
    k = int(segs.count[i])
    out = {"voxel": np.asarray(segs.voxel[i, :k]), "t0": np.asarray(segs.t0[i, :k]),
           "t1": np.asarray(segs.t1[i, :k]), "r0": np.asarray(segs.r0[i, :k]),
           "r1": np.asarray(segs.r1[i, :k]), "entry_face": np.asarray(segs.entry_face[i, :k]),
           "exit_face": np.asarray(segs.exit_face[i, :k])}
    return out


def drop_short(seg: dict, min_length):
    """A per-ray segment dict without segments of ``t1 - t0 < min_length``."""
    keep = (np.asarray(seg["t1"]) - np.asarray(seg["t0"])) >= min_length
    return {k: np.asarray(v)[keep] for k, v in seg.items()}


# --------------------------------------------------------------------------- the walk

MAX_GROUPS = 12
MAX_INTERVALS = 6


def voxel_intervals(o, d, t, dt, e, C8):
    """The inside intervals of each ray's line through one voxel each, from its hits.

    ``t, dt (m,12)`` from :func:`hex_hits`, ``e (m,)`` the tolerance.  Hits are sorted by
    ``(t, triangle)`` and grouped: a hit within ``e`` of its group's first hit joins it (the
    same crossing found on several triangles at an edge or vertex).  The line is outside
    before the first group; after a group of only entering hits it is inside, after one of
    only leaving hits outside; after a *mixed* group (an edge or vertex where the zero-
    inclusive test reports both kinds: a grazing touch, or a crossing next to a crease) the
    state is read from the next group (only leaving: inside; only entering or none:
    outside), and when that one is mixed too, from the generalized winding number of the 12
    triangles at the midpoint between the two groups.

    Returns ``(n_int (m,), ts, te (m,6), gs, ge (m,6), gid (m,12))``: interval ``i`` runs
    from group ``gs`` (first-hit ``t`` ``ts``) to group ``ge`` (``te``; ``inf`` and
    ``ge = -1`` if never closed); ``gid`` is each triangle's group (−1: no hit)."""
    m = t.shape[0]
    rows = np.arange(m)
    G = MAX_GROUPS + 1
    order = np.argsort(t, axis=1, kind="stable")
    tsrt = np.take_along_axis(t, order, axis=1)
    gid = np.full((m, 12), -1, np.int64)
    gt0 = np.full((m, G), np.inf)
    gt1 = np.full((m, G), -np.inf)
    gent = np.zeros((m, G), bool)
    glea = np.zeros((m, G), bool)
    ng = np.zeros(m, np.int64)
    cur = np.full(m, -np.inf)
    for p in range(12):
        j = order[:, p]
        tp = tsrt[:, p]
        valid = np.isfinite(tp)
        new = valid & ~(tp - cur <= e)
        ng = ng + new
        cur = np.where(new, tp, cur)
        r = rows[valid]
        g = ng[valid] - 1
        jj = j[valid]
        gid[r, jj] = g
        nv = new[valid]
        gt0[r[nv], g[nv]] = tp[valid][nv]
        gt1[r, g] = tp[valid]
        gent[r, g] |= dt[r, jj] > 0
        glea[r, g] |= dt[r, jj] < 0
    exists = np.arange(G)[None, :] < ng[:, None]
    after = np.where(gent & ~glea, 1, np.where(glea & ~gent, 0, -1))
    after = np.where(exists, after, 0)
    nxt_e = np.zeros((m, G), bool)
    nxt_l = np.zeros((m, G), bool)
    nxt_x = np.zeros((m, G), bool)
    nxt_e[:, :-1] = exists[:, 1:] & gent[:, 1:] & ~glea[:, 1:]
    nxt_l[:, :-1] = exists[:, 1:] & glea[:, 1:] & ~gent[:, 1:]
    nxt_x[:, :-1] = exists[:, 1:]
    unk = after == -1
    after = np.where(unk & nxt_l, 1, after)
    after = np.where(unk & (nxt_e | ~nxt_x), 0, after)
    wr, wg = np.nonzero(after == -1)
    if wr.size:
        tm = 0.5 * (gt1[wr, wg] + gt0[wr, wg + 1])
        pts = o[wr] + tm[:, None] * d[wr]
        wn = _winding(pts, C8[wr][:, LOCAL_TRIS])
        after[wr, wg] = (wn > 0.5).astype(np.int64)
    prev = np.zeros((m, G), np.int64)
    prev[:, 1:] = after[:, :-1]
    st_r, st_g = np.nonzero((after == 1) & (prev == 0) & exists)
    en_r, en_g = np.nonzero((after == 0) & (prev == 1) & exists)
    n_int = np.bincount(st_r, minlength=m)
    n_end = np.bincount(en_r, minlength=m)
    ts = np.full((m, MAX_INTERVALS), np.inf)
    te = np.full((m, MAX_INTERVALS), np.inf)
    gs = np.full((m, MAX_INTERVALS), -1, np.int64)
    ge = np.full((m, MAX_INTERVALS), -1, np.int64)
    k_st = np.arange(st_r.size) - np.repeat(np.cumsum(n_int) - n_int, n_int)
    k_en = np.arange(en_r.size) - np.repeat(np.cumsum(n_end) - n_end, n_end)
    ts[st_r, k_st] = gt0[st_r, st_g]
    gs[st_r, k_st] = st_g
    te[en_r, k_en] = gt0[en_r, en_g]
    ge[en_r, k_en] = en_g
    return n_int, ts, te, gs, ge, gid


def _pick(gid, dt, g, want, prefer=None):
    """Per row, the smallest triangle id of group ``g`` whose hit has the wanted kind
    (``want`` +1 entering, −1 leaving), preferring ``prefer`` (bool (m,12)) among those,
    else any of the group; −1 if the group is empty."""
    cand = gid == g[:, None]
    good = cand & (np.sign(dt) == want)
    use = np.where(good.any(axis=1)[:, None], good, cand)
    if prefer is not None:
        pu = use & prefer
        use = np.where(pu.any(axis=1)[:, None], pu, use)
    return np.where(use.any(axis=1), np.argmax(use, axis=1), -1)


def _query(o, d, eps_c, c, tmax, pr, pv, C8, hits):
    """The first event after cursor ``c`` for rays whose candidate pairs are ``(pr, pv)``
    (local ray index, voxel): for each pair, the voxel's first closed inside interval ending
    at ``te >= c + e`` (never-closed intervals are not events); it starts at ``ts <= c - e`` → *inside* (key ``c``), else *entered*
    (key ``ts``, or ``c`` when ``ts < c + e``: contiguous with the cursor), if the key is
    ``<= tmax``.  Smallest ``(key, voxel)`` wins.  Returns per ray ``found, voxel, kind
    (1 entered / 2 inside), tri, key, uvw, det``."""
    n = c.shape[0]
    found = np.zeros(n, bool)
    vox = np.full(n, -1, np.int64)
    kind = np.zeros(n, np.int64)
    tri = np.full(n, -1, np.int64)
    key = np.full(n, np.inf)
    uvw = np.zeros((n, 3))
    det = np.ones(n)
    if pr.size == 0:
        return found, vox, kind, tri, key, uvw, det
    t, dt, U = hits
    e = eps_c[pr]
    cc = c[pr]
    n_int, ts, te, gs, ge, gid = voxel_intervals(o[pr], d[pr], t, dt, e, C8)
    # only intervals that close (ge >= 0): one that never closes has no exit (rounding of
    # a ray nearly in a face's plane), so the exit rule would take it for a touch and the
    # query would find it again at the same cursor, until the step guard
    okint = (te >= (cc + e)[:, None]) & (ge >= 0)
    has = okint.any(axis=1)
    k = np.argmax(okint, axis=1)
    rows = np.arange(pr.size)
    tsk = ts[rows, k]
    inside = has & (tsk <= cc - e)
    keyv = np.where(inside, cc, np.where(tsk < cc + SNAP * e, cc, tsk))
    enter = has & ~inside & (keyv <= tmax[pr])
    ok = inside | enter
    j_in = _pick(gid, dt, gs[rows, k], 1)
    sel = np.flatnonzero(ok)
    if sel.size == 0:
        return found, vox, kind, tri, key, uvw, det
    order = np.lexsort((pv[sel], keyv[sel], pr[sel]))
    s2 = sel[order]
    first = np.ones(s2.size, bool)
    first[1:] = pr[s2[1:]] != pr[s2[:-1]]
    w = s2[first]
    r = pr[w]
    found[r] = True
    vox[r] = pv[w]
    kind[r] = np.where(enter[w], 1, 2)
    tri[r] = np.where(enter[w], j_in[w], -1)
    key[r] = keyv[w]
    jj = np.maximum(j_in[w], 0)
    uvw[r] = U[w, jj]
    det[r] = dt[w, jj]
    return found, vox, kind, tri, key, uvw, det


def _exit(o, d, t, dt, t0, e, C8, nb_ok):
    """Exit of rays inside voxels since ``t0``: the voxel's first inside interval ending at
    ``te >= t0 + e`` must start at ``ts <= t0 + e``; its closing group's leaving hit (the
    smallest id whose neighbour is usable, else the smallest id) is the exit.  Returns
    ``(ok, j)``; not ok = the ray only touches the voxel or crosses it in less than ``e``."""
    n_int, ts, te, gs, ge, gid = voxel_intervals(o, d, t, dt, e, C8)
    okint = te >= (t0 + e)[:, None]
    has = okint.any(axis=1)
    k = np.argmax(okint, axis=1)
    rows = np.arange(t.shape[0])
    good = has & (ts[rows, k] <= t0 + SNAP * e) & (ge[rows, k] >= 0)
    j = _pick(gid, dt, ge[rows, k], -1, nb_ok)
    return good & (j >= 0), j


def traverse_reference(grid, origins, directions, tmin=0.0, tmax=np.inf, *,
                       max_segments=32, max_steps=None, eps_rel=EPS_REL, skip=None,
                       newton_iters=NEWTON_ITERS, resume=None) -> RefSegments:
    """Float64 twin of the traversal kernel on one pose (a ``DeformedGrid``).

    ``skip (N,) bool``: voxels treated as empty (default ``grid.inverted``).  ``resume``: a
    previous result for the same rays; rays with :data:`STATUS_OVERFLOW` continue from their
    resume state, the others return no segments."""
    o, d, tmn, tmx = check_rays(origins, directions, tmin, tmax)
    C, cids, nbr, occ, R, skip = _grid_arrays(grid, skip)
    n = o.shape[0]
    S = int(max_segments)
    if S < 1:
        raise ValueError(f"max_segments must be >= 1, got {max_segments}")
    G = default_max_steps(R) if max_steps is None else int(max_steps)
    setup = woop_setup(d)
    omax = np.abs(o).max(axis=1)

    def eps(t, rows):
        return eps_rel * (1.0 + omax[rows] + np.abs(t))

    nb_usable = np.where(nbr >= 0, ~skip[np.maximum(nbr, 0)], False)  # (N,6)
    # candidate pairs for the queries: boxes meeting the ray on [tmin - eps, tmax + eps]
    allr = np.arange(n)
    lo_t = tmn - eps(tmn, allr)
    hi_t = np.where(np.isfinite(tmx), tmx + eps(np.where(np.isfinite(tmx), tmx, 0.0), allr),
                    np.inf)
    C8all = C[cids]
    pr_all, pv_all = candidate_pairs(C8all.min(axis=1), C8all.max(axis=1), o, d, lo_t, hi_t,
                                     skip)
    starts = np.searchsorted(pr_all, np.arange(n + 1))
    # hits of every candidate pair (they do not depend on the cursor)
    hits_t = np.empty((pr_all.size, 12))
    hits_dt = np.empty((pr_all.size, 12))
    hits_U = np.empty((pr_all.size, 12, 3))
    for s0 in range(0, pr_all.size, 1 << 18):
        a = pr_all[s0:s0 + (1 << 18)]
        hits_t[s0:s0 + a.size], hits_dt[s0:s0 + a.size], hits_U[s0:s0 + a.size] = hex_hits(
            o[a], tuple(x[a] for x in setup), C8all[pv_all[s0:s0 + a.size]])

    voxel = np.full((n, S), -1, np.int64)
    T0 = np.full((n, S), np.nan)
    T1 = np.full((n, S), np.nan)
    R0 = np.full((n, S, 3), np.nan)
    R1 = np.full((n, S, 3), np.nan)
    EF = np.full((n, S), -1, np.int64)
    XF = np.full((n, S), -1, np.int64)
    count = np.zeros(n, np.int64)
    status = np.zeros(n, np.int64)
    nq = np.zeros(n, np.int64)
    ns = np.zeros(n, np.int64)
    st_v = np.full(n, -1, np.int64)
    st_tri = np.full(n, -1, np.int64)
    st_t = np.zeros(n)
    st_r = np.zeros((n, 3))

    # phase: 0 query at cur, 1 segment starting in cv at ct0 with entry ce and r0 cr
    phase = np.zeros(n, np.int64)
    cur = tmn.copy()
    cv = np.full(n, -1, np.int64)
    ce = np.full(n, -1, np.int64)
    ct0 = np.zeros(n)
    cr = np.zeros((n, 3))
    if resume is not None:
        rs = np.asarray(resume.status)
        go = (rs & STATUS_OVERFLOW) != 0
        phase[:] = 2
        phase[go] = 1
        cv[go] = np.asarray(resume.state_voxel)[go]
        ce[go] = np.asarray(resume.state_tri)[go]
        ct0[go] = np.asarray(resume.state_t)[go]
        cr[go] = np.asarray(resume.state_r)[go]
    while True:
        act = np.flatnonzero(phase < 2)
        if act.size == 0:
            break
        guard = act[ns[act] >= G]
        if guard.size:
            status[guard] |= STATUS_GUARD
            phase[guard] = 2
            act = act[ns[act] < G]
        ns[act] += 1
        q = act[phase[act] == 0]
        if q.size:
            nq[q] += 1
            # candidate pairs of these rays
            lens = starts[q + 1] - starts[q]
            idx = np.repeat(starts[q], lens) + (np.arange(lens.sum()) -
                                                np.repeat(np.cumsum(lens) - lens, lens))
            local = np.repeat(np.arange(q.size), lens)
            fnd, w, kind, tri, key, uvw, dt = _query(
                o[q], d[q], eps(cur[q], q), cur[q], tmx[q], local, pv_all[idx],
                C8all[pv_all[idx]], (hits_t[idx], hits_dt[idx], hits_U[idx]))
            none = q[~fnd]
            phase[none] = 2
            qf = q[fnd]
            wf, kf, trf, keyf = w[fnd], kind[fnd], tri[fnd], key[fnd]
            cv[qf] = wf
            ce[qf] = np.where(kf == 1, trf, -1)
            ct0[qf] = keyf
            ent = kf == 1
            if ent.any():
                cr[qf[ent]] = rest_on_face(occ[wf[ent]], trf[ent], uvw[fnd][ent], dt[fnd][ent], R)
            ins = ~ent
            if ins.any():
                qi = qf[ins]
                p = o[qi] + keyf[ins][:, None] * d[qi]
                cr[qi] = newton_rest(C[cids[wf[ins]]], p, occ[wf[ins]], R, newton_iters)
            phase[qf] = 1
        s = act[phase[act] == 1]
        # a segment that would start at or beyond tmax: the ray is done
        end = s[ct0[s] >= tmx[s]]
        phase[end] = 2
        s = s[ct0[s] < tmx[s]]
        if s.size == 0:
            continue
        v = cv[s]
        t, dt, U = hex_hits(o[s], tuple(a[s] for a in setup), C[cids[v]])
        e0 = eps(ct0[s], s)
        nb_ok = np.repeat(nb_usable[v], 2, axis=1)  # (m,12): triangle j -> face j//2
        ok, j = _exit(o[s], d[s], t, dt, ct0[s], e0, C[cids[v]], nb_ok)
        # no leaving hit beyond t0 + eps: the ray only touches this voxel (an edge or
        # vertex) or crosses it in less than eps; no segment, query from t0
        touch = s[~ok]
        cur[touch] = ct0[touch]
        phase[touch] = 0
        s, v, j, t, dt, U = s[ok], v[ok], j[ok], t[ok], dt[ok], U[ok]
        # capacity: a segment is due but there is no room
        full = s[count[s] >= S]
        if full.size:
            status[full] |= STATUS_OVERFLOW
            st_v[full], st_tri[full], st_t[full], st_r[full] = cv[full], ce[full], ct0[full], cr[full]
            phase[full] = 2
            room = count[s] < S
            s, v, j, t, dt, U = s[room], v[room], j[room], t[room], dt[room], U[room]
        if s.size == 0:
            continue
        rows = np.arange(s.size)
        tex = t[rows, j]
        k = count[s]
        voxel[s, k] = v
        T0[s, k] = ct0[s]
        R0[s, k] = cr[s]
        EF[s, k] = ce[s]
        count[s] += 1
        clip = tex > tmx[s]
        if clip.any():
            sc = s[clip]
            kc = k[clip]
            T1[sc, kc] = tmx[sc]
            XF[sc, kc] = -1
            p = o[sc] + tmx[sc][:, None] * d[sc]
            R1[sc, kc] = newton_rest(C[cids[v[clip]]], p, occ[v[clip]], R, newton_iters)
            phase[sc] = 2
        go = ~clip
        sg, kg, vg, jg = s[go], k[go], v[go], j[go]
        t1 = np.maximum(tex[go], ct0[sg])
        r1 = rest_on_face(occ[vg], jg, U[rows[go], jg], dt[rows[go], jg], R)
        T1[sg, kg] = t1
        R1[sg, kg] = r1
        XF[sg, kg] = jg
        f = jg // 2
        nb = nbr[vg, f]
        step = (nb >= 0) & nb_usable[vg, f]
        a = sg[step]
        cv[a] = nb[step]
        ce[a] = TWIN_TRI[jg[step]]
        ct0[a] = t1[step]
        cr[a] = r1[step]
        b = sg[~step]
        cur[b] = t1[~step]
        phase[b] = 0
    return RefSegments(origins=o, directions=d, count=count, status=status, voxel=voxel,
                       t0=T0, t1=T1, r0=R0, r1=R1, entry_face=EF, exit_face=XF,
                       state_voxel=st_v, state_tri=st_tri, state_t=st_t, state_r=st_r,
                       n_queries=nq, n_steps=ns)


# --------------------------------------------------------------------------- brute force

def _winding(points, tris):
    """Generalized winding numbers (Van Oosterom–Strackee) of ``tris (m,12,3,3)`` at
    ``points (m,3)``, one closed triangle set per point."""
    a = tris[:, :, 0, :] - points[:, None, :]
    b = tris[:, :, 1, :] - points[:, None, :]
    c = tris[:, :, 2, :] - points[:, None, :]
    la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
    num = np.einsum("kmi,kmi->km", a, np.cross(b, c))
    den = (la * lb * lc + np.einsum("kmi,kmi->km", a, b) * lc
           + np.einsum("kmi,kmi->km", b, c) * la + np.einsum("kmi,kmi->km", c, a) * lb)
    return (2.0 * np.arctan2(num, den)).sum(axis=1) / (4.0 * np.pi)


def brute_force_batch(grid, origins, directions, tmin=0.0, tmax=np.inf, *, min_length=1e-12,
                      t_merge=1e-12, skip=None, chunk=1 << 17, flat=False):
    """Vectorized :func:`nif_cl.reference.hexahedron.brute_force_segments` for many rays.

    The same rules, per (ray, voxel) pair whose box meets the ray: the voxel's hits in
    ``[tmin, tmax]`` sorted by ``(t, triangle)``; hits within ``t_merge (1 + |t|)`` of the
    current breakpoint merged into it (``tmin`` and a finite ``tmax`` are breakpoints);
    each interval between breakpoints inside or outside by the generalized winding number of
    the 12 triangles at its midpoint; runs of inside intervals become segments; the entry
    (exit) triangle is the smallest id among the entering (leaving) hits of the opening
    (closing) breakpoint, else the group's smallest id, else −1 with ``t = tmin`` (``tmax``);
    segments with ``t1 - t0 <= min_length`` dropped; sorted by ``(t0, t1, voxel)``.  Rest
    points on face triangles by the barycentric map; at ``tmin``/``tmax`` by
    :func:`newton_rest` with 50 iterations (float64 round-off) instead of
    ``grid.rest_point``.  Skipped voxels (default ``grid.inverted``) are ignored, like
    ``inverted="skip"``.

    Returns a list of per-ray dicts with ``voxel, t0, t1, entry_face, exit_face, r0, r1``,
    or with ``flat=True`` one dict of those arrays for all segments (sorted by ray) plus
    ``ray`` and ``offsets (n+1,)``.
    """
    o, d, tmn, tmx = check_rays(origins, directions, tmin, tmax)
    C, cids, nbr, occ, R, skip = _grid_arrays(grid, skip)
    n = o.shape[0]
    C8all = C[cids]
    pr, pv = candidate_pairs(C8all.min(axis=1), C8all.max(axis=1), o, d, tmn, tmx, skip)
    setup = woop_setup(d)
    recs = []
    for s in range(0, pr.size, chunk):
        a, v = pr[s:s + chunk], pv[s:s + chunk]
        recs.append(_bf_chunk(a, v, o, d, tmn, tmx, setup, C, cids, occ, R, t_merge))
    cat = [np.concatenate([r[k] for r in recs]) if recs else None for k in range(7)]
    if recs:
        rr, vv, t0, t1, ee, xx, r01 = cat
    else:
        rr = vv = ee = xx = np.zeros(0, np.int64)
        t0 = t1 = np.zeros(0)
        r01 = np.zeros((0, 2, 3))
    keep = (t1 - t0) > min_length
    rr, vv, t0, t1, ee, xx, r01 = (x[keep] for x in (rr, vv, t0, t1, ee, xx, r01))
    order = np.lexsort((vv, t1, t0, rr))
    rr, vv, t0, t1, ee, xx, r01 = (x[order] for x in (rr, vv, t0, t1, ee, xx, r01))
    bounds = np.searchsorted(rr, np.arange(n + 1))
    if flat:
        return {"ray": rr, "voxel": vv, "t0": t0, "t1": t1, "entry_face": ee, "exit_face": xx,
                "r0": r01[:, 0], "r1": r01[:, 1], "offsets": bounds}
    out = []
    for i in range(n):
        s, e = bounds[i], bounds[i + 1]
        out.append({"voxel": vv[s:e], "t0": t0[s:e], "t1": t1[s:e], "entry_face": ee[s:e],
                    "exit_face": xx[s:e], "r0": r01[s:e, 0], "r1": r01[s:e, 1]})
    return out


def _bf_chunk(a, v, o, d, tmn, tmx, setup, C, cids, occ, R, t_merge):
    m = a.size
    rows = np.arange(m)
    C8 = C[cids[v]]
    t, dt, U = hex_hits(o[a], tuple(x[a] for x in setup), C8)
    hit = np.isfinite(t) & (t >= tmn[a][:, None]) & (t <= tmx[a][:, None])
    tt = np.where(hit, t, np.inf)
    order = np.argsort(tt, axis=1, kind="stable")  # by (t, triangle id)
    NB = 14
    bp = np.full((m, NB), np.inf)
    bp[:, 0] = tmn[a]
    nbp = np.ones(m, np.int64)
    gid = np.full((m, 12), -1, np.int64)
    cur = tmn[a].copy()
    for pos in range(12):
        j = order[:, pos]
        h = hit[rows, j]
        tj = tt[rows, j]
        same = h & (tj - cur <= t_merge * (1.0 + np.abs(cur)))
        new = h & ~same
        bp[rows[new], nbp[new]] = tj[new]
        cur = np.where(new, tj, cur)
        nbp = nbp + new
        gid[rows[h], j[h]] = nbp[h] - 1
    fin = np.isfinite(tmx[a]) & (tmx[a] - cur > t_merge * (1.0 + np.abs(cur)))
    bp[rows[fin], nbp[fin]] = tmx[a][fin]
    nbp = nbp + fin
    # intervals g in [0, nbp-2]
    ng = np.maximum(nbp - 1, 0)
    ip = np.repeat(rows, ng)
    ig = np.arange(ng.sum()) - np.repeat(np.cumsum(ng) - ng, ng)
    mids = 0.5 * (bp[ip, ig] + bp[ip, ig + 1])
    inside = np.zeros((m, NB), bool)
    if ip.size:
        pts = o[a[ip]] + mids[:, None] * d[a[ip]]
        tris = C8[ip][:, LOCAL_TRIS]  # (k,12,3,3)
        wn = np.empty(ip.size)
        for s in range(0, ip.size, 1 << 16):
            wn[s:s + (1 << 16)] = _winding(pts[s:s + (1 << 16)], tris[s:s + (1 << 16)])
        inside[ip, ig] = wn > 0.5
    prev = np.zeros((m, NB), bool)
    prev[:, 1:] = inside[:, :-1]
    nxt = np.zeros((m, NB), bool)
    nxt[:, :-1] = inside[:, 1:]
    sp, sg = np.nonzero(inside & ~prev)   # run starts (breakpoint sg)
    ep, eg = np.nonzero(inside & ~nxt)    # run ends (breakpoint eg + 1)
    # starts and ends pair up in row-major order
    eg = eg + 1

    def pick(p, g, want_entry):
        cand = gid[p] == g[:, None]
        good = cand & ((dt[p] > 0) == want_entry)
        use = np.where(good.any(axis=1)[:, None], good, cand)
        k = np.argmax(use, axis=1)
        return np.where(use.any(axis=1), k, -1)

    ke = pick(sp, sg, True)
    kx = pick(ep, eg, False)
    t0 = np.where(ke >= 0, t[sp, np.maximum(ke, 0)], bp[sp, sg])
    t1 = np.where(kx >= 0, t[ep, np.maximum(kx, 0)], bp[ep, eg])
    r01 = np.empty((sp.size, 2, 3))
    for side, p, k, tv in ((0, sp, ke, t0), (1, ep, kx, t1)):
        on = k >= 0
        if on.any():
            kk = k[on]
            pp = p[on]
            r01[on, side] = rest_on_face(occ[v[pp]], kk, U[pp, kk], dt[pp, kk], R)
        if (~on).any():
            pp = p[~on]
            x = o[a[pp]] + tv[~on][:, None] * d[a[pp]]
            r01[~on, side] = newton_rest(C8[pp], x, occ[v[pp]], R, 50)
    return a[sp], v[sp], t0, t1, ke, kx, r01
