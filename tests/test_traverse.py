"""Exit-face traversal of deformed voxels (cl/traverse.cl) against the brute force and its
float64 twin, on PoCL.

Sizes (the whole file takes about three minutes on the 2-core development machine): the
brute-force comparison runs 100 000 rays for each of identity, twist, bend and skinning at
R = 8, 16 and 32; the 1 M edge/vertex rays of the watertightness check at scale are in
bench/bench_traversal.py.  The brute force used for the big sets is the vectorized
``reference.traverse.brute_force_batch``; it is checked here against the per-ray original
``reference.hexahedron.brute_force_segments`` on a subset of every configuration.
"""
import numpy as np
import pytest
import trimesh

from nif_cl.geometry import deform
from nif_cl.geometry.grid import DeformedGrid, InvertedVoxelsError
from nif_cl.geometry.mesh import load_mesh
from nif_cl.reference import hexahedron as hx
from nif_cl.reference import traverse as rt
from nif_cl.rt.traverse import Traverser
from nif_cl.geometry.voxelize import voxelize

# A segment shorter than this (ray units; the deformed object spans about 1) may be missing
# on one side: the kernel drops crossings shorter than its tolerance eps = 1e-5 (1 + |o| +
# |t|) <= 6e-5 here (corner clips, grazing touches), and float32 vs float64 may disagree
# on a crossing that thin.  2e-4 is 0.6 % of a voxel at R = 32.
SHORT = 2e-4
# t0/t1: float32 ray parameters are good to ~1e-6; a dropped sub-eps segment shifts the
# neighbour's end by up to eps (6e-5).  1e-4 covers both with margin.
T_TOL = 1e-4
# rest points: float32 barycentric/Newton maps are good to ~1e-6 (rest-cube units); next to
# a dropped sub-eps segment the kernel's point is the neighbour face's, off by the dropped
# length times |dr/dx| (at most ~2 for these poses).  2e-4 = 0.6 % of a voxel at R = 32.
R_TOL = 2e-4

POSES = {
    "identity": (deform.Identity(), np.zeros(0)),
    "twist": (deform.Twist(), np.array([2.0])),
    "bend": (deform.Bend(), np.array([1.4])),
    "skinning": (deform.LinearBlendSkinning(), np.array([0.3, 0.6, -0.7])),
}


@pytest.fixture(scope="module")
def sphere():
    return load_mesh(trimesh.creation.icosphere(subdivisions=2))


@pytest.fixture(scope="module")
def voxel_grids(sphere):
    return {R: voxelize(sphere.normalized(R)[0], R) for R in (8, 16, 32)}


# --------------------------------------------------------------------------- rays

def make_rays(grid, n, rng):
    """A mix of ray kinds for a deformed grid: outside-in aimed into the bounds, starting
    inside occupied voxels (some with a finite tmax inside the grid: shadow rays),
    axis-parallel, and aimed exactly at deformed grid corners / points on voxel edges.
    Returns (o, d, tmin, tmax, kind)."""
    lo, hi = grid.lowers.min(axis=0), grid.uppers.max(axis=0)
    c = 0.5 * (lo + hi)
    rad = 0.5 * np.linalg.norm(hi - lo)
    k = n // 4
    kinds = [0, 1, 2, 3]
    # outside in
    o1 = rng.normal(size=(k, 3))
    o1 = c + 1.3 * rad * o1 / np.linalg.norm(o1, axis=1, keepdims=True)
    d1 = c + rng.uniform(-0.5, 0.5, (k, 3)) * (hi - lo) - o1
    # inside an occupied voxel (trilinear point well inside), random direction, half of
    # them stopping at a random tmax
    v = rng.integers(0, grid.n_occupied, k)
    o2 = grid.point(v, rng.uniform(0.15, 0.85, (k, 3)))
    d2 = rng.normal(size=(k, 3))
    tmax2 = np.where(rng.uniform(size=k) < 0.5, rng.uniform(0.0, 0.5, k), np.inf)
    # axis-parallel from outside
    ax = rng.integers(0, 3, k)
    sg = rng.choice([-1.0, 1.0], k)
    d3 = np.zeros((k, 3))
    d3[np.arange(k), ax] = sg
    o3 = c + rng.uniform(-0.5, 0.5, (k, 3)) * (hi - lo) - 1.5 * rad * d3
    # exactly at a deformed corner or a point on a voxel edge (the tessellation's edges
    # are the straight corner-to-corner segments)
    m = n - 3 * k
    v = rng.integers(0, grid.n_occupied, m)
    uvw = rng.integers(0, 2, (m, 3)).astype(np.float64)
    e = rng.integers(0, 3, m)
    along = rng.uniform(size=m) < 0.5
    uvw[np.arange(m), e] = np.where(along, rng.uniform(0, 1, m), uvw[np.arange(m), e])
    p = _edge_point(grid.corners[grid.corner_ids[v]], uvw)
    d4 = rng.normal(size=(m, 3))
    d4 /= np.linalg.norm(d4, axis=1, keepdims=True)
    o4 = p - 1.5 * rad * d4
    o = np.concatenate([o1, o2, o3, o4])
    d = np.concatenate([d1, d2, d3, d4])
    tmin = np.zeros(n)
    tmax = np.concatenate([np.full(k, np.inf), tmax2, np.full(k, np.inf), np.full(m, np.inf)])
    kind = np.repeat(np.array(kinds), [k, k, k, m])
    return o, d, tmin, tmax, kind


def _corner_index(b):
    return b[..., 0] + 2 * b[..., 1] + 4 * b[..., 2]


def _edge_point(C8, uvw):
    """Point at local uvw with at most one fractional coordinate: on a voxel edge (or a
    corner), i.e. linear between two corners, exactly the tessellated edge."""
    m = C8.shape[0]
    frac = (uvw > 0) & (uvw < 1)
    lo = np.where(frac, 0, uvw).astype(int)
    hi = np.where(frac, 1, uvw).astype(int)
    s = np.where(frac, uvw, 0).sum(axis=1)
    rows = np.arange(m)
    A = C8[rows, _corner_index(lo)]
    B = C8[rows, _corner_index(hi)]
    return A + s[:, None] * (B - A)


# --------------------------------------------------------------------------- comparison

def _normalize(seg, short):
    """Drop segments shorter than ``short`` and merge consecutive segments of one voxel with
    a gap shorter than ``short`` between them (an excursion out of a non-convex voxel and
    back, shorter than the kernel's tolerance: the kernel reports one segment).  For each
    kept segment also: the summed length of the dropped segments right before / after it,
    and whether it starts exactly where the previous segment (before dropping) ended."""
    t0, t1 = np.asarray(seg["t0"], float), np.asarray(seg["t1"], float)
    m = t0.size
    cont = np.zeros(m, bool)
    cont[1:] = t0[1:] == t1[:-1]
    keep = (t1 - t0) >= short
    before = np.zeros(m)
    after = np.zeros(m)
    acc = 0.0
    for i in range(m):
        if keep[i]:
            before[i], acc = acc, 0.0
        else:
            acc += t1[i] - t0[i]
    acc = 0.0
    for i in range(m - 1, -1, -1):
        if keep[i]:
            after[i], acc = acc, 0.0
        else:
            acc += t1[i] - t0[i]
    idx = np.flatnonzero(keep)
    out = {k: [] for k in ("voxel", "t0", "t1", "r0", "r1", "before", "after", "cont")}
    for i in idx:
        if out["voxel"] and out["voxel"][-1] == seg["voxel"][i] and t0[i] - out["t1"][-1] < short:
            out["t1"][-1] = t1[i]
            out["r1"][-1] = np.asarray(seg["r1"][i], float)
            out["after"][-1] = after[i]
            continue
        out["voxel"].append(int(seg["voxel"][i]))
        out["t0"].append(t0[i])
        out["t1"].append(t1[i])
        out["r0"].append(np.asarray(seg["r0"][i], float))
        out["r1"].append(np.asarray(seg["r1"][i], float))
        out["before"].append(before[i])
        out["after"].append(after[i])
        out["cont"].append(bool(cont[i]))
    return out


def match(a, b, short=SHORT, t_tol=T_TOL, r_tol=R_TOL, snap=0.0):
    """Do two per-ray segment lists (``a`` the kernel's) agree?  Both are normalized by
    :func:`_normalize`; the rest must match one to one in order (voxel equal, t0/t1 within
    ``t_tol`` plus the length of the dropped segments next to that end on either side, r0/r1
    within ``r_tol`` plus twice that: the kernel merges sub-tolerance crossings, e.g. a chain
    of corner clips at a vertex, into their neighbours), except that a segment shorter than
    ``2 short`` may be unmatched (a crossing right at the drop threshold).  A kernel segment
    that starts exactly where its predecessor ends may start up to ``snap`` early: the
    kernel closes gaps shorter than 8 eps (reference.traverse.SNAP).  Returns None or a
    reason."""
    a = _normalize(a, short)
    b = _normalize(b, short)
    i = j = 0
    na, nb = len(a["voxel"]), len(b["voxel"])
    while i < na or j < nb:
        if i < na and j < nb and a["voxel"][i] == b["voxel"][j]:
            e0 = a["before"][i] + b["before"][j]
            e1 = a["after"][i] + b["after"][j]
            d0 = b["t0"][j] - a["t0"][i]
            ok0 = abs(d0) <= t_tol + e0 or (a["cont"][i] and 0 <= d0 <= snap + t_tol + e0)
            if ok0 and abs(a["t1"][i] - b["t1"][j]) <= t_tol + e1:
                if np.abs(a["r0"][i] - b["r0"][j]).max() > r_tol + 2 * e0 or \
                        np.abs(a["r1"][i] - b["r1"][j]).max() > r_tol + 2 * e1:
                    return (f"segment {i}/{j} voxel {a['voxel'][i]}: rest points differ "
                            f"{a['r0'][i]} {b['r0'][j]} / {a['r1'][i]} {b['r1'][j]}")
                i += 1
                j += 1
                continue
        if i < na and a["t1"][i] - a["t0"][i] < 2 * short:
            i += 1
        elif j < nb and b["t1"][j] - b["t0"][j] < 2 * short:
            j += 1
        else:
            return (f"sequences differ at {i}/{j}: {a['voxel'][i:i + 3]} t0 {a['t0'][i:i + 3]} "
                    f"vs {b['voxel'][j:j + 3]} t0 {b['t0'][j:j + 3]}")
    return None


def _flat_kernel(seg):
    valid = np.arange(seg.max_segments)[None, :] < seg.count[:, None]
    ray = np.nonzero(valid)[0]
    return {"ray": ray, "voxel": seg.voxel[valid], "t0": seg.t0[valid].astype(float),
            "t1": seg.t1[valid].astype(float), "r0": seg.r0[valid].astype(float),
            "r1": seg.r1[valid].astype(float),
            "offsets": np.concatenate([[0], np.cumsum(seg.count)])}


def _fast_ok(k, b, n):
    """Rays whose segments agree without any of match()'s allowances: after dropping
    segments shorter than SHORT from both, the same number, voxels, t within T_TOL, rest
    points within R_TOL."""
    def keep(f):
        m = (f["t1"] - f["t0"]) >= SHORT
        return {key: f[key][m] for key in ("ray", "voxel", "t0", "t1", "r0", "r1")}
    k, b = keep(k), keep(b)
    ck = np.bincount(k["ray"], minlength=n)
    cb = np.bincount(b["ray"], minlength=n)
    ok = ck == cb
    if k["ray"].size == b["ray"].size and np.array_equal(k["ray"], b["ray"]):
        good = ((k["voxel"] == b["voxel"]) & (np.abs(k["t0"] - b["t0"]) <= T_TOL)
                & (np.abs(k["t1"] - b["t1"]) <= T_TOL)
                & (np.abs(k["r0"] - b["r0"]).max(axis=1) <= R_TOL)
                & (np.abs(k["r1"] - b["r1"]).max(axis=1) <= R_TOL))
        ok &= np.bincount(k["ray"], weights=~good, minlength=n) == 0
    else:
        # counts differ somewhere: compare ray by ray only where the counts agree
        okr = np.flatnonzero(ok)
        sk = np.searchsorted(k["ray"], okr)
        sb = np.searchsorted(b["ray"], okr)
        for r, a0, b0 in zip(okr, sk, sb):
            c = ck[r]
            sl_a, sl_b = slice(a0, a0 + c), slice(b0, b0 + c)
            if not (np.array_equal(k["voxel"][sl_a], b["voxel"][sl_b])
                    and np.abs(k["t0"][sl_a] - b["t0"][sl_b]).max(initial=0) <= T_TOL
                    and np.abs(k["t1"][sl_a] - b["t1"][sl_b]).max(initial=0) <= T_TOL
                    and np.abs(k["r0"][sl_a] - b["r0"][sl_b]).max(initial=0) <= R_TOL
                    and np.abs(k["r1"][sl_a] - b["r1"][sl_b]).max(initial=0) <= R_TOL):
                ok[r] = False
    return ok


def compare_to(seg, ref, kinds=None):
    """Rays whose kernel segments do not match the reference (a flat brute_force_batch
    result): a vectorized exact check first, :func:`match` for the rest."""
    n = seg.n
    ok = _fast_ok(_flat_kernel(seg), ref, n)
    bad = []
    omax = np.abs(seg.origins).max(axis=1)
    off = ref["offsets"]
    for i in np.flatnonzero(~ok):
        r = seg.ray(i)
        b = {key: ref[key][off[i]:off[i + 1]] for key in ("voxel", "t0", "t1", "r0", "r1")}
        tend = np.abs(r["t1"]).max() if r["t1"].size else 0.0
        snap = rt.SNAP * rt.EPS_REL * (1.0 + omax[i] + tend)
        why = match(r, b, snap=snap)
        if why is not None:
            bad.append((int(i), None if kinds is None else int(kinds[i]), why))
    return bad


def sym_diff(a, b):
    """Measure (ray units) of the symmetric difference of two segment lists seen as sets of
    (voxel, t) points."""
    total = 0.0
    for v in set(np.asarray(a["voxel"]).tolist()) | set(np.asarray(b["voxel"]).tolist()):
        ev = []
        for seg, sgn in ((a, 1), (b, 2)):
            m = np.asarray(seg["voxel"]) == v
            for t0, t1 in zip(np.asarray(seg["t0"], float)[m], np.asarray(seg["t1"], float)[m]):
                ev += [(t0, sgn, 1), (t1, sgn, -1)]
        ev.sort()
        cnt = {1: 0, 2: 0}
        last = None
        for t, who, step in ev:
            if last is not None and (cnt[1] > 0) != (cnt[2] > 0):
                total += t - last
            cnt[who] += step
            last = t
    return total


def traverser_for(vox, grid, S=64, **kw):
    tr = Traverser(vox, max_segments=S, allow_inverted=grid.allow_inverted, **kw)
    tr.set_grids([grid])
    return tr


# --------------------------------------------------------------------------- brute force

@pytest.mark.parametrize("R,n", [(8, 100_000), (16, 100_000), (32, 100_000)])
@pytest.mark.parametrize("pose", list(POSES))
def test_traversal_equals_brute_force(voxel_grids, R, n, pose):
    vox = voxel_grids[R]
    fam, th = POSES[pose]
    grid = DeformedGrid(vox, fam, th)
    rng = np.random.default_rng(1000 * R + list(POSES).index(pose))
    o, d, tmin, tmax, kind = make_rays(grid, n, rng)
    tr = traverser_for(vox, grid, S=64)
    seg = tr.traverse(o, d, tmin, tmax)
    assert not seg.overflow.any() and not seg.guard_hit.any()
    # the brute force sees exactly the rays the device traced (float32 origin/direction)
    O, D = seg.origins.astype(np.float64), seg.directions.astype(np.float64)
    T0, T1 = seg.tmin.astype(np.float64), seg.tmax.astype(np.float64)
    ref = rt.brute_force_batch(grid, O, D, T0, T1, flat=True)
    bad = compare_to(seg, ref, kind)
    # Outside-in, inside-start and axis-parallel rays: all match.  Rays aimed exactly at a
    # grid vertex or edge are degenerate on purpose; where such a ray is also within float32
    # rounding of a face's plane there (a face seen edge-on at that vertex) float32 and
    # float64 resolve a different crossing: a boundary t shifted by ~1e-7/sin(angle), or a
    # sliver crossing of one voxel present on one side only.  Allow 1 in 1000 of those, each
    # differing by less than 1e-2 in ray units (measure of the symmetric difference of the
    # (voxel, t) sets; 0.3 voxel at R = 32; 5e-4 to 9e-3 are seen, from a boundary, or the
    # end of a real gap in a folded grid, sliding along a face seen nearly edge-on): a lost
    # or extra run of voxels would differ by a voxel or more.  Gaps inside runs of occupied
    # voxels are tested separately (test_watertight_at_edges_and_vertices).
    strict = [b for b in bad if b[1] != 3]
    assert not strict, f"{len(strict)} of {n} rays differ from the brute force: {strict[:3]}"
    n_edge = int((kind == 3).sum())
    assert len(bad) <= 1e-3 * n_edge, f"{len(bad)} of {n_edge} edge/vertex rays differ: {bad[:3]}"
    off = ref["offsets"]
    for i, _, why in bad:
        b = {key: ref[key][off[i]:off[i + 1]] for key in ("voxel", "t0", "t1")}
        assert sym_diff(seg.ray(i), b) < 1e-2, (i, why)
    # every kind of ray actually crossed voxels
    for kk in range(4):
        assert seg.count[kind == kk].sum() > 0
    # the vectorized brute force is the per-ray original (its rules, on a subset)
    sub = rng.choice(n, 60, replace=False)
    off = ref["offsets"]
    for i in sub:
        orig = hx.brute_force_segments(grid, O[i], D[i], T0[i], T1[i])
        b = {key: ref[key][off[i]:off[i + 1]] for key in ("voxel", "t0", "t1", "r0", "r1")}
        assert np.array_equal(orig.voxel, b["voxel"]), (i, orig.voxel, b["voxel"])
        # identical float64 arithmetic for t; rest points at tmin/tmax come from Newton
        # (50 steps) here and grid.rest_point (tol 1e-12) there: 1e-9
        np.testing.assert_allclose(orig.t0, b["t0"], atol=1e-12, rtol=0)
        np.testing.assert_allclose(orig.t1, b["t1"], atol=1e-12, rtol=0)
        np.testing.assert_allclose(orig.r0, b["r0"], atol=1e-9, rtol=0)
        np.testing.assert_allclose(orig.r1, b["r1"], atol=1e-9, rtol=0)


# --------------------------------------------------------------------------- twin

@pytest.mark.parametrize("pose", ["twist", "skinning"])
def test_kernel_equals_float64_twin(voxel_grids, pose):
    """Same algorithm, float32 vs float64: the same segments (nothing dropped) on rays
    that are not aimed at edges, the same counters."""
    vox = voxel_grids[16]
    fam, th = POSES[pose]
    grid = DeformedGrid(vox, fam, th)
    rng = np.random.default_rng(7 + len(pose))
    o, d, tmin, tmax, kind = make_rays(grid, 8000, rng)
    keep = kind != 3
    o, d, tmin, tmax = o[keep], d[keep], tmin[keep], tmax[keep]
    tr = traverser_for(vox, grid, S=64)
    seg = tr.traverse(o, d, tmin, tmax)
    ref = rt.traverse_reference(grid, seg.origins.astype(np.float64),
                                seg.directions.astype(np.float64), seg.tmin.astype(np.float64),
                                seg.tmax.astype(np.float64), max_segments=64)
    same_count = seg.count == ref.count
    # float32 and float64 may decide a crossing within ~1e-6 of an edge differently; none
    # of these seeded random rays does (a handful in 1e4 would be tolerable, none is seen)
    assert same_count.mean() == 1.0, np.flatnonzero(~same_count)[:5]
    assert np.array_equal(seg.n_queries, ref.n_queries)
    assert np.array_equal(seg.n_steps, ref.n_steps)
    S = seg.voxel.shape[1]
    valid = np.arange(S)[None, :] < seg.count[:, None]
    assert np.array_equal(seg.voxel[valid], ref.voxel[valid])
    assert np.array_equal(seg.entry_face[valid], ref.entry_face[valid])
    assert np.array_equal(seg.exit_face[valid], ref.exit_face[valid])
    # float32 t: |t| <= 3, ulp 2.4e-7, a few roundings in the shear and t = T/det: 2e-6;
    # at grazing incidence the error grows as 1/cos(angle to the face normal), so a few
    # segments in 1e4 exceed it: 99.9 % within 2e-6, all within 1e-4 (1/300 of a voxel)
    for a, b in ((seg.t0, ref.t0), (seg.t1, ref.t1)):
        err = np.abs(a[valid] - b[valid])
        assert np.quantile(err, 0.999) <= 2e-6 and err.max() <= 1e-4, err.max()
    # rest points: float32 barycentrics times the voxel size, Newton (8 steps) in float32
    # for inside starts and tmax ends: 1e-5 (3e-4 of a voxel at R = 16); grazing as above
    for a, b in ((seg.r0, ref.r0), (seg.r1, ref.r1)):
        err = np.abs(a[valid] - b[valid]).max(axis=1)
        assert np.quantile(err, 0.999) <= 1e-5 and err.max() <= 1e-4, err.max()
    # x0, x1 are o + t d
    np.testing.assert_allclose(seg.x0[valid], (seg.origins[:, None] + seg.t0[..., None] *
                                               seg.directions[:, None])[valid], rtol=0, atol=0)


# --------------------------------------------------------------------------- watertightness

def interior_targets(vox, grid, n, rng):
    """Points exactly on deformed grid corners, on voxel edges and on face diagonals whose
    incident voxels are all occupied, so a ray through one is inside occupied voxels for a
    neighbourhood of it.  Returns (points, the smallest incident voxel size)."""
    R = vox.resolution
    occ = vox.occupancy
    pad = np.zeros((R + 2,) * 3, bool)
    pad[1:-1, 1:-1, 1:-1] = occ
    # corner (i,j,k) has the 8 voxels (i-1..i, j-1..j, k-1..k): all occupied
    full = np.ones((R + 1,) * 3, bool)
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                full &= pad[dx:dx + R + 1, dy:dy + R + 1, dz:dz + R + 1]
    cid = np.flatnonzero(full.ravel())
    assert cid.size > 50, "the solid test grid has too few interior corners"
    R1 = R + 1
    X = grid.corners
    pts = []
    m = n // 3
    # corners
    pts.append(X[rng.choice(cid, m)])
    # points on edges from an interior corner toward a neighbour interior corner
    a = rng.choice(cid, 4 * m)
    ax = rng.integers(0, 3, a.size)
    step = np.array([R1 * R1, R1, 1])[ax]
    b = a + step
    ok = np.isin(b, cid) & (b < R1 ** 3)
    a, b = a[ok][:m], b[ok][:m]
    s = rng.uniform(0, 1, a.size)
    pts.append(X[a] + s[:, None] * (X[b] - X[a]))
    # face diagonals: from corner a to a + two axis steps (the split diagonal of the face)
    a = rng.choice(cid, 4 * m)
    ax = rng.integers(0, 3, a.size)
    st = np.array([R1 * R1 + R1, R1 * R1 + 1, R1 + 1])[ax]
    b = a + st
    ok = np.isin(b, cid) & (b < R1 ** 3)
    a, b = a[ok][:n - 2 * m], b[ok][:n - 2 * m]
    s = rng.uniform(0, 1, a.size)
    pts.append(X[a] + s[:, None] * (X[b] - X[a]))
    return np.concatenate(pts)


def count_gaps(seg, t_target, delta):
    """Rays whose segments do not cover [t - delta, t + delta] around their target with one
    run of segments that follow each other exactly (t1_i == t0_{i+1})."""
    gaps = 0
    for i in range(seg.n):
        r = seg.ray(i)
        t0, t1 = r["t0"], r["t1"]
        if t0.size == 0:
            gaps += 1
            continue
        brk = np.flatnonzero(t1[:-1] != t0[1:])
        starts = np.concatenate([[0], brk + 1])
        ends = np.concatenate([brk, [t0.size - 1]])
        covered = ((t0[starts] <= t_target[i] - delta) & (t1[ends] >= t_target[i] + delta)).any()
        gaps += not covered
    return gaps


@pytest.mark.parametrize("pose", ["twist", "skinning", "identity"])
def test_watertight_at_edges_and_vertices(sphere, pose):
    R = 16
    vox = voxelize(sphere.normalized(R)[0], R, solid=True)
    fam, th = POSES[pose]
    grid = DeformedGrid(vox, fam, th)
    rng = np.random.default_rng(99 + len(pose))
    p = interior_targets(vox, grid, 20_000, rng)
    d = rng.normal(size=p.shape)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = p - 2.0 * d
    tr = traverser_for(vox, grid, S=128)
    seg = tr.traverse(o, d)
    assert not seg.overflow.any() and not seg.guard_hit.any()
    # the incident voxels hold a ball around the target of radius >= ~0.3 h for these
    # poses; 0.05 h is well inside it and far above the tolerance eps (6e-5)
    gaps = count_gaps(seg, np.full(seg.n, 2.0), 0.05 / R)
    assert gaps == 0, f"{gaps} of {seg.n} edge/vertex rays report a gap"


# --------------------------------------------------------------------------- folds

def test_folded_grid_leave_and_reenter(sphere):
    """A 270° bend folds the inner side (inverted voxels, skipped on both sides); rays
    through the arc leave it and enter it again: every occupied voxel they cross is found."""
    R = 16
    vox = voxelize(sphere.normalized(R)[0], R)
    grid = DeformedGrid(vox, deform.Bend(), [1.5 * np.pi], allow_inverted=True)
    assert grid.inverted.any()
    rng = np.random.default_rng(5)
    o, d, tmin, tmax, kind = make_rays(grid, 20_000, rng)
    tr = Traverser(vox, max_segments=96, allow_inverted=True)
    tr.set_grids([grid])
    assert tr.inverted_counts[0] == grid.inverted.sum()
    seg = tr.traverse(o, d, tmin, tmax)
    assert not seg.overflow.any() and not seg.guard_hit.any()
    O, D = seg.origins.astype(np.float64), seg.directions.astype(np.float64)
    ref = rt.brute_force_batch(grid, O, D, seg.tmin.astype(np.float64),
                               seg.tmax.astype(np.float64), flat=True)
    bad = compare_to(seg, ref, kind)
    assert not bad, f"{len(bad)} rays differ from the brute force; first: {bad[:3]}"
    # many rays really leave the grid and come back (more than one run of segments)
    runs = np.array([1 + int((seg.ray(i)["t1"][:-1] != seg.ray(i)["t0"][1:]).sum())
                     for i in range(2000) if seg.count[i] > 0])
    assert (runs >= 2).sum() > 100
    # inverted voxels never appear in segments
    assert not np.isin(seg.voxel[seg.voxel >= 0], np.flatnonzero(grid.inverted)).any()


def test_inverted_pose_raises(sphere):
    vox = voxelize(sphere.normalized(8)[0], 8)
    tr = Traverser(vox)
    with pytest.raises(InvertedVoxelsError, match="inverted"):
        tr.set_pose(deform.Bend(), [1.5 * np.pi])


# --------------------------------------------------------------------------- API

def test_overflow_and_resume_reproduce_one_shot(voxel_grids):
    vox = voxel_grids[16]
    fam, th = POSES["twist"]
    grid = DeformedGrid(vox, fam, th)
    rng = np.random.default_rng(3)
    o, d, tmin, tmax, kind = make_rays(grid, 4000, rng)
    full = traverser_for(vox, grid, S=64).traverse(o, d, tmin, tmax)
    tr = traverser_for(vox, grid, S=3)
    seg = tr.traverse(o, d, tmin, tmax)
    assert seg.overflow.any()
    parts = [seg]
    while parts[-1].overflow.any():
        parts.append(tr.traverse(o, d, tmin, tmax, resume=parts[-1]))
        assert len(parts) < 40
    for i in range(seg.n):
        got = {k: np.concatenate([p.ray(i)[k] for p in parts]) for k in ("voxel", "t0", "t1",
                                                                          "r0", "r1")}
        want = full.ray(i)
        assert np.array_equal(got["voxel"], want["voxel"])
        # resuming continues from the stored state: bit-identical results
        for k in ("t0", "t1", "r0", "r1"):
            assert np.array_equal(got[k], want[k])
    # an overflow flag means a segment really was left over
    assert (full.count[seg.overflow] > 3).all()
    assert (full.count[~seg.overflow] <= 3).all()


def test_step_guard_flags_instead_of_looping(voxel_grids):
    vox = voxel_grids[16]
    grid = DeformedGrid(vox, deform.Identity(), [])
    rng = np.random.default_rng(4)
    o, d, tmin, tmax, kind = make_rays(grid, 2000, rng)
    tr = traverser_for(vox, grid, S=64, max_steps=3)
    seg = tr.traverse(o, d, tmin, tmax)
    assert seg.guard_hit.any()
    assert (seg.n_steps <= 3).all()
    full = traverser_for(vox, grid, S=64).traverse(o, d, tmin, tmax)
    assert (full.n_steps[seg.guard_hit] > 3).all()


def test_batched_poses_equal_single_poses(voxel_grids):
    vox = voxel_grids[16]
    fam = deform.Twist()
    thetas = np.array([[0.0], [1.0], [-2.5]])
    rng = np.random.default_rng(11)
    grid0 = DeformedGrid(vox, fam, thetas[2])
    o, d, tmin, tmax, kind = make_rays(grid0, 6000, rng)
    pose = rng.integers(0, 3, o.shape[0])
    tb = Traverser(vox, max_segments=64).set_poses(fam, thetas)
    assert tb.n_poses == 3
    seg = tb.traverse(o, d, tmin, tmax, pose_ids=pose)
    for b in range(3):
        ts = Traverser(vox, max_segments=64).set_pose(fam, thetas[b])
        sel = np.flatnonzero(pose == b)
        one = ts.traverse(o[sel], d[sel], tmin[sel], tmax[sel])
        # same corners (the batched forward is evaluated point by point) and the same
        # tree topology refitted: identical results
        assert np.array_equal(seg.count[sel], one.count)
        assert np.array_equal(seg.voxel[sel], one.voxel)
        v = one.voxel >= 0
        assert np.array_equal(seg.t0[sel][v], one.t0[v])
        assert np.array_equal(seg.r1[sel][v], one.r1[v])


def test_set_pose_matches_set_grids(voxel_grids):
    vox = voxel_grids[8]
    fam, th = POSES["bend"]
    grid = DeformedGrid(vox, fam, th)
    rng = np.random.default_rng(12)
    o, d, tmin, tmax, kind = make_rays(grid, 3000, rng)
    a = Traverser(vox).set_pose(fam, th).traverse(o, d, tmin, tmax)
    b = traverser_for(vox, grid, S=32).traverse(o, d, tmin, tmax)
    bad = [i for i in range(a.n) if match(a.ray(i), b.ray(i), snap=1e-3) is not None]
    assert not bad


def test_refitted_boxes_enclose_the_deformed_voxels(voxel_grids):
    vox = voxel_grids[16]
    fam = deform.Twist()
    thetas = np.array([[0.5], [-1.5]])
    tr = Traverser(vox).set_poses(fam, thetas)
    nodes = tr._d_nodes.get().reshape(2, -1, 2, 4)
    N = vox.n_occupied
    for b in range(2):
        g = DeformedGrid(vox, fam, thetas[b])
        lo, hi = nodes[b, :, 0, :3], nodes[b, :, 1, :3]
        # the root box is the union of the voxel boxes (float32, rounded to nearest)
        np.testing.assert_allclose(lo[0], g.lowers.min(axis=0), atol=1e-6)
        np.testing.assert_allclose(hi[0], g.uppers.max(axis=0), atol=1e-6)
        leaf_prim = nodes[b, N - 1:, 0, 3].view(np.int32)
        np.testing.assert_allclose(lo[N - 1:], g.lowers[leaf_prim], atol=1e-6)
    assert tr.pose_update_ms is not None and tr.build_ms > 0


def test_query_log_and_replay(voxel_grids):
    vox = voxel_grids[8]
    grid = DeformedGrid(vox, deform.Identity(), [])
    rng = np.random.default_rng(13)
    o, d, tmin, tmax, kind = make_rays(grid, 2000, rng)
    tr = traverser_for(vox, grid)
    seg = tr.traverse(o, d, tmin, tmax, record_queries=16)
    assert seg.n_queries.min() >= 1
    ms = tr.replay_queries(seg)
    assert ms > 0
    with pytest.raises(ValueError, match="record_queries"):
        tr.replay_queries(tr.traverse(o, d, tmin, tmax))


@pytest.mark.parametrize("bad,what", [
    ("dzero", "directions are zero"), ("dnan", "directions are zero, NaN"),
    ("dinf", "directions are zero, NaN"), ("onan", "origin"), ("oinf", "origin"),
])
def test_bad_rays_are_rejected(voxel_grids, bad, what):
    vox = voxel_grids[8]
    tr = Traverser(vox).set_pose(deform.Identity(), [])
    o = np.zeros((10, 3)) - 1.0
    d = np.ones((10, 3))
    rows = [3, 7]
    if bad == "dzero":
        d[rows] = 0
    elif bad == "dnan":
        d[rows, 1] = np.nan
    elif bad == "dinf":
        d[rows, 2] = np.inf
    elif bad == "onan":
        o[rows, 0] = np.nan
    else:
        o[rows, 0] = np.inf
    with pytest.raises(ValueError) as ei:
        tr.traverse(o, d)
    msg = str(ei.value)
    assert "2" in msg and "index 3" in msg and ("direction" in msg or "origin" in msg)


def test_bad_arguments(voxel_grids):
    vox = voxel_grids[8]
    tr = Traverser(vox)
    o, d = np.zeros((4, 3)), np.ones((4, 3))
    with pytest.raises(RuntimeError, match="no pose"):
        tr.traverse(o, d)
    tr.set_poses(deform.Twist(), [[0.1], [0.2]])
    with pytest.raises(ValueError, match="pose_ids"):
        tr.traverse(o, d)
    with pytest.raises(ValueError, match="outside"):
        tr.traverse(o, d, pose_ids=np.array([0, 1, 2, 0]))
    with pytest.raises(ValueError, match="have a tmax that is NaN or below tmin"):
        tr.traverse(o, d, tmin=1.0, tmax=np.array([2, 0.5, 3, 4]), pose_ids=np.zeros(4, int))
    with pytest.raises(ValueError, match="max_segments"):
        Traverser(vox, max_segments=0)
    with pytest.raises(ValueError, match="non-finite"):
        tr.set_poses(deform.Twist(), [[np.nan]])


def test_pack_wide_equals_twin_and_widths_agree(voxel_grids):
    """pack_wide's 4-wide records equal the twin (reference.bvh.pack_wide) exactly, and the
    4-wide and binary BVH walks give the same segments: both find the smallest (key, voxel)
    event; they may differ only where two voxels' events tie within the snapping tolerance
    (the conservative early rejects depend on the visiting order), which these rays do not
    hit (0 differences observed here and on 262 k bench rays): exact equality."""
    from nif_cl.reference import bvh as rb

    vox = voxel_grids[32]
    fam = deform.Twist()
    theta = np.array([1.7])
    grid = DeformedGrid(vox, fam, theta)
    o, d, tmin, tmax, kind = make_rays(grid, 20000, np.random.default_rng(12))
    w4 = Traverser(vox, max_segments=64).set_pose(fam, theta)
    w2 = Traverser(vox, max_segments=64, bvh_width=2).set_pose(fam, theta)
    N = w4.n_occupied
    rec = w4._d_packed.get().reshape(N - 1, 8, 4)
    boxes, ids = rb.pack_wide(w4.bvh.nodes.get(), N)
    assert np.array_equal(rec[:, :6], boxes)
    assert np.array_equal(rec[:, 6].view(np.int32), ids)
    assert (rec[:, 7] == 0).all()
    a = w4.traverse(o, d, tmin, tmax).get()
    b = w2.traverse(o, d, tmin, tmax).get()
    for name in ("count", "status", "voxel", "t0", "t1", "r0", "r1", "entry_face",
                 "exit_face", "n_queries", "n_steps"):
        assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), name
    with pytest.raises(ValueError, match="bvh_width"):
        Traverser(vox, bvh_width=8)


def test_never_closed_interval_is_not_a_query_event():
    """A ray nearly in a face's plane, aimed at an edge point of the bunny's shell grid under
    skinning (found by bench/watertight_shell.py): float32 rounding gives voxel 2253 a
    leaving hit before an entering one, an inside interval that never closes.  The query
    used to accept it (key snapped to the cursor) while the exit rule rejected it (no
    closing group), so the ray asked again at the same cursor 571 times until the step
    guard dropped the rest of it.  Now the query accepts only closed intervals, as the exit
    does: status 0, 2 queries, the segments of the float64 twin's path."""
    from nif_cl import data

    mesh, _ = data.load("bunny").normalized(32)
    vox = voxelize(mesh, 32)
    fam, theta = deform.LinearBlendSkinning(), np.array([0.3, 0.6, -0.7])
    tr = Traverser(vox).set_pose(fam, theta)
    o = np.array([[0.9026336669921875, 0.22655005753040314, -0.10207095742225647]])
    d = np.array([[-0.8889949321746826, 0.40522071719169617, 0.2132701277732849]])
    s = tr.traverse(o, d)
    assert s.status[0] == 0 and s.n_queries[0] <= 3
    assert s.count[0] >= 4
