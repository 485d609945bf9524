"""nif_cl.evaluation.evaluate: held-out poses, rays, both references, metrics, JSON (PoCL, seeded).

Oracle "models" (stand-ins whose ``trace`` returns a reference tracer's answer) pin the
plumbing: an oracle of the exact tracer must get zero error vs the exact mesh, an oracle of
the linearized ground truth zero error vs the linearized reference, and an oracle that
answers a slightly different pose must get a clearly non-zero error (so the zero-error
tests can fail).  One tiny trained model checks the real path end to end.
"""
import json

import numpy as np
import pytest

from nif_cl import data
from nif_cl.geometry import deform
from nif_cl.evaluation import evaluate as ev
from nif_cl.rt.ground_truth import GroundTruth
from nif_cl.rt.trace import trace_reference
from nif_cl.rt.traverse import Traverser
from nif_cl.geometry.voxelize import voxelize

R = 16


@pytest.fixture(scope="module")
def scene():
    raw = data.load("default")
    mesh, tf = raw.normalized(R)
    return raw, mesh, tf, voxelize(mesh, R)


class ExactOracle:
    """Answers with the exact deformed mesh at ``theta + shift``."""

    def __init__(self, scene, deformation, shift=None, with_mesh=True):
        raw, mesh, tf, vox = scene
        self.deformation = deformation
        self.mesh = mesh if with_mesh else None
        self._mesh = mesh
        self.voxels = vox
        self.transform = tf
        self.queue = None
        self.shift = shift
        self.calls = []

    def trace(self, origins, directions, theta, tmin=0.0, tmax=np.inf):
        th = np.asarray(theta, np.float64)
        self.calls.append((len(origins), th.copy()))
        if self.shift is not None:
            th = th + self.shift
        r = trace_reference(self._mesh, self.deformation, th, origins, directions, tmin, tmax)
        return {k: r[k] for k in ("hit", "t", "normal", "albedo", "material")}


class LinearizedOracle(ExactOracle):
    def trace(self, origins, directions, theta, tmin=0.0, tmax=np.inf):
        tr = Traverser(self.voxels)
        tr.set_pose(self.deformation, theta)
        return ev.linearized_reference(tr, GroundTruth(self.voxels, self._mesh), origins,
                                       directions, tmin, tmax)


def _assert_zero_error(m, what):
    # Same rays, same pose, same deterministic tracer: the answers are bit-identical, so the
    # errors are exactly 0 and the agreement exactly 1 -- except the normal angle: metrics
    # re-normalizes both unit vectors and arccos(1 - 1e-16) is already ~1e-6 degrees, so
    # 1e-5 degrees is the float64 floor of an angle between identical vectors.
    for k in ("distance_mae", "distance_mae_voxels", "albedo_l1",
              "false_hit_rate", "false_miss_rate"):
        assert m[k] == 0.0, (what, k, m[k])
    assert m["normal_deg"] < 1e-5, (what, m["normal_deg"])
    for k in ("hit_accuracy", "material_accuracy"):
        assert m[k] == 1.0, (what, k, m[k])
    assert m["n_both_hit"] > 0, what


def test_exact_oracle_identity_has_zero_error(scene):
    model = ExactOracle(scene, deform.Identity())
    res = ev.evaluate(model, poses=2, n_rays=1500, seed=3)
    _assert_zero_error(res["vs_exact"], "vs_exact")
    for row in res["per_pose"]:
        _assert_zero_error(row["vs_exact"], "per-pose vs_exact")
    # identity: the trilinear voxels are exact, so linearized == exact up to float32
    # rounding of the chord/triangle tests (1e-4 voxel in distance, 0.01 deg in normal:
    # float32 has ~7 digits on rest-cube coordinates <= 1)
    lin = res["linearized_vs_exact"]
    assert lin["hit_accuracy"] > 0.999, lin
    assert lin["distance_mae_voxels"] < 1e-4 and lin["normal_deg"] < 1e-2, lin
    # both references present with every metric the issue names, plus speed and device
    for ref in ("vs_linearized", "vs_exact"):
        assert set(ev.REQUIRED_METRICS) <= set(res[ref])
    assert res["rays_per_s"] > 0 and isinstance(res["device"], str) and res["device"]
    assert res["n_rays"] == 3000 and res["n_poses"] == 2


def test_exact_oracle_under_twist_zero_error_and_wrong_pose_detected(scene):
    twist = deform.Twist()
    model = ExactOracle(scene, twist)
    res = ev.evaluate(model, poses=3, n_rays=1500, seed=5)
    _assert_zero_error(res["vs_exact"], "vs_exact")
    # the model got every pose's rays (warm-up of <=256 rays first), the held-out poses
    assert [c[0] for c in model.calls] == [256, 1500, 1500, 1500]
    poses = np.asarray(res["poses"])
    assert poses.shape == (3, 1) and np.all(poses >= twist.lows) and np.all(poses <= twist.highs)
    np.testing.assert_array_equal(np.stack([c[1] for c in model.calls[1:]]), poses)
    # the linearization gap is real at R=16 under twist (> 0) but small (< 1 voxel)
    lin = res["linearized_vs_exact"]
    assert 0 < lin["distance_mae_voxels"] < 1.0, lin

    # a model answering a pose 0.3 rad off must show a clear error; measured on these rays:
    # 0.060 voxel mean distance error, 1.9 % of hit/miss flipped, 4.8 deg normal error.
    # The bounds (0.01 voxel, 0.5 %, 1 deg) leave a factor 4-6 of margin and are far above
    # the exact zero of the right pose above.
    wrong = ev.evaluate(ExactOracle(scene, twist, shift=np.array([0.3])), poses=3,
                        n_rays=1500, seed=5)
    assert wrong["vs_exact"]["distance_mae_voxels"] > 0.01, wrong["vs_exact"]
    assert wrong["vs_exact"]["hit_accuracy"] < 0.995, wrong["vs_exact"]
    assert wrong["vs_exact"]["normal_deg"] > 1.0, wrong["vs_exact"]


def test_linearized_oracle_zero_error_vs_linearized(scene):
    model = LinearizedOracle(scene, deform.Bend())
    res = ev.evaluate(model, poses=2, n_rays=1000, seed=7)
    _assert_zero_error(res["vs_linearized"], "vs_linearized")
    # and its error vs the exact mesh is the linearization gap, computed independently
    for k in ("distance_mae", "hit_accuracy", "normal_deg"):
        assert res["vs_exact"][k] == pytest.approx(res["linearized_vs_exact"][k], rel=1e-12)


def test_linearized_reference_resume_matches_one_pass(scene):
    """Rays with more segments than the slots are resumed: the first hit over all segments
    equals the one-pass answer with enough slots."""
    raw, mesh, tf, vox = scene
    twist = deform.Twist()
    th = np.array([2.0])
    rng = np.random.default_rng(11)
    o, d, kind = ev.sample_rays(mesh, twist, th, vox, 1200, rng)
    gt = GroundTruth(vox, mesh)
    big = Traverser(vox, max_segments=64).set_pose(twist, th)
    small = Traverser(vox, max_segments=2).set_pose(twist, th)
    a = ev.linearized_reference(big, gt, o, d)
    b = ev.linearized_reference(small, gt, o, d)
    assert a["n_resumes"] == 0 and b["n_resumes"] > 0
    np.testing.assert_array_equal(a["hit"], b["hit"])
    # same segments and chords (a resume restarts exactly at the stored state), so the hits
    # agree to float32 rounding of t (1e-5 relative on t <= ~4) and of the unit normal
    np.testing.assert_allclose(a["t"][a["hit"]], b["t"][b["hit"]], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(a["normal"], b["normal"], atol=1e-5)
    np.testing.assert_array_equal(a["material"], b["material"])
    assert a["hit"].mean() > 0.2  # rays aimed at the object mostly hit it


def test_sample_rays_kinds_and_determinism(scene):
    raw, mesh, tf, vox = scene
    twist = deform.Twist()
    th = np.array([1.0])
    o, d, kind = ev.sample_rays(mesh, twist, th, vox, 1000, np.random.default_rng(0))
    o2, d2, _ = ev.sample_rays(mesh, twist, th, vox, 1000, np.random.default_rng(0))
    np.testing.assert_array_equal(o, o2)
    np.testing.assert_array_equal(d, d2)
    assert np.bincount(kind, minlength=3).tolist() == [800, 100, 100]
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    # outside-in rays start outside the deformed bounds, interior ones inside
    X = twist.forward(ev._rest_corners(vox), th)
    lo, hi = X.min(0), X.max(0)
    inside = np.all((o >= lo) & (o <= hi), axis=1)
    assert not inside[kind == 0].any() and inside[kind == 2].all()
    # held-out poses: the stream differs from a bare-seed generator (what training uses)
    # and from the trainer's validation stream
    from nif_cl.training.trainer import VALIDATION_STREAM

    assert ev.EVAL_STREAM != VALIDATION_STREAM
    p, _ = ev.sample_poses(twist, 4, 0)
    assert not np.allclose(p, twist.sample(4, np.random.default_rng(0)))
    np.testing.assert_array_equal(p, ev.sample_poses(twist, 4, 0)[0])


def test_bad_inputs_raise_clear_errors(scene):
    raw, mesh, tf, vox = scene
    model = ExactOracle(scene, deform.SineWave())
    with pytest.raises(ValueError, match=r"shape \(B, 2\).*sine_wave"):
        ev.evaluate(model, poses=np.zeros((2, 3)), n_rays=10)
    with pytest.raises(ValueError, match="n_rays"):
        ev.evaluate(model, poses=1, n_rays=0)
    with pytest.raises(ValueError, match="number of poses"):
        ev.evaluate(model, poses=0, n_rays=10)
    with pytest.raises(ValueError, match="ray_mix"):
        ev.evaluate(model, poses=1, n_rays=10, ray_mix=(1, -1, 0))
    # a model that carries no mesh needs one; the wrong mesh is refused
    bare = ExactOracle(scene, deform.Twist(), with_mesh=False)
    with pytest.raises(ValueError, match="carries no mesh"):
        ev.evaluate(bare, poses=1, n_rays=10)
    with pytest.raises(ValueError, match="does not match the model"):
        ev.evaluate(bare, poses=1, n_rays=10, mesh=data.load("teapot"))
    # the right mesh in its own units is normalized with the model's transform
    res = ev.evaluate(bare, poses=1, n_rays=300, mesh=raw)
    _assert_zero_error(res["vs_exact"], "raw mesh given")


def test_json_is_strict_and_atomic(tmp_path, scene):
    res = {"vs_exact": {"normal_deg": float("nan"), "hit_accuracy": 1.0},
           "n": np.int64(3), "a": np.arange(2.0), "inf": np.inf}
    text = ev.to_json(res)
    back = json.loads(text)
    assert back == {"vs_exact": {"normal_deg": None, "hit_accuracy": 1.0}, "n": 3,
                    "a": [0.0, 1.0], "inf": None}
    p = ev.write_json(res, tmp_path / "sub" / "e.json")
    assert json.loads(p.read_text()) == back
    assert [f.name for f in p.parent.iterdir()] == ["e.json"]  # no temp file left behind


def test_evaluate_tiny_trained_model(scene):
    """The real path: a tiny trained `proposed` model gives finite metrics for both
    references and a measured query speed."""
    from nif_cl.model.model import Model, preset
    from nif_cl.training.trainer import TrainConfig, train

    raw, mesh, tf, vox = scene
    model = Model(raw, deform.Twist(), preset("proposed", resolution=R), seed=0)
    train(model, TrainConfig(steps=100, batch_size=4096, seed=0, progress=False,
                             validate_every=0))
    res = ev.evaluate(model, poses=2, n_rays=1000, seed=1)
    for ref in ("vs_linearized", "vs_exact"):
        for k in ev.REQUIRED_METRICS:
            v = res[ref][k]
            assert np.isfinite(v), (ref, k, v)
        for k in ("hit_accuracy", "material_accuracy"):
            assert 0.0 <= res[ref][k] <= 1.0
    assert res["rays_per_s"] > 0
    json.loads(ev.to_json(res))
