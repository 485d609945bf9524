"""nif_cl.rt.rays: the one ray validation that every query shares (Model, TriangleTracer,
Traverser, Bvh), and the kernels' ray conversion."""
import numpy as np
import pytest

from nif_cl.rt.rays import check_interval, prepare_rays, validate_rays
from nif_cl.rt.trace import TriangleTracer
from nif_cl.rt.traverse import Traverser

TRI = (np.array([[0.2, 0.2, 0.5], [0.8, 0.2, 0.5], [0.5, 0.8, 0.5]]), np.array([[0, 1, 2]]))

BAD = [
    ("zero direction", np.zeros((3, 3)) + [0.5, 0.5, 0.0],
     np.array([[0, 0, 1.0], [0, 0, 1.0], [0, 0, 0.0]]),
     r"1 ray direction\(s\) are zero or non-finite.*first at index 2"),
    ("NaN direction", np.zeros((2, 3)), np.array([[np.nan, 0, 1.0], [0, 0, 1.0]]),
     r"1 ray direction\(s\) are zero or non-finite.*first at index 0"),
    ("infinite origin", np.array([[0, 0, 0.0], [np.inf, 0, 0]]), np.array([[0, 0, 1.0]] * 2),
     r"1 ray origin\(s\) are NaN, infinite or beyond float32 range; first at index 1"),
    ("origin beyond float32", np.array([[1e39, 0, 0.0]]), np.array([[0, 0, 1.0]]),
     r"1 ray origin\(s\) are NaN, infinite or beyond float32 range; first at index 0"),
    ("shape", np.zeros((2, 2)), np.zeros((2, 2)), r"origins must have shape \(n, 3\)"),
    ("mismatch", np.zeros((2, 3)), np.zeros((3, 3)), r"directions must have the shape"),
]


@pytest.mark.parametrize("what,o,d,msg", BAD, ids=[b[0] for b in BAD])
def test_every_query_gives_the_same_error(what, o, d, msg, queue):
    with pytest.raises(ValueError, match=msg):
        validate_rays(o, d)
    with pytest.raises(ValueError, match=msg):
        prepare_rays(o, d)
    tracer = TriangleTracer(*TRI, queue=queue)
    with pytest.raises(ValueError, match=msg):
        tracer.intersect(o, d)
    with pytest.raises(ValueError, match=msg):
        tracer.occluded(o, d)


def test_model_and_traverser_share_the_check():
    from nif_cl import data
    from nif_cl.geometry import deform
    from nif_cl.model.model import Model, preset

    m = Model(data.load("default"), deform.Twist(), preset("proposed", resolution=8), seed=0)
    tr = Traverser(m.voxels).set_pose(deform.Twist(), np.array([0.5]))
    for _, o, d, msg in BAD:
        with pytest.raises(ValueError, match=msg):
            m.trace(o, d, [0.5])
        with pytest.raises(ValueError, match=msg):
            tr.traverse(o, d)


def test_huge_and_tiny_directions_are_normalized_not_rejected():
    """Directions whose squared length over- or underflows float64 are scaled by their
    largest component first: the same unit directions (within 1 ulp) as moderate ones."""
    rng = np.random.default_rng(3)
    d = rng.normal(size=(50, 3))
    u = d / np.linalg.norm(d, axis=1, keepdims=True)
    o = np.zeros_like(d)
    for s in (1e200, 1e-170, 1.0):
        d32 = prepare_rays(o, d * s)[1]
        np.testing.assert_allclose(d32, u.astype(np.float32), rtol=0, atol=1.2e-7)  # 1 ulp


def test_interval_rule():
    t0, t1 = check_interval(0.0, np.inf, 4)
    assert t0 == 0.0 and t1 == np.inf
    with pytest.raises(ValueError, match="tmin must be finite"):
        check_interval(np.inf, np.inf, 2)
    with pytest.raises(ValueError, match=r"1 ray\(s\) have a tmax that is NaN or below tmin; "
                                         r"first at index 1"):
        check_interval(np.array([0.0, 1.0]), np.array([1.0, 0.5]), 2)
    # tmin == tmax is an empty interval (a miss), not an error
    check_interval(1.0, 1.0, 3)


def test_model_huge_directions():
    """Model.trace normalizes a direction of length 1e200 (its squared length overflows)
    instead of rejecting it or dividing it to zero: the same answers as the unit ray, within
    the 1-ulp difference of the normalization (t to 1e-6)."""
    from nif_cl import data
    from nif_cl.geometry import deform
    from nif_cl.model.model import Model, preset

    m = Model(data.load("default"), deform.Twist(), preset("proposed", resolution=8), seed=3)
    # hash tables drawn in +-3 make the untrained network's answers depend on the points
    # (tests/test_query.py's trick), so that both hits and misses occur
    p = m.field.get_params()
    blk = m.field.layout["encoding"]
    p[blk.offset:blk.end] = np.random.default_rng(9).uniform(-3.0, 3.0, blk.size)
    m.field.set_params(p)
    rng = np.random.default_rng(4)
    o = 0.5 + rng.normal(size=(400, 3))
    o = 0.5 + 1.5 * (o - 0.5) / np.linalg.norm(o - 0.5, axis=1, keepdims=True)
    d = 0.5 + rng.uniform(-0.2, 0.2, (400, 3)) - o
    a = m.trace(o, d, [0.3])
    b = m.trace(o, d * 1e200, [0.3])
    assert 40 < a["hit"].sum() < 360          # both answers occur
    assert (a["hit"] == b["hit"]).mean() >= 0.99
    both = a["hit"] & b["hit"]
    np.testing.assert_allclose(a["t"][both], b["t"][both], rtol=1e-6)


def test_one_hit_record_for_tracer_and_model(queue):
    """The exact tracer's and the model's closest-hit answers are the same record type
    (dict access and attribute access), with the same shading entries."""
    from nif_cl import data
    from nif_cl.geometry import deform
    from nif_cl.model.model import Model, preset
    from nif_cl.rt.hits import SHADING_FIELDS, HitRecord
    from nif_cl.rt.trace import trace_reference

    mesh = data.load("default")
    m = Model(mesh, deform.Twist(), preset("proposed", resolution=8), seed=0)
    o = np.array([[0.5, 0.5, -1.0], [3.0, 3.0, 3.0]])
    d = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    a = m.intersect(o, d, [0.2])
    b = trace_reference(m.mesh, deform.Twist(), [0.2], o, d, queue=queue)
    for rec in (a, b, m.trace(o, d, [0.2])):
        assert isinstance(rec, HitRecord) and set(SHADING_FIELDS) <= set(rec)
        assert rec.t is rec["t"] and rec.t.dtype == np.float64
    assert not b.hit[1] and b.t[1] == np.inf and b.tri[1] == -1 and b.material[1] == -1
    assert set(b) - set(a) == {"tri", "bary", "position"}
    np.testing.assert_array_equal(m.trace(o, d, [0.2]).t, a.t)
    with pytest.raises(AttributeError, match="no entry 'tri'"):
        a.tri
    r = HitRecord.misses(3, shade=False)
    assert set(r) == {"hit", "t"} and not r.hit.any() and np.isinf(r.t).all()
