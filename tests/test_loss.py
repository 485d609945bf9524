"""Multi-task loss (nif_cl.nn.loss; arithmetic inside cl/mlp.cl's training kernel) against
its float64 twin (nif_cl.reference.loss), the twin against central finite differences,
every baseline switch, hit-only masking and the bad-sample / non-finite flags."""
import json

import numpy as np
import pyopencl.array as cla
import pytest

from nif_cl.nn.loss import (LOSS_OUT, LOSS_OUT_SIZE, TASKS, Loss, LossConfig, check_targets,
                         pack_targets)
from nif_cl.nn.network import Network, NetworkConfig
from nif_cl.reference import loss as rl
from nif_cl.reference import mlp as rm

U32 = 2.0 ** -24


def _targets(rng, n, m, hit_frac=0.6):
    t = np.zeros((n, 8), np.float32)
    t[:, 0] = rng.random(n) < hit_frac
    t[:, 1] = rng.uniform(0.0, 1.5, n)
    nv = rng.normal(size=(n, 3))
    t[:, 2:5] = nv / np.linalg.norm(nv, axis=1, keepdims=True)
    t[:, 5:8] = rng.random((n, 3))
    lab = rng.integers(0, m, n).astype(np.int32)
    return t, lab


# --------------------------------------------------------------------------- config

def test_config_defaults_json_and_switches():
    c = LossConfig()
    assert c.weighting == "uncertainty" and c.distance_loss == "auto"
    assert c.distance_eps == 1e-3 and c.normal_eps == 1e-6
    assert c.fixed_weights == (1.0,) * 5 and c.init_log_vars == (0.0,) * 5
    assert c.task_priorities == (1.0,) * 5 and c.loss_floors == (0.0,) * 5
    assert c.resolved_distance_loss("relu") == "log_mse"
    assert c.resolved_distance_loss("sigmoid") == "mse"
    assert LossConfig(distance_loss="mse").resolved_distance_loss("relu") == "mse"
    assert LossConfig.baseline().weighting == "fixed"
    for cfg in (c, LossConfig(weighting="fixed", distance_loss="log_mse", distance_eps=0.01,
                              normal_eps=1e-4, fixed_weights=(1, 2, 3, 4, 5),
                              init_log_vars=0.5),
                LossConfig(task_priorities=(1, 1, 1, 8, 1), loss_floors=(0, 0, 0, 0.01, 0))):
        s = cfg.to_json()
        assert json.loads(s) == cfg.to_dict()
        assert LossConfig.from_json(s) == cfg
    assert LossConfig(init_log_vars=0.5).init_log_vars == (0.5,) * 5


@pytest.mark.parametrize("kw, match", [
    (dict(weighting="learned"), "weighting must be one of"),
    (dict(distance_loss="l1"), "distance_loss must be one of"),
    (dict(distance_eps=0.0), "distance_eps must be > 0"),
    (dict(distance_eps=float("nan")), "distance_eps must be finite"),
    (dict(normal_eps=-1e-6), "normal_eps must be > 0"),
    (dict(fixed_weights=(1, 1, 1)), "needs 5 values"),
    (dict(fixed_weights=(1, 1, -1, 1, 1)), "must be >= 0"),
    (dict(init_log_vars=(0, 0, 0, 0, float("inf"))), "must be finite"),
    (dict(fixed_weights=("a",) * 5), "must be a number"),
    (dict(task_priorities=(1, 1, 1, 0, 1)), "task_priorities must be > 0"),
    (dict(loss_floors=(0, 0, 0, -0.01, 0)), "loss_floors must be >= 0"),
    (dict(task_priorities=(1, 1, float("nan"), 1, 1)), "must be finite"),
])
def test_bad_config_values_raise(kw, match):
    with pytest.raises(ValueError, match=match):
        LossConfig(**kw)


def test_from_json_rejects_unknown_keys():
    with pytest.raises(ValueError, match="unknown LossConfig keys"):
        LossConfig.from_json({"weighting": "fixed", "gamma": 2})


def test_loss_component_params_and_defines():
    loss = Loss(LossConfig(init_log_vars=(0.1, 0.2, 0.3, 0.4, 0.5)))
    assert loss.n_params == 5
    assert [tuple(b) for b in loss.param_blocks] == [("loss.log_vars", 0, 5, "loss_log_vars")]
    np.testing.assert_array_equal(loss.init_params(np.random.default_rng(0)),
                                  np.float32([0.1, 0.2, 0.3, 0.4, 0.5]))
    d = Loss(LossConfig.baseline()).defines(NetworkConfig.baseline())
    assert d["LOSS_WEIGHTING"] == 1 and d["LOSS_DIST"] == 1
    d = Loss().defines(NetworkConfig())
    assert d["LOSS_WEIGHTING"] == 0 and d["LOSS_DIST"] == 0
    # the paper's loss compiles without the priority / floor code (cl/loss.h LOSS_EXTRAS:
    # written with p = 1 the same value rounds differently, and the default training drifted)
    assert d["LOSS_EXTRAS"] == 0
    for kw in (dict(task_priorities=(1, 1, 1, 4, 1)), dict(loss_floors=(0, 0, 0, 0.01, 0))):
        assert Loss(LossConfig(**kw)).defines(NetworkConfig())["LOSS_EXTRAS"] == 1
    with pytest.raises(TypeError, match="LossConfig"):
        Loss({"weighting": "fixed"})
    assert TASKS == ("occlusion", "distance", "normal", "albedo", "material")
    assert LOSS_OUT["total"] == 0 and LOSS_OUT["flag"] == LOSS_OUT_SIZE - 1


def test_pack_and_check_targets():
    n = 6
    t = pack_targets([1, 0, 1, 1, 0, 1], distance=np.arange(n), normal=np.ones((n, 3)),
                     albedo=np.full((n, 3), 0.5))
    assert t.shape == (n, 8) and t.dtype == np.float32
    np.testing.assert_array_equal(t[:, 1], np.arange(n))
    lab = np.zeros(n, np.int32)
    check_targets(t, lab, 2)
    # a miss may carry anything in the unused columns (distance = inf for a miss)
    t2 = t.copy()
    t2[1, 1:] = np.inf
    lab2 = lab.copy()
    lab2[4] = -1
    check_targets(t2, lab2, 2)
    bad = [
        (lambda a, b: (a[:, :7], b), "targets must be"),
        (lambda a, b: (a, b[:4]), "labels must be"),
        (lambda a, b: (a, b.astype(np.float32)), "labels must be integers"),
        (lambda a, b: (a.__setitem__((2, 0), np.nan) or a, b), "non-finite value at row 2"),
        (lambda a, b: (a.__setitem__((3, 4), np.nan) or a, b), "row 3 is a hit with a non-finite"),
        (lambda a, b: (a.__setitem__((5, 1), -0.5) or a, b), "row 5 is a hit with a negative distance"),
        (lambda a, b: (a, b.__setitem__(2, 2) or b), r"labels\[2\] = 2 is outside \[0, 2\)"),
    ]
    for f, match in bad:
        a, b = f(t.copy(), lab.copy())
        with pytest.raises(ValueError, match=match):
            check_targets(a, b, 2)
    with pytest.raises(ValueError, match=r"weights\[1\]"):
        check_targets(t, lab, 2, weights=np.float32([1, -1, 1, 1, 1, 1]))


# --------------------------------------------------------------------------- twin vs FD

NET_SWITCHES = [
    # (distance activation, weighting, distance loss)
    ("relu", "uncertainty", "auto"),     # proposed: log-MSE
    ("sigmoid", "fixed", "auto"),        # LSNIF baseline: normalized MSE, fixed weights
    ("sigmoid", "uncertainty", "auto"),
    ("relu", "fixed", "auto"),
    ("relu", "uncertainty", "mse"),
    ("sigmoid", "uncertainty", "log_mse"),
]


@pytest.mark.parametrize("act,weighting,dl", NET_SWITCHES)
def test_twin_loss_gradients_match_finite_differences(act, weighting, dl):
    """dTotal/dz and dTotal/ds of the float64 twin against central differences
    (h = 1e-6: truncation ~1e-12, rounding ~1e-10; kinks of relu/L1 are never within h
    of a seeded random draw, which the pass confirms)."""
    rng = np.random.default_rng(100 + NET_SWITCHES.index((act, weighting, dl)))
    net_cfg = NetworkConfig(n_in=3, width=16, hidden_layers=1, n_materials=4,
                            distance_activation=act)
    # task priorities other than 1 (only read by the uncertainty weighting)
    lcfg = LossConfig(weighting=weighting, distance_loss=dl,
                      fixed_weights=(1.0, 0.5, 2.0, 1.5, 0.7),
                      task_priorities=(1.0, 2.0, 0.5, 8.0, 1.5),
                      loss_floors=(0.0, 0.5, 0.0, 2.0, 0.2))
    n = 30
    z = rng.normal(size=(n, net_cfg.n_out))
    z[:, 1] = rng.uniform(0.05, 2.0, n) * np.where(rng.random(n) < 0.8, 1, -1)
    t, lab = _targets(rng, n, 4)
    t = t.astype(np.float64)
    w = rng.uniform(0.2, 2.0, n)
    s = rng.normal(0, 0.5, 5)
    s[3] = -0.3          # below its floor's log(2 * 0.5 * 2.0) = 0.69: the clamped side
    s[1] = 0.2           # above its floor's log(0.5) = -0.69
    res = rl.loss_and_grad(z, t, lab, s, net_cfg, lcfg, weights=w)
    h = 1e-6

    def total(zz, ss):
        return rl.loss_and_grad(zz, t, lab, ss, net_cfg, lcfg, weights=w).total

    dz_fd = np.zeros_like(z)
    for idx in np.ndindex(*z.shape):
        zp, zm = z.copy(), z.copy()
        zp[idx] += h
        zm[idx] -= h
        dz_fd[idx] = (total(zp, s) - total(zm, s)) / (2 * h)
    np.testing.assert_allclose(res.dz, dz_fd, rtol=1e-5, atol=1e-7 * np.abs(dz_fd).max())
    ds_fd = np.array([(total(z, s + h * e) - total(z, s - h * e)) / (2 * h) for e in np.eye(5)])
    np.testing.assert_allclose(res.d_log_vars, ds_fd, rtol=1e-5, atol=1e-9)
    if weighting == "fixed":
        assert np.all(res.d_log_vars == 0)
        np.testing.assert_allclose(res.total, (np.array(lcfg.fixed_weights) * res.L).sum())
    else:
        # each task's whole term is scaled by its priority (LossConfig.task_priorities)
        # each task's whole term is scaled by its priority, and s_i enters the weight no
        # lower than log(2 k_i L_floor) (LossConfig.loss_floors; 0 = no floor)
        p = np.array(lcfg.task_priorities)
        fl = np.array(lcfg.loss_floors)
        s_w = np.where(fl > 0, np.maximum(s, np.log(2 * rl.KIND * np.maximum(fl, 1e-300))), s)
        np.testing.assert_allclose(res.terms, p * (rl.KIND * np.exp(-s_w) * res.L + 0.5 * s_w),
                                   rtol=1e-12)
        assert res.d_log_vars[3] == 0.0      # s_3 below its floor: constant, gradient 0


def test_task_priorities_scale_the_weight_at_the_log_variance_optimum():
    """With s_i at its optimum (dTotal/ds_i = 0) the effective weight of L_i is
    p_i / (2 L_i): a priority multiplies it, where a constant on L_i alone would cancel."""
    rng = np.random.default_rng(105)
    net_cfg = NetworkConfig(n_in=3, width=16, hidden_layers=1, n_materials=4)
    t, lab = _targets(rng, 40, 4)
    z = rng.normal(size=(40, net_cfg.n_out))
    z[:, 1] = rng.uniform(0.05, 2.0, 40)
    prio = np.array([1.0, 2.0, 0.5, 8.0, 1.5])
    base = rl.loss_and_grad(z, t, lab, np.zeros(5), net_cfg, LossConfig())
    s_opt = np.log(2 * rl.KIND * base.L)            # d/ds [k e^-s L + s/2] = 0
    for p in (np.ones(5), prio):
        cfg = LossConfig(task_priorities=tuple(p))
        res = rl.loss_and_grad(z, t, lab, s_opt, net_cfg, cfg)
        np.testing.assert_allclose(res.d_log_vars, 0.0, atol=1e-12)   # still the optimum
        lam = p * rl.KIND * np.exp(-s_opt)
        np.testing.assert_allclose(lam, p / (2 * base.L), rtol=1e-12)


def test_twin_task_definitions():
    """Spot values of each per-sample loss against hand-computed formulas."""
    net_cfg = NetworkConfig(n_in=1, width=16, hidden_layers=1, n_materials=3)
    lcfg = LossConfig()
    z = np.zeros((1, 11))
    z[0, 0] = 2.0            # occlusion logit
    z[0, 1] = 0.5            # distance (relu)
    z[0, 2:5] = [3.0, 0, 0]  # normal, unnormalized
    z[0, 5:8] = [0, 0, 0]    # albedo -> 0.5
    z[0, 8:] = [1.0, 2.0, 3.0]
    t = np.float64([[1, 0.25, 0, 1, 0, 0.5, 0.25, 1.0]])
    lab = np.int32([1])
    l, _ = rl.per_sample(z, t, lab, net_cfg, lcfg)
    assert l[0, 0] == pytest.approx(np.log1p(np.exp(-2.0)))
    assert l[0, 1] == pytest.approx(np.log((0.5 + 1e-3) / (0.25 + 1e-3)) ** 2)
    assert l[0, 2] == pytest.approx(1.0, abs=1e-9)  # orthogonal: 1 - cos = 1
    assert l[0, 3] == pytest.approx((0 + 0.25 + 0.5) / 3)
    assert l[0, 4] == pytest.approx(np.log(np.exp([1, 2, 3]).sum()) - 2.0)
    res = rl.loss_and_grad(z, t, lab, np.zeros(5), net_cfg, lcfg)
    np.testing.assert_allclose(res.terms, rl.KIND * l[0])
    base = NetworkConfig.baseline(n_in=1, width=16, hidden_layers=1, n_materials=3, max_distance=2.0)
    l2, _ = rl.per_sample(z, t, lab, base, LossConfig.baseline())
    sig = 1 / (1 + np.exp(-0.5))
    assert l2[0, 1] == pytest.approx((sig - 0.25 / 2.0) ** 2)


# --------------------------------------------------------------------------- device vs twin

def _setup(queue, rng, act="relu", lcfg=None, m=3, n_in=6, width=16, hidden=1, bias=True,
           max_distance=None):
    extra = {} if max_distance is None else {"max_distance": max_distance}
    cfg = NetworkConfig(n_in=n_in, width=width, hidden_layers=hidden, n_materials=m,
                        distance_activation=act, bias=bias, **extra)
    net = Network(cfg, queue)
    block = net.init_params(rng)
    if bias:
        block[net.n_weights:] = rng.normal(0, 0.2, net.n_params - net.n_weights)
    return cfg, net, Loss(lcfg or LossConfig()), block


def _run(queue, net, loss, block, lv, x, t, lab, weights=None, device_data=False):
    params = np.concatenate([block, lv]).astype(np.float32)
    pd = cla.to_device(queue, params)
    gd = cla.to_device(queue, np.full(params.size, np.nan, np.float32))  # overwritten
    if device_data:  # device arrays skip the host validation: the kernel must flag
        x, t, lab = (cla.to_device(queue, np.ascontiguousarray(a)) for a in (x, t, lab))
        if weights is not None:
            weights = cla.to_device(queue, weights)
    lo, dx = net.train_step(loss, pd, gd, x, t, lab, loss_offset=net.n_params, weights=weights,
                            accumulate=False)
    g = gd.get()
    return lo.get(), g[:net.n_params], g[net.n_params:], dx.get()


def _compare(out, g, gs, dx, ref, n_hint):
    """Device vs twin.  Loss values: float32 sums of n_hint terms (rtol 2e-5 ~ 300 u
    covers n_hint <= 1000 with partial sums, and the log-distance conditioning).
    Gradients: relative to the largest entry, 2e-4 (~3000 u: the chain of a 1-hidden
    16-wide net is short, but 2r/(d+eps) amplifies float32 errors of d near 0 by up to
    1/eps = 1000; measured errors on these tests are at most 1/20 of each bound)."""
    r = ref["loss"]
    assert out[LOSS_OUT["total"]] == pytest.approx(r.total, rel=2e-5, abs=1e-6)
    np.testing.assert_allclose(out[1:6], r.L, rtol=2e-5, atol=1e-6)
    np.testing.assert_allclose(out[6:11], r.terms, rtol=2e-5, atol=1e-6)
    assert out[LOSS_OUT["sum_w"]] == pytest.approx(r.sum_w, rel=1e-6)
    assert out[LOSS_OUT["sum_w_hit"]] == pytest.approx(r.sum_w_hit, rel=1e-6)
    scale = max(np.abs(ref["grad"]).max(), 1e-30)
    assert np.abs(g - ref["grad"]).max() <= 2e-4 * scale
    np.testing.assert_allclose(gs, ref["grad_log_vars"], rtol=2e-5, atol=1e-6)
    dscale = max(np.abs(ref["d_inputs"]).max(), 1e-30)
    assert np.abs(dx - ref["d_inputs"]).max() <= 2e-4 * dscale


@pytest.mark.parametrize("act,weighting,dl", NET_SWITCHES)
def test_device_loss_and_gradients_match_twin_for_every_switch(queue, act, weighting, dl):
    rng = np.random.default_rng(200 + NET_SWITCHES.index((act, weighting, dl)))
    lcfg = LossConfig(weighting=weighting, distance_loss=dl,
                      fixed_weights=(1.0, 0.5, 2.0, 1.5, 0.7),
                      task_priorities=(1.0, 2.0, 0.5, 8.0, 1.5),
                      loss_floors=(0.0, 0.5, 0.0, 2.0, 0.2))
    # max_distance 1.0 < the targets' 1.5: a third of the sigmoid head's targets are clamped
    cfg, net, loss, block = _setup(queue, rng, act, lcfg, max_distance=1.0)
    n = 150  # not a multiple of the tile
    x = rng.normal(size=(n, cfg.n_in)).astype(np.float32)
    t, lab = _targets(rng, n, cfg.n_materials)
    assert (t[:, 1] > cfg.max_distance).mean() > 0.2
    lv = rng.normal(0, 0.4, 5).astype(np.float32)
    lv[3], lv[1] = -0.3, 0.2      # one s_i below its floor (clamped), one above
    out, g, gs, dx = _run(queue, net, loss, block, lv, x, t, lab)
    ref = rm.train_step(block.astype(np.float64), lv.astype(np.float64), cfg, lcfg, x, t, lab)
    _compare(out, g, gs, dx, ref, n)
    if weighting == "uncertainty":   # the clamped s_i: constant below its floor
        assert gs[3] == 0.0 and gs[1] != 0.0
    assert out[LOSS_OUT["flag"]] == 0 and out[LOSS_OUT["n_bad_samples"]] == 0
    if weighting == "fixed":
        assert np.all(gs == 0)


def test_per_sample_weights(queue):
    rng = np.random.default_rng(77)
    cfg, net, loss, block = _setup(queue, rng)
    n = 97
    x = rng.normal(size=(n, cfg.n_in)).astype(np.float32)
    t, lab = _targets(rng, n, cfg.n_materials)
    w = rng.uniform(0, 3, n).astype(np.float32)
    w[::7] = 0.0  # zero weights are allowed and count for nothing
    lv = rng.normal(0, 0.3, 5).astype(np.float32)
    out, g, gs, dx = _run(queue, net, loss, block, lv, x, t, lab, weights=w)
    ref = rm.train_step(block.astype(np.float64), lv.astype(np.float64), cfg, loss.config,
                        x, t, lab, weights=w)
    _compare(out, g, gs, dx, ref, n)
    assert out[LOSS_OUT["sum_w"]] == pytest.approx(w.astype(np.float64).sum(), rel=1e-6)
    assert np.all(dx[::7] == 0)  # a zero-weight sample has no input gradient
    # integer weights equal duplicating samples
    w2 = np.where(np.arange(n) % 2 == 0, 2.0, 1.0).astype(np.float32)
    a = _run(queue, net, loss, block, lv, x, t, lab, weights=w2)
    rep = np.repeat(np.arange(n), w2.astype(int))
    b = _run(queue, net, loss, block, lv, x[rep], t[rep], lab[rep])
    assert a[0][0] == pytest.approx(b[0][0], rel=2e-6)
    assert np.abs(a[1] - b[1]).max() <= 2e-5 * np.abs(b[1]).max()


# --------------------------------------------------------------------------- masking

def test_no_hits_masks_hit_tasks(queue):
    rng = np.random.default_rng(41)
    cfg, net, loss, block = _setup(queue, rng, bias=False)
    n = 70
    x = rng.normal(size=(n, cfg.n_in)).astype(np.float32)
    t, lab = _targets(rng, n, cfg.n_materials, hit_frac=0.0)
    t[:, 1:] = np.nan  # a miss's unused targets are never read: NaN is fine
    lab[:] = -1
    lv = rng.normal(0, 0.3, 5).astype(np.float32)
    out, g, gs, dx = _run(queue, net, loss, block, lv, x, t, lab)
    assert out[LOSS_OUT["flag"]] == 0 and np.isfinite(out[0])
    assert out[LOSS_OUT["sum_w_hit"]] == 0
    assert np.all(out[2:6] == 0) and np.all(out[7:11] == 0)  # hit tasks: no L, no term
    assert np.all(gs[1:] == 0)  # ... and no s_i gradient (zero-count guard)
    # only the occlusion head has weight gradients in the output layer
    lay = rm.layout(cfg)
    wout = g[lay.w_offsets[-1]:lay.n_weights].reshape(cfg.n_out, cfg.width)
    assert np.any(wout[0] != 0) and np.all(wout[1:] == 0)
    tt = np.nan_to_num(t)
    ref = rm.train_step(block.astype(np.float64), lv.astype(np.float64), cfg, loss.config,
                        x, tt, np.zeros(n, np.int32))
    _compare(out, g, gs, dx, ref, n)
    assert out[0] == pytest.approx(np.exp(-lv[0]) * ref["loss"].L[0] + 0.5 * lv[0], rel=2e-5)


def test_all_hits(queue):
    rng = np.random.default_rng(43)
    cfg, net, loss, block = _setup(queue, rng)
    n = 64 * 3 + 1
    x = rng.normal(size=(n, cfg.n_in)).astype(np.float32)
    t, lab = _targets(rng, n, cfg.n_materials, hit_frac=1.0)
    lv = np.zeros(5, np.float32)
    out, g, gs, dx = _run(queue, net, loss, block, lv, x, t, lab)
    ref = rm.train_step(block.astype(np.float64), lv.astype(np.float64), cfg, loss.config, x, t, lab)
    _compare(out, g, gs, dx, ref, n)
    assert out[LOSS_OUT["sum_w_hit"]] == n == out[LOSS_OUT["sum_w"]]


# --------------------------------------------------------------------------- bad data

BAD_CASES = {
    "nan_input": lambda x, t, lab, w: x.__setitem__((5, 2), np.nan),
    "inf_input": lambda x, t, lab, w: x.__setitem__((0, 0), -np.inf),
    "nan_hit_target": lambda x, t, lab, w: (t.__setitem__((9, 0), 1.0), t.__setitem__((9, 6), np.nan)),
    "nan_occlusion_target": lambda x, t, lab, w: t.__setitem__((11, 0), np.nan),
    "label_out_of_range": lambda x, t, lab, w: (t.__setitem__((13, 0), 1.0), lab.__setitem__(13, 3)),
    "negative_distance": lambda x, t, lab, w: (t.__setitem__((20, 0), 1.0), t.__setitem__((20, 1), -0.1)),
    "negative_weight": lambda x, t, lab, w: w.__setitem__(30, -1.0),
    "nan_weight": lambda x, t, lab, w: w.__setitem__(31, np.nan),
}
BAD_ROW = {"nan_input": 5, "inf_input": 0, "nan_hit_target": 9, "nan_occlusion_target": 11,
           "label_out_of_range": 13, "negative_distance": 20, "negative_weight": 30,
           "nan_weight": 31}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_samples_are_flagged_and_excluded(queue, case):
    """A bad sample in device data: flagged (count, flag, total NaN), excluded from the
    counts, sums and gradients, its d_inputs row zero; the rest matches the twin."""
    rng = np.random.default_rng(51)
    cfg, net, loss, block = _setup(queue, rng)
    n = 90
    x = rng.normal(size=(n, cfg.n_in)).astype(np.float32)
    t, lab = _targets(rng, n, cfg.n_materials)
    w = np.ones(n, np.float32)
    BAD_CASES[case](x, t, lab, w)
    lv = rng.normal(0, 0.3, 5).astype(np.float32)
    out, g, gs, dx = _run(queue, net, loss, block, lv, x, t, lab, weights=w, device_data=True)
    assert out[LOSS_OUT["n_bad_samples"]] == 1
    assert out[LOSS_OUT["flag"]] == 1
    assert np.isnan(out[LOSS_OUT["total"]])
    assert np.all(np.isfinite(g)) and np.all(np.isfinite(gs)) and np.all(np.isfinite(dx))
    assert np.all(dx[BAD_ROW[case]] == 0)
    ok = np.ones(n, bool)
    ok[BAD_ROW[case]] = False
    assert out[LOSS_OUT["sum_w"]] == n - 1
    ref = rm.train_step(block.astype(np.float64), lv.astype(np.float64), cfg, loss.config,
                        x[ok], t[ok], lab[ok], weights=w[ok])
    np.testing.assert_allclose(out[1:6], ref["loss"].L, rtol=2e-5, atol=1e-6)
    assert np.abs(g - ref["grad"]).max() <= 2e-4 * np.abs(ref["grad"]).max()
    np.testing.assert_allclose(gs, ref["grad_log_vars"], rtol=2e-5, atol=1e-6)
    # the twin's own bad-sample handling agrees with dropping the row
    ref_full = rm.train_step(block.astype(np.float64), lv.astype(np.float64), cfg, loss.config,
                             x, t, lab, weights=w)
    assert ref_full["loss"].n_bad == 1
    np.testing.assert_allclose(ref_full["grad"], ref["grad"], rtol=1e-12, atol=1e-15)


def test_host_data_is_validated_before_launch(queue):
    rng = np.random.default_rng(52)
    cfg, net, loss, block = _setup(queue, rng)
    n = 20
    x = rng.normal(size=(n, cfg.n_in)).astype(np.float32)
    t, lab = _targets(rng, n, cfg.n_materials, hit_frac=1.0)
    lab[4] = 7
    with pytest.raises(ValueError, match=r"labels\[4\] = 7 is outside \[0, 3\)"):
        _run(queue, net, loss, block, np.zeros(5, np.float32), x, t, lab)


def test_nonfinite_gradients_are_flagged(queue):
    """s_0 = -200: exp(200) overflows float32, the occlusion coefficient is inf and the
    gradients are not finite: counted, flagged, total NaN."""
    rng = np.random.default_rng(53)
    cfg, net, loss, block = _setup(queue, rng)
    n = 40
    x = rng.normal(size=(n, cfg.n_in)).astype(np.float32)
    t, lab = _targets(rng, n, cfg.n_materials)
    lv = np.float32([-200, 0, 0, 0, 0])
    out, g, gs, dx = _run(queue, net, loss, block, lv, x, t, lab)
    assert out[LOSS_OUT["n_nonfinite_grads"]] > 0
    assert out[LOSS_OUT["flag"]] == 1 and np.isnan(out[0])
    assert out[LOSS_OUT["n_bad_samples"]] == 0
    assert not np.all(np.isfinite(g))


def test_flag_clears_on_the_next_good_batch(queue):
    rng = np.random.default_rng(54)
    cfg, net, loss, block = _setup(queue, rng)
    n = 40
    x = rng.normal(size=(n, cfg.n_in)).astype(np.float32)
    t, lab = _targets(rng, n, cfg.n_materials)
    xb = x.copy()
    xb[3, 1] = np.nan
    params = cla.to_device(queue, np.concatenate([block, np.zeros(5, np.float32)]))
    grads = cla.zeros(queue, params.size, np.float32)
    out = cla.zeros(queue, LOSS_OUT_SIZE, np.float32)
    net.train_step(loss, params, grads, xb, t, lab, loss_offset=net.n_params, loss_out=out)
    assert Loss.read(out).flag and not Loss.read(out).finite
    net.train_step(loss, params, grads, x, t, lab, loss_offset=net.n_params, loss_out=out)
    lt = Loss.read(out)
    assert not lt.flag and lt.finite and lt.n_bad_samples == 0
