"""Property / fuzz tests over the public API: meshes, poses, rays, model bytes, sizes.

Every property states the same contract for arbitrary input: the call returns a result
that satisfies the documented invariants (shapes, dtypes, ``hit`` iff ``t`` finite, unit
normals on hits, ...) or raises one of the library's documented error types -- a
``ValueError`` (``MeshError``, ``ModelFileError``, ``InvertedVoxelsError``,
``DeformationInverseError``, ``VoxelizeMemoryError``, ``PoseOutsideBoxError``,
``UnrepresentablePoseError`` are all ``ValueError``\\ s; ``ModelFileError`` alone for model
bytes) with a non-empty one-line message; ``TypeError`` only where it is documented or
where the input is not array-like at all (numpy itself refuses its type).  Anything else
(``IndexError``, ``KeyError``, ``AttributeError``, pyopencl errors, ``RuntimeError`` or
``MemoryError`` from deep inside) is a failure, as is a call slower than
:data:`CALL_SECONDS` or one that grows the peak RSS by more than :data:`CALL_BYTES`
(Linux ``/proc/self/clear_refs`` resets the peak before each call).

Hypothesis runs derandomized (a fixed seed per property) with a small CI budget
(:data:`PROPERTIES`, ``examples``): the whole file takes well under a minute on 2 cores.
``python bench/fuzz.py --examples 2000 --seed N`` runs the same properties longer (it
imports :data:`PROPERTIES` and :func:`hypothesis_test` from here: one copy of each
property).  Defects found are pinned by ``xfail(strict=True)`` tests with a minimal
reproducer (bottom of the file) and excluded from the properties by
:func:`known_defect`, so the fuzzers keep looking for new ones.

Shared objects (R = 8 models on the bundled default scene, a tracer, a model file) are
built once per process (``functools.cache``).  Every call runs under an address-space cap
(:func:`address_space_guard`, 3 GiB above the current size), so a runaway allocation fails
the property instead of OOM-killing the machine.

Defects found and fixed (each a regression test ``test_defect_*`` at the bottom, the
properties asserting the same): ``Model.from_bytes`` allocated the network a header declares
before checking it; ``freq_scale`` beyond float32 made ``from_bytes`` raise
``KernelBuildError``; ``from_bytes`` did not check the values of ``voxels.eps`` /
``transform.resolution``; ``Camera`` bounded neither the image size nor the type of
``width`` / ``height`` and accepted a non-finite ``up``; ``load_mesh((v, f))`` with 0-d faces
raised ``TypeError``.  None is pinned as a known defect now.
"""
from __future__ import annotations

import collections
import contextlib
import dataclasses
import functools
import hashlib
import json
import math
import resource
import shutil
import struct
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import pyopencl as cl
import pytest
from hypothesis import HealthCheck, given, seed as hypothesis_seed, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from nif_cl import data
from nif_cl.geometry import deform
from nif_cl.evaluation.camera import MAX_RENDER_PIXELS, Camera
from nif_cl.geometry.deform import DeformationInverseError  # noqa: F401  (a documented ValueError)
from nif_cl.geometry.grid import DeformedGrid, InvertedVoxelsError  # noqa: F401
from nif_cl.geometry.mesh import Mesh, MeshError, SUPPORTED_FORMATS, load_mesh
from nif_cl.model.model import Model, ModelConfig, ModelFileError, preset
from nif_cl.rt.trace import BvhStackOverflowError, TriangleTracer, trace_reference
from nif_cl.training.trainer import MAX_SIZES, TrainConfig
from nif_cl.geometry.voxelize import voxelize

R = 8
#: a call slower than this fails (a kernel build for a new configuration takes 1-3 s)
CALL_SECONDS = 8.0
#: a call whose peak RSS grows by more than this fails ("never an unbounded allocation")
CALL_BYTES = 500 << 20
DOCUMENTED = (ValueError,)
#: address space a call may add (RLIMIT_AS during the call): a runaway allocation then
#: fails inside the call (and the property with it) instead of OOM-killing the machine
GUARD_BYTES = 3 << 30


# =========================================================================== the contract

@dataclasses.dataclass
class Outcome:
    result: object = None
    error: BaseException | None = None
    warnings: list = dataclasses.field(default_factory=list)
    seconds: float = 0.0
    grown: int = 0

    @property
    def ok(self) -> bool:
        return self.error is None


#: per-property counters (results, error types, known defects skipped), read by bench/fuzz.py
STATS: dict = collections.defaultdict(collections.Counter)
_CURRENT = ["-"]


def _status_kb(key):
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key):
                return int(line.split()[1]) * 1024
    return None


def _reset_peak():
    """Current RSS, with the peak (VmHWM) reset to it where Linux allows; else None."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return _status_kb("VmRSS:")
    except OSError:
        return None


def _peak():
    try:
        return _status_kb("VmHWM:")
    except OSError:
        return None


def note(what):
    """Count an event for the current property (bench/fuzz.py prints the counters)."""
    STATS[_CURRENT[0]][what] += 1


def arraylike(x) -> bool:
    """Whether numpy can even try to read ``x`` as numbers (a TypeError from it means the
    input's *type* is wrong, which Python code reports as TypeError)."""
    try:
        np.asarray(x, dtype=np.float64)
    except TypeError:
        return False
    except (ValueError, OverflowError):
        return True
    return True


@contextlib.contextmanager
def address_space_guard(extra=GUARD_BYTES):
    """Cap the address space at its current size + ``extra`` for the block (restored
    after); a no-op where /proc or RLIMIT_AS is unavailable."""
    try:
        soft, hard = resource.getrlimit(resource.RLIMIT_AS)
        cap = _status_kb("VmSize:") + int(extra)
    except (OSError, ValueError, TypeError, AttributeError):
        yield
        return
    if soft != resource.RLIM_INFINITY and soft <= cap:
        yield
        return
    if hard != resource.RLIM_INFINITY:
        cap = min(cap, hard)
    resource.setrlimit(resource.RLIMIT_AS, (cap, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


def attempt(fn, *args, errors=DOCUMENTED, seconds=CALL_SECONDS, nbytes=CALL_BYTES, **kw):
    """Call ``fn``: its result, or one of ``errors`` with a non-empty one-line message; any
    other exception propagates (the property fails).  Also bounded in time and memory."""
    rss0 = _reset_peak()
    t0 = time.perf_counter()
    out = Outcome()
    with warnings.catch_warnings(record=True) as caught, address_space_guard():
        warnings.simplefilter("always")
        try:
            out.result = fn(*args, **kw)
        except errors as exc:
            out.error = exc
    out.seconds = time.perf_counter() - t0
    out.warnings = [w for w in caught]
    peak = _peak()
    out.grown = 0 if rss0 is None or peak is None else max(0, peak - rss0)
    name = getattr(fn, "__qualname__", repr(fn))
    if out.error is not None:
        msg = str(out.error)
        assert msg.strip(), f"{name}: {type(out.error).__name__} with an empty message"
        assert "\n" not in msg, f"{name}: {type(out.error).__name__} message is not one " \
                                f"line: {msg!r}"
        note(f"error {type(out.error).__name__}")
    else:
        note("result")
    assert out.seconds < seconds, f"{name} took {out.seconds:.1f} s (limit {seconds} s)"
    assert out.grown < nbytes, f"{name} grew the peak RSS by {out.grown / 2**20:.0f} MiB " \
                               f"(limit {nbytes / 2**20:.0f} MiB)"
    return out


def known_defect(tag):
    """Skip an input that hits defect ``tag`` (pinned by an xfail test below); counted."""
    note(f"known defect skipped: {tag}")


# =========================================================================== strategies

SPECIAL = [0.0, -0.0, 5e-324, 1e-300, 1e-30, 1e-7, 0.5, 1.0, -1.0, 1e7, 1e12, 1e20, 1e30,
           3.4e38, 3.5e38, 1e100, 1e300, 1.7e308, -1e30, -1e300, math.inf, -math.inf,
           math.nan]
special = st.sampled_from(SPECIAL)
any_float = st.one_of(special, st.floats(width=64))     # NaN and inf included
ODD = [None, "abc", b"xyz", [], [[]], [1.0, [2.0, 3.0]], {"a": 1}, object(), (1, 2, 3),
       True, 7, 2.5]
odd = st.sampled_from(ODD)
shapes = hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=4)
int_dtypes = st.sampled_from([np.int64, np.int32, np.uint8, np.int8, np.uint64])


def float_arrays(shape, lo=-0.5, hi=1.5, nasty=0.1):
    """float64 arrays of ``shape``: mostly finite values in ``[lo, hi]``, sometimes special
    values (NaN, inf, huge, tiny, -0) in a few entries."""
    @st.composite
    def build(draw):
        s = draw(shape) if isinstance(shape, st.SearchStrategy) else shape
        a = draw(hnp.arrays(np.float64, s, elements=st.floats(lo, hi)))
        if a.size and draw(st.floats(0, 1)) < nasty * 4:
            k = draw(st.integers(1, min(3, a.size)))
            idx = draw(st.lists(st.integers(0, a.size - 1), min_size=k, max_size=k))
            flat = a.reshape(-1)
            for i in idx:
                flat[i] = draw(any_float)
        return a
    return build()


@st.composite
def mesh_arrays(draw):
    """``(vertices, faces)``: valid small meshes in the rest cube, meshes with special
    coordinates or out-of-range indices, wrong shapes and dtypes, and odd objects."""
    mode = draw(st.sampled_from(["valid", "valid", "special", "indices", "shape", "odd"]))
    V = draw(st.integers(0 if mode in ("shape", "indices") else 3, 7))
    F = draw(st.integers(0 if mode in ("shape", "indices") else 1, 6))
    if mode == "odd":
        v = draw(st.one_of(odd, float_arrays((V, 3))))
        f = draw(st.one_of(odd, hnp.arrays(np.int64, (F, 3), elements=st.integers(0, 3))))
        return v, f
    if mode == "shape":
        v = draw(st.one_of(float_arrays(shapes), float_arrays((V, 3))))
        f = draw(st.one_of(hnp.arrays(draw(int_dtypes), shapes,
                                      elements=st.integers(0, 3)),
                           hnp.arrays(st.sampled_from([np.float64, np.bool_, "U2"]), shapes)))
        return v, f
    scale = draw(st.sampled_from([1.0, 1.0, 1e-12, 1e-80, 1e-300, 1e12, 1e80, 1e300]))
    off = draw(st.sampled_from([0.0, 0.0, -3.0, 1e30]))
    v = draw(float_arrays((V, 3), 0.0, 1.0, nasty=0.3 if mode == "special" else 0.0))
    with np.errstate(all="ignore"):
        v = v * scale + off
    lo, hi = (-2, V + 2) if mode == "indices" else (0, V - 1)
    dt = draw(int_dtypes) if mode == "indices" else np.int64
    info = np.iinfo(dt)
    f = draw(hnp.arrays(dt, (F, 3), elements=st.integers(max(lo, info.min), min(hi, info.max))))
    if mode == "indices" and draw(st.booleans()):
        f = f.astype(draw(st.sampled_from([np.float64, np.float32])))
        if f.size and draw(st.booleans()):
            f.reshape(-1)[0] += 0.5
    return v, f


resolutions = st.one_of(st.integers(1, 12), st.integers(-3, 2), st.sampled_from(
    [0, 2049, 10 ** 6, 2 ** 63, -(2 ** 63), 8.0, 8.5, "8", None, True, np.int64(8),
     np.uint8(5), np.float64(8)]))


@st.composite
def thetas(draw, family):
    """One pose for ``family``: in the box, near it, far outside, special values, wrong
    lengths and shapes, odd objects."""
    P = family.P
    lo, hi = family.lows, family.highs
    mode = draw(st.sampled_from(["box", "box", "near", "far", "special", "shape", "odd"]))
    if mode == "box":
        return np.array([draw(st.floats(a, b)) for a, b in zip(lo, hi)])
    if mode == "near":
        return np.array([draw(st.floats(a - (b - a), b + (b - a))) for a, b in zip(lo, hi)])
    if mode == "far":
        return np.array([draw(st.floats(-1e7, 1e7)) for _ in range(P)])
    if mode == "special":
        return np.array([draw(st.one_of(special, st.floats(a, b))) for a, b in zip(lo, hi)])
    if mode == "shape":
        n = draw(st.integers(0, P + 3).filter(lambda k: k != P))
        return draw(st.one_of(float_arrays((n,)), float_arrays(shapes),
                              st.just(np.zeros((2, P)))))
    return draw(st.one_of(odd, st.floats(-2, 2)))


@st.composite
def ray_cases(draw, max_n=6):
    """``(origins, directions, tmin, tmax)``; ``tmin``/``tmax`` may be ``DEFAULT`` (not
    passed).  Valid rays aimed at the rest cube, rays with special coordinates, zero and
    tiny directions, huge origins, reversed or special intervals, wrong lengths, scalar
    vs array, wrong shapes."""
    n = draw(st.integers(0, max_n))
    mode = draw(st.sampled_from(["aimed", "aimed", "aimed", "special", "shape", "odd"]))
    if mode == "odd":
        return draw(odd), draw(odd), DEFAULT, DEFAULT
    if mode == "shape":
        o = draw(st.one_of(float_arrays(shapes), float_arrays((3,)), float_arrays((n, 3))))
        d = draw(st.one_of(float_arrays(shapes), float_arrays((n, 3)), float_arrays((n, 2))))
        return o, d, DEFAULT, DEFAULT
    dist = draw(st.sampled_from([0.0, 0.3, 2.0, 2.0, 50.0, 1e4, 1e8, 1e15, 1e30]))
    u = draw(hnp.arrays(np.float64, (n, 3), elements=st.floats(-1.0, 1.0)))
    u = np.where(np.linalg.norm(u, axis=1, keepdims=True) > 1e-3, u, [[0.0, -1.0, 0.0]])
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    c = 0.5 + draw(hnp.arrays(np.float64, (n, 3), elements=st.floats(-0.3, 0.3)))
    o = c + dist * u
    d = c - o if dist > 0 else draw(float_arrays((n, 3), -1.0, 1.0))
    if mode == "special" and n:
        o, d = o.copy(), d.copy()
        for arr in (o, d):
            if draw(st.booleans()):
                i, j = draw(st.integers(0, n - 1)), draw(st.integers(0, 2))
                arr[i, j] = draw(any_float)
        if draw(st.booleans()):
            d[draw(st.integers(0, n - 1))] = draw(st.sampled_from(
                [(0.0, 0.0, 0.0), (1e-300, 0.0, 0.0), (5e-324, 5e-324, 0.0),
                 (1e308, 1e308, 0.0), (1e200, -1e200, 1e200), (-0.0, 0.0, -0.0)]))
    interval = st.one_of(st.just(DEFAULT), any_float, float_arrays((n,), -1.0, 5.0),
                         float_arrays(st.integers(0, max_n + 2).map(lambda k: (k,))),
                         float_arrays(shapes), odd)
    tmin = draw(st.one_of(st.just(DEFAULT), st.just(DEFAULT), interval))
    tmax = draw(st.one_of(st.just(DEFAULT), st.just(DEFAULT), interval))
    return o, d, tmin, tmax


DEFAULT = "<default>"


def _interval_kw(tmin, tmax):
    kw = {}
    if not (isinstance(tmin, str) and tmin == DEFAULT):
        kw["tmin"] = tmin
    if not (isinstance(tmax, str) and tmax == DEFAULT):
        kw["tmax"] = tmax
    return kw


# =========================================================================== shared objects

FAMILIES = {"twist": deform.Twist, "bend": deform.Bend, "skinning": deform.LinearBlendSkinning}


@functools.cache
def default_scene():
    return data.load("default")


@functools.cache
def rest_mesh():
    return default_scene().normalized(R)[0]


@functools.cache
def model_for(family: str) -> Model:
    """An untrained R = 8 model whose hash tables are drawn in +-3 (as tests/test_query.py
    does), so that it answers "hit" on many rays and the hit invariants get exercised."""
    m = Model(default_scene(), FAMILIES[family](), preset("proposed", resolution=R), seed=3)
    p = m.field.get_params()
    b = m.field.layout["encoding"]
    p[b.offset:b.end] = np.random.default_rng(8).uniform(-3.0, 3.0, b.size)
    m.field.set_params(p)
    return m


@functools.cache
def reference_rays():
    """Fixed rays (from outside towards the middle, and from inside) for state checks."""
    rng = np.random.default_rng(0)
    u = rng.normal(size=(24, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    c = 0.5 + rng.uniform(-0.2, 0.2, (24, 3))
    o = np.concatenate([c + 2.0 * u, 0.5 + rng.uniform(-0.2, 0.2, (8, 3))])
    d = np.concatenate([c - (c + 2.0 * u), rng.normal(size=(8, 3))])
    return o, d


@functools.cache
def reference_answer(family: str):
    m = model_for(family)
    o, d = reference_rays()
    th = m.deformation.default_theta()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return th, {k: v.copy() for k, v in m.trace(o, d, th).items()}


@functools.cache
def tracer() -> TriangleTracer:
    m = rest_mesh()
    return TriangleTracer(m.vertices, m.faces)


@functools.cache
def fuzz_model_bytes() -> bytes:
    """A small model file (a 2^10-entry hash grid: 85 KB), twist family."""
    from nif_cl.nn.encoding import EncodingConfig
    from nif_cl.nn.field import FieldConfig

    cfg = preset("proposed", resolution=R,
                 field=FieldConfig(encoding=EncodingConfig(log2_hashmap_size=10)))
    return Model(default_scene(), deform.Twist(), cfg, seed=0).to_bytes()


def split_model(raw):
    magic, version, hlen = struct.unpack_from("<8sIQ", raw, 0)
    return magic, version, json.loads(raw[20:20 + hlen]), raw[20 + hlen:-32]


def join_model(magic, version, header, params):
    """A model file from parts with the sha256 recomputed, as ``Model.to_bytes`` does."""
    h = header if isinstance(header, bytes) else json.dumps(header, sort_keys=True).encode()
    body = struct.pack("<8sIQ", magic, version, len(h)) + h + params
    return body + hashlib.sha256(body).digest()


@functools.cache
def header_paths():
    """Every path (tuple of keys / indices) into the fuzz model's header JSON."""
    out = []

    def walk(v, path):
        out.append(path)
        if isinstance(v, dict):
            for k in sorted(v):
                walk(v[k], path + (k,))
        elif isinstance(v, list) and len(v) <= 8:
            for i, x in enumerate(v):
                walk(x, path + (i,))

    walk(split_model(fuzz_model_bytes())[2], ())
    return tuple(out)


@functools.cache
def valid_mesh_files():
    """``{ext: bytes}`` of small valid mesh files (an 80-face icosphere exported by trimesh;
    the teapot OBJ as shipped) to truncate and corrupt."""
    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=1)
    files = {}
    def as_bytes(x):
        return x.encode() if isinstance(x, str) else bytes(x)

    for ext in ("obj", "ply", "stl", "off", "glb"):
        files["." + ext] = as_bytes(ico.export(file_type=ext))
    files[".ply_ascii"] = as_bytes(ico.export(file_type="ply", encoding="ascii"))
    files[".teapot.obj"] = data.path("teapot").read_bytes()
    return files


# =========================================================================== result checks

def check_mesh(m):
    assert isinstance(m, Mesh)
    V, F = m.n_vertices, m.n_faces
    assert m.vertices.shape == (V, 3) and m.vertices.dtype == np.float64
    assert np.isfinite(m.vertices).all()
    assert m.faces.shape == (F, 3) and m.faces.dtype == np.int64 and F >= 1
    assert m.faces.min() >= 0 and m.faces.max() < V
    assert m.material_ids.shape == (F,) and m.material_ids.dtype == np.int32
    assert 0 <= m.material_ids.min() and m.material_ids.max() < m.n_materials
    assert m.vertex_normals.shape == (V, 3) and np.isfinite(m.vertex_normals).all()


def check_voxels(g, resolution, n_faces):
    N = g.n_occupied
    assert g.resolution == resolution
    assert g.occupancy.shape == (resolution,) * 3 and g.occupancy.dtype == bool
    assert N == int(g.occupancy.sum()) and g.occupied.shape == (N, 3)
    assert g.tri_offsets.shape == (N + 1,) and g.tri_offsets[0] == 0
    assert np.all(np.diff(g.tri_offsets) >= 0) and g.tri_offsets[-1] == g.tri_ids.size
    if g.tri_ids.size:
        assert g.tri_ids.min() >= 0 and g.tri_ids.max() < n_faces
    # every triangle of a rest-cube mesh touches at least one (closed) voxel
    assert np.unique(g.tri_ids).size == n_faces
    assert np.array_equal(g.index_of[g.occupied_ids], np.arange(N))


def check_query(q, n, n_materials, tmin, tmax):
    """Model.trace's documented result (``trace`` docstring, CONVENTIONS "Queries")."""
    hit, t, nrm, alb, mat = (q[k] for k in ("hit", "t", "normal", "albedo", "material"))
    assert hit.shape == (n,) and hit.dtype == bool
    assert t.shape == (n,) and t.dtype.kind == "f"
    assert nrm.shape == (n, 3) and alb.shape == (n, 3)
    assert mat.shape == (n,) and mat.dtype == np.int32
    assert np.array_equal(np.isfinite(t), hit), "t finite iff hit"
    assert np.all(np.isposinf(t[~hit])), "a miss is t = inf"
    # unit normals on hits: float32 network output normalized, J^-T in double: 1e-3
    assert np.all(np.abs(np.linalg.norm(nrm[hit], axis=1) - 1.0) < 1e-3), nrm[hit]
    assert np.all(nrm[~hit] == 0) and np.all(alb[~hit] == 0) and np.all(mat[~hit] == -1)
    assert np.isfinite(alb).all() and np.all(mat[hit] >= 0) and np.all(mat[hit] < n_materials)
    t0 = np.broadcast_to(np.asarray(tmin, np.float64), (n,))[hit]
    t1 = np.broadcast_to(np.asarray(tmax, np.float64), (n,))[hit]
    assert np.all(t[hit] < t1), "hits lie in the open interval tmin < t < tmax"
    assert np.all(t[hit] > t0), "hits lie in the open interval tmin < t < tmax"


def check_intersect(res, n, n_faces, tmin, tmax):
    """TriangleTracer.intersect's documented result."""
    t, tri, bary = res
    assert t.shape == (n,) and t.dtype == np.float32
    assert tri.shape == (n,) and tri.dtype == np.int32
    assert bary.shape == (n, 3) and bary.dtype == np.float32
    hit = tri >= 0
    assert np.array_equal(np.isfinite(t), hit), "t finite iff tri >= 0"
    assert np.all(np.isposinf(t[~hit])) and np.all(tri[~hit] == -1)
    assert np.all(tri < n_faces) and np.all(bary[~hit] == 0)
    # barycentrics of a hit: float32 watertight test, weights within 1e-4 of the simplex
    assert np.all(bary[hit] > -1e-4) and np.all(np.abs(bary[hit].sum(1) - 1) < 1e-4)
    with np.errstate(over="ignore"):     # the tracer rounds tmin / tmax to float32
        t0 = np.broadcast_to(np.asarray(tmin, np.float64).astype(np.float32), (n,))[hit]
        t1 = np.broadcast_to(np.asarray(tmax, np.float64).astype(np.float32), (n,))[hit]
    assert np.all(t[hit] > t0) and np.all(t[hit] < t1), "tmin < t < tmax (float32)"
    return hit


def check_model_unchanged(family):
    """A failed or odd call leaves the model answering the reference rays exactly as
    before (no half-set pose, no corrupted pooled buffers)."""
    m = model_for(family)
    th, want = reference_answer(family)
    o, d = reference_rays()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        got = m.trace(o, d, th)
    for k in want:
        assert np.array_equal(got[k], want[k]), f"{family}: {k} changed after the call"


# =========================================================================== properties

@dataclasses.dataclass
class Property:
    name: str
    fn: object
    strategies: dict
    examples: int            # the CI budget (tests/test_fuzz.py)


PROPERTIES: dict = {}


def prop(examples, **strategies):
    def deco(fn):
        name = fn.__name__.removeprefix("prop_")
        PROPERTIES[name] = Property(name, fn, strategies, examples)
        return fn
    return deco


def _rows(x):
    """``len`` of ``x`` as an array (0 for a scalar or something numpy cannot read)."""
    try:
        a = np.asarray(x)
        return a.shape[0] if a.ndim >= 1 else 0
    except (TypeError, ValueError):
        return 0


def _mesh_kwargs(v, f):
    """Material fields that fit ``(v, f)`` where they can (the fuzz is on v and f)."""
    return dict(material_ids=np.zeros(_rows(f), np.int32), material_names=["m"],
                vertex_normals=np.zeros((_rows(v), 3)), material_colors=[[0.5, 0.5, 0.5]])


@prop(150, arrays=mesh_arrays(), resolution=resolutions,
      entry=st.sampled_from(["Mesh", "Mesh", "load_mesh", "voxelize", "tracer", "refit"]))
def prop_mesh_arrays(arrays, resolution, entry):
    """Mesh(...) / load_mesh((v, f)) / voxelize((v, f), R) / TriangleTracer(v, f) /
    TriangleTracer.refit(v) on arbitrary arrays; a mesh that is made is normalized and
    voxelized, a tracer traces, and the results are checked."""
    v, f = arrays
    types_ok = (TypeError,) if not (arraylike(v) and arraylike(f)) else ()
    if entry in ("tracer", "refit"):
        o, d = reference_rays()
        if entry == "tracer":
            out = attempt(TriangleTracer, v, f, errors=DOCUMENTED + types_ok)
        else:     # a tracer of a 3-vertex mesh, refit to the fuzzed vertices
            tr = TriangleTracer(_TRIANGLE[0], _TRIANGLE[1])
            out = attempt(tr.refit, v, errors=DOCUMENTED + types_ok)
            out.result = tr if out.ok else None
        if out.ok:
            tr = out.result
            res = attempt(tr.intersect, o, d)
            assert res.ok, res.error
            hit = check_intersect(res.result, len(o), tr.num_triangles, 0.0, np.inf)
            occ = attempt(tr.occluded, o, d)
            assert occ.ok and np.array_equal(occ.result, hit), "occluded == intersect's hits"
        return
    if entry == "voxelize":   # TypeError documented for the resolution's type / a non-mesh
        out = attempt(voxelize, (v, f), resolution, errors=(ValueError, TypeError))
        if out.ok:
            check_voxels(out.result, int(resolution), len(f))
        return
    if entry == "Mesh":
        out = attempt(Mesh, v, f, **_mesh_kwargs(v, f), errors=DOCUMENTED + types_ok)
    else:
        # (scalar faces used to raise TypeError here: now MeshError, a documented ValueError)
        out = attempt(load_mesh, (v, f), errors=DOCUMENTED + types_ok)
    if not out.ok:
        return
    m = out.result
    check_mesh(m)
    nrm = attempt(m.normalized, resolution)          # ValueError for a non-integer R
    if not nrm.ok:
        return
    rest, tf = nrm.result
    Rn = int(resolution)
    check_mesh(rest)
    lo, hi = rest.bounds
    # one voxel of margin on the longest axis, more on the others (normalized docstring).
    # y = scale * x + offset rounds both terms: 4 ulps of scale * |x| (a mesh far from the
    # origin compared with its size loses digits there, e.g. extent 1e-12 at x = -3 leaves
    # 1e-4), plus 1e-9 for the scale's own rounding
    tol = 1e-9 + 4 * np.finfo(np.float64).eps * tf.scale * float(np.abs(m.vertices).max())
    assert np.all(lo >= 1.0 / Rn - tol) and np.all(hi <= 1.0 - 1.0 / Rn + tol), (lo, hi)
    assert abs(float((hi - lo).max()) - (1.0 - 2.0 / Rn)) < 2 * tol * max(1.0, Rn)
    vr = min(Rn, 12)
    vox = attempt(voxelize, rest, vr, errors=(ValueError, TypeError))
    if vox.ok:
        check_voxels(vox.result, vr, rest.n_faces)


@st.composite
def mesh_file_cases(draw):
    """``(file name, bytes, on_missing)``: random bytes under a supported extension,
    truncated / corrupted / extended valid files, PLY and OBJ headers declaring huge counts."""
    files = valid_mesh_files()
    kind = draw(st.sampled_from(["random", "truncated", "truncated", "flipped", "crafted"]))
    on_missing = draw(st.sampled_from(["warn", "raise"]))
    if kind == "random":
        ext = draw(st.sampled_from(list(SUPPORTED_FORMATS) + [".xyz", ""]))
        return "r" + ext, draw(st.binary(max_size=600)), on_missing
    key = draw(st.sampled_from(sorted(files)))
    raw = files[key]
    name = "teapot.obj" if key == ".teapot.obj" else "m" + key.replace("_ascii", "")
    if kind == "truncated":
        return name, raw[:draw(st.integers(0, len(raw) - 1))], on_missing
    if kind == "flipped":
        b = bytearray(raw)
        for _ in range(draw(st.integers(1, 4))):
            i = draw(st.integers(0, len(b) - 1))
            b[i] = draw(st.sampled_from([0, 10, 32, 45, 46, 48, 57, 255, b[i] ^ 0x01]))
        return name, bytes(b) + draw(st.sampled_from([b"", b"\n", b"\0" * 8])), on_missing
    count = draw(st.sampled_from([0, 1, 3, 2 ** 31 - 1, 2 ** 31, 2 ** 32 + 3, 10 ** 12,
                                  -1, 10 ** 30]))
    fmt = draw(st.sampled_from(["binary_little_endian", "binary_big_endian", "ascii"]))
    which = draw(st.sampled_from(["ply vertex", "ply face", "obj index", "off"]))
    if which.startswith("ply"):
        nv, nf = (count, 1) if which == "ply vertex" else (3, count)
        head = (f"ply\nformat {fmt} 1.0\nelement vertex {nv}\nproperty float x\n"
                "property float y\nproperty float z\nelement face "
                f"{nf}\nproperty list uchar int vertex_indices\nend_header\n").encode()
        body = (b"0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n" if fmt == "ascii"
                else draw(st.binary(min_size=0, max_size=64)))
        return "c.ply", head + body, on_missing
    if which == "obj index":
        return "c.obj", f"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 {count}\n".encode(), on_missing
    return "c.off", f"OFF\n{count} {count} 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n".encode(), \
        on_missing


@prop(40, case=mesh_file_cases())
def prop_mesh_file(case):
    """load_mesh / data.load on a file: a Mesh, MeshError (a ValueError) or, for a file it
    cannot find, FileNotFoundError (documented) -- never trimesh's own exceptions."""
    name, payload, on_missing = case
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / name
        p.write_bytes(payload)
        if name == "teapot.obj":
            shutil.copy(data.path("teapot").with_suffix(".mtl"), Path(d) / "teapot.mtl")
        out = attempt(load_mesh, p, on_missing=on_missing)
        if out.ok:
            check_mesh(out.result)
            again = attempt(data.load, str(p), on_missing=on_missing)
            assert again.ok, again.error


@prop(150, family=st.sampled_from(sorted(FAMILIES)), op=st.sampled_from(
    ["trace", "trace", "set_pose", "grid", "inverse"]), data=st.data())
def prop_pose(family, op, data):
    """Model.trace / set_pose / DeformedGrid / Deformation.inverse at arbitrary poses: the
    documented results, or a ValueError (InvertedVoxelsError, UnrepresentablePoseError,
    DeformationInverseError, ...); out-of-box poses may warn (RuntimeWarning).  The model
    is unchanged afterwards."""
    m = model_for(family)
    theta = data.draw(thetas(m.deformation), label="theta")
    types_ok = () if arraylike(theta) else (TypeError,)
    o, d = reference_rays()
    if op == "inverse":       # points of the deformed rest cube, some jittered / special
        x = data.draw(float_arrays((6, 3), 0.0, 1.0, nasty=0.05), label="x")
        with np.errstate(all="ignore"):
            fw = attempt(m.deformation.forward, x, theta, errors=DOCUMENTED + types_ok)
        if not fw.ok:
            return
        y = fw.result + data.draw(st.sampled_from([0.0, 0.0, 1e-9, 0.05, 1.0]))
        out = attempt(m.deformation.inverse, y, theta, errors=DOCUMENTED + types_ok)
        if out.ok:   # documented: |f(x) - y|_inf <= tol (1 + |y|_inf), tol = 1e-10
            back = m.deformation.forward(out.result, theta)
            assert out.result.shape == y.shape
            assert np.all(np.abs(back - y).max(-1) <= 1e-10 * (1 + np.abs(y).max(-1))), \
                "inverse returned points that do not map back"
        return
    if op == "grid":
        out = attempt(DeformedGrid, m.voxels, m.deformation, theta,
                      errors=DOCUMENTED + types_ok)
        if out.ok:
            g = out.result
            assert g.corners.shape == ((R + 1) ** 3, 3) and np.isfinite(g.corners).all()
            assert not g.inverted.any()
        return
    if op == "set_pose":
        out = attempt(m.set_pose, theta, errors=DOCUMENTED + types_ok)
    else:
        out = attempt(m.trace, o, d, theta, errors=DOCUMENTED + types_ok)
    for w in out.warnings:       # pyopencl's CompilerWarning: the first build of a kernel
        assert issubclass(w.category, (RuntimeWarning, cl.CompilerWarning)), w
    if out.ok and op == "trace":
        check_query(out.result, len(o), m.n_materials, 0.0, np.inf)
        STATS[_CURRENT[0]]["model rays that hit"] += int(out.result["hit"].sum())
        occ = attempt(m.occluded, o, d, theta)
        assert occ.ok and np.array_equal(occ.result, out.result["hit"]), \
            "occluded makes the same decisions as trace"
    check_model_unchanged(family)


chunks = st.one_of(st.just(DEFAULT), st.just(DEFAULT), st.integers(-2, 8), st.sampled_from(
    [2 ** 40, 2 ** 70, 1.5, True, None, "4", np.int64(3), np.uint8(2)]))


@prop(200, target=st.sampled_from(["model", "model", "tracer", "reference"]),
      rays=ray_cases(), chunk=chunks)
def prop_rays(target, rays, chunk):
    """Arbitrary origins / directions / intervals for Model.trace + occluded,
    TriangleTracer.intersect + occluded and trace_reference: the documented results (and
    any-hit == closest-hit decisions) or a ValueError naming the problem."""
    o, d, tmin, tmax = rays
    kw = _interval_kw(tmin, tmax)
    types_ok = () if all(arraylike(x) for x in (o, d, *kw.values())) else (TypeError,)
    n = _rows(o)
    t0, t1 = kw.get("tmin", 0.0), kw.get("tmax", np.inf)
    if target == "model":
        m = model_for("twist")
        theta = np.array([0.7])
        if not (isinstance(chunk, str) and chunk == DEFAULT):
            kw["chunk"] = chunk                   # rays per chunk: a positive integer
        out = attempt(m.trace, o, d, theta, errors=DOCUMENTED + types_ok, **kw)
        if out.ok:
            check_query(out.result, n, m.n_materials, t0, t1)
            STATS[_CURRENT[0]]["model rays that hit"] += int(out.result["hit"].sum())
            occ = attempt(m.occluded, o, d, theta, **kw)
            assert occ.ok and np.array_equal(occ.result, out.result["hit"])
        check_model_unchanged("twist")
        return
    if target == "tracer":
        tr = tracer()
        out = attempt(tr.intersect, o, d, errors=DOCUMENTED + types_ok, **kw)
        if out.ok:
            hit = check_intersect(out.result, n, tr.num_triangles, t0, t1)
            STATS[_CURRENT[0]]["tracer rays that hit"] += int(hit.sum())
            occ = attempt(tr.occluded, o, d, **kw)
            assert occ.ok and occ.result.dtype == bool and occ.result.shape == (n,)
            assert np.array_equal(occ.result, hit), "occluded == intersect's hits"
        return
    fam = deform.Twist()
    out = attempt(trace_reference, rest_mesh(), fam, np.array([0.7]), o, d,
                  errors=DOCUMENTED + types_ok, **kw)
    if out.ok:
        r = out.result
        assert r.hit.shape == (n,) and np.array_equal(np.isfinite(r.t), r.hit)
        assert np.all(r.material[~r.hit] == -1) and np.all(r.normal[~r.hit] == 0)
        # exact reference normals: float64 J^-T of unit rest normals, normalized: 1e-6
        assert np.all(np.abs(np.linalg.norm(r.normal[r.hit], axis=1) - 1) < 1e-6)


# --------------------------------------------------------------------------- model bytes

@st.composite
def model_byte_cases(draw):
    """``(kind, bytes)``: random bytes (with or without a valid prefix), and the fuzz
    model's bytes with flipped bytes, truncated, extended, spliced."""
    raw = fuzz_model_bytes()
    hlen = struct.unpack_from("<Q", raw, 12)[0]
    kind = draw(st.sampled_from(["random", "prefix", "flip", "flip", "truncate", "append",
                                 "splice", "unchanged"]))
    if kind == "random":
        return kind, draw(st.binary(max_size=200))
    if kind == "prefix":
        declared = draw(st.sampled_from([0, 1, 20, 2 ** 31, 2 ** 40, 2 ** 64 - 1]))
        version = draw(st.sampled_from([1, 1, 0, 2, 2 ** 32 - 1]))
        return kind, struct.pack("<8sIQ", b"NIFCLMDL", version, declared) + draw(
            st.binary(max_size=200))
    if kind == "unchanged":
        return kind, raw
    region = draw(st.sampled_from([(0, 20), (20, 20 + hlen), (20 + hlen, len(raw))]))
    b = bytearray(raw)
    if kind == "flip":
        for _ in range(draw(st.integers(1, 3))):
            i = draw(st.integers(*region[:1], region[1] - 1))
            b[i] ^= draw(st.integers(1, 255))
        return kind, bytes(b)
    if kind == "truncate":
        return kind, raw[:draw(st.integers(0, len(raw) - 1))]
    if kind == "append":
        return kind, raw + draw(st.binary(min_size=1, max_size=64))
    i = draw(st.integers(*region[:1], region[1] - 1))
    j = draw(st.integers(i, min(len(raw), i + 64)))
    return kind, raw[:i] + draw(st.binary(max_size=16)) + raw[j:]


@prop(120, case=model_byte_cases())
def prop_model_bytes(case):
    """Model.from_bytes: ModelFileError ("<name>: ...", one line) for every changed file;
    a model only for the unchanged bytes."""
    kind, raw = case
    out = attempt(Model.from_bytes, raw, name="fuzz.nif", errors=(ModelFileError,))
    if raw == fuzz_model_bytes():
        assert out.ok, out.error
        return
    assert not out.ok, f"{kind}: changed bytes loaded as a model"
    assert str(out.error).startswith("fuzz.nif: "), str(out.error)


json_leaf = st.one_of(st.none(), st.booleans(), st.integers(-3, 70),
                      st.sampled_from([2 ** 31, 2 ** 63, 10 ** 30, -(2 ** 63), 0.5]),
                      st.floats(), st.text(max_size=4))
json_value = st.recursive(json_leaf, lambda c: st.one_of(
    st.lists(c, max_size=3), st.dictionaries(st.text(max_size=3), c, max_size=3)),
    max_leaves=6)


def _network_floats(field):
    """A bound on the floats a FieldConfig dict would allocate, or None when it is not one
    (computed with the config classes alone: nothing is allocated)."""
    from nif_cl.nn.field import FieldConfig

    try:
        fc = FieldConfig.from_dict(field)
        W = max(fc.width, fc.resolved_network().width)
        return fc.encoding.n_params + W * (fc.n_in + W * (fc.hidden_layers + 2) + 64)
    except Exception:            # not a valid config: from_bytes must refuse it anyway
        return None


F32_MAX = float(np.finfo(np.float32).max)


def _freq_scale(cfg):
    try:
        return abs(float(cfg["field"]["encoding"]["freq_scale"]))
    except (TypeError, KeyError, ValueError, OverflowError):
        return 0.0


@prop(60, where=st.integers(0, 10 ** 6), op=st.sampled_from(
    ["replace", "replace", "replace", "delete", "add", "scale"]), value=json_value)
def prop_model_header(where, op, value):
    """A model file whose header JSON was edited (types and values changed, keys removed or
    added) with a valid sha256: ModelFileError, or a model that works (traces, saves and
    loads again)."""
    raw = fuzz_model_bytes()
    magic, version, hdr, params = split_model(raw)
    paths = header_paths()
    path = paths[where % len(paths)]
    parent = hdr
    for k in path[:-1]:
        parent = parent[k]
    if not path:
        hdr = value if op == "replace" else hdr
    elif op == "replace":
        parent[path[-1]] = value
    elif op == "delete":
        if isinstance(parent, dict):
            del parent[path[-1]]
        else:
            parent.pop(path[-1])
    elif op == "add":
        target = parent[path[-1]]
        if isinstance(target, dict):
            target["fuzz"] = value
        elif isinstance(target, list):
            target.append(value)
        else:
            parent[path[-1]] = [target, value]
    else:
        old = parent[path[-1]]
        if isinstance(old, (int, float)) and not isinstance(old, bool):
            parent[path[-1]] = type(old)(old * 2) + 1 if isinstance(old, int) else old * 1e6
    cfg = hdr.get("config") if isinstance(hdr, dict) else None
    stored = len(params) // 4
    big = _network_floats(cfg.get("field")) if isinstance(cfg, dict) else None
    if big is not None and big > 4 * stored + (1 << 20):
        note("declared network larger than the stored floats")   # refused before building
    if _freq_scale(cfg) > F32_MAX:
        note("freq_scale beyond float32")                         # refused: ModelFileError
    try:
        blob = join_model(magic, version, hdr, params)
    except (TypeError, ValueError):     # a value json cannot write (e.g. a dict key)
        return note("not JSON")
    out = attempt(Model.from_bytes, blob, name="h.nif", errors=(ModelFileError,))
    if not out.ok:
        assert str(out.error).startswith("h.nif: "), str(out.error)
        return
    m = out.result
    assert np.isfinite(m.voxels.eps) and m.voxels.eps >= 0, m.voxels.eps
    assert m.transform.resolution == m.voxels.resolution, m.transform.resolution
    assert not (big is not None and big > 4 * stored + (1 << 20)), \
        "a header declaring a larger network than the stored floats loaded"
    assert _freq_scale(cfg) <= F32_MAX, "a freq_scale beyond float32 loaded"
    o, d = reference_rays()
    q = attempt(m.trace, o[:8], d[:8], m.deformation.default_theta())
    if q.ok:
        check_query(q.result, 8, m.n_materials, 0.0, np.inf)
    again = attempt(Model.from_bytes, m.to_bytes(), errors=(ModelFileError,))
    assert again.ok, f"a loaded model's own bytes do not load: {again.error}"


# --------------------------------------------------------------------------- sizes

_TRAIN_INTS = ("steps", "batch_size", "seed", "validate_every", "n_val_poses", "val_rays",
               "checkpoint_every", "snapshot_every", "max_recoveries")
sizes = st.one_of(st.integers(-5, 5000), st.integers(-(2 ** 80), 2 ** 80),
                  st.sampled_from([2 ** 21, 2 ** 21 + 1, 2 ** 22 + 1, 1025, 2 ** 31, 2 ** 63,
                                   1.0, 2.5, math.nan, math.inf, "100", None, True,
                                   np.int64(2 ** 40), np.uint64(2 ** 64 - 1), np.float32(3)]))


@prop(80, field=st.sampled_from(_TRAIN_INTS), value=sizes)
def prop_train_config(field, value):
    """TrainConfig: every integer field; sizes above nif_cl.training.trainer.MAX_SIZES refused at once."""
    out = attempt(TrainConfig, **{field: value}, seconds=1.0, nbytes=50 << 20)
    if out.ok:
        v = getattr(out.result, field)
        assert type(v) is int and v == value
        assert v <= MAX_SIZES.get(field, v)


_MODEL_SIZES = ("resolution", "segments_per_query", "max_segments")
_ENCODING_SIZES = ("n_frequencies", "n_levels", "base_resolution", "n_features_per_level",
                   "log2_hashmap_size")


@prop(80, field=st.sampled_from(_MODEL_SIZES + _ENCODING_SIZES + ("width", "hidden_layers")),
      value=sizes)
def prop_model_config(field, value):
    """ModelConfig / EncodingConfig / FieldConfig sizes: refused, or within the bounds
    their docstrings give (resolution <= 1024, table floats < 2^31, ...).  Only the config
    is made; nothing is allocated."""
    from nif_cl.nn.encoding import EncodingConfig
    from nif_cl.nn.field import FieldConfig

    if field in _MODEL_SIZES:
        out = attempt(ModelConfig, **{field: value}, seconds=1.0, nbytes=50 << 20)
        if out.ok:
            assert {"resolution": 1024, "segments_per_query": 64,
                    "max_segments": 4096}[field] >= getattr(out.result, field) >= 1
    elif field in _ENCODING_SIZES:
        out = attempt(EncodingConfig, **{field: value}, seconds=1.0, nbytes=50 << 20)
        if out.ok:
            assert out.result.n_params <= 2 ** 31 - 1
    else:
        out = attempt(FieldConfig, **{field: value}, seconds=1.0, nbytes=50 << 20)


@contextlib.contextmanager
def physical_memory(nbytes):
    """Pretend the machine has ``nbytes`` of memory (as tests/test_reliability.py does), so
    that voxelize's memory bound is exercised without allocating gigabytes."""
    import importlib

    vx = importlib.import_module("nif_cl.geometry.voxelize")
    old = vx._physical_memory
    vx._physical_memory = lambda: nbytes
    try:
        yield vx
    finally:
        vx._physical_memory = old


_TRIANGLE = (np.array([[0.1, 0.2, 0.3], [0.9, 0.25, 0.5], [0.4, 0.8, 0.6]]),
             np.array([[0, 1, 2]]))


@prop(40, resolution=st.one_of(st.integers(1, 300), resolutions,
                               st.integers(2049, 2 ** 70)),
      solid=st.booleans(), inside=st.booleans())
def prop_voxelize_resolution(resolution, solid, inside):
    """voxelize refuses what does not fit (VoxelizeMemoryError, a MemoryError and a
    ValueError) before allocating: with 64 MiB of "memory" nothing grows by more than that."""
    with physical_memory(64 << 20):
        out = attempt(voxelize, _TRIANGLE, resolution, solid=solid, inside=inside,
                      errors=(ValueError, TypeError), nbytes=150 << 20)
    if out.ok:
        check_voxels(out.result, int(resolution), 1)


camera_sizes = st.one_of(st.integers(-2, 12), st.sampled_from(
    [0, 2.5, math.nan, 10 ** 7, 10 ** 12, "8", None, True, np.int64(4)]))
vec3 = st.one_of(st.tuples(st.floats(-3, 3), st.floats(-3, 3), st.floats(-3, 3)),
                 st.tuples(any_float, any_float, any_float))


@prop(60, width=camera_sizes, height=camera_sizes, eye=vec3, up=vec3,
      fov=st.one_of(st.floats(1, 170), any_float), render=st.booleans())
def prop_camera(width, height, eye, up, fov, render):
    """Camera + render: refused (ValueError / TypeError) or a camera whose rays are
    ``(width*height, 3)``, finite, unit; rendering a small one gives ``(H, W)`` images; a
    huge image is refused with a clear error, not a MemoryError."""
    from nif_cl.evaluation.render import render as render_image

    out = attempt(Camera, eye=eye, up=up, fov_deg=fov, width=width, height=height)
    if not out.ok:
        return
    cam = out.result
    assert all(isinstance(x, (int, np.integer)) and not isinstance(x, bool)
               for x in (width, height)), f"Camera accepted width={width!r} height={height!r}"
    assert width * height <= MAX_RENDER_PIXELS, f"Camera accepted {width}x{height} pixels"
    assert cam.width == width and cam.height == height and type(cam.width) is int
    if width * height > 4096:           # allowed, but its rays take memory in proportion
        return note("large camera not traced")
    rays = attempt(cam.rays)
    if not rays.ok:
        return
    o, d = rays.result
    assert np.isfinite(o).all() and np.isfinite(d).all(), "a camera gave non-finite rays"
    assert o.shape == d.shape == (width * height, 3)
    assert np.all(np.abs(np.linalg.norm(d, axis=1) - 1) < 1e-9)
    if render and width * height <= 64:
        img = attempt(render_image, model_for("twist"), cam, np.array([0.5]))
        if img.ok:
            assert img.result.hit.shape == (height, width)
            assert img.result.normal.shape == (height, width, 3)


# =========================================================================== CI tests

def hypothesis_test(p: Property, max_examples=None, seed=None):
    """The property as a hypothesis test: derandomized (CI), or seeded with ``seed``."""
    def run(**kw):
        _CURRENT[0] = p.name
        note("examples")
        p.fn(**kw)

    run.__name__ = run.__qualname__ = f"test_{p.name}"
    t = given(**p.strategies)(run)
    t = settings(max_examples=max_examples or p.examples, deadline=None, database=None,
                 derandomize=seed is None, print_blob=False,
                 suppress_health_check=list(HealthCheck))(t)
    if seed is not None:
        t = hypothesis_seed(seed)(t)
    return t


test_mesh_arrays = hypothesis_test(PROPERTIES["mesh_arrays"])
test_mesh_file = hypothesis_test(PROPERTIES["mesh_file"])
test_pose = hypothesis_test(PROPERTIES["pose"])
test_rays = hypothesis_test(PROPERTIES["rays"])
test_model_bytes = hypothesis_test(PROPERTIES["model_bytes"])
test_model_header = hypothesis_test(PROPERTIES["model_header"])
test_train_config = hypothesis_test(PROPERTIES["train_config"])
test_model_config = hypothesis_test(PROPERTIES["model_config"])
test_voxelize_resolution = hypothesis_test(PROPERTIES["voxelize_resolution"])
test_camera = hypothesis_test(PROPERTIES["camera"])


def test_every_property_is_a_test():
    assert sorted(PROPERTIES) == sorted(n[5:] for n in globals() if n.startswith("test_")
                                        and n[5:] in PROPERTIES)


# --------------------------------------------------------------------------- status flags

def test_step_guard_is_not_silent():
    """A traverser with a tiny step guard: Model.trace warns, naming the step guard (never
    a silent status flag), and counts the rays in last_query_stats."""
    from nif_cl.rt.traverse import Traverser

    m = Model(default_scene(), deform.Twist(), preset("proposed", resolution=R), seed=0)
    m._traverser = Traverser(m.voxels, m.queue, max_segments=m.max_segments, max_steps=3)
    m._pose = None
    o, d = reference_rays()
    with pytest.warns(RuntimeWarning, match="step guard"):
        m.trace(o, d, np.array([1.0]))
    assert m.last_query_stats["guard"] > 0


def test_stack_overflow_is_not_silent():
    """A tracer with a one-entry traversal stack raises BvhStackOverflowError rather than
    returning a possibly wrong answer (nif_cl.rt.trace docstring)."""
    m = rest_mesh()
    tr = TriangleTracer(m.vertices, m.faces, stack_size=1)
    o, d = reference_rays()
    with pytest.raises(BvhStackOverflowError, match="overflowed the traversal stack"):
        tr.intersect(o, d)
    with pytest.raises(BvhStackOverflowError):
        tr.occluded(o, d)


# --------------------------------------------------------------------------- fixed defects
# Each was found by the properties above, pinned as an xfail(strict=True) test and then
# fixed; the tests stay as regression tests (the properties now assert the same contract).
# A new defect: pin it here with xfail(strict=True) and exclude it from its property with
# known_defect until it is fixed.

def test_defect_from_bytes_allocates_declared_network():
    """An 85 KB file (valid checksum) declaring a 2^22-entry, 4-feature hash grid used to
    allocate ~0.9 GB (2^24 entries: 3.6 GB, 9.5 s) before raising: now the implied layout
    is compared with the stored one before anything is built."""
    magic, version, hdr, params = split_model(fuzz_model_bytes())
    for enc in (hdr["config"]["field"]["encoding"], hdr["field_config"]["encoding"]):
        enc.update(log2_hashmap_size=22, n_features_per_level=4, base_resolution=1024)
    blob = join_model(magic, version, hdr, params)
    out = attempt(Model.from_bytes, blob, errors=(ModelFileError,), nbytes=50 << 20)
    assert not out.ok and "do not match the network" in str(out.error), out.error


def test_defect_camera_size_unbounded():
    """Camera(width=10**7, height=10**7).rays() used to raise numpy's MemoryError (728 TiB);
    the size is now bounded at construction (MAX_RENDER_PIXELS)."""
    with pytest.raises(ValueError, match="too large"):
        Camera(width=10 ** 7, height=10 ** 7).rays()


def test_defect_camera_non_integer_size():
    """width 2.5 used to give 3 columns a row, height True a TypeError in render."""
    for kw in (dict(width=2.5, height=2), dict(width=1, height=True)):
        with pytest.raises(ValueError, match="must be an integer"):
            Camera(**kw)


def test_defect_camera_non_finite_up():
    """A NaN / inf up (or an eye so far that |target - eye| overflows) used to give NaN
    directions silently: now refused, or finite unit directions."""
    for kw in (dict(up=(math.nan, 0.0, 1.0)), dict(up=(math.inf, 0.0, 0.0)),
               dict(eye=(1e300, -1e300, 0.0))):
        try:
            cam = Camera(width=4, height=4, **kw)
        except ValueError:
            continue
        o, d = cam.rays()
        assert np.isfinite(d).all(), kw


def test_defect_freq_scale_beyond_float32():
    """freq_scale = 1e300 used to reach the kernel build as -DFREQ_SCALE=inff
    (KernelBuildError, a RuntimeError): EncodingConfig now refuses it."""
    magic, version, hdr, params = split_model(fuzz_model_bytes())
    for enc in (hdr["config"]["field"]["encoding"], hdr["field_config"]["encoding"]):
        enc["freq_scale"] = 1e300
    with pytest.raises(ModelFileError, match="freq_scale"):
        Model.from_bytes(join_model(magic, version, hdr, params))


def test_defect_header_values_unchecked():
    """voxels.eps NaN / inf / -1 and transform.resolution -1 / 0 / 1e300 used to load."""
    magic, version, hdr0, params = split_model(fuzz_model_bytes())
    for (a, b), value in ((("voxels", "eps"), math.nan), (("voxels", "eps"), -1.0),
                          (("voxels", "eps"), math.inf), (("transform", "resolution"), -1),
                          (("transform", "resolution"), 0),
                          (("transform", "resolution"), 1e300)):
        hdr = json.loads(json.dumps(hdr0))
        hdr[a][b] = value
        with pytest.raises(ModelFileError, match=f"{a}.{b}"):
            Model.from_bytes(join_model(magic, version, hdr, params))


def test_defect_load_mesh_scalar_faces():
    """load_mesh((v, f)) with 0-d faces used to raise 'TypeError: len() of unsized object'."""
    v = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    for f in (np.array(0), 0, np.int64(2)):
        with pytest.raises(MeshError, match="faces must be an"):
            load_mesh((v, f))
