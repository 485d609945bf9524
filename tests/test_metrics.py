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
