"""DeformedGrid: watertight shared faces, outward rest orientation, AABBs, trilinear
Jacobians (finite differences, identity, affine), normals, inversion, poses, errors."""
import numpy as np
import pytest
import trimesh

from nif_cl.geometry.grid import FACE_NORMALS, DeformedGrid, InvertedVoxelsError
from nif_cl.geometry.voxelize import voxelize


# --------------------------------------------------------------------------- test deformations

class Identity:
    def forward(self, x, theta):
        return np.array(x, dtype=np.float64)

    def jacobian(self, x, theta):
        x = np.asarray(x, dtype=np.float64)
        return np.broadcast_to(np.eye(3), x.shape + (3,)).copy()


class Affine:
    def __init__(self, A, b):
        self.A, self.b = np.asarray(A, float), np.asarray(b, float)

    def forward(self, x, theta):
        return np.asarray(x, float) @ self.A.T + self.b

    def jacobian(self, x, theta):
        x = np.asarray(x, dtype=np.float64)
        return np.broadcast_to(self.A, x.shape + (3,)).copy()


class TwistZ:
    """Rotate about the vertical axis through (0.5, 0.5) by theta[0] * (z - 0.5)."""
    parameters = ("angle",)

    def forward(self, x, theta):
        x = np.asarray(x, float)
        a = theta[0] * (x[..., 2] - 0.5)
        c, s = np.cos(a), np.sin(a)
        px, py = x[..., 0] - 0.5, x[..., 1] - 0.5
        return np.stack([0.5 + c * px - s * py, 0.5 + s * px + c * py, x[..., 2]], axis=-1)

    def jacobian(self, x, theta):
        x = np.asarray(x, float)
        a = theta[0] * (x[..., 2] - 0.5)
        c, s = np.cos(a), np.sin(a)
        px, py = x[..., 0] - 0.5, x[..., 1] - 0.5
        J = np.zeros(x.shape + (3,))
        J[..., 0, 0], J[..., 0, 1] = c, -s
        J[..., 1, 0], J[..., 1, 1] = s, c
        J[..., 0, 2] = theta[0] * (-s * px - c * py)
        J[..., 1, 2] = theta[0] * (c * px - s * py)
        J[..., 2, 2] = 1.0
        return J


class BendY:
    """Bend the x axis into an arc of curvature theta[0] in the x–z plane."""

    def forward(self, x, theta):
        x = np.asarray(x, float)
        k = theta[0]
        phi = k * (x[..., 0] - 0.5)
        r = 1.0 / k - (x[..., 2] - 0.5)
        return np.stack([0.5 + r * np.sin(phi), x[..., 1],
                         0.5 + 1.0 / k - r * np.cos(phi)], axis=-1)

    def jacobian(self, x, theta):
        x = np.asarray(x, float)
        k = theta[0]
        phi = k * (x[..., 0] - 0.5)
        r = 1.0 / k - (x[..., 2] - 0.5)
        J = np.zeros(x.shape + (3,))
        J[..., 0, 0], J[..., 0, 2] = r * k * np.cos(phi), -np.sin(phi)
        J[..., 2, 0], J[..., 2, 2] = r * k * np.sin(phi), np.cos(phi)
        J[..., 1, 1] = 1.0
        return J


class MirrorHalf:
    """Folds: x -> x below 0.5, 1 - x above (det J = -1 there)."""

    def forward(self, x, theta):
        x = np.array(x, dtype=np.float64)
        x[..., 0] = np.where(x[..., 0] <= 0.5, x[..., 0], 1.0 - x[..., 0])
        return x

    def jacobian(self, x, theta):
        x = np.asarray(x, float)
        J = np.broadcast_to(np.eye(3), x.shape + (3,)).copy()
        J[..., 0, 0] = np.where(x[..., 0] <= 0.5, 1.0, -1.0)
        return J


class Returns:
    def __init__(self, fn):
        self.fn = fn

    def forward(self, x, theta):
        return self.fn(np.asarray(x, float))

    def jacobian(self, x, theta):
        raise NotImplementedError


def sphere_voxels(R=8, solid=True):
    m = trimesh.creation.icosphere(subdivisions=2)
    V = np.asarray(m.vertices) * (0.5 - 1.0 / R) + 0.5
    return voxelize((V, np.asarray(m.faces)), R, solid=solid)


@pytest.fixture(scope="module")
def vox():
    return sphere_voxels(8)


POSES = {"twist": (TwistZ(), [1.3]), "bend": (BendY(), [1.5])}


# --------------------------------------------------------------------------- topology

def test_rest_triangles_are_outward_and_split_on_min_corner(vox):
    g = DeformedGrid(vox, Identity(), [0.0])
    N, R = g.n_occupied, vox.resolution
    T = g.rest_face_triangles  # (N,12,3,3)
    n = np.cross(T[:, :, 1] - T[:, :, 0], T[:, :, 2] - T[:, :, 0])
    expect = np.repeat(FACE_NORMALS, 2, axis=0)[None] * (0.5 / R ** 2) * 2  # |n| = 2*area
    # rest corners are i/R in float64; differences and products round at ~1e-17
    np.testing.assert_allclose(n, np.broadcast_to(expect, n.shape), rtol=0, atol=1e-14)
    fc = g.face_corner_ids.reshape(N, 6, 2, 3)
    for f in range(6):
        quad = np.sort(np.concatenate([fc[:, f, 0], fc[:, f, 1]], axis=1), axis=1)
        ids = np.unique(quad[0])
        assert ids.size == 4
        lo, hi = quad.min(axis=1), quad.max(axis=1)
        # both triangles contain the face's smallest and largest global corner ids
        for t in range(2):
            assert (fc[:, f, t] == lo[:, None]).any(axis=1).all()
            assert (fc[:, f, t] == hi[:, None]).any(axis=1).all()
            assert fc[:, f, t, 0].tolist() == lo.tolist()  # q0 first
    # the 4 corners of face f are the local corners with the face's fixed coordinate
    corners = vox.voxel_corner_ids()
    for f in range(6):
        axis, side = f // 2, f % 2
        local = [c for c in range(8) if ((c >> axis) & 1) == side]
        want = np.sort(corners[:, local], axis=1)
        got = np.sort(np.stack([np.unique(r) for r in fc[:, f].reshape(N, 6)]), axis=1)
        np.testing.assert_array_equal(got, want)


def test_face_neighbors(vox):
    g = DeformedGrid(vox, Identity(), [0.0])
    where = {tuple(v): i for i, v in enumerate(vox.occupied.tolist())}
    for i, v in enumerate(vox.occupied.tolist()):
        for f in range(6):
            q = list(v)
            q[f // 2] += -1 if f % 2 == 0 else 1
            assert g.face_neighbors[i, f] == where.get(tuple(q), -1)
    assert (g.face_neighbors >= 0).sum() > 100


@pytest.mark.parametrize("pose", sorted(POSES))
def test_shared_faces_are_bit_identical(vox, pose):
    d, theta = POSES[pose]
    g = DeformedGrid(vox, d, theta)
    nshared = 0
    for i in range(g.n_occupied):
        for f in range(6):
            j = g.face_neighbors[i, f]
            if j < 0:
                continue
            a = g.face_corner_ids[i, 2 * f:2 * f + 2]
            b = g.face_corner_ids[j, 2 * (f ^ 1):2 * (f ^ 1) + 2]
            ka = sorted(tuple(sorted(t)) for t in a.tolist())
            kb = sorted(tuple(sorted(t)) for t in b.tolist())
            assert ka == kb, (i, f, j)
            # same float32 coordinates, bit for bit, once each triangle's vertices are put
            # in global-id order and the two triangles are matched by their ids
            pa = {tuple(sorted(t)): g.corners_f32[np.sort(t)].tobytes() for t in a.tolist()}
            pb = {tuple(sorted(t)): g.corners_f32[np.sort(t)].tobytes() for t in b.tolist()}
            assert pa == pb
            nshared += 1
    assert nshared > 200
    # the deformed face triangles really moved
    assert np.abs(g.corners - g.rest_corners).max() > 0.05
    assert g.corners_f32.dtype == np.float32 and g.corners_f32.flags.c_contiguous


@pytest.mark.parametrize("pose", sorted(POSES))
def test_aabbs_bound_all_face_triangles(vox, pose):
    d, theta = POSES[pose]
    g = DeformedGrid(vox, d, theta)
    T = g.face_triangles()
    tmin, tmax = T.min(axis=(1, 2)), T.max(axis=(1, 2))
    assert (g.lowers <= tmin).all() and (g.uppers >= tmax).all()
    # the 12 triangles use all 8 corners, so the bounds are attained exactly
    np.testing.assert_array_equal(g.lowers, tmin)
    np.testing.assert_array_equal(g.uppers, tmax)
    T32 = g.face_triangles(np.float32)
    assert T32.dtype == np.float32
    np.testing.assert_array_equal(T32, T.astype(np.float32))


# --------------------------------------------------------------------------- Jacobians

@pytest.mark.parametrize("pose", sorted(POSES))
def test_jacobian_matches_central_differences(vox, pose):
    d, theta = POSES[pose]
    g = DeformedGrid(vox, d, theta)
    rng = np.random.default_rng(11)
    n = 200
    occ = rng.integers(0, g.n_occupied, n)
    uvw = rng.uniform(0.05, 0.95, (n, 3))
    J = g.jacobian(occ, uvw)
    delta = 1e-4  # local units; rest step is delta / R
    fd = np.empty_like(J)
    for a in range(3):
        e = np.zeros(3)
        e[a] = delta
        fd[:, :, a] = (g.point(occ, uvw + e) - g.point(occ, uvw - e)) / (2 * delta / g.resolution)
    # the trilinear map is affine along each local axis, so the central difference is exact
    # up to rounding: ~1e-16 * |X| / (delta/R) ~ 1e-11 relative to |J| ~ 1
    np.testing.assert_allclose(J, fd, rtol=0, atol=1e-9)
    # and the corner determinants equal det(jacobian) at the 8 corners
    uvw_c = np.array([[c & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], float)
    i = 5
    Jc = g.jacobian(np.full(8, i), uvw_c)
    np.testing.assert_allclose(g.corner_det[i], np.linalg.det(Jc), rtol=1e-12)


def test_identity_gives_unit_jacobian(vox):
    g = DeformedGrid(vox, Identity(), [0.0])
    rng = np.random.default_rng(3)
    occ = rng.integers(0, g.n_occupied, 100)
    J = g.jacobian(occ, rng.uniform(size=(100, 3)))
    # rest corners are i/R, differences times R round at ~1e-15
    np.testing.assert_allclose(J, np.broadcast_to(np.eye(3), J.shape), atol=1e-12)
    np.testing.assert_allclose(g.corner_det, 1.0, atol=1e-12)
    assert not g.inverted.any()
    np.testing.assert_array_equal(g.corners, g.rest_corners)


def test_affine_jacobian_det_and_normals(vox):
    A = np.array([[1.2, 0.3, -0.1], [0.05, 0.8, 0.2], [0.1, -0.2, 1.5]])
    g = DeformedGrid(vox, Affine(A, [0.1, -0.2, 0.3]), [0.0])
    rng = np.random.default_rng(4)
    occ = rng.integers(0, g.n_occupied, 50)
    uvw = rng.uniform(size=(50, 3))
    # a trilinear interpolation of an affine map is that map: exact up to rounding (~1e-15)
    np.testing.assert_allclose(g.jacobian(occ, uvw), np.broadcast_to(A, (50, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(g.corner_det, np.linalg.det(A), rtol=1e-12)
    n = rng.normal(size=(50, 3))
    m = np.linalg.solve(A.T, n.T).T
    m /= np.linalg.norm(m, axis=1, keepdims=True)
    np.testing.assert_allclose(g.inverse_transpose_normal(occ, uvw, n), m, atol=1e-12)


def test_normals_stay_perpendicular_to_mapped_tangents(vox):
    d, theta = POSES["twist"]
    g = DeformedGrid(vox, d, theta)
    rng = np.random.default_rng(5)
    occ = rng.integers(0, g.n_occupied, 100)
    uvw = rng.uniform(size=(100, 3))
    n = rng.normal(size=(100, 3))
    t = np.cross(n, rng.normal(size=(100, 3)))  # tangent: t . n = 0
    m = g.inverse_transpose_normal(occ, uvw, n)
    Jt = np.einsum("nij,nj->ni", g.jacobian(occ, uvw), t)
    # (J t) . (J^-T n) = t . n = 0; rounding of a 3x3 solve ~1e-15 relative
    np.testing.assert_allclose(np.einsum("ni,ni->n", Jt, m) / np.linalg.norm(Jt, axis=1),
                               0.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(m, axis=1), 1.0, rtol=1e-14)


def test_trilinear_jacobian_converges_to_deformation_jacobian():
    d, theta = POSES["twist"]
    errs = []
    for R in (8, 16, 32):
        g = DeformedGrid(sphere_voxels(R, solid=False), d, theta)
        centres = (g.voxels.occupied + 0.5) / R
        J = g.jacobian(np.arange(g.n_occupied), np.full((g.n_occupied, 3), 0.5))
        errs.append(np.abs(J - d.jacobian(centres, theta)).max())
    # at a voxel centre the trilinear Jacobian is a central difference: error O(h^2)
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 0.3 * errs[1] and errs[1] < 0.3 * errs[0]  # ratio ~1/4 for O(h^2)


def test_rest_point_inverts_the_trilinear_map(vox):
    d, theta = POSES["bend"]
    g = DeformedGrid(vox, d, theta)
    rng = np.random.default_rng(6)
    occ = rng.integers(0, g.n_occupied, 64)
    uvw = rng.uniform(size=(64, 3))
    x = g.point(occ, uvw)
    r, u = g.rest_point(occ, x)
    # Newton converges quadratically to ~1e-16; 1e-10 leaves room for conditioning
    np.testing.assert_allclose(u, uvw, atol=1e-10)
    np.testing.assert_allclose(r, (vox.occupied[occ] + uvw) / vox.resolution, atol=1e-10)


# --------------------------------------------------------------------------- inversion

def test_folding_pose_raises_with_count_and_where(vox):
    R = vox.resolution
    n_expect = int((vox.occupied[:, 0] >= R // 2).sum())
    assert n_expect > 0
    with pytest.raises(InvertedVoxelsError) as ei:
        DeformedGrid(vox, MirrorHalf(), [0.25])
    e = ei.value
    assert isinstance(e, ValueError)
    assert e.count == n_expect
    assert f"{n_expect} of {vox.n_occupied} occupied voxels are inverted" in str(e)
    assert "theta=[0.25]" in str(e)
    first = tuple(int(a) for a in e.voxels[0])
    assert str(first) in str(e) and first[0] >= R // 2
    g = DeformedGrid(vox, MirrorHalf(), [0.25], allow_inverted=True)
    np.testing.assert_array_equal(g.inverted, vox.occupied[:, 0] >= R // 2)
    assert (g.corner_det[g.inverted] < 0).all() and (g.corner_det[~g.inverted] > 0).all()


def test_refit_with_pose_and_batches(vox):
    d = TwistZ()
    g = DeformedGrid(vox, d, [0.5])
    h = g.with_pose([1.1])
    fresh = DeformedGrid(vox, d, [1.1])
    for name in ("corners", "corners_f32", "lowers", "uppers", "corner_det", "inverted"):
        np.testing.assert_array_equal(getattr(h, name), getattr(fresh, name), err_msg=name)
    assert h.face_corner_ids is g.face_corner_ids  # topology shared, not recomputed
    np.testing.assert_array_equal(g.theta, [0.5])
    g.refit([1.1])
    np.testing.assert_array_equal(g.corners, fresh.corners)
    B = g.corners_for_poses(np.array([[0.2], [0.9]]))
    assert B.shape == (2, (vox.resolution + 1) ** 3, 3)
    np.testing.assert_array_equal(B[1], d.forward(g.rest_corners, np.array([0.9])))
    # a failed refit keeps the previous pose
    strict = DeformedGrid(vox, TwistZ(), [0.3])
    strict.deformation = MirrorHalf()  # swap to a folding map: refit must refuse
    before = strict.corners.copy()
    with pytest.raises(InvertedVoxelsError):
        strict.refit([0.0])
    np.testing.assert_array_equal(strict.corners, before)


# --------------------------------------------------------------------------- errors

def test_errors_are_clear(vox):
    with pytest.raises(ValueError, match="1-D pose"):
        DeformedGrid(vox, Identity(), np.zeros((2, 1)))
    with pytest.raises(ValueError, match="non-finite"):
        DeformedGrid(vox, Identity(), [np.nan])
    with pytest.raises(ValueError, match="1 parameters"):
        DeformedGrid(vox, TwistZ(), [0.1, 0.2])
    with pytest.raises(ValueError, match="non-finite corners"):
        with np.errstate(divide="ignore", invalid="ignore"):
            DeformedGrid(vox, Returns(lambda x: x / (x[:, :1] - 0.5)), [0.0])
    with pytest.raises(ValueError, match="returned shape"):
        DeformedGrid(vox, Returns(lambda x: x[:, :2]), [0.0])
    with pytest.raises(TypeError, match="forward"):
        DeformedGrid(vox, object(), [0.0])
    g = DeformedGrid(vox, Identity(), [0.0])
    with pytest.raises(IndexError):
        g.jacobian([g.n_occupied], [[0.5, 0.5, 0.5]])
    with pytest.raises(ValueError, match="rows"):
        g.jacobian([0, 1], np.zeros((3, 3)))
