"""EXR/PNG writers: named channels survive a round trip, writes are atomic, previews sane."""
import numpy as np
import pytest

from nif_cl.evaluation import images


def test_exr_round_trip_by_name(tmp_path):
    rng = np.random.default_rng(7)
    ch = {n: rng.random((5, 7)).astype(np.float32) for n in ("N.X", "N.Y", "N.Z", "Z", "material", "hit")}
    p = tmp_path / "a.exr"
    images.write_exr(p, ch)
    back = images.read_exr(p)
    assert set(back) == set(ch)
    for n in ch:  # float EXR is lossless for float32
        np.testing.assert_array_equal(back[n], ch[n])


def test_png_round_trip_and_2d(tmp_path):
    rng = np.random.default_rng(8)
    img = rng.random((6, 9, 3))
    p = tmp_path / "b.png"
    images.write_png(p, img)
    back = images.read_png(p)
    assert back.shape == (6, 9, 3)
    # 8-bit quantisation: within half a step of 1/255
    assert np.abs(back / 255.0 - img).max() <= 0.5 / 255 + 1e-9
    g = rng.random((4, 5))
    images.write_png(tmp_path / "g.png", g)
    assert images.read_png(tmp_path / "g.png")[..., 0].shape == (4, 5)


def test_failed_write_keeps_the_old_file(tmp_path):
    p = tmp_path / "keep.exr"
    images.write_exr(p, {"Z": np.ones((2, 2), np.float32)})
    before = p.read_bytes()
    with pytest.raises(ValueError):
        images.write_exr(p, {"Z": np.ones((2, 2)), "W": np.ones((3, 3))})
    assert p.read_bytes() == before
    assert sorted(x.name for x in tmp_path.iterdir()) == ["keep.exr"]  # no temp files left


def test_previews():
    hit = np.array([[True, False]])
    n = np.array([[[0, 0, 1.0], [1, 0, 0]]])
    prev = images.normal_preview(n, hit)
    np.testing.assert_allclose(prev[0, 0], [0.5, 0.5, 1.0])
    np.testing.assert_allclose(prev[0, 1], [0, 0, 0])
    d = images.depth_preview(np.array([[1.0, 5.0]]), hit)
    assert d.shape == (1, 2, 3) and np.all(d[0, 1] == 0)
    m = images.material_preview(np.array([[2, 1]]), hit)
    assert np.all(m[0, 1] == 0) and m[0, 0].sum() > 0
