"""Float16 hash tables (EncodingConfig.table_dtype = "float16", preset version 5).

The ``tables_to_half`` kernel against its twin (NumPy ``astype(float16)``: round to nearest,
ties to even, subnormals, the overflow edge); ``encode_forward_half`` against the float64
encoding twin on the rounded tables and bit for bit against the float32 kernel given them;
a float16 field trains exactly as a float32 one and answers as the float32 field of its
rounded tables; the model: bytes, file round trip, :meth:`Model.with_table_dtype`, clear
errors.  Seeded; small configs (R = 16) so the suite stays short.
"""
import dataclasses

import numpy as np
import pyopencl.array as cla
import pytest

from nif_cl import data
from nif_cl.geometry import deform
from nif_cl.model.config import PRESET_VERSIONS, half_tables, preset
from nif_cl.model.model import Model
from nif_cl.nn.encoding import Encoding, EncodingConfig, round_tables_half
from nif_cl.nn.field import FieldConfig, NeuralField
from nif_cl.reference import encoding as R
from nif_cl.training import autosize as A

MIXED = dict(n_frequencies=0, n_levels=3, base_resolution=8, per_level_scale=2.0,
             n_features_per_level=2, log2_hashmap_size=12)
R16 = 16


def _edge_values():
    """float32 values at the float16 rounding edges: ties (to even), subnormals, the
    largest finite half and just below its overflow threshold, signed zero."""
    h = np.float16
    one_ulp = float(np.spacing(h(1.0)))                   # 2^-10
    v = [0.0, -0.0, 1.0, 1.0 + one_ulp / 2, 1.0 + 1.5 * one_ulp,      # ties: down, up (even)
         1.0 + one_ulp / 2 + 2**-20,                      # just above a tie: up
         6.1e-5, 5.96e-8, 2.98e-8, 2.99e-8, 1e-9,         # subnormals, half of the smallest
         65504.0, -65504.0, 65519.0, -65519.99,           # below 65520: finite
         0.1, -0.3, 3.14159]
    return np.array(v, np.float32)


def test_tables_to_half_kernel_matches_numpy(queue):
    """Bit-exact: vstore_half_rte and NumPy's float32 -> float16 cast both round to nearest,
    ties to even, with subnormals (no tolerance: the same IEEE operation)."""
    enc = Encoding(EncodingConfig(**MIXED), queue)
    rng = np.random.default_rng(0)
    tab = rng.standard_normal(enc.n_params).astype(np.float32) * np.float32(3.0)
    e = _edge_values()
    tab[:e.size] = e
    buf = cla.to_device(queue, np.concatenate([np.full(16, 7.0, np.float32), tab]))
    got = enc.to_half(buf, 16).get()
    want = tab.astype(np.float16)
    assert np.array_equal(got.view(np.uint16), want.view(np.uint16))   # signs of zero too
    assert np.array_equal(round_tables_half(tab), want.astype(np.float32))
    # the rounding really happened (a float32 copy would fail this)
    assert np.abs(want.astype(np.float32) - tab).max() > 0


@pytest.mark.parametrize("bad", [65520.0, -1e5, np.inf, np.nan])
def test_overflow_or_non_finite_raises(queue, bad):
    """A value the float16 tables cannot hold raises FloatingPointError naming the cause,
    in the kernel (to_half) and the host twin (round_tables_half; NaN/inf in float32 are
    not an overflow there, but the kernel refuses every non-finite half)."""
    enc = Encoding(EncodingConfig(**MIXED), queue)
    tab = np.zeros(enc.n_params, np.float32)
    tab[123] = bad
    with pytest.raises(FloatingPointError, match="float16"):
        enc.to_half(cla.to_device(queue, tab), 0)
    if np.isfinite(bad):
        with pytest.raises(FloatingPointError, match="overflows float16"):
            round_tables_half(tab)


@pytest.mark.parametrize("decode", ["bits", "vload_half"])
def test_forward_half_matches_twin_and_float32_kernel(queue, decode):
    """encode_forward_half, with either decode of the 16-bit patterns (the integer rebuild,
    the default on CPUs, or vload_half): bit-identical to encode_forward given the rounded tables
    (both decodes are exact, then the same float32 arithmetic), and within 1e-6 of the
    float64 twin on the rounded tables (as test_encoding's grid test: float32 weights and an
    8-term float32 sum of |w f| <= 1); the rounding itself moves the features by up to ~2^-11
    of the table values, which the test also sees.  The tables span 10^-9..1 in magnitude,
    so many values are float16 subnormals or round to (signed) zero, plus the edge values."""
    for kw in (MIXED, dict(log2_hashmap_size=14)):      # grid-only mixed dense/hashed; PE
        c = EncodingConfig(**kw)
        enc = Encoding(c, queue, half_decode=decode)
        assert enc.half_decode == decode
        rng = np.random.default_rng(2)
        tab = (rng.uniform(-1, 1, enc.n_params) * 10.0 ** rng.uniform(-9, 0, enc.n_params)
               ).astype(np.float32)
        e = _edge_values()
        tab[:e.size] = np.clip(e, -1, 1)
        pts = np.random.default_rng(3).uniform(0, 1, (301, 3, 3)).astype(np.float32)
        pts[0, 0], pts[0, 1] = 0.0, 1.0
        rt = round_tables_half(tab)
        sub = np.abs(rt) < 2.0 ** -14
        assert (sub & (rt != 0)).mean() > 0.1 and (rt == 0).any()   # subnormals exercised
        h = enc.to_half(cla.to_device(queue, tab), 0)
        out = cla.zeros(queue, (301, enc.n_output_dims(3)), np.float32)
        enc.forward(h, 0, pts, out)
        half = out.get()
        assert np.array_equal(half, enc.encode(rt, pts))
        if c.n_frequencies == 0:
            np.testing.assert_allclose(half, R.forward(rt, pts, c), rtol=0, atol=1e-6)
        full = enc.encode(tab, pts)
        assert 0 < np.abs(half - full).max() <= 8 * 2**-11   # <= sum of w |f - round(f)|
    # dtype checks: a float64 table buffer is refused by name
    with pytest.raises(ValueError, match="float32 or float16"):
        enc.forward(cla.zeros(queue, enc.n_params, np.float64), 0, pts, out)
    with pytest.raises(ValueError, match="half_decode"):
        Encoding(EncodingConfig(**MIXED), queue, half_decode="fast")


def test_forward_half_subnormal_tables_exact(queue):
    """Tables of nothing but float16 subnormals and zeros, +-, every pattern: both decodes
    give the float32 kernel's features on the same values bit for bit, and those features are
    not flushed (a decode that zeroed subnormals would return zeros, one that got their
    exponent step wrong would be off by powers of two)."""
    c = EncodingConfig(**MIXED)
    bits = np.arange(0, 0x0400, dtype=np.uint16)
    vals = np.concatenate([bits, bits | 0x8000]).view(np.float16).astype(np.float32)
    pts = np.random.default_rng(4).uniform(0, 1, (257, 2, 3)).astype(np.float32)
    for decode in ("bits", "vload_half"):
        enc = Encoding(c, queue, half_decode=decode)
        tab = np.resize(vals, enc.n_params)
        h = enc.to_half(cla.to_device(queue, tab), 0)
        assert np.array_equal(h.get().astype(np.float32), tab)
        out = cla.zeros(queue, (257, enc.n_output_dims(2)), np.float32)
        enc.forward(h, 0, pts, out)
        got = out.get()
        assert np.array_equal(got, enc.encode(tab, pts))
        assert (got != 0).mean() > 0.9 and np.abs(got).max() < 2.0 ** -14


def _field(table_dtype, seed=5):
    fc = FieldConfig(encoding=EncodingConfig(n_frequencies=1, n_levels=2, base_resolution=8,
                                             log2_hashmap_size=10, table_dtype=table_dtype),
                     width=16, hidden_layers=1, n_points=2, n_flags=1)
    return NeuralField(fc, seed=seed)


def _batch(rng, n):
    pts = rng.uniform(0, 1, (n, 2, 3)).astype(np.float32)
    tgt = np.zeros((n, 8), np.float32)
    tgt[:, 0] = rng.random(n) < 0.5
    tgt[:, 1] = rng.uniform(0, 0.1, n)
    nrm = rng.standard_normal((n, 3))
    tgt[:, 2:5] = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
    tgt[:, 5:8] = rng.random((n, 3))
    return pts, tgt, np.zeros(n, np.int32)


def test_field_trains_in_float32_and_answers_with_rounded_tables():
    """A float16 field's training is the float32 field's bit for bit (the float32 tables are
    the master copy); its answers are exactly those of the float32 field holding the rounded
    tables, also after further steps (the float16 copy is remade when the tables change)."""
    f32, f16 = _field("float32"), _field("float16")
    assert np.array_equal(f32.get_params(), f16.get_params())
    rng = np.random.default_rng(11)
    probe = rng.uniform(0, 1, (500, 2, 3)).astype(np.float32)
    for step in range(3):
        pts, tgt, lab = _batch(np.random.default_rng(100 + step), 256)
        f32.train_step(pts, None, None, tgt, lab)
        f16.train_step(pts, None, None, tgt, lab)
        assert np.array_equal(f32.get_params(), f16.get_params())
        a = f16.infer(probe)
        ref = _field("float32")
        ref.set_params(f16.query_params())
        b = ref.infer(probe)
        for k in ("hit_probability", "distance", "normal", "albedo", "material"):
            assert np.array_equal(a[k], b[k]), (step, k)
        # and not the float32 field's own answers (the rounding is visible in the outputs)
        assert not np.array_equal(a["distance"], f32.infer(probe)["distance"])
    assert f16.nbytes_breakdown()["hash_grid"] == 2 * f16.config.encoding.n_params
    assert f16.nbytes == f32.nbytes - 2 * f32.config.encoding.n_params


@pytest.fixture(scope="module")
def mesh():
    return data.load("default")


def _scrambled(m, seed):
    for i, f in enumerate([m.field] + ([m.albedo_field] if m.albedo_field else [])):
        p = f.get_params()
        b = f.layout["encoding"]
        p[b.offset:b.end] = np.random.default_rng(seed + i).uniform(-3.0, 3.0, b.size)
        f.set_params(p)
    return m


def _rays(m, theta, n, rng):
    from test_query import rays_for
    return rays_for(m, theta, n, rng, (0.4, 0.3, 0.3))


def test_preset_version_5():
    """Version 5 is version 4 with float16 tables in both of proposed's fields; the
    baselines are version 2's; version 5's training config is version 4's but for the
    table dtype, and version 5 takes the bytes config_nbytes says."""
    assert 5 in PRESET_VERSIONS
    v4, v5 = preset("proposed", 4), preset("proposed", 5)
    assert v5.field.encoding.table_dtype == v5.albedo_field.encoding.table_dtype == "float16"
    assert v4.field.encoding.table_dtype == "float32"
    assert half_tables(v4) == v5 and half_tables(v5, "float32") == v4
    for name in ("deformed-baseline", "lsnif-static"):
        assert preset(name, 5) == preset(name, 2)
    with pytest.raises(ValueError, match="albedo field is not searched"):
        A.knobs_to_config(A.DEFAULT_START, None, preset_version=5)
    with pytest.raises(ValueError, match="table_dtype"):
        EncodingConfig(table_dtype="bfloat16")


def test_model_v5_bytes_trace_file_and_conversion(mesh, tmp_path):
    """A version-5 model: half the table bytes (config_nbytes agrees); its trace equals,
    bit for bit, the trace of the version-4 model holding the rounded tables
    (Model.with_table_dtype('float32') of it), and differs from the unrounded version-4
    model's; the file round trip keeps every answer; converting the version-4 model gives
    the same model as the version-5 one."""
    cfg4 = preset("proposed", 4, resolution=R16)
    m4 = _scrambled(Model(mesh, deform.Twist(), cfg4, seed=2), 40)
    m5 = m4.with_table_dtype("float16")
    assert m5.config == preset("proposed", 5, resolution=R16)
    tables = (m4.field.config.encoding.n_params + m4.albedo_field.config.encoding.n_params)
    assert m5.nbytes == m4.nbytes - 2 * tables
    assert A.config_nbytes(m5.config, m5.n_materials) == m5.nbytes
    assert m5.nbytes_breakdown()["hash_grid"] == m4.nbytes_breakdown()["hash_grid"] // 2
    theta = np.array([1.1])
    o, d, tmin = _rays(m4, theta, 2000, np.random.default_rng(7))
    a5 = m5.trace(o, d, theta, tmin=tmin)
    assert a5["hit"].sum() > 100
    back = m5.with_table_dtype("float32")       # float32 tables holding the float16 values
    assert back.config == cfg4
    b = back.trace(o, d, theta, tmin=tmin)
    for k in a5:
        assert np.array_equal(np.asarray(a5[k]), np.asarray(b[k])), k
    a4 = m4.trace(o, d, theta, tmin=tmin)
    assert not np.array_equal(a4["t"], a5["t"])
    path = m5.save(tmp_path / "v5.nif")
    loaded = Model.load(path)
    assert loaded.config == m5.config and loaded.nbytes == m5.nbytes
    c = loaded.trace(o, d, theta, tmin=tmin)
    for k in a5:
        assert np.array_equal(np.asarray(a5[k]), np.asarray(c[k])), k
    occ5 = m5.occluded(o, d, theta, tmin=tmin)
    assert np.array_equal(occ5, back.occluded(o, d, theta, tmin=tmin))
    with pytest.raises(ValueError, match="dtype must be one of"):
        m4.with_table_dtype("float8")


def test_conversion_overflow_is_a_clear_error(mesh):
    """A table value beyond the float16 range: with_table_dtype refuses at once, naming it
    (not a query full of infinities later)."""
    m = Model(mesh, deform.Twist(), preset("proposed", 2, resolution=R16), seed=1)
    p = m.field.get_params()
    p[m.field.layout["encoding"].offset + 9] = 1e6
    m.field.set_params(p)
    with pytest.raises(FloatingPointError, match="overflows float16"):
        m.with_table_dtype("float16")
    # a float16 field whose float32 master drifts out of range: the query says so
    m16 = Model(mesh, deform.Twist(), half_tables(preset("proposed", 2, resolution=R16)), seed=1)
    m16.field.set_params(p)
    theta = np.array([0.5])
    o, d, tmin = _rays(m16, theta, 50, np.random.default_rng(3))
    with pytest.raises(FloatingPointError, match="float16"):
        m16.trace(o, d, theta, tmin=tmin)


def test_v5_with_training_matches_v4(mesh):
    """A short version-5 training run leaves exactly version 4's parameters (both fields):
    the float16 copy is for the queries only."""
    from nif_cl.training.trainer import TrainConfig, train

    small = dataclasses.replace(
        preset("proposed", 4).albedo_field, width=16, hidden_layers=1,
        encoding=EncodingConfig(n_frequencies=0, n_levels=1, base_resolution=8,
                                n_features_per_level=2, log2_hashmap_size=10))
    cfg4 = preset("proposed", 4, resolution=R16, albedo_field=small)
    runs = {}
    for v, cfg in ((4, cfg4), (5, half_tables(cfg4))):
        m = Model(mesh, deform.Twist(), cfg, seed=4)
        # validation every 3 steps: queries between steps use (and remake) the float16 copy
        train(m, TrainConfig(steps=6, batch_size=512, seed=4, progress=False,
                             validate_every=3, n_val_poses=1))
        runs[v] = m
    for f in ("field", "albedo_field"):
        assert np.array_equal(getattr(runs[4], f).get_params(), getattr(runs[5], f).get_params())
