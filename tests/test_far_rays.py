"""Far rays (issue 10): a ray from 10^6 units away answers as the same ray from 2 units
away, for the exact tracer, the linearized ground truth (Traverser + GroundTruth) and the
model.  The rays of one test share their lines: origins ``p - D u`` for the same points
``p`` and unit directions ``u``, so along the line ``t_D = t_2 + (D - 2)`` and the hit masks
agree.  (Before the far-origin rule of nif_cl.rt.rays, the ground truth at D = 1000 had a
hit accuracy of 0.974 and 2.1 voxels of distance error against the exact mesh, and at
D = 10^4 it missed two thirds of the rays.)  Seeded."""
from pathlib import Path

import numpy as np
import pytest

from nif_cl import data
from nif_cl.geometry import deform
from nif_cl.geometry.voxelize import voxelize
from nif_cl.rt.ground_truth import GroundTruth
from nif_cl.rt.trace import TriangleTracer, trace_reference
from nif_cl.rt.traverse import Traverser

DISTANCES = (10.0, 1e3, 1e4, 1e6)
R = 16


def lines(n, seed):
    rng = np.random.default_rng(seed)
    p = 0.5 + rng.uniform(-0.25, 0.25, (n, 3))       # inside the object's box
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return p, u


def along(p, u, D):
    return p - D * u


@pytest.fixture(scope="module")
def scene():
    mesh, _ = data.load("default").normalized(R)
    return mesh, voxelize(mesh, R), deform.Twist(), np.array([0.8])


def _same_line(t_near, h_near, t_far, h_far, D, tol):
    """Hit masks agree and ``t`` agrees along the line.  ``tol`` bounds the largest
    difference; the median must stay at float32 rounding of the near part (1e-6).  Two NEAR
    ray sets (D = 2 and D = 3) already differ this much: measured 6e-6 (tracer) and 2.4e-5
    (model) at most, 1e-7 median, from float32 origins at grazing hits; without the
    far-origin rule the difference at D = 1e6 would be ~0.06 (the float32 ulp of 1e6)."""
    assert h_near.sum() > 200
    agree = (h_near == h_far).mean()
    assert agree >= 0.999, f"D={D:g}: hit masks agree on {agree:.4f}"
    both = h_near & h_far
    err = np.abs((t_far[both] - (D - 2.0)) - t_near[both])
    assert err.max() <= tol, f"D={D:g}: t differs by up to {err.max():.3g}"
    assert np.median(err) <= 1e-6, f"D={D:g}: median t difference {np.median(err):.3g}"


def test_exact_tracer(scene, queue):
    mesh, _, fam, th = scene
    V = fam.forward(mesh.vertices, th)
    tr = TriangleTracer(V, mesh.faces, queue=queue)
    p, u = lines(4000, 1)
    t2, tri2, _ = tr.intersect(along(p, u, 2.0), u, t_dtype=np.float64)
    for D in DISTANCES:
        t, tri, _ = tr.intersect(along(p, u, D), u, t_dtype=np.float64)
        _same_line(t2, tri2 >= 0, t, tri >= 0, D, 5e-5)
        # the float32 API rounds t itself: relative float32 rounding of t
        t32 = tr.intersect(along(p, u, D), u)[0]
        h = tri >= 0
        np.testing.assert_allclose(t32[h], t[h], rtol=1.2e-7)


def test_linearized_ground_truth(scene, queue):
    mesh, vox, fam, th = scene
    trav = Traverser(vox, queue=queue, max_segments=64).set_pose(fam, th)
    gt = GroundTruth(vox, mesh, queue)
    p, u = lines(4000, 2)
    g2 = gt.compute(trav.traverse(along(p, u, 2.0), u), K=64, albedo=False)
    assert trav.traverse(along(p, u, 2.0), u).t_shift is None      # near rays untouched
    for D in DISTANCES:
        seg = trav.traverse(along(p, u, D), u)
        assert seg.t_shift is not None
        g = gt.compute(seg, K=64, albedo=False)
        _same_line(g2.t, g2.hit, g.t, g.hit, D, 5e-5)     # the hits' normals agree too
        both = g2.hit & g.hit
        np.testing.assert_allclose(g.n_def[both], g2.n_def[both], atol=1e-4)


def test_ground_truth_against_exact_far_away(scene, queue):
    mesh, vox, fam, th = scene
    trav = Traverser(vox, queue=queue, max_segments=64).set_pose(fam, th)
    gt = GroundTruth(vox, mesh, queue)
    p, u = lines(3000, 3)
    for D in (2.0, 1e4):
        o = along(p, u, D)
        g = gt.compute(trav.traverse(o, u), K=64, albedo=False)
        ex = trace_reference(mesh, fam, th, o, u, queue=queue)
        # the linearization's own error (near rays: ~0.01 % of decisions, a few 1e-4 voxel)
        assert (g.hit == ex.hit).mean() >= 0.998, D
        both = g.hit & ex.hit
        assert np.abs(g.t[both] - ex.t[both]).mean() * R < 0.02, D


def test_model_far_rays():
    import nif_cl

    model = nif_cl.Model.load(Path(__file__).resolve().parent / "data" / "model_v1_small.nif")
    p, u = lines(3000, 4)
    th = np.array([0.9])
    a = model.trace(along(p, u, 2.0), u, th)
    for D in DISTANCES:
        b = model.trace(along(p, u, D), u, th)
        # the network sees the same windows (within float32 rounding): the same decisions
        _same_line(a["t"], a["hit"], b["t"], b["hit"], D, 1e-4)
