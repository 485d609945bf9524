"""Regenerates tests/data/model_v1_small.nif and its expected answers (model_v1_small.npz).

The committed files were written by commit db0c122 (before the subpackage layout) so that
tests/test_model_file_compat.py proves a model file saved by an older tree still loads and
answers the same.  Re-running this script overwrites them with the current code's output,
which defeats that purpose: only do it when the file format version changes.

    PYTHONPATH=. python tests/data/make_model_v1.py
"""
from pathlib import Path

import numpy as np

import nif_cl
from nif_cl import data
from nif_cl.geometry import deform

HERE = Path(__file__).resolve().parent


def rays(n, seed=8):
    """Rays from a sphere of radius 1.6 around the cube centre aimed at jittered points
    inside the object's box: deterministic, no model needed."""
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    o = 0.5 + 1.6 * u
    target = 0.5 + rng.uniform(-0.3, 0.3, size=(n, 3))
    d = target - o
    return o, d / np.linalg.norm(d, axis=1, keepdims=True)


def main():
    mesh = data.load("default")
    cfg = nif_cl.preset("proposed", resolution=8)
    cfg = cfg.__class__.from_dict({**cfg.to_dict(), "field": {
        **cfg.field.to_dict(),
        "encoding": {**cfg.field.encoding.to_dict(), "log2_hashmap_size": 10,
                     "base_resolution": 16}}})
    model = nif_cl.Model(mesh, deform.Twist(), cfg, seed=5)
    nif_cl.train(model, nif_cl.TrainConfig(steps=400, batch_size=2048, validate_every=0,
                                           progress=False))
    model.save(HERE / "model_v1_small.nif")
    o, d = rays(2000)
    out = {}
    for theta in (0.0, 0.9):
        a = model.trace(o, d, np.array([theta]))
        for k, v in a.items():
            out[f"{k}@{theta}"] = v
        out[f"occluded@{theta}"] = model.occluded(o, d, np.array([theta]))
    np.savez_compressed(HERE / "model_v1_small.npz", origins=o, directions=d, **out)
    print({k: (v.dtype, v.shape) for k, v in out.items()})


if __name__ == "__main__":
    main()
