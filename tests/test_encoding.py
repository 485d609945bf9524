"""ψ = φ∘γ encoding (cl/encoding.cl, nif_cl/encoding.py) against its float64 twin, on PoCL.

Tolerances are written next to each assert with the reason for their size.  Unless noted,
tables are uniform in ±1 (not the ±1e-4 init) so that a wrong entry or weight shows up as an
O(1) error.
"""
import json
import math

import numpy as np
import pyopencl.array as cla
import pytest

from nif_cl.nn.encoding import Encoding, EncodingConfig, assemble_window, write_flags_host
from nif_cl.nn.params import ParameterLayout, allocate_parameters
from nif_cl.reference import encoding as R

# A small config with one dense level (res 8: 9^3 = 729 <= 4096) and two hashed ones
# (res 16, 32: 17^3, 33^3 > 4096); power-of-two resolutions so vertices i/res are exact floats.
MIXED = dict(n_frequencies=0, n_levels=3, base_resolution=8, per_level_scale=2.0,
             n_features_per_level=2, log2_hashmap_size=12)
# The paper's encoding (F=3, L=2, N0=64, Fdim=3, hashed levels) with a 2^14 table; one
# config for all PE tests keeps the cold kernel compiles (seconds each on PoCL) few.
PAPER = dict(log2_hashmap_size=14)


def _table(enc, seed):
    return np.random.default_rng(seed).uniform(-1, 1, enc.n_params).astype(np.float32)


def _dev_backward(enc, queue, points, d, mode, valid=None, offset=0, pad=0, col=0):
    g = cla.zeros(queue, offset + enc.n_params + pad, np.float32)
    dd = cla.to_device(queue, np.ascontiguousarray(d, dtype=np.float32))
    enc.backward(g, offset, points, dd, col=col, valid=valid, mode=mode)
    return g.get()


# ----------------------------------------------------------------------------- config

def test_config_defaults_json_roundtrip():
    c = EncodingConfig()
    assert (c.n_frequencies, c.n_levels, c.base_resolution, c.n_features_per_level,
            c.log2_hashmap_size, c.per_level_scale) == (3, 2, 64, 3, 16, 2.0)
    assert c.freq_scale == pytest.approx(math.pi, abs=0)  # exact: the default is math.pi
    assert c.n_params == 2 * 2**16 * 3            # both default levels are hashed (65^3 > 2^16)
    assert c.n_output_dims(1) == 7 * 2 * 3
    assert EncodingConfig.from_json(c.to_json()) == c
    c2 = EncodingConfig(n_frequencies=0, freq_scale=1.0, n_levels=4, base_resolution=16,
                        per_level_scale=1.5, n_features_per_level=2, log2_hashmap_size=14,
                        init_scale=0.0, grad_mode="atomic")
    assert EncodingConfig.from_json(c2.to_json()) == c2
    assert EncodingConfig.from_json(json.loads(c2.to_json())) == c2
    with pytest.raises(ValueError, match="unknown EncodingConfig field"):
        EncodingConfig.from_dict({"n_levels": 2, "bogus": 1})


@pytest.mark.parametrize("kw, name", [
    (dict(n_levels=0), "n_levels"),
    (dict(n_levels=True), "n_levels"),
    (dict(n_frequencies=-1), "n_frequencies"),
    (dict(n_frequencies=2.0), "n_frequencies"),
    (dict(n_frequencies=13), "n_frequencies"),
    (dict(log2_hashmap_size=0), "log2_hashmap_size"),
    (dict(log2_hashmap_size=31), "log2_hashmap_size"),
    (dict(base_resolution=0), "base_resolution"),
    (dict(per_level_scale=0.5), "per_level_scale"),
    (dict(per_level_scale=float("nan")), "per_level_scale"),
    (dict(n_features_per_level=0), "n_features_per_level"),
    (dict(freq_scale=0.0), "freq_scale"),
    (dict(freq_scale=float("inf")), "freq_scale"),
    (dict(init_scale=-1e-4), "init_scale"),
    (dict(grad_mode="fast"), "grad_mode"),
    (dict(n_levels=32, per_level_scale=2.0), "resolution"),
])
def test_bad_config_values_raise(kw, name):
    with pytest.raises(ValueError, match=name):
        EncodingConfig(**kw)


def test_level_geometry_dense_and_hashed():
    c = EncodingConfig(**MIXED)
    lv = c.levels
    assert [(l.resolution, l.dense, l.n_entries, l.entry_offset) for l in lv] == [
        (8, True, 729, 0), (16, False, 4096, 729), (32, False, 4096, 729 + 4096)]
    assert [tuple(x) for x in R.levels(c)] == [(l.resolution, l.dense, l.n_entries, l.entry_offset) for l in lv]
    assert c.n_params == R.n_params(c) == (729 + 2 * 4096) * 2
    # growth factors that are not exact: floor(N0 * b^l + 1e-6)
    c3 = EncodingConfig(base_resolution=16, per_level_scale=2 ** (1 / 3), n_levels=4)
    assert [l.resolution for l in c3.levels] == [16, 20, 25, 32]


# ----------------------------------------------------------------------------- forward

def test_vertex_lookup_index_is_bit_exact(queue):
    """Points on grid vertices pick exactly one entry with weight 1; a table whose values are
    the entry numbers reveals the index the kernel used (dense and hashed levels, x=0, x=1)."""
    c = EncodingConfig(**MIXED)
    enc = Encoding(c, queue)
    fd = c.n_features_per_level
    n_entries = c.n_params // fd
    tab = np.repeat(np.arange(n_entries, dtype=np.float32), fd)  # entry number (< 2^24: exact)
    tab[1::fd] += 0.5                                             # feature 1 differs from 0
    rng = np.random.default_rng(1)
    res = 8                                 # vertices of the coarsest level are vertices of all
    ijk = rng.integers(0, res + 1, size=(300, 3))
    ijk[:8] = [[0, 0, 0], [res, res, res], [0, res, 0], [res, 0, res],
               [1, 0, res], [res, 1, 0], [0, 0, res], [res, res, 0]]
    pts = (ijk / res).astype(np.float32)[:, None, :]             # exact in float32
    out = enc.encode(tab, pts).reshape(len(pts), c.n_levels, fd)
    for l, lv in enumerate(c.levels):
        v = ijk * lv.resolution // res                            # integer vertex on this level
        expect = lv.entry_offset + R.vertex_index(v, lv.resolution, lv.dense, c.log2_hashmap_size)
        # exact: weight 1.0 times an integer-valued float, other weights exactly 0
        np.testing.assert_array_equal(out[:, l, 0], expect.astype(np.float32))
        np.testing.assert_array_equal(out[:, l, 1], expect.astype(np.float32) + 0.5)
    assert R.vertex_index(np.array([1, 1, 1]), 8, False, 32) == (1 ^ 2654435761 ^ 805459861)


def test_forward_grid_only_matches_twin(queue):
    c = EncodingConfig(**MIXED)
    enc = Encoding(c, queue)
    tab = _table(enc, 2)
    pts = np.random.default_rng(3).uniform(0, 1, (257, 3, 3)).astype(np.float32)
    pts[0, 0] = [0, 0, 0]
    pts[0, 1] = [1, 1, 1]
    out = enc.encode(tab, pts)
    ref = R.forward(tab, pts, c)
    assert out.shape == (257, 3 * 1 * 3 * 2)                     # P·(2F+1)·L·Fdim, F=0
    # same cells (float32 cell choice is reproduced by the twin); left: float32 weights
    # (3 rounded factors) and an 8-term float32 sum of |w·f| <= 1: a few 1e-7.
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-6)


def test_gamma_accuracy_through_a_linear_grid(queue):
    """With one dense level of resolution 1 and vertex values equal to their x index, the
    output IS the x coordinate of each gamma point, so γ (inline sin/cos) is seen directly."""
    F = 6
    c = EncodingConfig(n_frequencies=F, n_levels=1, base_resolution=1, n_features_per_level=1,
                       log2_hashmap_size=4)
    enc = Encoding(c, queue)
    assert c.levels[0].dense and c.levels[0].n_entries == 8
    ix = np.array([i & 1 for i in range(8)], dtype=np.float32)     # entry ix + 2 iy + 4 iz
    x = np.random.default_rng(4).uniform(0, 1, (2000, 1, 3)).astype(np.float32)
    x[:3, 0, 0] = [0.0, 1.0, 0.5]
    out = enc.encode(ix, x)                                        # (N, 2F+1)
    c32 = np.float32(c.freq_scale)
    for g in range(2 * F + 1):
        if g == 0:
            want = x[:, 0, 0].astype(np.float64)
        else:
            k = (g - 1) // 2
            arg = (np.float32(c32 * np.float32(2.0 ** k)) * x[:, 0, 0]).astype(np.float64)  # float32 argument
            want = ((np.sin(arg) if g % 2 == 1 else np.cos(arg)) + 1) / 2
        # the float32 argument is the same; left: the polynomial sin/cos and its reduction
        # (a few ulps of 1 after the /2 remap) plus the grid's float32 weights: 1e-6.
        np.testing.assert_allclose(out[:, g], want, rtol=0, atol=1e-6, err_msg=f"gamma component {g}")
    # against the float64 twin (float64 argument): add the float32 rounding of c·2^k·x,
    # at most |arg|·2^-24 (≤ π·32·6e-8 = 6e-6) halved by the remap.
    twin = R.gamma(x[:, 0, :], F, c.freq_scale)[:, :, 0]
    np.testing.assert_allclose(out, twin, rtol=0, atol=4e-6)


def test_forward_with_pe_matches_twin(queue):
    c = EncodingConfig(**PAPER)
    enc = Encoding(c, queue)
    tab = _table(enc, 5)
    pts = np.random.default_rng(6).uniform(0, 1, (300, 2, 3)).astype(np.float32)
    out = enc.encode(tab, pts).reshape(300, 2, 7, 2, 3)
    ref = R.forward(tab, pts, c).reshape(300, 2, 7, 2, 3)
    # g = 0 (x itself): same float32 input, same cells: float32 weights only.
    np.testing.assert_allclose(out[:, :, 0], ref[:, :, 0], rtol=0, atol=1e-6)
    # sinusoid points differ by the γ error δγ ≤ 1e-6 (test above), i.e. ≤ 128·1e-6 cells on the
    # finest level; the interpolant moves by ≤ 3 axes·δpos·max|Δfeature| (2): 8e-4.  A wrong
    # entry or ordering gives O(1).
    np.testing.assert_allclose(out, ref, rtol=0, atol=8e-4)


def test_columns_offset_stride_untouched(queue):
    c = EncodingConfig(**MIXED)
    enc = Encoding(c, queue)
    tab = _table(enc, 7)
    pts = np.random.default_rng(8).uniform(0, 1, (33, 2, 3)).astype(np.float32)
    ncol = enc.n_output_dims(2)
    stride, col = ncol + 11, 5
    host = np.full((33, stride), -7.0, np.float32)
    inp = cla.to_device(queue, host)
    params = np.zeros(40 + enc.n_params, np.float32)
    params[40:] = tab
    enc.forward(cla.to_device(queue, params), 40, pts, inp, col=col)
    got = inp.get()
    # exact: columns outside [col, col+ncol) must not be written at all
    assert np.all(got[:, :col] == -7.0) and np.all(got[:, col + ncol:] == -7.0)
    # same tolerance as test_forward_grid_only_matches_twin (float32 weights)
    np.testing.assert_allclose(got[:, col:col + ncol], R.forward(tab, pts, c), rtol=0, atol=1e-6)


def test_points_at_and_beyond_the_cube_faces(queue):
    """x = 0 and x = 1 hit the first/last vertex; slightly outside is clamped; nothing is read
    or written outside the block (sentinels around it stay zero)."""
    c = EncodingConfig(**MIXED)
    enc = Encoding(c, queue)
    tab = _table(enc, 9)
    pts = np.array([[[0, 0, 0]], [[1, 1, 1]], [[1, 0, 1]], [[-1e-3, 0.5, 1 + 1e-3]],
                    [[-5, 7, 0.25]], [[1, 1, 0]]], dtype=np.float32)
    out = enc.encode(tab, pts)
    clamped = np.clip(pts, 0, 1)
    # clamping is the documented convention; float32 weights only (see above)
    np.testing.assert_allclose(out, R.forward(tab, clamped, c), rtol=0, atol=1e-6)
    # x = (1,1,1) on the dense level is its last entry (res+1)^3 - 1, weight exactly 1
    fd = c.n_features_per_level
    np.testing.assert_array_equal(out[1, :fd], tab[(729 - 1) * fd: 729 * fd])
    np.testing.assert_array_equal(out[0, :fd], tab[:fd])
    d = np.random.default_rng(10).uniform(-1, 1, out.shape).astype(np.float32)
    for mode in ("atomic", "private"):
        g = _dev_backward(enc, queue, pts, d, mode, offset=16, pad=16)
        assert np.all(g[:16] == 0) and np.all(g[16 + enc.n_params:] == 0)  # exact: untouched
        # float32 sums of a handful of terms ≤ 1: 1e-6
        np.testing.assert_allclose(g[16:16 + enc.n_params], R.backward(d, clamped, c), rtol=0, atol=1e-6)


def test_last_vertex_never_reads_past_the_table(queue):
    """A single dense level ends the block: x = 1 must use vertex res (u = 1), never res+1.
    NaN sentinels right after the block would turn any read past it into NaN (0·NaN = NaN)."""
    c = EncodingConfig(n_frequencies=0, n_levels=1, base_resolution=8, log2_hashmap_size=12,
                       n_features_per_level=1)
    enc = Encoding(c, queue)
    assert c.levels[0].dense and c.n_params == 729
    tab = _table(enc, 30)
    params = np.full(enc.n_params + 4096, np.nan, np.float32)
    params[:enc.n_params] = tab
    pts = np.array([[[1, 1, 1]], [[1, 0.5, 1]], [[0.999, 1, 1.5]]], np.float32)
    inp = cla.zeros(queue, (3, 1), np.float32)
    enc.forward(cla.to_device(queue, params), 0, pts, inp)
    got = inp.get()[:, 0]
    assert np.all(np.isfinite(got))
    assert got[0] == tab[728]                                    # exact: weight 1 on vertex (8,8,8)
    # float32 weights only
    np.testing.assert_allclose(got, R.forward(tab, np.clip(pts, 0, 1), c)[:, 0], rtol=0, atol=1e-6)


@pytest.mark.parametrize("fwd_vec, bwd_vec", [(1, 1), (2, 4), (8, 2)])
def test_vector_widths_agree(queue, fwd_vec, bwd_vec):
    """Every lane count (1 = the GPU path) computes the same thing; N·P is not a multiple of
    the lane count, so partial lane groups at the end are exercised."""
    c = EncodingConfig(n_frequencies=1, n_levels=3, base_resolution=8, log2_hashmap_size=12,
                       n_features_per_level=2)
    enc = Encoding(c, queue, vector_width=fwd_vec, backward_vector_width=bwd_vec, local_size=8)
    tab = _table(enc, 31)
    rng = np.random.default_rng(32)
    pts = rng.uniform(0, 1, (101, 3, 3)).astype(np.float32)
    valid = rng.random((101, 3)) < 0.8
    out = enc.encode(tab, pts, valid)
    ref = R.forward(tab, pts, c, valid)
    # γ error ≤ 1e-6 (test_gamma_accuracy_...) moves points by ≤ 32e-6 cells on the finest
    # level: ≤ 3·32e-6·2 = 2e-4 on the interpolant
    np.testing.assert_allclose(out, ref, rtol=0, atol=2e-4)
    d = rng.uniform(-1, 1, out.shape).astype(np.float32)
    g_ref = R.backward(d, pts, c, valid)
    for mode in ("atomic", "private"):
        g = _dev_backward(enc, queue, pts, d, mode, valid=valid)
        # same γ-error bound as test_backward_with_pe_modes_agree_with_twin
        assert np.all(np.abs(g - g_ref) <= _pe_tol(pts, c, _absum(d, pts, c, valid), valid))


# ----------------------------------------------------------------------------- backward

def _hits(pts, c, valid=None):
    """Per table float: how many lookups (point, γ component, level) have it as a corner."""
    pts = np.asarray(pts)
    if valid is not None:
        pts = pts[np.asarray(valid, bool)][:, None, :]
    gflat = R.gamma(pts.reshape(-1, 3), c.n_frequencies, c.freq_scale).reshape(-1, 3).astype(np.float32)
    fd = c.n_features_per_level
    cnt = np.zeros(c.n_params // fd)
    for lv in c.levels:
        idx, _ = R.corners(gflat, lv.resolution, lv.dense, c.log2_hashmap_size)
        np.add.at(cnt, (lv.entry_offset + idx).reshape(-1), 1.0)
    return np.repeat(cnt, fd)


def _pe_tol(pts, c, absum, valid=None, dgamma=1e-6, dmax=1.0):
    """Bound on |device - twin| table gradients when γ differs by dgamma (see the PE tests):
    3·res_max·dgamma·|d|max per lookup touching the float, plus float32 summation."""
    res_max = max(l.resolution for l in c.levels)
    return 3 * res_max * dgamma * dmax * _hits(pts, c, valid) + 1e-6 * absum + 1e-7


def _absum(d, pts, c, valid=None):
    """Twin backward of |d|: the sum of |contributions| per entry, scale of float32 rounding."""
    return R.backward(np.abs(d), pts, c, valid)


@pytest.mark.parametrize("mode", ["atomic", "private"])
def test_backward_grid_only_matches_twin(queue, mode):
    c = EncodingConfig(**MIXED)
    enc = Encoding(c, queue)
    pts = np.random.default_rng(11).uniform(0, 1, (400, 3, 3)).astype(np.float32)
    d = np.random.default_rng(12).standard_normal((400, enc.n_output_dims(3))).astype(np.float32)
    got = _dev_backward(enc, queue, pts, d, mode)
    ref = R.backward(d, pts, c)
    # identical entries (bit-exact cell choice); float32 weights and float32 accumulation in
    # another order: relative 1e-6 of the sum of |terms| per entry (tens of terms at most).
    tol = 1e-6 * _absum(d, pts, c) + 1e-7
    assert np.all(np.abs(got - ref) <= tol)
    assert np.count_nonzero(ref) > 1000                              # the test touches many entries


def test_backward_with_pe_modes_agree_with_twin(queue):
    c = EncodingConfig(**PAPER)
    enc = Encoding(c, queue)
    pts = np.random.default_rng(13).uniform(0, 1, (500, 2, 3)).astype(np.float32)
    d = np.random.default_rng(14).uniform(-1, 1, (500, enc.n_output_dims(2))).astype(np.float32)
    ga = _dev_backward(enc, queue, pts, d, "atomic")
    gp = _dev_backward(enc, queue, pts, d, "private")
    ref = R.backward(d, pts, c)
    absum = _absum(d, pts, c)
    # modes: same kernels' weights, different summation order -> float32 rounding only
    assert np.all(np.abs(ga - gp) <= 1e-6 * absum + 1e-7)
    # twin: γ differs by δγ ≤ 1e-6, so each vertex weight by ≤ 3·res·δγ (the trilinear hat
    # is 3-Lipschitz in cells, and continuous across cell changes) per lookup touching it,
    # times |d| ≤ 1.
    tol = _pe_tol(pts, c, absum)
    assert np.all(np.abs(gp - ref) <= tol)
    assert np.all(np.abs(ga - ref) <= tol)


def test_backward_central_finite_differences(queue):
    """dL/dθ_e of L = Σ d·ψ(θ) by central differences of the DEVICE forward, on touched entries."""
    c = EncodingConfig(**PAPER)
    enc = Encoding(c, queue)
    rng = np.random.default_rng(15)
    tab = _table(enc, 16)
    pts = rng.uniform(0, 1, (64, 2, 3)).astype(np.float32)
    d = rng.uniform(-1, 1, (64, enc.n_output_dims(2))).astype(np.float32)
    g = _dev_backward(enc, queue, pts, d, enc.grad_mode)
    touched = np.flatnonzero(np.abs(g) > 1e-3)
    pick = rng.choice(touched, size=12, replace=False)
    d64 = d.astype(np.float64)
    h = 0.25   # ψ is linear in θ, so the step size only matters through float32 rounding
    for e in pick:
        tp, tm = tab.copy(), tab.copy()
        tp[e] += h
        tm[e] -= h
        fd = ((enc.encode(tp, pts) * d64).sum() - (enc.encode(tm, pts) * d64).sum()) / (2 * h)
        # outputs not touching θ_e are bit-identical in both runs and cancel; the few that do
        # carry float32 rounding (≈1e-7·|ψ|·|d| each) divided by 2h, and the forward kernel
        # (8-lane vector code) may round γ differently from the scalar backward by ~1 ulp
        # near a cell boundary: 1e-5 absolute + 1e-5 relative.
        assert abs(fd - g[e]) <= 1e-5 + 1e-5 * abs(g[e]), (e, fd, g[e])


def test_hash_collisions_add_up(queue):
    """A 16-entry table: every entry is shared by many points; gradients must all arrive."""
    c = EncodingConfig(n_frequencies=1, n_levels=2, base_resolution=8, log2_hashmap_size=4,
                       n_features_per_level=2)
    assert not any(l.dense for l in c.levels)
    enc = Encoding(c, queue)
    pts = np.random.default_rng(17).uniform(0, 1, (600, 2, 3)).astype(np.float32)
    d = np.random.default_rng(18).uniform(0.5, 1.5, (600, enc.n_output_dims(2))).astype(np.float32)
    ref = R.backward(d, pts, c)
    # per level and feature, the entries' gradients sum to Σ d (trilinear weights sum to 1)
    dd = d.astype(np.float64).reshape(600, 2, 3, c.n_levels, 2)
    for mode in ("atomic", "private"):
        got = _dev_backward(enc, queue, pts, d, mode)
        # each entry sums ~600·2·3·8/16 ≈ 1800 float32 terms in some order: 2e-6 relative of
        # the |term| sum is a generous bound for float32 accumulation of that many terms
        np.testing.assert_allclose(got, ref, rtol=2e-6, atol=0)
        per = got.reshape(c.n_levels, 16, 2).astype(np.float64).sum(axis=1)
        want = dd.sum(axis=(0, 1, 2))                                   # (L, Fdim)
        # sum of ≈ 3600 positive float32-rounded terms per (level, feature): 1e-5 relative
        np.testing.assert_allclose(per, want, rtol=1e-5)


def test_invalid_slots_contribute_nothing(queue):
    c = EncodingConfig(**MIXED)
    enc = Encoding(c, queue)
    tab = _table(enc, 19)
    rng = np.random.default_rng(20)
    pts = rng.uniform(0, 1, (128, 4, 3)).astype(np.float32)
    valid = rng.random((128, 4)) < 0.6
    valid[0] = False                                                   # a sample with no point
    pts[~valid] = rng.uniform(-1e6, 1e6, (int((~valid).sum()), 3))     # garbage in padded slots
    out = enc.encode(tab, pts, valid=valid).reshape(128, 4, -1)
    assert np.all(out[~valid] == 0.0)                                   # exact zeros
    ref = R.forward(tab, pts, c, valid).reshape(128, 4, -1)
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-6)             # float32 weights only
    d = rng.standard_normal((128, enc.n_output_dims(4))).astype(np.float32)
    d.reshape(128, 4, -1)[~valid] = 1e30                                # must be ignored
    ref_g = R.backward(d, pts, c, valid)
    assert np.all(np.isfinite(ref_g))
    # device mask as uint8 array, too
    vdev = cla.to_device(queue, valid.astype(np.uint8))
    for mode in ("atomic", "private"):
        got = _dev_backward(enc, queue, pts, d, mode, valid=vdev)
        assert np.all(np.isfinite(got))
        np.testing.assert_allclose(got, ref_g, rtol=0, atol=1e-6 * np.abs(ref_g).max() + 1e-6)
    # and the same as encoding only the valid points
    keep = valid.reshape(-1)
    pv = pts.reshape(-1, 1, 3)[keep]
    dv = d.reshape(128 * 4, -1)[keep]
    alone = R.backward(dv, pv, c)
    np.testing.assert_allclose(ref_g, alone, rtol=1e-12, atol=1e-12)    # float64 vs float64


def test_grad_mode_auto_and_forced(queue):
    from nif_cl import runtime

    enc = Encoding(EncodingConfig(**MIXED), queue)
    info = runtime.device_info(queue)
    assert enc.grad_mode == ("private" if info.is_cpu else "atomic")
    assert Encoding(EncodingConfig(**dict(MIXED, grad_mode="atomic")), queue).grad_mode == "atomic"
    assert Encoding(EncodingConfig(**dict(MIXED, grad_mode="private")), queue).grad_mode == "private"
    with pytest.raises(ValueError, match="mode"):
        enc.backward(cla.zeros(queue, enc.n_params, np.float32), 0, np.zeros((1, 1, 3), np.float32),
                     cla.zeros(queue, (1, enc.n_output_dims(1)), np.float32), mode="fast")


def test_init_params_seeded_and_layout(queue):
    enc = Encoding(EncodingConfig(**MIXED), queue)
    a = enc.init_params(np.random.default_rng(21))
    b = enc.init_params(np.random.default_rng(21))
    assert a.dtype == np.float32 and a.shape == (enc.n_params,)
    assert np.array_equal(a, b) and not np.array_equal(a, enc.init_params(np.random.default_rng(22)))
    assert np.abs(a).max() <= 1e-4 and np.abs(a).max() > 5e-5            # uniform in ±1e-4
    lay = ParameterLayout()
    lay.add("head", 5, "loss_log_vars")
    blk = lay.add_component("encoding", enc)
    assert blk.group == "hash_tables" and blk.offset % lay.align == 0 and blk.offset >= 5
    store = allocate_parameters(lay, {"encoding": enc}, np.random.default_rng(23), queue,
                                initial={"head": np.zeros(5, np.float32)})
    pts = np.random.default_rng(24).uniform(0, 1, (10, 1, 3)).astype(np.float32)
    inp = cla.zeros(queue, (10, enc.n_output_dims(1)), np.float32)
    enc.forward(store.params, blk.offset, pts, inp)
    # the block offset selects the right floats: same as encoding the block alone (exact:
    # identical float32 inputs and kernel)
    np.testing.assert_array_equal(inp.get(), enc.encode(store.get("encoding"), pts))


def test_bad_inputs_raise_clear_errors(queue):
    enc = Encoding(EncodingConfig(**MIXED), queue)
    params = cla.zeros(queue, enc.n_params, np.float32)
    pts = np.zeros((4, 2, 3), np.float32)
    inp = cla.zeros(queue, (4, enc.n_output_dims(2)), np.float32)
    with pytest.raises(ValueError, match=r"\(N, P, 3\)"):
        enc.forward(params, 0, np.zeros((4, 3), np.float32), inp)
    with pytest.raises(ValueError, match="non-finite"):
        bad = pts.copy()
        bad[1, 1, 2] = np.nan
        enc.forward(params, 0, bad, inp)
    with pytest.raises(ValueError, match="width"):
        enc.forward(params, 0, pts, inp, col=1)
    with pytest.raises(ValueError, match="rows"):
        enc.forward(params, 0, np.zeros((5, 2, 3), np.float32), inp)
    with pytest.raises(ValueError, match="does not fit"):
        enc.forward(params, 1, pts, inp)
    with pytest.raises(ValueError, match="valid"):
        enc.forward(params, 0, pts, inp, valid=np.ones((4, 3), bool))
    with pytest.raises(ValueError, match="float32"):
        enc.forward(params, 0, cla.zeros(queue, (4, 2, 3), np.int32), inp)
    with pytest.raises(TypeError, match="pyopencl"):
        enc.forward(params, 0, pts, np.zeros((4, enc.n_output_dims(2)), np.float32))
    with pytest.raises(ValueError, match="vector_width"):
        Encoding(EncodingConfig(**MIXED), queue, vector_width=3)


# ----------------------------------------------------------------------------- windows

def test_assemble_window_and_flags(queue):
    rng = np.random.default_rng(25)
    r0 = rng.uniform(0, 1, (5, 3, 3))
    r1 = rng.uniform(0, 1, (5, 3, 3))
    valid = np.array([[1, 1, 1], [1, 1, 0], [1, 0, 0], [0, 0, 0], [1, 1, 1]], bool)
    r0[1, 2] = np.nan                                   # missing slots may hold anything
    pts, pv = assemble_window(r0, r1, valid)
    assert pts.shape == (5, 6, 3) and pts.dtype == np.float32 and pv.dtype == np.uint8
    np.testing.assert_array_equal(pts[0, 0], r0[0, 0].astype(np.float32))   # r0_0, r1_0, r0_1 …
    np.testing.assert_array_equal(pts[0, 1], r1[0, 0].astype(np.float32))
    np.testing.assert_array_equal(pts[0, 4], r0[0, 2].astype(np.float32))
    np.testing.assert_array_equal(pv, np.repeat(valid, 2, axis=1).astype(np.uint8))
    assert np.all(pts[pv == 0] == 0.0)
    with pytest.raises(ValueError, match="non-finite"):
        r0b = r0.copy()
        r0b[0, 0, 0] = np.inf
        assemble_window(r0b, r1, valid)
    with pytest.raises(ValueError, match="valid"):
        assemble_window(r0, r1, valid[:, :2])
    # flags into the input matrix, host and device, other columns untouched
    host = np.full((5, 10), -3.0, np.float32)
    write_flags_host(host, valid, 6)
    np.testing.assert_array_equal(host[:, 6:9], valid.astype(np.float32))
    assert np.all(host[:, :6] == -3) and np.all(host[:, 9:] == -3)
    enc = Encoding(EncodingConfig(**MIXED), queue)
    dev = cla.to_device(queue, np.full((5, 10), -3.0, np.float32))
    enc.write_flags(valid, dev, 6)
    np.testing.assert_array_equal(dev.get(), host)
    with pytest.raises(ValueError, match="width"):
        enc.write_flags(valid, dev, 8)


def test_window_midpoints_kernel_equals_twin(queue):
    """cl/encoding.cl window_midpoints against reference.encoding.window_midpoints: equal bit
    for bit (one float32 add and an exact halving on both sides), with and without valid,
    for K = 1 and 3; odd P and mismatched shapes refused."""
    import pyopencl.array as cla

    from nif_cl.reference.encoding import window_midpoints

    enc = Encoding(EncodingConfig(), queue)
    rng = np.random.default_rng(31)
    for n, P in ((1, 2), (257, 2), (100, 6)):
        pts = rng.uniform(-2.0, 3.0, (n, P, 3)).astype(np.float32)
        pts[0, 0] = [1e38, -1e38, 3e38]          # overflowing sums: inf, as on the host
        pts[0, 1] = [3e38, -1e38, 3e38]
        val = rng.random((n, P)) > 0.3
        want, want_v = window_midpoints(pts, val)
        m = P + P // 2
        op = cla.empty(queue, (n, m, 3), np.float32)
        ov = cla.empty(queue, (n, m), np.uint8)
        enc.window_midpoints(cla.to_device(queue, pts),
                             cla.to_device(queue, val.astype(np.uint8)), op, ov)
        got = op.get()
        assert np.array_equal(got.view(np.uint32), want.view(np.uint32))
        assert np.array_equal(ov.get().astype(bool), want_v)
        enc.window_midpoints(cla.to_device(queue, pts), None, op, None)
        assert np.array_equal(op.get().view(np.uint32), want.view(np.uint32))
        assert window_midpoints(pts)[1] is None
    d = cla.zeros(queue, (4, 3, 3), np.float32)
    with pytest.raises(ValueError, match="P even"):
        enc.window_midpoints(d, None, cla.zeros(queue, (4, 4, 3), np.float32))
    with pytest.raises(ValueError, match="out_points"):
        enc.window_midpoints(cla.zeros(queue, (4, 2, 3), np.float32), None,
                             cla.zeros(queue, (4, 2, 3), np.float32))
    with pytest.raises(ValueError, match="P even"):
        window_midpoints(np.zeros((2, 3, 3)))
