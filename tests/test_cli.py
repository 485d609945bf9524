"""The ``nif-cl`` command line: train (tiny) -> info -> eval -> render, and one-line errors.

Runs ``nif_cl.cli.main(argv)`` in this process (shares the built OpenCL programs, so the
file stays fast) and the module once in a subprocess (the real entry point: exit status and
stderr as a user sees them).
"""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from nif_cl import cli
from nif_cl.evaluation import evaluate as ev

ROOT = Path(__file__).resolve().parents[1]
R = 8


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    model = d / "twist.nif"
    rc = cli.main(["train", "--mesh", "default", "--deformation", "twist", "--preset", "proposed",
                   "--steps", "20", "--resolution", str(R), "--seed", "0", "--batch-size", "1024",
                   "--no-progress", "--validate-every", "20", "--out", str(model)])
    assert rc == 0
    return d, model


def _run(argv, capsys):
    rc = cli.main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_train_writes_model(trained, capsys):
    d, model = trained
    assert model.is_file() and model.stat().st_size > 0
    assert not [p for p in d.iterdir() if p.name.startswith(".")]  # atomic: no temp left


def test_info(trained, capsys):
    d, model = trained
    rc, out, err = _run(["info", str(model), "--mesh", "default"], capsys)
    assert rc == 0, err
    info = json.loads(out)
    assert info["file_bytes"] == model.stat().st_size
    assert info["nbytes"] > 0 and isinstance(info["nbytes_breakdown"], dict)
    ref = info["reference_nbytes"]
    assert ref["total"] == ref["mesh"] + ref["bvh"] and ref["mesh"] > 0 and ref["bvh"] > 0
    assert info["model_vs_reference"] == pytest.approx(info["nbytes"] / ref["total"])
    assert info["device"]


def test_eval_json(trained, capsys, tmp_path):
    d, model = trained
    js = tmp_path / "e" / "eval.json"
    rc, out, err = _run(["eval", str(model), "--mesh", "default", "--poses", "2", "--rays", "400",
                         "--json", str(js)], capsys)
    assert rc == 0, err
    res = json.loads(js.read_text())
    for ref in ("vs_linearized", "vs_exact"):
        assert set(ev.REQUIRED_METRICS) <= set(res[ref]), ref
        assert 0.0 <= res[ref]["hit_accuracy"] <= 1.0
    assert res["rays_per_s"] > 0 and res["device"]
    assert res["n_poses"] == 2 and res["n_rays_per_pose"] == 400
    # the printed table names both references and the speed
    assert "vs_linearized" in out and "vs_exact" in out and "rays_per_s" in out


def test_render_pose_with_reference(trained, capsys, tmp_path):
    d, model = trained
    out_dir = tmp_path / "r"
    rc, out, err = _run(["render", str(model), "--pose", "1.2", "--out", str(out_dir),
                         "--width", "24", "--height", "16", "--mesh", "default"], capsys)
    assert rc == 0, err
    names = {p.name for p in out_dir.iterdir()}
    for n in ("render_pred.exr", "render_ref.exr", "render_pred_normal.png",
              "render_ref_depth.png", "render_err_distance.png", "render_err_normal.png",
              "render_err_albedo.png", "render_err_hit.png"):
        assert n in names, (n, sorted(names))
    from nif_cl.evaluation import images

    ch = images.read_exr(out_dir / "render_ref.exr")
    assert ch["hit"].shape[:2] == (16, 24)
    assert ch["hit"].max() == 1.0  # the camera frames the object: some pixels hit
    assert "the hole pass filled" in out
    # --hole-threshold none: no pass, each pixel its ray's plain answer
    rc, out, err = _run(["render", str(model), "--pose", "1.2", "--out", str(tmp_path / "n"),
                         "--width", "24", "--height", "16", "--hole-threshold", "none"], capsys)
    assert rc == 0, err
    assert "hole pass" not in out


def test_render_animation(trained, capsys, tmp_path):
    d, model = trained
    out_dir = tmp_path / "a"
    rc, out, err = _run(["render", str(model), "--keyframes=-1.0;1.0", "--frames", "3",
                         "--out", str(out_dir), "--width", "16", "--height", "16"], capsys)
    assert rc == 0, err
    names = {p.name for p in out_dir.iterdir()}
    assert {"frame_0000.exr", "frame_0001.exr", "frame_0002.exr", "frame.gif"} <= names


def _error_cases(tmp_path, model):
    corrupt = tmp_path / "corrupt.nif"
    corrupt.write_bytes(b"this is not a model file\n" * 10)
    trunc = tmp_path / "trunc.nif"
    trunc.write_bytes(model.read_bytes()[: model.stat().st_size // 2])
    flipped = tmp_path / "flipped.nif"
    b = bytearray(model.read_bytes())
    b[-10] ^= 0xFF
    flipped.write_bytes(bytes(b))
    return {
        "missing model": (["info", str(tmp_path / "nope.nif")], "does not exist"),
        "model is a dir": (["info", str(tmp_path)], "not a file"),
        "corrupt model": (["info", str(corrupt)], None),
        "truncated model": (["eval", str(trunc), "--mesh", "default"], None),
        "flipped byte": (["info", str(flipped)], None),
        "unknown scene": (["train", "--mesh", "no_such_scene", "--out", str(tmp_path / "m.nif")],
                          "no_such_scene"),
        "unknown deformation": (["train", "--deformation", "wobble",
                                 "--out", str(tmp_path / "m.nif")], "wobble"),
        "unknown preset": (["train", "--preset", "best", "--out", str(tmp_path / "m.nif")],
                           "best"),
        "bad pose length": (["render", str(model), "--pose", "1,2", "--out",
                             str(tmp_path / "r")], "takes 1"),
        "pose not numbers": (["render", str(model), "--pose", "a", "--out",
                              str(tmp_path / "r")], "numbers"),
        "bad keyframe": (["render", str(model), "--keyframes", "1;2,3", "--out",
                          str(tmp_path / "r")], "keyframes pose 1"),
        "bad hole threshold": (["render", str(model), "--hole-threshold", "1.5", "--out",
                                str(tmp_path / "r")], "(0, 1) or 'none'"),
        "hole threshold not a number": (["render", str(model), "--hole-threshold", "x",
                                         "--out", str(tmp_path / "r")], "neither a number"),
        "bad hole depth threshold": (["render", str(model), "--hole-depth-threshold", "0",
                                      "--out", str(tmp_path / "r")],
                                     "--hole-depth-threshold must be in (0, 1)"),
        "wrong mesh": (["eval", str(model), "--mesh", "teapot", "--poses", "1", "--rays", "10"],
                       "not the mesh this model was built from"),
        "no mesh for eval": (["eval", str(model), "--poses", "1", "--rays", "10"], None),
        "bad device index": (["--device", "99:0", "device"], "no OpenCL device 99:0"),
        "bad device name": (["device", "--device", "no-such-gpu"], "matches no OpenCL device"),
    }


def test_user_errors_are_one_line_exit_2(trained, capsys, tmp_path):
    d, model = trained
    for name, (argv, needle) in _error_cases(tmp_path, model).items():
        rc, out, err = _run(argv, capsys)
        assert rc == 2, (name, rc, err)
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("nif-cl: error: "), (name, err)
        assert "Traceback" not in err, name
        if needle is not None:
            assert needle in lines[0], (name, lines[0])


def test_corrupt_model_message_is_clear(trained, capsys, tmp_path):
    d, model = trained
    cases = _error_cases(tmp_path, model)
    for name in ("corrupt model", "truncated model", "flipped byte"):
        rc, out, err = _run(cases[name][0], capsys)
        assert rc == 2
        # the model loader's message, not a bare exception name
        assert len(err.strip()) > len("nif-cl: error: ") + 15, (name, err)


def test_device_selection(capsys):
    from nif_cl import runtime

    name = runtime.device_info().device
    rc, out, err = _run(["--device", "0:0", "device"], capsys)
    assert rc == 0, err
    first = json.loads(out)
    rc, out, err = _run(["device", "--device", name[:12]], capsys)
    assert rc == 0, err
    assert json.loads(out)["device"] == name
    assert first["device"]


def test_subprocess_entry_point_errors(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "nif_cl.cli", "render",
                           str(tmp_path / "missing.nif"), "--out", str(tmp_path / "o")],
                          capture_output=True, text=True, env=_env(), timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().count("\n") == 0 and "Traceback" not in proc.stderr
    assert "missing.nif" in proc.stderr and proc.stderr.startswith("nif-cl: error: ")


def _env(**extra):
    env = dict(os.environ)
    rest = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + rest)
    env.setdefault("NIF_CL_KERNEL_DIR", str(ROOT / "cl"))
    env.update(extra)
    return env


def test_pyopencl_ctx_is_honoured():
    ok = subprocess.run([sys.executable, "-m", "nif_cl.cli", "device"], capture_output=True,
                        text=True, env=_env(PYOPENCL_CTX="0:0"), timeout=120)
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["device"]
    bad = subprocess.run([sys.executable, "-m", "nif_cl.cli", "device"], capture_output=True,
                         text=True, env=_env(PYOPENCL_CTX="57:0"), timeout=120)
    assert bad.returncode == 2, bad.stderr
    assert bad.stderr.startswith("nif-cl: error: PYOPENCL_CTX='57:0'")
    assert bad.stderr.strip().count("\n") == 0 and "Traceback" not in bad.stderr


def test_train_preset_version_2_has_midpoints(tmp_path):
    """``--preset-version 2``: the trained model's field encodes segment midpoints; the
    default (version 1) does not (the `trained` fixture's file)."""
    from nif_cl.model.model import Model

    out = tmp_path / "v2.nif"
    rc = cli.main(["train", "--mesh", "default", "--deformation", "twist", "--preset", "proposed",
                   "--preset-version", "2", "--steps", "3", "--resolution", str(R),
                   "--batch-size", "256", "--no-progress", "--validate-every", "0",
                   "--out", str(out)])
    assert rc == 0
    assert Model.load(out).field.config.midpoints


def test_cli_preset_versions_are_the_presets():
    from nif_cl.model.config import PRESET_VERSIONS

    assert cli.CLI_PRESET_VERSIONS == PRESET_VERSIONS


def test_default_preset_version_has_no_midpoints(trained):
    from nif_cl.model.model import Model

    assert not Model.load(trained[1]).field.config.midpoints
