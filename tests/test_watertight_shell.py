"""The shell-grid watertightness harness (bench/watertight_shell.py): its rays hit the grid
features they aim at, its interval arithmetic and gap detection find a gap put in on
purpose, and a tiny end-to-end run writes its JSON.  A few seconds; every random input is
seeded.  (The harness's figures themselves, 1 M rays and more, are a benchmark, not a test.)"""
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from nif_cl.geometry import deform
from nif_cl.geometry.grid import DeformedGrid
from nif_cl.geometry.mesh import load_mesh
from nif_cl.reference import traverse as rt
from nif_cl.rt.traverse import Traverser
from nif_cl.geometry.voxelize import voxelize

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def ws():
    spec = importlib.util.spec_from_file_location("watertight_shell",
                                                  ROOT / "bench" / "watertight_shell.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def shell():
    R = 12
    mesh = load_mesh(trimesh.creation.icosphere(subdivisions=2)).normalized(R)[0]
    vox = voxelize(mesh, R)
    grid = DeformedGrid(vox, deform.Twist(), np.array([3.0]))
    return R, vox, grid


def test_rays_hit_the_features_they_aim_at(ws, shell):
    R, vox, grid = shell
    h = 1.0 / R
    X = np.asarray(grid.corners_f32, np.float64)
    lo, hi = grid.lowers.min(axis=0), grid.uppers.max(axis=0)
    o, d, m = ws.make_rays(grid, X, 3000, np.random.default_rng(3), h, lo, hi)
    p = m["target"]
    # o + T d is the target (float64 round-off of |o| ~ 2: 1e-12 is generous)
    np.testing.assert_allclose(o + m["T"][:, None] * d, p, atol=1e-12, rtol=0)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    Q = ws.face_quads(grid)[m["voxel"], m["face"]]
    P = X[Q]
    # corners: exactly a corner of the face quad
    c = m["feature"] == 0
    dist = np.linalg.norm(P[c] - p[c][:, None], axis=2).min(axis=1)
    assert dist.max() == 0.0
    # edges and split diagonals: on the straight segment (distance from the line ~ 1e-17)
    for feat, pairs in ((1, ((0, 1), (1, 2), (2, 3), (3, 0))), (2, ((0, 2),))):
        s = m["feature"] == feat
        best = np.full(s.sum(), np.inf)
        for a, b in pairs:
            A, B = P[s, a], P[s, b]
            u = ((p[s] - A) * (B - A)).sum(1) / ((B - A) ** 2).sum(1)
            dd = np.linalg.norm(A + u[:, None] * (B - A) - p[s], axis=1)
            best = np.minimum(best, np.where((u > 0) & (u < 1), dd, np.inf))
        assert best.max() < 1e-12 * h, best.max()
    # angles to the chosen triangle's plane: grazing 0.1..5 degrees, steep >= 60 degrees
    g = m["angle"] == 1
    assert m["elev_deg"][g].min() >= 0.1 - 1e-12 and m["elev_deg"][g].max() <= 5.0 + 1e-12
    assert m["elev_deg"][~g].min() >= 60.0 - 1e-12
    # outside origins lie outside the deformed bounds, by at least a voxel along the ray
    out = m["outside"]
    gap = np.maximum(lo - o[out], o[out] - hi).max(axis=1)
    assert (gap > 0).all()
    assert m["boundary"].mean() > 0.5 and (~m["boundary"]).any()
    # the split diagonal starts at the face corner of smallest global corner id
    assert (Q[:, 0] == Q.min(axis=1)).all()


def test_interval_helpers(ws):
    A = ws.union([0.0, 0.5, 3.0], [1.0, 2.0, 4.0])
    assert A == [[0.0, 2.0], [3.0, 4.0]]
    assert ws.minus(A, [[0.5, 1.0], [3.5, 5.0]]) == [[0.0, 0.5], [1.0, 2.0], [3.0, 3.5]]
    assert ws.measure(ws.minus(A, A)) == 0.0
    # the vectorized sweep against the list arithmetic: kernel slots vs a flat brute force
    count = np.array([2, 0, 1])
    t0 = np.array([[0.0, 1.0], [np.nan, np.nan], [5.0, np.nan]], np.float32)
    t1 = np.array([[1.0, 2.0], [np.nan, np.nan], [6.0, np.nan]], np.float32)
    bf = {"ray": np.array([0, 0, 1, 2]), "t0": np.array([0.0, 1.5, 0.0, 4.0]),
          "t1": np.array([1.5, 3.0, 1.0, 6.0])}
    np.testing.assert_allclose(ws.missing_measure(count, t0, t1, bf), [1.0, 1.0, 1.0])


def test_a_removed_segment_is_a_gap_and_a_surface_ray_is_not(ws, shell):
    R, vox, grid = shell
    h = 1.0 / R
    tr = Traverser(vox, max_segments=64)
    tr.set_grids([grid])
    lo, hi = grid.lowers.min(axis=0), grid.uppers.max(axis=0)
    c = 0.5 * (lo + hi)
    rng = np.random.default_rng(5)
    o = c + np.array([0.0, 0.0, 3.0]) + rng.uniform(-0.05, 0.05, (64, 3))
    d = c + rng.uniform(-0.1, 0.1, (64, 3)) - o
    seg = tr.traverse(o, d)
    i = int(np.argmax(seg.count))
    assert seg.count[i] >= 3
    ker = {k: getattr(seg, k)[i:i + 1].copy() for k in ("count", "status", "voxel", "t0", "t1",
                                                          "exit_face")}
    O = seg.origins[i:i + 1].astype(np.float64)
    D = seg.directions[i:i + 1].astype(np.float64)
    twin = rt.traverse_reference(grid, O, D, max_segments=64)
    bf = rt.brute_force_batch(grid, O, D, flat=True)
    tris = ws.boundary_triangles(grid, grid.face_neighbors)
    T = np.array([1.0])
    r = ws.compare(ker, twin, bf, T, h, np.abs(O).max(axis=1), [0], O, D, tris)[0]
    r["h"] = h
    assert ws.classify(r) == (False, False, False, False), r
    # drop the longest segment: the kernel now misses it, deep inside the occupied set
    k = int(np.argmax(ker["t1"][0, :ker["count"][0]] - ker["t0"][0, :ker["count"][0]]))
    L = float(ker["t1"][0, k] - ker["t0"][0, k])
    for key in ("voxel", "t0", "t1", "exit_face"):
        ker[key][0, k:-1] = ker[key][0, k + 1:].copy()
    ker["count"][0] -= 1
    r = ws.compare(ker, twin, bf, T, h, np.abs(O).max(axis=1), [0], O, D, tris)[0]
    r["h"] = h
    gap, strict, surf, _ = ws.classify(r)
    assert gap and strict and not surf
    assert abs(r["miss_bf"] - L) < 1e-6 and abs(r["miss_deep"] - L) < 1e-6


def test_tiny_run_writes_json(ws, tmp_path):
    out = tmp_path / "wt.json"
    res = ws.main(["--rays", "400", "--sample", "100", "--meshes", "teapot", "--families",
                   "twist", "--resolution", "12", "--out", str(out)])
    J = json.loads(out.read_text())
    assert J["summary"]["rays"] == 400 == res["summary"]["rays"]
    assert sum(k["rays"] for k in J["kinds"].values()) == 400
    assert J["summary"]["checked"] >= J["summary"]["flagged"]
    assert "gaps_per_million" in J["summary"]
    assert len(J["poses"]) == 4
