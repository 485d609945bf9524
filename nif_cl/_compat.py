"""The flat module paths of nif_cl before the subpackage layout (``nif_cl.mesh``,
``nif_cl.trace``, ``nif_cl.train``, …) keep importing: a meta-path finder maps each old name
to its module in the new tree, with a DeprecationWarning that names the new path.  The old
name is the same module object as the new one (not a copy), so ``isinstance`` checks,
monkeypatching behave as before.  Running an old path as a script
(``python -m nif_cl.autosize``) is not supported: use the new path
(``python -m nif_cl.training.autosize``).

``nif_cl.train`` and ``nif_cl.voxelize`` are both old module paths and public functions.
The import system binds a newly imported ``nif_cl.<name>`` to the module; the package's
module type ignores that binding for these names (:data:`FUNCTIONS`), so they stay the
functions.  (The trainer module is also callable, forwarding to
:func:`~nif_cl.training.trainer.train`, as ``nif_cl.autosize`` always was.)
"""
import importlib
import importlib.abc
import importlib.util
import sys
import types
import warnings

#: old module (under nif_cl) -> its module now
MOVED = {
    "mesh": "geometry.mesh", "voxelize": "geometry.voxelize", "grid": "geometry.grid",
    "deform": "geometry.deform",
    "bvh": "rt.bvh", "traverse": "rt.traverse", "trace": "rt.trace",
    "ground_truth": "rt.ground_truth", "windows": "rt.windows",
    "params": "nn.params", "encoding": "nn.encoding", "network": "nn.network",
    "loss": "nn.loss", "optim": "nn.optim", "field": "nn.field",
    "query": "model.query",
    "dataset": "training.dataset", "train": "training.trainer",
    "autosize": "training.autosize",
    "evaluate": "evaluation.evaluate", "metrics": "evaluation.metrics",
    "render": "evaluation.render", "camera": "evaluation.camera",
    "images": "evaluation.images",
}


class _AliasLoader(importlib.abc.Loader):
    def __init__(self, target):
        self.target = target

    def create_module(self, spec):
        warnings.warn(f"{spec.name} moved to {self.target}; import it from there "
                      f"(the old path will be removed in a later version)",
                      DeprecationWarning, stacklevel=2)
        module = importlib.import_module(self.target)
        self._spec = module.__spec__
        return module

    def exec_module(self, module):
        # the target module is already executed; the import system has just set its
        # __spec__ to the alias's spec: put its own back
        module.__spec__ = self._spec


class _AliasFinder(importlib.abc.MetaPathFinder):
    def __init__(self, package):
        self.package = package
        self.names = {f"{package}.{old}": f"{package}.{new}" for old, new in MOVED.items()}

    def find_spec(self, fullname, path=None, target=None):
        new = self.names.get(fullname)
        if new is None:
            return None
        return importlib.util.spec_from_loader(fullname, _AliasLoader(new))


#: top-level public functions that share their name with an old module path
FUNCTIONS = ("train", "voxelize")


class _Package(types.ModuleType):
    def __setattr__(self, name, value):
        if name in FUNCTIONS and isinstance(value, types.ModuleType) and callable(
                self.__dict__.get(name)) and not isinstance(self.__dict__.get(name),
                                                            types.ModuleType):
            return  # the import system binding an old module path over the function
        super().__setattr__(name, value)


def install(package):
    sys.modules[package].__class__ = _Package
    if not any(isinstance(f, _AliasFinder) for f in sys.meta_path):
        sys.meta_path.append(_AliasFinder(package))
