"""Linearization error of the ground truth (docs/design.md §7-8): the linearized answer (Traverser ->
GroundTruth.compute: straight rest chords inside trilinear deformed voxels) against the
exact answer (``trace_reference``: forward-deformed mesh vertices, traced exactly), for
curved deformations, as the resolution R grows 16 -> 32 -> 64.  Seeded; PoCL; ~5 s.

Same physical problem at every R.  The deformations act on rest-cube coordinates (twist
and bend about the cube's centre line), so the rest-cube mesh must be the same at every R,
or the deformed objects differ (``Mesh.normalized(R)`` scales the mesh by ``1 - 2/R``: at
R = 16 it would be 9 % smaller than at R = 64 and twisted/bent differently, not just
expressed in other units).  The mesh is therefore normalized ONCE, with the margin of the
smallest resolution (``normalized(16)``: one voxel of 1/16 on each side, i.e. 1, 2 and 4
voxels of margin at R = 16, 32, 64, so every grid has at least the one-voxel margin the
conventions ask for), and voxelized at each R.  Then one deformed mesh, one set of rays
(outside-in, aimed at its deformed bounds) and one exact answer serve all three grids; only
the linearization changes.  (Mapping rays through each R's NormalizeTransform instead
would compare different deformed shapes.)
"""
import sys
from pathlib import Path

import numpy as np
import pytest

from nif_cl import data
from nif_cl.geometry import deform
from nif_cl.rt.ground_truth import GroundTruth
from nif_cl.rt.trace import trace_reference
from nif_cl.rt.traverse import Traverser
from nif_cl.geometry.voxelize import voxelize

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from common import outside_in_rays as _outside_in_rays  # noqa: E402

RESOLUTIONS = (16, 32, 64)
N_RAYS = 30_000

# curved poses, fold-free on the cube (bend: fold-free below 2 rad, see deform.Bend)
CURVED = {
    "twist": (deform.Twist(), np.array([1.5])),
    "bend": (deform.Bend(), np.array([1.2])),
}


@pytest.fixture(scope="module")
def scene():
    mesh, _ = data.load("default").normalized(min(RESOLUTIONS))
    grids = {R: voxelize(mesh, R) for R in RESOLUTIONS}
    return mesh, grids


def outside_in_rays(points, n, rng):
    """Rays from a sphere of 1.3x the bounding radius of ``points`` aimed at uniform points
    of the central 90 % of their bounding box (bench/common.py's outside_in_rays)."""
    return _outside_in_rays(points.min(axis=0), points.max(axis=0), n, rng, spread=0.9)


def angle_deg(a, b):
    """Angle between rows (atan2 form: exact for tiny angles)."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1),
                                 np.einsum("ij,ij->i", a, b)))


def linearization_error(mesh, vox, fam, th, o, d, exact):
    """Hit disagreement (fraction of all rays), mean |t - t_exact| and mean normal angle
    (degrees) over rays both hit, and the per-ray arrays, for one grid."""
    tr = Traverser(vox, max_segments=128).set_pose(fam, th)
    seg = tr.traverse(o, d)
    assert not seg.overflow.any() and not seg.guard_hit.any()
    res = GroundTruth(vox, mesh).compute(seg, albedo=False)
    both = res.hit & exact.hit
    dt = np.abs(res.t[both].astype(np.float64) - exact.t[both].astype(np.float64))
    ang = angle_deg(res.n_def[both], exact.normal[both])
    same = res.tri[both] == exact.tri[both]
    return dict(disagree=float((res.hit != exact.hit).mean()), dist=float(dt.mean()),
                normal=float(ang.mean()), n_both=int(both.sum()), dt=dt, ang=ang,
                same=same, same_tri=float(same.mean()))


@pytest.mark.parametrize("pose", list(CURVED))
def test_error_shrinks_with_resolution(scene, pose):
    mesh, grids = scene
    fam, th = CURVED[pose]
    rng = np.random.default_rng(31 + list(CURVED).index(pose))
    o, d = outside_in_rays(fam.forward(mesh.vertices, th), N_RAYS, rng)
    exact = trace_reference(mesh, fam, th, o, d)
    assert exact.hit.mean() > 0.3          # the rays really see the object
    e = {R: linearization_error(mesh, grids[R], fam, th, o, d, exact) for R in RESOLUTIONS}
    summary = {R: (e[R]["disagree"], e[R]["dist"], e[R]["normal"]) for R in RESOLUTIONS}
    # Distance: the trilinear map and the straight rest chord both deviate from the true
    # curved map by O(h^2 |d2f|) (h = 1/R), so halving h twice should divide the error by
    # ~16 (measured on these seeded rays: 7.8x for the twist, 13x for the bend; the mean
    # also carries a few rays that hit another part of the scene near a silhouette).
    # Asserted: it falls at every step and by at least 4x from R = 16 to 64 (what even
    # first-order convergence would give): tighter than the "clear factor" 0.6 and still
    # about 2x away from the measured ratios.
    assert e[16]["dist"] > e[32]["dist"] > e[64]["dist"], summary
    assert e[64]["dist"] <= 0.25 * e[16]["dist"], summary
    # Sanity of the absolute size at R = 64: |d2f| <= theta^2 * r_max ~ 1.1 (twist 1.5 rad,
    # r <= 0.5) or kappa ~ 1.2 (bend), so the deformed-point error is ~ h^2 |d2f| / 8
    # ~ 3e-5 rest-cube units, amplified along the ray by 1/cos of the incidence angle;
    # measured mean 5.2e-5 (bend) and 9.8e-5 (twist).  3e-4 (2 % of a voxel at R = 64)
    # leaves 3x margin and would still catch a wrong voxel map or chord (errors of a
    # voxel, 1.6e-2).
    assert e[64]["dist"] < 3e-4, summary
    # Hit/miss: rays that graze a silhouette flip when the surface moves by the distance
    # error; fewer at R = 64 than at R = 16 (measured 0.13-0.16 % -> 0.013-0.017 %), and at
    # R = 64 at most 0.1 % of the rays (30 rays here).
    assert e[64]["disagree"] <= e[16]["disagree"], summary
    assert e[64]["disagree"] <= 1e-3, summary
    # Normals: the ground truth uses J^-T of the trilinear voxel (an O(h) approximation of
    # the true Jacobian) applied to the interpolated rest normal, while the exact answer
    # interpolates per-vertex J^-T normals; the second difference does not shrink with R,
    # so the error has a floor (test_ground_truth: identical rules on affine poses).
    # Measured mean angle 0.8-1.2 deg at R = 16, 0.21-0.29 deg at R = 64: asserted to fall
    # at every step and by the brief's "clear factor" 0.6 from 16 to 64, and below 1 degree
    # at R = 64 (a wrong Jacobian, e.g. J^T instead of J^-T, gives several degrees).
    assert e[16]["normal"] > e[32]["normal"] > e[64]["normal"], summary
    assert e[64]["normal"] <= 0.6 * e[16]["normal"], summary
    assert e[64]["normal"] < 1.0, summary
    # the error is a surface moving a little, not a different surface: at R = 64 the same
    # triangle is hit on almost all rays (a neighbour triangle near shared edges otherwise;
    # measured 99.1-99.5 %, 93 % at R = 16)
    assert e[64]["same_tri"] > 0.97, summary


@pytest.mark.parametrize("R", [16, 64])
def test_identity_has_no_linearization_error(scene, R):
    """Undeformed, the trilinear map is the identity and the rest chord is the ray: the
    linearized ground truth is the exact answer up to float32 rounding, at any R."""
    mesh, grids = scene
    fam, th = deform.Identity(), np.zeros(0)
    rng = np.random.default_rng(40 + R)
    o, d = outside_in_rays(mesh.vertices, N_RAYS, rng)
    exact = trace_reference(mesh, fam, th, o, d)
    assert exact.hit.mean() > 0.3
    e = linearization_error(mesh, grids[R], fam, th, o, d, exact)
    # hit/miss: identical except float32 rays within ~1e-7 of a silhouette edge, where the
    # chord test and the exact tracer's watertight test may round differently: <= 1e-4
    # of the rays (3 here)
    assert e["disagree"] <= 1e-4, e["disagree"]
    # t: float32 chord parameter s (~1e-7 relative) times a chord of <= 0.2, plus t0
    # (float32, |t| <= 3: 2.4e-7 ulp): ~1e-6.  The float32 rest end points (~1e-7 each)
    # tilt a short chord (h = 1/64: 1.6e-2) by up to ~1e-5 rad, and a ray meeting the
    # surface at grazing incidence turns that into a t error amplified by 1/cos: measured
    # 2-7 rays of 23 k beyond 1e-5, the worst 7.4e-5 (same triangle hit).  So: 99.9 %
    # within 1e-5, all within 2e-4 (1.3 % of a voxel at R = 64), and the mean (measured
    # ~5e-8) below 1e-6, 70x under the twist's mean error at R = 64 (~7e-5): at identity
    # there is nothing left to linearize.
    assert np.quantile(e["dt"], 0.999) <= 1e-5, np.quantile(e["dt"], 0.999)
    assert e["dt"].max() <= 2e-4, e["dt"].max()
    assert e["dist"] <= 1e-6, e["dist"]
    # normals: J = I, both sides interpolate the same vertex normals with float32
    # barycentrics (1e-5; grazing chords up to 1e-3) between normals up to 90 degrees
    # apart: 99 % within 1e-3 degrees, all within 0.1 degrees (test_ground_truth's bound),
    # on rays that hit the same triangle (a neighbour across a shared edge otherwise)
    assert e["same_tri"] > 0.999
    ang = e["ang"][e["same"]]
    assert np.quantile(ang, 0.99) < 1e-3 and ang.max() < 0.1, ang.max()
