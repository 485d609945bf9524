"""nif_cl.geometry.mesh: loading, materials, albedo lookup, normalization, bad input.

Every mesh file here is written by the test into tmp_path; random data is seeded.
"""
import json
import warnings

import numpy as np
import pytest
import trimesh
from PIL import Image

from nif_cl.geometry.mesh import (
    DEFAULT_COLOR,
    DegenerateTrianglesWarning,
    Mesh,
    MeshError,
    MissingAssetWarning,
    NormalizeTransform,
    load_mesh,
    sample_texture,
)

# --------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------


def _write(path, text):
    path.write_text(text)
    return path


def _bary_in(tri, p):
    """Barycentric weights of 2-D point p in 2-D triangle tri (3, 2), float64."""
    a, b, c = tri
    m = np.array([[b[0] - a[0], c[0] - a[0]], [b[1] - a[1], c[1] - a[1]]])
    l1, l2 = np.linalg.solve(m, np.asarray(p) - a)
    return np.array([1 - l1 - l2, l1, l2])


def _find_face(mesh, p_xy):
    """(face, barycentrics) of the face of a z=0 planar mesh that contains p_xy."""
    for f in range(mesh.n_faces):
        tri = mesh.vertices[mesh.faces[f], :2]
        e1, e2 = tri[1] - tri[0], tri[2] - tri[0]
        if e1[0] * e2[1] - e1[1] * e2[0] == 0:
            continue
        b = _bary_in(tri, p_xy)
        if (b >= -1e-12).all():
            return f, b
    raise AssertionError(f"no face contains {p_xy}")


def _textured_quad(tmp_path, tex, name="quad"):
    """Unit quad in z=0 with UV = (x, y), texture `tex` (H, W, 3) uint8 as PNG."""
    Image.fromarray(tex).save(tmp_path / f"{name}.png")
    _write(tmp_path / f"{name}.mtl", f"newmtl tex\nKd 0.5 0.5 0.5\nmap_Kd {name}.png\n")
    return _write(tmp_path / f"{name}.obj", f"""mtllib {name}.mtl
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
vt 0 0
vt 1 0
vt 1 1
vt 0 1
usemtl tex
f 1/1 2/2 3/3
f 1/1 3/3 4/4
""")


def _tetra():
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    return v, f


# --------------------------------------------------------------------------------------
# albedo
# --------------------------------------------------------------------------------------


def test_albedo_texture_exact_at_texel_centres(tmp_path):
    rng = np.random.default_rng(7)
    H, W = 4, 8
    tex = rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8)
    mesh = load_mesh(_textured_quad(tmp_path, tex))
    assert mesh.albedo_kind == "texture"
    assert len(mesh.textures) == 1 and mesh.textures[0].shape == (H, W, 3)
    stored = mesh.textures[0].astype(np.float64)
    # float32 storage of v/255: half an ulp below 1 is 2**-25 ~ 3e-8
    np.testing.assert_allclose(stored, tex / 255.0, rtol=0, atol=3e-8)
    fids, barys, expect = [], [], []
    for i in range(H):
        for j in range(W):
            u, v = (j + 0.5) / W, 1.0 - (i + 0.5) / H  # texel centre, row 0 at the top
            f, b = _find_face(mesh, (u, v))  # UV == (x, y) on this quad
            fids.append(f)
            barys.append(b)
            expect.append(stored[i, j])
    got = mesh.albedo_at(np.array(fids), np.array(barys))
    # at a texel centre bilinear weights are (1, 0, 0, 0) up to the rounding of the
    # barycentric solve and UV interpolation (~1e-16) times a texel difference <= 1
    np.testing.assert_allclose(got, np.array(expect), rtol=0, atol=1e-12)

    # halfway between the centres of (row 1, col 2) and (row 1, col 3): their mean
    u, v = 3.0 / W, 1.0 - 1.5 / H
    f, b = _find_face(mesh, (u, v))
    np.testing.assert_allclose(mesh.albedo_at([f], [b])[0],
                               0.5 * (stored[1, 2] + stored[1, 3]), rtol=0, atol=1e-12)
    # on the left border u = 0, at row 2's centre: wrap-around blends col 0 and col W-1
    u, v = 0.0, 1.0 - 2.5 / H
    f, b = _find_face(mesh, (u, v))
    np.testing.assert_allclose(mesh.albedo_at([f], [b])[0],
                               0.5 * (stored[2, 0] + stored[2, W - 1]), rtol=0, atol=1e-12)


def test_gltf_texture_times_base_color_factor(tmp_path):
    rng = np.random.default_rng(8)
    H, W = 4, 4
    tex = rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8)
    v = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    mat = trimesh.visual.material.PBRMaterial(baseColorTexture=Image.fromarray(tex),
                                              baseColorFactor=[255, 128, 64, 255], name="pbr")
    quad = trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False,
                           visual=trimesh.visual.TextureVisuals(uv=v[:, :2], material=mat))
    quad.export(tmp_path / "q.glb")
    m = load_mesh(tmp_path / "q.glb")
    assert m.albedo_kind == "texture" and m.material_names == ["pbr"]
    factor = np.array([255, 128, 64]) / 255.0
    for i, j in [(0, 0), (1, 3), (3, 2)]:
        f, b = _find_face(m, ((j + 0.5) / W, 1 - (i + 0.5) / H))
        # glTF rule: texel x baseColorFactor; stored in float32 (rel. error <= 2**-24 each
        # for the texel and the product)
        np.testing.assert_allclose(m.albedo_at([f], [b])[0], tex[i, j] / 255.0 * factor,
                                   rtol=0, atol=2e-7)


def test_sample_texture_bilinear_wrap_by_hand():
    rng = np.random.default_rng(11)
    H, W = 3, 5
    img = rng.random((H, W, 3))
    uv = rng.uniform(-2.0, 3.0, size=(200, 2))
    got = sample_texture(img, uv)
    for k in range(len(uv)):
        # written out independently: continuous texel coords, then wrap each neighbour
        x = uv[k, 0] * W - 0.5
        y = (1 - uv[k, 1]) * H - 0.5
        ix, iy = int(np.floor(x)), int(np.floor(y))
        ax, ay = x - ix, y - iy
        c = 0.0
        for dy, wy in ((0, 1 - ay), (1, ay)):
            for dx, wx in ((0, 1 - ax), (1, ax)):
                c = c + wy * wx * img[(iy + dy) % H, (ix + dx) % W]
        # same arithmetic in a different order: float64 rounding only
        np.testing.assert_allclose(got[k], c, rtol=0, atol=1e-12)
    shifted = sample_texture(img, uv + np.array([3.0, -2.0]))
    # integer UV shifts are exact periods; only the rounding of uv + shift differs
    np.testing.assert_allclose(shifted, got, rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match="non-finite"):
        sample_texture(img, np.array([[np.nan, 0.5]]))


def test_albedo_at_errors_and_miss_sentinel():
    mesh = load_mesh(_tetra())
    assert mesh.albedo_kind == "constant"
    out = mesh.albedo_at(np.array([-1, 0]), np.array([[np.nan] * 3, [1.0, 0, 0]]))
    np.testing.assert_array_equal(out[0], [0.0, 0.0, 0.0])  # miss -> 0, bary ignored
    np.testing.assert_array_equal(out[1], DEFAULT_COLOR)
    with pytest.raises(ValueError, match="out of range"):
        mesh.albedo_at(np.array([4]), np.ones((1, 3)) / 3)
    with pytest.raises(ValueError, match="out of range"):
        mesh.albedo_at(np.array([-2]), np.ones((1, 3)) / 3)
    with pytest.raises(ValueError, match="barycentrics"):
        mesh.albedo_at(np.array([0, 1]), np.ones((2, 2)))
    with pytest.raises(ValueError, match="integers"):
        mesh.albedo_at(np.array([0.0]), np.ones((1, 3)) / 3)


def test_multi_material_obj_ids_and_constant_colours(tmp_path):
    _write(tmp_path / "two.mtl", "newmtl blue\nKd 0.2 0.4 0.6\n\nnewmtl red\nKd 0.9 0.1 0.3\n")
    # three separate triangles at x = 0, 2, 4: blue, red, blue (interleaved usemtl)
    obj = _write(tmp_path / "two.obj", """mtllib two.mtl
v 0 0 0
v 1 0 0
v 0 1 0
v 2 0 0
v 3 0 0
v 2 1 0
v 4 0 0
v 5 0 0
v 4 1 0
usemtl blue
f 1 2 3
usemtl red
f 4 5 6
usemtl blue
f 7 8 9
""")
    mesh = load_mesh(obj)
    assert mesh.n_materials == 2
    assert mesh.material_names == ["blue", "red"]  # order of first usemtl
    assert mesh.albedo_kind == "constant"
    np.testing.assert_array_equal(mesh.material_colors, [[0.2, 0.4, 0.6], [0.9, 0.1, 0.3]])
    x = mesh.vertices[mesh.faces].mean(axis=1)[:, 0]  # centroid x identifies the face
    want = np.where(np.isclose(x, 2 + 1 / 3), 1, 0)
    np.testing.assert_array_equal(mesh.material_ids, want)
    assert sorted(np.round(x, 6)) == sorted(np.round([1 / 3, 2 + 1 / 3, 4 + 1 / 3], 6))
    alb = mesh.albedo_at(np.arange(3), np.full((3, 3), 1 / 3))
    np.testing.assert_array_equal(alb, mesh.material_colors[want])  # exact Kd floats


def test_mixed_sources_fall_back_to_material_colour(tmp_path):
    rng = np.random.default_rng(4)
    tex = rng.integers(0, 256, size=(2, 2, 3), dtype=np.uint8)
    tex[0, 0] = [0, 0, 0]  # not uniform, so it is kept as a real texture
    Image.fromarray(tex).save(tmp_path / "t.png")
    _write(tmp_path / "mix.mtl", "newmtl plain\nKd 0.1 0.2 0.3\n\nnewmtl tex\nKd 1 1 1\n"
                                 "map_Kd t.png\n")
    obj = _write(tmp_path / "mix.obj", """mtllib mix.mtl
v 0 0 0
v 1 0 0
v 0 1 0
v 2 0 0
v 3 0 0
v 2 1 0
vt 0 0
vt 1 0
vt 0 1
usemtl tex
f 1/1 2/2 3/3
usemtl plain
f 4 5 6
""")
    m = load_mesh(obj)
    assert m.albedo_kind == "texture" and m.material_names == ["tex", "plain"]
    plain = int(np.flatnonzero(m.material_ids == 1)[0])
    textured = 1 - plain
    assert m.texture_ids[plain] == -1 and m.texture_ids[textured] == 0
    np.testing.assert_array_equal(m.albedo_at([plain], [[0.2, 0.3, 0.5]]), [[0.1, 0.2, 0.3]])
    # vertex colours on one part only: the other part gets its material colour per vertex
    a = trimesh.creation.box()
    a.visual.vertex_colors = [255, 0, 0, 255]
    b = trimesh.creation.box()
    b.apply_translation([3, 0, 0])
    sc = trimesh.Scene()
    sc.add_geometry(a, geom_name="red")
    sc.add_geometry(b, geom_name="plain")
    m2 = load_mesh(sc)
    assert m2.albedo_kind == "vertex"
    f_plain = np.flatnonzero(m2.material_ids == m2.material_names.index("plain"))
    # three equal corner colours blended with weights 1/3: exact up to one rounding
    np.testing.assert_allclose(m2.albedo_at(f_plain, np.full((len(f_plain), 3), 1 / 3)),
                               np.tile(DEFAULT_COLOR, (len(f_plain), 1)), rtol=0, atol=1e-15)
    f_red = np.flatnonzero(m2.material_ids == m2.material_names.index("red"))
    np.testing.assert_allclose(m2.albedo_at(f_red, np.full((len(f_red), 3), 1 / 3)),
                               np.tile([1.0, 0, 0], (len(f_red), 1)), rtol=0, atol=1e-15)


@pytest.mark.parametrize("kw", ["g", "o"])
def test_obj_groups_or_objects_become_materials(tmp_path, kw):
    obj = _write(tmp_path / f"{kw}.obj", f"""{kw} second
v 0 0 0
v 1 0 0
v 0 1 0
f 1 2 3
{kw} first
v 2 0 0
v 3 0 0
v 2 1 0
f 4 5 6
{kw} second
f 1 3 2
""" if kw == "g" else f"""{kw} second
v 0 0 0
v 1 0 0
v 0 1 0
f 1 2 3
f 1 3 2
{kw} first
v 2 0 0
v 3 0 0
v 2 1 0
f 4 5 6
""")
    m = load_mesh(obj)
    assert m.material_names == ["second", "first"]  # file order, not trimesh's
    cx = m.vertices[m.faces].mean(1)[:, 0]
    np.testing.assert_array_equal(m.material_ids, np.where(cx > 1.5, 1, 0))
    assert np.bincount(m.material_ids).tolist() == [2, 1]


def test_vertex_face_and_constant_colour_files(tmp_path):
    rng = np.random.default_rng(3)
    box = trimesh.creation.box()
    vc = rng.integers(0, 256, size=(8, 4), dtype=np.uint8)
    vc[:, 3] = 255
    box.visual.vertex_colors = vc
    box.export(tmp_path / "vc.ply")
    m = load_mesh(tmp_path / "vc.ply")
    assert m.albedo_kind == "vertex"
    # match file vertices to loaded ones by position (loading may reorder)
    idx = [int(np.flatnonzero((m.vertices == p).all(1))[0]) for p in box.vertices]
    np.testing.assert_allclose(m.vertex_colors[idx], vc[:, :3] / 255.0, rtol=0, atol=1e-15)
    f = 5
    corner = m.albedo_at([f, f], [[0, 1, 0], [1 / 3, 1 / 3, 1 / 3]])
    np.testing.assert_allclose(corner[0], m.vertex_colors[m.faces[f, 1]], atol=1e-15)
    np.testing.assert_allclose(corner[1], m.vertex_colors[m.faces[f]].mean(0), atol=1e-15)

    box2 = trimesh.creation.box()
    fc = rng.integers(0, 256, size=(12, 4), dtype=np.uint8)
    fc[:, 3] = 255
    box2.visual.face_colors = fc
    box2.export(tmp_path / "fc.ply")
    m2 = load_mesh(tmp_path / "fc.ply")
    assert m2.albedo_kind == "face"
    cents = m2.vertices[m2.faces].mean(1)
    for k, c in enumerate(box2.triangles_center):
        g = int(np.flatnonzero(np.all(np.abs(cents - c) < 1e-12, axis=1))[0])
        np.testing.assert_allclose(m2.albedo_at([g], [[0.2, 0.3, 0.5]])[0],
                                   fc[k, :3] / 255.0, rtol=0, atol=1e-15)

    trimesh.creation.box().export(tmp_path / "plain.stl")
    m3 = load_mesh(tmp_path / "plain.stl")
    assert m3.albedo_kind == "constant"
    assert m3.n_vertices == 8  # STL stores 36 corners; welding merges them
    assert m3.to_trimesh().is_watertight
    np.testing.assert_array_equal(m3.material_colors, [DEFAULT_COLOR])


# --------------------------------------------------------------------------------------
# normals, welding, scene graph
# --------------------------------------------------------------------------------------


def test_file_normals_are_used_and_unit(tmp_path):
    obj = _write(tmp_path / "n.obj", """v 0 0 0
v 1 0 0
v 0 1 0
vn 0 0 5
vn 0 3 4
vn 3 0 4
f 1//1 2//2 3//3
""")
    m = load_mesh(obj)
    assert m.normals_from_file
    got = {tuple(p): n for p, n in zip(m.vertices, m.vertex_normals)}
    np.testing.assert_allclose(got[(0.0, 0.0, 0.0)], [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(got[(1.0, 0.0, 0.0)], [0, 0.6, 0.8], atol=1e-15)
    np.testing.assert_allclose(got[(0.0, 1.0, 0.0)], [0.6, 0, 0.8], atol=1e-15)


def test_generated_normals_on_sphere_point_outward():
    s = trimesh.creation.icosphere(subdivisions=3)
    m = load_mesh((s.vertices, s.faces))  # arrays only: normals must be generated
    assert not m.normals_from_file
    radial = m.vertices / np.linalg.norm(m.vertices, axis=1, keepdims=True)
    cos = (m.vertex_normals * radial).sum(1)
    # an icosphere at 3 subdivisions is within ~2 degrees of its sphere's normals
    assert cos.min() > np.cos(np.radians(3.0))


def test_generated_normals_are_angle_weighted():
    # at a cube corner the three faces meet with 90 degrees each, however many triangles
    # each face has there, so angle weighting gives exactly the diagonal; uniform or area
    # weighting would tilt it toward the face split into two triangles at that corner
    box = trimesh.creation.box(extents=(2, 2, 2))
    m = load_mesh((box.vertices, box.faces))
    np.testing.assert_allclose(m.vertex_normals, np.sign(m.vertices) / np.sqrt(3), atol=1e-12)
    per_corner = np.bincount(m.faces.ravel(), minlength=8)
    assert len(set(per_corner.tolist())) > 1  # corners differ in triangle count


def test_scene_graph_transforms_instances_and_mirror(tmp_path):
    box = trimesh.creation.box(extents=(1, 1, 1))
    sc = trimesh.Scene()
    sc.add_geometry(box, geom_name="cube", node_name="a",
                    transform=trimesh.transformations.translation_matrix([10, 0, 0]))
    mirror = np.diag([-1.0, 1, 1, 1])
    mirror[:3, 3] = [-10, 0, 0]
    sc.graph.update(frame_to="b", frame_from=sc.graph.base_frame, geometry="cube",
                    matrix=mirror)  # a second instance of the same geometry
    sc.export(tmp_path / "sc.glb")
    for src in (sc, tmp_path / "sc.glb"):
        m = load_mesh(src)
        assert m.n_faces == 24 and m.n_materials == 1  # one geometry, two instances
        np.testing.assert_allclose(m.bounds, [[-10.5, -0.5, -0.5], [10.5, 0.5, 0.5]],
                                   atol=1e-6)  # GLB stores float32 positions
        tm = m.to_trimesh()
        # mirrored instance keeps outward winding: both cubes have volume +1
        assert tm.volume == pytest.approx(2.0, abs=1e-5)
        fc = tm.triangles_center
        inst_c = np.where(fc[:, :1] > 0, [10.0, 0, 0], [-10.0, 0, 0])
        assert ((tm.face_normals * (fc - inst_c)).sum(1) > 0).all()


def test_weld_keeps_first_occurrence_order():
    rng = np.random.default_rng(13)
    v = rng.random((30, 3))
    f = np.array([rng.permutation(30)[:3] for _ in range(40)])
    m = load_mesh((v, f))  # nothing to weld: arrays come back unchanged
    np.testing.assert_array_equal(m.vertices, v)
    np.testing.assert_array_equal(m.faces, f)
    # duplicate every vertex once (copies after the originals) and use the copies too
    v2 = np.concatenate([v, v])
    f2 = np.where(rng.random(f.shape) < 0.5, f, f + 30)
    m2 = load_mesh((v2, f2))
    np.testing.assert_array_equal(m2.vertices, v)
    np.testing.assert_array_equal(m2.faces, f)


def test_weld_keeps_order_and_uv_corners(tmp_path):
    rng = np.random.default_rng(5)
    tex = rng.integers(0, 256, size=(8, 8, 3), dtype=np.uint8)
    obj = _textured_quad(tmp_path, tex)
    m = load_mesh(obj)
    # corners' UVs stay tied to their vertex positions: UV == (x, y)
    np.testing.assert_allclose(m.uvs, m.vertices[m.faces][:, :, :2], rtol=0, atol=0)
    m_split = load_mesh(obj, weld=False)
    assert m_split.n_vertices >= m.n_vertices == 4


# --------------------------------------------------------------------------------------
# normalization, copy_with
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("R", [3, 8, 32, 64])
def test_normalized_bounds_and_round_trip(R):
    rng = np.random.default_rng(100 + R)
    s = trimesh.creation.icosphere(subdivisions=2)
    s.vertices = s.vertices * [30.0, 7.0, 12.0] + [5.0, -40.0, 2.0]  # anisotropic, off-centre
    m = load_mesh(s)
    n, tf = m.normalized(R)
    h = 1.0 / R
    lo, hi = n.bounds
    # float64 rounding of scale*x + offset on coordinates of magnitude <= 1
    eps = 1e-12
    assert (lo >= h - eps).all() and (hi <= 1 - h + eps).all()
    longest = int(np.argmax(m.bounds[1] - m.bounds[0]))
    assert lo[longest] == pytest.approx(h, abs=eps)
    assert hi[longest] == pytest.approx(1 - h, abs=eps)
    np.testing.assert_allclose(lo + hi, 1.0, atol=eps)  # centred on every axis
    # uniform scale: every pairwise distance scales by tf.scale
    i, j = rng.integers(0, m.n_vertices, size=(2, 50))
    d0 = np.linalg.norm(m.vertices[i] - m.vertices[j], axis=1)
    d1 = np.linalg.norm(n.vertices[i] - n.vertices[j], axis=1)
    np.testing.assert_allclose(d1, tf.scale * d0, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(tf.length_to_mesh(d1), d0, rtol=1e-12, atol=1e-12)
    # normals unchanged, faces and materials kept
    np.testing.assert_array_equal(n.vertex_normals, m.vertex_normals)
    np.testing.assert_array_equal(n.faces, m.faces)
    x = rng.uniform(-100, 100, size=(1000, 3))
    # |x| <= 100: float64 round trip error ~ 100 * 2**-52 * a few, far below 1e-12
    np.testing.assert_allclose(tf.inverse(tf.apply(x)), x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(tf.apply(m.vertices), n.vertices, rtol=0, atol=0)
    tf2 = NormalizeTransform.from_json(json.dumps(tf.to_json()))
    assert tf2 == tf
    tf3 = NormalizeTransform.from_json(tf.to_json())
    assert tf3 == tf


def test_normalized_rejects_bad_resolution():
    m = load_mesh(_tetra())
    for bad in (2, 0, -4):
        with pytest.raises(ValueError, match="resolution"):
            m.normalized(bad)
    for bad in (32.0, "32", True):
        with pytest.raises(ValueError, match="integer"):
            m.normalized(bad)


def test_copy_with_keeps_attributes_and_recomputes_normals(tmp_path):
    rng = np.random.default_rng(9)
    tex = rng.integers(0, 256, size=(4, 4, 3), dtype=np.uint8)
    m = load_mesh(_textured_quad(tmp_path, tex))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    d = m.copy_with(vertices=m.vertices @ q.T + 1.0)
    assert d.faces is m.faces and d.uvs is m.uvs  # shared, not copied
    assert all(a is b for a, b in zip(d.textures, m.textures))
    assert d.material_ids is m.material_ids and d.material_names == m.material_names
    # recomputed normals of the rotated quad are the rotated normals
    np.testing.assert_allclose(d.vertex_normals, m.vertex_normals @ q.T, atol=1e-12)
    b = np.array([[0.2, 0.3, 0.5]])
    np.testing.assert_array_equal(d.albedo_at([1], b), m.albedo_at([1], b))
    with pytest.raises(MeshError, match="shape"):
        m.copy_with(vertices=m.vertices[:3])
    with pytest.raises(MeshError, match="NaN"):
        m.copy_with(vertices=np.full_like(m.vertices, np.nan))
    with pytest.raises(TypeError, match="unknown"):
        m.copy_with(colour=1)


def test_nbytes_bounds_counts():
    v, f = _tetra()
    m = load_mesh((v * 2.0 + 1.0, f))
    np.testing.assert_array_equal(m.bounds, [[1, 1, 1], [3, 3, 3]])
    assert m.n_materials == 1 and m.n_faces == 4 and m.n_vertices == 4
    expect = (m.vertices.nbytes + m.faces.nbytes + m.material_ids.nbytes
              + m.vertex_normals.nbytes + m.material_colors.nbytes)
    assert m.nbytes == expect == 4 * 24 + 4 * 24 + 4 * 4 + 4 * 24 + 24


# --------------------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------------------


def test_missing_file_names_path(tmp_path):
    p = tmp_path / "nope.obj"
    with pytest.raises(FileNotFoundError, match="nope.obj"):
        load_mesh(p)
    with pytest.raises(FileNotFoundError, match="nope.obj"):
        load_mesh(str(p))


def test_unsupported_extension_and_directory(tmp_path):
    p = _write(tmp_path / "cloud.xyz", "0 0 0\n1 0 0\n")
    with pytest.raises(MeshError, match=r"unsupported mesh format '\.xyz'"):
        load_mesh(p)
    with pytest.raises(MeshError, match="no extension"):
        load_mesh(_write(tmp_path / "noext", "v 0 0 0\n"))
    with pytest.raises(MeshError, match="directory"):
        load_mesh(tmp_path)
    with pytest.raises(TypeError, match="cannot load"):
        load_mesh(42)


def test_empty_meshes(tmp_path):
    with pytest.raises(MeshError, match="no faces"):
        with pytest.warns(UserWarning, match="ignored non-triangle geometry"):
            load_mesh(_write(tmp_path / "pts.obj", "v 0 0 0\nv 1 0 0\n"))
    with pytest.raises(MeshError, match="no faces"):
        load_mesh(_write(tmp_path / "blank.obj", "# nothing\n"))
    with pytest.raises(MeshError, match="no faces"):
        load_mesh(trimesh.Trimesh(np.zeros((3, 3)), np.zeros((0, 3), int), process=False))
    with pytest.raises(MeshError, match="no faces"):
        load_mesh((np.zeros((3, 3)), np.zeros((0, 3), int)))
    with pytest.raises(MeshError, match="no faces"):
        load_mesh(trimesh.Scene())


@pytest.mark.parametrize("bad,word", [(np.nan, "NaN"), (np.inf, "Inf"), (-np.inf, "Inf")])
def test_non_finite_vertices(tmp_path, bad, word):
    v, f = _tetra()
    v[2, 1] = bad
    with pytest.raises(MeshError, match=rf"1 vertex\(s\) have {word} coordinates "
                                        r"\(first: vertex 2\)"):
        load_mesh((v, f))
    with pytest.raises(MeshError, match=word):
        load_mesh(trimesh.Trimesh(v, f, process=False))
    text = "".join(f"v {a} {b} {c}\n" for a, b, c in v) + "".join(
        f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in f)
    # through a file: trimesh's default processing would silently delete these
    with pytest.raises(MeshError, match=word):
        load_mesh(_write(tmp_path / "bad.obj", text))


def test_face_index_out_of_range(tmp_path):
    v, f = _tetra()
    for bad in (4, 17, -1):
        ff = f.copy()
        ff[3, 1] = bad
        with pytest.raises(MeshError, match=r"face indices out of range.*first: face 3"):
            load_mesh((v, ff))
        with pytest.raises(MeshError, match="out of range"):
            load_mesh(trimesh.Trimesh(v, ff, process=False))
    text = "".join(f"v {a} {b} {c}\n" for a, b, c in v) + "f 1 2 3\nf 1 2 9\n"
    with pytest.raises(MeshError, match="out of range"):
        load_mesh(_write(tmp_path / "oor.obj", text))
    with pytest.raises(MeshError, match=r"\(F, 3\)"):
        load_mesh((v, np.array([[0, 1, 2, 3]])))
    with pytest.raises(MeshError, match="integer"):
        load_mesh((v, f.astype(float)))


def test_missing_texture_and_mtl(tmp_path):
    _write(tmp_path / "m.mtl", "newmtl tex\nKd 0.25 0.5 0.75\nmap_Kd missing.png\n")
    quad = """mtllib m.mtl
v 0 0 0
v 1 0 0
v 1 1 0
vt 0 0
vt 1 0
vt 1 1
usemtl tex
f 1/1 2/2 3/3
"""
    obj = _write(tmp_path / "m.obj", quad)
    with pytest.raises(MeshError, match=r"texture 'missing.png'.*does not exist"):
        load_mesh(obj)
    with pytest.warns(MissingAssetWarning, match="missing.png"):
        m = load_mesh(obj, on_missing="warn")
    assert m.albedo_kind == "constant"  # falls back to Kd, not a grey placeholder
    np.testing.assert_array_equal(m.albedo_at([0], [[1 / 3] * 3]), [[0.25, 0.5, 0.75]])
    obj2 = _write(tmp_path / "m2.obj", quad.replace("m.mtl", "gone.mtl"))
    with pytest.raises(MeshError, match=r"material library 'gone.mtl'.*not found"):
        load_mesh(obj2)
    with pytest.warns(MissingAssetWarning) as rec:
        m2 = load_mesh(obj2, on_missing="warn")
    msgs = " | ".join(str(r.message) for r in rec)
    assert "gone.mtl" in msgs and "placeholder" in msgs  # trimesh's 2x2 stand-in caught
    assert m2.albedo_kind == "constant"
    with pytest.raises(ValueError, match="on_missing"):
        load_mesh(obj, on_missing="ignore")


def test_trimesh_placeholder_texture_warns(tmp_path):
    # an OBJ with UVs whose MTL is missing: trimesh invents a uniform 2x2 texture
    obj = _write(tmp_path / "m.obj", "mtllib gone.mtl\nv 0 0 0\nv 1 0 0\nv 1 1 0\n"
                 "vt 0 0\nvt 1 0\nvt 1 1\nusemtl tex\nf 1/1 2/2 3/3\n")
    tm = trimesh.load_mesh(obj)
    img = getattr(tm.visual.material, "image", None)
    if img is None or np.asarray(img).shape[:2] != (2, 2):
        pytest.fail("trimesh no longer makes a 2x2 placeholder here; update this test")
    with pytest.warns(MissingAssetWarning, match="placeholder"):
        m = load_mesh(tm)
    # the placeholder carries one colour only: kept as the constant, not as a texture
    assert m.albedo_kind == "constant"
    np.testing.assert_allclose(m.material_colors[0], np.asarray(img.convert("RGB"))[0, 0] / 255,
                               rtol=0, atol=3e-8)  # float32 texel -> float64


def test_degenerate_triangles_dropped_with_aligned_attributes(tmp_path):
    rng = np.random.default_rng(21)
    Image.fromarray(rng.integers(0, 256, (4, 4, 3), dtype=np.uint8)).save(tmp_path / "t.png")
    _write(tmp_path / "d.mtl", "newmtl a\nKd 1 0 0\nmap_Kd t.png\n\nnewmtl b\nKd 0 1 0\n"
                               "map_Kd t.png\n")
    # vertices in z = 0 (tetra would do too; planar keeps UV = (x, y) meaningful)
    verts = [(0, 0, 0), (1, 0, 0), (0, 1, 0), (1, 1, 0), (2, 0, 0), (3, 0, 0), (2, 1, 0),
             (0.5, 0.5, 0), (5, 5, 0)]
    lines = ["mtllib d.mtl"] + [f"v {x} {y} {z}" for x, y, z in verts]
    lines += [f"vt {x} {y}" for x, y, _ in verts]
    fa = [(1, 2, 3), (2, 4, 3), (1, 4, 8)]  # last: collinear (0,0) (1,1) (.5,.5)
    fb = [(5, 6, 7), (5, 5, 6), (9, 9, 9)]  # repeated vertex; all three the same
    lines += ["usemtl a"] + [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in fa]
    lines += ["usemtl b"] + [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in fb]
    obj = _write(tmp_path / "d.obj", "\n".join(lines) + "\n")
    with pytest.warns(DegenerateTrianglesWarning, match=r"dropped 3 degenerate .* of 6"):
        m = load_mesh(obj)
    assert m.n_faces == 3
    cx = m.vertices[m.faces].mean(1)[:, 0]
    np.testing.assert_array_equal(m.material_ids, np.where(cx > 1.5, 1, 0))
    assert sorted(m.material_ids.tolist()) == [0, 0, 1]
    # UVs were written as (x, y) of each vertex: still matched corner by corner
    np.testing.assert_array_equal(m.uvs, m.vertices[m.faces][:, :, :2])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_mesh(_tetra())  # a clean mesh gives no warning
    with pytest.raises(MeshError, match="all 1 triangles are degenerate"):
        load_mesh((np.array([[0.0, 0, 0], [1, 1, 1], [2, 2, 2]]), np.array([[0, 1, 2]])))


def test_mesh_constructor_validates():
    v, f = _tetra()
    good = dict(vertices=v, faces=f, material_ids=np.zeros(4), material_names=["m"],
                vertex_normals=np.zeros((4, 3)), material_colors=[[1, 1, 1]])
    Mesh(**good)
    with pytest.raises(MeshError, match="material_ids"):
        Mesh(**{**good, "material_ids": np.array([0, 0, 1, 0])})
    with pytest.raises(MeshError, match="vertex_normals"):
        Mesh(**{**good, "vertex_normals": np.zeros((3, 3))})
    with pytest.raises(MeshError, match="albedo_kind"):
        Mesh(**{**good, "albedo_kind": "checker"})
    with pytest.raises(MeshError, match="needs vertex_colors"):
        Mesh(**{**good, "albedo_kind": "vertex"})
    with pytest.raises(MeshError, match="uvs"):
        Mesh(**{**good, "albedo_kind": "texture", "uvs": np.zeros((4, 3, 1)),
                "textures": (np.zeros((2, 2, 3)),), "texture_ids": np.zeros(4)})
