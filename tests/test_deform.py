"""Tests for nif_cl.geometry.deform (host-side float64 deformations; no OpenCL involved).

Every random draw is seeded.  Points are uniform in the rest cube, poses are drawn from each
family's parameter box with ``sample``.
"""
import json
import math

import numpy as np
import pytest

from nif_cl.geometry.deform import (
    FAMILIES,
    Bend,
    Compose,
    Deformation,
    DeformationInverseError,
    Identity,
    LinearBlendSkinning,
    Parameter,
    SineWave,
    Stretch,
    Taper,
    Twist,
    deformation_from_json,
)

# --------------------------------------------------------------------------------------
# the instances under test
# --------------------------------------------------------------------------------------
CASES = {
    "identity": lambda: Identity(),
    "twist": lambda: Twist(),
    "twist_x_offcentre": lambda: Twist(axis="x", center=(0.4, 0.55, 0.6), max_angle=2.0),
    "bend": lambda: Bend(),
    "bend_x_toward_y": lambda: Bend(axis="x", direction="y", center=(0.5, 0.45, 0.5), length=1.3),
    "taper": lambda: Taper(),
    "taper_y": lambda: Taper(axis="y", center=(0.5, 0.6, 0.5)),
    "stretch": lambda: Stretch(),
    "stretch_volume": lambda: Stretch(axis="x", volume_preserving=True),
    "sine": lambda: SineWave(),
    "sine_same_axis": lambda: SineWave(axis="y", drive_axis="y", frequency=1.5,
                                       max_amplitude=0.08),
    "lbs": lambda: LinearBlendSkinning(),
    # bbw weights are sharper along the bones: fold-free up to ±45° on the cube (measured),
    # so this instance uses that box.
    "lbs_bbw": lambda: LinearBlendSkinning(weights="bbw", max_angle=math.pi / 4),
    "compose_twist_bend": lambda: Compose(Twist(), Bend()),
    "compose_taper_lbs_sine": lambda: Compose(Taper(), LinearBlendSkinning(),
                                              SineWave(axis="z", drive_axis="z")),
}
NAMES = list(CASES)
# Families whose default box may fold the unit cube (documented in Bend's docstring:
# fold-free only while angle·|d| < 1, i.e. below ~115° for the whole cube).
MAY_FOLD = {"bend", "bend_x_toward_y", "compose_twist_bend"}


def make(name):
    return CASES[name]()


def cube_points(n, seed):
    return np.random.default_rng(seed).uniform(0.0, 1.0, (n, 3))


def fd_jacobian(d, x, theta, h):
    """Central differences, column j = (f(x + h e_j) − f(x − h e_j)) / 2h."""
    cols = []
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        cols.append((d.forward(x + e, theta) - d.forward(x - e, theta)) / (2 * h))
    return np.stack(cols, axis=-1)


# --------------------------------------------------------------------------------------
# inverse ∘ forward
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_inverse_of_forward_batched(name):
    d = make(name)
    rng = np.random.default_rng(1000 + NAMES.index(name))
    x = rng.uniform(0.0, 1.0, (400, 3))
    theta = d.sample(6, rng)
    y = d.forward(x, theta)
    assert y.shape == (6, 400, 3)
    xr = d.inverse(y, theta)
    assert xr.shape == (6, 400, 3)
    folded = d.is_inverted(x, theta)
    if name in MAY_FOLD:
        # A folded point's image has another preimage on the unfolded branch, which is the
        # one the inverse returns; compare only where the map does not fold.
        assert folded.mean() < 0.25
    else:
        assert not folded.any(), "the default parameter box should not fold the cube"
    err = np.abs(xr - x[None]).max(axis=-1)[~folded]
    # 1e-8: Newton stops at |f(x) − y|∞ ≤ 1e-10·(1 + |y|∞) ≤ 2.5e-10 here, and the
    # rest-space error is that residual times |J⁻¹|∞, measured ≤ 4.3 on these samples for the
    # Newton families (sine on its own axis, LBS, their compose): ≤ ~1e-9.  Closed forms
    # are at round-off (≤ 2e-12 measured, even for Bend near its fold where |J⁻¹|∞ ~ 1e3).
    # 1e-8 leaves a margin of ~10x.
    assert err.max() <= 1e-8
    # the per-pose result is the same as inverting one pose at a time
    for b in (0, 5):
        np.testing.assert_allclose(d.inverse(y[b], theta[b]), xr[b], rtol=0, atol=1e-9)


@pytest.mark.parametrize("name", NAMES)
def test_inverse_of_forward_single_pose_any_shape(name):
    d = make(name)
    rng = np.random.default_rng(2000 + NAMES.index(name))
    x = rng.uniform(0.1, 0.9, (4, 5, 3))
    theta = d.sample(1, rng)[0]
    y = d.forward(x, theta)
    assert y.shape == (4, 5, 3)
    ok = ~d.is_inverted(x, theta)
    xr = d.inverse(y, theta)
    # 1e-8: as in the batched test (residual 1e-10 times a modest |J⁻¹|).
    assert np.abs(xr - x).max(axis=-1)[ok].max() <= 1e-8


# --------------------------------------------------------------------------------------
# Jacobians against central finite differences
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_jacobian_matches_finite_differences(name):
    d = make(name)
    rng = np.random.default_rng(3000 + NAMES.index(name))
    x = rng.uniform(0.02, 0.98, (300, 3))
    if "bbw" in name:
        # bbw weights are trilinear per lattice cell (spacing 1/12): the Jacobian jumps on
        # cell faces, so keep the FD stencil (±h) inside one cell.
        frac = (x * 12.0) % 1.0
        x = x[np.all((frac > 1e-4) & (frac < 1 - 1e-4), axis=1)]
    theta = d.sample(4, rng)
    J = d.jacobian(x, theta)
    assert J.shape == (4, x.shape[0], 3, 3)
    h = 1e-6
    Jfd = fd_jacobian(d, x, theta, h)
    # h = 1e-6: truncation h²/6·|f'''| ≤ ~1e-10 (|f'''| ≲ 500 for the sharpest maps here:
    # twist rate 2π at radius 0.7, sine at 2πf = 9.4) and round-off ε·|y|/h ≈ 2e-10; a
    # missing or wrong term is O(0.1–10).  atol 1e-7 sits between the two.
    np.testing.assert_allclose(J, Jfd, rtol=0, atol=1e-7)


def test_lbs_jacobian_needs_the_weight_gradient_term():
    """The FD test above would pass for a rigid map too; check that the weight-gradient
    term is really what makes J right (dropping it gives a clearly wrong Jacobian)."""
    d = LinearBlendSkinning()
    x = cube_points(200, 7)
    theta = np.array([0.3, -0.9, 0.8])
    J = d.jacobian(x, theta)
    R, t = d.bone_transforms(theta[None])
    w = d.bone_weights(x)
    J_rigid_only = np.einsum("nk,kij->nij", w, R[0])
    Jfd = fd_jacobian(d, x, theta, 1e-6)
    # tolerance as in the FD test
    np.testing.assert_allclose(J, Jfd, rtol=0, atol=1e-7)
    assert np.abs(J_rigid_only - Jfd).max() > 1e-2


# --------------------------------------------------------------------------------------
# identity poses
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_identity_pose_is_identity_map(name):
    d = make(name)
    th0 = d.identity_theta()
    assert th0 is not None and th0.shape == (d.P,)
    np.testing.assert_array_equal(th0, d.default_theta())
    x = cube_points(500, 11)
    # 1e-15: the maps are written as x + displacement, so they are exact at the identity;
    # LBS multiplies x by weights summing to 1 within a few ulp (≤ 4.4e-16 at |x| ≤ 1).
    np.testing.assert_allclose(d.forward(x, th0), x, rtol=0, atol=1e-15)
    np.testing.assert_allclose(d.inverse(x, th0), x, rtol=0, atol=1e-15)
    # 1e-13: LBS adds Σ x ⊗ ∇w_b, which cancels to round-off (|∇w| ≲ 10).
    np.testing.assert_allclose(d.jacobian(x, th0), np.broadcast_to(np.eye(3), (500, 3, 3)),
                               rtol=0, atol=1e-13)


def test_nonidentity_poses_do_move_points():
    """Guards the identity test against a family that ignores theta."""
    x = cube_points(100, 12)
    for name in NAMES:
        d = make(name)
        if d.P == 0:
            continue
        theta = d.highs
        assert np.abs(d.forward(x, theta) - x).max() > 1e-2, name


# --------------------------------------------------------------------------------------
# family semantics (formulas in the docstrings)
# --------------------------------------------------------------------------------------
def test_twist_end_faces_turn_by_half_the_angle():
    d = Twist(axis="z", center=(0.5, 0.5, 0.5), max_angle=math.pi)
    assert (d.parameters[0].low, d.parameters[0].high) == (-2 * math.pi, 2 * math.pi)
    theta = np.array([1.2])
    r = np.array([0.3, 0.1])
    for zsign in (-1, 1):
        x = np.array([0.5 + r[0], 0.5 + r[1], 0.5 + 0.5 * zsign])
        phi = zsign * 0.6
        c, s = math.cos(phi), math.sin(phi)
        expect = [0.5 + c * r[0] - s * r[1], 0.5 + s * r[0] + c * r[1], x[2]]
        # 1e-15: a rotation of 0.3-sized offsets, a few ulp
        np.testing.assert_allclose(d.forward(x, theta), expect, rtol=0, atol=1e-15)
    # det J = 1 for any twist
    x = cube_points(100, 13)
    np.testing.assert_allclose(d.det_jacobian(x, [2 * math.pi]), 1.0, rtol=0, atol=1e-12)


def test_bend_centre_line_becomes_an_arc():
    d = Bend(axis="z", direction="x")
    theta = np.array([2.0])  # κ = 2 with length 1
    s = np.linspace(-0.5, 0.5, 11)
    x = np.stack([np.full(11, 0.5), np.full(11, 0.3), 0.5 + s], axis=-1)
    y = d.forward(x, theta)
    centre = np.array([0.5 + 1 / 2.0, 0.3, 0.5])
    # on the arc of radius 1/κ about the centre of curvature (1e-14: round-off)
    np.testing.assert_allclose(np.linalg.norm(y - centre, axis=-1), 0.5, rtol=0, atol=1e-14)
    # unit speed along the bar (arc length preserved), tangent turned by t = κ s
    J = d.jacobian(x, theta)
    tangent = J[..., :, 2]
    np.testing.assert_allclose(np.linalg.norm(tangent, axis=-1), 1.0, rtol=0, atol=1e-14)
    np.testing.assert_allclose(np.arctan2(tangent[:, 0], tangent[:, 2]), 2.0 * s,
                               rtol=0, atol=1e-14)
    # the cube's end faces turn by ±θ/2: total angle across the cube is θ
    assert math.isclose(np.arctan2(tangent[-1, 0], tangent[-1, 2])
                        - np.arctan2(tangent[0, 0], tangent[0, 2]), 2.0, abs_tol=1e-14)
    # the textbook (r − d) form, fine at this angle
    r = 0.5
    dd = x[:, 0] - 0.5
    np.testing.assert_allclose(y[:, 2], 0.5 + (r - dd) * np.sin(2.0 * s), rtol=0, atol=1e-14)
    np.testing.assert_allclose(y[:, 0], 0.5 + r - (r - dd) * np.cos(2.0 * s), rtol=0, atol=1e-14)


def test_bend_small_angles_no_division_by_zero():
    d = Bend()
    x = cube_points(200, 14)
    s = x[:, 2] - 0.5
    dd = x[:, 0] - 0.5
    for k in (1e-300, 1e-12, 1e-7):
        with np.errstate(divide="raise", over="raise", invalid="raise"):  # no 0/0, no inf
            y = d.forward(x, [k])
            J = d.jacobian(x, [k])
            xr = d.inverse(y, [k])
        # first-order expansion y_z = x_z − κ d s, y_x = x_x + κ s²/2: the neglected terms
        # are O(κ² s³) ≤ 2e-16 and y − x carries one ulp of x (1.1e-16), hence 1e-15.
        np.testing.assert_allclose(y[:, 2] - x[:, 2], -k * dd * s, rtol=0, atol=1e-15)
        np.testing.assert_allclose(y[:, 0] - x[:, 0], 0.5 * k * s * s, rtol=0, atol=1e-15)
        # as in the FD test
        np.testing.assert_allclose(J, fd_jacobian(d, x, [k], 1e-6), rtol=0, atol=1e-7)
        # closed-form inverse at round-off (1e-14)
        np.testing.assert_allclose(xr, x, rtol=0, atol=1e-14)


def test_bend_series_match_direct_formulas_near_the_switch():
    from nif_cl.geometry.deform.base import _cos_m1, _one_minus_cos_over_t, _sinc_m1

    # the series branch is |t| < 0.01; there the direct forms are still accurate to
    # ~ε/|value| ≤ 3e-11 relative (values ≥ 4e-6 at |t| ≥ 0.005), and the truncated series
    # to ~1e-17, so rtol 1e-9 checks the series coefficients.
    t = np.array([9.999e-3, -9.5e-3, 7e-3, -5e-3])
    np.testing.assert_allclose(_sinc_m1(t), np.sin(t) / t - 1, rtol=1e-9, atol=0)
    np.testing.assert_allclose(_one_minus_cos_over_t(t), (1 - np.cos(t)) / t, rtol=1e-9, atol=0)
    np.testing.assert_allclose(_cos_m1(t), np.cos(t) - 1, rtol=1e-9, atol=0)
    # and both branches give the same value on either side of the switch (continuity:
    # relative jump ≤ 1e-12, the slope over Δt = 2e-12 being ~1e-10 relative at most)
    for f in (_sinc_m1, _one_minus_cos_over_t):
        a, b = f(np.array([0.01 - 1e-12, 0.01 + 1e-12]))
        assert abs(a - b) <= 1e-9 * abs(a)


def test_bend_exact_identity_at_zero():
    d = Bend()
    x = cube_points(100, 15)
    np.testing.assert_array_equal(d.forward(x, [0.0]), x)
    np.testing.assert_array_equal(d.inverse(x, [0.0]), x)


def test_taper_end_scales_and_box():
    d = Taper(axis="z")
    k = 1.2
    x = np.array([[0.7, 0.4, 1.0], [0.7, 0.4, 0.0]])
    y = d.forward(x, [k])
    # 1e-15: two multiplications of O(1) numbers
    np.testing.assert_allclose(y[0, :2], 0.5 + (1 + k / 2) * (x[0, :2] - 0.5), atol=1e-15)
    np.testing.assert_allclose(y[1, :2], 0.5 + (1 - k / 2) * (x[1, :2] - 0.5), atol=1e-15)
    with pytest.raises(ValueError, match="max_amount"):
        Taper(max_amount=2.0)


def test_stretch_determinants():
    x = cube_points(50, 16)
    # 1e-14: products of three O(1) factors
    np.testing.assert_allclose(Stretch().det_jacobian(x, [1.7]), 1.7, rtol=0, atol=1e-14)
    np.testing.assert_allclose(Stretch(volume_preserving=True).det_jacobian(x, [1.7]), 1.0,
                               rtol=0, atol=1e-14)
    y = Stretch(axis="y", center=(0.5, 0.2, 0.5)).forward(np.array([0.3, 0.7, 0.9]), [2.0])
    np.testing.assert_allclose(y, [0.3, 0.2 + 2.0 * 0.5, 0.9], rtol=0, atol=1e-15)


def test_sine_wave_formula_and_shear():
    d = SineWave(axis="x", drive_axis="z", frequency=2.0)
    x = cube_points(100, 17)
    th = np.array([0.07, 0.4])
    y = d.forward(x, th)
    expect = x.copy()
    expect[:, 0] += 0.07 * np.sin(2 * math.pi * 2.0 * x[:, 2] + 0.4)
    np.testing.assert_allclose(y, expect, rtol=0, atol=1e-16)
    # a shear: det J = 1 whatever the amplitude (1e-14 round-off)
    np.testing.assert_allclose(d.det_jacobian(x, [3.0, 0.4]), 1.0, rtol=0, atol=1e-14)


def test_lbs_single_bone_is_a_rigid_rotation_about_its_head():
    head = np.array([0.2, 0.4, 0.5])
    axis = np.array([1.0, 2.0, 2.0]) / 3.0
    d = LinearBlendSkinning(heads=[head], tails=[[0.8, 0.4, 0.5]], axes=[axis * 3.0])
    ang = 0.7
    x = cube_points(100, 18)
    v = x - head
    # Rodrigues' rotation formula written out independently of the module
    rot = (v * math.cos(ang) + np.cross(axis, v) * math.sin(ang)
           + np.outer(v @ axis, axis) * (1 - math.cos(ang)))
    # 1e-15: one weight (exactly 1) times a rotation, round-off only
    np.testing.assert_allclose(d.forward(x, [ang]), head + rot, rtol=0, atol=1e-15)


def test_lbs_joints_stay_connected_and_weights_are_a_partition():
    d = LinearBlendSkinning()
    theta = np.array([[0.4, -0.9, 1.0], [-1.0, 0.5, -0.2]])
    R, t = d.bone_transforms(theta)
    for b in range(1, 3):
        p = d.parents[b]
        joint = d.heads[b]
        at_child = np.einsum("bij,j->bi", R[:, b], joint) + t[:, b]
        at_parent = np.einsum("bij,j->bi", R[:, p], joint) + t[:, p]
        # 1e-15: the same point through two compositions of rotations
        np.testing.assert_allclose(at_child, at_parent, rtol=0, atol=1e-15)
    w = d.bone_weights(cube_points(1000, 19))
    assert w.shape == (1000, 3) and np.all(w > 0)
    np.testing.assert_allclose(w.sum(-1), 1.0, rtol=0, atol=1e-15)


def test_lbs_bbw_weights():
    d = LinearBlendSkinning(weights="bbw")
    w = d.bone_weights(cube_points(2000, 20))
    assert w.shape == (2000, 3)
    assert np.all(w >= 0) and np.all(w <= 1 + 1e-12)
    # 1e-15: rows renormalized to one, round-off only
    np.testing.assert_allclose(w.sum(-1), 1.0, rtol=0, atol=1e-15)
    # libigl's boundary conditions: 1 on a bone's own lattice vertices, 0 for the others
    on_bones = np.array([[0.5, 0.5, 2 / 12], [0.5, 0.5, 6 / 12], [0.5, 0.5, 10 / 12]])
    np.testing.assert_allclose(d.bone_weights(on_bones), np.eye(3), rtol=0, atol=1e-9)
    # smooth decay away from the bones: a point off the chain mixes bones
    assert 0.2 < d.bone_weights([0.0, 0.0, 0.5])[1] < 0.9
    with pytest.raises(ValueError, match="lattice"):
        LinearBlendSkinning(weights="bbw", bbw_resolution=6)  # steps of 1/5 miss x = 1/2


# --------------------------------------------------------------------------------------
# folding and inverse failures
# --------------------------------------------------------------------------------------
def test_stretch_past_zero_scale_is_inverted():
    d = Stretch()
    x = cube_points(100, 21)
    assert d.is_inverted(x, [-0.5]).all()  # allowed with strict=False: a mirror
    assert not d.is_inverted(x, [0.5]).any()
    with pytest.raises(ValueError, match="'scale'"):
        d.is_inverted(x, [-0.5], strict=True)
    # the mirrored pose is still invertible (closed form)
    np.testing.assert_allclose(d.inverse(d.forward(x, [-0.5]), [-0.5]), x, rtol=0, atol=1e-14)
    with pytest.raises(DeformationInverseError, match="scale is zero"):
        d.inverse(x, [0.0])
    with pytest.raises(ValueError, match="must be > 0"):
        Stretch(volume_preserving=True).forward(x, [-0.5])


def test_extreme_sine_wave_folds_where_predicted():
    d = SineWave(axis="x", drive_axis="x", frequency=1.0)
    th = np.array([0.5, 0.3])  # A·2πf = π > 1: outside the box, folds
    x = cube_points(2000, 22)
    det = d.det_jacobian(x, th)
    analytic = 1 + 0.5 * 2 * math.pi * np.cos(2 * math.pi * x[:, 0] + 0.3)
    np.testing.assert_allclose(det, analytic, rtol=0, atol=1e-14)
    inv = d.is_inverted(x, th)
    assert 0.2 < inv.mean() < 0.6
    np.testing.assert_array_equal(inv, analytic <= 0)
    # inside the default box (A·2πf ≤ 0.63) it never folds
    assert not d.is_inverted(x, d.sample(20, 23)).any()


def test_taper_collapse_plane_has_no_inverse():
    d = Taper()
    y = np.array([[0.3, 0.7, 0.25], [0.3, 0.7, 0.6]])
    # k = 4: σ = 1 + 4·(0.25 − 0.5) = 0 exactly on the plane z = 0.25
    with pytest.raises(DeformationInverseError) as ei:
        d.inverse(y, [4.0])
    assert ei.value.n_failed == 1 and ei.value.n_total == 2
    assert "1 of 2" in str(ei.value)
    assert d.det_jacobian([0.3, 0.7, 0.25], [4.0]) == 0.0
    assert d.is_inverted([0.3, 0.7, 0.25], [4.0])


def test_newton_non_convergence_on_a_folded_lbs_pose_raises():
    # sharp weights and a 90°+90° chain: the inner sides of both joints fold, the map is
    # not injective there and Newton stalls at a fold for some points
    d = LinearBlendSkinning(falloff=0.1, max_angle=math.pi / 2)
    theta = np.array([0.0, math.pi / 2, math.pi / 2])
    g = np.linspace(0.02, 0.98, 12)
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    assert d.is_inverted(x, theta).any()
    y = d.forward(x, theta)
    with pytest.raises(DeformationInverseError) as ei:
        d.inverse(y, theta)
    e = ei.value
    assert 0 < e.n_failed < e.n_total == x.shape[0]
    assert e.worst_residual > 1e-3  # a real stall, not a near miss
    assert f"{e.n_failed} of {e.n_total}" in str(e) and "worst residual" in str(e)


def _line(n):
    return np.stack([np.linspace(-0.5, 1.5, n), np.full(n, 0.5), np.full(n, 0.5)], axis=-1)


def test_damped_newton_converges_on_a_nearly_folding_injective_pose():
    # y_x = x + A sin(6π x + 0.3) with A·2πf = 0.99: still injective (det ≥ 0.01) but
    # undamped Newton overshoots across the near-flat stretches (measured: it fails for
    # 371 of these 4001 points); the backtracking line search must converge for all.
    d = SineWave(axis="x", drive_axis="x", frequency=3.0, max_amplitude=0.05)
    th = np.array([0.99 / (2 * math.pi * 3.0), 0.3])
    y = _line(4001)
    x = d.inverse(y, th)
    # 1e-10·(1 + |y|∞) is the convergence test; |y|∞ ≤ 1.5 here
    assert np.abs(d.forward(x, th) - y).max() <= 2.5e-10
    assert not d.is_inverted(x, th).any()


def test_newton_non_convergence_on_a_folded_sine_pose_raises():
    # A·2πf = 1.9: folded, so f has local extrema where |f(x) − y| has non-zero minima;
    # Newton from x0 = y stalls at one for part of the line (measured: 526 of 4001)
    d = SineWave(axis="x", drive_axis="x")
    th = np.array([0.3, 0.3])
    with pytest.raises(DeformationInverseError) as ei:
        d.inverse(_line(4001), th)
    assert 0 < ei.value.n_failed < 4001 and ei.value.worst_residual > 1e-3


def test_closed_form_verification_rejects_a_wrong_candidate():
    # Bend verifies its closed form with one forward evaluation; the guard itself must
    # raise on a candidate that does not map onto y.
    d = Bend()
    x = cube_points(20, 32)
    th, _ = d.validate_theta([1.0])
    y = d.forward(x, [1.0])[None]
    d._verify(x[None], y, th, 1e-10)  # the true preimage passes
    with pytest.raises(DeformationInverseError, match="20 of 20"):
        d._verify(x[None] + 1e-6, y, th, 1e-10)


def test_newton_budget_and_tolerance_are_enforced():
    d = LinearBlendSkinning()
    x = cube_points(300, 24)
    theta = d.highs
    y = d.forward(x, theta)
    with pytest.raises(DeformationInverseError, match="did not converge in 1 iterations"):
        d.inverse(y, theta, max_iter=1)
    # a tolerance below round-off can never be met: it must raise, not return
    with pytest.raises(DeformationInverseError):
        d.inverse(y, theta, tol=1e-22)
    with pytest.raises(ValueError, match="tol"):
        d.inverse(y, theta, tol=0.0)
    with pytest.raises(ValueError, match="max_iter"):
        d.inverse(y, theta, max_iter=-1)
    # and with the defaults it converges
    assert np.abs(d.inverse(y, theta) - x).max() < 1e-8  # as in the round-trip test


# --------------------------------------------------------------------------------------
# shapes and batches
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["twist", "lbs", "compose_twist_bend", "identity"])
def test_batch_shape_semantics(name):
    d = make(name)
    rng = np.random.default_rng(25)
    x = rng.uniform(0, 1, (7, 3))
    theta = d.sample(4, rng)
    per_pose = np.stack([d.forward(x, theta[b]) for b in range(4)])
    y = d.forward(x, theta)  # shared points
    assert y.shape == (4, 7, 3)
    np.testing.assert_array_equal(y, per_pose)
    xs = rng.uniform(0, 1, (4, 7, 3))  # one point set per pose
    y2 = d.forward(xs, theta)
    assert y2.shape == (4, 7, 3)
    np.testing.assert_array_equal(y2[2], d.forward(xs[2], theta[2]))
    J = d.jacobian(x, theta)
    assert J.shape == (4, 7, 3, 3)
    np.testing.assert_array_equal(J[1], d.jacobian(x, theta[1]))
    assert d.det_jacobian(x, theta).shape == (4, 7)
    assert d.is_inverted(xs, theta).shape == (4, 7)
    # single pose, any leading shape
    x3 = rng.uniform(0, 1, (2, 3, 5, 3))
    y3 = d.forward(x3, theta[0])
    assert y3.shape == (2, 3, 5, 3)
    np.testing.assert_array_equal(y3.reshape(-1, 3), d.forward(x3.reshape(-1, 3), theta[0]))
    assert d.jacobian(x3, theta[0]).shape == (2, 3, 5, 3, 3)
    assert d.forward(np.zeros(3) + 0.5, theta[0]).shape == (3,)
    assert d.inverse(y3, theta[0]).shape == (2, 3, 5, 3)
    assert d.forward(np.zeros((0, 3)), theta).shape == (4, 0, 3)
    # wrong shapes
    with pytest.raises(ValueError, match=r"\(4, N, 3\)"):
        d.forward(rng.uniform(0, 1, (5, 7, 3)), theta)
    with pytest.raises(ValueError, match=r"\(4, N, 3\)"):
        d.forward(np.full(3, 0.5), theta)
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        d.forward(np.zeros((7, 2)), theta[0])
    bad = x.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        d.forward(bad, theta[0])


def test_results_do_not_alias_inputs():
    d = Twist()
    x = cube_points(10, 26)
    x0 = x.copy()
    y = d.forward(x, [1.0])
    y[:] = 0
    d.inverse(x, [1.0])[:] = 0
    np.testing.assert_array_equal(x, x0)
    yi = Identity().forward(x, np.zeros(0))
    yi[:] = 0
    np.testing.assert_array_equal(x, x0)


# --------------------------------------------------------------------------------------
# parameters, sampling, interpolation
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_sample_within_box_and_reproducible(name):
    d = make(name)
    s = d.sample(200, np.random.default_rng(27))
    assert s.shape == (200, d.P)
    assert np.all(s >= d.lows) and np.all(s <= d.highs)
    np.testing.assert_array_equal(s, d.sample(200, 27))  # an int seed is the same generator
    if d.P:
        # the draws spread over the box, not a single point
        assert np.all(s.max(0) - s.min(0) > 0.5 * (d.highs - d.lows))
    with pytest.raises(TypeError):
        d.sample(3, None)


def test_parameter_validation():
    with pytest.raises(ValueError, match="low <= default <= high"):
        Parameter("a", 1.0, 0.0, 0.5)
    with pytest.raises(ValueError, match="finite"):
        Parameter("a", 0.0, float("nan"), 0.0)
    p = Parameter("a", 0, 2, 1)
    with pytest.raises(Exception):
        p.low = 5.0  # frozen


@pytest.mark.parametrize("mode", ["linear", "catmull-rom"])
def test_interpolate_hits_keyframes(mode):
    d = Compose(Twist(), SineWave())
    kf = d.sample(5, np.random.default_rng(28))
    times = np.arange(5) / 4
    # 1e-14: t·(K−1) may round to just below an integer; the spline is then evaluated at
    # u ≈ 1 of the previous segment, which equals the keyframe to round-off
    np.testing.assert_allclose(d.interpolate(kf, times, mode=mode), kf, rtol=0, atol=1e-14)
    for k in range(5):
        v = d.interpolate(kf, float(times[k]), mode=mode)
        assert v.shape == (d.P,)
        np.testing.assert_allclose(v, kf[k], rtol=0, atol=1e-14)
    tt = np.linspace(0, 1, 33).reshape(3, 11)
    assert d.interpolate(kf, tt, mode=mode).shape == (3, 11, d.P)


def test_interpolate_between_keyframes():
    d = Twist()
    kf = np.array([[0.0], [1.0], [3.0], [2.0]])
    # linear: midpoints are averages (exact in binary here)
    np.testing.assert_array_equal(d.interpolate(kf, [1 / 6, 0.5]), [[0.5], [2.0]])
    # Catmull-Rom at a segment midpoint: (−p0 + 9p1 + 9p2 − p3)/16
    mid = d.interpolate(kf, 0.5, mode="catmull-rom")
    np.testing.assert_allclose(mid, [(-0.0 + 9 * 1.0 + 9 * 3.0 - 2.0) / 16], rtol=0, atol=1e-15)
    # smooth: C¹ at a keyframe (one-sided slopes agree to O(h))
    h = 1e-6
    t1 = 1 / 3

    def cr(t):
        return d.interpolate(kf, t, mode="catmull-rom")

    left = (cr(t1) - cr(t1 - h)) / h
    right = (cr(t1 + h) - cr(t1)) / h
    # slopes ~10 with O(h·|p''|) ≈ 1e-4 one-sided error; a kink would differ by O(1)
    np.testing.assert_allclose(left, right, rtol=0, atol=1e-3)
    # with two keyframes Catmull-Rom (linear end extrapolation) is the straight line
    two = np.array([[0.0], [2.0]])
    np.testing.assert_allclose(d.interpolate(two, [0.25, 0.7], mode="catmull-rom"),
                               [[0.5], [1.4]], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(d.interpolate(kf[:1], [0.0, 0.6]), [[0.0], [0.0]])
    with pytest.raises(ValueError, match=r"t in \[0, 1\]"):
        d.interpolate(kf, 1.5)
    with pytest.raises(ValueError, match=r"t in \[0, 1\]"):
        d.interpolate(kf, float("nan"))
    with pytest.raises(ValueError, match="keyframes"):
        d.interpolate(np.zeros((3, 2)), 0.5)
    with pytest.raises(ValueError, match="mode"):
        d.interpolate(kf, 0.5, mode="cubic")


# --------------------------------------------------------------------------------------
# JSON
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_json_round_trip(name):
    d = make(name)
    doc = json.loads(json.dumps(d.to_json()))
    assert doc["family"] == d.name
    d2 = deformation_from_json(doc)
    assert type(d2) is type(d)
    assert d2.to_json() == d.to_json()
    assert Deformation.from_json(doc).to_json() == d.to_json()
    assert d2.parameters == d.parameters
    rng = np.random.default_rng(29)
    x = rng.uniform(0, 1, (50, 3))
    th = d.sample(3, rng)
    np.testing.assert_array_equal(d2.forward(x, th), d.forward(x, th))


def test_every_family_is_covered_and_json_errors():
    covered = {make(n).name for n in NAMES}
    assert covered == set(FAMILIES)
    with pytest.raises(ValueError, match="unknown deformation family"):
        deformation_from_json({"family": "warp", "args": {}})
    with pytest.raises(ValueError, match="'family'"):
        deformation_from_json({"args": {}})
    nested = Compose(Compose(Twist(), Taper()), Bend())
    assert deformation_from_json(json.loads(json.dumps(nested.to_json()))).to_json() == \
        nested.to_json()


# --------------------------------------------------------------------------------------
# bad theta
# --------------------------------------------------------------------------------------
def test_bad_theta_errors_name_the_parameter():
    d = SineWave()
    x = cube_points(4, 30)
    with pytest.raises(ValueError,
                       match=r"3 values per pose .* 2 parameter\(s\) \(amplitude, phase\)"):
        d.forward(x, [0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match="'phase' is nan"):
        d.forward(x, [0.05, np.nan])
    with pytest.raises(ValueError, match=r"'amplitude' is inf \(pose 1\)"):
        d.forward(x, [[0.05, 0.0], [np.inf, 0.0]])
    with pytest.raises(ValueError, match=r"'amplitude' = 0.5 .* outside its box \[0.0, 0.1\]"):
        d.forward(x, [0.5, 0.0], strict=True)
    d.forward(x, [0.5, 0.0])  # allowed without strict
    with pytest.raises(ValueError, match="strict"):
        d.inverse(x, [[0.05, 0.0], [0.05, 4.0]], strict=True)
    with pytest.raises(ValueError, match=r"\(P,\) or \(B, P\)"):
        d.forward(x, np.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match="numeric"):
        d.forward(x, ["a", "b"])
    with pytest.raises(ValueError, match="0 parameter"):
        Identity().forward(x, [0.0])
    c = Compose(Twist(), Bend())
    assert c.parameter_names == ("twist0.angle", "bend1.angle")
    with pytest.raises(ValueError, match="'bend1.angle'"):
        c.forward(x, [0.0, -1.0], strict=True)


def test_compose_is_sequential():
    t, b = Twist(axis="x"), Bend()
    c = Compose(t, b)
    x = cube_points(100, 31)
    th = np.array([1.1, 0.7])
    np.testing.assert_array_equal(c.forward(x, th), b.forward(t.forward(x, th[:1]), th[1:]))
    assert c.P == 2 and c.identity_theta().tolist() == [0.0, 0.0]
    with pytest.raises(ValueError):
        Compose()
    with pytest.raises(ValueError, match="not a Deformation"):
        Compose(Twist(), "bend")


def test_constructor_errors():
    with pytest.raises(ValueError, match="axis"):
        Twist(axis="w")
    with pytest.raises(ValueError, match="center"):
        Twist(center=(0.5, 0.5))
    with pytest.raises(ValueError, match="direction must differ"):
        Bend(axis="z", direction="z")
    with pytest.raises(ValueError, match="min_scale <= 1 <= max_scale"):
        Stretch(min_scale=1.5)
    with pytest.raises(ValueError, match="parent"):
        LinearBlendSkinning(parents=[-1, 2, 1])
    with pytest.raises(ValueError, match="zero length"):
        LinearBlendSkinning(heads=[[0.5, 0.5, 0.5]], tails=[[0.5, 0.5, 0.5]])
    with pytest.raises(ValueError, match="weights"):
        LinearBlendSkinning(weights="heat")
