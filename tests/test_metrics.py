"""Metrics on hand-made query results whose answers are known exactly."""
import math

import numpy as np
import pytest

from nif_cl.evaluation import metrics


def _res(hit, t=None, normal=None, albedo=None, material=None):
    n = len(hit)
    return {
        "hit": np.array(hit, bool),
        "t": np.zeros(n) if t is None else np.array(t, float),
        "normal": np.tile([0.0, 0.0, 1.0], (n, 1)) if normal is None else np.array(normal, float),
        "albedo": np.zeros((n, 3)) if albedo is None else np.array(albedo, float),
        "material": np.zeros(n, int) if material is None else np.array(material, int),
    }


def test_known_values():
    ref = _res([1, 1, 1, 0, 0], t=[1, 2, 3, 0, 0], material=[0, 1, 2, 0, 0])
    pred = _res([1, 1, 0, 1, 0], t=[1.5, 2, 9, 0, 0], material=[0, 2, 2, 0, 0],
                normal=[[0, 0, 1], [0, 1, 0], [0, 0, 1], [0, 0, 1], [0, 0, 1]],
                albedo=[[0.1, 0.1, 0.1], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0]])
    m = metrics.compare(pred, ref, resolution=32)
    assert m["n_both_hit"] == 2
    # exact small-number arithmetic: float64 rounding only (1e-12)
    assert m["distance_mae"] == pytest.approx(0.25, abs=1e-12)
    assert m["distance_mae_voxels"] == pytest.approx(8.0, abs=1e-12)
    assert m["normal_deg"] == pytest.approx(45.0, abs=1e-9)
    assert m["albedo_l1"] == pytest.approx(0.05, abs=1e-12)
    assert m["albedo_psnr"] == pytest.approx(10 * math.log10(1 / (0.01 * 3 / 6)), abs=1e-9)
    assert m["material_accuracy"] == pytest.approx(0.5)
    assert m["hit_accuracy"] == pytest.approx(3 / 5)
    assert m["false_hit_rate"] == pytest.approx(1 / 2)
    assert m["false_miss_rate"] == pytest.approx(1 / 3)
    assert m["iou"] == pytest.approx(2 / 4)
    # |dt| = 0.5 = 16 voxels at R = 32 (another surface) and 0: one of two
    assert m["wrong_surface_rate"] == 0.5
    # the bound is one voxel, exclusive: 1/32 is not wrong, just above it is
    r = _res([1, 1], t=[1.0, 1.0])
    p = _res([1, 1], t=[1.0 + 1 / 32, 1.0 + 1.0001 / 32])
    assert metrics.compare(p, r, resolution=32)["wrong_surface_rate"] == 0.5


def test_nothing_to_average_is_nan_not_zero():
    m = metrics.compare(_res([0, 0]), _res([1, 1]), resolution=16)
    assert math.isnan(m["distance_mae"]) and math.isnan(m["normal_deg"])
    assert math.isnan(m["false_hit_rate"])  # no reference misses
    assert m["false_miss_rate"] == 1.0


def test_flipped_normal_is_180_degrees():
    m = metrics.compare(_res([1], normal=[[0, 0, -2.0]]), _res([1]), resolution=8)
    assert m["normal_deg"] == pytest.approx(180.0, abs=1e-9)


def test_shape_mismatch_is_an_error():
    with pytest.raises(ValueError, match="same length"):
        metrics.compare(_res([1, 0]), _res([1]), resolution=8)


def test_mean_over_poses_ignores_nan():
    a = {"distance_mae": 1.0, "n_rays": 3, "n_both_hit": 1}
    b = {"distance_mae": float("nan"), "n_rays": 2, "n_both_hit": 0}
    m = metrics.mean_over_poses([a, b])
    assert m == {"distance_mae": 1.0, "n_rays": 5, "n_both_hit": 1}
    with pytest.raises(ValueError):
        metrics.mean_over_poses([])


def _holes_brute(ph, rh, k):
    H, W = ph.shape
    out = np.zeros_like(ph)
    for y in range(H):
        for x in range(W):
            if rh[y, x] and not ph[y, x]:
                c = sum(ph[y + dy, x + dx] for dy in (-1, 0, 1) for dx in (-1, 0, 1)
                        if (dy or dx) and 0 <= y + dy < H and 0 <= x + dx < W)
                out[y, x] = c >= k
    return out


def test_isolated_holes_against_brute_force():
    rng = np.random.default_rng(31)
    for p in (0.3, 0.7, 0.95):
        ph = rng.random((23, 17)) < p
        rh = rng.random((23, 17)) < 0.8
        for k in (1, 5, 8):
            np.testing.assert_array_equal(metrics.isolated_holes(ph, rh, k),
                                          _holes_brute(ph, rh, k))


def test_neighbour_depths_against_brute_force():
    """metrics.neighbour_depths: the least / greatest depth of the hit pixels among the 8
    neighbours (out-of-image neighbours ignored; +-inf where none hits), every pixel of
    random masks including the borders."""
    rng = np.random.default_rng(37)
    for p in (0.2, 0.6, 0.95):
        hit = rng.random((11, 13)) < p
        t = np.where(hit, rng.uniform(1.0, 3.0, hit.shape), np.inf)
        ys, xs = np.nonzero(np.ones_like(hit))
        lo, hi = metrics.neighbour_depths(hit, t, ys, xs)
        for i, (y, x) in enumerate(zip(ys, xs)):
            v = [t[y + dy, x + dx] for dy in (-1, 0, 1) for dx in (-1, 0, 1)
                 if (dy or dx) and 0 <= y + dy < 11 and 0 <= x + dx < 13 and hit[y + dy, x + dx]]
            assert lo[i] == (min(v) if v else np.inf) and hi[i] == (max(v) if v else -np.inf)
    with pytest.raises(ValueError, match="one shape"):
        metrics.neighbour_depths(hit, t[:5], [0], [0])


def test_image_metrics_counts_a_speckle_not_an_edge():
    ref = np.zeros((9, 9), bool)
    ref[2:7, 2:7] = True
    pred = ref.copy()
    pred[4, 4] = False          # a hole inside: 8 hit neighbours
    pred[2, 2] = False          # a corner pixel missed: 2 hit neighbours, a silhouette error
    m = metrics.image_metrics(pred, ref)
    assert m["isolated_holes"] == 1 and m["n_ref_hit_pixels"] == 25
    assert m["isolated_holes_per_million"] == 1e6 / 25
    assert np.isnan(m["normal_deg_p95"])
    n = np.zeros((9, 9, 3))
    n[..., 2] = 1.0
    npred = n.copy()
    npred[3, 3] = (np.sin(np.radians(20)), 0, np.cos(np.radians(20)))
    m = metrics.image_metrics(pred, ref, npred, n)
    assert m["normal_deg_median"] == 0.0
    assert abs(m["normal_frac_above_15deg"] - 1 / 23) < 1e-12     # 23 pixels hit in both
    assert np.isnan(m["wrong_surface_per_million"])       # no depths given
    # wrong surface: both hit, depth off by more than one voxel (0.125 here: exact in binary)
    t = np.ones((9, 9))
    tp = t.copy()
    tp[3, 4] = 1.5              # the back of the shell
    tp[3, 5] = 1.125            # exactly one voxel: not counted
    tp[4, 4] = 9.0              # a miss in pred: not counted whatever its depth
    m = metrics.image_metrics(pred, ref, npred, n, tp, t, 0.125)
    assert m["wrong_surface_pixels"] == 1 and m["wrong_surface_per_million"] == 1e6 / 25
    with pytest.raises(ValueError, match="depths must be"):
        metrics.image_metrics(pred, ref, None, None, tp[:8], t, 0.125)
    with pytest.raises(ValueError, match="2-D images of one shape"):
        metrics.image_metrics(pred.ravel(), ref.ravel())
    with pytest.raises(ValueError, match="2-D images of one shape"):
        metrics.isolated_holes(pred, ref[:8])
