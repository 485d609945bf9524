"""Adam (cl/adam.cl, nif_cl/optim.py) against its float64 twin, the non-finite guard, state
round trips, and the flat parameter layout (nif_cl/params.py), on PoCL."""
import dataclasses
import math

import numpy as np
import pyopencl.array as cla
import pytest

from nif_cl.nn.optim import Adam, OptimizerConfig
from nif_cl.nn.params import ParameterLayout, allocate_parameters
from nif_cl.reference.adam import AdamReference, lr_schedule, schedule_of


def _layout():
    lay = ParameterLayout()
    lay.add("mlp", 1000, "mlp_weights")
    lay.add("encoding", 3001, "hash_tables")     # odd size: the next block starts after a gap
    lay.add("loss", 5, "loss_log_vars")
    return lay


def _store(queue, seed=0, lay=None):
    lay = lay or _layout()
    rng = np.random.default_rng(seed)
    init = {b.name: rng.standard_normal(b.size).astype(np.float32) for b in lay}
    return allocate_parameters(lay, {}, rng, queue, initial=init)


def _tol(steps, pmax, lr):
    # per step the device rounds p to float32 (≤ 2^-24·|p|, allow 2 ulps) and computes the
    # update lr·m̂/(√v̂+ε) (|m̂/√v̂| ≲ 3 for these gradients) with float32 ops, sqrt and
    # expm1-based bias corrections: relative ≲ 1e-6, i.e. ≤ 3e-6·lr; errors add over steps.
    return steps * (1.2e-7 * pmax + 3e-6 * lr)


# ----------------------------------------------------------------------------- config

def test_config_defaults_json_roundtrip():
    c = OptimizerConfig()
    assert (c.learning_rate, c.beta1, c.beta2, c.epsilon) == (1e-2, 0.9, 0.99, 1e-15)
    assert c.weight_decay_groups == ("mlp_weights",) and c.schedule == "constant"
    assert OptimizerConfig.from_json(c.to_json()) == c
    c2 = OptimizerConfig(learning_rate=3e-3, weight_decay=1e-4, weight_decay_groups=["a", "b"],
                         schedule="cosine", warmup_steps=10, total_steps=100, min_lr_factor=0.1)
    assert c2.weight_decay_groups == ("a", "b")
    assert OptimizerConfig.from_json(c2.to_json()) == c2
    with pytest.raises(ValueError, match="unknown OptimizerConfig field"):
        OptimizerConfig.from_dict({"lr": 1.0})


@pytest.mark.parametrize("kw, name", [
    (dict(learning_rate=0.0), "learning_rate"),
    (dict(learning_rate=float("nan")), "learning_rate"),
    (dict(beta1=1.0), "beta1"),
    (dict(beta2=-0.1), "beta2"),
    (dict(epsilon=0.0), "epsilon"),
    (dict(weight_decay=-1.0), "weight_decay"),
    (dict(schedule="step"), "schedule"),
    (dict(decay_rate=0.0), "decay_rate"),
    (dict(decay_interval=0), "decay_interval"),
    (dict(warmup_steps=-1), "warmup_steps"),
    (dict(schedule="cosine"), "total_steps"),
    (dict(weight_decay_groups=[""]), "weight_decay_groups"),
    (dict(min_lr_factor=2.0), "min_lr_factor"),
])
def test_bad_config_values_raise(kw, name):
    with pytest.raises(ValueError, match=name):
        OptimizerConfig(**kw)


@pytest.mark.parametrize("kw", [
    dict(),
    dict(schedule="exponential", decay_rate=0.5, decay_interval=7, decay_start=5),
    dict(schedule="cosine", warmup_steps=10, total_steps=50, min_lr_factor=0.05),
    dict(schedule="exponential", decay_rate=0.9, decay_interval=3, warmup_steps=4),
])
def test_schedule_matches_twin(kw):
    c = OptimizerConfig(learning_rate=0.02, **kw)
    for k in range(80):
        # both float64 host formulas: agreement to rounding
        assert c.lr_at(k) == pytest.approx(schedule_of(c, k), rel=1e-12)
    if c.schedule == "cosine":
        assert c.lr_at(0) == pytest.approx(0.02 / 10, rel=1e-12)          # warm-up from lr/10
        assert c.lr_at(49) == pytest.approx(0.02 * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * 39 / 40))), rel=1e-12)
        assert c.lr_at(1000) == pytest.approx(0.02 * 0.05, rel=1e-12)
    if c.schedule == "exponential" and c.warmup_steps == 0:
        assert c.lr_at(11) == pytest.approx(0.02, rel=1e-12)              # 11-5 < 7
        assert c.lr_at(12) == pytest.approx(0.01, rel=1e-12)
    assert lr_schedule(3, 1.0) == 1.0


# ----------------------------------------------------------------------------- steps

@pytest.mark.parametrize("kw", [
    dict(weight_decay=0.1, schedule="exponential", decay_rate=0.5, decay_interval=2),
    dict(weight_decay=0.05, weight_decay_groups=("hash_tables", "loss_log_vars"),
         schedule="cosine", warmup_steps=3, total_steps=8),
])
def test_steps_match_twin(queue, kw):
    store = _store(queue, 1)
    lay = store.layout
    cfg = OptimizerConfig(learning_rate=1e-2, **kw)
    opt = Adam(cfg, store)
    ref = AdamReference(lay.n_params, cfg.beta1, cfg.beta2, cfg.epsilon,
                        decay=lay.group_mask(cfg.weight_decay_groups) * cfg.weight_decay)
    p = store.get().astype(np.float64)
    p0 = p.copy()
    rng = np.random.default_rng(2)
    steps = 8
    for k in range(steps):
        g = np.zeros(lay.n_params, np.float32)
        for b in lay:
            g[b.offset:b.end] = rng.standard_normal(b.size) * (0.1 + k)
        store.set_all(g, "grads")
        opt.step()
        p, applied = ref.step(p, g, schedule_of(cfg, k))
        assert applied
    got = store.get()
    np.testing.assert_allclose(got, p, rtol=0, atol=_tol(steps, np.abs(p).max(), cfg.learning_rate))
    assert np.all(got[1000:lay["encoding"].offset] == 0)   # exact: alignment gap stays zero
    assert opt.applied_steps == steps and opt.skipped_steps == 0 and opt.last_step_was_finite()
    # the decay acted on the chosen groups only: against a run without decay, the other
    # groups are identical and the chosen ones moved
    store2 = _store(queue, 1)
    opt2 = Adam(dataclasses.replace(cfg, weight_decay=0.0), store2)
    rng = np.random.default_rng(2)
    for k in range(steps):
        g = np.zeros(lay.n_params, np.float32)
        for b in lay:
            g[b.offset:b.end] = rng.standard_normal(b.size) * (0.1 + k)
        store2.set_all(g, "grads")
        opt2.step()
    nodecay = store2.get()
    mask = lay.group_mask(cfg.weight_decay_groups)
    np.testing.assert_array_equal(got[~mask], nodecay[~mask])   # exact: same float32 ops
    assert np.abs(got[mask] - nodecay[mask]).max() > 1e-4        # decay moved them (≈ lr·wd·|p|·steps)
    assert np.abs(got - p0).max() > 1e-2                         # the steps did something


def test_first_step_is_sign_times_lr(queue):
    """Bias-corrected first step: m̂/√v̂ = g/|g| exactly, so p moves by lr·sign(g)."""
    store = _store(queue, 3)
    opt = Adam(OptimizerConfig(learning_rate=0.125), store)
    p0 = store.get()
    g = np.where(np.arange(store.n_params) % 2 == 0, 2.0, -0.5).astype(np.float32)
    store.set_all(g, "grads")
    opt.step()
    # float32: the step is 0.125·(1 ± few ulps) and p is rounded: 2e-7·|p| + 1e-7
    np.testing.assert_allclose(store.get(), p0 - 0.125 * np.sign(g), rtol=0,
                               atol=2e-7 * np.abs(p0).max() + 1e-7)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_grads_skip_then_resume(queue, bad):
    store = _store(queue, 4)
    lay = store.layout
    cfg = OptimizerConfig(learning_rate=1e-2, weight_decay=0.1)
    opt = Adam(cfg, store)
    ref = AdamReference(lay.n_params, decay=lay.group_mask(cfg.weight_decay_groups) * cfg.weight_decay)
    p = store.get().astype(np.float64)
    rng = np.random.default_rng(5)
    for k in range(5):
        g = rng.standard_normal(lay.n_params).astype(np.float32)
        if k == 2:
            g[[7, 2000, lay.n_params - 1]] = bad          # found by several work-items
            before = (store.get(), opt.m.get(), opt.v.get())
        store.set_all(g, "grads")
        opt.step()
        p, applied = ref.step(p, g, cfg.lr_at(k))
        if k == 2:
            assert not applied
            assert not opt.last_step_was_finite()
            for a, b in zip(before, (store.get(), opt.m.get(), opt.v.get())):
                np.testing.assert_array_equal(a, b)    # exact: nothing touched
            assert opt.skipped_steps == 1              # counted once
        else:
            assert opt.last_step_was_finite()
    assert opt.skipped_steps == 1 and opt.applied_steps == 4 and opt.step_count == 5
    got = store.get()
    assert np.all(np.isfinite(got))
    np.testing.assert_allclose(got, p, rtol=0, atol=_tol(4, np.abs(p).max(), cfg.learning_rate))


def test_non_finite_loss_skips(queue):
    store = _store(queue, 6)
    opt = Adam(OptimizerConfig(), store)
    g = np.random.default_rng(7).standard_normal(store.n_params).astype(np.float32)
    store.set_all(g, "grads")
    loss = cla.to_device(queue, np.array([np.nan], np.float32))
    p0 = store.get()
    opt.step(loss=loss)
    assert not opt.last_step_was_finite()
    np.testing.assert_array_equal(store.get(), p0)
    loss.set(np.array([1.5], np.float32))
    opt.step(loss=loss)
    assert opt.last_step_was_finite() and opt.applied_steps == 1
    assert not np.array_equal(store.get(), p0)


def test_state_dict_roundtrip_resumes_bit_exactly(queue):
    lay = _layout()
    cfg = OptimizerConfig(schedule="exponential", decay_rate=0.7, decay_interval=1, weight_decay=0.01)
    rng = np.random.default_rng(8)
    grads = [rng.standard_normal(lay.n_params).astype(np.float32) for _ in range(6)]
    grads[1][5] = np.nan                                   # a skipped step inside the history
    a = _store(queue, 9, lay)
    oa = Adam(cfg, a)
    for g in grads[:3]:
        a.set_all(g, "grads")
        oa.step()
    sd = oa.state_dict()
    saved_params = a.get()
    for g in grads[3:]:
        a.set_all(g, "grads")
        oa.step()
    b = _store(queue, 10, lay)
    b.set_all(saved_params)
    ob = Adam(cfg, b)
    ob.load_state_dict(sd)
    assert ob.step_count == 3 and ob.skipped_steps == 1
    for g in grads[3:]:
        b.set_all(g, "grads")
        ob.step()
    np.testing.assert_array_equal(a.get(), b.get())        # exact: same float32 operations
    np.testing.assert_array_equal(oa.m.get(), ob.m.get())
    other = ParameterLayout()
    other.add("x", 7, "mlp_weights")
    with pytest.raises(ValueError, match="layout"):
        Adam(cfg, other, queue).load_state_dict(sd)


def test_zero_grad_and_explicit_buffers(queue):
    lay = _layout()
    store = _store(queue, 11, lay)
    store.set_all(np.ones(lay.n_params, np.float32), "grads")
    opt = Adam(OptimizerConfig(), lay, queue)               # from a layout: buffers per call
    with pytest.raises(ValueError, match="params and grads"):
        opt.step()
    p0 = store.get()
    opt.step(store.params, store.grads)
    assert np.all(store.get()[:1000] < p0[:1000])            # moved against the +1 gradient
    opt.zero_grad(store.grads)
    assert np.all(store.get(which="grads") == 0)
    with pytest.raises(ValueError, match="floats"):
        opt.step(cla.zeros(queue, 10, np.float32), store.grads)
    store.set_all(np.ones(lay.n_params, np.float32), "grads")
    store.zero_grad()
    assert np.all(store.get(which="grads") == 0)


# ----------------------------------------------------------------------------- layout

def test_layout_offsets_groups_json():
    lay = _layout()
    assert [b.offset for b in lay] == [0, 1008, 4016]       # aligned to 16 floats
    assert lay.n_params == 4032
    assert lay.groups == ("mlp_weights", "hash_tables", "loss_log_vars")
    m = lay.group_mask(["hash_tables"])
    assert m.sum() == 3001 and m[1008] and not m[1007] and not m[4009]
    assert ParameterLayout.from_json(lay.to_json()) == lay
    with pytest.raises(ValueError, match="already"):
        lay.add("mlp", 3, "mlp_weights")
    with pytest.raises(ValueError, match="size"):
        lay.add("neg", -1, "x")
    with pytest.raises(KeyError, match="nope"):
        lay["nope"]
    d = lay.to_dict()
    d["blocks"][1]["offset"] = 1000
    with pytest.raises(ValueError, match="offset"):
        ParameterLayout.from_dict(d)
    with pytest.raises(ValueError, match="initial values"):
        lay.initial_values({}, np.random.default_rng(0), {"mlp": np.zeros(3)})
    with pytest.raises(ValueError, match="no initial values"):
        lay.initial_values({}, np.random.default_rng(0))


class _FakeMLP:
    """A component with two parts in different groups, like an MLP's weights and biases."""

    n_params = 300
    param_blocks = (("mlp.weights", 0, 256, "mlp_weights"), ("mlp.biases", 256, 44, "mlp_biases"))

    def init_params(self, rng):
        return rng.standard_normal(self.n_params).astype(np.float32)


def test_layout_parts_groups_and_decay_on_weights_only(queue):
    lay = ParameterLayout()
    lay.add("loss", 5, "loss_log_vars")
    b = lay.add_component("mlp", _FakeMLP())
    assert b.offset == 16 and b.group == "mlp_weights" and len(b.parts) == 2
    assert lay.groups == ("loss_log_vars", "mlp_weights", "mlp_biases")
    m = lay.group_mask("mlp_weights")
    assert m.sum() == 256 and m[16] and m[16 + 255] and not m[16 + 256]
    assert ParameterLayout.from_json(lay.to_json()) == lay
    with pytest.raises(ValueError, match="overlaps"):
        ParameterLayout().add("x", 10, None, [("a", 0, 6, "g"), ("b", 5, 5, "h")])
    with pytest.raises(ValueError, match="leaves the block"):
        ParameterLayout().add("x", 10, None, [("a", 4, 7, "g")])
    rng = np.random.default_rng(12)
    grads = [rng.standard_normal(lay.n_params).astype(np.float32) for _ in range(3)]
    runs = []
    for wd in (0.0, 0.5):
        store = allocate_parameters(lay, {"mlp": _FakeMLP()}, np.random.default_rng(13), queue,
                                    initial={"loss": np.ones(5, np.float32)})
        opt = Adam(OptimizerConfig(weight_decay=wd), store)          # default: "mlp_weights"
        for g in grads:
            store.set_all(g, "grads")
            opt.step()
        runs.append(store.get())
    np.testing.assert_array_equal(runs[0][~m], runs[1][~m])   # exact: biases, loss untouched by decay
    assert np.abs(runs[0][m] - runs[1][m]).min() > 0          # every weight decayed
