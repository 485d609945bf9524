"""NeuralField (nif_cl/field.py): config round trip, sizes, one train step and a loss curve
against the float64 reference trainer (nif_cl/reference/trainer.py), a learning check on an
analytic torus, inference against the component twins, non-finite handling, determinism and
state round trips.  PoCL, seeded."""
import json
import math

import numpy as np
import pytest

from nif_cl.nn.encoding import EncodingConfig
from nif_cl.nn.field import LOGIT_RANGE, FieldConfig, NeuralField
from nif_cl.nn.loss import LossConfig
from nif_cl.nn.network import NetworkConfig
from nif_cl.nn.optim import OptimizerConfig
from nif_cl.reference import encoding as ref_enc
from nif_cl.reference import mlp as ref_mlp
from nif_cl.reference.trainer import ReferenceTrainer, reference_layout

# a K=1 window model: 2 points, 1 segment flag, 3 materials, paper encoding
CFG = FieldConfig(n_points=2, n_flags=1, n_materials=3)


def _batch(rng, n, m=3, p=2, hit_frac=0.6):
    pts = rng.random((n, p, 3)).astype(np.float32)
    valid = np.ones((n, p), bool)
    valid[rng.random(n) < 0.2, p - 1] = False          # some windows with a missing slot
    flags = valid[:, -1:].astype(np.uint8)
    t = np.zeros((n, 8), np.float32)
    t[:, 0] = rng.random(n) < hit_frac
    t[:, 1] = rng.uniform(0.05, 1.2, n)
    nv = rng.normal(size=(n, 3))
    t[:, 2:5] = nv / np.linalg.norm(nv, axis=1, keepdims=True)
    t[:, 5:8] = rng.random((n, 3))
    lab = rng.integers(0, m, n).astype(np.int32)
    return pts, valid, flags, t, lab


@pytest.fixture(scope="module")
def field(queue):
    return NeuralField(CFG, queue, seed=3)


# ----------------------------------------------------------------------------- config / sizes

def test_config_json_roundtrip_and_resolution():
    cfgs = [
        FieldConfig(),
        CFG,
        FieldConfig(encoding=EncodingConfig(n_frequencies=0, n_levels=3, log2_hashmap_size=12),
                    loss=LossConfig.baseline(),
                    optimizer=OptimizerConfig(learning_rate=3e-3, schedule="exponential"),
                    n_points=4, n_flags=2, width=32, hidden_layers=2, n_materials=5),
        FieldConfig(n_points=1, n_flags=0,
                    network=NetworkConfig.baseline(n_in=42, n_materials=4, bias=True)),
    ]
    for c in cfgs:
        s = c.to_json()
        assert json.loads(s) == json.loads(json.dumps(c.to_dict()))
        assert FieldConfig.from_json(s) == c
        assert FieldConfig.from_dict(c.to_dict()) == c
    net = FieldConfig().resolved_network()
    assert net.n_in == 2 * 42 + 1 and net.width == 64 and net.hidden_layers == 3
    # F=0: one γ point per input point, L=3 levels of Fdim=3 -> 9 columns per point
    assert cfgs[2].resolved_network().n_in == 4 * 9 + 2
    assert cfgs[3].resolved_network() == cfgs[3].network


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="n_in = 40"):
        FieldConfig(n_points=1, n_flags=0, network=NetworkConfig(n_in=40))
    with pytest.raises(ValueError, match="n_points"):
        FieldConfig(n_points=0)
    with pytest.raises(ValueError, match="n_flags"):
        FieldConfig(n_flags=-1)
    with pytest.raises(ValueError, match="width must be one of"):
        FieldConfig(width=48)
    with pytest.raises(ValueError, match="unknown FieldConfig field"):
        FieldConfig.from_dict({"n_points": 2, "depth": 3})
    with pytest.raises(ValueError, match="not a NeuralField config"):
        FieldConfig.from_dict({"otype": "PEHashGrid"})


def test_sizes_and_layout(field):
    enc, net = field.encoding, field.network
    assert field.n_params == enc.n_params + net.n_params + 5
    # paper encoding: two hashed levels (65^3 and 129^3 > 2^16) of 2^16 entries x 3 features
    assert enc.n_params == 2 * 2**16 * 3
    assert net.n_params == 85 * 64 + 2 * 64 * 64 + (8 + 3) * 64
    br = field.nbytes_breakdown()
    assert br == {"hash_grid": 4 * enc.n_params, "mlp": 4 * net.n_params, "loss": 20}
    assert field.nbytes == sum(br.values()) == 4 * field.n_params
    assert reference_layout(CFG) == field.layout                  # the twin rebuilds it
    assert field.buffer_size == field.layout.n_params >= field.n_params
    p = field.get_params()
    assert p.dtype == np.float32 and p.shape == (field.buffer_size,)
    assert np.all(p[field.layout["loss"].offset:][:5] == 0)      # s_i start at init_log_vars


# ----------------------------------------------------------------------------- vs reference

def test_one_step_matches_reference(queue):
    f = NeuralField(CFG, queue, seed=3)
    rng = np.random.default_rng(5)
    batch = _batch(rng, 256)
    p0 = f.get_params().astype(np.float64)
    ref = ReferenceTrainer(CFG, p0)
    lt = f.train_step(*batch)
    r = ref.step(*batch)
    assert lt.finite and r["applied"] and f.last_step_finite
    # the learned s_i after the step (first Adam step: -lr*sign(grad); float32 rounding)
    s_ref = ref.params[f.layout["loss"].offset:][:5]
    np.testing.assert_allclose(lt.log_vars, s_ref, rtol=0, atol=1e-7)
    np.testing.assert_array_equal(lt.log_vars, f.log_vars)
    # loss of the step: float32 forward of ~100-term dot products, 5 task means -> ~1e-6
    assert lt.total == pytest.approx(r["total"], rel=2e-5)
    for i, task in enumerate(("occlusion", "distance", "normal", "albedo", "material")):
        assert lt.L[task] == pytest.approx(r["loss"].L[i], rel=2e-5, abs=1e-7)
    gd = f.store.grads.get().astype(np.float64)
    gr = r["grads"]
    # gradients, relative to each block's largest entry.  Hash tables: float32 sums of up to
    # a few hundred weighted contributions per entry (measured 1.4e-5); MLP and s_i: float32
    # backprop through 4 layers and the 5 task means (measured 6e-7 and 2e-7).
    for name, rel in (("encoding", 1e-4), ("mlp", 2e-5), ("loss", 1e-5)):
        b = f.layout[name]
        scale = np.abs(gr[b.offset:b.end]).max()
        assert scale > 0
        err = np.abs(gd[b.offset:b.end] - gr[b.offset:b.end]).max()
        assert err <= rel * scale, (name, err, scale)
    # parameters after the first Adam step: the update is lr*g/(|g|+eps), i.e. +-lr on
    # every entry with g != 0, so the two agree to a few ulps of |p| <= 0.3 plus the update's
    # rounding (2e-6; measured max 3.5e-7) wherever both gradients have the same sign and
    # zero-ness.  They can differ by up to 2*lr only where float32 rounding of a γ point (the
    # kernel's sin/cos is within 2.1e-7) moves it into a neighbouring grid cell, giving an
    # entry a tiny gradient on one side only or of the other sign: rare (measured: none).
    pd = f.get_params().astype(np.float64)
    lr = CFG.optimizer.learning_rate
    moved = np.abs(ref.params - p0) > 0
    assert moved.sum() > 0.1 * f.layout["encoding"].size / 3   # many table entries touched
    d = np.abs(pd - ref.params)
    assert d.max() <= 2 * lr * (1 + 1e-6)
    assert (d[moved] > 2e-6).sum() <= 1e-3 * moved.sum()
    mlp = f.layout["mlp"]
    assert d[mlp.offset:mlp.end].max() <= 2e-6                 # no grid cells in the MLP


def test_weighted_step_matches_reference(queue):
    f = NeuralField(CFG, queue, seed=4)
    rng = np.random.default_rng(15)
    batch = _batch(rng, 160)
    w = rng.uniform(0.0, 3.0, 160).astype(np.float32)
    w[:10] = 0.0                                            # zero-weight samples count for nothing
    ref = ReferenceTrainer(CFG, f.get_params())
    lt = f.train_step(*batch, step_weight=w)
    r = ref.step(*batch, weights=w)
    assert lt.sum_w == pytest.approx(float(w.sum()), rel=1e-6)   # float32 sum of 160 weights
    assert lt.total == pytest.approx(r["total"], rel=2e-5)      # as in the unweighted step
    gd = f.store.grads.get().astype(np.float64)
    b = f.layout["mlp"]
    g = r["grads"][b.offset:b.end]
    assert np.abs(gd[b.offset:b.end] - g).max() <= 2e-5 * np.abs(g).max()
    with pytest.raises(ValueError, match="weights"):
        f.train_step(*batch, step_weight=-w)


def test_loss_curve_matches_reference(queue):
    # schedule on, so the field's lr_at(k) is checked against the twin's schedule too
    cfg = FieldConfig(n_points=2, n_flags=1, n_materials=3,
                      optimizer=OptimizerConfig(schedule="exponential", decay_rate=0.5,
                                                decay_interval=5))
    f = NeuralField(cfg, queue, seed=11)
    ref = ReferenceTrainer(cfg, f.get_params())
    rng = np.random.default_rng(6)
    batch = _batch(rng, 192)
    dev, host = [], []
    for k in range(15):
        assert f.learning_rate == pytest.approx(0.01 * 0.5 ** (k // 5), rel=1e-12)
        dev.append(f.train_step(*batch).total)
        host.append(ref.step(*batch)["total"])
    dev, host = np.array(dev), np.array(host)
    assert host[-1] < 0.5 * host[0]                        # it is training, not standing still
    # float32 vs float64 trajectories from the same init: they drift apart by rounding
    # (measured 1e-8..5e-6 relative over 15 steps for 3 seeds), with occasional jumps to
    # ~7e-5 when one Adam update differs in sign (a 2*lr step on one entry, see above).
    # 1e-3 stays above those and far below what a wrong gradient, lr or schedule gives (the
    # loss moves by > 1e-2 per step here).
    np.testing.assert_allclose(dev, host, rtol=1e-3)
    assert f.step == 15 and f.skipped_steps == 0


# ----------------------------------------------------------------------------- inference

def test_infer_matches_twins_and_chunking(field, queue):
    rng = np.random.default_rng(8)
    pts, valid, flags, _, _ = _batch(rng, 300)
    pts[~valid] = np.nan                                   # invalid slots may hold anything
    out = field.infer(pts, valid, flags)
    n, m = 300, 3
    shapes = {"occlusion": (n,), "hit_probability": (n,), "distance": (n,), "normal": (n, 3),
              "albedo": (n, 3), "material_logits": (n, m), "material": (n,)}
    assert {k: v.shape for k, v in out.items()} == shapes
    assert all(v.dtype == (np.int32 if k == "material" else np.float32) for k, v in out.items())
    # float64 twins of the encoding and the MLP heads on the same float32 parameters
    p = field.get_params().astype(np.float64)
    lay = field.layout
    clean = np.where(valid[..., None], pts, 0).astype(np.float32)
    x = np.concatenate([ref_enc.forward(p[lay["encoding"].offset:lay["encoding"].end], clean,
                                        CFG.encoding, valid), flags], axis=1)
    z, _ = ref_mlp.forward(p[lay["mlp"].offset:lay["mlp"].end], field.network_config, x)
    heads, mat = ref_mlp.heads(z, field.network_config)
    # float32 network vs float64: ~100-term dot products of O(1) values through 4 layers;
    # outputs are O(1), so 1e-4 absolute is ~100x the float32 rounding (test_mlp bounds it)
    assert np.abs(out["occlusion"] - z[:, 0]).max() < 1e-4       # the logit, not p
    assert np.abs(out["hit_probability"] - heads[:, 0]).max() < 1e-4
    assert np.abs(out["distance"] - heads[:, 1]).max() < 1e-4
    # the normal head divides by |z_n|, which scales z's absolute error by 1/|z_n|
    zn = np.linalg.norm(z[:, 2:5], axis=1, keepdims=True)
    assert np.all(np.abs(out["normal"] - heads[:, 2:5]) < 1e-4 / np.minimum(zn, 1.0))
    assert np.abs(out["albedo"] - heads[:, 5:8]).max() < 1e-4
    assert np.abs(out["material_logits"] - heads[:, 8:]).max() < 1e-4
    np.testing.assert_allclose(np.linalg.norm(out["normal"], axis=1), 1.0, atol=1e-5)
    assert np.all((out["albedo"] >= 0) & (out["albedo"] <= 1))
    close = np.sort(z[:, 8:], axis=1)
    clear = close[:, -1] - close[:, -2] > 1e-3                    # no near-tie of logits
    assert np.array_equal(out["material"][clear], mat[clear])
    # chunking changes nothing (same kernels per sample)
    small = NeuralField(CFG, queue, seed=3, infer_chunk=64)
    small.set_params(field.get_params())
    out2 = small.infer(pts, valid, flags)
    for k in out:
        np.testing.assert_array_equal(out2[k], out[k])
    # default flags are all ones
    a = field.infer(pts[:5], valid[:5])
    b = field.infer(pts[:5], valid[:5], np.ones((5, 1)))
    np.testing.assert_array_equal(a["distance"], b["distance"])


def test_logit_saturation_is_clipped():
    lo, hi = LOGIT_RANGE
    # float32 sigmoid: exp(-z) overflows below -88.72 (p = 0); p rounds to 1 from log(2^24)
    assert lo == pytest.approx(-math.log(np.finfo(np.float32).max), abs=0.01)
    assert hi == pytest.approx(math.log(2.0 ** 24), abs=0.01)


# ----------------------------------------------------------------------------- learning

_C = np.array([0.5, 0.5, 0.5])
_R, _r = 0.28, 0.1


def _torus(rng, n):
    """Points (half uniform in the cube, half within 2r of the torus core) and the targets:
    hit = inside the solid torus (sdf < 0), distance = |sdf|, normal = grad sdf, albedo a
    smooth colour field, material = which half (x > 0.5)."""
    p = rng.random((n, 3))
    near = rng.random(n) < 0.5
    k = int(near.sum())
    th, ph = rng.uniform(0, 2 * np.pi, k), rng.uniform(0, 2 * np.pi, k)
    rad = rng.uniform(0, 2 * _r, k)
    ring = _R + rad * np.cos(ph)
    p[near] = _C + np.stack([ring * np.cos(th), rad * np.sin(ph), ring * np.sin(th)], 1)
    q = p - _C
    a = np.hypot(q[:, 0], q[:, 2])
    u = np.stack([a - _R, q[:, 1]], 1)
    ln = np.linalg.norm(u, axis=1)
    sdf = ln - _r
    radial = np.stack([q[:, 0], 0 * a, q[:, 2]], 1) / a[:, None]
    grad = (u[:, :1] * radial + u[:, 1:] * np.array([0.0, 1.0, 0.0])) / ln[:, None]
    t = np.zeros((n, 8), np.float32)
    t[:, 0] = sdf < 0
    t[:, 1] = np.abs(sdf)
    t[:, 2:5] = grad
    t[:, 5] = 0.5 + 0.4 * np.sin(6 * p[:, 0])
    t[:, 6] = 0.5 + 0.4 * np.cos(5 * p[:, 1])
    t[:, 7] = p[:, 2]
    return p[:, None, :].astype(np.float32), t, (p[:, 0] > 0.5).astype(np.int32)


def test_learns_an_analytic_torus(queue):
    cfg = FieldConfig(n_points=1, n_flags=0, n_materials=2)
    f = NeuralField(cfg, queue, seed=0)
    rng = np.random.default_rng(1)
    pe, te, le = _torus(np.random.default_rng(99), 20000)      # held-out points
    first, last = [], []
    for k in range(300):
        p, t, lab = _torus(rng, 4096)
        lt = f.train_step(p, None, None, t, lab)
        assert lt.finite
        (first if k < 10 else last if k >= 290 else []).append(lt.L)
    L0 = {key: np.mean([d[key] for d in first]) for key in first[0]}
    L1 = {key: np.mean([d[key] for d in last]) for key in last[0]}
    # measured (first 10 vs last 10 steps, seeds 0-3): occlusion BCE x30-45, normal 1-cos
    # x10-15, material cross-entropy x7-28
    assert L1["occlusion"] < L0["occlusion"] / 10
    assert L1["normal"] < L0["normal"] / 4
    assert L1["material"] < L0["material"] / 4
    o = f.infer(pe)
    hit = te[:, 0] > 0.5
    pred = o["occlusion"] > 0
    acc = (pred == hit).mean()
    bal = 0.5 * (pred[hit].mean() + (~pred[~hit]).mean())
    ang = np.degrees(np.arccos(np.clip((o["normal"][hit] * te[hit, 2:5]).sum(1), -1, 1))).mean()
    alb = np.abs(o["albedo"][hit] - te[hit, 5:8]).mean()
    mat = (o["material"][hit] == le[hit]).mean()
    dist = np.abs(o["distance"][hit] - te[hit, 1]).mean()
    dist_const = np.abs(np.median(te[hit, 1]) - te[hit, 1]).mean()  # best constant guess
    # measured after 300 steps (seed 0; seeds 1-3 in brackets): accuracy 0.995 (0.992-0.994),
    # balanced 0.994 (0.993), normal error 18 deg (16-20), albedo L1 0.096 (0.08-0.10; 0.26
    # at init), material 0.986 (0.976-0.993), distance MAE 0.008 (0.006-0.011; it oscillates
    # during training) vs 0.025 for the best constant.
    # Thresholds leave room for other seeds/devices but fail on a model that does not learn
    # (at init: accuracy 0.52, balanced 0.50, normal error 90 deg, material 0.49).
    assert acc > 0.97 and bal > 0.97
    assert ang < 30.0
    assert alb < 0.15
    assert mat > 0.9
    assert dist < 0.7 * dist_const


# ----------------------------------------------------------------------------- non-finite

def test_nan_inputs_raise_clear_errors(field):
    rng = np.random.default_rng(2)
    pts, valid, flags, t, lab = _batch(rng, 64)
    bad = pts.copy()
    bad[3, 0, 1] = np.nan
    with pytest.raises(ValueError, match=r"non-finite rest point in a valid slot \(sample 3, point 0\)"):
        field.train_step(bad, valid, flags, t, lab)
    with pytest.raises(ValueError, match="non-finite rest point"):
        field.infer(bad, valid, flags)
    tb = t.copy()
    i = int(np.flatnonzero(t[:, 0] > 0.5)[0])
    tb[i, 1] = np.inf
    with pytest.raises(ValueError, match=f"targets row {i} is a hit with a non-finite"):
        field.train_step(pts, valid, flags, tb, lab)
    with pytest.raises(ValueError, match="flags must be 0 or 1"):
        field.train_step(pts, valid, np.full((64, 1), 0.5), t, lab)
    with pytest.raises(ValueError, match=r"points must be \(N, 2, 3\)"):
        field.infer(pts[:, :1])
    with pytest.raises(ValueError, match="not finite"):
        field.set_params(np.full(field.buffer_size, np.nan, np.float32))
    assert field.step == 0                         # nothing was enqueued by the failures


def test_diverging_lr_skips_steps_and_keeps_params_finite(queue):
    cfg = FieldConfig(n_points=2, n_flags=1, n_materials=3,
                      optimizer=OptimizerConfig(learning_rate=1e6))
    f = NeuralField(cfg, queue, seed=0)
    batch = _batch(np.random.default_rng(4), 256)
    lt = f.train_step(*batch)            # the first step is finite and moves weights by 1e6
    assert lt.finite and f.last_step_finite
    after_first = f.get_params()
    flagged = []
    for _ in range(4):
        lt = f.train_step(*batch)
        flagged.append((not lt.finite, not f.last_step_finite))
    # measured: from step 2 on the forward overflows, every step is flagged and skipped
    assert all(a and b for a, b in flagged)
    assert f.skipped_steps == 4 and f.step == 5
    p = f.get_params()
    assert np.all(np.isfinite(p))
    np.testing.assert_array_equal(p, after_first)   # skipped steps leave params untouched
    # lowering the rate does not unstick it (the weights are already huge), but the API works
    f.set_learning_rate(1e-3)
    assert f.learning_rate == 1e-3 and f.config.optimizer.learning_rate == 1e-3


# ----------------------------------------------------------------------------- determinism / state

def test_determinism_and_state_roundtrip(queue):
    rng = np.random.default_rng(9)
    batches = [_batch(rng, 200) for _ in range(6)]
    a = NeuralField(CFG, queue, seed=7)
    b = NeuralField(CFG, queue, seed=7)
    c = NeuralField(CFG, queue, seed=8)
    assert a.deterministic                       # PoCL CPU: private-table encoding backward
    np.testing.assert_array_equal(a.get_params(), b.get_params())
    assert not np.array_equal(a.get_params(), c.get_params())
    for bt in batches[:3]:
        a.train_step(*bt)
        b.train_step(*bt)
    np.testing.assert_array_equal(a.get_params(), b.get_params())   # bit-identical
    state = a.state_dict()
    json.dumps({k: v for k, v in state.items() if k not in ("params", "optimizer")})
    c.load_state_dict(state)                     # a different seed's field takes the state
    assert c.step == 3
    for bt in batches[3:]:
        a.train_step(*bt)
        c.train_step(*bt)
    np.testing.assert_array_equal(a.get_params(), c.get_params())   # moments restored too
    other = NeuralField(FieldConfig(n_points=2, n_flags=1, n_materials=2), queue)
    with pytest.raises(ValueError, match="different model"):
        other.load_state_dict(state)


def test_midpoints_field_is_a_plain_field_of_expanded_points(queue):
    """FieldConfig.midpoints (K = 2: 4 points + 2 midpoints): infer and two training steps
    equal, bit for bit, a plain 6-point field with the same parameters fed the twin's
    expanded points (reference.encoding.window_midpoints), with some invalid slots; the
    midpoint scratch is reused for smaller batches; odd n_points and non-bool values are
    refused; the dict round-trips."""
    from nif_cl.reference.encoding import window_midpoints

    cfg = FieldConfig(n_points=4, n_flags=2, n_materials=3, midpoints=True)
    assert cfg.n_encoded_points == 6 and cfg.n_in == 6 * 42 + 2
    assert FieldConfig.from_dict(cfg.to_dict()) == cfg
    A = NeuralField(cfg, queue, seed=5)
    B = NeuralField(FieldConfig(n_points=6, n_flags=2, n_materials=3), queue, seed=0)
    B.set_params(A.get_params())
    rng = np.random.default_rng(41)
    for n in (700, 300):
        pts, valid, _, t, lab = _batch(rng, n, p=4)
        valid[rng.random(n) < 0.3, 1] = False
        flags = valid[:, 1::2].astype(np.uint8)
        pe, ve = window_midpoints(pts, valid)
        ra, rb = A.infer(pts, valid, flags), B.infer(pe, ve, flags)
        for k in ra:
            assert np.array_equal(ra[k], rb[k]), k
        sa = A.train_step(pts, valid, flags, t, lab)
        sb = B.train_step(pe, ve, flags, t, lab)
        assert sa.total == sb.total
        assert np.array_equal(A.get_params(), B.get_params())
    assert A._mid["cap"] == 700
    with pytest.raises(ValueError, match="even n_points"):
        FieldConfig(n_points=3, midpoints=True)
    with pytest.raises(ValueError, match="midpoints must be True or False"):
        FieldConfig(midpoints=1)
    # with_midpoints: a given network's n_in follows (the baseline presets give one)
    base = FieldConfig(n_points=2, n_flags=1, network=NetworkConfig(n_in=85))
    wm = base.with_midpoints()
    assert wm.midpoints and wm.network.n_in == 127 == wm.n_in
    assert wm.with_midpoints(False) == base
