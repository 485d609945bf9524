"""The package layout: subpackages with docstrings and explicit re-exports, the public
top-level API, and the old flat module paths still importing (with a DeprecationWarning)
as the same module objects."""
import importlib
import subprocess
import sys
import types
import warnings

import pytest

import nif_cl
from nif_cl import _compat

SUBPACKAGES = ("geometry", "rt", "nn", "model", "training", "evaluation")


@pytest.mark.parametrize("name", SUBPACKAGES)
def test_subpackage_docstring_and_exports(name):
    pkg = importlib.import_module(f"nif_cl.{name}")
    assert pkg.__doc__ and len(pkg.__doc__) > 60, name
    assert pkg.__all__
    for n in pkg.__all__:
        assert hasattr(pkg, n), f"nif_cl.{name}.{n}"


def test_top_level_api():
    for n in ("Model", "ModelConfig", "preset", "PRESETS", "Mesh", "load_mesh", "VoxelGrid",
              "DeformedGrid", "Twist", "Bend", "LinearBlendSkinning", "Compose", "Bvh",
              "TriangleTracer", "TrainConfig", "Camera", "QueryEngine", "NeuralField",
              "FieldConfig", "EncodingConfig", "NetworkConfig", "compare", "info"):
        assert hasattr(nif_cl, n), n
    assert isinstance(nif_cl.train, types.FunctionType)
    assert isinstance(nif_cl.voxelize, types.FunctionType)
    assert callable(nif_cl.autosize) and isinstance(nif_cl.autosize, types.ModuleType)
    assert nif_cl.deform is importlib.import_module("nif_cl.geometry.deform")


def test_modules_named_like_functions_stay_modules():
    assert isinstance(nif_cl.geometry.voxelize, types.ModuleType)
    from nif_cl.evaluation import evaluate, render
    assert isinstance(evaluate, types.ModuleType) and isinstance(render, types.ModuleType)


@pytest.mark.parametrize("old,new", sorted(_compat.MOVED.items()))
def test_old_module_paths(old, new):
    target = importlib.import_module(f"nif_cl.{new}")
    sys.modules.pop(f"nif_cl.{old}", None)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        mod = importlib.import_module(f"nif_cl.{old}")
    assert mod is target
    assert any(issubclass(x.category, DeprecationWarning) and f"nif_cl.{new}" in str(x.message)
               for x in w), [str(x.message) for x in w]
    # the real module keeps its own spec (relative imports, reload, pickling)
    assert target.__spec__.name == f"nif_cl.{new}"
    # importing an old path never rebinds the public functions of the same name
    assert isinstance(nif_cl.train, types.FunctionType)
    assert isinstance(nif_cl.voxelize, types.FunctionType)


def test_old_from_imports_in_a_fresh_interpreter():
    code = ("import warnings; warnings.simplefilter('error', DeprecationWarning)\n"
            "import nif_cl\n"
            "from nif_cl.geometry.mesh import load_mesh\n"
            "from nif_cl.training.trainer import TrainConfig\n"
            "warnings.simplefilter('ignore', DeprecationWarning)\n"
            "from nif_cl.train import TrainConfig as T2\n"
            "from nif_cl.trace import TriangleTracer\n"
            "from nif_cl import deform\n"
            "assert T2 is TrainConfig and callable(nif_cl.train)\n"
            "import types; assert isinstance(nif_cl.train, types.FunctionType)\n"
            "print('ok')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr
