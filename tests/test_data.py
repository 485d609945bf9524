"""nif_cl.data: the bundled scenes load, with the right materials, albedo and topology."""
import configparser
import fnmatch
from pathlib import Path

import numpy as np
import pytest

import nif_cl.data as data
from nif_cl.geometry.mesh import Mesh

DATA_DIR = Path(data.__file__).resolve().parent
REPO = Path(__file__).resolve().parent.parent  # the checkout holding setup.cfg


@pytest.fixture(scope="module")
def scenes():
    return {n: data.load(n) for n in data.names()}


def _closed_and_oriented(faces):
    """Every undirected edge used by exactly two faces, in opposite directions."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    directed, dcount = np.unique(e, axis=0, return_counts=True)
    undirected, ucount = np.unique(np.sort(e, axis=1), axis=0, return_counts=True)
    return bool((ucount == 2).all() and (dcount == 1).all())


def _surface_samples(mesh, n, rng):
    """Area-weighted random faces and uniform barycentrics on them."""
    tri = mesh.vertices[mesh.faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    f = rng.choice(mesh.n_faces, size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    bary = np.column_stack([1 - s, s * (1 - r2), s * r2])
    return f, bary


def test_names_and_paths():
    assert data.names() == ["default", "bunny", "dragon", "teapot"]
    for n in data.names()[1:]:
        assert data.path(n).is_file()
    with pytest.raises(ValueError, match="procedural"):
        data.path("default")
    with pytest.raises(ValueError, match="unknown scene 'cat'"):
        data.path("cat")
    with pytest.raises(ValueError, match="unknown scene 'cat'"):
        data.load("cat")


def test_every_scene_loads(scenes):
    expect_faces = {"bunny": 56172, "dragon": 19332, "teapot": 2256}
    for n, m in scenes.items():
        assert isinstance(m, Mesh) and m.n_faces > 0
        assert np.isfinite(m.vertices).all()
        if n in expect_faces:
            assert m.n_faces == expect_faces[n]
        # vertex normals unit length on every referenced vertex
        used = np.unique(m.faces)
        np.testing.assert_allclose(np.linalg.norm(m.vertex_normals[used], axis=1), 1.0,
                                   atol=1e-12)


def test_material_counts(scenes):
    assert scenes["teapot"].material_names == ["body", "lid", "handle", "spout"]
    assert np.bincount(scenes["teapot"].material_ids).tolist() == [1128, 552, 288, 288]
    # the Kd colours written in teapot.mtl, as exact floats
    np.testing.assert_array_equal(scenes["teapot"].material_colors,
                                  [[0.80, 0.25, 0.20], [0.95, 0.75, 0.20],
                                   [0.20, 0.45, 0.85], [0.25, 0.70, 0.35]])
    assert scenes["default"].n_materials >= 3
    assert scenes["default"].material_names == ["base", "column", "rings", "sphere"]
    assert (np.bincount(scenes["default"].material_ids) > 0).all()
    assert scenes["bunny"].n_materials == 1 and scenes["dragon"].n_materials == 1


def test_dragon_is_textured_with_varying_albedo(scenes):
    m = scenes["dragon"]
    assert m.albedo_kind == "texture"
    assert len(m.textures) == 1 and m.textures[0].shape == (512, 512, 3)
    assert (m.texture_ids == 0).all()
    rng = np.random.default_rng(2024)
    f, b = _surface_samples(m, 4000, rng)
    alb = m.albedo_at(f, b)
    assert ((alb >= 0) & (alb <= 1)).all()
    # a constant albedo would have std 0; the dragon texture (greens) varies by ~0.1
    assert alb.std(axis=0).min() > 0.02
    assert len(np.unique(np.round(alb, 3), axis=0)) > 1000
    # welding across UV seams makes the textured dragon closed as well
    assert _closed_and_oriented(m.faces)


def test_bunny_closed(scenes):
    m = scenes["bunny"]
    assert _closed_and_oriented(m.faces)
    assert m.to_trimesh().is_watertight
    assert m.to_trimesh().volume > 0  # outward orientation


def test_default_scene(scenes):
    m = scenes["default"]
    assert 2000 <= m.n_faces <= 10000
    assert m.albedo_kind == "vertex"
    lo, hi = m.bounds
    assert np.argmax(hi - lo) == 2  # a vertical (z) bar
    rng = np.random.default_rng(77)
    f, b = _surface_samples(m, 3000, rng)
    alb = m.albedo_at(f, b)
    assert alb.std(axis=0).min() > 0.05  # checkers and stripes, not one colour
    for k, name in enumerate(m.material_names):
        faces = m.faces[m.material_ids == k]
        assert _closed_and_oriented(faces), name
        # each part encloses positive volume (outward normals)
        tri = m.vertices[faces]
        vol = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6
        assert vol > 0, name
    m2 = data.load("default")  # deterministic
    np.testing.assert_array_equal(m2.vertices, m.vertices)
    np.testing.assert_array_equal(m2.faces, m.faces)
    np.testing.assert_array_equal(m2.vertex_colors, m.vertex_colors)


@pytest.mark.parametrize("name", ["default", "bunny", "dragon", "teapot"])
def test_scenes_normalize_into_rest_cube(scenes, name):
    R = 32
    n, tf = scenes[name].normalized(R)
    lo, hi = n.bounds
    h = 1.0 / R
    # float64 rounding of the affine map on [0, 1] coordinates
    assert (lo >= h - 1e-12).all() and (hi <= 1 - h + 1e-12).all()
    assert (hi - lo).max() == pytest.approx(1 - 2 * h, abs=1e-12)


def test_files_are_small_credited_and_packaged():
    files = [p for p in DATA_DIR.iterdir() if p.is_file() and p.suffix != ".pyc"]
    shipped = [p for p in files if p.name != "__init__.py"]
    total = sum(p.stat().st_size for p in shipped)
    assert total < 4_000_000, f"bundled data is {total} bytes"
    credits = (DATA_DIR / "CREDITS").read_text()
    for p in shipped:
        if p.name != "CREDITS":
            assert p.name in credits, f"{p.name} is not in CREDITS"
    cfg = configparser.ConfigParser()
    cfg.read(REPO / "setup.cfg")
    patterns = [s.strip() for s in cfg["options.package_data"]["nif_cl.data"].split(",")]
    for p in shipped:
        assert any(fnmatch.fnmatch(p.name, pat) for pat in patterns), \
            f"{p.name} is not matched by setup.cfg package_data {patterns}"


def test_real_scenes_are_turned_z_up():
    """Files are y-up; load() turns them z-up by a proper rotation (+90° about x)."""
    from nif_cl import data

    for name in ("bunny", "dragon", "teapot"):
        a = data.load(name)
        b = data.load(name, z_up=False)
        # exact up to float64 rounding of a permutation/sign matrix product (1e-12)
        np.testing.assert_allclose(a.vertices, np.stack([b.vertices[:, 0], -b.vertices[:, 2],
                                                         b.vertices[:, 1]], 1), atol=1e-12)
        np.testing.assert_array_equal(a.faces, b.faces)
    d = data.load("dragon")
    ext = d.bounds[1] - d.bounds[0]
    assert ext[2] > ext[1]  # the dragon stands along +z (its file height was along y)
