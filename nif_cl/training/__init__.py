"""Training: the ray/pose sample generator (``dataset``), the training loop
(``trainer``: :func:`train`) and the model-size search (``autosize``)."""
from .dataset import DatasetConfig, SampleGenerator
from .trainer import TrainConfig, TrainingDivergedError, TrainReport, train

__all__ = ["autosize", "AutosizeResult", "DatasetConfig", "SampleGenerator", "TrainConfig",
           "TrainingDivergedError", "TrainReport", "train"]


def __getattr__(name):
    # autosize is imported on first use, so ``python -m nif_cl.training.autosize`` runs a
    # module that its package has not imported already
    if name in ("autosize", "AutosizeResult"):
        import importlib
        autosize = importlib.import_module(f"{__name__}.autosize")
        return autosize if name == "autosize" else autosize.AutosizeResult
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
