"""Cheap stability checks where methods fail (issue 6; the long versions are in
``bench/stability.py``): training pushed to diverge stays finite and says what the guard
did, rays from inside the object and rays from far away give well-formed answers, and a
thin sheet (a zero-thickness plane) is voxelized, traversed and hit.

Seeded; R = 16; the bundled default scene under a twist (PoCL CPU).  About 20 s here."""
import warnings

import numpy as np
import pytest

from nif_cl import data
from nif_cl.geometry import deform
from nif_cl.evaluation import evaluate as ev, metrics
from nif_cl.training.dataset import DatasetConfig
from nif_cl.rt.ground_truth import GroundTruth
from nif_cl.geometry.mesh import load_mesh
from nif_cl.model.model import Model, preset
from nif_cl.training.trainer import TrainConfig, TrainingDivergedError, train
from nif_cl.rt.traverse import Traverser
from nif_cl.geometry.voxelize import winding_number

R = 16
THETA = np.array([1.3])        # a held-out twist pose (rad across the cube)


def _cfg(**kw):
    kw.setdefault("dataset", DatasetConfig(rays_per_chunk=4096, poses_per_chunk=8,
                                           refresh_every=0))
    kw.setdefault("progress", False)
    kw.setdefault("validate_every", 0)
    kw.setdefault("n_val_poses", 0)
    return TrainConfig(**kw)


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _well_formed(pred):
    """Hit rays: finite t and unit normals; missed rays: t = inf; nothing NaN."""
    hit = np.asarray(pred["hit"], bool)
    t = np.asarray(pred["t"], np.float64)
    assert np.isfinite(t[hit]).all() and np.isinf(t[~hit]).all()
    assert np.isfinite(pred["normal"]).all() and np.isfinite(pred["albedo"]).all()
    if hit.any():
        # unit to float32 rounding of the normalized network output (1e-3 is loose)
        np.testing.assert_allclose(np.linalg.norm(pred["normal"][hit], axis=1), 1.0,
                                   atol=1e-3)


@pytest.fixture(scope="module")
def scene():
    return data.load("default")


@pytest.fixture(scope="module")
def trained(scene):
    """``proposed`` at R = 16, 200 steps of 4096 (~10-15 s here)."""
    m = Model(scene, deform.Twist(), preset("proposed", resolution=R), seed=0)
    train(m, _cfg(steps=200, batch_size=4096,
                  dataset=DatasetConfig(rays_per_chunk=16384, refresh_every=25)))
    return m


# --------------------------------------------------------------------------- training

def test_huge_learning_rate_stays_finite_and_the_guard_reports(scene):
    """lr = 1e4 (10^6 × the default): the loss goes NaN within a few steps; each time the
    guard restores the last finite snapshot and halves the rate; a loss that explodes while
    still finite (above TrainConfig.loss_limit) counts too.  Measured here: 10 restores in 40
    steps (7 non-finite, 3 above the limit), the rate 1e4 → 9.8, parameters finite at the
    end."""
    m = Model(scene, deform.Twist(), preset("proposed", resolution=R), seed=0)
    with pytest.warns(RuntimeWarning, match="lowered the learning rate"):
        rep = train(m, _cfg(steps=40, batch_size=1024, learning_rate=1e4, snapshot_every=10,
                            max_recoveries=40))
    assert len(rep.history) == 40
    assert len(rep.recoveries) >= 1
    lrs = [1e4] + [r["learning_rate"] for r in rep.recoveries]
    # every restore halves the rate (divergence_lr_factor 0.5), exactly in float64
    assert all(b == a * 0.5 for a, b in zip(lrs, lrs[1:])), lrs
    assert all(("non-finite" in r["reason"] or "loss_limit" in r["reason"])
               and r["restored_step"] <= r["step"] for r in rep.recoveries)
    assert m.field.learning_rate == lrs[-1] < 1e4
    assert np.isfinite(m.field.get_params()).all()
    assert m.training["recoveries"] == rep.recoveries      # recorded in the model file too


def test_exploding_finite_loss_is_caught(scene):
    """The baseline at lr = 1e6 does not overflow: its loss grows to ~1e33 while staying
    finite (measured), which the non-finite checks alone would let through.  loss_limit
    (default 1e6) treats it as divergence: restores, then a clear error."""
    m = Model(scene, deform.Twist(), preset("deformed-baseline", resolution=R), seed=0)
    with pytest.warns(RuntimeWarning, match="lowered the learning rate"):
        with pytest.raises(TrainingDivergedError, match="loss_limit"):
            train(m, _cfg(steps=80, batch_size=1024, learning_rate=1e6, snapshot_every=5,
                          max_recoveries=2))
    assert np.isfinite(m.field.get_params()).all()
    with pytest.raises(ValueError, match="loss_limit"):
        _cfg(steps=1, loss_limit=-1.0)


def test_absurd_learning_rate_gives_up_with_a_clear_error(scene):
    """lr = 1e8 keeps diverging after every restore: after max_recoveries restores the
    trainer stops with an error naming the step, the count and the last rate, instead of
    training on garbage."""
    m = Model(scene, deform.Twist(), preset("proposed", resolution=R), seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        with pytest.raises(TrainingDivergedError, match=r"after 3 restores; last learning rate"):
            train(m, _cfg(steps=200, batch_size=1024, learning_rate=1e8, snapshot_every=5,
                          max_recoveries=3))
    # the parameters left behind are the last good (finite) snapshot
    assert np.isfinite(m.field.get_params()).all()


@pytest.mark.parametrize("batch", [1, 8])
def test_tiny_batch_trains_finite(scene, batch):
    """A batch of 1 or 8 samples: noisy but finite, no restore needed."""
    m = Model(scene, deform.Twist(), preset("proposed", resolution=R), seed=0)
    rep = train(m, _cfg(steps=20, batch_size=batch))
    assert all(e["finite"] for e in rep.history)
    assert not rep.recoveries and np.isfinite(m.field.get_params()).all()


# --------------------------------------------------------------------------- hard rays

def test_rays_from_inside_are_well_formed_and_mostly_hit(trained):
    """Origins at deformed images of rest points inside the closed scene: every exact ray
    hits the surface from inside (all but a few of those within rounding of it).  Measured:
    the model hits 75 % of them (its distance error 0.56 voxel on those); 0.6 leaves room
    for another device's rounding yet fails for a model that misses rays starting inside
    voxels."""
    rng = np.random.default_rng(3)
    rest = trained.mesh
    cand = rest.bounds[0] + (rest.bounds[1] - rest.bounds[0]) * rng.random((20000, 3))
    inside = cand[winding_number(rest, cand) > 0.5][:1500]
    assert len(inside) == 1500
    o = trained.deformation.forward(inside, THETA)
    d = _unit(rng.normal(size=o.shape))
    pred = trained.trace(o, d, THETA)
    _well_formed(pred)
    ex = ev.exact_reference(rest, trained.deformation, THETA, o, d)
    # from inside a closed surface every ray hits it (the parts interpenetrate a little, and
    # an origin within float32 rounding of the surface may miss: 1 % slack)
    assert ex["hit"].mean() > 0.99
    assert pred["hit"].mean() > 0.6
    assert (pred["t"][pred["hit"]] > 0).all()          # tmin = 0: hits ahead of the origin
    m = metrics.compare(pred, ex, R)
    assert m["distance_mae_voxels"] < 1.5               # measured 0.56


@pytest.mark.parametrize("dist", [100.0, 1e5])
def test_far_rays_are_well_formed(trained, dist):
    """Origins 100 and 1e5 rest units from the object aimed into its deformed bounds.  At
    100 the answers match a near camera (measured hit accuracy 0.989 vs the exact mesh,
    distance 0.28 voxel).  At 1e5 the traversal's epsilon (relative to the origin's
    magnitude) is wider than a voxel and the model misses everything (a known limitation,
    see bench/stability.py); here only well-formedness is asserted for it."""
    rng = np.random.default_rng(4)
    X = trained.deformation.forward(ev._rest_corners(trained.voxels), THETA)
    lo, hi = X.min(0), X.max(0)
    o = 0.5 * (lo + hi) + dist * _unit(rng.normal(size=(1500, 3)))
    d = _unit(lo + (hi - lo) * rng.random((1500, 3)) - o)
    pred = trained.trace(o, d, THETA)
    _well_formed(pred)
    if dist <= 100:
        ex = ev.exact_reference(trained.mesh, trained.deformation, THETA, o, d)
        m = metrics.compare(pred, ex, R)
        assert ex["hit"].mean() > 0.3                   # the rays do aim at the object
        assert m["hit_accuracy"] > 0.95                 # measured 0.989
        assert m["distance_mae_voxels"] < 1.0           # measured 0.28


def _sheet(n=16):
    """A zero-thickness tilted plane spanning the cube (n × n quads)."""
    g = np.linspace(0.0, 1.0, n + 1)
    X, Y = np.meshgrid(g, g, indexing="ij")
    V = np.stack([X.ravel(), Y.ravel(), (0.45 + 0.2 * X + 0.07 * Y).ravel()], axis=1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    F = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                        np.stack([a, c, d], -1).reshape(-1, 3)])
    return load_mesh((V, F), name="sheet")


def test_thin_sheet_is_voxelized_traversed_and_hit():
    """A plane has no inside: its voxels are one or two layers thick.  Rays from both
    sides aimed at points of the twisted sheet must be hit by the exact tracer (all) and
    by the linearized ground truth over the deformed voxels (measured 99.75 %; a ray that
    meets the sheet within float32 rounding of a voxel's edge may slip, hence 0.97), at
    the exact distance to a small fraction of a voxel (measured 0.011 voxel; the chord
    error of a twist at R = 16 is well under 0.2 voxel)."""
    sheet = _sheet()
    m = Model(sheet, deform.Twist(), preset("proposed", resolution=R), seed=0)
    vox, rest = m.voxels, m.mesh
    # one or two layers: the plane rises < 1 voxel across a voxel, so a (x, y) column holds
    # 2 voxels at most (measured 2), 3 if a crossing lies within the conservative epsilon
    assert 0 < vox.occupancy.sum(axis=2).max() <= 3
    rng = np.random.default_rng(5)
    V = m.deformation.forward(rest.vertices, THETA)
    tri = V[rest.faces]
    f = rng.integers(0, len(tri), 2000)
    u, v = rng.random(2000), rng.random(2000)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    p = tri[f, 0] + u[:, None] * (tri[f, 1] - tri[f, 0]) + v[:, None] * (tri[f, 2] - tri[f, 0])
    X = m.deformation.forward(ev._rest_corners(vox), THETA)
    c = 0.5 * (X.min(0) + X.max(0))
    o = c + 2.0 * _unit(rng.normal(size=(2000, 3)))       # both sides of the sheet
    d = _unit(p - o)
    ex = ev.exact_reference(rest, m.deformation, THETA, o, d)
    assert ex["hit"].all()
    tr = Traverser(vox).set_pose(m.deformation, THETA)
    lin = ev.linearized_reference(tr, GroundTruth(vox, rest), o, d)
    cmp = metrics.compare(lin, ex, R)
    assert cmp["hit_accuracy"] > 0.97, cmp
    assert cmp["distance_mae_voxels"] < 0.2, cmp
    # the network's answers on the sheet are well formed (accuracy: bench/stability.py)
    _well_formed(m.trace(o, d, THETA))
