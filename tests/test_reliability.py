"""Reliability: file modes and clean-up of atomic writes, early failure of unwritable
outputs, bounds on memory, one-line errors for bad inputs, and the exact tracer at extreme
scales.  Every random input is seeded."""
import hashlib
import json
import os
import struct
import time
from pathlib import Path

import numpy as np
import pytest

from nif_cl import cli
from nif_cl.evaluation.images import atomic_path

ROOT = Path(__file__).resolve().parents[1]


def _leftovers(folder):
    return sorted(p.name for p in Path(folder).iterdir() if p.name.startswith("."))


# --------------------------------------------------------------------------- atomic_path

@pytest.fixture
def umask():
    """Set the process umask for one test and restore it afterwards."""
    old = os.umask(0o022)
    os.umask(old)
    yield lambda m: os.umask(m)
    os.umask(old)


@pytest.mark.parametrize("mask", [0o022, 0o077, 0o002])
def test_atomic_new_file_gets_umask_default_mode(tmp_path, umask, mask):
    umask(mask)
    p = tmp_path / "new.bin"
    with atomic_path(p) as tmp:
        tmp.write_bytes(b"x")
    assert p.read_bytes() == b"x"
    assert p.stat().st_mode & 0o7777 == 0o666 & ~mask
    assert _leftovers(tmp_path) == []


def test_atomic_replaced_file_keeps_its_mode(tmp_path, umask):
    umask(0o077)
    p = tmp_path / "old.bin"
    p.write_bytes(b"old")
    os.chmod(p, 0o640)
    with atomic_path(p) as tmp:
        tmp.write_bytes(b"new")
    assert p.read_bytes() == b"new"
    assert p.stat().st_mode & 0o7777 == 0o640


def test_atomic_exception_removes_temp_and_keeps_original(tmp_path):
    p = tmp_path / "keep.bin"
    p.write_bytes(b"original")
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_path(p) as tmp:
            tmp.write_bytes(b"\0" * (1 << 20))
            raise RuntimeError("boom")
    assert p.read_bytes() == b"original"
    assert _leftovers(tmp_path) == []


def test_atomic_failed_replace_removes_temp(tmp_path, monkeypatch):
    p = tmp_path / "keep.bin"
    p.write_bytes(b"original")

    def fail(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError, match="No space"):
        with atomic_path(p) as tmp:
            tmp.write_bytes(b"\0" * (1 << 20))
    monkeypatch.undo()
    assert p.read_bytes() == b"original"
    assert _leftovers(tmp_path) == []


def test_atomic_replace_onto_directory_fails_clean(tmp_path):
    d = tmp_path / "adir"
    d.mkdir()
    (d / "inside").write_bytes(b"x")
    with pytest.raises(OSError):
        with atomic_path(d) as tmp:
            tmp.write_bytes(b"y" * 1000)
    assert (d / "inside").read_bytes() == b"x"
    assert _leftovers(tmp_path) == []


# --------------------------------------------------------------------------- train --out

def _cli(argv, capsys):
    rc = cli.main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _one_line_error(rc, err):
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, (rc, err)
    assert len(lines) == 1 and lines[0].startswith("nif-cl: error: "), err
    assert "Traceback" not in err
    return lines[0]


@pytest.fixture
def no_training(monkeypatch):
    """Fails the test if training (or mesh loading) starts."""
    import importlib

    train_module = importlib.import_module("nif_cl.training.trainer")
    calls = []

    def trap(*a, **k):
        calls.append(a)
        raise AssertionError("training started")

    monkeypatch.setattr(train_module, "train", trap)
    monkeypatch.setattr(cli, "load_mesh", trap)
    return calls


def test_train_unwritable_out_fails_before_training(tmp_path, capsys, no_training):
    regular = tmp_path / "file.txt"
    regular.write_text("x")
    readonly = tmp_path / "ro.nif"
    readonly.write_bytes(b"old")
    os.chmod(readonly, 0o444)
    cases = {
        "/dev/null/x.nif": "Not a directory",
        str(regular / "model.nif"): "Not a directory",
        str(regular / "deeper" / "model.nif"): "not a directory",
        str(tmp_path): "is a directory",
        "/dev/null": "not a regular file",
        str(readonly): "read-only",
    }
    for out, needle in cases.items():
        t0 = time.perf_counter()
        rc, so, err = _cli(["train", "--steps", "1", "--resolution", "8", "--no-progress",
                            "--out", out], capsys)
        dt = time.perf_counter() - t0
        line = _one_line_error(rc, err)
        assert needle.lower() in line.lower() and repr(out) in line, (out, line)
        assert dt < 2.0, (out, dt)       # the check itself, no mesh, device or training
        assert "trained" not in so
    assert no_training == []
    assert readonly.read_bytes() == b"old"
    assert _leftovers(tmp_path) == []   # the probe file is gone


def test_train_save_failure_falls_back_and_says_where(tmp_path, capsys, monkeypatch):
    from nif_cl.model.model import Model

    out = tmp_path / "out" / "model.nif"
    real_save = Model.save

    def failing_save(self, path):
        if Path(path) == out:
            raise OSError(28, "No space left on device")
        return real_save(self, path)

    monkeypatch.setattr(Model, "save", failing_save)
    kd = os.environ.get("NIF_CL_KERNEL_DIR")
    if kd:                                # a relative kernel dir must survive the chdir
        monkeypatch.setenv("NIF_CL_KERNEL_DIR", str(Path(kd).resolve()))
    monkeypatch.chdir(tmp_path)
    rc, so, err = _cli(["train", "--steps", "2", "--resolution", "8", "--batch-size", "256",
                        "--validate-every", "0", "--no-progress", "--out", str(out)], capsys)
    assert rc == 1, err
    rescued = sorted(tmp_path.glob("model.unsaved-*.nif"))
    assert len(rescued) == 1, sorted(p.name for p in tmp_path.iterdir())
    assert str(rescued[0]) in err and "No space left" in err and str(out) in err
    assert str(rescued[0]) in so          # the "wrote ..." line names the file written
    assert not out.exists()
    Model.load(rescued[0])                # a complete model file


# --------------------------------------------------------------------------- render size

def test_render_refuses_huge_image_with_one_line(tmp_path, capsys):
    t0 = time.perf_counter()
    rc, so, err = _cli(["render", str(tmp_path / "m.nif"), "--width", "100000", "--height",
                        "100000", "--out", str(tmp_path / "r")], capsys)
    line = _one_line_error(rc, err)
    assert "10000000000 pixels" in line and str(cli.MAX_RENDER_PIXELS) in line
    assert time.perf_counter() - t0 < 2.0
    cli.check_image_size(4096, 4096)      # the bound itself is allowed


# --------------------------------------------------------------------------- TrainConfig

def test_train_config_bounds_sizes():
    from nif_cl.training.trainer import MAX_SIZES, TrainConfig

    for name in ("batch_size", "val_rays", "n_val_poses"):
        with pytest.raises(ValueError, match=rf"TrainConfig\.{name} = 1000000000000 is too "
                                             rf"large: at most {MAX_SIZES[name]}"):
            TrainConfig(**{name: 10 ** 12})
        TrainConfig(**{name: MAX_SIZES[name]})


def test_numpy_scalars_accepted_in_configs():
    from nif_cl.nn.optim import OptimizerConfig
    from nif_cl.training.trainer import TrainConfig

    c = TrainConfig(learning_rate=np.float32(0.01), batch_size=np.int64(64),
                    steps=np.int32(3), loss_limit=np.float64(1e5),
                    divergence_lr_factor=np.float32(0.5))
    assert type(c.learning_rate) is float and type(c.batch_size) is int
    assert c.learning_rate == float(np.float32(0.01))
    json.dumps(c.to_dict())               # JSON-serializable (it goes into model files)
    with pytest.raises(ValueError, match="learning_rate"):
        TrainConfig(learning_rate=np.float32(np.nan))
    with pytest.raises(ValueError, match="batch_size"):
        TrainConfig(batch_size=np.bool_(True))
    o = OptimizerConfig(learning_rate=np.float32(0.01), beta1=np.float64(0.8),
                        decay_interval=np.int64(7), warmup_steps=np.int32(2))
    d = json.loads(o.to_json())
    assert d["learning_rate"] == float(np.float32(0.01)) and d["decay_interval"] == 7
    assert type(o.decay_interval) is int and type(o.beta1) is float
    assert OptimizerConfig.from_json(o.to_json()) == o


# --------------------------------------------------------------------------- voxelize

def test_voxelize_refuses_grids_that_do_not_fit(monkeypatch):
    import importlib

    from nif_cl import data

    vx = importlib.import_module("nif_cl.geometry.voxelize")
    mesh, _ = data.load("default").normalized(16)
    monkeypatch.setattr(vx, "_physical_memory", lambda: 16 << 30)
    t0 = time.perf_counter()
    with pytest.raises(vx.VoxelizeMemoryError, match=r"resolution 2048 needs about 48\.0 GiB, "
                                                      r"more than the limit of 12\.8 GiB"):
        vx.voxelize(mesh, 2048)
    with pytest.raises(MemoryError, match=r"\(solid\) needs about"):
        vx.voxelize(mesh, 1024, solid=True)
    with pytest.raises(ValueError, match="corner_inside at resolution 1024"):
        vx.corner_inside(mesh, 1024)
    assert time.perf_counter() - t0 < 1.0      # refused before allocating anything
    assert vx.memory_estimate(2048) == 6 * 2048 ** 3
    # what fits still works, unchanged
    g = vx.voxelize(mesh, 16)
    assert g.n_occupied > 0


# --------------------------------------------------------------------------- model files

def _model_bytes():
    from nif_cl import data
    from nif_cl.geometry import deform
    from nif_cl.model.model import Model, preset

    m = Model(data.load("default"), deform.Twist(), preset("proposed", resolution=8), seed=0)
    return m.to_bytes()


@pytest.fixture(scope="module")
def model_bytes():
    return _model_bytes()


def _rewrite_header(raw, edit):
    """The model file ``raw`` with its header JSON edited and the sha256 recomputed."""
    magic, version, hlen = struct.unpack_from("<8sIQ", raw, 0)
    hdr = json.loads(raw[20:20 + hlen])
    params = raw[20 + hlen:-32]
    hdr = edit(hdr)
    h = json.dumps(hdr).encode()
    body = struct.pack("<8sIQ", magic, version, len(h)) + h + params
    return body + hashlib.sha256(body).digest()


def _set(path, value):
    def edit(h):
        d = h
        for k in path[:-1]:
            d = d[k]
        d[path[-1]] = value
        return h
    return edit


MALFORMED = {
    "resolution string": (_set(["voxels", "resolution"], "eight"), "voxels.resolution"),
    "resolution float": (_set(["voxels", "resolution"], 8.5), "voxels.resolution"),
    "resolution huge": (_set(["voxels", "resolution"], 10 ** 9), "resolution"),
    "voxels a list": (_set(["voxels"], [1, 2]), "voxels"),
    "occupancy not base64": (_set(["voxels", "occupancy_bits"], "!!"), "valid model"),
    "occupancy a number": (_set(["voxels", "occupancy_bits"], 5), "occupancy_bits"),
    "n_occupied string": (_set(["voxels", "n_occupied"], "x"), "n_occupied"),
    "eps string": (_set(["voxels", "eps"], "tiny"), "voxels.eps"),
    "solid string": (_set(["voxels", "solid"], "no"), "voxels.solid"),
    "n_materials string": (_set(["n_materials"], "two"), "n_materials"),
    "n_materials zero": (_set(["n_materials"], 0), "n_materials"),
    "material_names a number": (_set(["material_names"], 7), "material_names"),
    "seed string": (_set(["seed"], "zero"), "seed"),
    "training a list": (_set(["training"], [1, 2]), "training"),
    "config a number": (_set(["config"], 3), "config"),
    "config bad field": (_set(["config", "resolution"], "big"), "valid model"),
    "deformation garbage": (_set(["deformation"], {"family": 12}), "valid model"),
    "transform a string": (_set(["transform"], "identity"), "transform"),
    "field_config missing": (lambda h: {k: v for k, v in h.items() if k != "field_config"},
                             "field_config"),
    "layout a list": (_set(["params", "layout"], []), "params.layout"),
    "count negative": (_set(["params", "count"], -4), "params count"),
    "count string": (_set(["params", "count"], "many"), "params count"),
    "header a list": (lambda h: [h], "JSON object"),
    # values (not only types) are checked: each of these used to load
    "eps NaN": (_set(["voxels", "eps"], float("nan")), "voxels.eps"),
    "eps half a voxel": (_set(["voxels", "eps"], 1 / 16), "voxels.eps"),
    "n_triangles below -1": (_set(["voxels", "n_triangles"], -5), "voxels.n_triangles"),
    "seed negative": (_set(["seed"], -1), "seed"),
    "transform resolution float": (_set(["transform", "resolution"], 8.0),
                                   "transform.resolution"),
    "transform resolution other": (_set(["transform", "resolution"], 16),
                                   "transform.resolution"),
    "transform scale string": (_set(["transform", "scale"], "2"), "transform.scale"),
    "voxel resolution not the config's": (_set(["voxels", "resolution"], 4),
                                          "config's resolution"),
    "freq_scale beyond float32": (lambda h: _set(["field_config", "encoding", "freq_scale"],
                                                 1e300)(_set(["config", "field", "encoding",
                                                              "freq_scale"], 1e300)(h)),
                                  "freq_scale"),
}


def test_malformed_header_with_valid_checksum_is_model_file_error(model_bytes):
    from nif_cl.model.model import Model, ModelFileError

    Model.from_bytes(model_bytes)                      # the unedited file loads
    for name, (edit, needle) in MALFORMED.items():
        data = _rewrite_header(model_bytes, edit)
        with pytest.raises(ModelFileError) as ei:
            Model.from_bytes(data, name="m.nif")
        msg = str(ei.value)
        assert msg.startswith("m.nif: ") and needle in msg and "\n" not in msg, (name, msg)


def test_info_on_malformed_header_prints_one_line(model_bytes, tmp_path, capsys):
    p = tmp_path / "bad.nif"
    for name in ("resolution string", "voxels a list", "seed string", "header a list"):
        p.write_bytes(_rewrite_header(model_bytes, MALFORMED[name][0]))
        rc, so, err = _cli(["info", str(p)], capsys)
        line = _one_line_error(rc, err)
        assert str(p) in line, (name, line)


def test_from_bytes_checks_the_declared_network_before_building_it(model_bytes,
                                                                   monkeypatch):
    """A header declaring a larger network than the stored floats (valid checksum) is
    refused from the configs alone: the NeuralField is never constructed (it used to be,
    allocating what the header declared: ~1-3.6 GB from an 85 KB file)."""
    import nif_cl.nn.field
    from nif_cl.model.model import Model, ModelFileError

    def grow(h):
        for enc in (h["config"]["field"]["encoding"], h["field_config"]["encoding"]):
            enc.update(log2_hashmap_size=24, n_features_per_level=4, base_resolution=1024)
        return h

    built = []
    real = nif_cl.nn.field.NeuralField.__init__

    def spy(self, *a, **kw):
        built.append(1)
        return real(self, *a, **kw)

    monkeypatch.setattr(nif_cl.nn.field.NeuralField, "__init__", spy)
    t0 = time.perf_counter()
    with pytest.raises(ModelFileError, match=r"m\.nif: the parameters \(\d+ floats\) do not "
                                             r"match the network this config builds"):
        Model.from_bytes(_rewrite_header(model_bytes, grow), name="m.nif")
    assert built == [] and time.perf_counter() - t0 < 2.0
    Model.from_bytes(model_bytes)                      # the unedited file still builds
    assert built == [1]


def test_from_bytes_stored_layout_must_describe_the_stored_floats(model_bytes):
    """16 extra floats (count raised to match, checksum valid): the stored layout no longer
    describes the stored floats -> ModelFileError before anything is built."""
    from nif_cl.model.model import Model, ModelFileError

    magic, version, hlen = struct.unpack_from("<8sIQ", model_bytes, 0)
    hdr = json.loads(model_bytes[20:20 + hlen])
    hdr["params"]["count"] += 16
    h = json.dumps(hdr).encode()
    body = struct.pack("<8sIQ", magic, version, len(h)) + h + model_bytes[20 + hlen:-32] + \
        bytes(64)
    with pytest.raises(ModelFileError, match=r"the stored parameter layout describes \d+ "
                                             r"floats, the file holds \d+"):
        Model.from_bytes(body + hashlib.sha256(body).digest())


def test_load_is_bounded(tmp_path, model_bytes):
    from nif_cl.model.model import Model, ModelFileError

    t0 = time.perf_counter()
    with pytest.raises(ModelFileError, match="/dev/zero: not a model file: it is a device"):
        Model.load("/dev/zero")
    fifo = tmp_path / "pipe.nif"
    os.mkfifo(fifo)
    with pytest.raises(ModelFileError, match="not a regular file"):
        Model.load(fifo)                               # refused without opening (no block)
    with pytest.raises(ModelFileError, match="not a model file: it is a directory"):
        Model.load(tmp_path)
    big = tmp_path / "big.nif"
    with open(big, "wb") as f:                         # sparse: takes no disk space
        f.write(model_bytes[:20])
        f.truncate((4 << 30) + 1)
    with pytest.raises(ModelFileError, match=r"larger than any model file \(at most "
                                             r"4294967296 bytes = 4 GiB\)"):
        Model.load(big)
    # a prefix that declares a header larger than the file: refused after 52 bytes
    huge = tmp_path / "huge.nif"
    huge.write_bytes(struct.pack("<8sIQ", b"NIFCLMDL", 1, 1 << 40) + b"\0" * 100)
    with pytest.raises(ModelFileError, match="truncated: the header alone needs"):
        Model.load(huge)
    assert time.perf_counter() - t0 < 2.0
    ok = tmp_path / "ok.nif"
    ok.write_bytes(model_bytes)
    Model.load(ok)


# --------------------------------------------------------------------------- encoding, camera

def test_freq_scale_bounded_by_float32_kernel():
    """freq_scale·2^(F-1) above 2^24 (MAX_BAND_FREQUENCY) is refused by EncodingConfig with
    a ValueError that states the limit (1e300 used to reach the kernel as FREQ_SCALE=inff
    and fail the build with KernelBuildError); the bound itself is allowed."""
    from nif_cl.nn.encoding import MAX_BAND_FREQUENCY, EncodingConfig

    assert MAX_BAND_FREQUENCY == 2.0 ** 24
    for kw in (dict(freq_scale=1e300), dict(freq_scale=3.5e38), dict(freq_scale=1e30),
               dict(n_frequencies=12, freq_scale=2.0 ** 13 * 1.001),
               dict(n_frequencies=0, freq_scale=2.0 ** 25)):
        with pytest.raises(ValueError, match=r"freq_scale .* too large: .* exceeds "
                                             r"16777216 = 2\^24"):
            EncodingConfig(**kw)
    with pytest.raises(ValueError, match="smallest normal float32"):
        EncodingConfig(freq_scale=1e-300)            # float32 0: the bands would be constant
    EncodingConfig(n_frequencies=12, freq_scale=2.0 ** 13)
    EncodingConfig(n_frequencies=0, freq_scale=2.0 ** 24)
    EncodingConfig(freq_scale=np.float32(1.0))


def test_camera_checks_sizes_and_vectors():
    from nif_cl.evaluation import camera
    from nif_cl.evaluation.camera import MAX_RENDER_PIXELS, Camera

    assert cli.MAX_RENDER_PIXELS is camera.MAX_RENDER_PIXELS == 4096 * 4096   # one bound
    t0 = time.perf_counter()
    Camera(width=4096, height=4096)                  # the bound itself (no rays made)
    for w, h in ((4097, 4096), (1, MAX_RENDER_PIXELS + 1), (10 ** 12, 10 ** 12)):
        with pytest.raises(ValueError, match=f"{w}x{h} = {w * h} pixels is too large"):
            Camera(width=w, height=h)
    assert time.perf_counter() - t0 < 1.0            # refused before allocating rays
    for bad in (2.5, 8.0, True, np.bool_(True), "8", None, np.float64(4)):
        with pytest.raises(ValueError, match="must be an integer number of pixels"):
            Camera(width=bad)
    with pytest.raises(ValueError, match="must be an integer"):
        Camera.orbit((0, 0, 0), (1, 1, 1), width=2.5)
    cam = Camera(width=np.int64(3), height=np.uint8(2), eye=np.array([0.5, -2.0, 0.5]))
    assert type(cam.width) is int and cam.width == 3 and cam.height == 2
    assert cam.eye == (0.5, -2.0, 0.5) and Camera.from_json(cam.to_json()) == cam
    json.dumps(cam.to_json())
    for kw, needle in ((dict(up=(np.nan, 0, 1)), "up must be finite"),
                       (dict(eye=(0, np.inf, 0)), "eye must be finite"),
                       (dict(target=(0, 0)), "target must be 3 finite numbers"),
                       (dict(up=(0, 0, 0)), "up vector must be nonzero"),
                       (dict(eye=(1e308, 0, 0), target=(-1e308, 0, 0)), "too far apart"),
                       (dict(fov_deg=np.nan), "fov_deg"), (dict(fov_deg="40"), "fov_deg")):
        with pytest.raises(ValueError, match=needle):
            Camera(**kw)
    # huge but finite vectors: normalised without overflow -> finite unit directions
    for kw in (dict(eye=(1e300, -1e300, 0.0)), dict(up=(0.0, 1e300, 1e300)),
               dict(up=(0.0, 0.0, 5e-324))):
        o, d = Camera(width=3, height=2, **kw).rays()
        assert np.isfinite(o).all() and np.isfinite(d).all(), kw
        assert np.all(np.abs(np.linalg.norm(d, axis=1) - 1) < 1e-12), kw


# --------------------------------------------------------------------------- mesh files

def test_mesh_file_errors_are_clear(tmp_path):
    from nif_cl.geometry.mesh import MeshError, load_mesh

    flat = tmp_path / "flat.ply"
    flat.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n"
                    "property float y\nelement face 1\nproperty list uchar int "
                    "vertex_indices\nend_header\n0 0\n1 0\n0 1\n3 0 1 2\n")
    with pytest.raises(MeshError, match=r"the PLY vertices have no z property \(they have: "
                                        r"x, y\)"):
        load_mesh(flat)
    junk = tmp_path / "junk.obj"
    junk.write_bytes(np.random.default_rng(7).bytes(4096))
    with pytest.raises(MeshError, match=r"junk.obj is not a text OBJ file: byte \d+"):
        load_mesh(junk)
    notply = tmp_path / "x.ply"
    notply.write_bytes(b"\x00\x01garbage")
    with pytest.raises(MeshError, match="is not a PLY file"):
        load_mesh(notply)


@pytest.mark.parametrize("scale,needle", [(1e300, "too large.*overflow"),
                                          (1e80, "too large.*overflow"),
                                          (1e-300, "too small.*underflow"),
                                          (1e-100, "too small.*underflow")])
def test_mesh_overflow_and_underflow_are_named(scale, needle):
    from nif_cl import data
    from nif_cl.geometry.mesh import MeshError, load_mesh

    m = data.load("teapot")
    with pytest.raises(MeshError, match=needle):
        load_mesh((m.vertices * scale, m.faces))


def test_mesh_within_supported_scales_still_loads():
    from nif_cl import data
    from nif_cl.geometry.mesh import load_mesh

    m = data.load("teapot")
    ref = load_mesh((m.vertices, m.faces))
    for scale in (1e70, 1e-70):
        s = load_mesh((m.vertices * scale, m.faces))
        assert s.n_faces == ref.n_faces
        # unit normals at any supported scale (tolerance: float64 round-off of the
        # normalization)
        np.testing.assert_allclose(np.linalg.norm(s.vertex_normals, axis=1), 1.0, atol=1e-12)


# --------------------------------------------------------------------------- PYOPENCL_CTX

@pytest.mark.parametrize("value", ["57:0", "0:99", "no-such-platform"])
def test_invalid_pyopencl_ctx_names_value_and_devices(monkeypatch, value):
    from nif_cl import runtime

    monkeypatch.setattr(runtime, "_default_queue", None)
    monkeypatch.setenv("PYOPENCL_CTX", value)
    with pytest.raises(runtime.DeviceSelectionError) as ei:
        runtime.default_queue()
    msg = str(ei.value)
    plat = runtime._platforms()[0].name.strip()
    assert msg.startswith(f"PYOPENCL_CTX={value!r} does not select an OpenCL device")
    assert "available: platform 0" in msg and plat in msg and "\n" not in msg
    assert isinstance(ei.value, ValueError)


# --------------------------------------------------------------------------- TriangleTracer

def _sphere():
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def _sphere_rays(rng, n):
    """Origins on a radius-3 sphere, aimed at points within 0.6 of the centre: every ray
    hits the unit sphere well away from its silhouette (no grazing)."""
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    o = 3.0 * u
    d = rng.uniform(-0.6, 0.6, size=(n, 3)) - o
    return o, d / np.linalg.norm(d, axis=1, keepdims=True)


@pytest.mark.parametrize("scale,offset", [(1e14, 0.0), (1e16, -3e16), (1.0, 1e13),
                                          (1e-15, 0.0), (1e-14, 2.5e-13), (1e-25, 1e-24)])
def test_tracer_is_scale_invariant(queue, scale, offset):
    from nif_cl.reference import triangle as reftri
    from nif_cl.rt.trace import TriangleTracer

    V0, F = _sphere()
    o0, d = _sphere_rays(np.random.default_rng(31), 300)
    V, o = V0 * scale + offset, o0 * scale + offset
    tr = TriangleTracer(V, F, queue=queue)
    assert tr.frame[1] != 1.0 or tr.frame[0].any()
    t, tri, bary = tr.intersect(o, d)
    tr_ref, tri_ref, bary_ref = reftri.closest_hit(V, F, o, d)    # float64 brute force
    hit = np.isfinite(tr_ref)
    assert hit.all()                       # the rays are built to hit
    assert np.array_equal(np.isfinite(t), hit) and (tri >= 0).all()
    # float32 rounding of the normalized frame (vertices, origins, watertight test): a few
    # ulp of the frame's coordinates (~3) relative to t (~2); rays are far from grazing
    rel = np.abs(t.astype(np.float64) - tr_ref) / tr_ref
    assert rel.max() < 2e-6, rel.max()
    # the triangle ids agree up to shared edges/vertices (ties), barycentrics then agree
    same = tri == tri_ref
    assert same.mean() > 0.98
    np.testing.assert_allclose(bary[same], bary_ref[same], atol=1e-5)
    # the interval is scaled too: a tmax before the hit misses, one after it hits
    assert not tr.occluded(o, d, 0.0, tr_ref * 0.999).any()
    assert tr.occluded(o, d, 0.0, tr_ref * 1.001).all()
    t2, _, _ = tr.intersect(o, d, tmin=tr_ref * 1.001)               # the far side
    assert (t2 > t).all() and np.isfinite(t2).all()
    # refit into an ordinary frame and back
    tr.refit(V0)
    assert tr.frame[1] == 1.0 and not tr.frame[0].any()
    t3, _, _ = tr.intersect(o0, d)
    np.testing.assert_allclose(t3, reftri.closest_hit(V0, F, o0, d)[0], rtol=2e-6)


def test_tracer_ordinary_mesh_untouched(queue):
    from nif_cl.rt.trace import TriangleTracer

    V, F = _sphere()
    tr = TriangleTracer(V * 100.0 + 5.0, F, queue=queue)
    assert tr.frame[1] == 1.0 and not tr.frame[0].any()
    assert np.array_equal(tr.vertices32, (V * 100.0 + 5.0).astype(np.float32))


def test_tracer_refuses_unservable_scales(queue):
    from nif_cl.rt.trace import TriangleTracer

    V, F = _sphere()
    with pytest.raises(ValueError, match="beyond 1e\\+30 are not supported"):
        TriangleTracer(V * 1e31, F, queue=queue)
    with pytest.raises(ValueError, match="extent .* is below 1e-30"):
        TriangleTracer(V * 1e-32, F, queue=queue)


def test_tracer_interval_rule_matches_model(queue):
    from nif_cl.rt.trace import TriangleTracer

    V, F = _sphere()
    tr = TriangleTracer(V, F, queue=queue)
    o, d = _sphere_rays(np.random.default_rng(5), 10)
    for call in (tr.intersect, tr.occluded):
        with pytest.raises(ValueError, match=r"tmax 1\.0 is below tmin 2\.0"):
            call(o, d, 2.0, 1.0)
        with pytest.raises(ValueError, match="tmin is infinite"):
            call(o, d, -np.inf)
        with pytest.raises(ValueError, match="tmin is NaN"):
            call(o, d, np.nan)
        tmin = np.zeros(10)
        tmin[[4, 6]] = [-np.inf, np.nan]
        with pytest.raises(ValueError, match=r"2 ray\(s\) have a tmin that is NaN or "
                                             r"infinite.*first at index 4"):
            call(o, d, tmin)
        tmax = np.full(10, 5.0)
        tmax[[7, 8, 9]] = [-1.0, np.nan, 0.5]
        with pytest.raises(ValueError, match=r"3 ray\(s\) have a tmax that is NaN or below "
                                             r"tmin; first at index 7"):
            call(o, d, 1.0, tmax)
        for bad in (np.zeros(9), np.zeros((10, 1))):
            with pytest.raises(ValueError, match=r"tmin must be a scalar or have shape "
                                                 r"\(10,\)"):
                call(o, d, bad)
            with pytest.raises(ValueError, match=r"tmax must be a scalar or have shape "
                                                 r"\(10,\)"):
                call(o, d, 0.0, bad)
    # an empty interval (tmin == tmax) is a miss, as in Model.trace
    assert not tr.occluded(o, d, 2.0, 2.0).any()
    t, tri, _ = tr.intersect(o, d, 2.0, 2.0)
    assert (tri == -1).all() and np.isinf(t).all()
