"""The distance prior (FieldConfig.prior_resolution; nif_cl/nn/prior.py, cl/prior.cl).

The ``prior_sample`` kernel against its float64 twin (points outside the cube, on the
faces, NaN, invalid slots); the field writes those columns after the flags, at the encoded
points (midpoints included), in training and inference; the block is data (training leaves
it unchanged, the other blocks start as without it); the geometry (a sphere's signed
distance, clamped); the model: bytes, file round trip, errors.  Seeded; small configs.
"""
import dataclasses

import numpy as np
import pyopencl.array as cla
import pytest

from nif_cl import data
from nif_cl.geometry import deform
from nif_cl.geometry.distance_prior import PRIOR_CLAMP_VOXELS, prior_values, signed_distance
from nif_cl.model.config import preset
from nif_cl.model.model import Model
from nif_cl.nn.encoding import EncodingConfig
from nif_cl.nn.field import FieldConfig, NeuralField
from nif_cl.nn.prior import MAX_PRIOR_RESOLUTION, DistancePrior
from nif_cl.reference import encoding as R
from nif_cl.training.trainer import TrainConfig, train

SMALL_ENC = EncodingConfig(n_frequencies=1, n_levels=2, base_resolution=4,
                           per_level_scale=2.0, n_features_per_level=2, log2_hashmap_size=10)


def _points(rng, n, p):
    pts = rng.uniform(-0.2, 1.2, (n, p, 3)).astype(np.float32)
    pts[0, 0] = (0.0, 0.0, 0.0)
    pts[0, 1] = (1.0, 1.0, 1.0)                 # x = 1: the last cell, u = 1
    pts[1, 0] = (np.nan, 0.5, 0.25)             # NaN clamps to 0
    pts[1, 1] = (0.5, 0.5, 0.5)
    return pts


@pytest.mark.parametrize("res", [1, 5, 32])
def test_prior_kernel_matches_twin(queue, res):
    """Kernel vs float64 twin.  Tolerance 2e-6 · max|grid|: the kernel sums 8 float32
    products of weights <= 1 (each rounding <= 2^-24 relative, ~10 roundings in all), the
    twin in float64; the cell choice is the same float32 computation in both."""
    rng = np.random.default_rng(11)
    pr = DistancePrior(res, queue)
    grid = rng.uniform(-2, 2, pr.n_params).astype(np.float32)
    params = cla.to_device(queue, np.concatenate([np.full(16, 9.0, np.float32), grid,
                                                  np.full(5, 9.0, np.float32)]))
    pts = _points(rng, 300, 3)
    valid = (rng.uniform(size=(300, 3)) > 0.25).astype(np.uint8)
    valid[:2] = 1
    inp = cla.to_device(queue, np.full((300, 9), 7.0, np.float32))
    pr.forward(params, 16, cla.to_device(queue, pts), cla.to_device(queue, valid), inp, 4)
    got = inp.get()
    want = R.prior_sample(grid, pts, res, valid)
    assert np.abs(got[:, 4:7] - want).max() <= 2e-6 * 2.0
    assert (got[:, :4] == 7.0).all() and (got[:, 7:] == 7.0).all()    # nothing else written
    assert (got[:, 4:7][valid == 0] == 0.0).all()
    # a vertex reads its own value exactly: (0,0,0) and (1,1,1)
    assert got[0, 4] == grid[0] and got[0, 5] == grid[-1]
    # no valid mask: every point valid; host arrays are accepted too
    inp2 = cla.to_device(queue, np.zeros((300, 3), np.float32))
    pr.forward(params, 16, pts, None, inp2, 0)
    assert np.abs(inp2.get() - R.prior_sample(grid, pts, res)).max() <= 2e-6 * 2.0


def test_prior_kernel_bad_arguments(queue):
    pr = DistancePrior(4, queue)
    params = cla.zeros(queue, pr.n_params, np.float32)
    pts = cla.zeros(queue, (5, 2, 3), np.float32)
    inp = cla.zeros(queue, (5, 4), np.float32)
    with pytest.raises(ValueError, match="exceeds"):
        pr.forward(params, 1, pts, None, inp, 0)
    with pytest.raises(ValueError, match="inputs must be"):
        pr.forward(params, 0, pts, None, inp, 3)
    with pytest.raises(ValueError, match="valid must be"):
        pr.forward(params, 0, pts, cla.zeros(queue, (5, 3), np.uint8), inp, 0)
    for bad in (0, -1, MAX_PRIOR_RESOLUTION + 1, 2.5, True):
        with pytest.raises(ValueError, match="prior resolution"):
            DistancePrior(bad, queue)
        with pytest.raises(ValueError, match="prior_resolution"):
            FieldConfig(prior_resolution=bad if bad != 0 else -1)


def _field(queue, prior, midpoints=True, seed=3):
    fc = FieldConfig(encoding=SMALL_ENC, n_points=2, n_flags=1, width=16, hidden_layers=1,
                     midpoints=midpoints, prior_resolution=prior)
    return NeuralField(fc, queue, seed=seed)


def test_field_with_prior_columns_and_data_block(queue):
    """n_in grows by one column per encoded point; the prior block is added last and draws
    nothing (the other blocks start as the field without it, bit for bit); the columns
    after the flags are the twin's samples at the encoded points (midpoints included);
    a training step leaves the block as set and trains the rest."""
    rng = np.random.default_rng(5)
    plain = _field(queue, 0)
    f = _field(queue, 6)
    assert f.n_in == plain.n_in + 3 and f.config.n_prior == 3
    for name in ("encoding", "loss"):       # the MLP's first layer is wider (offsets move)
        assert np.array_equal(f.get_block(name), plain.get_block(name)), name
    assert f.layout["prior"].offset >= f.layout["loss"].end
    assert f.nbytes_breakdown()["prior"] == 4 * 7 ** 3
    grid = rng.uniform(-2, 2, (7, 7, 7))
    f.set_prior(grid)
    flat = f.get_block("prior")
    assert np.array_equal(flat, grid.transpose(2, 1, 0).ravel().astype(np.float32))
    pts = rng.uniform(0, 1, (64, 2, 3)).astype(np.float32)
    valid = np.ones((64, 2), bool)
    valid[:8, 1] = False
    inputs = cla.zeros(queue, (64, f.n_in), np.float32)
    pe, ve = f._enqueue_inputs(cla.to_device(queue, pts), cla.to_device(
        queue, valid.astype(np.uint8)), cla.to_device(queue, np.ascontiguousarray(valid[:, :1], np.uint8)),
        inputs)
    got = inputs.get()
    c0 = f.config.n_encoded + f.config.n_flags
    ep, ev_ = R.window_midpoints(pts, valid)
    want = R.prior_sample(flat, ep, 6, ev_)
    assert np.abs(got[:, c0:] - want).max() <= 2e-6 * 2.0      # as in the kernel test
    assert (got[:8, c0 + 1] == 0).all() and (got[:8, c0 + 2] == 0).all()   # invalid slots
    # training: the prior stays, the rest moves
    targets = np.zeros((64, 8), np.float32)
    targets[::2, 0] = 1
    targets[::2, 1] = 0.1
    targets[::2, 2] = 1
    labels = np.zeros(64, np.int32)
    before = {n: f.get_block(n).copy() for n in ("encoding", "mlp", "prior")}
    for _ in range(3):
        f.train_step(pts, valid, valid[:, :1], targets, labels)
    assert np.array_equal(f.get_block("prior"), before["prior"])
    assert not np.array_equal(f.get_block("mlp"), before["mlp"])
    # set_prior refuses what it cannot store
    with pytest.raises(ValueError, match="prior values must be"):
        f.set_prior(np.zeros((6, 6, 6)))
    with pytest.raises(ValueError, match="finite"):
        f.set_prior(np.full(7 ** 3, np.nan))
    with pytest.raises(ValueError, match="no distance prior"):
        plain.set_prior(np.zeros(7 ** 3))


def _sphere():
    """An icosphere as a ``(vertices, faces)`` pair (what the geometry helpers take)."""
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=4, radius=0.3)
    return np.asarray(s.vertices, np.float64) + 0.5, np.asarray(s.faces, np.int64)


def test_prior_values_of_a_sphere():
    """The clamped signed distance of an icosphere (radius 0.3 at the cube's centre) at the
    grid vertices, against |x - c| - 0.3 in cells.  Tolerance 0.01 cells at R = 8: the
    icosphere (subdivision 4) lies within 0.3·(1 - cos(~2.4°)) ≈ 3e-4 units = 0.003 cells of
    the sphere, and the distance to its facets differs from the sphere's by at most that
    (plus its vertex radius error, none: trimesh puts the vertices on the sphere)."""
    m = _sphere()
    R8 = 8
    v = prior_values(m, R8)
    g = np.arange(R8 + 1) / R8
    X = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1)
    exact = np.clip((np.linalg.norm(X - 0.5, axis=-1) - 0.3) * R8, -PRIOR_CLAMP_VOXELS,
                    PRIOR_CLAMP_VOXELS)
    assert v.shape == (9, 9, 9)
    assert np.abs(v - exact).max() <= 0.01
    assert v[4, 4, 4] == -PRIOR_CLAMP_VOXELS and v[0, 0, 0] == PRIOR_CLAMP_VOXELS
    assert signed_distance(m, np.zeros((0, 3))).shape == (0,)
    for bad in (0, 600, 1.5):
        with pytest.raises(ValueError, match="prior resolution"):
            prior_values(m, bad)
    with pytest.raises(ValueError, match="clamp"):
        prior_values(m, 4, clamp=0.0)


def test_preset_version_6_bytes():
    """Version 6's model has the bytes config_nbytes says (the float32 prior grid counted),
    and autosize refuses to search it (its albedo field is not searched)."""
    from nif_cl.training import autosize as A

    cfg = preset("proposed", 6, resolution=16)
    m = Model(data.load("default"), deform.Twist(), cfg, seed=0)
    assert m.field_config.prior_resolution == 16
    assert A.config_nbytes(cfg, m.n_materials) == m.nbytes
    with pytest.raises(ValueError, match="prior_resolution"):
        A.knobs_to_config(A.DEFAULT_START, None, preset_version=6)


def test_preset_version_7_is_version_6_deciding_at_0_3():
    """Version 7 is version 6 with ModelConfig.hit_threshold = HIT_THRESHOLD_V7 for
    ``proposed`` (everything else, so the training, equal); the baselines stay as they are;
    an explicit hit_threshold override wins; autosize refuses it as it does version 6."""
    from nif_cl.model.config import HIT_THRESHOLD_V7
    from nif_cl.training import autosize as A

    v6, v7 = preset("proposed", 6, resolution=16), preset("proposed", 7, resolution=16)
    assert v6.hit_threshold == 0.5 and v7.hit_threshold == HIT_THRESHOLD_V7 == 0.3
    assert dataclasses.replace(v7, hit_threshold=0.5) == v6
    for name in ("deformed-baseline", "lsnif-static"):
        assert preset(name, 7, resolution=16) == preset(name, 6, resolution=16)
    assert preset("proposed", 7, resolution=16, hit_threshold=0.4).hit_threshold == 0.4
    with pytest.raises(ValueError, match="hit_threshold"):
        A.knobs_to_config(A.DEFAULT_START, None, preset_version=7)


def test_model_with_prior_round_trip(tmp_path):
    """A model with the prior fills it from its rest mesh, counts its bytes, trains without
    changing it, and its file restores it (a loaded model, which has no mesh, answers
    exactly as the saved one)."""
    cfg = preset("proposed", resolution=16, version=5)
    cfg = dataclasses.replace(cfg, field=dataclasses.replace(cfg.field, prior_resolution=16))
    m = Model(data.load("default"), deform.Twist(), cfg, seed=2)
    want = prior_values(m.mesh, 16)
    got = m.field.get_block("prior")
    assert np.array_equal(got, want.transpose(2, 1, 0).ravel().astype(np.float32))
    assert m.nbytes_breakdown()["prior"] == 4 * 17 ** 3
    train(m, TrainConfig(steps=4, batch_size=1024, progress=False, validate_every=0))
    assert np.array_equal(m.field.get_block("prior"), got)
    p = m.save(tmp_path / "m.nif")
    m2 = Model.load(p)
    assert np.array_equal(m2.field.get_block("prior"), got)
    rng = np.random.default_rng(9)
    o = rng.uniform(-0.5, 1.5, (500, 3))
    d = rng.normal(size=(500, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    th = np.array([0.4])
    a, b = m.trace(o, d, th), m2.trace(o, d, th)
    for k in ("hit", "t", "normal", "albedo", "material"):
        assert np.array_equal(a[k], b[k]), k
    # a config without the key (files written before it existed) means no prior
    dd = cfg.field.to_dict()
    dd.pop("prior_resolution")
    assert FieldConfig.from_dict(dd).prior_resolution == 0
