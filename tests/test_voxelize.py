"""Voxelization: exact closed-box SAT against an independent polygon-clipping brute force,
closed-box semantics on voxel faces/edges/corners, CSR lists, libigl cross-checks, errors,
serialization."""
import numpy as np
import pytest
import trimesh

from nif_cl.geometry.voxelize import (VoxelGrid, corner_inside, triangle_box_overlap, voxelize,
                             winding_number)


# --------------------------------------------------------------------------- helpers

def normalized(V, R):
    """Scale and centre vertices into the rest cube with a one-voxel margin."""
    V = np.asarray(V, dtype=np.float64)
    lo, hi = V.min(axis=0), V.max(axis=0)
    s = (1.0 - 2.0 / R) / (hi - lo).max()
    return (V - (lo + hi) / 2) * s + 0.5


def clip_nonempty(tri, lo, hi):
    """Sutherland–Hodgman: does the closed triangle meet the closed box [lo, hi]?"""
    poly = [np.asarray(p, dtype=np.float64) for p in tri]
    for axis in range(3):
        for sign, bound in ((1.0, lo[axis]), (-1.0, hi[axis])):
            new = []
            n = len(poly)
            for i in range(n):
                a, b = poly[i], poly[(i + 1) % n]
                fa, fb = sign * (a[axis] - bound), sign * (b[axis] - bound)
                if fa >= 0:
                    new.append(a)
                if (fa >= 0) != (fb >= 0):
                    new.append(a + (fa / (fa - fb)) * (b - a))
            poly = new
            if not poly:
                return False
    return True


def brute_force_pairs(V, F, R, eps=1e-9):
    """Set of (linear voxel id, triangle id) overlapping pairs, by clipping every triangle
    against every voxel box (grown by eps) whose box meets the triangle's AABB."""
    g = np.arange(R)
    X, Y, Z = np.meshgrid(g, g, g, indexing="ij")
    vox = np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)
    blo = vox / R - eps
    bhi = (vox + 1) / R + eps
    pairs = set()
    for t, f in enumerate(F):
        tri = V[f]
        tlo, thi = tri.min(axis=0), tri.max(axis=0)
        cand = np.flatnonzero(((blo <= thi) & (bhi >= tlo)).all(axis=1))
        for c in cand:
            if clip_nonempty(tri, blo[c], bhi[c]):
                x, y, z = vox[c]
                pairs.add((int((x * R + y) * R + z), t))
    return pairs


def grid_pairs(vg):
    pairs = set()
    for i, vid in enumerate(vg.occupied_ids):
        for t in vg.triangles_of(i):
            pairs.add((int(vid), int(t)))
    return pairs


def check_against_brute_force(V, F, R, **kw):
    vg = voxelize((V, F), R, **kw)
    ref = brute_force_pairs(V, F, R, kw.get("eps", 1e-9))
    got = grid_pairs(vg)
    assert got == ref, (f"{len(got - ref)} extra and {len(ref - got)} missing pairs; "
                        f"extra {sorted(got - ref)[:5]} missing {sorted(ref - got)[:5]}")
    occ = np.zeros(R ** 3, bool)
    occ[[p[0] for p in ref]] = True
    np.testing.assert_array_equal(vg.occupancy.ravel(), occ)
    return vg


def icosphere(sub, R):
    m = trimesh.creation.icosphere(subdivisions=sub)
    return normalized(m.vertices, R), np.asarray(m.faces)


# --------------------------------------------------------------------------- exact SAT

@pytest.mark.parametrize("R", [8, 12])
def test_icosphere_matches_clipping(R):
    V, F = icosphere(2, R)
    vg = check_against_brute_force(V, F, R)
    assert vg.n_occupied > 0 and vg.n_triangles == len(F)


def test_tetrahedron_matches_clipping():
    rng = np.random.default_rng(7)
    R = 8
    V = normalized(rng.uniform(size=(4, 3)), R)
    F = np.array([[0, 1, 2], [0, 3, 1], [1, 3, 2], [2, 3, 0]])
    check_against_brute_force(V, F, R)


def test_grid_aligned_box_matches_clipping_and_touches_both_sides():
    R = 8
    m = trimesh.creation.box(extents=(0.5, 0.25, 0.375))
    V = np.asarray(m.vertices) + np.array([0.5, 0.5, 0.5])  # faces on planes k/8
    F = np.asarray(m.faces)
    vg = check_against_brute_force(V, F, R)
    # The -x face lies on the plane x = 2/8: voxel layers x = 1 and x = 2 both hold it.
    xs = set(vg.occupied[:, 0].tolist())
    assert xs == {1, 2, 3, 4, 5, 6}
    # The box spans voxels [2,6) in x; the closed test adds the layers 1 and 6 outside it.


def test_thin_sheet_on_grid_plane_occupies_both_layers():
    R = 8
    z = 4 / 8
    V = np.array([[1 / 8, 1 / 8, z], [3 / 8, 1 / 8, z], [3 / 8, 3 / 8, z], [1 / 8, 3 / 8, z]])
    F = np.array([[0, 1, 2], [0, 2, 3]])
    vg = check_against_brute_force(V, F, R)
    expect = {(x, y, zz) for x in range(4) for y in range(4) for zz in (3, 4)}
    assert set(map(tuple, vg.occupied.tolist())) == expect


def test_slanted_thin_sheet_matches_clipping():
    R = 12
    V = np.array([[0.1, 0.1, 0.2], [0.9, 0.15, 0.8], [0.85, 0.9, 0.75], [0.12, 0.88, 0.25]])
    F = np.array([[0, 1, 2], [0, 2, 3]])
    check_against_brute_force(V, F, R)


def test_degenerate_triangles_on_voxel_edges_and_corners():
    R = 8
    c = np.array([3, 4, 5]) / 8  # a grid corner
    V = np.array([c, c, c,  # a point at a corner: the 8 voxels around it
                  # a segment on a voxel edge line:
                  [0.3, 2 / 8, 6 / 8], [0.6, 2 / 8, 6 / 8], [0.45, 2 / 8, 6 / 8]])
    F = np.array([[0, 1, 2], [3, 4, 5]])
    vg = check_against_brute_force(V, F, R)
    corner_vox = {(3 + a, 4 + b, 5 + cc) for a in (-1, 0) for b in (-1, 0) for cc in (-1, 0)}
    got0 = {tuple(vg.occupied[i]) for i in range(vg.n_occupied) if 0 in vg.triangles_of(i)}
    assert got0 == corner_vox
    # the segment x in [0.3, 0.6] on the line y = 2/8, z = 6/8 touches voxels x = 2..4
    # on the 4 (y, z) sides of that edge line
    got1 = {tuple(vg.occupied[i]) for i in range(vg.n_occupied) if 1 in vg.triangles_of(i)}
    assert got1 == {(x, y, z) for x in (2, 3, 4) for y in (1, 2) for z in (5, 6)}


def test_triangle_in_a_voxel_face_with_edges_on_voxel_edges():
    R = 8
    V = np.array([[2 / 8, 2 / 8, 5 / 8], [2 / 8, 4 / 8, 5 / 8], [2 / 8, 2 / 8, 7 / 8]])
    F = np.array([[0, 1, 2]])
    check_against_brute_force(V, F, R)


def test_big_diagonal_triangle_and_tiny_chunks_agree():
    R = 8
    V = np.array([[0.02, 0.03, 0.97], [0.98, 0.05, 0.01], [0.5, 0.99, 0.5], [0.2, 0.2, 0.2]])
    F = np.array([[0, 1, 2], [0, 1, 3]])
    a = check_against_brute_force(V, F, R)
    b = voxelize((V, F), R, chunk_pairs=7)  # candidate pairs split across many chunks
    np.testing.assert_array_equal(a.occupancy, b.occupancy)
    np.testing.assert_array_equal(a.tri_offsets, b.tri_offsets)
    np.testing.assert_array_equal(a.tri_ids, b.tri_ids)


def test_random_triangle_soup_matches_clipping():
    rng = np.random.default_rng(2024)
    R = 10
    centers = rng.uniform(0.1, 0.9, size=(60, 1, 3))
    V = np.clip(centers + rng.normal(scale=0.06, size=(60, 3, 3)), 0, 1).reshape(-1, 3)
    F = np.arange(180).reshape(60, 3)
    check_against_brute_force(V, F, R)


def test_eps_semantics():
    R = 8
    z = 0.5 + 1e-7  # just above the grid plane z = 4/8
    V = np.array([[0.3, 0.3, z], [0.45, 0.3, z], [0.3, 0.45, z]])
    F = np.array([[0, 1, 2]])
    assert set(voxelize((V, F), R).occupied[:, 2].tolist()) == {4}  # eps=1e-9 < 1e-7
    assert set(voxelize((V, F), R, eps=1e-6).occupied[:, 2].tolist()) == {3, 4}
    check_against_brute_force(V, F, R, eps=1e-6)


def test_sat_function_direct_cases():
    tri = np.array([[[-1.0, -1.0, 0.5], [1.0, -1.0, 0.5], [0.0, 1.0, 0.5]]] * 3)
    centers = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0 + 1e-6]])
    # the plane z = 0.5 touches the box [-0.5,0.5]^3 from above and [0.5,1.5] from below;
    # the third box starts 1e-6 above the plane: separated.
    np.testing.assert_array_equal(triangle_box_overlap(tri, centers, 0.5), [True, True, False])


# --------------------------------------------------------------------------- CSR & fields

def test_fields_follow_conventions():
    R = 12
    V, F = icosphere(2, R)
    vg = voxelize((V, F), R)
    N = vg.n_occupied
    assert vg.occupancy.shape == (R, R, R) and vg.occupancy.dtype == bool
    assert vg.occupied.dtype == np.int32 and vg.occupied.shape == (N, 3)
    lin = (vg.occupied[:, 0].astype(np.int64) * R + vg.occupied[:, 1]) * R + vg.occupied[:, 2]
    np.testing.assert_array_equal(lin, vg.occupied_ids)
    assert (np.diff(vg.occupied_ids) > 0).all()  # sorted by linear id
    assert vg.occupancy[tuple(vg.occupied.T)].all() and vg.occupancy.sum() == N
    assert vg.index_of.dtype == np.int32 and vg.index_of.shape == (R ** 3,)
    np.testing.assert_array_equal(vg.index_of[vg.occupied_ids], np.arange(N))
    assert (vg.index_of >= 0).sum() == N
    assert vg.tri_offsets.shape == (N + 1,) and vg.tri_offsets[0] == 0
    assert vg.tri_offsets[-1] == vg.tri_ids.size
    assert (np.diff(vg.tri_offsets) > 0).all()  # shell voxels all hold a triangle
    for i in range(N):
        t = vg.triangles_of(i)
        assert (np.diff(t) > 0).all()
    assert vg.voxel_size == 1.0 / R
    cid = vg.voxel_corner_ids()
    R1 = R + 1
    i0 = vg.occupied[:, 0].astype(np.int64)
    np.testing.assert_array_equal(cid[:, 0], (i0 * R1 + vg.occupied[:, 1]) * R1 + vg.occupied[:, 2])
    np.testing.assert_array_equal(cid[:, 7] - cid[:, 0], R1 * R1 + R1 + 1)


def test_accepts_mesh_objects_and_tuples():
    R = 8
    V, F = icosphere(1, R)
    tm = trimesh.Trimesh(V, F, process=False)

    class Duck:
        vertices = V
        faces = F.astype(np.int32)

    a, b, c = voxelize(tm, R), voxelize((V, F), R), voxelize(Duck(), R)
    np.testing.assert_array_equal(a.occupancy, b.occupancy)
    np.testing.assert_array_equal(a.tri_ids, c.tri_ids)


# --------------------------------------------------------------------------- libigl checks

@pytest.mark.parametrize("kind", ["icosphere", "box"])
def test_winding_sign_change_voxels_are_occupied(kind):
    R = 16
    if kind == "icosphere":
        V, F = icosphere(3, R)
    else:
        m = trimesh.creation.box(extents=(0.55, 0.4, 0.7))
        V, F = np.asarray(m.vertices) + 0.5, np.asarray(m.faces)
    vg = voxelize((V, F), R, inside=True)
    ci = vg.corner_inside
    np.testing.assert_array_equal(ci, corner_inside((V, F), R))
    c8 = np.stack([ci[dx:dx + R, dy:dy + R, dz:dz + R]
                   for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)], axis=0)
    change = c8.any(axis=0) & ~c8.all(axis=0)
    assert change.sum() > 50
    # A sign change between two corners of a voxel means the surface crosses that closed
    # box, so the set is a subset of the occupancy; allowed misses: 0 (fast winding number
    # is accurate to well under 0.5 at corners on this mesh, and a corner exactly on the
    # surface puts the surface in the voxel anyway).
    missed = change & ~vg.occupancy
    assert missed.sum() == 0, np.argwhere(missed)[:5]
    assert ci.any() and not ci.all()


def test_solid_fills_interior():
    R = 16
    V, F = icosphere(3, R)
    shell = voxelize((V, F), R)
    solid = voxelize((V, F), R, solid=True)
    assert solid.solid and not shell.solid
    assert (solid.occupancy >= shell.occupancy).all()
    g = (np.arange(R) + 0.5) / R
    C = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1)
    r = np.linalg.norm(C - 0.5, axis=-1)
    radius = np.linalg.norm(V - 0.5, axis=1).max()
    # centres well inside the sphere (the icosphere's inscribed radius is > 0.95 of its
    # circumradius at 3 subdivisions) are filled; well outside are empty
    assert solid.occupancy[r < 0.9 * radius].all()
    assert not solid.occupancy[r > radius + 1.0 / R * np.sqrt(3)].any()
    added = solid.occupancy & ~shell.occupancy
    assert added.sum() > 100
    idx = solid.index_of[np.flatnonzero(added.ravel())]
    assert (solid.tri_offsets[idx + 1] == solid.tri_offsets[idx]).all()  # empty lists
    w = winding_number((V, F), np.array([[0.5, 0.5, 0.5], [0.01, 0.01, 0.01]]))
    # exact values are 1 and 0; libigl's *fast* winding number uses a far-field expansion
    # (measured error 1.2e-3 at the centre here), so 1e-2, still far from the 0.5 threshold
    assert abs(w[0] - 1) < 1e-2 and abs(w[1]) < 1e-2


# --------------------------------------------------------------------------- errors

def test_errors_are_clear():
    V, F = icosphere(1, 8)
    with pytest.raises(ValueError, match="outside the rest cube"):
        voxelize((V + 0.2, F), 8)
    with pytest.raises(ValueError, match="resolution must be >= 1"):
        voxelize((V, F), 0)
    with pytest.raises(TypeError, match="resolution must be an int"):
        voxelize((V, F), 8.0)
    with pytest.raises(ValueError, match="empty"):
        voxelize((np.zeros((0, 3)), np.zeros((0, 3), int)), 8)
    with pytest.raises(ValueError, match="empty"):
        voxelize((V, np.zeros((0, 3), int)), 8)
    with pytest.raises(ValueError, match="face indices"):
        voxelize((V, F + len(V)), 8)
    Vn = V.copy()
    Vn[3, 1] = np.nan
    with pytest.raises(ValueError, match="not finite"):
        voxelize((Vn, F), 8)
    with pytest.raises(ValueError, match="shape"):
        voxelize((V[:, :2], F), 8)
    with pytest.raises(ValueError, match="eps"):
        voxelize((V, F), 8, eps=-1.0)
    with pytest.raises(TypeError, match="mesh"):
        voxelize("bunny", 8)


# --------------------------------------------------------------------------- serialization

def test_to_dict_round_trip(tmp_path):
    R = 12
    V, F = icosphere(2, R)
    vg = voxelize((V, F), R, inside=True)
    d = vg.to_dict()
    assert d["occupancy_bits"].dtype == np.uint8 and d["occupancy_bits"].size == (R ** 3 + 7) // 8
    np.savez(tmp_path / "g.npz", **d)
    with np.load(tmp_path / "g.npz") as z:
        back = VoxelGrid.from_dict(dict(z))
    for name in ("occupancy", "occupied", "occupied_ids", "index_of", "tri_offsets",
                 "tri_ids", "corner_inside"):
        np.testing.assert_array_equal(getattr(back, name), getattr(vg, name), err_msg=name)
    assert back.resolution == R and back.eps == vg.eps and back.n_triangles == len(F)
    lite = VoxelGrid.from_dict(vg.to_dict(include_triangles=False))
    assert lite.tri_offsets is None and lite.tri_ids is None
    np.testing.assert_array_equal(lite.occupancy, vg.occupancy)
    with pytest.raises(ValueError, match="no triangle lists"):
        lite.triangles_of(0)
    bad = dict(d)
    bad["occupancy_bits"] = d["occupancy_bits"][:-1]
    with pytest.raises(ValueError, match="occupancy_bits"):
        VoxelGrid.from_dict(bad)
    expect = (vg.occupancy.nbytes + vg.occupied.nbytes + vg.occupied_ids.nbytes
              + vg.index_of.nbytes + vg.tri_offsets.nbytes + vg.tri_ids.nbytes
              + vg.corner_inside.nbytes)
    assert vg.nbytes == expect
    assert lite.nbytes == expect - vg.tri_offsets.nbytes - vg.tri_ids.nbytes
