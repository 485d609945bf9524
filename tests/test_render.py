"""Rendering plumbing with an analytic stand-in model (a sphere whose radius is the pose):
pixels land where they should, files have named channels, animation writes every frame."""
import numpy as np
import pytest

from nif_cl.evaluation import images, render
from nif_cl.evaluation.camera import Camera
from nif_cl.geometry.deform import Stretch


class SphereModel:
    """Exact ray-sphere queries; theta[0] scales the radius (a stand-in for a trained model)."""

    deformation = Stretch()

    def trace(self, o, d, theta):
        c = np.array([0.5, 0.5, 0.5])
        r = 0.25 * float(np.atleast_1d(theta)[0])
        oc = o - c
        b = np.sum(oc * d, 1)
        disc = b * b - (np.sum(oc * oc, 1) - r * r)
        hit = disc >= 0
        t = np.where(hit, -b - np.sqrt(np.maximum(disc, 0)), np.inf)
        p = o + np.where(hit, t, 0)[:, None] * d
        n = (p - c) / r
        return {"hit": hit, "t": t, "normal": n, "albedo": np.clip(p, 0, 1),
                "material": (p[:, 2] > 0.5).astype(int)}


def test_render_centre_pixel_and_write(tmp_path):
    cam = Camera(eye=(0.5, -1.5, 0.5), target=(0.5, 0.5, 0.5), fov_deg=40, width=33, height=33)
    img = render.render(SphereModel(), cam, np.array([1.0]))
    assert img.hit[16, 16] and not img.hit[0, 0]
    # centre ray runs along +y from y=-1.5 to the sphere surface at y=0.25: t = 1.75 (float64)
    assert img.t[16, 16] == pytest.approx(1.75, abs=1e-9)
    np.testing.assert_allclose(img.normal[16, 16], [0, -1, 0], atol=1e-9)
    assert np.isinf(img.t[0, 0]) and img.material[0, 0] == -1
    paths = img.write(tmp_path, "s")
    ch = images.read_exr(tmp_path / "s.exr")
    assert {"N.X", "N.Y", "N.Z", "albedo.R", "albedo.G", "albedo.B", "Z", "material", "hit"} <= set(ch)
    np.testing.assert_array_equal(ch["hit"] > 0.5, img.hit)
    np.testing.assert_allclose(ch["Z"][16, 16], 1.75, rtol=1e-6)  # float32 channel
    assert all(p.exists() for p in paths)


def test_comparison_error_maps(tmp_path):
    cam = Camera(eye=(0.5, -1.5, 0.5), target=(0.5, 0.5, 0.5), width=16, height=16)
    a = render.render(SphereModel(), cam, np.array([1.0]))
    b = render.render(SphereModel(), cam, np.array([1.1]))
    e = render.error_maps(a, b)
    assert np.nanmax(e["distance"]) > 0 and e["hit_mismatch"].any()  # bigger sphere: false misses
    assert not (a.hit & ~b.hit).any()
    files = render.write_comparison(a, b, tmp_path, "cmp", voxel_size=1 / 32)
    assert all(p.exists() for p in files) and len(files) >= 14


def test_animation_writes_frames_and_gif(tmp_path):
    cam = Camera(eye=(0.5, -1.5, 0.5), target=(0.5, 0.5, 0.5), width=12, height=10)
    out = render.render_animation(SphereModel(), cam, keyframes=[[0.8], [1.2]], frames=4,
                                  directory=tmp_path)
    np.testing.assert_allclose(out["poses"][:, 0], np.linspace(0.8, 1.2, 4), atol=1e-12)
    for i in range(4):
        assert (tmp_path / f"frame_{i:04d}.exr").exists()
    assert (tmp_path / "frame.gif").exists()
    with pytest.raises(ValueError, match="frames"):
        render.render_animation(SphereModel(), cam, [[1.0]], 0, tmp_path)


def test_render_streams_in_tiles_with_the_same_image():
    """render() traces whole-row tiles of about tile_pixels pixels: every tiling (one row,
    a few rows, a partial last tile, the whole image) gives exactly the untiled image, and
    no single query sees more rays than a tile; camera.rays(rows=...) are exactly those rows
    of the whole image's rays."""
    cam = Camera(eye=(0.5, -1.5, 0.5), target=(0.5, 0.5, 0.5), fov_deg=40, width=37, height=29)
    o, d = cam.rays()
    o2, d2 = cam.rays(rows=(5, 11))
    assert np.array_equal(o2, o[5 * 37:11 * 37]) and np.array_equal(d2, d[5 * 37:11 * 37])

    class Counting(SphereModel):
        def __init__(self):
            self.sizes = []

        def trace(self, o, d, theta):
            self.sizes.append(o.shape[0])
            return super().trace(o, d, theta)

    whole = render.render(SphereModel(), cam, np.array([1.0]), tile_pixels=10 ** 6)
    for tp in (1, 37, 100, 37 * 29 - 1):
        m = Counting()
        img = render.render(m, cam, np.array([1.0]), tile_pixels=tp)
        assert max(m.sizes) <= max(37, tp) and sum(m.sizes) == 37 * 29
        for k in ("hit", "t", "normal", "albedo", "material"):
            assert np.array_equal(getattr(img, k), getattr(whole, k)), (tp, k)
    with pytest.raises(ValueError, match="rows"):
        cam.rays(rows=(3, 40))
    with pytest.raises(ValueError, match="tile_pixels"):
        render.render(SphereModel(), cam, np.array([1.0]), tile_pixels=0)


class ThresholdSphere(SphereModel):
    """The sphere with a per-pixel p(hit): a sphere ray hits when its pixel's p exceeds the
    threshold (0.5 unless the call gives ``hit_threshold``).  Records each call's rays and
    threshold."""

    def __init__(self, camera, p):
        o, d = camera.rays()
        self.pixel = {d[i].tobytes(): i for i in range(d.shape[0])}
        self.p = np.asarray(p, np.float64).ravel()
        self.calls = []

    def trace(self, o, d, theta, hit_threshold=None):
        thr = 0.5 if hit_threshold is None else hit_threshold
        idx = np.array([self.pixel[x.tobytes()] for x in d], dtype=np.int64)
        self.calls.append((idx, hit_threshold))
        q = super().trace(o, d, theta)
        keep = self.p[idx] > thr
        q["hit"] = q["hit"] & keep
        q["t"] = np.where(q["hit"], q["t"], np.inf)
        return q


def test_hole_pass_fills_isolated_misses_only():
    """render(hole_threshold=x): a miss with >= 5 of its 8 neighbours hits is traced again
    deciding at x; a 3x3 block of misses fills from its corners inwards over the passes
    (corners 5 hit neighbours, then edges, then the centre); a miss whose p is below x stays
    a miss, as do misses with fewer hit neighbours (the silhouette); each pixel is retried
    once; the filled pixels' answers are the model's at that threshold; hole_threshold=None
    is the plain render; bad values are refused."""
    cam = Camera(eye=(0.5, -1.5, 0.5), target=(0.5, 0.5, 0.5), fov_deg=20, width=41, height=41)
    full = render.render(SphereModel(), cam, np.array([1.0]))
    assert not full.filled.any()
    p = np.full((41, 41), 0.9)
    p[20, 20] = 0.07                                             # one speckle, recoverable
    p[12, 26] = 0.01                                             # one speckle, not at 0.05
    p[24:27, 12:15] = 0.07                                       # a 3x3 block
    assert full.hit[20, 20] and full.hit[12, 26] and full.hit[24:27, 12:15].all()
    m = ThresholdSphere(cam, p)
    plain = render.render(m, cam, np.array([1.0]), hole_threshold=None)
    assert len(m.calls) == 1 and not plain.filled.any()
    m = ThresholdSphere(cam, p)
    auto = render.render(m, cam, np.array([1.0]))              # "auto": not a Model, no pass
    assert len(m.calls) == 1 and np.array_equal(auto.hit, plain.hit)
    assert not plain.hit[20, 20] and not plain.hit[24:27, 12:15].any()
    m = ThresholdSphere(cam, p)
    img = render.render(m, cam, np.array([1.0]), hole_threshold=0.05)
    want = np.zeros((41, 41), bool)
    want[20, 20] = True
    want[24:27, 12:15] = True
    assert np.array_equal(img.filled, want)
    assert np.array_equal(img.hit, full.hit & ~(p == 0.01))
    for k in ("t", "normal", "albedo", "material"):
        a, b = getattr(img, k), getattr(full, k)
        assert np.array_equal(a[img.hit], b[img.hit]), k
    # the passes: the first retries the single speckles and the block's 4 corners, then its
    # 4 edges, then its centre; nothing is retried twice, and no call decides at 0.5 but the
    # first
    passes = [set(idx.tolist()) for idx, thr in m.calls[1:]]
    assert [thr for _, thr in m.calls] == [None, 0.05, 0.05, 0.05]
    px = lambda y, x: y * 41 + x  # noqa: E731
    assert passes[0] == {px(20, 20), px(12, 26), px(24, 12), px(24, 14), px(26, 12), px(26, 14)}
    assert passes[1] == {px(24, 13), px(25, 12), px(25, 14), px(26, 13)}
    assert passes[2] == {px(25, 13)}
    # silhouette misses are never retried: every retried pixel is a sphere pixel here
    retried = np.array(sorted(set().union(*passes)))
    assert full.hit.ravel()[retried].all()
    # a hit_threshold among the keywords is the first pass's; the hole pass uses its own
    m = ThresholdSphere(cam, p)
    render.render(m, cam, np.array([1.0]), hole_threshold=0.05, hit_threshold=0.3)
    assert [thr for _, thr in m.calls][:2] == [0.3, 0.05]
    for bad in (0.0, 1.0, "x", True, -1):
        with pytest.raises(ValueError, match="hole_threshold"):
            render.render(m, cam, np.array([1.0]), hole_threshold=bad)


class DepthSphere(ThresholdSphere):
    """ThresholdSphere with a voxel size (``resolution``), per-pixel depth offsets and the
    ``tmin`` / ``tmax`` interval (open) that the depth-guided stage passes."""

    resolution = 32

    def __init__(self, camera, p, offset):
        super().__init__(camera, p)
        self.offset = np.asarray(offset, np.float64).ravel()
        self.intervals = []

    def trace(self, o, d, theta, hit_threshold=None, tmin=0.0, tmax=np.inf):
        q = super().trace(o, d, theta, hit_threshold)
        idx = self.calls[-1][0]
        t = q["t"] + self.offset[idx]
        t0 = np.broadcast_to(np.asarray(tmin, np.float64), t.shape)
        t1 = np.broadcast_to(np.asarray(tmax, np.float64), t.shape)
        self.intervals.append((idx, np.array(t0), np.array(t1)))
        q["hit"] = q["hit"] & (t > t0) & (t < t1)
        q["t"] = np.where(q["hit"], t, np.inf)
        return q


def test_hole_pass_depth_guided_stage():
    """hole_depth_threshold=x: after the threshold passes, an isolated miss whose hit
    neighbours' depths span < HOLE_DEPTH_SPREAD_VOXELS voxels is traced once more over those
    depths +- HOLE_DEPTH_MARGIN_VOXELS voxel deciding at x; a miss between neighbours at
    different depths (a gap between two surfaces) is not retried; a surface of its own
    outside the interval stays a miss; None (or no hole pass) skips the stage; a model
    without an integer resolution is refused."""
    cam = Camera(eye=(0.5, -1.5, 0.5), target=(0.5, 0.5, 0.5), fov_deg=20, width=41, height=41)
    p = np.full((41, 41), 0.9)
    off = np.zeros((41, 41))
    p[20, 20] = 0.01                      # below 0.05, above 0.001: the depth stage's
    p[17, 23] = 0.0005                    # below both: stays a miss
    p[28, 20] = 0.01                      # its neighbours above lie 0.2 deeper: a "gap"
    off[27, 19:22] = 0.2
    p[23, 17] = 0.01                      # its own surface 0.3 behind its neighbours'
    off[23, 17] = 0.3
    p[12, 26] = 0.01                      # near the limb: its neighbours span > 1 voxel
    args = (cam, np.array([1.0]))
    m = DepthSphere(cam, p, off)
    without = render.render(m, *args, hole_threshold=0.05, hole_depth_threshold=None)
    assert not without.hit[20, 20] and len(m.intervals) == 2       # first pass + one pass
    m = DepthSphere(cam, p, off)
    auto = render.render(m, *args, hole_threshold=0.05)            # not a Model: no stage
    assert np.array_equal(auto.hit, without.hit) and len(m.intervals) == 2
    m = DepthSphere(cam, p, off)
    img = render.render(m, *args, hole_threshold=0.05, hole_depth_threshold=0.001)
    want = without.filled.copy()
    want[20, 20] = True
    assert np.array_equal(img.filled, want)
    assert not img.hit[17, 23] and not img.hit[28, 20] and not img.hit[23, 17]
    assert not img.hit[12, 26]
    # the stage's call: one threshold, the pixels with a tight neighbourhood, their intervals
    assert [thr for _, thr in m.calls] == [None, 0.05, 0.001]
    idx, t0, t1 = m.intervals[2]
    px = lambda y, x: y * 41 + x  # noqa: E731
    assert set(idx.tolist()) == {px(20, 20), px(17, 23), px(23, 17)}
    nb = [(y, x) for y in (19, 20, 21) for x in (19, 20, 21) if (y, x) != (20, 20)]
    depths = np.array([img.t[y, x] for y, x in nb])
    i = int(np.nonzero(idx == px(20, 20))[0][0])
    assert t0[i] == pytest.approx(depths.min() - 1 / 32, abs=1e-12)
    assert t1[i] == pytest.approx(depths.max() + 1 / 32, abs=1e-12)
    full = render.render(SphereModel(), *args)
    assert img.t[20, 20] == full.t[20, 20] and t0[i] < img.t[20, 20] < t1[i]
    # no hole pass: no depth stage either
    m = DepthSphere(cam, p, off)
    render.render(m, *args, hole_threshold=None, hole_depth_threshold=0.001)
    assert len(m.calls) == 1
    for bad in (0.0, 1.0, "x", True):
        with pytest.raises(ValueError, match="hole_depth_threshold"):
            render.render(m, *args, hole_threshold=0.05, hole_depth_threshold=bad)
    m2 = ThresholdSphere(cam, p)              # no resolution attribute
    with pytest.raises(ValueError, match="resolution"):
        render.render(m2, *args, hole_threshold=0.05, hole_depth_threshold=0.001)
