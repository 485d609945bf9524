"""Linearized ground truth along segments (cl/ground_truth.cl) against its float64 twin,
the exact tracer (identity and affine poses, where the linearization is exact), windows
and bad input.  Seeded; runs in a few seconds."""
import numpy as np
import pytest

from nif_cl import data
from nif_cl.geometry import deform
from nif_cl.rt.ground_truth import GroundTruth
from nif_cl.reference import ground_truth as rg
from nif_cl.rt.trace import TriangleTracer, trace_reference
from nif_cl.rt.traverse import Traverser
from nif_cl.geometry.voxelize import voxelize

R = 16


@pytest.fixture(scope="module")
def scene():
    """The bundled procedural scene (4 materials, vertex colours) in the rest cube."""
    mesh, _ = data.load("default").normalized(R)
    vox = voxelize(mesh, R)
    return mesh, vox


def outside_rays(lo, hi, n, rng):
    c = 0.5 * (lo + hi)
    rad = 0.5 * np.linalg.norm(hi - lo)
    o = rng.normal(size=(n, 3))
    o = c + 1.3 * rad * o / np.linalg.norm(o, axis=1, keepdims=True)
    d = c + rng.uniform(-0.45, 0.45, (n, 3)) * (hi - lo) - o
    return o, d


def twin(seg, tr, vox, mesh, ws=0, K=None):
    VC = tr.voxel_corners.get().reshape(tr.n_poses, tr.n_occupied, 8, 3).astype(np.float64)
    return rg.ground_truth_reference(seg.voxel, seg.t0, seg.t1, seg.r0, seg.r1, seg.count,
                                     seg.pose_ids, VC, vox, mesh, ws, K)


def angle_deg(a, b):
    """Angle between rows, accurate for tiny angles (atan2 of |a x b| and a.b in float64;
    arccos of a float32 dot would read a 6e-8 norm error as 0.02 degrees)."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1),
                                 np.einsum("ij,ij->i", a, b)))


@pytest.mark.parametrize("ws,K", [(0, None), (0, 1), (2, 3), ("per-ray", 2)])
def test_kernel_equals_twin(scene, ws, K):
    mesh, vox = scene
    fam = deform.LinearBlendSkinning()
    thetas = np.array([[0.2, 0.5, -0.6], [-0.3, -0.4, 0.8]])
    tr = Traverser(vox, max_segments=48).set_poses(fam, thetas)
    rng = np.random.default_rng(21)
    lo, hi = np.array([-0.2] * 3), np.array([1.2] * 3)
    o, d = outside_rays(lo, hi, 20_000, rng)
    pose = rng.integers(0, 2, o.shape[0])
    seg = tr.traverse(o, d, pose_ids=pose)
    if ws == "per-ray":
        ws = rng.integers(0, 4, o.shape[0])
    gt = GroundTruth(vox, mesh)
    res = gt.compute(seg, window_start=ws, K=K)
    ref = twin(seg, tr, vox, mesh, ws, K)
    assert res.hit.sum() > 300
    # the same segments in, float32 vs float64 triangle tests: a ray decides differently
    # only within ~1e-7 of a triangle edge; none of these seeded rays does
    assert np.array_equal(res.hit, ref["hit"])
    h = res.hit
    assert np.array_equal(res.k[h], ref["k"][h])
    assert np.array_equal(res.tri[h], ref["tri"][h])
    assert np.array_equal(res.material[h], ref["material"][h])
    assert (res.k[~h] == -1).all() and (res.tri[~h] == -1).all() and np.isinf(res.t[~h]).all()
    # s is relative to the chord (about a voxel, 1/16): a float32 t error of 1e-6 is an s
    # error of 2e-5; grazing chords amplify it: 2e-4
    np.testing.assert_allclose(res.s[h], ref["s"][h], atol=2e-4, rtol=0)
    # t, D, D_rest: float32 sums of a few terms of size <= 3: 4e-6
    for f in ("t", "D", "D_rest"):
        np.testing.assert_allclose(getattr(res, f)[h], ref[f][h], atol=4e-6, rtol=0)
    # normals: interpolated with the barycentrics (error 1e-5, see below) between vertex
    # normals up to ~90 degrees apart on this scene's sharp edges: 1e-5 x pi/2 rad = 1e-3
    # degrees, plus float32 normalization and the cofactor product; allow 5e-3 degrees
    assert angle_deg(res.n_rest[h], ref["n_rest"][h]).max() < 5e-3
    assert angle_deg(res.n_def[h], ref["n_def"][h]).max() < 5e-3
    # barycentrics: float32 edge functions over the float32 det: 1e-5; a chord nearly in
    # the triangle's plane has a small det that amplifies it (as for s): 99 % within 1e-5,
    # all within 1e-3.  The albedo interpolates vertex colours in [0, 1] with them: same.
    for a, b in ((res.bary[h], ref["bary"][h]), (res.albedo[h], ref["albedo"][h])):
        err = np.abs(a - b).max(axis=1)
        assert np.quantile(err, 0.99) <= 1e-5 and err.max() <= 1e-3, err.max()
    assert len(np.unique(res.material[h])) > 1


def test_identity_equals_exact_tracer(scene):
    """Undeformed: the rest chords are the ray itself, so the first hit over the segments is
    the mesh's first hit (every surface point lies in an occupied voxel)."""
    mesh, vox = scene
    tr = Traverser(vox, max_segments=64).set_pose(deform.Identity(), [])
    rng = np.random.default_rng(22)
    o, d = outside_rays(np.zeros(3), np.ones(3), 20_000, rng)
    seg = tr.traverse(o, d)
    assert not seg.overflow.any()
    res = GroundTruth(vox, mesh).compute(seg)
    ex = TriangleTracer(mesh.vertices, mesh.faces)
    t, tri, bary = ex.intersect(seg.origins, seg.directions)
    hit_ex = tri >= 0
    assert hit_ex.sum() > 3000
    # a float32 ray within ~1e-7 of a shared triangle edge may pick the neighbour triangle
    # (same t); the hit/miss decision is the same except for rays grazing the silhouette:
    # allow 1e-4 of the rays
    assert (res.hit != hit_ex).mean() <= 1e-4
    both = res.hit & hit_ex
    # t: float32 chord parameter s times a chord of <= 0.2, plus t0: 1e-5
    np.testing.assert_allclose(res.t[both], t[both], atol=1e-5, rtol=0)
    assert (res.tri[both] == tri[both]).mean() > 0.999
    np.testing.assert_allclose(res.D[both], res.t[both] - seg.t0[both, 0], atol=1e-6, rtol=0)
    # undeformed, the rest chords are the segments, so D_rest is the segments' length up to
    # the hit: D without the empty gaps between occupied runs.  The kernel sums chord lengths
    # of float32 rest points from the face-barycentric map (~1e-6 each), not t1 - t0, over
    # up to ~30 segments: 3e-5
    hb = np.flatnonzero(both)
    kk = res.k[hb]
    lens = seg.t1 - seg.t0
    expect = np.array([lens[i, :k].sum() for i, k in zip(hb, kk)]) + res.t[hb] - seg.t0[hb, kk]
    np.testing.assert_allclose(res.D_rest[hb], expect, atol=3e-5, rtol=0)
    gaps = seg.t0[hb, 0] + np.array([lens[i, :k].sum() for i, k in zip(hb, kk)]) < seg.t0[hb, kk] - 1e-3
    assert gaps.any()   # some rays cross empty space before the hit: D_rest < D there
    assert (res.D_rest[hb][gaps] < res.D[hb][gaps] - 1e-3).all()
    refn = trace_reference(mesh, deform.Identity(), [], seg.origins, seg.directions)
    same = both & (res.tri == refn.tri)
    # float32 barycentrics (1e-5; grazing chords up to 1e-3) between vertex normals up to
    # 90 degrees apart: 99 % within 1e-3 degrees, all within 0.1 degrees
    for n in (res.n_rest, res.n_def):
        err = angle_deg(n[same], refn.normal[same])
        assert np.quantile(err, 0.99) < 1e-3 and err.max() < 0.1, err.max()
    # vertex colours in [0, 1] interpolated with the same barycentrics: as above, 99 % within
    # 1e-5, all within 1e-3
    err = np.abs(res.albedo[same] - refn.albedo[same]).max(axis=1)
    assert np.quantile(err, 0.99) <= 1e-5 and err.max() <= 1e-3, err.max()
    assert np.array_equal(res.material[same], refn.material[same])


def test_affine_pose_is_exact(scene):
    """For an affine deformation the trilinear map is exact, so the linearized ground truth
    is the exact deformed answer: t, triangle and deformed normal."""
    mesh, vox = scene
    fam = deform.Stretch(axis="x")
    th = np.array([1.7])
    tr = Traverser(vox, max_segments=64).set_pose(fam, th)
    rng = np.random.default_rng(23)
    lo = fam.forward(np.zeros((1, 3)), th)[0]
    hi = fam.forward(np.ones((1, 3)), th)[0]
    o, d = outside_rays(lo, hi, 20_000, rng)
    seg = tr.traverse(o, d)
    res = GroundTruth(vox, mesh).compute(seg)
    ex = trace_reference(mesh, fam, th, seg.origins, seg.directions)
    assert ex.hit.sum() > 3000
    assert (res.hit != ex.hit).mean() <= 1e-4   # silhouette-grazing rays, as above
    both = res.hit & ex.hit
    np.testing.assert_allclose(res.t[both], ex.t[both], atol=2e-5, rtol=0)
    same = both & (res.tri == ex.tri)
    assert same.mean() > 0.99 * both.mean()
    # the exact tracer transforms each vertex normal by J^{-T}, normalizes, then interpolates;
    # the ground truth interpolates the rest normal and then transforms (docs/design.md §8).  Where the
    # vertex normals of the triangle differ the two differ by a few degrees (normalizing
    # before vs after reweights them), so compare with the second rule applied to the exact
    # hit's barycentrics: float32 barycentrics (1e-5, grazing chords up to 1e-3 as in the
    # twin test) between vertex normals up to 90 degrees apart: 99 % within 5e-3 degrees,
    # all within 0.1 degrees
    vn = mesh.vertex_normals[mesh.faces[ex.tri[same]]]          # (m, 3, 3)
    n_rest = np.einsum("mj,mjc->mc", ex.bary[same], vn)
    J = fam.jacobian(mesh.vertices[:1], th)[0]                   # constant for a stretch
    n_def = n_rest @ np.linalg.inv(J)                            # rows: (J^{-T} n)^T
    err = angle_deg(res.n_def[same], n_def)
    assert np.quantile(err, 0.99) < 5e-3 and err.max() < 0.1, err.max()
    # and against the exact tracer's rule: flat triangles (equal vertex normals) agree exactly
    flat = np.abs(vn - vn[:, :1]).max(axis=(1, 2)) < 1e-9
    assert flat.sum() > 100
    assert angle_deg(res.n_def[same][flat], ex.normal[same][flat]).max() < 1e-3
    # the stretch changes lengths: the rest distance is not the deformed one
    assert np.abs(res.D_rest[both] - res.D[both]).max() > 1e-2


def test_window_distances_are_relative_to_the_window(scene):
    mesh, vox = scene
    tr = Traverser(vox, max_segments=64).set_pose(deform.Twist(), [1.2])
    rng = np.random.default_rng(24)
    o, d = outside_rays(np.full(3, -0.3), np.full(3, 1.3), 10_000, rng)
    seg = tr.traverse(o, d)
    gt = GroundTruth(vox, mesh)
    full = gt.compute(seg)
    h = np.flatnonzero(full.hit)
    k = full.k[h]
    # the window that starts at the hit's segment, one segment long
    win = gt.compute(seg, window_start=np.where(full.hit, np.maximum(full.k, 0), 0), K=1)
    assert win.hit[h].all() and (win.k[h] == 0).all()
    assert np.array_equal(win.tri[h], full.tri[h])
    # same absolute t; D and D_rest restart at the window's first segment (float32: 2e-6)
    np.testing.assert_allclose(win.t[h], full.t[h], atol=0, rtol=0)
    np.testing.assert_allclose(win.D[h], full.D[h] - (seg.t0[h, k] - seg.t0[h, 0]), atol=2e-6)
    chords = np.linalg.norm(seg.r1 - seg.r0, axis=2)
    before = np.array([chords[i, :kk].sum() for i, kk in zip(h, k)])
    np.testing.assert_allclose(win.D_rest[h], full.D_rest[h] - before, atol=4e-6)
    # a window past the hit misses it; past the segments misses everything
    after = gt.compute(seg, window_start=seg.count, K=2)
    assert not after.hit.any()
    assert np.isinf(after.D).all() and (after.material == -1).all()


def test_bad_input(scene):
    mesh, vox = scene
    tr = Traverser(vox).set_pose(deform.Twist(), [0.5])
    o, d = outside_rays(np.zeros(3), np.ones(3), 100, np.random.default_rng(25))
    seg = tr.traverse(o, d)
    gt = GroundTruth(vox, mesh)
    with pytest.raises(ValueError, match="window_start"):
        gt.compute(seg, window_start=-1)
    with pytest.raises(ValueError, match="negative"):
        gt.compute(seg, window_start=np.full(seg.n, -2))
    with pytest.raises(ValueError, match="K must be"):
        gt.compute(seg, K=0)
    with pytest.raises(TypeError, match="Segments"):
        gt.compute({"voxel": 1})
    other, _ = data.load("teapot").normalized(R)
    with pytest.raises(ValueError, match="triangles"):
        GroundTruth(vox, other)
    tr.set_pose(deform.Twist(), [0.7])
    with pytest.raises(ValueError, match="poses changed"):
        gt.compute(seg)
