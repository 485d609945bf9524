"""Fused MLP (cl/mlp.cl, nif_cl.nn.network) against its float64 twin (nif_cl.reference.mlp),
and the twin's backward against central finite differences.

Tolerances: the device computes in float32 and the twin in float64.  For the forward
pass the test derives a first-order worst-case bound from the twin itself: every output
is a chain of dot products whose float32 rounding error is at most
``(sum of the dot-product lengths along the chain) * 2^-24 * E``, where ``E`` is the same
network evaluated on |x| with |weights| (the sum of the magnitudes of all the terms);
``ROUND_SLACK`` = 2 covers the heads' own few roundings.  That bound cannot fail on a
correct kernel, and a wrong index or layout gives errors of order E, orders of magnitude
above it.
"""
import json
import math

import numpy as np
import pyopencl.array as cla
import pytest

from nif_cl.nn.loss import LOSS_OUT, LOSS_OUT_SIZE, Loss, LossConfig, LossTerms
from nif_cl.nn.network import SUPPORTED_WIDTHS, Network, NetworkConfig, default_rows
from nif_cl.reference import mlp as rm

U32 = 2.0 ** -24  # float32 unit roundoff
ROUND_SLACK = 2.0


# --------------------------------------------------------------------------- helpers

def _rand_block(net, rng, bias_scale=0.1):
    p = net.init_params(rng)
    if net.config.bias:
        p[net.n_weights:] = rng.normal(0.0, bias_scale, net.n_params - net.n_weights)
    return p


def _targets(rng, n, m, hit_frac=0.6):
    t = np.zeros((n, 8), np.float32)
    t[:, 0] = rng.random(n) < hit_frac
    t[:, 1] = rng.uniform(0.0, 1.5, n)
    nv = rng.normal(size=(n, 3))
    t[:, 2:5] = nv / np.linalg.norm(nv, axis=1, keepdims=True)
    t[:, 5:8] = rng.random((n, 3))
    lab = rng.integers(0, m, n).astype(np.int32)
    return t, lab


def _envelope(block, cfg, x):
    """The network on |x| with |weights| and |biases|, no ReLU clipping: for every raw
    output the sum of magnitudes of all the terms that float32 rounding acts on."""
    ws, bs = rm.unpack(block, cfg)
    a = np.abs(np.asarray(x, np.float64))
    for l in range(cfg.hidden_layers):
        a = a @ np.abs(ws[l]) + (np.abs(bs[l]) if bs is not None else 0.0)
    return a @ np.abs(ws[-1]) + (np.abs(bs[-1]) if bs is not None else 0.0)


def _chain_len(cfg):
    return cfg.n_in + (cfg.hidden_layers - 1) * cfg.width + cfg.width + cfg.hidden_layers + 1


# --------------------------------------------------------------------------- config

def test_config_defaults_and_json_roundtrip():
    c = NetworkConfig()
    assert (c.n_in, c.width, c.hidden_layers, c.n_materials) == (42, 64, 3, 1)
    assert c.distance_activation == "relu" and c.bias is False
    assert c.n_out == 9
    for cfg in (c, NetworkConfig(n_in=7, width=128, hidden_layers=1, n_materials=5,
                                 distance_activation="sigmoid", max_distance=2.5, bias=True),
                NetworkConfig.baseline(n_in=3)):
        s = cfg.to_json()
        assert json.loads(s) == cfg.to_dict()
        assert NetworkConfig.from_json(s) == cfg
        assert NetworkConfig.from_json(cfg.to_dict()) == cfg
    assert NetworkConfig.baseline().distance_activation == "sigmoid"


@pytest.mark.parametrize("kw, match", [
    (dict(width=48), "width must be one of"),
    (dict(width=0), "width must be one of"),
    (dict(hidden_layers=0), "hidden_layers must be"),
    (dict(n_materials=0), "n_materials must be"),
    (dict(n_in=0), "n_in must be"),
    (dict(n_in=2.5), "n_in must be an integer"),
    (dict(width=True), "width must be an integer"),
    (dict(distance_activation="tanh"), "distance_activation"),
    (dict(max_distance=0.0), "max_distance"),
    (dict(max_distance=float("inf")), "max_distance"),
    (dict(bias="yes"), "bias must be a bool"),
])
def test_bad_config_values_raise(kw, match):
    with pytest.raises(ValueError, match=match):
        NetworkConfig(**kw)


def test_from_json_rejects_unknown_keys():
    with pytest.raises(ValueError, match="unknown NetworkConfig keys"):
        NetworkConfig.from_json(json.dumps({"width": 64, "depth": 3}))


def test_supported_widths_and_default_rows():
    assert SUPPORTED_WIDTHS == (16, 32, 64, 128)
    assert [default_rows(w) for w in SUPPORTED_WIDTHS] == [8, 8, 4, 2]
    # 8-lane devices (AVX2): half the rows (their float16 takes two registers)
    assert [default_rows(w, 8) for w in SUPPORTED_WIDTHS] == [8, 4, 2, 1]


# --------------------------------------------------------------------------- parameters

def test_param_count_blocks_and_init(queue):
    cfg = NetworkConfig(n_in=42, width=64, hidden_layers=3, n_materials=4, bias=True)
    net = Network(cfg, queue)
    n_w = 42 * 64 + 2 * 64 * 64 + 12 * 64
    assert net.n_weights == n_w
    assert net.n_params == n_w + 3 * 64 + 12
    names = [(b.name, b.offset, b.size, b.group) for b in net.param_blocks]
    assert names == [("mlp.weights", 0, n_w, "mlp_weights"),
                     ("mlp.biases", n_w, 3 * 64 + 12, "mlp_biases")]
    no_bias = Network(NetworkConfig(n_in=42, width=64, hidden_layers=3, n_materials=4), queue)
    assert no_bias.n_params == n_w and len(no_bias.param_blocks) == 1

    p1 = net.init_params(np.random.default_rng(7))
    p2 = net.init_params(np.random.default_rng(7))
    p3 = net.init_params(np.random.default_rng(8))
    assert p1.dtype == np.float32 and p1.shape == (net.n_params,)
    np.testing.assert_array_equal(p1, p2)  # seeded: identical
    assert not np.array_equal(p1, p3)
    assert np.all(p1[n_w:] == 0)  # biases start at zero
    ws, _ = rm.unpack(p1.astype(np.float64), cfg)
    for l, w in enumerate(ws):
        fan_in = w.shape[0]
        bound = math.sqrt((3.0 if l == cfg.hidden_layers else 6.0) / fan_in)
        assert np.abs(w).max() <= bound
        # uniform on [-b, b]: the largest of >= 768 draws is within 2 % of b
        assert np.abs(w).max() > 0.98 * bound
    with pytest.raises(TypeError, match="seeded numpy.random.Generator"):
        net.init_params(7)
    # the ReLU distance head starts alive: non-negative weights on non-negative inputs
    assert np.all(ws[-1][:, 1] >= 0) and np.any(ws[-1][:, 1] > 0)
    x = np.random.default_rng(1).uniform(0, 1, (500, 42))
    z, _ = rm.forward(p1.astype(np.float64), cfg, x)
    assert np.all(z[:, 1] >= 0)
    sig = Network(NetworkConfig(n_in=42, width=64, hidden_layers=3, n_materials=4,
                                distance_activation="sigmoid"), queue)
    ws_s, _ = rm.unpack(sig.init_params(np.random.default_rng(7)).astype(np.float64), sig.config)
    assert (ws_s[-1][:, 1] < 0).any()  # the sigmoid head keeps the symmetric draw


def test_reference_pack_unpack_roundtrip():
    cfg = NetworkConfig(n_in=5, width=16, hidden_layers=2, n_materials=3, bias=True)
    rng = np.random.default_rng(1)
    lay = rm.layout(cfg)
    block = rng.normal(size=lay.n_params)
    ws, bs = rm.unpack(block, cfg)
    assert [w.shape for w in ws] == [(5, 16), (16, 16), (16, 11)]
    np.testing.assert_array_equal(rm.pack(ws, bs, cfg), block)
    # the output layer is stored transposed: row j of the stored matrix is head j
    o = lay.w_offsets[-1]
    np.testing.assert_array_equal(block[o:o + 16], ws[-1][:, 0])


# --------------------------------------------------------------------------- inference

INFER_CASES = [
    # (width, hidden, materials, n_in, bias, distance activation)
    (16, 1, 1, 5, False, "relu"),
    (16, 3, 17, 16, True, "relu"),
    (32, 2, 3, 42, True, "sigmoid"),
    (32, 1, 5, 1, False, "sigmoid"),
    (64, 3, 4, 42, False, "relu"),
    (64, 1, 9, 33, True, "sigmoid"),
    (128, 2, 2, 17, True, "relu"),
    (128, 3, 1, 84, False, "relu"),
]


@pytest.mark.parametrize("w,h,m,n_in,bias,act", INFER_CASES)
def test_infer_matches_twin(queue, w, h, m, n_in, bias, act):
    rng = np.random.default_rng(1000 + w + 10 * h + m)
    cfg = NetworkConfig(n_in=n_in, width=w, hidden_layers=h, n_materials=m, bias=bias,
                        distance_activation=act)
    net = Network(cfg, queue)
    n = 389  # not a multiple of any work-group size or rows per work-item
    stride = n_in + 3  # padded rows; padding holds garbage the kernel must not read
    offset = 7  # an unaligned block start inside a bigger params buffer
    block = _rand_block(net, rng)
    params = np.concatenate([rng.normal(size=offset), block, rng.normal(size=5)]).astype(np.float32)
    x = rng.normal(0.0, 1.0, (n, stride)).astype(np.float32)
    x[:, n_in:] = np.nan
    res = net.infer(cla.to_device(queue, params), cla.to_device(queue, x), offset=offset)
    out, mat, nonf = res.outputs.get(), res.material.get(), res.nonfinite.get()
    assert out.shape == (n, 8 + m) and mat.shape == (n,)
    assert nonf[0] == 0

    b64 = block.astype(np.float64)
    xs = x[:, :n_in].astype(np.float64)
    z_ref, _ = rm.forward(b64, cfg, xs)
    ref, mat_ref = rm.heads(z_ref, cfg)
    bound = ROUND_SLACK * _chain_len(cfg) * U32 * _envelope(b64, cfg, xs)  # (n, n_out)
    # raw logits (materials): the bound itself
    assert np.all(np.abs(out[:, 8:] - ref[:, 8:]) <= bound[:, 8:])
    # sigmoid heads are 1/4-Lipschitz, relu 1-Lipschitz (+ float32 rounding of the head)
    sig = [0, 5, 6, 7] + ([1] if act == "sigmoid" else [])
    scale = np.array([cfg.max_distance if (j == 1 and act == "sigmoid") else 1.0 for j in sig])
    assert np.all(np.abs(out[:, sig] - ref[:, sig]) <= 0.25 * scale * bound[:, sig] + 4 * U32 * scale)
    if act == "relu":
        assert np.all(np.abs(out[:, 1] - ref[:, 1]) <= bound[:, 1])
    # normalized normal: |n/|n| - m/|m|| <= 2 |n - m| / |n| (+ rounding of the division)
    nr = np.linalg.norm(z_ref[:, 2:5], axis=1)
    nb = np.linalg.norm(bound[:, 2:5], axis=1)
    assert np.all(np.linalg.norm(out[:, 2:5] - ref[:, 2:5], axis=1) <= 2 * nb / nr + 8 * U32)
    # argmax: must agree wherever the reference's top-2 margin exceeds twice the bound
    if m > 1:
        zl = np.sort(z_ref[:, 8:], axis=1)
        clear = (zl[:, -1] - zl[:, -2]) > 2 * bound[:, 8:].max(1)
        assert clear.mean() > 0.5  # the check covers most rows (the bound is worst-case)
        np.testing.assert_array_equal(mat[clear], mat_ref[clear])
    else:
        assert np.all(mat == 0)


@pytest.mark.parametrize("rows", [1, 2, 8])
def test_infer_rows_and_group_sizes_agree(queue, rows):
    """Every samples-per-work-item choice computes the same per-sample arithmetic in the
    same order, so the results are bitwise equal (also across work-group sizes)."""
    rng = np.random.default_rng(5)
    cfg = NetworkConfig(n_in=20, width=32, hidden_layers=2, n_materials=3, bias=True)
    base = Network(cfg, queue, infer_rows=4)
    block = _rand_block(base, rng)
    x = rng.normal(size=(131, 20)).astype(np.float32)
    pd = cla.to_device(queue, block)
    ref = base.infer(pd, x).outputs.get()
    other = Network(cfg, queue, infer_rows=rows, infer_group_size=16 if rows != 2 else 128)
    np.testing.assert_array_equal(other.infer(pd, x).outputs.get(), ref)


def test_infer_flags_nonfinite_inputs(queue):
    rng = np.random.default_rng(11)
    cfg = NetworkConfig(n_in=10, width=16, hidden_layers=2, n_materials=2)
    net = Network(cfg, queue)
    block = _rand_block(net, rng)
    x = rng.normal(size=(50, 10)).astype(np.float32)
    x[3, 4] = np.nan
    x[17, 0] = np.inf
    x[49, 9] = -np.inf
    res = net.infer(cla.to_device(queue, block), x)
    out, mat = res.outputs.get(), res.material.get()
    assert res.nonfinite.get()[0] == 3
    bad = np.zeros(50, bool)
    bad[[3, 17, 49]] = True
    assert np.all(np.isnan(out[bad])) and np.all(mat[bad] == -1)
    assert np.all(np.isfinite(out[~bad])) and np.all(mat[~bad] >= 0)
    # the counter is reset by every call
    res2 = net.infer(cla.to_device(queue, block), x[~bad], nonfinite=res.nonfinite)
    assert res2.nonfinite.get()[0] == 0


def test_infer_bad_arguments(queue):
    cfg = NetworkConfig(n_in=10, width=16, hidden_layers=1)
    net = Network(cfg, queue)
    p = cla.to_device(queue, net.init_params(np.random.default_rng(0)))
    x = np.zeros((4, 10), np.float32)
    with pytest.raises(ValueError, match="params holds"):
        net.infer(p, x, offset=1)
    with pytest.raises(ValueError, match="inputs row stride 8"):
        net.infer(p, np.zeros((4, 8), np.float32))
    with pytest.raises(ValueError, match="inputs must be float32"):
        net.infer(p, np.zeros((4, 10), np.float64))
    with pytest.raises(ValueError, match="params must be float32"):
        net.infer(cla.to_device(queue, net.init_params(np.random.default_rng(0)).astype(np.float64)), x)
    with pytest.raises(TypeError, match="params must be"):
        net.infer(np.zeros(net.n_params, np.float32), x)
    with pytest.raises(ValueError, match="n must be >= 1"):
        net.infer(p, x, n=0)
    with pytest.raises(ValueError, match="offset must be >= 0"):
        net.infer(p, x, offset=-1)
    with pytest.raises(TypeError, match="NetworkConfig"):
        Network({"width": 64}, queue)


# --------------------------------------------------------------------------- training

def _train(queue, net, loss, block, log_vars, x, t, lab, weights=None, **kw):
    params = np.concatenate([block, log_vars]).astype(np.float32)
    pd = cla.to_device(queue, params)
    gd = cla.to_device(queue, np.full(params.size, 123.0, np.float32))  # overwritten
    lo, dx = net.train_step(loss, pd, gd, x, t, lab, loss_offset=net.n_params,
                            weights=weights, accumulate=False, **kw)
    g = gd.get()
    return Loss.read(lo), g[:net.n_params], g[net.n_params:], (dx.get() if dx is not None else None)


def _grad_tol(g_ref, cfg):
    """Float32 gradient error scale: each entry is a sum over the batch (<= 64 per tile,
    then the per-group partial sums) of products propagated back through the chain of
    dot products (length _chain_len); with errors relative to the largest terms we allow
    (chain + 64 + groups) * 2^-24 relative to the matrix's largest gradient, times 10
    for the conditioning of the log-distance term (its derivative 2r/(d+eps) amplifies
    the forward error of d by up to ~1/(d+eps)).  Measured errors on the cases here are
    0.1-4 % of the bound with the factor 50, i.e. at most ~1/5 of this one."""
    return 10 * (_chain_len(cfg) + 64 + 16) * U32 * np.abs(g_ref).max()


TRAIN_CASES = [
    # (width, hidden, materials, n_in, bias, n)
    (16, 1, 2, 5, True, 1),
    (32, 2, 3, 42, False, 63),
    (64, 3, 4, 42, True, 1000),
    (128, 2, 5, 17, False, 130),
]


@pytest.mark.parametrize("w,h,m,n_in,bias,n", TRAIN_CASES)
def test_train_step_matches_twin(queue, w, h, m, n_in, bias, n):
    rng = np.random.default_rng(2000 + w + h + m + n)
    cfg = NetworkConfig(n_in=n_in, width=w, hidden_layers=h, n_materials=m, bias=bias)
    net = Network(cfg, queue)
    loss = Loss(LossConfig())
    block = _rand_block(net, rng)
    log_vars = rng.normal(0.0, 0.3, 5).astype(np.float32)
    x = rng.normal(size=(n, n_in)).astype(np.float32)
    t, lab = _targets(rng, n, m)
    terms, g, gs, dx = _train(queue, net, loss, block, log_vars, x, t, lab)
    ref = rm.train_step(block.astype(np.float64), log_vars.astype(np.float64), cfg,
                        loss.config, x, t, lab)
    r = ref["loss"]
    # loss values: sums of n float32 terms of size ~|L| (rtol 1e-5 ~ 100 u, for n <= 1000
    # with the per-tile and per-group partial sums)
    assert terms.total == pytest.approx(r.total, rel=1e-5, abs=1e-6)
    for i, task in enumerate(("occlusion", "distance", "normal", "albedo", "material")):
        assert terms.L[task] == pytest.approx(r.L[i], rel=1e-5, abs=1e-6)
        assert terms.terms[task] == pytest.approx(r.terms[i], rel=1e-5, abs=1e-6)
    assert terms.sum_w == r.sum_w and terms.sum_w_hit == r.sum_w_hit  # exact small integers
    assert not terms.flag and terms.n_bad_samples == 0 and terms.n_nonfinite_grads == 0
    lay = rm.layout(cfg)
    for o, shp in zip(lay.w_offsets, lay.w_shapes):  # per weight matrix
        sl = slice(o, o + shp[0] * shp[1])
        assert np.abs(g[sl] - ref["grad"][sl]).max() <= _grad_tol(ref["grad"][sl], cfg)
    if bias:
        sl = slice(lay.n_weights, lay.n_params)
        assert np.abs(g[sl] - ref["grad"][sl]).max() <= _grad_tol(ref["grad"][sl], cfg)
    # s_i gradients: 0.5 - k exp(-s) L, from the loss values above (rtol as for L)
    np.testing.assert_allclose(gs, ref["grad_log_vars"], rtol=1e-5, atol=1e-6)
    assert np.abs(dx - ref["d_inputs"]).max() <= _grad_tol(ref["d_inputs"], cfg)


def test_twin_backward_matches_finite_differences():
    """Float64 twin: analytic gradients (MLP block, d_inputs, s_i) vs central differences
    with h = 1e-6: truncation ~h^2 |f'''| ~ 1e-12 and rounding ~1e-16/h ~ 1e-10, so 1e-6
    relative to the largest gradient leaves room; a seeded draw never puts a ReLU or L1
    kink within h of a sample (checked by the pass)."""
    rng = np.random.default_rng(3)
    cfg = NetworkConfig(n_in=5, width=16, hidden_layers=2, n_materials=3, bias=True)
    lcfg = LossConfig()
    n = 24
    lay = rm.layout(cfg)
    net_block = np.concatenate([rng.uniform(-0.6, 0.6, lay.n_weights),
                                rng.normal(0.0, 0.2, lay.n_params - lay.n_weights)])
    lv = rng.normal(0.0, 0.3, 5)
    x = rng.normal(size=(n, 5))
    t, lab = _targets(rng, n, 3)
    t = t.astype(np.float64)
    ref = rm.train_step(net_block, lv, cfg, lcfg, x, t, lab)

    def f(b=net_block, s=lv, xx=x):
        return rm.total_loss(b, s, cfg, lcfg, xx, t, lab)

    hstep = 1e-6

    def fd(vec, fn):
        out = np.empty(vec.size)
        for i in range(vec.size):
            vp, vm = vec.copy(), vec.copy()
            vp.flat[i] += hstep
            vm.flat[i] -= hstep
            out[i] = (fn(vp) - fn(vm)) / (2 * hstep)
        return out.reshape(vec.shape)

    g_fd = fd(net_block, lambda b: f(b=b))
    np.testing.assert_allclose(ref["grad"], g_fd, rtol=1e-5, atol=1e-6 * np.abs(g_fd).max())
    s_fd = fd(lv, lambda s: f(s=s))
    np.testing.assert_allclose(ref["grad_log_vars"], s_fd, rtol=1e-5, atol=1e-8)
    x_fd = fd(x, lambda xx: f(xx=xx))
    np.testing.assert_allclose(ref["d_inputs"], x_fd, rtol=1e-5, atol=1e-6 * np.abs(x_fd).max())


def test_device_gradient_matches_device_finite_differences(queue):
    """Spot check of the device gradient against central differences of the device loss
    itself (float32), on output-layer weights and biases (the hidden activations do not
    move, so no ReLU kink is crossed) of the smooth heads (occlusion, sigmoid distance with
    log-MSE, normal, material; not the L1 albedo) and on the s_i.  h = 1e-2: the float32
    rounding of the total (a sum of 256 O(1) terms: ~sqrt(256) * 2^-24 ~ 1e-6) gives
    ~5e-5 of FD noise, the truncation h^2 |d3f|/6 ~2e-5; so 2e-4 + 0.1 % (measured
    differences: <= 2.3e-5), far below a wrong gradient's O(|g|)."""
    rng = np.random.default_rng(9)
    cfg = NetworkConfig(n_in=8, width=16, hidden_layers=2, n_materials=3, bias=True,
                        distance_activation="sigmoid")
    lcfg = LossConfig(distance_loss="log_mse")
    net, loss = Network(cfg, queue), Loss(lcfg)
    n = 256
    block = _rand_block(net, rng, 0.3)
    lv = rng.normal(0.0, 0.3, 5).astype(np.float32)
    x = rng.normal(size=(n, 8)).astype(np.float32)
    t, lab = _targets(rng, n, 3)
    params = np.concatenate([block, lv]).astype(np.float32)
    pd = cla.to_device(queue, params)
    gd = cla.zeros(queue, params.size, np.float32)
    lo, _ = net.train_step(loss, pd, gd, x, t, lab, loss_offset=net.n_params, write_d_inputs=False)
    g = gd.get()
    lay = rm.layout(cfg)
    o_out = lay.w_offsets[-1]
    # output-layer rows of the occlusion, distance, normal and material heads (smooth in
    # these weights: the hidden activations do not move), the output biases, and the s_i
    picks = [o_out + 0 * 16 + 3, o_out + 1 * 16 + 5, o_out + 2 * 16 + 7, o_out + 4 * 16 + 1,
             o_out + 8 * 16 + 2, o_out + 10 * 16 + 9, lay.b_offsets[-1] + 0,
             lay.b_offsets[-1] + 3, net.n_params + 0, net.n_params + 1, net.n_params + 4]
    h = 1e-2
    out = cla.zeros(queue, LOSS_OUT_SIZE, np.float32)
    for i in picks:
        vals = []
        for sgn in (1, -1):
            pp = params.copy()
            pp[i] += sgn * h
            net.train_step(loss, cla.to_device(queue, pp), gd, x, t, lab,
                           loss_offset=net.n_params, write_d_inputs=False, loss_out=out)
            vals.append(float(out.get()[LOSS_OUT["total"]]))
        fdv = (vals[0] - vals[1]) / (2 * h)
        assert abs(fdv - g[i]) <= 2e-4 + 1e-3 * abs(g[i]), (i, fdv, g[i])


def test_train_options_accumulate_offsets_strides_determinism(queue):
    rng = np.random.default_rng(21)
    cfg = NetworkConfig(n_in=12, width=32, hidden_layers=2, n_materials=2)
    net, loss = Network(cfg, queue), Loss()
    n = 200
    block = _rand_block(net, rng)
    lv = np.zeros(5, np.float32)
    t, lab = _targets(rng, n, 2)
    x = rng.normal(size=(n, 12)).astype(np.float32)
    # layout: [pad 3][loss 5][pad 2][mlp] -- any offsets, loss block first
    off_l, off_m = 3, 10
    params = np.zeros(off_m + net.n_params + 4, np.float32)
    params[off_l:off_l + 5] = lv
    params[off_m:off_m + net.n_params] = block
    pd = cla.to_device(queue, params)
    sentinel = np.float32(-77.0)
    gd = cla.to_device(queue, np.full(params.size, sentinel, np.float32))
    xs = np.full((n, 16), np.nan, np.float32)  # strided inputs, NaN padding never read
    xs[:, :12] = x
    dxs = cla.to_device(queue, np.full((n, 20), sentinel, np.float32))
    lo, dx = net.train_step(loss, pd, gd, xs, t, lab, mlp_offset=off_m, loss_offset=off_l,
                            d_inputs=dxs, accumulate=False)
    g1 = gd.get()
    d1 = dxs.get()
    assert dx is dxs
    # only the two blocks are written
    assert np.all(g1[:off_l] == sentinel) and np.all(g1[off_l + 5:off_m] == sentinel)
    assert np.all(g1[off_m + net.n_params:] == sentinel)
    assert np.all(d1[:, 12:] == sentinel)  # d_inputs padding columns untouched
    ref = rm.train_step(block.astype(np.float64), lv.astype(np.float64), cfg, loss.config, x, t, lab)
    gm = g1[off_m:off_m + net.n_params]
    assert np.abs(gm - ref["grad"]).max() <= _grad_tol(ref["grad"], cfg)
    np.testing.assert_allclose(g1[off_l:off_l + 5], ref["grad_log_vars"], rtol=1e-5, atol=1e-6)
    # deterministic: a second identical step gives bitwise the same results
    net.train_step(loss, pd, gd, xs, t, lab, mlp_offset=off_m, loss_offset=off_l, d_inputs=dxs,
                   accumulate=False)
    np.testing.assert_array_equal(gd.get(), g1)
    np.testing.assert_array_equal(dxs.get(), d1)
    # the default (accumulate=True, the nif_cl.nn.params contract) adds onto what is there
    net.train_step(loss, pd, gd, xs, t, lab, mlp_offset=off_m, loss_offset=off_l, d_inputs=dxs)
    g2 = gd.get()
    blocks = np.r_[off_l:off_l + 5, off_m:off_m + net.n_params]
    np.testing.assert_array_equal(g2[blocks], 2 * g1[blocks])  # x + x is exact in float32
    assert np.all(g2[:off_l] == sentinel) and np.all(g2[off_m + net.n_params:] == sentinel)
    # write_d_inputs=False leaves d_inputs alone and returns None
    before = dxs.get()
    _, none = net.train_step(loss, pd, gd, xs, t, lab, mlp_offset=off_m, loss_offset=off_l,
                             write_d_inputs=False)
    assert none is None
    np.testing.assert_array_equal(dxs.get(), before)


@pytest.mark.parametrize("kw", [dict(train_tile=16, train_rows=1, train_groups=1),
                                dict(train_tile=128, train_rows=4, train_groups=3),
                                dict(train_tile=16, train_rows=8),
                                dict(train_tile=32, train_rows=2, train_groups=40)])
def test_train_work_decompositions_agree(queue, kw):
    """Tiles, rows per work-item and work-group counts change only the order of the
    float32 sums: the results agree with the default within the gradient tolerance."""
    rng = np.random.default_rng(31)
    cfg = NetworkConfig(n_in=9, width=32, hidden_layers=2, n_materials=3, bias=True)
    loss = Loss()
    base = Network(cfg, queue)
    other = Network(cfg, queue, **kw)
    n = 517
    block = _rand_block(base, rng)
    lv = rng.normal(0, 0.2, 5).astype(np.float32)
    x = rng.normal(size=(n, 9)).astype(np.float32)
    t, lab = _targets(rng, n, 3)
    a = _train(queue, base, loss, block, lv, x, t, lab)
    b = _train(queue, other, loss, block, lv, x, t, lab)
    assert b[0].total == pytest.approx(a[0].total, rel=1e-5)
    assert np.abs(b[1] - a[1]).max() <= _grad_tol(a[1], cfg)
    np.testing.assert_allclose(b[2], a[2], rtol=1e-5, atol=1e-6)
    assert np.abs(b[3] - a[3]).max() <= _grad_tol(a[3], cfg)


def test_train_tile_respects_device_limits(queue):
    from nif_cl import runtime

    dev = runtime.device_info(queue)
    cfg = NetworkConfig(n_in=42, width=128, hidden_layers=3, n_materials=4)
    net = Network(cfg, queue)
    tile = net.train_tile(Loss())
    assert net.local_bytes(tile) <= dev.local_mem_size
    assert tile // net.train_rows <= dev.max_work_group_size
    with pytest.raises(ValueError, match="power of two"):
        Network(cfg, queue, train_tile=48).train_tile(Loss())
    with pytest.raises(ValueError, match="power of two >= 16"):
        Network(cfg, queue, train_tile=8, train_rows=1).train_tile(Loss())
    with pytest.raises(ValueError, match="train_rows must be"):
        Network(cfg, queue, train_rows=3)


def test_train_bad_arguments(queue):
    cfg = NetworkConfig(n_in=6, width=16, hidden_layers=1, n_materials=2)
    net, loss = Network(cfg, queue), Loss()
    rng = np.random.default_rng(0)
    params = np.concatenate([net.init_params(rng), np.zeros(5, np.float32)])
    pd = cla.to_device(queue, params)
    gd = cla.zeros(queue, params.size, np.float32)
    x = np.zeros((10, 6), np.float32)
    t, lab = _targets(rng, 10, 2)
    with pytest.raises(ValueError, match="overlaps"):
        net.train_step(loss, pd, gd, x, t, lab, loss_offset=3)
    with pytest.raises(ValueError, match="grads holds"):
        net.train_step(loss, pd, cla.zeros(queue, 10, np.float32), x, t, lab,
                       loss_offset=net.n_params)
    with pytest.raises(TypeError, match="nif_cl.nn.loss.Loss"):
        net.train_step(LossConfig(), pd, gd, x, t, lab, loss_offset=net.n_params)
    with pytest.raises(ValueError, match="labels must be integers"):
        net.train_step(loss, pd, gd, x, t, lab.astype(np.float32), loss_offset=net.n_params)
    with pytest.raises(ValueError, match="targets must be"):
        net.train_step(loss, pd, gd, x, t[:, :7], lab, loss_offset=net.n_params)


def test_loss_terms_read_back_layout():
    a = np.arange(LOSS_OUT_SIZE, dtype=np.float32)
    lt = LossTerms.from_array(a)
    assert lt.total == 0.0 and lt.L["occlusion"] == 1.0 and lt.terms["material"] == 10.0
    assert (lt.sum_w, lt.sum_w_hit, lt.n_bad_samples, lt.n_nonfinite_grads) == (11, 12, 13, 14)
    assert lt.flag and not lt.finite
    with pytest.raises(ValueError, match="expected 16"):
        LossTerms.from_array(a[:5])
