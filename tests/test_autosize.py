"""nif_cl.training.autosize: the table sizing rule (exact vertex counts against brute force, the
power-of-two rule, dense levels, bad input) and the guided search (an easy scene, a sphere,
gets a smaller model than a hard one, the dragon).  Seeded; PoCL."""
import math

import numpy as np
import pytest

from nif_cl import autosize as A
from nif_cl import data
from nif_cl.geometry import deform
from nif_cl.nn.encoding import EncodingConfig
from nif_cl.geometry.mesh import load_mesh


def _brute_touched(occ, res, F, c=math.pi, n=17):
    """Vertices touched by a dense sample of points of every occupied voxel (the voxel's
    closed box, endpoints included, plus the γ maps' critical points), through the
    encoding's vertex convention (i0 = min(floor(x·res), res-1); vertices i0, i0+1)."""
    R = occ.shape[0]
    s = np.linspace(0.0, 1.0, n)
    per_axis = []
    for v in range(R):
        x = (v + s) / R
        crit = [x]
        for k in range(F):
            a = c * 2.0 ** k
            for c0 in (math.pi / 2, 0.0):     # sin extremes, cos extremes
                m = np.arange(math.ceil((a * v / R - c0) / math.pi),
                              math.floor((a * (v + 1) / R - c0) / math.pi) + 1)
                crit.append((c0 + m * math.pi) / a)
        per_axis.append(np.unique(np.concatenate(crit)))
    ids = []
    for vx, vy, vz in np.argwhere(occ):
        P = np.stack(np.meshgrid(per_axis[vx], per_axis[vy], per_axis[vz], indexing="ij"),
                     -1).reshape(-1, 3)
        maps = [P]
        for k in range(F):
            a = c * 2.0 ** k
            maps += [0.5 * (np.sin(a * P) + 1), 0.5 * (np.cos(a * P) + 1)]
        for M in maps:
            i0 = np.minimum(np.floor(np.clip(M, 0, 1) * res), res - 1).astype(np.int64)
            for d in np.ndindex(2, 2, 2):
                w = i0 + np.asarray(d)
                ids.append((w[:, 0] * (res + 1) + w[:, 1]) * (res + 1) + w[:, 2])
    return int(np.unique(np.concatenate(ids)).size)


@pytest.mark.parametrize("res,F", [(5, 0), (16, 0), (7, 1), (16, 2)])
def test_touched_vertices_equals_brute_force(res, F):
    rng = np.random.default_rng(11 + res + F)
    occ = rng.random((6, 6, 6)) < 0.12
    occ[0, 0, 0] = occ[5, 5, 5] = True          # both ends of the clamp range
    got = A.touched_vertices(occ, res, F)
    # exact: the sample spacing in the image (derivative <= c·2^(F-1)/2 times a voxel /16)
    # stays below one cell of the level, and the critical points give the exact extremes,
    # so the sample touches exactly the cells the interval rule counts
    assert got == _brute_touched(occ, res, F)
    assert 0 < got <= (res + 1) ** 3


def test_touched_vertices_single_voxel_closed_form():
    occ = np.zeros((4, 4, 4), bool)
    occ[1, 2, 3] = True
    # level res 8: x in [1/4, 1/2] -> cells 2..4 -> vertices 2..5 (4); y in [1/2, 3/4] ->
    # vertices 4..7 (4); z in [3/4, 1] -> cells 6..7 (x = 1 clamps into the last cell) ->
    # vertices 6..8 (3)
    assert A.touched_vertices(occ, 8) == 4 * 4 * 3
    # a coarse level of one cell: its 8 vertices
    assert A.touched_vertices(occ, 1) == 8
    # the γ images add vertices (never remove any)
    assert A.touched_vertices(occ, 8, n_frequencies=2) > 48
    assert A.touched_vertices(np.zeros((4, 4, 4), bool), 8) == 0


def test_table_size_rule_power_of_two_dense_levels_and_headroom():
    R = 16
    shell = np.zeros((R, R, R), bool)
    shell[3:13, 3:13, 3:13] = True
    solid = shell.copy()
    shell[4:12, 4:12, 4:12] = False
    enc = EncodingConfig(n_levels=2, base_resolution=32, n_frequencies=3)
    r = A.table_size_rule(shell, enc)
    t_fine = A.touched_vertices(shell, 64)
    assert r["touched"] == [A.touched_vertices(shell, 32), t_fine]
    T = 2 ** r["log2_hashmap_size"]
    # the smallest power of two holding the finest level's touched vertices at load 1
    assert T >= t_fine and T // 2 < t_fine
    # levels whose dense size fits in T are dense; the finest (65^3 = 274625 > T) hashed
    assert r["dense"] == [(32 + 1) ** 3 <= T, False]
    assert r["dense_entries"] == [33 ** 3, 65 ** 3]
    sized = A.sized_encoding(shell, enc)
    assert sized.log2_hashmap_size == r["log2_hashmap_size"]
    assert r["entries"] == sized.n_entries
    # headroom and load move T by powers of two
    assert A.table_size_rule(shell, enc, headroom=-2)["log2_hashmap_size"] == \
        r["log2_hashmap_size"] - 2
    assert A.table_size_rule(shell, enc, max_load=0.5)["log2_hashmap_size"] == \
        r["log2_hashmap_size"] + 1
    # more occupied voxels, larger table
    assert A.table_size_rule(solid, enc)["log2_hashmap_size"] > r["log2_hashmap_size"]
    # never larger than all-dense needs: 2^19 >= 65^3 is the cap, whatever the headroom
    assert A.table_size_rule(solid, enc, headroom=6)["log2_hashmap_size"] == 19
    # the γ images touch more: the collision-free size is at least as large
    assert A.table_size_rule(shell, enc, include_gamma=True)["log2_hashmap_size"] >= \
        r["log2_hashmap_size"]
    # clamp from below
    tiny = np.zeros((R, R, R), bool)
    tiny[5, 5, 5] = True
    assert A.table_size_rule(tiny, enc, min_log2=10)["log2_hashmap_size"] == 10


def test_table_size_rule_bad_input():
    occ = np.ones((4, 4, 4), bool)
    enc = EncodingConfig()
    with pytest.raises(ValueError, match="max_load"):
        A.table_size_rule(occ, enc, max_load=0)
    with pytest.raises(ValueError, match="occupancy"):
        A.touched_vertices(np.ones((4, 4)), 8)
    with pytest.raises(ValueError, match="level_resolution"):
        A.touched_vertices(occ, 0)
    with pytest.raises(ValueError, match="encoding"):
        A.table_size_rule(occ, {"n_levels": 2})
    with pytest.raises(ValueError, match="headroom"):
        A.table_size_rule(occ, enc, headroom=1.5)


def test_config_nbytes_matches_model():
    from nif_cl.model.model import Model
    from nif_cl.geometry.voxelize import voxelize

    mesh, tf = data.load("teapot").normalized(16)
    vox = voxelize(mesh, 16)
    for k in (A.DEFAULT_START, A.DEFAULT_START.replace(width=64, n_levels=2, table=0),
              A.PAPER_DEFAULT.replace(resolution=16)):
        cfg = A.knobs_to_config(k, vox)
        m = Model(mesh, deform.Twist(), cfg, normalize=False, _voxels=vox, _transform=tf)
        assert A.config_nbytes(cfg, mesh.n_materials) == m.nbytes
    # preset versions: the knobs' field keeps the version's changes (midpoints, the parity
    # rule, version 3's albedo priority), and the byte count follows the larger MLP input
    from nif_cl.model.config import ALBEDO_PRIORITY_V3

    k = A.DEFAULT_START
    v1, v2, v3 = (A.knobs_to_config(k, vox, preset_version=v) for v in (1, 2, 3))
    assert not v1.field.midpoints and not v1.parity_rule
    assert v2.field.midpoints and v2.parity_rule and v3.field.midpoints
    assert v2.field.encoding == v1.field.encoding and v2.field.width == v1.field.width
    assert v3.field.loss.task_priorities[3] == ALBEDO_PRIORITY_V3
    m2 = Model(mesh, deform.Twist(), v2, normalize=False, _voxels=vox, _transform=tf)
    assert A.config_nbytes(v2, mesh.n_materials) == m2.nbytes > A.config_nbytes(v1, mesh.n_materials)
    with pytest.raises(ValueError, match="unknown preset version"):
        A.knobs_to_config(k, vox, preset_version=8)
    # version 4's separate albedo field is not searched: refused, and its bytes (when a
    # config has one) are counted
    with pytest.raises(ValueError, match="albedo field is not searched"):
        A.knobs_to_config(k, vox, preset_version=4)
    import dataclasses
    from nif_cl.model.config import DEFAULT_ALBEDO_FIELD

    v4 = dataclasses.replace(v2, albedo_field=DEFAULT_ALBEDO_FIELD)
    m4 = Model(mesh, deform.Twist(), v4, normalize=False, _voxels=vox, _transform=tf)
    assert A.config_nbytes(v4, mesh.n_materials) == m4.nbytes == \
        m2.nbytes + m4.albedo_field.nbytes


def test_knobs_to_config_float16_tables():
    """``table_dtype="float16"``: the same model with half tables; its bytes (counted without
    building it) match the built model's and are the float32 count less 2 bytes per table
    value; an unknown dtype is refused by name."""
    from nif_cl.model.model import Model
    from nif_cl.geometry.voxelize import voxelize

    mesh, tf = data.load("teapot").normalized(16)
    vox = voxelize(mesh, 16)
    k = A.DEFAULT_START.replace(n_levels=2)
    c32 = A.knobs_to_config(k, vox, preset_version=2)
    c16 = A.knobs_to_config(k, vox, preset_version=2, table_dtype="float16")
    assert c16.field.encoding.table_dtype == "float16"
    assert c32.field.encoding.table_dtype == "float32"
    m = Model(mesh, deform.Twist(), c16, normalize=False, _voxels=vox, _transform=tf)
    enc = c32.field.encoding
    assert A.config_nbytes(c16, mesh.n_materials) == m.nbytes == \
        A.config_nbytes(c32, mesh.n_materials) - 2 * enc.n_params
    with pytest.raises(ValueError, match="table_dtype"):
        A.knobs_to_config(k, vox, table_dtype="bfloat16")
    with pytest.raises(ValueError, match="table_dtype"):
        A.autosize(mesh, deform.Twist(), table_dtype="float64")


def test_autosize_bad_arguments():
    mesh = data.load("teapot")
    with pytest.raises(ValueError, match="target_normal_deg"):
        A.autosize(mesh, deform.Twist(), target_normal_deg=-1)
    with pytest.raises(ValueError, match="target_distance_voxels"):
        A.autosize(mesh, deform.Twist(), target_distance_voxels=float("nan"))
    with pytest.raises(ValueError, match="components"):
        A.autosize(mesh, deform.Twist(), components=("depth",))
    with pytest.raises(ValueError, match="max_trials"):
        A.autosize(mesh, deform.Twist(), max_trials=0)
    # the spelling: the module is callable
    import nif_cl

    with pytest.raises(ValueError, match="target_hit_accuracy"):
        nif_cl.autosize(mesh, deform.Twist(), target_hit_accuracy=1.5)


def test_shortfall_zero_iff_targets_met():
    m = {"normal_deg": 10.0, "distance_voxels_ref": 0.2, "hit_accuracy": 0.95}
    assert A.shortfall(m, 15, 0.5, 0.9) == 0.0
    assert A.shortfall(m, 5, 0.5, 0.9) == pytest.approx(math.log(2))
    assert A.shortfall(m, 5, 0.1, None) == pytest.approx(2 * math.log(2))
    assert A.shortfall(dict(m, normal_deg=float("nan")), 15, 0.5, 0.9) == A.NAN_SHORTFALL


def test_autosize_sphere_smaller_than_dragon():
    """Same targets, start and budget.  Measured here (PoCL, 2 cores): the sphere meets the
    targets at the start configuration (normal ~11 deg, 0.2 reference voxels); the dragon
    misses them there (~30 deg, ~1.4 voxels) and the search grows it."""
    import trimesh

    sphere = load_mesh(trimesh.creation.icosphere(subdivisions=3), name="sphere")
    dragon = data.load("dragon")
    kw = dict(target_normal_deg=15.0, target_distance_voxels=0.5, target_hit_accuracy=0.9,
              max_trials=5, components=("width", "n_levels"), eval_poses=2, eval_rays=2048,
              train_config=A.default_train_config(steps=300, batch_size=4096))
    lines = []
    easy = A.autosize(sphere, deform.Twist(), progress=lines.append, **kw)
    hard = A.autosize(dragon, deform.Twist(), progress=lines.append, **kw)
    assert easy.met and len(easy.trials) == 1, "\n".join(lines)
    assert easy.knobs == A.DEFAULT_START
    assert not hard.trials[0]["met"], "\n".join(lines)
    assert len(hard.trials) == 5
    assert hard.nbytes > easy.nbytes, "\n".join(lines)
    print("\n".join(lines))   # the search log, shown with -s
    # the pick is the trained model it reports, with its measured numbers
    for r in (easy, hard):
        assert r.model.nbytes == r.nbytes
        assert r.rays_per_s > 0 and r.device
        assert r.accuracy["normal_deg"] == r.trials[
            [t["summary"] for t in r.trials].index(r.knobs.short())]["accuracy"]["normal_deg"]
        d = r.to_dict()
        assert d["knobs"] == r.knobs.to_dict() and d["nbytes"] == r.nbytes
    # not met: the least shortfall of all trials
    if not hard.met:
        assert min(t["shortfall"] for t in hard.trials) == A.shortfall(
            hard.accuracy, 15.0, 0.5, 0.9)


def test_cli_train_target_flags(tmp_path, capsys):
    """The flags parse; one without the other, or a preset other than 'proposed', is a
    one-line error (exit status 2) before any training."""
    from nif_cl import cli

    a = cli.build_parser().parse_args(["train", "--out", "m.nif", "--target-normal-deg", "12",
                                       "--target-distance-voxels", "0.4"])
    assert a.target_normal_deg == 12.0 and a.target_distance_voxels == 0.4
    out = tmp_path / "m.nif"
    assert cli.main(["train", "--mesh", "teapot", "--out", str(out),
                     "--target-normal-deg", "12"]) == 2
    assert "--target-distance-voxels" in capsys.readouterr().err
    assert cli.main(["train", "--mesh", "teapot", "--out", str(out), "--preset",
                     "deformed-baseline", "--target-normal-deg", "12",
                     "--target-distance-voxels", "0.4"]) == 2
    assert "proposed" in capsys.readouterr().err
    assert not out.exists()


def test_autosize_cli_preset_version_and_quickstart_recipe(tmp_path):
    """``--preset-version 2 --quickstart-recipe --table-dtype float16``: every trial is a
    version-2 model (segment midpoints, the parity rule) with half tables, trained with the
    cosine decay and the quickstart's ray mix, and the JSON says so."""
    import json

    from nif_cl.model.model import Model

    js, nif = tmp_path / "a.json", tmp_path / "a.nif"
    assert A.main(["--mesh", "teapot", "--steps", "20", "--batch-size", "512",
                   "--max-trials", "1", "--eval-poses", "1", "--eval-rays", "256",
                   "--no-default", "--preset-version", "2", "--quickstart-recipe",
                   "--table-dtype", "float16", "--json", str(js), "--save", str(nif)]) == 0
    d = json.loads(js.read_text())
    assert d["preset_version"] == 2 and d["quickstart_recipe"] is True
    assert d["table_dtype"] == "float16"
    assert d["config"]["field"]["encoding"]["table_dtype"] == "float16"
    m = Model.load(nif)
    assert m.field.config.midpoints and m.config.parity_rule
    assert m.field.table_dtype == "float16" and m.nbytes == d["nbytes"]
    tc = m.training["train_config"]
    assert tc["lr_schedule"] == "cosine" and tc["dataset"]["secondary_fraction"] == 0.35


def test_autosize_cli_resume_starts_from_the_earlier_pick(tmp_path):
    """``--resume JSON`` starts the search at that result's knobs (the first trial is that
    configuration); a file without knobs is a one-line error."""
    import json

    start = A.DEFAULT_START.replace(width=16, hidden_layers=3)
    prev = tmp_path / "prev.json"
    prev.write_text(json.dumps({"knobs": start.to_dict()}))
    js = tmp_path / "a.json"
    assert A.main(["--mesh", "teapot", "--steps", "10", "--batch-size", "512",
                   "--max-trials", "1", "--eval-poses", "1", "--eval-rays", "256",
                   "--no-default", "--resume", str(prev), "--json", str(js)]) == 0
    d = json.loads(js.read_text())
    assert d["trials"][0]["knobs"] == start.to_dict() and d["resumed_from"] == str(prev)
    # --max-bytes: no trial after the start is larger
    js2 = tmp_path / "b.json"
    assert A.main(["--mesh", "teapot", "--steps", "10", "--batch-size", "512",
                   "--max-trials", "3", "--eval-poses", "1", "--eval-rays", "256",
                   "--no-default", "--resume", str(prev), "--json", str(js2),
                   "--max-bytes", str(d["trials"][0]["nbytes"])]) == 0
    d2 = json.loads(js2.read_text())
    assert all(t["nbytes"] <= d["trials"][0]["nbytes"] for t in d2["trials"])
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    with pytest.raises(SystemExit, match="not an autosize result"):
        A.main(["--mesh", "teapot", "--resume", str(bad)])
