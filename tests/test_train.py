"""The trainer (nif_cl.training.trainer): end to end on a small config (held-out-pose metrics against
stated loose bounds and against a network that always says "miss"), the divergence guard
(an injected NaN restores the last good state and lowers the learning rate), determinism,
checkpoints and bad input.  Seeded; R = 16, the bundled default scene under a twist."""
import warnings

import numpy as np
import pytest

from nif_cl import data
from nif_cl.geometry import deform
from nif_cl.training.dataset import DatasetConfig
from nif_cl.model.model import Model, preset
from nif_cl.training.trainer import TrainConfig, TrainingDivergedError, train

R = 16


@pytest.fixture(scope="module")
def mesh():
    return data.load("default")


def small(**kw):
    kw.setdefault("dataset", DatasetConfig(rays_per_chunk=16384, poses_per_chunk=16,
                                           refresh_every=25))
    kw.setdefault("progress", False)
    return TrainConfig(**kw)


def test_end_to_end_proposed_beats_bounds_and_all_miss(mesh, tmp_path):
    """300 steps of batch 4096 (~1.2 M samples, ~12 s here).  Measured on this machine
    (PoCL, 2 cores) at step 300, held-out poses vs the linearized ground truth: hit
    accuracy 0.967 (all-miss 0.611), distance 0.29 voxels, normal 21.8 deg, material
    0.922, false hits 1.5 %, false misses 6.2 %.  The bounds are loose (another device's
    float32 rounding changes the trajectory), yet far from what an untrained or all-miss
    network gets (hit accuracy 0.61, no distances at all)."""
    m = Model(mesh, deform.Twist(), preset("proposed", resolution=R), seed=1)
    ck = tmp_path / "ck.nif"
    rep = train(m, small(steps=300, batch_size=4096, validate_every=150, n_val_poses=3,
                         val_rays=2048, checkpoint=str(ck), checkpoint_every=150))
    assert [v["step"] for v in rep.validations] == [150, 300]
    v = rep.final_validation["mean"]
    miss = rep.final_validation["all_miss_hit_accuracy"]
    assert 0.5 < miss < 0.7
    assert v["hit_accuracy"] > 0.93 and v["hit_accuracy"] > miss + 0.25
    assert v["distance_mae_voxels"] < 0.5
    assert v["normal_deg"] < 35.0
    assert v["material_accuracy"] > 0.85
    assert v["false_hit_rate"] < 0.06 and v["false_miss_rate"] < 0.1
    # learning happened: the validation improved from step 150 to 300 on hits
    assert v["hit_accuracy"] >= rep.validations[0]["mean"]["hit_accuracy"] - 0.01
    # held-out poses are not training poses
    tp = np.asarray(rep.train_poses)
    assert tp.shape == (16 * 12, 1)
    assert np.min(np.abs(tp[:, None, 0] - np.asarray(rep.val_poses)[None, :, 0])) > 0
    h = rep.history
    assert len(h) == 300 and all(e["finite"] for e in h)
    assert np.mean([e["loss"] for e in h[-20:]]) < np.mean([e["loss"] for e in h[:20]]) - 2
    assert {"s_occlusion", "s_distance", "lr", "L_normal"} <= set(h[-1])
    assert h[-1]["s_distance"] != 0.0          # the uncertainty weights are learned
    assert rep.samples_per_s > 0 and not rep.recoveries
    # the checkpoint is the final model
    m2 = Model.load(ck)
    assert np.array_equal(m2.field.get_params(), m.field.get_params())
    assert m2.training["validation"]["step"] == 300


def _poison(model, value=np.nan):
    """Write a non-finite value straight into the device parameters (bypassing
    set_params' check), into the MLP's first weight and a hash-table entry."""
    f = model.field
    a = f.store.params.get()
    a[f.layout["mlp"].offset] = value
    a[f.layout["encoding"].offset + 7] = value
    f.store.params.set(a)


@pytest.mark.parametrize("when", ["before_step", "before_snapshot"])
def test_divergence_restores_last_good_state(mesh, when):
    """``before_step``: NaN written after step 12, found by step 13's loss.
    ``before_snapshot``: written after step 20, the step of a snapshot, found by its
    parameter check before any loss sees it.  Both restore the snapshot of step 10, halve
    the learning rate, warn, and finish all steps with finite parameters."""
    m = Model(mesh, deform.Twist(), preset("proposed", resolution=R), seed=2)
    at = 12 if when == "before_step" else 20

    def cb(step, model, entry):
        if step == at:
            _poison(model)

    with pytest.warns(RuntimeWarning, match="restored the parameters of step 10"):
        rep = train(m, small(steps=30, batch_size=1024, snapshot_every=10,
                             validate_every=0, learning_rate=1e-2), callback=cb)
    assert len(rep.recoveries) == 1
    r = rep.recoveries[0]
    assert r["restored_step"] == 10 and r["learning_rate"] == pytest.approx(5e-3)
    if when == "before_step":
        assert r["step"] == 13 and "non-finite loss" in r["reason"]
        assert not rep.history[12]["finite"]
    else:
        assert r["step"] == 20 and "non-finite parameters" in r["reason"]
    assert len(rep.history) == 30
    assert all(e["finite"] for e in rep.history[-10:])
    assert np.isfinite(m.field.get_params()).all()
    assert m.field.config.optimizer.learning_rate == pytest.approx(5e-3)
    assert rep.history[-1]["lr"] == pytest.approx(5e-3)


def test_divergence_gives_up_after_max_recoveries(mesh):
    m = Model(mesh, deform.Twist(), preset("proposed", resolution=R))

    def cb(step, model, entry):
        _poison(model, np.inf)          # every step: never recovers

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        with pytest.raises(TrainingDivergedError, match="after 2 restores"):
            train(m, small(steps=20, batch_size=512, max_recoveries=2, validate_every=0),
                  callback=cb)


def test_same_seed_same_params(mesh):
    cfg = small(steps=15, batch_size=1024, validate_every=0,
                dataset=DatasetConfig(rays_per_chunk=4096, poses_per_chunk=4,
                                      refresh_every=5))
    runs = []
    for seed in (4, 4, 5):
        m = Model(mesh, deform.Twist(), preset("proposed", resolution=R), seed=0)
        train(m, TrainConfig(**{**cfg.__dict__, "seed": seed}))
        runs.append(m.field.get_params())
    assert m.field.deterministic
    assert np.array_equal(runs[0], runs[1])
    assert not np.array_equal(runs[0], runs[2])   # another data seed: another model


def test_baseline_presets_train(mesh):
    """The baselines run through the same trainer: sigmoid distance head, fixed weights
    (s_i stay 0), and lsnif-static trains on one pose only."""
    for name in ("deformed-baseline", "lsnif-static"):
        m = Model(mesh, deform.Twist(), preset(name, resolution=R))
        rep = train(m, small(steps=10, batch_size=1024, validate_every=10, n_val_poses=1,
                             val_rays=512))
        assert all(e["s_distance"] == 0.0 for e in rep.history)
        assert np.isfinite(rep.history[-1]["loss"])
        if name == "lsnif-static":
            assert np.unique(np.asarray(rep.train_poses)).tolist() == [0.0]
        else:
            assert np.unique(np.asarray(rep.train_poses)).size == 16


def test_bad_config_and_missing_mesh(mesh, tmp_path):
    with pytest.raises(ValueError, match="batch_size"):
        TrainConfig(batch_size=0)
    with pytest.raises(ValueError, match="divergence_lr_factor"):
        TrainConfig(divergence_lr_factor=1.5)
    with pytest.raises(ValueError, match="learning_rate"):
        TrainConfig(learning_rate=float("nan"))
    m = Model(mesh, deform.Twist(), preset("proposed", resolution=R))
    p = tmp_path / "m.nif"
    m.save(p)
    with pytest.raises(ValueError, match="needs the mesh"):
        train(Model.load(p), small(steps=1))


def test_cosine_lr_schedule_ends_with_the_run(mesh):
    """TrainConfig.lr_schedule="cosine": the optimizer decays by a cosine that ends with this
    run (total_steps = steps taken before + this run's steps), checked against the float64
    schedule twin; a second run decays over both; an unknown schedule is refused."""
    from nif_cl.reference.adam import lr_schedule

    m = Model(mesh, deform.Twist(), preset("proposed", resolution=R), seed=0)
    base = m.field.config.optimizer
    cfg = small(steps=12, batch_size=512, validate_every=0, lr_schedule="cosine",
                dataset=DatasetConfig(rays_per_chunk=4096, poses_per_chunk=2, refresh_every=0))
    train(m, cfg)
    opt = m.field.config.optimizer
    assert opt.schedule == "cosine" and opt.total_steps == 12
    assert m.field.step == 12
    # the step after the run: the schedule has reached its end (min_lr_factor * lr)
    want = lr_schedule(12, base.learning_rate, "cosine", base.decay_rate, base.decay_interval,
                       base.decay_start, base.warmup_steps, 12, base.min_lr_factor)
    assert m.field.learning_rate == pytest.approx(want, rel=1e-12)
    assert m.field.learning_rate == pytest.approx(base.min_lr_factor * base.learning_rate,
                                                  abs=1e-12)
    assert m.field.optimizer.lr_at(6) == pytest.approx(0.5 * base.learning_rate * (
        1 + base.min_lr_factor), rel=1e-9)                  # half way: the mean of the ends
    train(m, cfg)
    assert m.field.config.optimizer.total_steps == 24
    with pytest.raises(ValueError, match="lr_schedule must be None or 'cosine'"):
        TrainConfig(lr_schedule="linear")


def test_hard_example_buffer_and_scores(mesh):
    """The hard-example pieces: hard_scores is 0 for a sample whose targets are the
    network's own answers and grows with the hit and normal errors; the buffer keeps the
    newest ``cap`` samples in order; bad settings are refused by name."""
    from nif_cl.nn.loss import TARGET_SLICES
    from nif_cl.training.trainer import _HardBuffer, hard_scores

    m = Model(mesh, deform.Twist(), preset("proposed", resolution=R), seed=0)
    f = m.field
    rng = np.random.default_rng(3)
    n = 64
    pts = rng.uniform(0.2, 0.8, (n, f.config.n_points, 3)).astype(np.float32)
    valid = np.ones((n, f.config.n_points), np.uint8)
    flags = np.zeros((n, f.config.n_flags), np.uint8)
    out = f.infer(pts, valid, flags)
    tg = np.zeros((n, 8), np.float32)
    p = out["hit_probability"]
    # hits with the predicted normal: score |p - 1|; misses: score p
    tg[:32, TARGET_SLICES["hit"]] = 1.0
    tg[:32, TARGET_SLICES["normal"]] = out["normal"][:32]
    s = hard_scores(f, pts, valid, flags, tg)
    np.testing.assert_allclose(s[:32], 1.0 - p[:32], atol=1e-6)   # float32 p, unit normals
    np.testing.assert_allclose(s[32:], p[32:], atol=0)
    # the opposite normal adds exactly 1 (= (1 - (-1)) / 2)
    tg2 = tg.copy()
    tg2[:32, TARGET_SLICES["normal"]] *= -1
    np.testing.assert_allclose(hard_scores(f, pts, valid, flags, tg2)[:32] - s[:32], 1.0,
                               atol=1e-5)

    class P:
        pass
    pool = P()
    for k in _HardBuffer.NAMES:
        setattr(pool, k, np.arange(10)[:, None] * np.ones((1, 2)))
    b = _HardBuffer(7)
    b.add(pool, np.arange(5))
    b.add(pool, np.array([], int))
    b.add(pool, np.arange(5, 10))
    assert b.n == 7
    np.testing.assert_array_equal(b.arrays()["labels"][:, 0], np.arange(3, 10))
    b.add(pool, np.array([0]))
    np.testing.assert_array_equal(b.arrays()["points"][:, 0], [4, 5, 6, 7, 8, 9, 0])
    for kw, name in (({"hard_fraction": 1.5}, "hard_fraction"),
                     ({"hard_quantile": 0.0}, "hard_quantile"),
                     ({"hard_buffer": 0}, "hard_buffer"),
                     ({"hard_buffer": (1 << 22) + 1}, "hard_buffer"),
                     ({"ema_decay": 1.0}, "ema_decay"),
                     ({"ema_decay": float("nan")}, "ema_decay")):
        with pytest.raises(ValueError, match=name):
            TrainConfig(**kw)


def test_hard_examples_train_deterministically(mesh):
    """hard_fraction > 0 changes the batches (other parameters than without it), the same
    seed gives the same parameters, and a batch made only of hard examples works."""
    cfg = small(steps=12, batch_size=1024, validate_every=0,
                dataset=DatasetConfig(rays_per_chunk=4096, poses_per_chunk=4,
                                      refresh_every=4))
    runs = []
    for hf in (0.0, 0.25, 0.25, 1.0):
        m = Model(mesh, deform.Twist(), preset("proposed", resolution=R), seed=0)
        rep = train(m, TrainConfig(**{**cfg.__dict__, "hard_fraction": hf}))
        assert all(e["finite"] for e in rep.history) and rep.n_samples_trained == 12 * 1024
        runs.append(m.field.get_params())
    assert not np.array_equal(runs[0], runs[1])
    assert np.array_equal(runs[1], runs[2])
    assert not np.array_equal(runs[1], runs[3])


def test_ema_replaces_params_with_their_average(mesh):
    """ema_decay: the final parameters are the float64 moving average of the parameters
    after every step, started at the initial ones (recomputed here from a callback), cast
    to float32: equal to the last bit."""
    d = 0.8
    cfg = small(steps=8, batch_size=512, validate_every=0, ema_decay=d,
                dataset=DatasetConfig(rays_per_chunk=4096, poses_per_chunk=2, refresh_every=0))
    m = Model(mesh, deform.Twist(), preset("proposed", resolution=R), seed=0)
    ema = [m.field.get_params().astype(np.float64)]

    def cb(step, model, entry):
        ema[0] = ema[0] * d
        ema[0] += (1.0 - d) * model.field.get_params()

    train(m, cfg, callback=cb)
    got = m.field.get_params()
    assert np.array_equal(got, ema[0].astype(np.float32))
    m2 = Model(mesh, deform.Twist(), preset("proposed", resolution=R), seed=0)
    train(m2, TrainConfig(**{**cfg.__dict__, "ema_decay": None}))
    assert not np.array_equal(got, m2.field.get_params())
