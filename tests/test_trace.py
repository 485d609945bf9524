"""Exact reference tracer (cl/trace.cl, nif_cl.rt.trace) against the float64 brute force
(nif_cl.reference.triangle), watertightness, bad input, and trace_reference with stand-in
meshes and deformations whose answers are known analytically.

Tolerances.  The device works in float32 on the same float32 vertices and rays as the
reference (which then computes in float64), so the gap is float32 rounding of the
watertight test: a few ulp of the coordinates (magnitude ~ t), amplified by 1/|cos| of the
angle between the ray and the triangle's normal for grazing hits (t = T/det, det ~ cos).
Measured: |dt| * |cos| / t <= 2.2e-7 (4 ulp); barycentric error * |cos| <= 7e-7.  Hence
    |dt|    <= T_REL * (1 + t) / max(|cos|, COS_FLOOR)     T_REL = 2e-6 (32 ulp)
    |dbary| <= B_REL / max(|cos|, COS_FLOOR)                B_REL = 1e-5
A triangle id may differ only at a near-tie: both triangles are hit (in float64) within the
t tolerance (a shared edge or vertex, or crossing triangles of the soup), or the ray passes
within BARY_EDGE of one triangle's boundary (a silhouette graze, where float32 may say hit
and float64 miss or vice versa).
"""
import numpy as np
import pytest
import trimesh

from nif_cl.rt.bvh import BvhStackOverflowError
from nif_cl.rt.rays import prepare_rays
from nif_cl.reference import bvh as refbvh
from nif_cl.reference import triangle as reftri
from nif_cl.rt.trace import (TriangleTracer, clear_tracer_cache, deformed_vertex_normals,
                          trace_reference, _tracer_cache)

T_REL = 2e-6
B_REL = 1e-5
COS_FLOOR = 1e-3
BARY_EDGE = 1e-5


def icosphere(subdivisions=3):
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def subdivided_cube(k=8):
    """Closed cube [-1,1]^3, each face a k x k grid of quads split in two, vertices welded.
    Grid coordinates are multiples of 2/k: exact in float32."""
    verts, faces, index = [], [], {}

    def vid(p):
        key = tuple(int(round(c * k)) for c in p)
        if key not in index:
            index[key] = len(verts)
            verts.append(p)
        return index[key]

    g = np.linspace(-1.0, 1.0, k + 1)
    for axis in range(3):
        for side in (-1.0, 1.0):
            u_ax, v_ax = [a for a in range(3) if a != axis]
            for i in range(k):
                for j in range(k):
                    quad = []
                    for di, dj in ((0, 0), (1, 0), (1, 1), (0, 1)):
                        p = [0.0, 0.0, 0.0]
                        p[axis] = side
                        p[u_ax] = g[i + di]
                        p[v_ax] = g[j + dj]
                        quad.append(vid(tuple(p)))
                    a, b, c, d = quad
                    if side < 0:
                        faces += [(a, c, b), (a, d, c)]
                    else:
                        faces += [(a, b, c), (a, c, d)]
    return np.array(verts, dtype=np.float64), np.array(faces, dtype=np.int64)


def raw_bary(o, d, v0, v1, v2):
    """float64 barycentrics of the ray's crossing with the triangle's plane (unclamped)."""
    e1, e2 = v1 - v0, v2 - v0
    p = np.cross(d, e2)
    det = (e1 * p).sum(-1)
    s = o - v0
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (s * p).sum(-1) / det
        q = np.cross(s, e1)
        v = (d * q).sum(-1) / det
    return np.stack([1 - u - v, u, v], -1)


def _cos(V, faces, tri, d):
    P = V[faces[tri]]
    n = np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return np.maximum(np.abs((n * d).sum(axis=1)), COS_FLOOR)


def assert_matches_bruteforce(tracer, faces, origins, directions, tmin=0.0, tmax=np.inf, max_ties=0.005):
    t, tri, bary = tracer.intersect(origins, directions, tmin, tmax)
    o32, d32 = prepare_rays(origins, directions)[:2]
    V = tracer.vertices32.astype(np.float64)
    tr, trir, baryr = reftri.closest_hit(V, faces, o32, d32, tmin, tmax)
    o64, d64 = o32.astype(np.float64), d32.astype(np.float64)
    differ = np.flatnonzero(tri != trir)
    explained = 0
    for i in differ:
        cand = [c for c in (tri[i], trir[i]) if c >= 0]
        # near-tie 1: both hit at (almost) the same distance in float64
        tt, _, hh = reftri.intersect_pairs(o64[i], d64[i], V[faces[cand, 0]], V[faces[cand, 1]],
                                           V[faces[cand, 2]], tmin, tmax)
        if len(cand) == 2 and hh.all():
            tol = T_REL * (1 + tt.max()) / _cos(V, faces, np.array(cand), d64[i][None]).min()
            if abs(tt[0] - tt[1]) <= tol:
                explained += 1
                continue
        # near-tie 2: grazing a triangle boundary
        rb = raw_bary(o64[i], d64[i], V[faces[cand, 0]], V[faces[cand, 1]], V[faces[cand, 2]])
        if (np.abs(rb).min(axis=-1) <= BARY_EDGE).any():
            explained += 1
            continue
        raise AssertionError(f"ray {i}: device tri {tri[i]} t {t[i]}, reference tri {trir[i]} "
                             f"t {tr[i]}: not a near-tie")
    assert explained <= max_ties * len(t), f"{explained} near-ties out of {len(t)} rays"
    same = (tri == trir) & (tri >= 0)
    c = _cos(V, faces, tri[same], d64[same])
    dt = np.abs(t[same] - tr[same])
    assert (dt <= T_REL * (1 + tr[same]) / c).all(), f"max |dt| {dt.max()}"
    db = np.abs(bary[same] - baryr[same]).max(axis=1)
    assert (db <= B_REL / c).all(), f"max |dbary| {db.max()}"
    assert np.isinf(t[tri < 0]).all() and (bary[tri < 0] == 0).all()
    np.testing.assert_allclose(bary[tri >= 0].sum(axis=1), 1.0, atol=1e-5)   # float32 sum
    return t, tri, bary


def sphere_rays(rng, n, radius=3.0, spread=1.3):
    o = rng.normal(size=(n, 3))
    o = radius * o / np.linalg.norm(o, axis=1, keepdims=True)
    d = rng.uniform(-spread, spread, size=(n, 3)) - o
    return o, d


# ------------------------------------------------------------------ vs brute force

def test_icosphere_matches_bruteforce(queue):
    V, F = icosphere(3)
    tr = TriangleTracer(V, F, queue=queue)
    rng = np.random.default_rng(200)
    o, d = sphere_rays(rng, 3000)
    t, tri, _ = assert_matches_bruteforce(tr, F, o, d)
    assert 0.3 < (tri >= 0).mean() < 0.9           # both hits and misses exercised
    h = tr.bvh.to_host()
    refbvh.check_tree(h, *_tri_boxes(tr))          # tri_bounds twin: NumPy min/max, exact
    # tri_gather twin: the leaf-ordered triangle buffer is an exact gather
    tris = tr._tris.get().reshape(-1, 3, 4)
    assert np.array_equal(tris[:, :, :3], tr.vertices32[tr.faces[h["order"]]])


def test_triangle_soup_matches_bruteforce(queue):
    rng = np.random.default_rng(201)
    nt = 500
    c = rng.random((nt, 1, 3))
    V = (c + rng.normal(scale=0.08, size=(nt, 3, 3))).reshape(-1, 3)
    F = np.arange(3 * nt).reshape(nt, 3)
    tr = TriangleTracer(V, F, queue=queue)
    o = rng.uniform(-1, 2, size=(3000, 3))
    d = rng.random((3000, 3)) - o                  # aimed into the soup's cube
    _, tri, _ = assert_matches_bruteforce(tr, F, o, d, max_ties=0.01)
    assert (tri >= 0).mean() > 0.3


def test_zero_direction_components_match_bruteforce(queue):
    V, F = icosphere(3)
    tr = TriangleTracer(V, F, queue=queue)
    rng = np.random.default_rng(202)
    o, d = sphere_rays(rng, 2000)
    d[:700, 0] = 0.0                   # one zero component
    d[700:1400, 1:] = 0.0              # two zero components: axis-parallel
    d[1400:1500] = -0.0 * d[1400:1500] + np.array([0.0, 0.0, -1.0])
    d[d == 0] *= -1.0                  # make some zeros negative zeros
    assert_matches_bruteforce(tr, F, o, d)


def test_occluded_matches_intersect_and_interval_is_honoured(queue):
    V, F = icosphere(3)
    tr = TriangleTracer(V, F, queue=queue)
    rng = np.random.default_rng(203)
    o, d = sphere_rays(rng, 2000, spread=0.9)
    t, tri, _ = tr.intersect(o, d)
    hit = tri >= 0
    assert np.array_equal(tr.occluded(o, d), hit)
    # tmax just before / after the first hit (per ray)
    before = np.where(hit, t * 0.999, np.inf)
    after = np.where(hit, t * 1.001, np.inf)
    assert not tr.occluded(o, d, 0.0, before)[hit].any()
    assert tr.occluded(o, d, 0.0, after)[hit].all()
    tb, trib, _ = tr.intersect(o, d, 0.0, before)
    assert (trib[hit] == -1).all()
    # tmin just past the first hit: the ray goes on to the far side of the sphere
    t2, tri2, _ = assert_matches_bruteforce(tr, F, o, d, tmin=np.where(hit, t * 1.001, 0.0))
    assert (tri2[hit] >= 0).all() and (t2[hit] > t[hit]).all()
    # scalar interval
    assert_matches_bruteforce(tr, F, o, d, tmin=2.5, tmax=3.5)
    # occluded vs intersect with the same per-ray interval
    tmax = rng.uniform(1.0, 5.0, size=2000)
    t3, tri3, _ = tr.intersect(o, d, 0.5, tmax)
    assert np.array_equal(tr.occluded(o, d, 0.5, tmax), tri3 >= 0)
    assert (t3[tri3 >= 0] < tmax[tri3 >= 0]).all() and (t3[tri3 >= 0] > 0.5).all()
    # an empty interval misses; tmax below tmin is an error (Model.trace's rule)
    assert not tr.occluded(o, d, 2.0, 2.0).any()
    with pytest.raises(ValueError, match="below tmin"):
        tr.occluded(o, d, 2.0, 1.0)


def test_rays_starting_inside_a_closed_mesh_hit_it(queue):
    V, F = icosphere(3)
    tr = TriangleTracer(V, F, queue=queue)
    rng = np.random.default_rng(204)
    o = rng.uniform(-0.55, 0.55, size=(3000, 3))      # the inscribed radius is > 0.98
    d = rng.normal(size=(3000, 3))
    t, tri, _ = tr.intersect(o, d)
    assert (tri >= 0).all()
    p = o + t[:, None] * (d / np.linalg.norm(d, axis=1, keepdims=True))
    r = np.linalg.norm(p, axis=1)
    # hit points lie on the polyhedron: between the inscribed radius (flat-face distance,
    # cos of the circumradius angle of a subdivision-3 face, > 0.98) and 1
    assert (r > 0.98).all() and (r < 1 + 1e-5).all()
    assert tr.occluded(o, d).all()


# ------------------------------------------------------------------ watertightness

def _closed_mesh_cases():
    V, F = icosphere(3)
    return V, F


def test_watertight_rays_at_shared_vertices_and_edges(queue):
    """Thousands of rays aimed exactly (in float64, then rounded to float32) at vertices and
    at points of shared edges of a closed icosphere, from outside and from inside: every
    one must hit (none slips between the triangles)."""
    V, F = _closed_mesh_cases()
    tr = TriangleTracer(V, F, queue=queue)
    V32 = tr.vertices32.astype(np.float64)
    rng = np.random.default_rng(205)
    edges = np.unique(np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1), axis=0)
    targets = [V32]
    for s in (0.5, 0.25, 1.0 / 3.0):
        targets.append(V32[edges[:, 0]] * (1 - s) + V32[edges[:, 1]] * s)
    u = rng.random((len(edges), 1))
    targets.append(V32[edges[:, 0]] * (1 - u) + V32[edges[:, 1]] * u)
    targets = np.concatenate(targets)
    n = len(targets)
    # from outside: origins 2 units out, tilted up to ~45 degrees from the radial
    # direction, so the ray enters the convex mesh at the target (its first crossing)
    noise = rng.normal(size=(n, 3))
    noise /= np.linalg.norm(noise, axis=1, keepdims=True)
    u = targets + 0.7 * noise
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    o = targets + 2.0 * u
    d = targets - o
    t, tri, _ = tr.intersect(o, d)
    assert (tri >= 0).all(), f"{int((tri < 0).sum())} of {n} outside rays slipped through"
    assert tr.occluded(o, d).all()
    # the hit is the aimed point (first surface crossing): t ~ |target - o|
    np.testing.assert_allclose(t, np.linalg.norm(d, axis=1), atol=1e-5)
    # from inside: origins near the centre
    oi = rng.uniform(-0.3, 0.3, size=(n, 3))
    di = targets - oi
    ti, trii, _ = tr.intersect(oi, di)
    assert (trii >= 0).all(), f"{int((trii < 0).sum())} of {n} inside rays slipped through"
    np.testing.assert_allclose(ti, np.linalg.norm(di, axis=1), atol=1e-5)
    # exactly through the centre and out through each vertex and edge midpoint: the
    # direction is the target itself (origin 0), the crossing is exact in float32 rays
    t0, tri0, _ = tr.intersect(np.zeros_like(targets), targets)
    assert (tri0 >= 0).all()
    assert n > 5000


def test_watertight_axis_parallel_rays_on_grid_edges_and_vertices(queue):
    """A subdivided cube whose grid coordinates are exact in float32; axis-parallel rays
    (two zero direction components) aimed exactly through grid vertices, grid edges, cube
    edges and corners, from all six sides: every ray hits the near face at exactly
    distance 2 (origin 3 units from the centre, face at 1)."""
    k = 8
    V, F = subdivided_cube(k)
    tr = TriangleTracer(V, F, queue=queue)
    refbvh.check_tree(tr.bvh.to_host(), *_tri_boxes(tr))
    g = np.linspace(-1, 1, 2 * k + 1)                      # vertices, edges and cell centres
    uu, vv = np.meshgrid(g, g, indexing="ij")
    uu, vv = uu.ravel(), vv.ravel()
    origins, dirs = [], []
    for axis in range(3):
        u_ax, v_ax = [a for a in range(3) if a != axis]
        for side in (-1.0, 1.0):
            o = np.zeros((len(uu), 3))
            o[:, axis] = 3.0 * side
            o[:, u_ax] = uu
            o[:, v_ax] = vv
            d = np.zeros_like(o)
            d[:, axis] = -side
            origins.append(o)
            dirs.append(d)
    o = np.concatenate(origins)
    d = np.concatenate(dirs)
    t, tri, bary = tr.intersect(o, d)
    assert (tri >= 0).all(), f"{int((tri < 0).sum())} of {len(o)} axis-parallel rays slipped"
    # exact arithmetic: the face is at distance 2; float32 division is within 2.5 ulp
    np.testing.assert_allclose(t, 2.0, rtol=0, atol=1e-6)
    assert not np.isnan(bary).any()
    assert tr.occluded(o, d).all()
    # and with tmin placed beyond the near face, the ray exits through the far face at 4
    t4, tri4, _ = tr.intersect(o, d, tmin=3.0)
    assert (tri4 >= 0).all()
    np.testing.assert_allclose(t4, 4.0, rtol=0, atol=1e-6)


def _tri_boxes(tr):
    V = tr.vertices32
    P = V[tr.faces]
    return P.min(axis=1), P.max(axis=1)


# ------------------------------------------------------------------ refit / small meshes

def test_refit_equals_a_fresh_build(queue):
    """Refit (topology of the rest pose) and a fresh build over the deformed vertices visit
    different trees but test the same triangles with the same arithmetic: the closest t is
    bit-identical for every ray, the id identical except exact ties."""
    V, F = icosphere(3)
    tr = TriangleTracer(V, F, queue=queue)
    rng = np.random.default_rng(206)
    Vd = V * np.array([1.5, 0.7, 1.0]) + 0.2 * np.sin(3 * V[:, [1, 2, 0]])
    tr.refit(Vd)
    refbvh.check_tree(tr.bvh.to_host(), *_tri_boxes(tr))
    fresh = TriangleTracer(Vd, F, queue=queue)
    o, d = sphere_rays(rng, 3000, radius=4.0, spread=1.5)
    t1, tri1, b1 = tr.intersect(o, d)
    t2, tri2, b2 = fresh.intersect(o, d)
    assert np.array_equal(t1, t2)
    assert ((tri1 == tri2) | (t1 == t2)).all()
    same = tri1 == tri2
    assert np.array_equal(b1[same], b2[same]) and same.mean() > 0.999
    assert_matches_bruteforce(tr, F, o, d)
    assert tr.stats()["refit_ms"] > 0 and tr.num_refits == 1
    tr.rebuild()
    refbvh.check_tree(tr.bvh.to_host(), *_tri_boxes(tr))
    t3, _, _ = tr.intersect(o, d)
    assert np.array_equal(t3, t1)


def test_empty_single_and_degenerate_meshes(queue):
    o = np.array([[0.2, 0.2, -1.0], [5.0, 5.0, -1.0]])
    d = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    empty = TriangleTracer(np.zeros((0, 3)), np.zeros((0, 3), np.int64), queue=queue)
    t, tri, bary = empty.intersect(o, d)
    assert np.isinf(t).all() and (tri == -1).all() and not empty.occluded(o, d).any()
    one = TriangleTracer([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], queue=queue)
    t, tri, bary = one.intersect(o, d)
    assert tri.tolist() == [0, -1]
    # exact: the plane is z = 0, the origin at z = -1, bary (0.6, 0.2, 0.2) in float32
    assert t[0] == pytest.approx(1.0, abs=1e-7)
    np.testing.assert_allclose(bary[0], [0.6, 0.2, 0.2], atol=1e-6)
    # a zero-area triangle (collinear vertices) is never hit
    flat = TriangleTracer([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2]], queue=queue)
    assert not flat.occluded([[0.5, -1.0, 0.0]], [[0.0, 1.0, 0.0]]).any()
    # zero rays
    t, tri, bary = one.intersect(np.zeros((0, 3)), np.zeros((0, 3)))
    assert t.shape == (0,) and bary.shape == (0, 3)


def test_stack_overflow_raises(queue):
    V, F = icosphere(2)
    tr = TriangleTracer(V, F, queue=queue, stack_size=1)
    rng = np.random.default_rng(207)
    o, d = sphere_rays(rng, 200)
    with pytest.raises(BvhStackOverflowError):
        tr.intersect(o, d)


# ------------------------------------------------------------------ bad input

def test_bad_rays_raise_clear_errors(queue):
    V, F = icosphere(1)
    tr = TriangleTracer(V, F, queue=queue)
    o = np.zeros((10, 3)) + 3
    d = -np.ones((10, 3))
    d0 = d.copy()
    d0[[3, 7]] = 0.0
    with pytest.raises(ValueError, match=r"2 ray direction\(s\) are zero.*first at index 3"):
        tr.intersect(o, d0)
    dn = d.copy()
    dn[5, 1] = np.nan
    with pytest.raises(ValueError, match=r"1 ray direction.*first at index 5"):
        tr.occluded(o, dn)
    di = d.copy()
    di[6, 2] = np.inf
    with pytest.raises(ValueError, match=r"first at index 6"):
        tr.intersect(o, di)
    on = o.copy()
    on[[4, 8, 9], 0] = np.nan
    with pytest.raises(ValueError, match=r"3 ray origin\(s\) are NaN.*first at index 4"):
        tr.intersect(on, d)
    with pytest.raises(ValueError, match="tmin is NaN"):
        tr.intersect(o, d, tmin=np.nan)
    with pytest.raises(ValueError, match=r"tmax.*shape"):
        tr.intersect(o, d, tmax=np.ones(3))
    with pytest.raises(ValueError, match=r"shape \(n, 3\)"):
        tr.intersect(o[:, :2], d[:, :2])


def test_bad_meshes_raise_clear_errors(queue):
    V, F = icosphere(1)
    Vn = V.copy()
    Vn[11, 2] = np.nan
    with pytest.raises(ValueError, match=r"1 vertex position.*first at index 11"):
        TriangleTracer(Vn, F, queue=queue)
    Fb = F.copy()
    Fb[13, 1] = len(V)
    with pytest.raises(ValueError, match=r"1 face\(s\) index vertices outside.*first at index 13"):
        TriangleTracer(V, Fb, queue=queue)
    with pytest.raises(ValueError, match="integer"):
        TriangleTracer(V, F.astype(np.float64), queue=queue)
    tr = TriangleTracer(V, F, queue=queue)
    with pytest.raises(ValueError, match=r"needs %d vertices" % len(V)):
        tr.refit(V[:-1])
    with pytest.raises(ValueError, match="first at index 11"):
        tr.refit(Vn)


# ------------------------------------------------------------------ trace_reference

class StandInMesh:
    """The duck-typed mesh trace_reference needs (nif_cl.geometry.mesh is written elsewhere)."""

    def __init__(self, V, F, normals=True):
        self.vertices = np.asarray(V, dtype=np.float64)
        self.faces = np.asarray(F, dtype=np.int64)
        self.vertex_normals = (self.vertices / np.linalg.norm(self.vertices, axis=1, keepdims=True)
                               if normals else None)
        self.material_ids = (np.arange(len(F)) % 3).astype(np.int32)
        self.colors = np.abs(self.vertices)          # per-vertex colour
        self.calls = 0

    def albedo_at(self, tri, bary):
        self.calls += 1
        assert (np.asarray(tri) >= 0).all()          # only hits are shaded
        return (np.asarray(bary)[:, :, None] * self.colors[self.faces[tri]]).sum(axis=1)


class Identity:
    def forward(self, x, theta):
        return np.array(x, dtype=np.float64)

    def jacobian(self, x, theta):
        return np.broadcast_to(np.eye(3), np.shape(x) + (3,)).copy()


class Linear:
    """y = M x + c with M = theta-independent matrix (uniform scale, rotation, stretch)."""

    def __init__(self, M, c=(0.0, 0.0, 0.0)):
        self.M = np.asarray(M, dtype=np.float64)
        self.c = np.asarray(c, dtype=np.float64)

    def forward(self, x, theta):
        return np.asarray(x) @ self.M.T + self.c

    def jacobian(self, x, theta):
        return np.broadcast_to(self.M, np.shape(x) + (3,)).copy()


class Swirl:
    """Rotation about z by angle theta[0] * z (non-linear; analytic Jacobian)."""

    def forward(self, x, theta):
        x = np.asarray(x, dtype=np.float64)
        a = theta[0] * x[..., 2]
        c, s = np.cos(a), np.sin(a)
        return np.stack([c * x[..., 0] - s * x[..., 1], s * x[..., 0] + c * x[..., 1], x[..., 2]], -1)

    def jacobian(self, x, theta):
        x = np.asarray(x, dtype=np.float64)
        k = theta[0]
        a = k * x[..., 2]
        c, s = np.cos(a), np.sin(a)
        J = np.zeros(x.shape + (3,))
        J[..., 0, 0], J[..., 0, 1] = c, -s
        J[..., 1, 0], J[..., 1, 1] = s, c
        J[..., 0, 2] = k * (-s * x[..., 0] - c * x[..., 1])
        J[..., 1, 2] = k * (c * x[..., 0] - s * x[..., 1])
        J[..., 2, 2] = 1.0
        return J


def _interp_normals(vn, F, tri, bary):
    m = (bary[:, :, None].astype(np.float64) * vn[F[tri]]).sum(axis=1)
    return m / np.linalg.norm(m, axis=1, keepdims=True)


def test_trace_reference_identity_equals_tracer(queue):
    clear_tracer_cache()
    V, F = icosphere(3)
    mesh = StandInMesh(V, F)
    rng = np.random.default_rng(208)
    o, d = sphere_rays(rng, 2000)
    res = trace_reference(mesh, Identity(), np.zeros(0), o, d, queue=queue)
    t, tri, bary = TriangleTracer(V, F, queue=queue).intersect(o, d)
    assert np.array_equal(res.t, t) and np.array_equal(res.tri, tri) and np.array_equal(res.bary, bary)
    h = tri >= 0
    assert np.array_equal(res.hit, h)
    np.testing.assert_allclose(res.normal[h], _interp_normals(mesh.vertex_normals, F, tri[h], bary[h]), atol=1e-12)
    np.testing.assert_allclose(res.albedo[h], mesh.albedo_at(tri[h], bary[h]), atol=1e-12)
    assert np.array_equal(res.material[h], mesh.material_ids[tri[h]]) and (res.material[~h] == -1).all()
    assert (res.normal[~h] == 0).all() and (res.albedo[~h] == 0).all()
    dn = d / np.linalg.norm(d, axis=1, keepdims=True)
    np.testing.assert_allclose(res.position[h], o[h] + t[h, None] * dn[h], atol=1e-12)
    assert res["t"] is res.t and "normal" in res.keys()


@pytest.mark.parametrize("s", [0.5, 2.0])
def test_trace_reference_uniform_scale(queue, s):
    """Scaled mesh: t(o, d) = s * t_rest(o / s, d); J^{-T} n = n / s normalizes back to n."""
    clear_tracer_cache()
    V, F = icosphere(3)
    mesh = StandInMesh(V, F)
    rng = np.random.default_rng(209)
    o, d = sphere_rays(rng, 2000, radius=3.0 * s, spread=1.3 * s)
    res = trace_reference(mesh, Linear(s * np.eye(3)), np.zeros(1), o, d, queue=queue)
    t0, tri0, b0 = TriangleTracer(V, F, queue=queue).intersect(o / s, d)
    h = res.hit & (tri0 >= 0)
    assert (res.hit != (tri0 >= 0)).mean() < 0.002          # silhouette grazes only
    same = h & (res.tri == tri0)
    assert same.mean() > 0.99 * h.mean()
    # two independent float32 traces: twice the per-trace tolerance (module docstring)
    c = _cos(V, F, tri0[same], d[same] / np.linalg.norm(d[same], axis=1, keepdims=True))
    assert (np.abs(res.t[same] - s * t0[same]) <= 2 * T_REL * s * (1 + t0[same]) / c).all()
    dn = np.abs(res.normal[same] - _interp_normals(mesh.vertex_normals, F, tri0[same], b0[same])).max(axis=1)
    assert (dn <= 2 * B_REL / c).all()      # normals move by at most the barycentric error


def test_trace_reference_rotation_and_stretch_normals(queue):
    clear_tracer_cache()
    V, F = icosphere(3)
    mesh = StandInMesh(V, F)
    rng = np.random.default_rng(210)
    a = 0.7
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]]) @ \
        np.array([[1, 0, 0], [0, np.cos(0.4), -np.sin(0.4)], [0, np.sin(0.4), np.cos(0.4)]])
    o, d = sphere_rays(rng, 2000)
    res = trace_reference(mesh, Linear(R), np.zeros(1), o, d, queue=queue)
    # rotated mesh: trace the rest mesh with rays rotated back
    t0, tri0, b0 = TriangleTracer(V, F, queue=queue).intersect(o @ R, d @ R)
    same = res.hit & (res.tri == tri0)
    assert same.mean() > 0.99 * res.hit.mean()
    dr = (d @ R)[same]
    c = _cos(V, F, tri0[same], dr / np.linalg.norm(dr, axis=1, keepdims=True))
    assert (np.abs(res.t[same] - t0[same]) <= 2 * T_REL * (1 + t0[same]) / c).all()
    dn = np.abs(res.normal[same] - _interp_normals(mesh.vertex_normals, F, tri0[same], b0[same]) @ R.T)
    assert (dn.max(axis=1) <= 2 * B_REL / c).all()
    # anisotropic stretch: the deformed sphere is an ellipsoid; J^{-T} n at a vertex must be
    # the ellipsoid's gradient direction there, normalize(v / abc), analytically
    abc = np.array([2.0, 0.5, 1.3])
    res2 = trace_reference(mesh, Linear(np.diag(abc)), np.zeros(1), o, d, queue=queue)
    vn = V / abc
    vn /= np.linalg.norm(vn, axis=1, keepdims=True)
    h = res2.hit
    np.testing.assert_allclose(res2.normal[h], _interp_normals(vn, F, res2.tri[h], res2.bary[h]), atol=1e-12)
    # unit length (shading normals may face away at grazing hits: no sign check here)
    np.testing.assert_allclose(np.linalg.norm(res2.normal[h], axis=1), 1.0, atol=1e-12)


def test_deformed_normals_match_finite_differences():
    """J^{-T} n (from the analytic Jacobian) against the normal of the deformed surface
    built from central finite differences of forward() along two rest tangents:
    (J t1) x (J t2) is parallel to J^{-T} (t1 x t2).  Step 1e-5 in float64: truncation
    error O(h^2) ~ 1e-10, rounding ~ 1e-16/1e-5 = 1e-11; tolerance 1e-7."""
    rng = np.random.default_rng(211)
    x = rng.uniform(-1, 1, size=(200, 3))
    n = rng.normal(size=(200, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    t1 = np.cross(n, rng.normal(size=(200, 3)))
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(n, t1)
    sw = Swirl()
    th = np.array([1.3])
    h = 1e-5
    g1 = (sw.forward(x + h * t1, th) - sw.forward(x - h * t1, th)) / (2 * h)
    g2 = (sw.forward(x + h * t2, th) - sw.forward(x - h * t2, th)) / (2 * h)
    fd = np.cross(g1, g2)
    fd /= np.linalg.norm(fd, axis=1, keepdims=True)
    got = deformed_vertex_normals(n, sw.jacobian(x, th))
    np.testing.assert_allclose(got, fd, atol=1e-7)
    with pytest.raises(ValueError, match="singular"):
        deformed_vertex_normals(n[:2], np.zeros((2, 3, 3)))


def test_trace_reference_caches_and_refits_per_mesh(queue):
    clear_tracer_cache()
    V, F = icosphere(2)
    mesh = StandInMesh(V, F)
    rng = np.random.default_rng(212)
    o, d = sphere_rays(rng, 500)
    sw = Swirl()
    r1 = trace_reference(mesh, sw, np.array([0.3]), o, d, queue=queue)
    (_, _, tracer), = _tracer_cache.values()
    r2 = trace_reference(mesh, sw, np.array([0.9]), o, d, queue=queue)
    assert len(_tracer_cache) == 1 and list(_tracer_cache.values())[0][2] is tracer
    assert tracer.num_refits == 1                       # the second pose refitted
    # the refitted answer equals a fresh exact trace of that pose
    Vd = sw.forward(V, np.array([0.9]))
    t, tri, _ = TriangleTracer(Vd, F, queue=queue).intersect(o, d)
    assert np.array_equal(r2.t, t)
    assert not np.array_equal(r1.t, r2.t)
    # a mesh without vertex normals gets the geometric normal, facing the ray here
    mesh2 = StandInMesh(V, F, normals=False)
    r3 = trace_reference(mesh2, Identity(), np.zeros(0), o, d, queue=queue)
    dn = d / np.linalg.norm(d, axis=1, keepdims=True)
    assert ((r3.normal[r3.hit] * dn[r3.hit]).sum(axis=1) < 0).all()
    assert len(_tracer_cache) == 2
    del mesh2
    import gc
    gc.collect()
    assert len(_tracer_cache) == 1                      # dropped with its mesh
    with pytest.raises(ValueError, match="one pose"):
        trace_reference(mesh, sw, np.zeros((2, 1)), o, d, queue=queue)
