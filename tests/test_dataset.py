"""Training data (nif_cl.training.dataset): targets against the device ground truth on the same
segments, the windows inference meets, ray kinds, resumed long rays, the memory budget and
bad input.  Seeded; R = 16 on the bundled default scene under a twist; a few seconds."""
import numpy as np
import pytest

from nif_cl import data
from nif_cl.geometry import deform
from nif_cl.training.dataset import (DatasetConfig, MemoryBudgetError, SampleGenerator, Samples,
                            deformed_bounds, sample_poses)
from nif_cl.rt.ground_truth import GroundTruth
from nif_cl.rt.traverse import Traverser
from nif_cl.geometry.voxelize import voxelize

R = 16


@pytest.fixture(scope="module")
def scene():
    mesh, _ = data.load("default").normalized(R)
    return mesh, voxelize(mesh, R), deform.Twist()


def retrace(vox, fam, s, S=256):
    """The generated rays traced again in one pass with room for every segment."""
    r = s.rays
    tr = Traverser(vox, max_segments=S).set_poses(fam, s.thetas)
    seg = tr.traverse(r["origins"], r["directions"], r["tmin"], np.inf,
                      r["pose_ids"].astype(np.int32))
    assert not seg.overflow.any()
    return tr, seg


@pytest.mark.parametrize("K,spaces,S", [(1, ("rest", "rest"), 32),
                                        (2, ("deformed", "deformed"), 4),
                                        (3, ("rest", "deformed"), 32)])
def test_targets_equal_ground_truth_on_same_segments(scene, K, spaces, S):
    """Every sample is window (ray, w) of the rays traced again, its inputs are that
    window's rest points, its targets that window's GroundTruth; and the windows of each
    ray are exactly 0..w_hit (all of them on a ray without a hit).  S=4 with K=2 forces
    resumed traversals (the generator's slots run out), which must give the same windows."""
    mesh, vox, fam = scene
    cfg = DatasetConfig(max_segments=S)
    gen = SampleGenerator(voxels=vox, mesh=mesh, deformation=fam, K=K,
                          distance_space=spaces[0], normal_space=spaces[1], config=cfg)
    rng = np.random.default_rng(100 + K)
    th, _ = sample_poses(fam, 3, rng, gen.traverser)
    s = gen.generate(th, 3000, rng)
    if S == 4:
        assert s.stats["resumes"] > 0
    tr, seg = retrace(vox, fam, s)
    gt = GroundTruth(vox, mesh)
    full = gt.compute(seg, 0, None, albedo=False)
    count = seg.count.astype(np.int64)
    nwin = -(-count // K)
    w_last = np.where(full.hit, full.k // K, nwin - 1)
    # the window set: windows 0..w_last of every ray with segments, each once (resumed
    # passes append their windows after the first pass's: compare in (ray, window) order)
    order = np.lexsort((s.window, s.ray_ids))
    want_rays = np.repeat(np.arange(count.size), np.where(count > 0, w_last + 1, 0))
    assert np.array_equal(s.ray_ids[order], want_rays)
    want_win = np.concatenate([np.arange(c) for c in np.where(count > 0, w_last + 1, 0)])
    assert np.array_equal(s.window[order], want_win)
    # same kernel on the same float32 segments: bit-identical values expected
    n_hit_checked = 0
    for w in np.unique(s.window):
        rows = np.flatnonzero(s.window == w)
        rays = s.ray_ids[rows]
        g = gt.compute(seg, w * K, K, albedo=True)
        assert np.array_equal(s.hit[rows], g.hit[rays])
        slots = w * K + np.arange(K)
        valid = slots[None, :] < count[rays][:, None]
        assert np.array_equal(s.flags[rows].astype(bool), valid)
        assert np.array_equal(s.valid[rows].astype(bool), np.repeat(valid, 2, axis=1))
        r0 = np.where(valid[..., None], seg.r0[rays][:, np.minimum(slots, 255)], 0)
        r1 = np.where(valid[..., None], seg.r1[rays][:, np.minimum(slots, 255)], 0)
        assert np.array_equal(s.points[rows][:, 0::2], r0.astype(np.float32))
        assert np.array_equal(s.points[rows][:, 1::2], r1.astype(np.float32))
        assert (s.pose_ids[rows] == s.rays["pose_ids"][rays]).all()
        h = g.hit[rays]
        hr = rays[h]
        tg = s.targets[rows][h]
        dist = g.D_rest if spaces[0] == "rest" else g.D
        nrm = g.n_rest if spaces[1] == "rest" else g.n_def
        assert np.array_equal(tg[:, 1], dist[hr])
        assert np.array_equal(tg[:, 2:5], nrm[hr])
        assert np.array_equal(tg[:, 5:8], g.albedo[hr].astype(np.float32))
        assert np.array_equal(s.labels[rows][h], g.material[hr])
        assert (s.labels[rows][~h] == -1).all()
        n_hit_checked += int(h.sum())
    assert n_hit_checked == int(s.hit.sum()) > 300


def test_ray_kinds_and_secondary_rays_start_inside(scene):
    mesh, vox, fam = scene
    cfg = DatasetConfig(outside_fraction=0.5, secondary_fraction=0.3, interior_fraction=0.2)
    gen = SampleGenerator(voxels=vox, mesh=mesh, deformation=fam, K=1, config=cfg)
    rng = np.random.default_rng(7)
    th, _ = sample_poses(fam, 2, rng, gen.traverser)
    n = 4000
    s = gen.generate(th, n, rng)
    r = s.rays
    kind = r["kind"]
    assert np.bincount(kind, minlength=3).tolist() == [2000, 1200, 800]
    assert set(np.unique(s.kind)) == {0, 1, 2}        # every kind reaches the samples
    np.testing.assert_allclose(np.linalg.norm(r["directions"], axis=1), 1.0, atol=1e-12)
    lo, hi = deformed_bounds(fam, th, gen.traverser.rest_corners)
    p = r["pose_ids"]
    o = r["origins"]
    inside_box = ((o >= lo[p]) & (o <= hi[p])).all(axis=1)
    assert not inside_box[kind == 0].any()             # outside-in: on a sphere around it
    assert inside_box[kind == 2].all()                 # interior: inside the bounds
    # secondary: exact surface points: mapped back to rest space they lie on the mesh
    sec = np.flatnonzero(kind == 1)
    import igl
    rest = np.concatenate([fam.inverse(o[sec][p[sec] == b], th[b]) for b in range(2)])
    order = np.concatenate([sec[p[sec] == b] for b in range(2)])
    d2 = igl.point_mesh_squared_distance(rest, mesh.vertices, mesh.faces)[0]
    # twist inverse is closed form (float64): ~1e-15 units from the triangle
    assert np.sqrt(d2).max() < 1e-9
    assert np.allclose(r["tmin"][order], cfg.secondary_tmin_voxels / R)
    # ... and start inside the grid: the first segment begins at tmin.  Measured 98 % on
    # these seeds (an exact surface point can lie just outside the trilinear hexahedra
    # where the neighbouring voxel is empty); 95 % leaves room
    tr, seg = retrace(vox, fam, s)
    starts = (seg.count[sec] > 0) & np.isclose(seg.t0[sec, 0], r["tmin"][sec], rtol=0,
                                               atol=1e-6)
    assert starts.mean() > 0.95
    # outside-in rays never start inside
    out = np.flatnonzero(kind == 0)
    assert not np.isclose(seg.t0[out, 0], 0.0, atol=1e-6, rtol=0).any()


def test_memory_budget_batches_and_limits(scene):
    mesh, vox, fam = scene
    big = SampleGenerator(voxels=vox, mesh=mesh, deformation=fam, K=2,
                          config=DatasetConfig(memory_budget_mb=256))
    small_cfg = DatasetConfig(memory_budget_mb=2.0)
    small = SampleGenerator(voxels=vox, mesh=mesh, deformation=fam, K=2, config=small_cfg)
    th = fam.sample(2, 5)
    a = big.generate(th, 3000, np.random.default_rng(3))
    b = small.generate(th, 3000, np.random.default_rng(3))
    assert a.stats["device_batches"] == 1 and b.stats["device_batches"] > 1
    # a quarter of the budget for one device batch, the rest for samples
    batch, sample_bytes = small.budget()
    assert batch * small.working_bytes_per_ray() <= 2.0 * 2 ** 20 / 4
    assert b.nbytes <= sample_bytes
    # batching does not change the data
    for name in Samples._ARRAYS:
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    with pytest.raises(MemoryBudgetError, match="memory_budget_mb"):
        small.generate(th, 40000, np.random.default_rng(3))
    with pytest.raises(MemoryBudgetError, match="too small"):
        SampleGenerator(voxels=vox, mesh=mesh, deformation=fam,
                        config=DatasetConfig(memory_budget_mb=1e-4)).budget()


def test_same_seed_same_samples_and_window_proportions(scene):
    mesh, vox, fam = scene
    gen = SampleGenerator(voxels=vox, mesh=mesh, deformation=fam, K=1)
    th = fam.sample(4, 9)
    a = gen.generate(th, 2000, np.random.default_rng(11))
    b = gen.generate(th, 2000, np.random.default_rng(11))
    c = gen.generate(th, 2000, np.random.default_rng(12))
    for name in Samples._ARRAYS:
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert not np.array_equal(a.points[:100], c.points[:100])
    # the later windows are there, in decreasing numbers (each ray contributes windows
    # 0..w_hit, so count(w) is the number of rays still unresolved at window w)
    cnt = np.bincount(a.window)
    assert cnt.size > 4 and (np.diff(cnt) <= 0).all()
    assert cnt[0] == a.stats["rays_with_segments"]
    assert a.hit.sum() == a.stats["rays_hit"]


def test_bad_input(scene):
    mesh, vox, fam = scene
    with pytest.raises(ValueError, match="sum to 1"):
        DatasetConfig(outside_fraction=0.5)
    with pytest.raises(ValueError, match="rays_per_chunk"):
        DatasetConfig(rays_per_chunk=0)
    with pytest.raises(ValueError, match="unknown DatasetConfig"):
        DatasetConfig.from_dict({"bogus": 1})
    assert DatasetConfig.from_json(DatasetConfig().to_json()) == DatasetConfig()
    gen = SampleGenerator(voxels=vox, mesh=mesh, deformation=fam)
    with pytest.raises(ValueError, match="thetas must be"):
        gen.generate(np.zeros((2, 3)), 10, 0)
    with pytest.raises(ValueError, match="n_rays"):
        gen.generate(np.zeros((1, 1)), 0, 0)
    with pytest.raises(TypeError, match="Generator"):
        gen.generate(np.zeros((1, 1)), 10, "seed")
    with pytest.raises(ValueError, match="needs a model"):
        SampleGenerator(voxels=vox)


def test_grazing_rays_pass_the_surface_near_tangentially():
    """DatasetConfig.grazing_fraction: that fraction of the outside-in rays passes an exact
    deformed surface point at an angle to its tangent plane within grazing_max_deg, heading
    into the surface, from an origin at least half a bounds diagonal before it; with the
    default 0 the rays are the same draws as before."""
    from nif_cl.training.dataset import _surface_points, _triangle_sampler, sample_rays

    mesh, _ = data.load("default").normalized(16)
    fam = deform.Twist()
    th = np.array([[0.6]])
    lo, hi = mesh.vertices.min(0)[None], mesh.vertices.max(0)[None]
    cfg0 = DatasetConfig()
    cfg = DatasetConfig(grazing_fraction=0.5, grazing_max_deg=5.0)
    counts, pid = (400, 0, 0), np.zeros(400, np.int64)
    a = sample_rays(counts, pid, fam, th, (lo, hi), mesh, 16, np.random.default_rng(1), cfg0)
    b = sample_rays(counts, pid, fam, th, (lo, hi), mesh, 16, np.random.default_rng(1), cfg)
    np.testing.assert_array_equal(a[0][:200], b[0][:200])      # the first half: unchanged
    o, d = b[0][200:], b[1][200:]
    # replay the grazing draws: after the outside-in draws, the surface points come first
    rng = np.random.default_rng(1)
    sample_rays(counts, pid, fam, th, (lo, hi), mesh, 16, rng, cfg0)
    x, nd = _surface_points(200, pid[:200], fam, th, mesh, rng, _triangle_sampler(mesh))
    nd /= np.linalg.norm(nd, axis=1, keepdims=True)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    # each ray passes through its surface point: x - o parallel to d, at distance >= diag/2
    v = x - o
    s = (v * d).sum(1)
    np.testing.assert_allclose(v - s[:, None] * d, 0.0, atol=1e-9)
    assert (s >= 0.5 * np.linalg.norm(hi - lo) - 1e-9).all()
    ang = np.degrees(np.arcsin(-(d * nd).sum(1)))
    assert (ang >= -1e-9).all() and (ang <= 5.0 + 1e-9).all()      # into the surface, < 5°
    with pytest.raises(ValueError, match="grazing_fraction must be a number in"):
        DatasetConfig(grazing_fraction=1.5)


def test_inside_rays_start_just_below_the_surface():
    """DatasetConfig.inside_fraction: that fraction of the interior rays starts at an exact
    deformed surface point moved inward along its normal by at most inside_depth_voxels; the
    other rays are the same draws as with the default 0."""
    from nif_cl.training.dataset import _surface_points, _triangle_sampler, sample_rays

    R = 16
    mesh, _ = data.load("default").normalized(R)
    fam = deform.Twist()
    th = np.array([[0.6]])
    lo, hi = mesh.vertices.min(0)[None], mesh.vertices.max(0)[None]
    cfg0 = DatasetConfig()
    cfg = DatasetConfig(inside_fraction=0.5, inside_depth_voxels=1.5)
    counts, pid = (0, 0, 300), np.zeros(300, np.int64)
    a = sample_rays(counts, pid, fam, th, (lo, hi), mesh, R, np.random.default_rng(2), cfg0)
    b = sample_rays(counts, pid, fam, th, (lo, hi), mesh, R, np.random.default_rng(2), cfg)
    np.testing.assert_array_equal(a[0][:150], b[0][:150])
    rng = np.random.default_rng(2)
    sample_rays(counts, pid, fam, th, (lo, hi), mesh, R, rng, cfg0)
    x, nd = _surface_points(150, pid[:150], fam, th, mesh, rng, _triangle_sampler(mesh))
    nd /= np.linalg.norm(nd, axis=1, keepdims=True)
    v = x - b[0][150:]                       # from the origin up to its surface point
    depth = (v * nd).sum(1)
    np.testing.assert_allclose(v - depth[:, None] * nd, 0.0, atol=1e-12)   # along the normal
    assert (depth >= 0).all() and (depth <= 1.5 / R + 1e-12).all()
    np.testing.assert_allclose(np.linalg.norm(b[1], axis=1), 1.0, atol=1e-12)
    with pytest.raises(ValueError, match="inside_fraction must be a number in"):
        DatasetConfig(inside_fraction=-0.1)
