"""Query windows (nif_cl.rt.windows): inputs, padding, and the exact reconstruction of the hit
from a predicted distance in both distance spaces, on hand-built segments and against the
device ground truth."""
from types import SimpleNamespace

import numpy as np
import pytest
import trimesh

from nif_cl.geometry import deform
from nif_cl.rt.ground_truth import GroundTruth
from nif_cl.geometry.mesh import load_mesh
from nif_cl.rt.traverse import Traverser
from nif_cl.geometry.voxelize import voxelize
from nif_cl.rt.windows import (Windows, deformed_normals, enumerate_windows,
                            rest_to_deformed_normal, window_counts)

# Hand-built segments are float64 throughout; the reconstruction is a handful of float64
# operations on values of size ~1, so it is exact to a few ulps: 1e-12 is ~5000 ulps.
EXACT = 1e-12


def hand_segments(rng, n, S, gap_prob=0.5):
    """n rays with S segments each: random rest chords (lengths 0.02..0.1, not contiguous in
    rest space, as after a BVH re-query) and increasing deformed t intervals with random
    gaps between them."""
    lens = rng.uniform(0.02, 0.1, (n, S))
    gaps = np.where(rng.uniform(size=(n, S)) < gap_prob, rng.uniform(0.0, 0.2, (n, S)), 0.0)
    t0 = np.empty((n, S))
    t1 = np.empty((n, S))
    t = rng.uniform(0.1, 1.0, n)
    for j in range(S):
        t = t + gaps[:, j]
        t0[:, j] = t
        t = t + lens[:, j] * rng.uniform(0.5, 2.0, n)  # deformed length != rest length
        t1[:, j] = t
    r0 = rng.uniform(0.1, 0.9, (n, S, 3))
    dirs = rng.normal(size=(n, S, 3))
    dirs /= np.linalg.norm(dirs, axis=2, keepdims=True)
    rl = rng.uniform(0.01, 0.05, (n, S))
    r1 = r0 + dirs * rl[..., None]
    return SimpleNamespace(count=np.full(n, S), voxel=rng.integers(0, 50, (n, S)), t0=t0,
                           t1=t1, r0=r0, r1=r1)


@pytest.mark.parametrize("K", [1, 3])
def test_reconstruction_exact_both_spaces(K):
    rng = np.random.default_rng(7)
    n = 500
    seg = hand_segments(rng, n, K)
    win = Windows.from_segments(seg, np.arange(n), 0, K)
    assert win.valid.all()
    # a random true hit: segment k, chord parameter s (strictly inside, away from the
    # segment boundaries where two (k, s) name the same distance)
    k = rng.integers(0, K, n)
    s = rng.uniform(0.01, 0.99, n)
    rows = np.arange(n)
    L = np.linalg.norm(seg.r1 - seg.r0, axis=2)
    D_rest = np.array([L[i, :k[i]].sum() for i in range(n)]) + s * L[rows, k]
    t_true = seg.t0[rows, k] + s * (seg.t1[rows, k] - seg.t0[rows, k])
    D_def = t_true - seg.t0[:, 0]
    p_true = seg.r0[rows, k] + s[:, None] * (seg.r1[rows, k] - seg.r0[rows, k])
    for space, D in (("rest", D_rest), ("deformed", D_def)):
        rec = win.reconstruct(D, space)
        assert np.array_equal(rec.k, k), space
        assert np.abs(rec.s - s).max() < 1e-9, space  # s = x/L with L >= 0.01: 1e-12/0.01
        assert np.abs(rec.t - t_true).max() < EXACT, space
        assert np.abs(rec.rest_point - p_true).max() < EXACT, space
        assert np.array_equal(rec.voxel, seg.voxel[rows, k])
        assert rec.n_nonfinite == 0


def test_padding_validity_and_inputs():
    rng = np.random.default_rng(1)
    seg = hand_segments(rng, 4, 5)
    seg.count = np.array([5, 2, 4, 1])
    K = 3
    assert np.array_equal(window_counts(seg.count, K), [2, 1, 2, 1])
    rays, w = enumerate_windows(seg.count, K)
    assert rays.tolist() == [0, 0, 1, 2, 2, 3] and w.tolist() == [0, 1, 0, 0, 1, 0]
    rays2, w2 = enumerate_windows(seg.count, K, last=np.array([0, -1, 5, 0]))
    assert rays2.tolist() == [0, 1, 2, 2, 3] and w2.tolist() == [0, 0, 0, 1, 0]
    win = Windows.from_segments(seg, rays, w * K, K)
    want_valid = [[1, 1, 1], [1, 1, 0], [1, 1, 0], [1, 1, 1], [1, 0, 0], [1, 0, 0]]
    assert win.valid.astype(int).tolist() == want_valid
    pts, pv, flags = win.inputs()
    assert pts.shape == (6, 6, 3) and pts.dtype == np.float32
    assert pv.tolist() == np.repeat(np.array(want_valid), 2, axis=1).tolist()
    assert np.array_equal(flags, win.valid)
    # ray order r0_0, r1_0, r0_1, ...; empty slots exactly zero
    assert np.array_equal(pts[1, 0], seg.r0[0, 3].astype(np.float32))
    assert np.array_equal(pts[1, 3], seg.r1[0, 4].astype(np.float32))
    assert not pts[1, 4:].any() and not pts[4, 2:].any()
    assert (win.voxel[~win.valid] == -1).all()
    # the window's extent uses its last valid slot
    assert win.t_last[1] == seg.t1[0, 4] and win.t_last[4] == seg.t1[2, 3]


def test_clamping_nonfinite_and_gaps():
    seg = SimpleNamespace(
        count=np.array([3]), voxel=np.array([[4, 5, 6]]),
        t0=np.array([[1.0, 2.0, 2.5]]), t1=np.array([[1.5, 2.5, 3.0]]),
        r0=np.array([[[0, 0, 0], [1, 0, 0], [2, 0, 0.0]]]) * 0.1,
        r1=np.array([[[0.1, 0, 0], [0.2, 0, 0], [0.3, 0, 0]]]))
    win = Windows.from_segments(seg, np.zeros(5, int), 0, 3)
    # rest space: total rest length 0.3; beyond -> last exit; negative -> first entry
    rec = win.reconstruct(np.array([1.0, -1.0, np.nan, 0.1, 0.15]), "rest")
    assert rec.t[0] == 3.0 and rec.k[0] == 2 and rec.s[0] == 1.0
    assert rec.t[1] == 1.0 and rec.k[1] == 0
    assert rec.t[2] == 1.0 and rec.n_nonfinite == 1
    # boundary D = C_0 + L_0 goes to the earlier segment at s = 1
    assert rec.k[3] == 0 and rec.s[3] == 1.0 and rec.t[3] == 1.5
    assert rec.k[4] == 1 and abs(rec.t[4] - 2.25) < EXACT
    # deformed: t = 1 + D; the gap (1.5, 2.0) snaps to the nearer end
    rec = win.reconstruct(np.array([0.6, 0.9, 5.0, -2.0, 1.2]), "deformed")
    assert rec.k[0] == 0 and rec.t[0] == 1.5 and rec.s[0] == 1.0
    assert rec.k[1] == 1 and rec.t[1] == 2.0 and rec.s[1] == 0.0
    assert rec.t[2] == 3.0 and rec.t[3] == 1.0
    assert rec.k[4] == 1 and abs(rec.t[4] - 2.2) < EXACT
    assert abs(rec.rest_point[4, 0] - 0.14) < EXACT  # s = 0.4 on the chord 0.1 -> 0.2


def test_zero_length_chord_is_skipped():
    seg = SimpleNamespace(
        count=np.array([3]), voxel=np.array([[4, 5, 6]]),
        t0=np.array([[1.0, 1.2, 1.4]]), t1=np.array([[1.2, 1.4, 1.6]]),
        r0=np.array([[[0.1, 0, 0], [0.3, 0, 0], [0.4, 0, 0.0]]]),
        r1=np.array([[[0.2, 0, 0], [0.3, 0, 0], [0.5, 0, 0]]]))
    win = Windows.from_segments(seg, [0], 0, 3)
    rec = win.reconstruct(np.array([0.15]), "rest")
    assert rec.k[0] == 2 and abs(rec.s[0] - 0.5) < EXACT and abs(rec.t[0] - 1.5) < EXACT


def test_bad_inputs_raise():
    seg = hand_segments(np.random.default_rng(0), 2, 2)
    win = Windows.from_segments(seg, [0, 1], 0, 2)
    with pytest.raises(ValueError, match="distance_space"):
        win.reconstruct(np.zeros(2), "world")
    with pytest.raises(ValueError, match="one per window"):
        win.reconstruct(np.zeros(3), "rest")
    with pytest.raises(ValueError, match="K must be"):
        Windows.from_segments(seg, [0], 0, 0)
    with pytest.raises(ValueError, match="first slot"):
        Windows.from_segments(seg, [0], 2, 2)
    with pytest.raises(ValueError, match="normal_space"):
        deformed_normals(np.ones((2, 3)), win.reconstruct(np.zeros(2)), "world", None, None, 8)


def test_rest_normal_to_deformed_matches_jacobian_solve():
    """J^{-T} n by cofactors equals a linear solve with the trilinear Jacobian."""
    rng = np.random.default_rng(3)
    R = 4
    occ = np.array([[1, 2, 0], [3, 3, 3]])
    local = np.array([[c & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], float)
    C = (occ[:, None, :] + local[None]) / R + rng.uniform(-0.03, 0.03, (2, 8, 3))
    vox = rng.integers(0, 2, 200)
    uvw = rng.uniform(0, 1, (200, 3))
    p = (occ[vox] + uvw) / R
    n = rng.normal(size=(200, 3))
    got = rest_to_deformed_normal(n, vox, p, C, occ, R)
    from nif_cl.geometry.grid import trilinear_weight_grads
    J = np.einsum("ncd,nca->nda", C[vox], trilinear_weight_grads(uvw)) * R
    want = np.linalg.solve(np.swapaxes(J, 1, 2), n[..., None])[..., 0]
    want /= np.linalg.norm(want, axis=1, keepdims=True)
    # well-conditioned Jacobians (corners moved by < 1/8 voxel): float64 agreement ~1e-14
    assert np.abs(got - want).max() < 1e-10


@pytest.mark.parametrize("K", [1, 3])
def test_reconstruction_inverts_device_ground_truth(queue, K):
    """Traversal + ground truth on the device (twist, R=16): the windows rebuilt from the
    segments turn the ground truth's D_rest / D back into its t, and its rest normal into
    its deformed normal."""
    sphere = load_mesh(trimesh.creation.icosphere(subdivisions=2))
    mesh, _ = sphere.normalized(16)
    vox = voxelize(mesh, 16)
    tr = Traverser(vox, queue, max_segments=12)
    fam = deform.Twist()
    tr.set_pose(fam, np.array([1.5]))
    gt = GroundTruth(vox, mesh, queue)
    rng = np.random.default_rng(11)
    n = 4000
    o = rng.normal(size=(n, 3))
    o = 0.5 + 1.5 * o / np.linalg.norm(o, axis=1, keepdims=True)
    d = 0.5 + rng.uniform(-0.35, 0.35, (n, 3)) - o
    seg = tr.traverse(o, d)
    rays, w = enumerate_windows(seg.count, K)
    # ground truth per window: one launch per window index
    hits = 0
    C = tr.voxel_corners.get().reshape(1, -1, 8, 3).astype(np.float64)
    for wi in range(int(w.max()) + 1):
        g = gt.compute(seg, wi * K, K)
        sel = np.flatnonzero(w == wi)
        sel = sel[g.hit[rays[sel]]]
        if sel.size == 0:
            continue
        hits += sel.size
        r = rays[sel]
        sub = Windows.from_segments(seg, r, wi * K, K)
        for space, D in (("rest", g.D_rest[r]), ("deformed", g.D[r])):
            rec = sub.reconstruct(D, space)
            # float32 ground truth: D and t carry ~1e-7 relative rounding; t is rebuilt
            # through (t1-t0)/L (<= ~3 for this twist) from D_rest: 2e-5 is ~100x that.
            assert np.abs(rec.t - g.t[r]).max() < 2e-5, space
            assert np.mean(rec.k == g.k[r]) > 0.99, space  # boundary ties may differ
        rec = sub.reconstruct(g.D_rest[r], "rest")
        nd = deformed_normals(g.n_rest[r], rec, "rest", C, vox.occupied, 16,
                              pose_ids=np.zeros(r.size, int))
        # float32 Jacobian on the device vs float64 here: unit vectors agree to ~1e-6;
        # the hit point differs by ~1e-6 too, moving J by about as much.
        assert np.abs(nd - g.n_def[r]).max() < 1e-4
    assert hits > 500  # the test saw real hits
