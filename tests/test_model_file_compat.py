"""A model file written by an older tree still loads and answers the same.

tests/data/model_v1_small.nif was saved by commit db0c122 (the flat-module layout, format
version 1) with tests/data/make_model_v1.py; model_v1_small.npz holds that commit's answers
on 2000 fixed rays at two poses.  This test loads the file with today's code and compares."""
from pathlib import Path

import numpy as np
import pytest

import nif_cl

DATA = Path(__file__).resolve().parent / "data"


@pytest.fixture(scope="module")
def stored():
    return Model_and_answers()


def Model_and_answers():
    model = nif_cl.Model.load(DATA / "model_v1_small.nif")
    ref = np.load(DATA / "model_v1_small.npz")
    return model, ref


def test_header_and_parameters(stored):
    model, _ = stored
    assert model.config.resolution == 8 and model.config.preset == "proposed"
    assert model.config.field.encoding.log2_hashmap_size == 10
    assert type(model.deformation).__name__ == "Twist"
    assert model.training["steps"] == 400
    p = model.field.get_params()
    assert p.size == model.field.layout.n_params and np.isfinite(p).all()
    # trained parameters: a silent fresh init would sit inside the init ranges
    assert np.abs(p).max() > 1e-2


@pytest.mark.parametrize("theta", [0.0, 0.9])
def test_same_answers(stored, theta):
    model, ref = stored
    o, d = ref["origins"], ref["directions"]
    a = model.trace(o, d, np.array([theta]))
    hit_ref = ref[f"hit@{theta}"]
    assert hit_ref.sum() > 300          # the stored answers are not all misses
    # Bit-identical on the CPU that wrote the file (AMD EPYC, AVX2, PoCL 3.0).  Another ISA
    # may round the float32 network differently (FMA contraction, vector width), which can
    # flip a decision sitting on the 0.5 threshold: allow 0.5 % of the rays to differ.
    same = a["hit"] == hit_ref
    assert same.mean() >= 0.995, f"{(~same).sum()} of {same.size} hit decisions differ"
    both = a["hit"] & hit_ref
    # float32 outputs of the same weights: rounding differences are ~1e-6; 1e-4 (units of
    # the rest cube) still fails for a wrong parameter layout or a misread header.
    np.testing.assert_allclose(a["t"][both], ref[f"t@{theta}"][both], atol=1e-4)
    np.testing.assert_allclose(a["normal"][both], ref[f"normal@{theta}"][both], atol=1e-4)
    np.testing.assert_allclose(a["albedo"][both], ref[f"albedo@{theta}"][both], atol=1e-4)
    assert (a["material"][both] == ref[f"material@{theta}"][both]).mean() >= 0.995
    occ = model.occluded(o, d, np.array([theta]))
    assert (occ == ref[f"occluded@{theta}"]).mean() >= 0.995
