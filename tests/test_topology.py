"""VoxelTopology (issue 12): one voxel-hexahedron topology for DeformedGrid and Traverser.

Face neighbours against a brute-force dictionary lookup and their symmetry, the compact
corner table, the closed-form corner determinants against ``np.linalg.det`` (random
hexahedra, and DeformedGrid against the ``np.linalg.det`` loop it used before), the shared
arrays of DeformedGrid and Traverser, and the per-VoxelGrid cache."""
import gc
import weakref

import numpy as np
import pytest

from nif_cl.geometry.grid import DeformedGrid, InvertedVoxelsError
from nif_cl.geometry.topology import (CORNER_OFFSETS, FACE_QUADS, VoxelTopology, corner_dets,
                                      inverted_mask)
from nif_cl.geometry.voxelize import VoxelGrid
from nif_cl.rt import traverse as rt_traverse
from nif_cl.rt.traverse import Traverser

EPS = np.finfo(np.float64).eps


def random_grid(R=8, p=0.45, seed=0):
    rng = np.random.default_rng(seed)
    return VoxelGrid(R, rng.random((R, R, R)) < p)


class Jitter:
    """Moves every lattice corner ``(i,j,k)/R`` by its own seeded random offset times
    ``theta[0]`` (in voxel units): strong jitter inverts some voxels, a lookup is exact."""

    def __init__(self, R, seed=1):
        self.R = R
        self.table = np.random.default_rng(seed).uniform(-1, 1, (R + 1,) * 3 + (3,))
        self.parameters = ("amount",)

    def forward(self, x, theta):
        x = np.asarray(x, np.float64)
        ijk = np.rint(x * self.R).astype(np.int64)
        return x + float(np.ravel(theta)[0]) / self.R * self.table[ijk[..., 0], ijk[..., 1],
                                                                    ijk[..., 2]]

    def jacobian(self, x, theta):  # only its presence is checked by DeformedGrid
        raise NotImplementedError


def old_corner_dets(C, R):
    """DeformedGrid's determinant before issue 12: np.linalg.det of ``R·[e_u e_v e_w]``
    per corner, and the Hadamard bound ``|e_u||e_v||e_w|·R^3`` of each."""
    dets = np.empty(C.shape[:2], dtype=np.float64)
    bound = np.empty(C.shape[:2], dtype=np.float64)
    for c in range(8):
        cols = []
        for a in range(3):
            bit = 1 << a
            cols.append(C[:, c] - C[:, c ^ bit] if c & bit else C[:, c ^ bit] - C[:, c])
        J = np.stack(cols, axis=-1) * R
        dets[:, c] = np.linalg.det(J)
        bound[:, c] = np.prod(np.linalg.norm(J, axis=1), axis=-1)
    return dets, bound


# --------------------------------------------------------------------------- neighbours

@pytest.mark.parametrize("seed", [0, 1])
def test_neighbors_match_brute_force_and_are_symmetric(seed):
    vox = random_grid(R=9, seed=seed)
    topo = VoxelTopology(vox)
    nb = topo.face_neighbors
    assert nb.shape == (vox.n_occupied, 6) and nb.dtype == np.int32
    where = {tuple(v): i for i, v in enumerate(vox.occupied.tolist())}
    for i, v in enumerate(vox.occupied.tolist()):
        for f in range(6):
            q = list(v)
            q[f // 2] += -1 if f % 2 == 0 else 1
            assert nb[i, f] == where.get(tuple(q), -1), (i, f)
    assert 100 < (nb >= 0).sum() < nb.size  # both kinds of faces occur
    # face f of a is face f^1 of b
    a, f = np.nonzero(nb >= 0)
    b = nb[a, f]
    np.testing.assert_array_equal(nb[b, f ^ 1], a)


def test_compact_corner_table_and_occ4():
    vox = random_grid(seed=2)
    topo = VoxelTopology(vox)
    R = vox.resolution
    np.testing.assert_array_equal(topo.corner_ids, vox.voxel_corner_ids())
    assert topo.cids.dtype == np.int32 and topo.cids.shape == (vox.n_occupied, 8)
    np.testing.assert_array_equal(topo.used_corner_ids[topo.cids], topo.corner_ids)
    np.testing.assert_array_equal(topo.used_corner_ids, np.unique(vox.voxel_corner_ids()))
    assert topo.n_corners == topo.used_corner_ids.size
    # the compact rest corners are the lattice's, bit for bit
    np.testing.assert_array_equal(topo.used_rest_corners,
                                  topo.rest_corners[topo.used_corner_ids])
    assert topo.rest_corners.shape == ((R + 1) ** 3, 3)
    np.testing.assert_array_equal(topo.rest_corners[topo.corner_ids] * R,
                                  vox.occupied[:, None, :] + CORNER_OFFSETS[None])
    np.testing.assert_array_equal(topo.occ4[:, :3], vox.occupied)
    assert topo.occ4.dtype == np.int32 and (topo.occ4[:, 3] == 0).all()
    # face triangles: the corners of face f's quad, starting at its smallest global id
    fc = topo.face_corner_ids.reshape(-1, 6, 2, 3)
    quads = topo.corner_ids[:, FACE_QUADS]
    np.testing.assert_array_equal(fc[:, :, 0, 0], quads.min(axis=2))
    assert (fc[..., None] == quads[:, :, None, None, :]).any(-1).all()  # corners of the quad
    both = np.sort(fc.reshape(-1, 6, 6), axis=2)
    assert (1 + (np.diff(both, axis=2) != 0).sum(axis=2) == 4).all()  # all 4 of them
    for name in ("occupied", "corner_ids", "used_corner_ids", "cids", "used_rest_corners",
                 "face_neighbors", "occ4", "rest_corners", "face_corner_ids"):
        assert not getattr(topo, name).flags.writeable, name


# --------------------------------------------------------------------------- determinants

def test_corner_dets_match_linalg_det_on_random_hexahedra():
    rng = np.random.default_rng(3)
    R, n = 16, 4000
    # voxels of a resolution-16 lattice with every corner moved up to 0.45 voxel: mostly
    # positive determinants, a few percent inverted
    C8 = (rng.integers(0, R, (n, 1, 3)) + CORNER_OFFSETS[None]
          + rng.uniform(-0.45, 0.45, (n, 8, 3))) / R
    ref, bound = old_corner_dets(C8, R)
    got = corner_dets(C8, R)
    assert got.shape == (n, 8)
    assert 0 < (ref <= 0).mean() < 0.2
    # both are backward-stable evaluations of a 3x3 determinant: each is within a few eps of
    # the Hadamard bound |u||v||w| (measured: 3 eps at most); 64 eps leaves room
    assert (np.abs(got - ref) <= 64 * EPS * bound).all()
    # leading batch dimensions and the mask
    got2 = corner_dets(C8.reshape(2, n // 2, 8, 3), R)
    np.testing.assert_array_equal(got2.reshape(n, 8), got)
    np.testing.assert_array_equal(inverted_mask(got), (got <= 0).any(axis=1))


@pytest.mark.parametrize("amount", [0.0, 0.3, 0.8])
def test_deformed_grid_dets_and_inversion_match_the_old_linalg_loop(amount):
    vox = random_grid(seed=4)
    R = vox.resolution
    d = Jitter(R, seed=5)
    g = DeformedGrid(vox, d, [amount], allow_inverted=True)
    ref, bound = old_corner_dets(g.corners[g.corner_ids], R)
    # relative to each corner's Hadamard bound (it is the scale of the rounding of either
    # evaluation; a plain relative 1e-12 would fail only where det is ~0 by cancellation)
    tol = 1e-12 * bound
    assert (np.abs(g.corner_det - ref) <= tol).all()
    # the masks agree exactly; meaningful because no determinant is within tol of 0
    assert (np.abs(ref) > tol).all()
    np.testing.assert_array_equal(g.inverted, (ref <= 0).any(axis=1))
    if amount == 0.0:
        # undeformed: every determinant is 1 (edges 1/R times R), up to rounding of i/R
        np.testing.assert_allclose(g.corner_det, 1.0, rtol=0, atol=1e-13)
    if amount == 0.8:
        assert 0 < g.inverted.sum() < g.n_occupied
        with pytest.raises(InvertedVoxelsError) as ei:
            DeformedGrid(vox, d, [amount])
        assert ei.value.count == int(g.inverted.sum())


# --------------------------------------------------------------------------- sharing

def test_deformed_grid_and_traverser_share_one_topology():
    vox = random_grid(seed=6)
    R = vox.resolution
    d = Jitter(R, seed=7)
    g = DeformedGrid(vox, d, [0.8], allow_inverted=True)
    tr = Traverser(vox, allow_inverted=True)
    topo = VoxelTopology.of(vox)
    assert g.topology is topo and tr.topology is topo
    assert g.with_pose([0.1]).topology is topo
    assert g.face_neighbors is topo.face_neighbors and tr.face_neighbors is topo.face_neighbors
    assert g.corner_ids is topo.corner_ids and g.face_corner_ids is topo.face_corner_ids
    assert g.rest_corners is topo.rest_corners
    assert tr.cids is topo.cids and tr.rest_corners is topo.used_rest_corners
    # a Traverser made from the DeformedGrid takes its voxels and topology
    tr2 = Traverser(g, allow_inverted=True)
    assert tr2.topology is g.topology and tr2.voxels is vox
    # the same determinant rule on both sides: set_poses (compact corners, float64) and
    # set_grids (the grid's float32 corners) flag exactly the grid's inverted voxels
    tr.set_poses(d, np.array([[0.8]]))
    np.testing.assert_array_equal(tr.inverted[0], g.inverted)
    np.testing.assert_array_equal(tr.inverted_counts, [g.inverted.sum()])
    tr2.set_grids([g])
    np.testing.assert_array_equal(tr2.inverted[0], g.inverted)
    # the compact and the lattice tables pick the same voxel corners
    Xc = d.forward(topo.used_rest_corners, [0.8])
    np.testing.assert_array_equal(topo.voxel_corners(Xc), g.voxel_corners)
    np.testing.assert_array_equal(topo.corner_dets(Xc), g.corner_det)
    np.testing.assert_array_equal(topo.inverted(Xc), g.inverted)
    # the re-export keeps old imports working
    assert rt_traverse.corner_dets is corner_dets


def test_cache_is_per_grid_checked_and_weak():
    vox = random_grid(seed=8)
    t1 = VoxelTopology.of(vox)
    assert VoxelTopology.of(vox) is t1
    twin = VoxelGrid(vox.resolution, vox.occupancy)
    t2 = VoxelTopology.of(twin)
    assert t2 is not t1
    np.testing.assert_array_equal(t2.face_neighbors, t1.face_neighbors)
    # a grid whose occupied voxels changed gets a new topology (not a stale one)
    other = random_grid(seed=9)
    vox.occupied, vox.index_of = other.occupied, other.index_of
    t3 = VoxelTopology.of(vox)
    assert t3 is not t1 and t3.n_occupied == other.n_occupied
    np.testing.assert_array_equal(t3.face_neighbors, VoxelTopology(other).face_neighbors)
    # the cache does not keep grids alive
    ref = weakref.ref(twin)
    del twin, t2
    gc.collect()
    assert ref() is None
    with pytest.raises(ValueError, match="VoxelTopology of these voxels"):
        DeformedGrid(other, Jitter(other.resolution), [0.0], topology=t1)
