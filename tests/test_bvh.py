"""LBVH on the device (cl/bvh.cl, nif_cl.rt.bvh) against its host twin (nif_cl.reference.bvh).

Morton codes, sort order, hierarchy and bounds are integer or min/max work (the codes are
defined on correctly rounded float32 +,-,*), so device and reference must agree EXACTLY:
every comparison below is array_equal, never a tolerance.  check_tree (brute-force walk,
exact box unions) runs after every build and refit.
"""
import numpy as np
import pyopencl as cl
import pyopencl.array as cla
import pytest

from nif_cl import runtime
from nif_cl.rt.bvh import Bvh, BvhStackOverflowError
from nif_cl.rt.rays import prepare_rays
from nif_cl.reference import bvh as ref

KEYS = ("codes", "order", "sorted_codes", "child", "parent", "lower", "upper")


def random_boxes(rng, n, size=0.05, dtype=np.float32):
    c = rng.random((n, 3))
    e = rng.random((n, 3)) * size
    return (c - e).astype(dtype), (c + e).astype(dtype)


def assert_matches_reference(bvh, lo32, hi32):
    h = bvh.to_host()
    r = ref.build(lo32, hi32)
    for k in KEYS:
        assert np.array_equal(h[k], r[k]), f"{k} differs from the reference"
    ref.check_tree(h, lo32, hi32)
    return h


# ------------------------------------------------------------------ build

@pytest.mark.parametrize("n", [2, 3, 7, 64, 1000, 20000])
def test_build_matches_reference(queue, n):
    rng = np.random.default_rng(100 + n)
    lo, hi = random_boxes(rng, n)
    bvh = Bvh.build(lo, hi, queue=queue)
    h = assert_matches_reference(bvh, lo, hi)
    assert h["codes"].max() < 2 ** 30          # 30-bit codes
    assert bvh.num_nodes == 2 * n - 1


def test_build_from_device_arrays_and_device_sort(queue):
    rng = np.random.default_rng(7)
    lo, hi = random_boxes(rng, 5000)
    for sort in ("host", "device"):
        bvh = Bvh.build(cla.to_device(queue, lo), cla.to_device(queue, hi), queue=queue, sort=sort)
        assert bvh.sort_method == sort
        assert_matches_reference(bvh, lo, hi)


def test_morton_codes_are_bit_exact_on_awkward_coordinates(queue):
    """Values on and next to the quantization cell boundaries, huge and tiny extents."""
    rng = np.random.default_rng(8)
    cells = rng.integers(0, 1025, size=(3000, 3)).astype(np.float64) / 1024.0
    jitter = rng.choice([-1, 0, 1], size=cells.shape) * 2.0 ** -24
    pts = (cells + jitter).astype(np.float32)
    for scale in (1.0, 1e-20, 3e20):
        p = (pts * np.float32(scale)).astype(np.float32)
        bvh = Bvh.build(p, p.copy(), queue=queue)
        assert np.array_equal(bvh.to_host()["codes"], ref.morton_codes(p, p))


def test_duplicate_boxes_split_by_index(queue):
    """All codes equal: the tree is the index-augmented radix tree, balanced, deterministic."""
    n = 1000
    lo = np.tile(np.float32([[0.1, 0.2, 0.3]]), (n, 1))
    hi = lo + np.float32(0.1)
    bvh = Bvh.build(lo, hi, queue=queue)
    h = assert_matches_reference(bvh, lo, hi)
    assert np.array_equal(h["order"], np.arange(n))          # ties keep primitive order
    assert bvh.stats()["depth"] == int(np.ceil(np.log2(n)))   # rank bits split evenly
    # half duplicates, half random
    rng = np.random.default_rng(9)
    lo2 = np.concatenate([lo, rng.random((500, 3)).astype(np.float32)])
    hi2 = lo2 + np.float32(0.01)
    assert_matches_reference(Bvh.build(lo2, hi2, queue=queue), lo2, hi2)


def test_degenerate_flat_and_point_boxes(queue):
    rng = np.random.default_rng(10)
    p = rng.random((300, 3)).astype(np.float32)
    p[:, 2] = 0.5                                            # all on one plane: flat z axis
    assert_matches_reference(Bvh.build(p, p.copy(), queue=queue), p, p)
    lo, hi = random_boxes(rng, 200)
    hi[:, 1] = lo[:, 1]                                      # flat boxes
    assert_matches_reference(Bvh.build(lo, hi, queue=queue), lo, hi)


def test_empty_and_single(queue):
    z = np.zeros((0, 3), np.float32)
    b0 = Bvh.build(z, z, queue=queue)
    ref.check_tree(b0.to_host(), z, z)
    s = b0.stats()
    assert (s["nodes"], s["leaves"], s["depth"]) == (0, 0, 0)
    o = np.zeros((4, 3))
    d = np.tile([1.0, 0.0, 0.0], (4, 1))
    t, p = b0.intersect_boxes(o, d)
    assert np.isinf(t).all() and (p == -1).all()
    assert not b0.occluded_boxes(o, d).any()
    b0.refit(z, z)                                           # refit of nothing is fine
    lo = np.float32([[0.0, 0.0, 0.0]])
    hi = np.float32([[1.0, 1.0, 1.0]])
    b1 = Bvh.build(lo, hi, queue=queue)
    assert_matches_reference(b1, lo, hi)
    t, p = b1.intersect_boxes([[-1.0, 0.5, 0.5], [-1.0, 2.0, 0.5]], [[1.0, 0, 0], [1.0, 0, 0]])
    assert p.tolist() == [0, -1]
    # entry at x = 0 from x = -1; tolerance: the box is enlarged by 2^-19 * (1 + 1) (the
    # conservative slab test), so the entry moves by at most 4e-6
    assert abs(t[0] - 1.0) <= 4e-6 and np.isinf(t[1])
    b1.refit(lo - 1, hi - 1)
    ref.check_tree(b1.to_host(), lo - 1, hi - 1)


# ------------------------------------------------------------------ refit / rebuild

def test_refit_keeps_topology_and_bounds_are_exact(queue):
    rng = np.random.default_rng(11)
    n = 20000
    lo, hi = random_boxes(rng, n)
    bvh = Bvh.build(lo, hi, queue=queue)
    h0 = bvh.to_host()
    for step in range(3):
        shift = (rng.normal(size=(n, 3)) * 0.02).astype(np.float32)
        lo2 = (lo + shift).astype(np.float32)
        hi2 = (hi + shift + rng.random((n, 3)).astype(np.float32) * np.float32(0.01)).astype(np.float32)
        bvh.refit(lo2, hi2)
        h = bvh.to_host()
        ref.check_tree(h, lo2, hi2)
        for k in ("child", "parent", "order", "codes"):
            assert np.array_equal(h[k], h0[k]), f"refit changed {k}"
        elow, ehigh = ref.node_bounds(h0["child"], h0["order"], lo2, hi2)
        assert np.array_equal(h["lower"], elow) and np.array_equal(h["upper"], ehigh)
    assert bvh.num_refits == 3 and bvh.stats()["refit_ms"] > 0


def test_refit_from_float64_device_and_in_place(queue):
    rng = np.random.default_rng(12)
    lo, hi = random_boxes(rng, 3000, dtype=np.float64)
    bvh = Bvh.build(lo, hi, queue=queue)
    lo32, hi32 = ref.conservative_float32(lo, hi)
    # float64 boxes are rounded outward, so stored boxes contain the caller's
    assert (lo32.astype(np.float64) <= lo).all() and (hi32.astype(np.float64) >= hi).all()
    ref.check_tree(bvh.to_host(), lo32, hi32)
    lo2, hi2 = (lo32 + np.float32(0.3)).astype(np.float32), (hi32 + np.float32(0.3)).astype(np.float32)
    bvh.refit(cla.to_device(queue, lo2), cla.to_device(queue, hi2))
    ref.check_tree(bvh.to_host(), lo2, hi2)
    bvh.lowers.set(lo32)
    bvh.uppers.set(hi32)
    bvh.refit()                                  # boxes written in place
    ref.check_tree(bvh.to_host(), lo32, hi32)
    bvh.refit(lo2, hi2, sync=False)
    assert bvh.refit_ms is None
    ref.check_tree(bvh.to_host(), lo2, hi2)


def test_rebuild_equals_fresh_build(queue):
    rng = np.random.default_rng(13)
    lo, hi = random_boxes(rng, 4000)
    bvh = Bvh.build(lo, hi, queue=queue)
    lo2, hi2 = random_boxes(rng, 4000)
    bvh.refit(lo2, hi2)
    bvh.rebuild()
    assert_matches_reference(bvh, lo2, hi2)


# ------------------------------------------------------------------ bad input

@pytest.mark.parametrize("kind", ["nan", "inf", "inverted", "huge"])
def test_bad_boxes_rejected(queue, kind):
    rng = np.random.default_rng(14)
    lo, hi = random_boxes(rng, 50)
    if kind == "nan":
        lo[17, 1] = np.nan
    elif kind == "inf":
        hi[17, 2] = np.inf
    elif kind == "inverted":
        lo[17, 0] = hi[17, 0] + 1
    else:
        hi[17, 0] = np.float32(1e31)
    with pytest.raises(ValueError, match=r"1 bad box.*first at index 17"):
        Bvh.build(lo, hi, queue=queue)
    with pytest.raises(ValueError, match=r"first at index 17"):
        Bvh.build(cla.to_device(queue, lo), cla.to_device(queue, hi), queue=queue)
    good_lo, good_hi = random_boxes(rng, 50)
    bvh = Bvh.build(good_lo, good_hi, queue=queue)
    with pytest.raises(ValueError, match=r"first at index 17"):
        bvh.refit(lo, hi)                        # host check: nothing uploaded
    ref.check_tree(bvh.to_host(), good_lo, good_hi)
    with pytest.raises(ValueError, match=r"1 bad box"):
        bvh.refit(cla.to_device(queue, lo), cla.to_device(queue, hi))   # device check
    with pytest.raises(RuntimeError, match="unusable|bad boxes"):
        bvh.intersect_boxes([[0.0, 0, 0]], [[1.0, 0, 0]])
    bvh.refit(good_lo, good_hi)                  # a good refit makes it usable again
    bvh.intersect_boxes([[0.0, 0, 0]], [[1.0, 0, 0]])


def test_bad_shapes_rejected(queue):
    rng = np.random.default_rng(15)
    lo, hi = random_boxes(rng, 10)
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        Bvh.build(lo[:, :2], hi[:, :2], queue=queue)
    bvh = Bvh.build(lo, hi, queue=queue)
    with pytest.raises(ValueError, match=r"\(10, 3\)"):
        bvh.refit(lo[:5], hi[:5])
    with pytest.raises(ValueError, match="both"):
        bvh.refit(lo, None)
    with pytest.raises(ValueError, match="sort"):
        Bvh.build(lo, hi, queue=queue, sort="bogus")
    with pytest.raises(ValueError, match="both be host arrays or both device arrays"):
        Bvh.build(lo, cla.to_device(queue, hi), queue=queue)
    with pytest.raises(ValueError, match="float32"):
        Bvh.build(cla.to_device(queue, lo.astype(np.float64)), cla.to_device(queue, hi.astype(np.float64)))


# ------------------------------------------------------------------ ray/box queries (header)

def _rays(rng, n):
    o = rng.uniform(-0.5, 1.5, size=(n, 3))
    d = rng.normal(size=(n, 3))
    return o, d


def test_box_queries_match_bruteforce(queue):
    """Closest box entry and any-box via bvh_traverse.h against the float64 brute force
    (same conservative enlargement).  Rays start outside every box so entry t's are
    distinct; the float32 slab arithmetic differs from float64 by < 1e-6 relative, which
    can only flip a box whose entry ties another within that: none occur at this size."""
    rng = np.random.default_rng(16)
    lo, hi = random_boxes(rng, 400, size=0.03)
    bvh = Bvh.build(lo, hi, queue=queue)
    o = np.concatenate([rng.uniform(-3, -2, size=(1500, 3)), rng.uniform(2, 3, size=(1500, 3))])
    tgt = rng.random((3000, 3))
    d = tgt - o
    t, p = bvh.intersect_boxes(o, d)
    o32, d32 = prepare_rays(o, d)[:2]
    tr, pr = ref.closest_box(lo, hi, o32, d32)
    assert np.array_equal(p, pr)
    hit = p >= 0
    # float32 slab arithmetic on |t| <= ~5: 8 ulp of 5 is 5e-6
    np.testing.assert_allclose(t[hit], tr[hit], rtol=0, atol=5e-6)
    assert np.array_equal(bvh.occluded_boxes(o, d), hit)
    # per-ray tmin/tmax: the interval ends just before / after the reference entry
    tmax = np.where(hit, tr * 0.999, 10.0)
    t2, p2 = bvh.intersect_boxes(o, d, tmax=tmax)
    tr2, pr2 = ref.closest_box(lo, hi, o32, d32, tmax=tmax)
    assert np.array_equal(p2, pr2)
    assert np.array_equal(bvh.occluded_boxes(o, d, tmax=tmax), pr2 >= 0)


def test_box_queries_axis_parallel_and_on_slab_planes(queue):
    """Zero direction components and origins exactly on box planes: no NaN, closed slabs."""
    lo = np.float32([[0, 0, 0], [2, 0, 0], [0, 2, 0]])
    hi = np.float32([[1, 1, 1], [3, 1, 1], [1, 3, 1]])
    bvh = Bvh.build(lo, hi, queue=queue)
    o = np.array([[-1.0, 0.5, 0.5],      # +x through boxes 0 and 1
                  [-1.0, 1.0, 1.0],      # +x along the top edge line of boxes 0 and 1
                  [-1.0, 0.0, 0.5],      # +x in the plane y = 0 (a slab plane)
                  [0.5, -1.0, 0.5],      # +y through 0 and 2
                  [0.5, 1.5, 0.5],       # -z from inside nothing, between boxes: misses
                  [1.5, 0.5, 0.5]])      # -x from the gap between 0 and 1
    d = np.array([[1.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0], [0, 1.0, 0], [0, 0, -1.0], [-1.0, 0, 0]])
    t, p = bvh.intersect_boxes(o, d)
    assert np.isfinite(t[p >= 0]).all() and not np.isnan(t).any()
    assert p.tolist() == [0, 0, 0, 0, -1, 0]
    # entries at distance 1, 1, 1, 1, -, 0.5 (tolerance: 2^-19 enlargement of scale ~4)
    np.testing.assert_allclose(t[[0, 1, 2, 3, 5]], [1, 1, 1, 1, 0.5], atol=1e-5)
    tr, pr = ref.closest_box(lo, hi, *prepare_rays(o, d)[:2])
    assert np.array_equal(p, pr)


def test_stack_overflow_is_detected_not_silent(queue):
    rng = np.random.default_rng(17)
    lo, hi = random_boxes(rng, 2000, size=0.2)
    o, d = _rays(rng, 500)
    small = Bvh.build(lo, hi, queue=queue, stack_size=1)
    with pytest.raises(BvhStackOverflowError, match="overflowed"):
        small.intersect_boxes(o, d)
    with pytest.raises(BvhStackOverflowError):
        small.occluded_boxes(o, d)
    big = Bvh.build(lo, hi, queue=queue)          # default 64: cannot overflow (62 levels)
    big.intersect_boxes(o, d)


def test_header_is_reusable_with_two_primitive_tests(queue):
    """A kernel file may include bvh_traverse.h twice with different primitive tests and
    function names, plus once bare for the shared helpers."""
    src = r"""
    #include "bvh_traverse.h"
    typedef struct { BvhBoxRay br; } P;
    typedef struct { int prim; } H;
    inline float first_box(__global const float4 *nodes, int n, int leaf, int prim, const P *p,
                           float tmin, float tmax, H *h) {
        const int k = n - 1 + leaf; float t;
        if (!bvh_box_hit(nodes[2*k], nodes[2*k+1], &p->br, tmin, tmax, &t) || !(t < tmax)) return INFINITY;
        h->prim = prim; return t;
    }
    inline float even_only(__global const float4 *nodes, int n, int leaf, int prim, const P *p,
                           float tmin, float tmax, H *h) {
        return (prim & 1) ? INFINITY : first_box(nodes, n, leaf, prim, p, tmin, tmax, h);
    }
    #define BVH_PAYLOAD_T P
    #define BVH_HIT_T H
    #define BVH_INTERSECT_PRIM(prim, leaf, tmin, tmax, payload, hit) first_box(nodes, num_prims, leaf, prim, payload, tmin, tmax, hit)
    #define BVH_CLOSEST_FN closest_any_box
    #define BVH_ANY_FN any_any_box
    #include "bvh_traverse.h"
    #define BVH_PAYLOAD_T P
    #define BVH_HIT_T H
    #define BVH_INTERSECT_PRIM(prim, leaf, tmin, tmax, payload, hit) even_only(nodes, num_prims, leaf, prim, payload, tmin, tmax, hit)
    #define BVH_CLOSEST_FN closest_even_box
    #define BVH_ANY_FN any_even_box
    #include "bvh_traverse.h"
    __kernel void q(__global const float4 *nodes, int num_prims, __global const float *o,
                    __global const float *d, __global int *out) {
        int i = get_global_id(0);
        float3 oo = vload3(i, o), dd = vload3(i, d);
        P p; p.br = bvh_box_ray(oo, dd, nodes[0], nodes[1]);
        H h1; h1.prim = -1; H h2; h2.prim = -1; int st = 0;
        float t1 = closest_any_box(nodes, num_prims, oo, dd, 0.0f, INFINITY, &p, &h1, &st);
        float t2 = closest_even_box(nodes, num_prims, oo, dd, 0.0f, INFINITY, &p, &h2, &st);
        out[2*i] = t1 < INFINITY ? h1.prim : -1;
        out[2*i+1] = t2 < INFINITY ? h2.prim : -1;
    }
    """
    prg = cl.Program(queue.context, src).build(options=[f"-I{runtime.kernel_dir()}", "-cl-std=CL1.2"])
    rng = np.random.default_rng(18)
    lo, hi = random_boxes(rng, 300, size=0.03)
    bvh = Bvh.build(lo, hi, queue=queue)
    o = rng.uniform(-3, -2, size=(256, 3))
    d = rng.random((256, 3)) - o
    o32, d32 = prepare_rays(o, d)[:2]
    out = cla.empty(queue, 512, np.int32)
    prg.q(queue, (256,), None, bvh.nodes.data, np.int32(bvh.num_prims), cla.to_device(queue, o32).data,
          cla.to_device(queue, d32).data, out.data)
    got = out.get().reshape(256, 2)
    _, pall = ref.closest_box(lo, hi, o32, d32)
    even = np.arange(300) % 2 == 0
    _, peven = ref.closest_box(lo[even], hi[even], o32, d32,)
    peven = np.where(peven >= 0, np.flatnonzero(even)[np.maximum(peven, 0)], -1)
    assert np.array_equal(got[:, 0], pall)
    # the even-only query's enlargement uses the full tree's root box, the reference the
    # even boxes' union; both are 2^-19-relative and no ray grazes a box that closely here
    assert np.array_equal(got[:, 1], peven)


# ------------------------------------------------------------------ stats

def test_stats_and_nbytes(queue):
    rng = np.random.default_rng(19)
    lo, hi = random_boxes(rng, 1000)
    bvh = Bvh.build(lo, hi, queue=queue)
    s = bvh.stats()
    r = ref.build(lo, hi)
    assert s["nodes"] == 1999 and s["leaves"] == 1000
    assert s["depth"] == ref.tree_depth(r["child"], 1000)
    assert s["sah_cost"] == pytest.approx(ref.sah_cost(r["lower"], r["upper"], 1000), rel=1e-12)
    assert s["sah_cost"] > 1.0 and s["build_ms"] > 0 and s["refit_ms"] is None
    # nodes (2 float4 each) + boxes + codes + order + children + parents + flags
    assert bvh.nbytes >= 1999 * 32 + 2 * 1000 * 12
    assert bvh.node_bytes == 1999 * 32
