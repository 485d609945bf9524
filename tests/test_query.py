"""The query engine (nif_cl.model.query.QueryEngine, cl/query.cl) against its float64 twin, the
host-window path (nif_cl.reference.query.query_windows: Traverser segments, host windows,
NeuralField.infer, float64 reconstruction and J^-T normals): the windows query_advance
writes are exactly the traversal's segments (K = 1, 2, 3); Model.trace / occluded equal the
twin (both distance and normal spaces, tmin/tmax, the float path within float32 rounding);
pooled buffers reused across queries of other sizes and poses; the step guard reported;
two threads sharing a model.  Seeded; R = 16 on the bundled default scene."""
import numpy as np
import pytest

from nif_cl import data
from nif_cl.geometry import deform
from nif_cl.training.dataset import DatasetConfig, deformed_bounds, kind_counts, sample_rays
from nif_cl.model.model import Model, preset
from nif_cl.model.query import QueryEngine
from nif_cl.reference import query as refq
from nif_cl.reference import windows as ref
from nif_cl.rt.traverse import Traverser
from nif_cl.rt.windows import Windows, enumerate_windows
from conftest import require

R = 16


@pytest.fixture(scope="module")
def mesh():
    return data.load("default")


@pytest.fixture(scope="module", params=[2, 3])
def model(mesh, request):
    """K = 2 and 2 traversal slots: one window per traversal, then resumed rays.  An
    untrained network answers (nearly) the same everywhere, because its hash tables start
    at +-1e-4; tables drawn in +-3 make its answers depend on the points: seed 2 then says
    "hit" on ~4 % of the rays (most walk all their windows), seed 3 on ~70 %."""
    m = Model(mesh, deform.Twist(), preset("proposed", resolution=R, segments_per_query=2,
                                           max_segments=2), seed=request.param)
    p = m.field.get_params()
    b = m.field.layout["encoding"]
    p[b.offset:b.end] = np.random.default_rng(8).uniform(-3.0, 3.0, b.size)
    m.field.set_params(p)
    return m


def rays_for(model, theta, n, rng, mix=(0.5, 0.25, 0.25)):
    th = np.atleast_2d(theta)
    b = deformed_bounds(model.deformation, th, model.traverser().rest_corners)
    cfg = DatasetConfig(outside_fraction=mix[0], secondary_fraction=mix[1],
                        interior_fraction=mix[2])
    o, d, tmin, _ = sample_rays(kind_counts(n, cfg.fractions), np.zeros(n, np.int64),
                                model.deformation, th, b, model.mesh, R, rng, cfg)
    return o, d, tmin


class HostOnly:
    """The same network, reachable only through the host API ``infer``: the query engine then
    sends each iteration's inputs to the host and its outputs back."""

    def __init__(self, field):
        self.field = field

    def infer(self, points, valid=None, flags=None):
        return self.field.infer(points, valid, flags)



class Recorder:
    """A network oracle that says "miss" to every window (so every window of every ray is
    walked) and records the inputs it is shown."""

    def __init__(self, K):
        self.rows = []
        self.K = K

    def infer(self, points, valid=None, flags=None):
        m = points.shape[0]
        self.rows.append(np.concatenate([points.reshape(m, -1), valid.reshape(m, -1),
                                         flags.reshape(m, -1)], axis=1).astype(np.float64))
        z = np.zeros(m, np.float32)
        return {"hit_probability": z, "distance": z, "normal": np.zeros((m, 3), np.float32),
                "albedo": np.zeros((m, 3), np.float32), "material": np.zeros(m, np.int32)}


def _sorted_rows(a):
    return a[np.lexsort(a.T[::-1])]


def _ref_query(model, o, d, theta, tmin=0.0, tmax=np.inf, shade=True):
    """The float64 twin on the model's traverser, rays as Model.trace prepares them."""
    oo, dd, t0, t1 = model._rays(o, d, tmin, tmax)
    tr = model.set_pose(theta)
    cfg = model.config
    return refq.query_windows(tr, model.field, model.K, cfg.distance_space, cfg.normal_space,
                              oo, dd, t0, t1, shade=shade)


def _assert_same(a, b, tol=0.0, what=""):
    """hit, albedo, material exactly equal; t and normal within ``tol`` (absolute)."""
    assert np.array_equal(a["hit"], b["hit"]), what
    for k in ("albedo", "material"):
        if k in a:
            assert np.array_equal(a[k], b[k]), (what, k)
    assert np.array_equal(np.isinf(a["t"]), np.isinf(b["t"])), what
    h = a["hit"]
    assert np.abs(a["t"][h] - b["t"][h]).max(initial=0.0) <= tol, what
    if "normal" in a:
        assert np.abs(a["normal"] - b["normal"]).max(initial=0.0) <= tol, what


@pytest.mark.parametrize("K", [1, 2, 3])
def test_advance_windows_are_the_traversal_segments(queue, mesh, K):
    """query_advance's windows, iteration after iteration, are exactly Windows.from_segments
    of a one-pass traversal (the same cl/hexahedron.h state machine): compared as multisets
    of rows (points, validity, flags; the engine's row order is the atomic counter's),
    exactly (bit for bit)."""
    m = Model(mesh, deform.Twist(), preset("proposed", resolution=R, segments_per_query=K))
    theta = np.array([2.0])
    rng = np.random.default_rng(30 + K)
    o, d, tmin = rays_for(m, theta, 3000, rng)
    oo, dd, t0, t1 = m._rays(o, d, tmin, np.inf)
    tr = m.set_pose(theta)
    rec = Recorder(K)
    eng = QueryEngine(tr, rec, K, chunk=1024)      # 3 chunks, the last one short
    res = eng.run(oo, dd, t0, t1)
    assert not res["hit"].any()
    got = _sorted_rows(np.concatenate(rec.rows))
    big = Traverser(m.voxels, queue, max_segments=256).set_pose(m.deformation, theta)
    seg = big.traverse(oo, dd, t0, t1)
    assert not seg.overflow.any()
    rays, win = enumerate_windows(seg.count, K)
    want = []
    for w in np.unique(win):
        sel = rays[win == w]
        wnd = Windows.from_segments(seg, sel, w * K, K)
        pts, pv, fl = wnd.inputs()
        n = sel.size
        want.append(np.concatenate([pts.reshape(n, -1), pv.reshape(n, -1),
                                    fl.reshape(n, -1)], axis=1).astype(np.float64))
    want = _sorted_rows(np.concatenate(want))
    assert got.shape == want.shape and np.array_equal(got, want)
    # every window was inferred once, and rays without one never were
    assert eng.last_stats["windows"] == rays.size


def test_engine_equals_host_window_twin(model):
    """Model.trace / occluded (the engine, fp64 reconstruction on PoCL) against the float64
    twin: hit, albedo and material exactly equal; t and normals within 1e-12 (the device
    repeats the host formulas' double operations in order: 0 observed; 1e-12 leaves room for
    a correctly rounded sqrt/division that a device computes differently).  With tmin
    (secondary and interior rays), a finite tmax that cuts hits, chunks of 1100 rays, and the
    engine's host-network path (same answers)."""
    require(None, "fp64")
    rng = np.random.default_rng(21)
    theta = np.array([-1.5])
    o, d, tmin = rays_for(model, theta, 3000, rng)
    a = model.trace(o, d, theta, tmin=tmin, chunk=1100)
    b = _ref_query(model, o, d, theta, tmin=tmin)
    _assert_same(a, b, 1e-12, "trace")
    seg = model.traverser().traverse(o, d, tmin)
    assert 20 < a["hit"].sum() < (seg.count > 0).sum() - 20   # the network decides both ways
    assert model.last_query_stats["chunks"] == 3
    tmax = np.where(a["hit"], a["t"] * 0.999, 2.0)
    c = model.trace(o, d, theta, tmin=tmin, tmax=tmax)
    _assert_same(c, _ref_query(model, o, d, theta, tmin=tmin, tmax=tmax), 1e-12, "tmax")
    assert c["hit"].sum() < a["hit"].sum()
    occ = model.occluded(o, d, theta, tmin=tmin)
    assert np.array_equal(occ, a["hit"])
    assert np.array_equal(occ, _ref_query(model, o, d, theta, tmin=tmin, shade=False)["hit"])
    field = model.field
    model.field = HostOnly(field)
    try:
        e = model.trace(o, d, theta, tmin=tmin)
    finally:
        model.field = field
    _assert_same(a, e, 0.0, "host network")


@pytest.mark.parametrize("spaces", [("deformed", "rest"), ("rest", "deformed"),
                                    ("deformed", "deformed")])
def test_engine_other_spaces(mesh, spaces):
    """The deformed distance space (t = t0_first + D, snapped into a segment) and the
    deformed normal space (the prediction normalized): equal to the twin as above."""
    require(None, "fp64")
    ds, ns = spaces
    m = Model(mesh, deform.Bend(), preset("proposed", resolution=R, segments_per_query=3,
                                          distance_space=ds, normal_space=ns), seed=3)
    p = m.field.get_params()
    b = m.field.layout["encoding"]
    p[b.offset:b.end] = np.random.default_rng(9).uniform(-3.0, 3.0, b.size)
    m.field.set_params(p)
    theta = m.deformation.sample(1, np.random.default_rng(4))[0]
    o, d, tmin = rays_for(m, theta, 2500, np.random.default_rng(5))
    a = m.trace(o, d, theta, tmin=tmin)
    _assert_same(a, _ref_query(m, o, d, theta, tmin=tmin), 1e-12, spaces)
    assert a["hit"].sum() > 50


@pytest.mark.parametrize("threshold", [0.3, 0.7])
def test_engine_hit_threshold(model, threshold):
    """Another decision threshold (QueryEngine(hit_threshold=...), -D QUERY_HIT_THRESHOLD):
    equal to the twin with the same float32 threshold, and it moves the decisions the way
    it should (a lower threshold decides more rays, earlier)."""
    require(None, "fp64")
    rng = np.random.default_rng(23)
    theta = np.array([-1.5])
    o, d, tmin = rays_for(model, theta, 2000, rng)
    oo, dd, t0, t1 = model._rays(o, d, tmin, np.inf)
    tr = model.set_pose(theta)
    cfg = model.config
    eng = QueryEngine(tr, model.field, model.K, cfg.distance_space, cfg.normal_space,
                      hit_threshold=threshold)
    a = eng.run(oo, dd, t0, t1)
    b = refq.query_windows(tr, model.field, model.K, cfg.distance_space, cfg.normal_space,
                           oo, dd, t0, t1, hit_threshold=threshold)
    _assert_same(a, b, 1e-12, f"threshold {threshold}")
    base = model.query_engine().run(oo, dd, t0, t1)
    if threshold < 0.5:
        assert a["hit"].sum() > base["hit"].sum()
    else:
        assert a["hit"].sum() < base["hit"].sum()
    with pytest.raises(ValueError, match="hit_threshold must be a number in"):
        QueryEngine(tr, model.field, model.K, hit_threshold=1.0)


def test_engine_float_path(model):
    """The float32 reconstruction (devices without fp64; forced here): t within 1e-6
    relative + 1e-7 absolute of the twin (a few float32 roundings of values <= ~3), normals
    within 1e-5 (J^-T's products and the normalization in float32); hit decisions equal
    except where the twin's t lies within that tolerance of tmin (none expected here)."""
    rng = np.random.default_rng(22)
    theta = np.array([0.7])
    o, d, tmin = rays_for(model, theta, 2500, rng)
    tr = model.set_pose(theta)
    oo, dd, t0, t1 = model._rays(o, d, tmin, np.inf)
    cfg = model.config
    eng = QueryEngine(tr, model.field, model.K, cfg.distance_space, cfg.normal_space,
                      force_float=True)
    assert not eng.double
    a = eng.run(oo, dd, t0, t1)
    b = refq.query_windows(tr, model.field, model.K, cfg.distance_space, cfg.normal_space,
                           oo, dd, t0, t1)
    tol_t = 1e-6 * np.abs(b["t"]) + 1e-7
    near = b["hit"] & (np.abs(b["t"] - t0) <= tol_t)
    assert np.array_equal(a["hit"] | near, b["hit"] | near)
    h = a["hit"] & b["hit"]
    assert h.sum() > 50
    assert (np.abs(a["t"][h] - b["t"][h]) <= tol_t[h]).all()
    assert np.abs(a["normal"][h] - b["normal"][h]).max() <= 1e-5
    assert np.array_equal(a["material"][h], b["material"][h])


def test_pooled_buffers_reused_across_sizes_and_poses(model):
    """One engine, queries of 5000 (two chunks of 4096), 300, 9000 rays and another pose,
    then the first query again: each equals a fresh engine's answer (exactly), the pool is
    allocated once (at the chunk size) and never again."""
    cfg = model.config
    rng = np.random.default_rng(23)
    poses = [np.array([0.4]), np.array([-1.1])]
    tr = model.set_pose(poses[0])
    eng = QueryEngine(tr, model.field, model.K, cfg.distance_space, cfg.normal_space,
                      chunk=4096)
    cases = []
    for n, pi in ((5000, 0), (300, 0), (9000, 1), (5000, 0)):
        if n == 5000 and cases:
            o, d, tmin, pi = cases[0][:4]
        else:
            o, d, tmin = rays_for(model, poses[pi], n, rng)
        cases.append((o, d, tmin, pi))
        model.set_pose(poses[pi])
        oo, dd, t0, t1 = model._rays(o, d, tmin, np.inf)
        got = eng.run(oo, dd, t0, t1)
        fresh = QueryEngine(tr, model.field, model.K, cfg.distance_space, cfg.normal_space,
                            chunk=4096).run(oo, dd, t0, t1)
        _assert_same(got, fresh, 0.0, (n, pi))
        assert eng.n_allocations == 1 and eng.pool_rays == 4096


def test_step_guard_is_reported(mesh, queue):
    """A traverser with a tiny step guard: the rays it stops are counted (the same rays the
    twin's one-pass traversal flags) and Model.trace warns; they are never dropped silently."""
    m = Model(mesh, deform.Twist(), preset("proposed", resolution=R))
    theta = np.array([1.0])
    m._traverser = Traverser(m.voxels, m.queue, max_segments=m.max_segments, max_steps=3)
    m._pose = None
    o, d, tmin = rays_for(m, theta, 2000, np.random.default_rng(24))
    with pytest.warns(RuntimeWarning, match="step guard"):
        m.trace(o, d, theta, tmin=tmin)
    ref_tr = Traverser(m.voxels, queue, max_segments=256, max_steps=3).set_pose(
        m.deformation, theta)
    oo, dd, t0, t1 = m._rays(o, d, tmin, np.inf)
    want = ref_tr.traverse(oo, dd, t0, t1).guard_hit
    assert 0 < want.sum() == m.last_query_stats["guard"]


def test_two_threads_share_a_model(model):
    """Two threads tracing one model at different poses get exactly the answers of serial
    queries (queries and pose changes are serialized by the model's lock)."""
    import threading

    rng = np.random.default_rng(25)
    poses = [np.array([0.9]), np.array([-0.6])]
    rays = [rays_for(model, p, 4000, rng) for p in poses]
    serial = [model.trace(o, d, p, tmin=tm) for (o, d, tm), p in zip(rays, poses)]
    got = [[None] * 3, [None] * 3]

    def work(i):
        o, d, tm = rays[i]
        for r in range(3):
            got[i][r] = model.trace(o, d, poses[i], tmin=tm, chunk=1500)

    th = [threading.Thread(target=work, args=(i,)) for i in range(2)]
    for t in th:
        t.start()
    for t in th:
        t.join()
    for i in range(2):
        for r in range(3):
            _assert_same(got[i][r], serial[i], 0.0, (i, r))


def test_fast_normals_equal_plain_formula():
    """windows.rest_to_deformed_normal (component arrays, corners summed 0..7) against the
    plain einsum / np.cross formula it replaced (reference.windows): the same float64
    products summed in the same order, so they agree bit for bit; also at clamped local
    coordinates (points on and past the voxel's faces), with zero normals, and through the
    (pose, voxel) form.  Exact equality is the claim (a difference means the results of
    Model.trace's normals changed)."""
    from nif_cl.rt.windows import rest_to_deformed_normal

    rng = np.random.default_rng(17)
    N, m, Rr = 300, 20000, 16
    occ = rng.integers(0, Rr, (N, 3))
    local = np.array([[c & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], float)
    C = (occ[:, None, :] + local[None]) / Rr + rng.normal(0, 0.2 / Rr, (N, 8, 3))
    vox = rng.integers(0, N, m)
    p = (occ[vox] + rng.uniform(-0.1, 1.1, (m, 3))) / Rr     # some outside: uvw clamps
    p[::13, 0] = occ[vox[::13], 0] / Rr                      # exactly on a face
    n = rng.normal(size=(m, 3))
    n[::17] = 0.0
    got = rest_to_deformed_normal(n, vox, p, C, occ, Rr)
    want = ref.rest_to_deformed_normal(n, vox, p, C, occ, Rr)
    assert np.array_equal(got, want)
    assert (got[::17] == 0).all()
    B = np.stack([C, C[::-1]])
    pid = rng.integers(0, 2, m)
    got2 = rest_to_deformed_normal(n, (pid, vox), p, B, occ, Rr)
    CB = B[pid, vox]   # per-hit corners, indexed 0..m-1
    want2 = ref.rest_to_deformed_normal(n, np.arange(m), p, CB, occ[vox], Rr)
    assert np.array_equal(got2, want2)


def test_negative_tmin_hits_behind_the_origin(model):
    """tmin < 0 (the ray extends behind its origin): the answer is that of the ray started at
    o + tmin d with tmin = 0, t shifted by tmin — also for tmin = -1e4, where every ray used
    to miss (the float32 tolerance grew with the cursor).  Hits equal; t within 1e-9
    relative (float64 origin shifts), normals within float32-rounding effects."""
    rng = np.random.default_rng(26)
    theta = np.array([0.5])
    o, d, _ = rays_for(model, theta, 3000, rng, mix=(1.0, 0.0, 0.0))
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    base = model.trace(o, d, theta)
    assert base["hit"].sum() > 100
    for back in (3.0, 1e4, 1e7):
        got = model.trace(o + back * d, d, theta, tmin=-back)
        assert np.array_equal(got["hit"], base["hit"]), back
        h = base["hit"]
        assert np.allclose(got["t"][h] + back, base["t"][h], rtol=1e-9, atol=1e-9 * back), back
        assert np.array_equal(got["material"], base["material"])
        # the shifted origin rounds to another float32 point (1e-7): segments and rest points
        # move by float32 rounding, which this steep random network (tables in +-3) turns
        # into normal differences up to ~2e-5 (observed): 1e-3
        assert np.abs(got["normal"] - base["normal"]).max() < 1e-3
        occ = model.occluded(o + back * d, d, theta, tmin=-back)
        assert np.array_equal(occ, base["hit"])


def test_pose_outside_box_warns_or_raises_and_unrepresentable_raises(mesh):
    """A twist outside its box (+-2 pi) warns (or raises with pose_outside_box = "raise");
    one the R = 16 voxels cannot follow (25 rad over the cube: first-order miss 0.6 of a
    voxel; 1e12 rad: aliasing) raises UnrepresentablePoseError instead of tracing garbage;
    poses in the box pass silently."""
    import warnings as _w

    from nif_cl.model.model import PoseOutsideBoxError, UnrepresentablePoseError

    m = Model(mesh, deform.Twist(), preset("proposed", resolution=R))
    o = np.array([[0.5, -2.0, 0.5]])
    d = np.array([[0.0, 1.0, 0.0]])
    with _w.catch_warnings():
        _w.simplefilter("error", RuntimeWarning)
        m.trace(o, d, np.array([6.0]))
    with pytest.warns(RuntimeWarning, match="parameter box"):
        m.trace(o, d, np.array([8.0]))
    m.pose_outside_box = "raise"
    with pytest.raises(PoseOutsideBoxError, match="angle"):
        m.trace(o, d, np.array([9.0]))
    m.pose_outside_box = "ignore"
    for bad in (25.0, 1e12, 1e300):
        with pytest.raises(UnrepresentablePoseError, match="cannot be represented"):
            m.trace(o, d, np.array([bad]))
    m.trace(o, d, np.array([1.0]))          # a good pose still works after the errors


def test_engine_with_midpoints(mesh):
    """FieldConfig.midpoints through the whole query: the device engine (midpoints computed
    by window_midpoints on the device) gives exactly the answers of the engine fed by a
    host oracle that expands each window with the numpy twin
    (reference.encoding.window_midpoints) and runs a plain field of 3K points with the same
    parameters; and the model file keeps the setting."""
    import dataclasses

    from nif_cl.nn.field import NeuralField
    from nif_cl.reference.encoding import window_midpoints

    cfg = preset("proposed", resolution=R, segments_per_query=2, max_segments=2)
    cfg = dataclasses.replace(cfg, field=dataclasses.replace(cfg.field, midpoints=True))
    m = Model(mesh, deform.Twist(), cfg, seed=3)
    assert m.field.config.midpoints and m.field.n_in == 6 * 42 + 2
    p = m.field.get_params()
    b = m.field.layout["encoding"]
    p[b.offset:b.end] = np.random.default_rng(8).uniform(-3.0, 3.0, b.size)
    m.field.set_params(p)
    plain = NeuralField(dataclasses.replace(m.field_config, n_points=6, midpoints=False),
                        m.queue)
    plain.set_params(p)

    class Expand:
        def infer(self, points, valid=None, flags=None):
            pe, ve = window_midpoints(points, valid)
            return plain.infer(pe, ve, flags)

    rng = np.random.default_rng(22)
    theta = np.array([-1.5])
    o, d, tmin = rays_for(m, theta, 2000, rng)
    a = m.trace(o, d, theta, tmin=tmin)
    assert 20 < a["hit"].sum() < 1980
    field = m.field
    m.field = Expand()
    try:
        e = m.trace(o, d, theta, tmin=tmin)
    finally:
        m.field = field
    _assert_same(a, e, 0.0, "midpoints")
    m2 = Model.from_bytes(m.to_bytes(), queue=m.queue)
    assert m2.field.config.midpoints
    _assert_same(a, m2.trace(o, d, theta, tmin=tmin), 0.0, "reloaded")


class LowP:
    """The field's answers with p(hit) scaled by 0.2 (below the threshold almost everywhere),
    through the host API: the parity rule then decides most of the hits it can."""

    def __init__(self, field):
        self.field = field

    def infer(self, points, valid=None, flags=None):
        r = dict(self.field.infer(points, valid, flags))
        r["hit_probability"] = (np.asarray(r["hit_probability"], np.float32)
                                * np.float32(0.2))
        return r


def test_engine_parity_rule_equals_twin(mesh):
    """ModelConfig.parity_rule (K = 1, 2 traversal slots: resumed rays): Model.trace /
    occluded equal the float64 twin (reference.query.query_windows(parity=True)): hit,
    albedo, material exactly, t and normals within 1e-12 (as without the rule), for the
    device network and for a host oracle whose p(hit) is mostly below the threshold, where
    the rule decides rays the threshold rule leaves as misses; off, the twin without the
    rule is matched (the rule changes nothing else).  At R = 16 the default scene encloses
    36 empty cells."""
    require(None, "fp64")
    from nif_cl.rt.parity import INTERIOR, cell_labels

    m = Model(mesh, deform.Twist(), preset("proposed", resolution=R, max_segments=2,
                                           parity_rule=True), seed=2)
    assert int((cell_labels(m.voxels.occupancy) == INTERIOR).sum()) == 36
    p = m.field.get_params()
    b = m.field.layout["encoding"]
    p[b.offset:b.end] = np.random.default_rng(8).uniform(-3.0, 3.0, b.size)
    m.field.set_params(p)
    rng = np.random.default_rng(23)
    theta = np.array([-1.5])
    o, d, tmin = rays_for(m, theta, 3000, rng, mix=(0.3, 0.2, 0.5))
    oo, dd, t0, t1 = m._rays(o, d, tmin, np.inf)

    def twin(field, parity, shade=True):
        tr = m.set_pose(theta)
        return refq.query_windows(tr, field, 1, "rest", "rest", oo, dd, t0, t1, shade=shade,
                                  parity=parity)

    a = m.trace(o, d, theta, tmin=tmin)
    _assert_same(a, twin(m.field, True), 1e-12, "parity")
    assert np.array_equal(m.occluded(o, d, theta, tmin=tmin), a["hit"])
    field = m.field
    m.field = LowP(field)
    try:
        lo = m.trace(o, d, theta, tmin=tmin)
        occ = m.occluded(o, d, theta, tmin=tmin)
        m.config = m.config.__class__.from_dict({**m.config.to_dict(), "parity_rule": False})
        lo_off = m.trace(o, d, theta, tmin=tmin)
    finally:
        m.field = field
    ref_lo = twin(LowP(field), True)
    _assert_same(lo, ref_lo, 1e-12, "parity, low p")
    assert np.array_equal(occ, lo["hit"])
    _assert_same(lo_off, twin(LowP(field), False), 1e-12, "no parity, low p")
    fired = lo["hit"] & ~lo_off["hit"]
    assert fired.sum() >= 20 and not (lo_off["hit"] & ~lo["hit"]).any()
    # what the rule adds sits where the threshold rule said "miss"; the rest is untouched
    same = lo_off["hit"]
    assert np.array_equal(lo["t"][same], lo_off["t"][same])


def test_parity_rule_needs_k1(mesh):
    with pytest.raises(ValueError, match="parity_rule needs segments_per_query = 1"):
        preset("proposed", resolution=R, segments_per_query=2, parity_rule=True)
    m = Model(mesh, deform.Twist(), preset("proposed", resolution=R, segments_per_query=2))
    with pytest.raises(ValueError, match="needs K = 1"):
        QueryEngine(m.traverser(), m.field, 2, parity=True)
    with pytest.raises(ValueError, match="parity must be True or False"):
        QueryEngine(m.traverser(), m.field, 2, parity=1)
    with pytest.raises(ValueError, match="parity_rule must be True or False"):
        preset("proposed", parity_rule="yes")


def test_engine_with_distance_prior(mesh):
    """FieldConfig.prior_resolution through the whole query: the engine (the prior columns
    written on the device after each window's encoding) against the float64 host-window twin
    (which runs the field's host path, the same columns) within 1e-12 as above; and the
    prior's columns matter: the same model with the prior block zeroed decides other rays
    and shades its hits otherwise.
    The tables are scrambled (fixture ``model``'s reason), the prior drawn in +-2."""
    import dataclasses

    require(None, "fp64")
    cfg = preset("proposed", resolution=R, segments_per_query=2, max_segments=2)
    cfg = dataclasses.replace(cfg, field=dataclasses.replace(cfg.field, prior_resolution=8))
    m = Model(mesh, deform.Twist(), cfg, seed=3)
    assert m.field.n_in == 4 * 42 + 2 + 4
    p = m.field.get_params()
    b = m.field.layout["encoding"]
    rng = np.random.default_rng(8)
    p[b.offset:b.end] = rng.uniform(-3.0, 3.0, b.size)
    pb = m.field.layout["prior"]
    p[pb.offset:pb.end] = rng.uniform(-2.0, 2.0, pb.size)
    w = m.field.layout["mlp"]
    p[w.offset:w.end] *= 4.0            # so the prior columns move the decisions
    m.field.set_params(p)
    theta = np.array([0.9])
    o, d, tmin = rays_for(m, theta, 2000, np.random.default_rng(22))
    a = m.trace(o, d, theta, tmin=tmin)
    _assert_same(a, _ref_query(m, o, d, theta, tmin=tmin), 1e-12, "prior")
    p[pb.offset:pb.end] = 0.0
    m.field.set_params(p)
    z = m.trace(o, d, theta, tmin=tmin)
    both = a["hit"] & z["hit"]
    assert (a["hit"] != z["hit"]).sum() > 0 and both.sum() > 100
    assert np.abs(a["normal"][both] - z["normal"][both]).max() > 1e-3
