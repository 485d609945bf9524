"""The model (nif_cl.model.model): presets and config round trips, the query machinery (sliding
windows, reconstruction, normals, chunking, rays that start inside the grid) driven by an
exact oracle in place of the network, occluded vs trace, bad input, sizes, and the model
file (bit-identical round trip, truncated / flipped / wrong-version files).  Seeded; R = 16
on the bundled default scene; a few seconds."""
import dataclasses
import json
import struct

import numpy as np
import pytest

from nif_cl import data
from nif_cl.geometry import deform
from nif_cl.training.dataset import DatasetConfig, linearized_first_hit, sample_rays, deformed_bounds
from nif_cl.geometry.grid import InvertedVoxelsError
from nif_cl.rt.ground_truth import GroundTruth
from nif_cl.model.config import (ALBEDO_FIELD_LOSS, ALBEDO_FLOOR_V3, ALBEDO_PRIORITY_V3,
                                 DEFAULT_ALBEDO_FIELD, NORMAL_PRIORITY_V6, half_tables)
from nif_cl.model.model import (FORMAT_VERSION, PRESETS, Model, ModelConfig, ModelFileError,
                          preset)
from nif_cl.rt.trace import TriangleTracer

R = 16


@pytest.fixture(scope="module")
def raw_mesh():
    return data.load("default")


@pytest.fixture(scope="module")
def model(raw_mesh):
    return Model(raw_mesh, deform.Twist(), preset("proposed", resolution=R,
                                                  segments_per_query=2), seed=3)


SLACK = 1e-6


class OracleField:
    """Answers a window exactly in rest space, as a perfect network would: the first hit
    of the window's rest chords with the rest mesh (TriangleTracer, watertight), as
    ``D_rest``, the rest shading normal, albedo and material."""

    def __init__(self, mesh):
        self.mesh = mesh
        self.tracer = TriangleTracer(mesh.vertices, mesh.faces)
        self.n_calls = 0

    def infer(self, points, valid=None, flags=None):
        self.n_calls += 1
        m, P, _ = points.shape
        K = P // 2
        pts = points.astype(np.float64)
        hit = np.zeros(m, bool)
        D = np.zeros(m)
        nrm = np.zeros((m, 3))
        alb = np.zeros((m, 3))
        mat = np.zeros(m, np.int32)
        acc = np.zeros(m)
        for k in range(K):
            r0, r1 = pts[:, 2 * k], pts[:, 2 * k + 1]
            L = np.linalg.norm(r1 - r0, axis=1)
            todo = flags[:, k].astype(bool) & ~hit & (L > 0)
            if todo.any():
                i = np.flatnonzero(todo)
                # the ground truth's chord slack (1e-6 units at both ends, so a surface
                # through a segment joint is found), with unit directions
                t, tri, bary = self.tracer.intersect(r0[i], r1[i] - r0[i], -SLACK, L[i] + SLACK)
                t = np.clip(t, 0.0, L[i])
                h = tri >= 0
                j = i[h]
                hit[j] = True
                D[j] = acc[j] + t[h]
                f = self.mesh.faces[tri[h]]
                b = bary[h].astype(np.float64)
                nrm[j] = np.einsum("nc,ncj->nj", b, self.mesh.vertex_normals[f])
                alb[j] = self.mesh.albedo_at(tri[h].astype(np.int64), b)
                mat[j] = self.mesh.material_ids[tri[h]]
            acc += np.where(flags[:, k].astype(bool), L, 0.0)
        return {"hit_probability": hit.astype(np.float32), "occlusion": np.where(hit, 10., -10.),
                "distance": D, "normal": nrm, "albedo": alb, "material": mat}


def rays_for(model, theta, n, rng, mix):
    th = np.atleast_2d(theta)
    tr = model.traverser()
    b = deformed_bounds(model.deformation, th, tr.rest_corners)
    cfg = DatasetConfig(outside_fraction=mix[0], secondary_fraction=mix[1],
                        interior_fraction=mix[2])
    from nif_cl.training.dataset import kind_counts
    o, d, tmin, kind = sample_rays(kind_counts(n, cfg.fractions), np.zeros(n, np.int64),
                                   model.deformation, th, b, model.mesh, R, rng, cfg)
    return o, d, tmin, kind


class Mirror(deform.Deformation):
    """x -> 1 - x: every voxel inverted (det J = -1), for the inverted-pose error."""

    name = "test-mirror"

    def __init__(self):
        self._parameters = (deform.Parameter("unused", 0.0, 1.0, 0.0),)

    def _forward(self, x, th):
        y = np.array(x, dtype=np.float64)
        y[..., 0] = 1.0 - y[..., 0]
        return y

    def _jacobian(self, x, th):
        J = np.zeros(np.shape(x)[:-1] + (3, 3))
        J[..., 0, 0], J[..., 1, 1], J[..., 2, 2] = -1.0, 1.0, 1.0
        return J

    def _inverse(self, y, th, tol, max_iter):
        return self._forward(y, th)


def angle_deg(a, b):
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1),
                                 np.einsum("ij,ij->i", a, b)))


@pytest.mark.parametrize("K", [1, 3])
def test_trace_with_oracle_equals_linearized_ground_truth(raw_mesh, K):
    """With an exact rest-space oracle as the network, the query machinery (windows of K,
    sliding until a hit, resumed long rays, D_rest -> t, J^-T normals) must reproduce the
    linearized ground truth of the whole ray, also for rays that start inside the grid."""
    m = Model(raw_mesh, deform.Twist(), preset("proposed", resolution=R, segments_per_query=K,
                                               max_segments=4))  # 4 slots: forces resumes
    m.field = OracleField(m.mesh)
    theta = np.array([2.5])
    rng = np.random.default_rng(40 + K)
    o, d, tmin, kind = rays_for(m, theta, 3000, rng, (0.4, 0.3, 0.3))
    pred = m.trace(o, d, theta, tmin=tmin, chunk=1024)
    from nif_cl.rt.traverse import Traverser
    tr = Traverser(m.voxels, max_segments=256).set_pose(m.deformation, theta)
    ref = linearized_first_hit(tr, GroundTruth(m.voxels, m.mesh), o, d, tmin)
    assert ref["hit"].sum() > 1000
    # the oracle's float32 watertight test and the ground truth's can decide a ray grazing
    # a triangle edge differently: allow 0.5 %
    agree = pred["hit"] == ref["hit"]
    assert agree.mean() > 0.995
    for kk in (1, 2):  # secondary and interior rays, which start inside the grid
        assert agree[kind == kk].mean() > 0.99
    both = pred["hit"] & ref["hit"]
    # t: the same float32 segments; the oracle's t along a chord vs the GT's s differ by
    # float32 rounding of ~1-unit values (1e-6) amplified by grazing chords: 1e-4 on 99 %
    dt = np.abs(pred["t"][both] - ref["t"][both])
    assert np.quantile(dt, 0.99) < 1e-4
    # normals through the same J^-T formula: float32 barycentrics -> 0.01 deg on 99 %
    assert np.quantile(angle_deg(pred["normal"][both], ref["normal"][both]), 0.99) < 0.01
    assert (pred["material"][both] == ref["material"][both]).mean() > 0.99
    assert np.quantile(np.abs(pred["albedo"][both] - ref["albedo"][both]).max(1), 0.99) < 1e-3
    assert (pred["t"][pred["hit"]] > tmin[pred["hit"]]).all()
    assert np.isinf(pred["t"][~pred["hit"]]).all() and (pred["material"][~pred["hit"]] == -1).all()
    # occluded makes the same decisions
    assert np.array_equal(m.occluded(o, d, theta, tmin=tmin), pred["hit"])
    # tmax: the traversal ends the last segment at tmax, so its rest chord changes (and
    # may now cross the surface before tmax); the result must match the linearized ground
    # truth with the same tmax, and no hit lies at or past tmax
    tmax = np.where(pred["hit"], pred["t"] * 0.999, 1.0)
    cut = m.trace(o, d, theta, tmin=tmin, tmax=tmax)
    ref_cut = linearized_first_hit(tr, GroundTruth(m.voxels, m.mesh), o, d, tmin, tmax=tmax)
    assert (cut["hit"] == ref_cut["hit"]).mean() > 0.995
    assert (cut["t"][cut["hit"]] < tmax[cut["hit"]]).all()
    assert cut["hit"].sum() < pred["hit"].sum()


@pytest.mark.parametrize("far", [1e3, 1e5])
def test_far_origins_answer_like_near_ones(raw_mesh, far):
    """The same rays with their origins moved ``far`` units back: the float32 traversal's
    tolerance grows with |o|, so Model.trace advances far origins to the grid's bounds in
    float64 and adds the shift back; the answers must be the near rays' answers."""
    m = Model(raw_mesh, deform.Twist(), preset("proposed", resolution=R))
    m.field = OracleField(m.mesh)
    theta = np.array([1.0])
    rng = np.random.default_rng(77)
    o, d, _, _ = rays_for(m, theta, 2000, rng, (1.0, 0.0, 0.0))
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    near = m.trace(o, d, theta)
    fo = o - far * d
    got = m.trace(fo, d, theta)
    assert near["hit"].sum() > 500
    # the advanced origin is a different float32 point of the same ray: rays grazing an edge
    # may decide differently (0.5 %, as for the oracle above)
    assert (got["hit"] == near["hit"]).mean() > 0.995
    both = got["hit"] & near["hit"]
    # t: the near answer plus `far`, in float64 host arithmetic on float32 segment t values
    # of ~2 units (1e-6) plus the rounding of `far` itself (far * 1e-16): 1e-4 on 99 %
    dt = np.abs(got["t"][both] - far - near["t"][both])
    assert np.quantile(dt, 0.99) < 1e-4
    assert (got["material"][both] == near["material"][both]).mean() > 0.99
    # a far ray that ends (tmax) before it reaches the grid hits nothing
    short = m.trace(fo, d, theta, tmax=far * 0.5)
    assert not short["hit"].any()


def test_chunking_is_invisible_and_occluded_agrees(model):
    rng = np.random.default_rng(5)
    theta = np.array([-1.5])
    o, d, tmin, _ = rays_for(model, theta, 2500, rng, (0.6, 0.2, 0.2))
    a = model.trace(o, d, theta, tmin=tmin)
    b = model.trace(o, d, theta, tmin=tmin, chunk=333)
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    assert 0 < a["hit"].sum() < a["hit"].size   # the random network answers both ways
    assert np.array_equal(model.occluded(o, d, theta, tmin=tmin), a["hit"])
    h = a["hit"]
    np.testing.assert_allclose(np.linalg.norm(a["normal"][h], axis=1), 1.0, atol=1e-6)
    assert ((a["albedo"][h] >= 0) & (a["albedo"][h] <= 1)).all()
    assert ((a["material"][h] >= 0) & (a["material"][h] < model.n_materials)).all()


def test_query_bad_input(model):
    o = np.array([[0.5, 0.5, -1.0], [0.5, 0.5, -1.0]])
    with pytest.raises(ValueError, match=r"1 ray direction\(s\) are zero or non-finite.*first at index 1"):
        model.trace(o, np.array([[0, 0, 1.0], [0, 0, 0]]), [0.0])
    with pytest.raises(ValueError, match=r"ray direction\(s\) are zero or non-finite"):
        model.trace(o, np.array([[0, 0, 1.0], [np.nan, 0, 1]]), [0.0])
    with pytest.raises(ValueError, match=r"ray origin\(s\) are NaN, infinite"):
        model.trace(np.array([[np.inf, 0, 0]]), np.array([[0, 0, 1.0]]), [0.0])
    with pytest.raises(ValueError, match="one pose"):
        model.trace(o, o, np.zeros((2, 1)))
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        model.trace(o[:, :2], o[:, :2], [0.0])
    inv = Model(model.mesh, Mirror(), preset("proposed", resolution=R))
    with pytest.raises(InvertedVoxelsError):
        inv.trace(o, np.array([[0, 0, 1.0]] * 2), [0.5])


def test_presets_and_config_round_trip():
    assert PRESETS == ("lsnif-static", "deformed-baseline", "proposed")
    p = preset("proposed")
    b = preset("deformed-baseline")
    s = preset("lsnif-static")
    assert p.field.encoding.n_frequencies == 3 and b.field.encoding.n_frequencies == 0
    assert p.field.loss.weighting == "uncertainty" and b.field.loss.weighting == "fixed"
    assert b.field.network.distance_activation == "sigmoid"
    assert p.field.network is None  # derived: ReLU distance head
    assert (p.distance_space, b.distance_space, s.distance_space) == ("rest", "deformed",
                                                                      "deformed")
    assert (p.static_pose, b.static_pose, s.static_pose) == (False, False, True)
    for name in PRESETS:
        c = preset(name, resolution=24, segments_per_query=3)
        assert c.preset == name and c.resolution == 24
        assert ModelConfig.from_json(c.to_json()) == c
        f = c.resolved_field(4)
        assert (f.n_points, f.n_flags, f.n_materials) == (6, 3, 4)
        assert f.resolved_network().n_in == 6 * f.encoding.n_features_per_point + 3
    # version 2: the same preset with segment midpoints (version 1, the default, without)
    for name in PRESETS:
        v1, v2 = preset(name, resolution=24, segments_per_query=3), preset(name, 2, resolution=24,
                                                                           segments_per_query=3)
        assert not v1.field.midpoints and v2.field.midpoints and preset(name) == preset(name, 1)
        assert not v1.parity_rule and not v2.parity_rule          # K = 3 here: no parity rule
        assert preset(name, 2).parity_rule and not preset(name, 2, parity_rule=False).parity_rule
        assert dataclasses.replace(v2, field=v2.field.with_midpoints(False)) == v1
        assert ModelConfig.from_json(v2.to_json()) == v2
        f = v2.resolved_field(4)
        assert f.midpoints and f.resolved_network().n_in == 9 * f.encoding.n_features_per_point + 3
    # version 3: version 2 with the albedo task's priority raised (uncertainty weighting)
    for name in PRESETS:
        v2, v3 = preset(name, 2), preset(name, 3)
        assert v3.field.midpoints and v3.parity_rule == v2.parity_rule
        assert v3.field.loss.task_priorities == (1.0, 1.0, 1.0, ALBEDO_PRIORITY_V3, 1.0)
        assert v3.field.loss.loss_floors == (0.0, 0.0, 0.0, ALBEDO_FLOOR_V3, 0.0)
        assert dataclasses.replace(v3, field=v3.field.with_albedo_priority(1.0, 0.0)) == v2
        assert ModelConfig.from_json(v3.to_json()) == v3
    assert ALBEDO_PRIORITY_V3 > 1.0 and ALBEDO_FLOOR_V3 > 0.0
    # version 4: version 2 with a separate albedo field (proposed; the baselines: version 2)
    for name in PRESETS:
        v2, v4 = preset(name, 2), preset(name, 4)
        if name == "proposed":
            assert v4.albedo_field == DEFAULT_ALBEDO_FIELD
            assert dataclasses.replace(v4, albedo_field=None) == v2
            assert ModelConfig.from_json(v4.to_json()) == v4
            a = preset(name, 4, segments_per_query=2).resolved_albedo_field()
            assert (a.n_points, a.n_flags, a.n_materials, a.midpoints) == (4, 2, 1, True)
            assert a.loss == ALBEDO_FIELD_LOSS and a.resolved_network().n_in == a.n_in
        else:
            assert v4 == v2 and v4.albedo_field is None
        assert v2.albedo_field is None and v2.resolved_albedo_field() is None
    # version 5: version 4 with float16 hash tables in both proposed fields (baselines: 2)
    for name in PRESETS:
        v4, v5 = preset(name, 4), preset(name, 5)
        if name == "proposed":
            assert v5.field.encoding.table_dtype == "float16"
            assert v5.albedo_field.encoding.table_dtype == "float16"
            assert v4.field.encoding.table_dtype == "float32"
            assert half_tables(v4) == v5 and ModelConfig.from_json(v5.to_json()) == v5
        else:
            assert v5 == v4 == preset(name, 2)
    # version 6: version 5 with the distance prior at the resolution (baselines: 2)
    for name in PRESETS:
        v5, v6 = preset(name, 5, resolution=24), preset(name, 6, resolution=24)
        if name == "proposed":
            assert v6.field.prior_resolution == 24 and v5.field.prior_resolution == 0
            assert v6.field.loss.task_priorities == (1.0, 1.0, NORMAL_PRIORITY_V6, 1.0, 1.0)
            assert dataclasses.replace(v6, field=dataclasses.replace(
                v6.field, prior_resolution=0, loss=v5.field.loss)) == v5
            assert v6.albedo_field.prior_resolution == 0
            assert ModelConfig.from_json(v6.to_json()) == v6
            assert preset(name, 6).field.prior_resolution == 32      # the default R
        else:
            assert v6 == v5 == preset(name, 2, resolution=24)
    with pytest.raises(ValueError, match="albedo_field must be a FieldConfig"):
        preset("proposed", albedo_field={"width": 32})
    for bad in (0, 8, True, "2"):
        with pytest.raises(ValueError, match="unknown preset version"):
            preset("proposed", version=bad)
    with pytest.raises(ValueError, match="unknown preset"):
        preset("nope")
    with pytest.raises(ValueError, match="unknown ModelConfig"):
        preset("proposed", bogus=1)
    with pytest.raises(ValueError, match="distance_space"):
        ModelConfig(distance_space="world")


def test_sizes_and_info(model):
    b = model.nbytes_breakdown()
    assert set(b) == {"hash_grid", "mlp", "loss", "occupancy"}
    assert model.nbytes == sum(b.values()) and b["occupancy"] == R ** 3 // 8
    assert b["hash_grid"] + b["mlp"] + b["loss"] == model.field.nbytes
    ref = model.reference_nbytes()
    assert ref["total"] == ref["mesh"] + ref["bvh"] and ref["bvh"] > 0
    assert ref["mesh"] == model.mesh.n_vertices * 12 + model.mesh.n_faces * 12
    info = model.info()
    json.dumps(info)
    assert info["preset"] == "proposed" and info["n_materials"] == 4


def test_normalization_and_transform(raw_mesh):
    m = Model(raw_mesh, deform.Twist(), preset("proposed", resolution=R))
    lo, hi = m.mesh.bounds
    assert (lo >= 0).all() and (hi <= 1).all()
    np.testing.assert_allclose(m.transform.apply(raw_mesh.vertices), m.mesh.vertices,
                               atol=1e-12)
    # a mesh already in the rest cube is taken as it is (identity transform)
    m2 = Model(m.mesh, deform.Twist(), preset("proposed", resolution=R))
    assert m2.transform.scale == 1.0 and np.array_equal(m2.mesh.vertices, m.mesh.vertices)
    assert np.array_equal(m2.voxels.occupancy, m.voxels.occupancy)


# --------------------------------------------------------------------------- model file

@pytest.fixture(scope="module")
def saved(model, tmp_path_factory):
    # move the parameters off their initial values with a few real steps, so a load that
    # silently fell back to a fresh init would not match
    from nif_cl.training.trainer import TrainConfig, train
    train(model, TrainConfig(steps=40, batch_size=2048, validate_every=0, progress=False,
                             dataset=DatasetConfig(rays_per_chunk=2048, poses_per_chunk=2)))
    p = tmp_path_factory.mktemp("model") / "m.nif"
    model.save(p)
    return p


def test_save_load_bit_identical(model, saved, raw_mesh):
    m2 = Model.load(saved)
    assert m2.mesh is None
    assert m2.config == model.config and m2.deformation.to_json() == model.deformation.to_json()
    assert np.array_equal(m2.voxels.occupancy, model.voxels.occupancy)
    assert np.array_equal(m2.field.get_params(), model.field.get_params())
    assert m2.training["steps"] == 40
    rng = np.random.default_rng(8)
    theta = np.array([1.2])
    o, d, tmin, _ = rays_for(model, theta, 3000, rng, (0.6, 0.2, 0.2))
    a = model.trace(o, d, theta, tmin=tmin)
    b = m2.trace(o, d, theta, tmin=tmin)
    assert a["hit"].sum() > 100
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    # attaching the mesh in its own units (the stored transform) gives the same rest mesh
    m2.attach_mesh(raw_mesh)
    np.testing.assert_allclose(m2.mesh.vertices, model.mesh.vertices, atol=1e-12)
    shrunk = m2.mesh.copy_with(vertices=0.5 + 0.8 * (m2.mesh.vertices - 0.5),
                               vertex_normals=m2.mesh.vertex_normals)
    with pytest.raises(ValueError, match="differs from the model's occupancy"):
        m2.attach_mesh(shrunk, normalize=False)
    with pytest.raises(ValueError, match="does not fit the rest cube"):
        m2.attach_mesh(data.load("teapot"))
    assert not list(saved.parent.glob(".m.nif.*"))   # no temp file left behind


def test_corrupt_files_rejected(saved, tmp_path):
    raw = saved.read_bytes()

    def bad(data, match):
        p = tmp_path / "bad.nif"
        p.write_bytes(data)
        with pytest.raises(ModelFileError, match=match):
            Model.load(p)

    bad(raw[: len(raw) // 2], "truncated")
    bad(raw[:20], "truncated")
    bad(raw[:-1], "truncated")
    bad(raw + b"\0", "unexpected bytes")
    flip = bytearray(raw)
    flip[len(raw) - 1000] ^= 0x01          # a parameter byte
    bad(bytes(flip), "checksum mismatch")
    flip = bytearray(raw)
    flip[40] ^= 0x20                       # a header byte
    bad(bytes(flip), "checksum mismatch|header")
    wrong = bytearray(raw)
    struct.pack_into("<I", wrong, 8, FORMAT_VERSION + 1)
    bad(bytes(wrong), f"format version {FORMAT_VERSION + 1}, this nif_cl reads version "
                      f"{FORMAT_VERSION}")
    bad(b"PK\x03\x04" + raw[4:], "not a nif_cl model file")
    with pytest.raises(FileNotFoundError):
        Model.load(tmp_path / "missing.nif")
    assert issubclass(ModelFileError, ValueError)


def test_hit_threshold_config(model):
    """ModelConfig.hit_threshold reaches the query engine (rebuilt when the config changes)
    and moves the decisions: a lower threshold decides at least as many rays."""
    import dataclasses

    rng = np.random.default_rng(41)
    theta = np.array([0.7])
    o, d, tmin, _ = rays_for(model, theta, 2000, rng, (0.6, 0.2, 0.2))
    base_cfg = model.config
    try:
        a = model.intersect(o, d, theta, tmin=tmin)
        model.config = dataclasses.replace(base_cfg, hit_threshold=0.2)
        assert model.query_engine().hit_threshold == float(np.float32(0.2))
        b = model.intersect(o, d, theta, tmin=tmin)
        assert b["hit"].sum() >= a["hit"].sum()
        assert (b["hit"] | ~a["hit"]).all()      # a hit at 0.5 stays a hit at 0.2
    finally:
        model.config = base_cfg
    with pytest.raises(ValueError, match="hit_threshold must be a number in"):
        dataclasses.replace(base_cfg, hit_threshold=0.0)


def test_per_call_hit_threshold(model):
    """trace/occluded(hit_threshold=x) answer exactly what a model whose
    config.hit_threshold is x answers (bit for bit), leave the config and its engine alone,
    keep at most MAX_EXTRA_ENGINES extra engines, and refuse values outside (0, 1)."""
    rng = np.random.default_rng(43)
    theta = np.array([0.6])
    o, d, tmin, _ = rays_for(model, theta, 1500, rng, (0.6, 0.2, 0.2))
    base_cfg = model.config
    main_engine = model.query_engine()
    a = model.trace(o, d, theta, tmin=tmin, hit_threshold=0.2)
    occ = model.occluded(o, d, theta, tmin=tmin, hit_threshold=0.2)
    assert model.config is base_cfg and model.query_engine() is main_engine
    try:
        model.config = dataclasses.replace(base_cfg, hit_threshold=0.2)
        b = model.trace(o, d, theta, tmin=tmin)
        b_occ = model.occluded(o, d, theta, tmin=tmin)
    finally:
        model.config = base_cfg
    for k in ("hit", "t", "normal", "albedo", "material"):
        assert np.array_equal(a[k], b[k]), k
    assert np.array_equal(occ, b_occ) and np.array_equal(occ, a["hit"])
    plain = model.trace(o, d, theta, tmin=tmin)
    same = model.trace(o, d, theta, tmin=tmin, hit_threshold=base_cfg.hit_threshold)
    assert np.array_equal(plain["t"], same["t"]) and np.array_equal(plain["hit"], same["hit"])
    assert (a["hit"] | ~plain["hit"]).all()      # a hit at 0.5 stays a hit at 0.2
    for thr in (0.1, 0.15, 0.25, 0.3, 0.35, 0.4):
        model.occluded(o[:64], d[:64], theta, hit_threshold=thr)
    assert len(model._extra_engines) == Model.MAX_EXTRA_ENGINES
    assert list(model._extra_engines) == [float(np.float32(x)) for x in (0.25, 0.3, 0.35, 0.4)]
    for bad in (0.0, 1.0, -0.1, True, "0.3", float("nan")):
        with pytest.raises(ValueError, match="hit_threshold must be None or a number in"):
            model.trace(o[:4], d[:4], theta, hit_threshold=bad)


def test_render_hole_pass_on_a_model(model, saved):
    """render()'s hole pass on a real model: pixels it did not fill are the plain render's
    (hole_threshold=None) bit for bit, and each filled pixel is exactly
    model.trace(..., hit_threshold=DEFAULT_HOLE_THRESHOLD) of its ray (the depth-guided
    stage off); the pass only ever adds hits, at pixels that missed.  With the depth-guided
    stage (the default) every pixel it adds is exactly model.trace of its ray over its hit
    neighbours' depths +- 1 voxel at DEFAULT_HOLE_DEPTH_THRESHOLD."""
    from nif_cl.evaluation import metrics, render
    from nif_cl.evaluation.camera import Camera

    theta = np.array([0.8])
    cam = Camera(eye=(0.5, -1.2, 0.7), target=(0.5, 0.5, 0.5), fov_deg=45, width=40,
                 height=36)
    plain = render.render(model, cam, theta, hole_threshold=None)
    auto = render.render(model, cam, theta, hole_depth_threshold=None)
    assert plain.filled is not None and not plain.filled.any()
    f = auto.filled
    assert not (f & plain.hit).any() and (auto.hit == (plain.hit | f)).all()
    for k in ("hit", "t", "normal", "albedo", "material"):
        assert np.array_equal(getattr(auto, k)[~f], getattr(plain, k)[~f]), k
    o, d = cam.rays()
    q = model.trace(o, d, theta, hit_threshold=render.DEFAULT_HOLE_THRESHOLD)
    lo = render.Image.from_query(q, cam)
    for k in ("hit", "t", "normal", "albedo", "material"):
        assert np.array_equal(getattr(auto, k)[f], getattr(lo, k)[f]), k
    # (``saved`` trained the model 40 steps) a few isolated misses are filled at this size,
    # so the checks above are not vacuous
    assert metrics.isolated_misses(plain.hit).any() and f.any()
    # the depth-guided stage: it only adds hits to what the threshold passes left
    full = render.render(model, cam, theta)
    g = full.filled & ~f
    assert (full.hit == (auto.hit | g)).all()
    for k in ("hit", "t", "normal", "albedo", "material"):
        assert np.array_equal(getattr(full, k)[~g], getattr(auto, k)[~g]), k
    # (the stage adds a few pixels on this 40-step model, so the checks below are not vacuous)
    assert g.any()
    ys, xs = np.nonzero(g)
    # each added pixel whose neighbours the stage saw as they are in ``auto`` (no other
    # added pixel beside it): its ray over the neighbours' depths +- 1 voxel at DEFAULT_HOLE_DEPTH_THRESHOLD
    lone = np.array([g[max(y - 1, 0):y + 2, max(x - 1, 0):x + 2].sum() == 1
                     for y, x in zip(ys, xs)])
    ys, xs = ys[lone], xs[lone]
    assert len(ys)
    a, b = metrics.neighbour_depths(auto.hit, auto.t, ys, xs)
    m = metrics.HOLE_DEPTH_MARGIN_VOXELS / model.resolution
    k = ys * cam.width + xs
    q = model.trace(o[k], d[k], theta, tmin=a - m, tmax=b + m,
                    hit_threshold=render.DEFAULT_HOLE_DEPTH_THRESHOLD)
    assert q["hit"].all()
    np.testing.assert_array_equal(q["t"], full.t[ys, xs])
    np.testing.assert_array_equal(q["normal"], full.normal[ys, xs])
