"""The separate albedo field (ModelConfig.albedo_field, preset version 4): the query engine
keeps each hit's window and takes its albedo from that field's answer there, equal to its
float64 twin (reference.query.query_windows(albedo_field=...)), with and without the parity
rule; the field is asked once per chunk, for the hits only; occluded ignores it; training leaves the main field bit-identical to
the same run without it and teaches the albedo; model files keep it, and files whose header
and parameters disagree about it are refused.  Seeded; R = 16, the bundled default scene."""
import dataclasses
import hashlib
import json
import struct

import numpy as np
import pytest

from nif_cl import data
from nif_cl.geometry import deform
from nif_cl.model.config import DEFAULT_ALBEDO_FIELD
from nif_cl.model.model import Model, ModelFileError, preset
from nif_cl.model.query import QueryEngine
from nif_cl.nn.encoding import EncodingConfig
from nif_cl.reference import query as refq
from nif_cl.training.dataset import DatasetConfig
from nif_cl.training.trainer import TrainConfig, train
from conftest import require
from test_query import rays_for      # the same ray mix helper (R = 16, the default scene)

R = 16
#: a small albedo field for the tests (the preset's own is 2^15-entry tables)
SMALL = dataclasses.replace(
    DEFAULT_ALBEDO_FIELD, width=32, hidden_layers=1,
    encoding=EncodingConfig(n_frequencies=0, n_levels=2, base_resolution=16,
                            n_features_per_level=2, log2_hashmap_size=12))


@pytest.fixture(scope="module")
def mesh():
    return data.load("default")


def scrambled(m, seed):
    """Both fields' tables drawn in +-3 (an untrained field answers nearly the same
    everywhere): the answers then depend on the points."""
    for f, s in ((m.field, seed), (m.albedo_field, seed + 100)):
        p = f.get_params()
        b = f.layout["encoding"]
        p[b.offset:b.end] = np.random.default_rng(s).uniform(-3.0, 3.0, b.size)
        f.set_params(p)
    return m


def poison(field, block="encoding"):
    """NaN straight into a field's device parameters (set_params refuses them): the whole
    ``block``."""
    a = field.store.params.get()
    b = field.layout[block]
    a[b.offset:b.end] = np.nan
    field.store.params.set(a)


class HostOnly:
    """The same field, reachable only through its host ``infer``."""

    def __init__(self, field):
        self.field = field

    def infer(self, points, valid=None, flags=None):
        return self.field.infer(points, valid, flags)


def _twin(m, o, d, theta, tmin, albedo_field, shade=True):
    oo, dd, t0, t1 = m._rays(o, d, tmin, np.inf)
    tr = m.set_pose(theta)
    c = m.config
    return refq.query_windows(tr, m.field, m.K, c.distance_space, c.normal_space, oo, dd, t0,
                              t1, shade=shade, hit_threshold=c.hit_threshold,
                              parity=c.parity_rule, albedo_field=albedo_field)


@pytest.mark.parametrize("version,K", [(4, 1), (4, 2)])
def test_engine_albedo_comes_from_the_albedo_field(mesh, version, K):
    """Model.trace equals the float64 twin given the same albedo field: hit, albedo and
    material exactly (the same kernels infer the same windows, row by row), t and normals within
    1e-12 (the engine's double reconstruction vs the host's float64, as in test_query).  The
    albedo is the albedo field's, not the main field's head: they differ on nearly every
    hit.  K = 1 has the parity rule on (version 4 = version 2 + the field), K = 2 not."""
    require(None, "fp64")
    cfg = preset("proposed", version, resolution=R, segments_per_query=K, max_segments=2,
                 albedo_field=SMALL)
    assert cfg.parity_rule == (K == 1)
    m = scrambled(Model(mesh, deform.Twist(), cfg, seed=3), 8)
    rng = np.random.default_rng(60 + K)
    theta = np.array([1.3])
    o, d, tmin = rays_for(m, theta, 3000, rng, (0.4, 0.3, 0.3))
    a = m.trace(o, d, theta, tmin=tmin)
    b = _twin(m, o, d, theta, tmin, m.albedo_field)
    h = a["hit"]
    assert h.sum() > 200
    assert np.array_equal(h, b["hit"])
    assert np.array_equal(a["albedo"], b["albedo"]) and np.array_equal(a["material"],
                                                                       b["material"])
    assert np.abs(a["t"][h] - b["t"][h]).max() <= 1e-12     # double vs float64, same formulas
    assert np.abs(a["normal"] - b["normal"]).max() <= 1e-12
    assert not a["albedo"][~h].any()                        # misses keep albedo 0
    head = _twin(m, o, d, theta, tmin, None)                # the main field's albedo head
    assert np.array_equal(head["hit"], h)
    diff = np.abs(head["albedo"][h] - a["albedo"][h]).max(axis=1)
    assert np.mean(diff > 1e-3) > 0.9
    # any object with infer() serves as the albedo field (the engine asks it once per chunk)
    calls = []

    class Counting(HostOnly):
        def infer(self, points, valid=None, flags=None):
            calls.append(points.shape[0])
            return super().infer(points, valid, flags)

    tr = m.set_pose(theta)
    oo, dd, t0, t1 = m._rays(o, d, tmin, np.inf)
    eng = QueryEngine(tr, m.field, K, parity=cfg.parity_rule,
                      albedo_field=Counting(m.albedo_field), chunk=1024)
    c = eng.run(oo, dd, t0, t1)
    assert np.array_equal(c["hit"], h) and np.array_equal(c["albedo"], a["albedo"])
    assert len(calls) == 3 and sum(calls) == int(h.sum())    # once per chunk, hits only
    with pytest.raises(TypeError, match="albedo_field must be"):
        QueryEngine(tr, m.field, K, albedo_field=object())
    # occluded does not ask the albedo field, and answers as trace does
    assert np.array_equal(m.occluded(o, d, theta, tmin=tmin), h)


class LowP(HostOnly):
    """The main field with p(hit) scaled by 0.2: most windows fall below the threshold, so
    the parity rule decides many rays by their candidates."""

    def infer(self, points, valid=None, flags=None):
        r = dict(self.field.infer(points, valid, flags))
        r["hit_probability"] = (np.asarray(r["hit_probability"], np.float32)
                                * np.float32(0.2))
        return r


def test_parity_candidates_keep_their_windows(mesh):
    """With the parity rule deciding rays by a candidate below the threshold (the main field
    seen through LowP), the candidate's kept window gives the albedo: equal to the twin's,
    exactly, on the rays the rule decided (at least 20 here)."""
    require(None, "fp64")
    cfg = preset("proposed", 4, resolution=R, max_segments=2, albedo_field=SMALL)
    m = scrambled(Model(mesh, deform.Twist(), cfg, seed=2), 8)
    rng = np.random.default_rng(23)
    theta = np.array([-1.5])
    o, d, tmin = rays_for(m, theta, 3000, rng, mix=(0.3, 0.2, 0.5))
    oo, dd, t0, t1 = m._rays(o, d, tmin, np.inf)
    tr = m.set_pose(theta)
    low = LowP(m.field)
    runs = {}
    for parity in (False, True):
        eng = QueryEngine(tr, low, 1, parity=parity, albedo_field=m.albedo_field)
        runs[parity] = eng.run(oo, dd, t0, t1)
        tw = refq.query_windows(tr, low, 1, "rest", "rest", oo, dd, t0, t1, parity=parity,
                                albedo_field=m.albedo_field)
        assert np.array_equal(runs[parity]["hit"], tw["hit"])
        assert np.array_equal(runs[parity]["albedo"], tw["albedo"])
    fired = runs[True]["hit"] & ~runs[False]["hit"]
    assert fired.sum() >= 20 and runs[True]["albedo"][fired].any(axis=1).all()


def test_occluded_after_a_nonfinite_albedo_field(mesh):
    """Shading with non-finite albedo-field parameters raises (its non-finite inputs are
    counted like the main field's), and occluded, which never asks it, still answers."""
    cfg = preset("proposed", 4, resolution=R, albedo_field=SMALL)
    m = scrambled(Model(mesh, deform.Twist(), cfg, seed=3), 8)
    rng = np.random.default_rng(61)
    theta = np.array([0.4])
    o, d, tmin = rays_for(m, theta, 2000, rng, (0.4, 0.3, 0.3))
    ok = m.occluded(o, d, theta, tmin=tmin)
    poison(m.albedo_field)
    with pytest.raises(FloatingPointError, match="non-finite network inputs"):
        m.trace(o, d, theta, tmin=tmin)
    assert np.array_equal(m.occluded(o, d, theta, tmin=tmin), ok)


def _train_cfg(steps=30):
    return TrainConfig(steps=steps, batch_size=2048, validate_every=0, progress=False, seed=5,
                       lr_schedule="cosine",
                       dataset=DatasetConfig(rays_per_chunk=8192, poses_per_chunk=4,
                                             refresh_every=10))


def test_training_keeps_the_main_field_and_learns_the_albedo(mesh):
    """Training with an albedo field (150 steps): the main field ends bit-identical to the
    same run without one (its batches come from another seed stream; CPU kernels are
    deterministic), every step records the albedo field's L1, which falls (measured here:
    mean of the first 10 steps 0.173, of the last 10 0.082; asserted below 0.7x), and on
    held-out rays the model's albedo error is below the main head's (measured L1 0.127 vs
    0.191 against the linearized ground truth; asserted below 0.85x) at the same hits."""
    from nif_cl.evaluation import evaluate as ev

    m2 = Model(mesh, deform.Twist(), preset("proposed", 2, resolution=R), seed=0)
    m4 = Model(mesh, deform.Twist(), preset("proposed", 4, resolution=R, albedo_field=SMALL),
               seed=0)
    assert m2.field.deterministic
    train(m2, _train_cfg(150))
    rep = train(m4, _train_cfg(150))
    assert np.array_equal(m2.field.get_params(), m4.field.get_params())
    la = [e["L_albedo_field"] for e in rep.history]
    assert len(la) == 150 and all(np.isfinite(la))
    assert np.mean(la[-10:]) < 0.7 * np.mean(la[:10])
    r2 = ev.evaluate(m2, poses=2, n_rays=3000, seed=1)["vs_linearized"]
    r4 = ev.evaluate(m4, poses=2, n_rays=3000, seed=1)["vs_linearized"]
    assert r2["hit_accuracy"] == r4["hit_accuracy"] and r2["n_both_hit"] == r4["n_both_hit"]
    assert r4["albedo_l1"] < 0.85 * r2["albedo_l1"]


def test_divergence_restores_the_albedo_field_too(mesh):
    """NaN injected into the albedo field's MLP after step 12 makes step 13's albedo loss
    non-finite: both fields return to the snapshot of step 10 and both learning rates are
    halved; the run ends finite."""
    m = Model(mesh, deform.Twist(), preset("proposed", 4, resolution=R, albedo_field=SMALL),
              seed=0)
    lr0 = m.albedo_field.config.optimizer.learning_rate

    def cb(step, model, entry):
        if step == 12:
            poison(model.albedo_field, "mlp")

    lr_main = m.field.config.optimizer.learning_rate
    cfg = dataclasses.replace(_train_cfg(20), snapshot_every=5, lr_schedule=None)
    with pytest.warns(RuntimeWarning, match="restored the parameters of step 10"):
        rep = train(m, cfg, callback=cb)
    assert len(rep.recoveries) == 1
    r = rep.recoveries[0]
    assert r["step"] == 13 and "non-finite albedo-field loss" in r["reason"]
    assert not rep.history[12]["finite"] and rep.history[-1]["finite"]
    assert np.isfinite(m.albedo_field.get_params()).all()
    assert np.isfinite(m.field.get_params()).all()
    assert m.albedo_field.config.optimizer.learning_rate == pytest.approx(0.5 * lr0)
    assert m.field.config.optimizer.learning_rate == pytest.approx(0.5 * lr_main)


def _rewrite(raw, edit):
    """``raw`` (a model file) with ``edit(header dict, params)`` -> (header, params) applied
    and a fresh checksum, so only the edited content is wrong."""
    magic, ver, n = struct.unpack("<8sIQ", raw[:20])
    hdr = json.loads(raw[20:20 + n])
    params = np.frombuffer(raw[20 + n:-32], dtype="<f4").copy()
    hdr, params = edit(hdr, params)
    h = json.dumps(hdr, sort_keys=True).encode("utf-8")
    body = struct.pack("<8sIQ", magic, ver, len(h)) + h + params.astype("<f4").tobytes()
    return body + hashlib.sha256(body).digest()


def test_model_file_keeps_the_albedo_field(mesh, tmp_path):
    """Save / load: both fields' parameters come back bit for bit and so do the answers;
    nbytes counts the albedo field; a file whose header and parameters disagree about the
    albedo field is refused with a ModelFileError naming it."""
    m = scrambled(Model(mesh, deform.Twist(), preset("proposed", 4, resolution=R,
                                                     albedo_field=SMALL), seed=2), 9)
    p = tmp_path / "m.nif"
    m.save(p)
    m2 = Model.load(p)
    assert np.array_equal(m2.field.get_params(), m.field.get_params())
    assert np.array_equal(m2.albedo_field.get_params(), m.albedo_field.get_params())
    assert m.nbytes_breakdown()["albedo_field"] == m.albedo_field.nbytes > 0
    assert m.nbytes == sum(m.nbytes_breakdown().values())
    m2.attach_mesh(mesh)
    rng = np.random.default_rng(62)
    theta = np.array([-0.7])
    o, d, tmin = rays_for(m, theta, 1500, rng, (0.4, 0.3, 0.3))
    a, b = m.trace(o, d, theta, tmin=tmin), m2.trace(o, d, theta, tmin=tmin)
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    raw = p.read_bytes()

    def bad(data, match):
        q = tmp_path / "bad.nif"
        q.write_bytes(data)
        with pytest.raises(ModelFileError, match=match):
            Model.load(q)

    def drop_albedo_params(h, x):
        h = dict(h)
        del h["albedo_params"]
        return h, x

    def drop_albedo_config(h, x):
        h = dict(h, config=dict(h["config"], albedo_field=None))
        return h, x

    def other_width(h, x):
        af = dict(h["config"]["albedo_field"], width=16)
        return dict(h, config=dict(h["config"], albedo_field=af)), x

    def short(h, x):
        n = h["albedo_params"]["count"]
        h = dict(h, params=dict(h["params"], count=h["params"]["count"] - 1),
                 albedo_params=dict(h["albedo_params"], count=n - 1))
        return h, x[:-1]

    bad(_rewrite(raw, drop_albedo_params), "no albedo_params")
    bad(_rewrite(raw, drop_albedo_config), "albedo-field parameters but its config has no")
    bad(_rewrite(raw, other_width), "albedo field config does not match")
    bad(_rewrite(raw, short), "albedo field's stored layout does not match")
    # an unchanged rewrite loads (the helper itself is not what fails above)
    assert np.array_equal(Model.from_bytes(_rewrite(raw, lambda h, x: (h, x))).albedo_field
                          .get_params(), m.albedo_field.get_params())
