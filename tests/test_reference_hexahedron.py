"""Float64 reference: watertight ray–triangle test (vs Möller–Trumbore; edge/vertex rays never
slip through), ray–hexahedron, and brute-force segments (vs analytic slabs on identity and
affine grids; continuity and rest points on a twisted grid; inside starts; grazing)."""
import numpy as np
import pytest
import trimesh

from nif_cl.geometry.grid import DeformedGrid
from nif_cl.reference.hexahedron import (brute_force_segments, brute_force_segments_many,
                                         ray_hexahedron, ray_triangles)
from nif_cl.geometry.voxelize import VoxelGrid, voxelize


# --------------------------------------------------------------------------- helpers

class Affine:
    def __init__(self, A, b):
        self.A, self.b = np.asarray(A, float), np.asarray(b, float)

    def forward(self, x, theta):
        return np.asarray(x, float) @ self.A.T + self.b

    def jacobian(self, x, theta):
        return np.broadcast_to(self.A, np.shape(x) + (3,)).copy()


IDENTITY = Affine(np.eye(3), np.zeros(3))


class TwistZ:
    def forward(self, x, theta):
        x = np.asarray(x, float)
        a = theta[0] * (x[..., 2] - 0.5)
        c, s = np.cos(a), np.sin(a)
        px, py = x[..., 0] - 0.5, x[..., 1] - 0.5
        return np.stack([0.5 + c * px - s * py, 0.5 + s * px + c * py, x[..., 2]], axis=-1)

    def jacobian(self, x, theta):
        raise NotImplementedError  # not used by these tests


def solid_angle_sum(points, tris):
    """Winding number of a closed triangle set at points (sum of signed solid angles)."""
    a, b, c = (tris[None, :, k] - points[:, None] for k in range(3))
    la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
    num = np.sum(a * np.cross(b, c), axis=-1)
    den = la * lb * lc + (a * b).sum(-1) * lc + (b * c).sum(-1) * la + (c * a).sum(-1) * lb
    return 2 * np.arctan2(num, den).sum(axis=1) / (4 * np.pi)


def moller_trumbore(o, d, tris):
    """Independent textbook test: (t, u, v) for every ray × triangle, no hit decision."""
    v0, v1, v2 = tris[:, 0], tris[:, 1], tris[:, 2]
    e1, e2 = v1 - v0, v2 - v0
    p = np.cross(d[:, None, :], e2[None])
    det = np.einsum("mi,nmi->nm", e1, p)
    s = o[:, None, :] - v0[None]
    u = np.einsum("nmi,nmi->nm", s, p) / det
    q = np.cross(s, e1[None])
    v = np.einsum("ni,nmi->nm", d, q) / det
    t = np.einsum("mi,nmi->nm", e2, q) / det
    return t, u, v


def sphere_voxels(R=8):
    m = trimesh.creation.icosphere(subdivisions=2)
    V = np.asarray(m.vertices) * (0.5 - 1.0 / R) + 0.5
    return voxelize((V, np.asarray(m.faces)), R, solid=True)


def slab_segments(vox, o, d, tmin=0.0, tmax=np.inf, A=np.eye(3), b=np.zeros(3)):
    """Analytic segments of the ray through the voxels of the affine grid x -> A x + b:
    slab test on the rest-space pre-image ray (same t)."""
    Ai = np.linalg.inv(A)
    ro, rd = Ai @ (o - b), Ai @ d
    R = vox.resolution
    lo, hi = vox.occupied / R, (vox.occupied + 1.0) / R
    ta, tb = (lo - ro) / rd, (hi - ro) / rd
    tn, tf = np.minimum(ta, tb), np.maximum(ta, tb)
    t0, t1 = np.maximum(tn.max(axis=1), tmin), np.minimum(tf.min(axis=1), tmax)
    ax0, ax1 = tn.argmax(axis=1), tf.argmin(axis=1)
    keep = t1 - t0 > 1e-9
    out = []
    for i in np.flatnonzero(keep):
        ef = -1 if tn[i].max() < tmin else 2 * ax0[i] + (0 if rd[ax0[i]] > 0 else 1)
        xf = -1 if tf[i].min() > tmax else 2 * ax1[i] + (1 if rd[ax1[i]] > 0 else 0)
        out.append((t0[i], t1[i], i, ef, xf, ro + t0[i] * rd, ro + t1[i] * rd))
    out.sort(key=lambda s: (s[0], s[1], s[2]))
    return out


def random_rays(rng, n, inside_frac=0.0):
    """Rays from outside the cube aimed through it (some start inside)."""
    tgt = rng.uniform(0.2, 0.8, (n, 3))
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = tgt - 1.5 * d
    k = int(n * inside_frac)
    o[:k] = tgt[:k]
    return o, d


# --------------------------------------------------------------------------- ray_triangles

def test_ray_triangles_matches_moller_trumbore_away_from_edges():
    rng = np.random.default_rng(101)
    n, m = 400, 60
    tris = rng.uniform(-1, 1, (m, 3, 3))
    o = rng.uniform(-3, 3, (n, 3))
    d = rng.uniform(-1, 1, (n, 3)) - o * 0.3
    t, bary, hit, det = ray_triangles(o, d, tris, tmin=0.0, tmax=5.0, return_det=True)
    tm, u, v = moller_trumbore(o, d, tris)
    w0 = 1 - u - v
    margin = np.minimum(np.minimum(u, v), w0)
    # away from edges (|min barycentric| > 1e-7) and from the t window bounds the two
    # tests must agree on hit / miss exactly
    clear = (np.abs(margin) > 1e-7) & (np.abs(tm) > 1e-7) & (np.abs(tm - 5.0) > 1e-7)
    mt_hit = (margin > 0) & (tm >= 0) & (tm <= 5.0)
    assert clear.mean() > 0.99
    np.testing.assert_array_equal(hit[clear], mt_hit[clear])
    assert hit.sum() > 200
    both = hit & mt_hit
    # t and barycentrics: two float64 algorithms with different rounding, well-conditioned
    # pairs (clear of edges): agreement to 1e-9 (relative to |t| ~ 1)
    np.testing.assert_allclose(t[both], tm[both], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(bary[both], np.stack([w0, u, v], -1)[both], atol=1e-9)
    # the hit point from barycentrics equals the ray point
    P = np.einsum("nmk,mkd->nmd", np.nan_to_num(bary), tris)
    X = o[:, None] + t[..., None] * d[:, None]
    np.testing.assert_allclose(P[hit], X[hit], atol=1e-9)
    # det > 0 exactly when the ray meets the front side (d . n < 0)
    nrm = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    front = np.einsum("ni,mi->nm", d, nrm) < 0
    np.testing.assert_array_equal((det > 0)[hit], front[hit])
    assert np.isinf(t[~hit]).all() and np.isnan(bary[~hit]).all()


def _strip(rng):
    """A bumpy triangulated height field: 5x5 vertices, 32 triangles sharing edges."""
    g = np.linspace(0, 1, 5)
    X, Y = np.meshgrid(g, g, indexing="ij")
    Z = 0.05 * rng.normal(size=X.shape)
    V = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1)
    F = []
    for i in range(4):
        for j in range(4):
            a, b, c, dd = i * 5 + j, (i + 1) * 5 + j, (i + 1) * 5 + j + 1, i * 5 + j + 1
            F += [[a, b, c], [a, c, dd]] if (i + j) % 2 else [[a, b, dd], [b, c, dd]]
    F = np.array(F)
    edges = {tuple(sorted(e)) for f in F for e in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0]))}
    interior = [e for e in edges
                if sum(1 for f in F if e[0] in f and e[1] in f) == 2]
    inner_verts = [i * 5 + j for i in range(1, 4) for j in range(1, 4)]
    return V, F, np.array(interior), np.array(inner_verts)


def _leaky_hits(o, d, tris):
    """Möller–Trumbore with strict inequalities: the classic leaky test (control)."""
    t, u, v = moller_trumbore(o, d, tris)
    return ((u > 0) & (v > 0) & (u + v < 1) & (t > 0)).sum(axis=1)


def test_rays_at_shared_edges_and_vertices_never_slip_through():
    rng = np.random.default_rng(202)
    V, F, edges, verts = _strip(rng)
    tris = V[F]
    # targets: points on interior edges (float64 lerp: on the edge up to rounding) and the
    # interior vertices exactly
    k = 600
    e = edges[rng.integers(0, len(edges), k)]
    s = rng.uniform(0, 1, (k, 1))
    s[: k // 4] = 0.5
    tgt = np.concatenate([V[e[:, 0]] * (1 - s) + V[e[:, 1]] * s, V[verts]], axis=0)
    tgt = np.repeat(tgt, 3, axis=0)
    src = tgt + np.concatenate([rng.uniform(-0.8, 0.8, (len(tgt), 2)),
                                np.full((len(tgt), 1), 3.0)], axis=1)
    d = tgt - src
    # precondition: seen along each ray the height field does not fold over (every
    # triangle faces the ray the same way), so a miss could only be a leak between
    # neighbours; a ray grazing a true silhouette edge may rightly miss
    nrm = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    assert (np.einsum("ni,mi->nm", d, nrm) < 0).all()
    _, _, hit = ray_triangles(src, d, tris)
    counts = hit.sum(axis=1)
    assert (counts >= 1).all(), f"{int((counts == 0).sum())} rays slipped through"
    # control: a leaky (strict-inequality) test does miss some of these same rays
    assert (_leaky_hits(src[-3 * len(verts):], d[-3 * len(verts):], tris) == 0).any()


def test_rays_at_hexahedron_edges_and_corners_hit():
    R = 4
    occ = np.zeros((R, R, R), bool)
    occ[1, 2, 1] = True
    g = DeformedGrid(VoxelGrid(R, occ), TwistZ(), [2.0])
    tris = g.face_triangles()[0]
    C = g.voxel_corners[0]
    rng = np.random.default_rng(303)
    # every edge of every face triangle (incl. the diagonals), at random parameters, and
    # every corner
    E = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]], axis=0)
    s = rng.uniform(0, 1, (len(E), 1))
    tgt = np.concatenate([E[:, 0] * (1 - s) + E[:, 1] * s, C], axis=0)
    centre = C.mean(axis=0)
    for _ in range(5):
        # through the target and on towards (near) the centre; kept only where the ray
        # really passes from outside to inside across the target (winding number just
        # before / after it), so it must hit a triangle there.  (A ray merely grazing a
        # silhouette edge may rightly miss, so those are excluded.)
        dirs = centre - tgt
        dirs += 0.3 * np.linalg.norm(dirs, axis=1, keepdims=True) * rng.normal(size=tgt.shape)
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        entering = ((solid_angle_sum(tgt - 1e-6 * dirs, tris) < 0.5)
                    & (solid_angle_sum(tgt + 1e-6 * dirs, tris) > 0.5))
        assert entering.mean() > 0.7  # most do; the noise tips some past a sharp corner
        tg, dirs = tgt[entering], dirs[entering]
        src = tg - 0.5 * dirs
        t, _, hit = ray_triangles(src, tg - src, tris)
        assert (hit.sum(axis=1) >= 1).all()
        # and one of the hits is the target itself: t = 1 in units of |tgt - src| (the
        # target is a float64 lerp on the edge: off it by ~1e-16)
        assert (np.abs(t - 1.0) < 1e-9).any(axis=1).all()


def test_ray_hexahedron_identity_voxel_entry_then_exit():
    R = 4
    occ = np.zeros((R, R, R), bool)
    occ[2, 1, 3] = True
    g = DeformedGrid(VoxelGrid(R, occ), IDENTITY, [0.0])
    rng = np.random.default_rng(404)
    lo, hi = np.array([2, 1, 3]) / R, np.array([3, 2, 4]) / R
    for _ in range(100):
        p = rng.uniform(lo, hi)
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        o = p - d
        t, tri, bary, ent = ray_hexahedron(o, d, g.face_triangles()[0])
        ta, tb = (lo - o) / d, (hi - o) / d
        tn, tf = np.minimum(ta, tb).max(), np.maximum(ta, tb).min()
        # a generic ray hits one triangle on entry, one on exit (2 if through a diagonal)
        assert 2 <= len(t) <= 4 and ent[0] and not ent[-1]
        # slab vs triangles: float64 rounding of different formulas, ~1e-15
        assert abs(t[0] - tn) < 1e-12 and abs(t[-1] - tf) < 1e-12
        assert (np.diff(t) >= 0).all()


# --------------------------------------------------------------------------- segments

def _compare(seg, ref, tol):
    assert len(seg) == len(ref), (len(seg), len(ref))
    for s, r in zip(seg, ref):
        v, t0, t1, etri, xtri, x0, x1, r0, r1 = s
        assert v == r[2]
        assert abs(t0 - r[0]) < tol and abs(t1 - r[1]) < tol
        assert (etri // 2 % 6 if etri >= 0 else -1) == r[3]
        assert (xtri // 2 % 6 if xtri >= 0 else -1) == r[4]
        assert etri < 0 or etri // 12 == v
        np.testing.assert_allclose(r0, r[5], atol=tol)
        np.testing.assert_allclose(r1, r[6], atol=tol)


@pytest.mark.parametrize("affine", [False, True])
def test_segments_match_slabs_on_affine_grids(affine):
    vox = sphere_voxels(8)
    if affine:
        A = np.array([[1.1, 0.2, 0.0], [-0.1, 0.9, 0.15], [0.05, 0.1, 1.3]])
        b = np.array([0.1, -0.05, 0.2])
    else:
        A, b = np.eye(3), np.zeros(3)
    g = DeformedGrid(vox, Affine(A, b), [0.0])
    rng = np.random.default_rng(505 + affine)
    o, d = random_rays(rng, 60, inside_frac=0.2)
    o = o @ A.T + b  # aim at the deformed object
    total = 0
    for i in range(len(o)):
        tmax = np.inf if i % 3 else 1.2
        seg = brute_force_segments(g, o[i], d[i], 0.0, tmax)
        ref = slab_segments(vox, o[i], d[i], 0.0, tmax, A, b)
        # two float64 computations of the same crossings: ~1e-15; 1e-11 leaves headroom
        _compare(seg, ref, 1e-11)
        np.testing.assert_allclose(seg.x0, o[i] + seg.t0[:, None] * d[i], atol=1e-12)
        total += len(seg)
    assert total > 150


def test_segments_on_twisted_grid_are_continuous_and_consistent():
    vox = sphere_voxels(8)
    g = DeformedGrid(vox, TwistZ(), [1.4])
    rng = np.random.default_rng(606)
    o, d = random_rays(rng, 40)
    R = vox.resolution
    n_links = 0
    for seg in brute_force_segments_many(g, o, d):
        for i in range(len(seg)):
            v = seg.voxel[i]
            lo, hi = vox.occupied[v] / R, (vox.occupied[v] + 1.0) / R
            for r, tri in ((seg.r0[i], seg.entry_tri[i]), (seg.r1[i], seg.exit_tri[i])):
                # rest points lie on the rest face of the entry/exit triangle (barycentric
                # map on an axis-aligned rest face: exact up to ~1e-16)
                assert (r >= lo - 1e-12).all() and (r <= hi + 1e-12).all()
                f = tri % 12 // 2
                plane = (lo, hi)[f % 2][f // 2]
                assert abs(r[f // 2] - plane) < 1e-12
            assert seg.t1[i] > seg.t0[i]
            if i + 1 < len(seg) and seg.t0[i + 1] - seg.t1[i] < 1e-9:
                # leaving through a face into the neighbour: the neighbour across the exit
                # face, the same deformed and rest point on both sides (shared triangles)
                f = seg.exit_tri[i] % 12 // 2
                assert g.face_neighbors[v, f] == seg.voxel[i + 1]
                assert seg.entry_tri[i + 1] % 12 // 2 == f ^ 1
                np.testing.assert_allclose(seg.t0[i + 1], seg.t1[i], atol=1e-12)
                np.testing.assert_allclose(seg.r0[i + 1], seg.r1[i], atol=1e-12)
                n_links += 1
            elif i + 1 < len(seg):
                assert seg.t0[i + 1] > seg.t1[i]  # segments don't overlap
    assert n_links > 50


def test_ray_starting_inside_a_voxel():
    vox = sphere_voxels(8)
    g = DeformedGrid(vox, TwistZ(), [1.0])
    rng = np.random.default_rng(707)
    for _ in range(10):
        occ = rng.integers(vox.n_occupied)
        uvw = rng.uniform(0.2, 0.8, 3)
        o = g.point([occ], uvw[None])[0]
        d = rng.normal(size=3)
        seg = brute_force_segments(g, o, d)
        assert seg.voxel[0] == occ and seg.entry_tri[0] == -1 and seg.t0[0] == 0.0
        # r0 inverts the voxel's trilinear map (Newton to ~1e-16)
        np.testing.assert_allclose(seg.r0[0], (vox.occupied[occ] + uvw) / 8, atol=1e-10)
        assert seg.exit_tri[0] // 12 == occ
        # finite tmax inside the same voxel: one segment, exit -1, t1 = tmax
        seg2 = brute_force_segments(g, o, d, 0.0, 1e-4)
        assert len(seg2) == 1 and seg2.exit_tri[0] == -1 and seg2.t1[0] == 1e-4


def test_grazing_rays_through_corners_and_edges():
    R = 4
    occ = np.zeros((R, R, R), bool)
    occ[1, 1, 1] = True
    g = DeformedGrid(VoxelGrid(R, occ), IDENTITY, [0.0])
    c = np.array([0.25, 0.25, 0.25])  # the voxel's lowest corner
    # touches the corner only: no segment
    d = np.array([1.0, -1.0, 0.3])
    assert len(brute_force_segments(g, c - d, d)) == 0
    # touches the edge x = y = 0.25 only: no segment
    e = np.array([0.25, 0.25, 0.3])
    d = np.array([1.0, -1.0, 0.1])
    assert len(brute_force_segments(g, e - d, d)) == 0
    # enters exactly through a corner along the main diagonal: one full-diagonal segment
    d = np.ones(3)
    s = brute_force_segments(g, c - d, d)
    assert len(s) == 1
    # corner to opposite corner: sqrt(3)/4, up to float64 rounding
    assert abs((s.t1[0] - s.t0[0]) - np.sqrt(3) / 4) < 1e-12
    np.testing.assert_allclose(s.r0[0], c, atol=1e-15)
    np.testing.assert_allclose(s.r1[0], c + 0.25, atol=1e-15)
    # deterministic
    s2 = brute_force_segments(g, c - d, d)
    assert s2.entry_tri.tolist() == s.entry_tri.tolist()


def test_inverted_grids_and_bad_rays_raise():
    class Fold:
        def forward(self, x, theta):
            x = np.array(x, float)
            x[..., 0] = np.where(x[..., 0] <= 0.5, x[..., 0], 1.0 - x[..., 0])
            return x

        def jacobian(self, x, theta):
            raise NotImplementedError

    vox = sphere_voxels(8)
    g = DeformedGrid(vox, Fold(), [0.0], allow_inverted=True)
    o, d = np.array([-1.0, 0.5, 0.5]), np.array([1.0, 0.01, 0.02])
    with pytest.raises(ValueError, match="inverted voxels"):
        brute_force_segments(g, o, d)
    s = brute_force_segments(g, o, d, inverted="skip")
    assert len(s) > 0 and not g.inverted[s.voxel].any()
    with pytest.raises(ValueError, match="zero or non-finite"):
        brute_force_segments(g, o, np.zeros(3), inverted="skip")
    with pytest.raises(ValueError, match="tmin <= tmax"):
        brute_force_segments(g, o, d, 1.0, 0.5, inverted="skip")
