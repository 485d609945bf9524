"""The config base (nif_cl.config.Config) and the eight config classes built on it: dict and
JSON round trips, unknown keys, the "otype" tag, nested configs, and that the dicts of a
committed model file (written before the base existed) come back exactly."""
from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from nif_cl.config import TAG, Config
from nif_cl.model.model import PRESETS, ModelConfig, preset
from nif_cl.nn.encoding import EncodingConfig
from nif_cl.nn.field import FieldConfig
from nif_cl.nn.loss import (N_HEAD_COLUMNS, OUTPUT_COLUMNS, TASKS, LossConfig, n_output_columns,
                            output_columns)
from nif_cl.nn.network import NetworkConfig
from nif_cl.nn.optim import OptimizerConfig
from nif_cl.training.dataset import DatasetConfig
from nif_cl.training.trainer import TrainConfig

DATA = Path(__file__).resolve().parent / "data"

CLASSES = (EncodingConfig, NetworkConfig, LossConfig, OptimizerConfig, FieldConfig,
           ModelConfig, DatasetConfig, TrainConfig)
#: the tag each class writes (None: none), as the hand-written methods did before the base
TAGS = {EncodingConfig: "PEHashGrid", OptimizerConfig: "Adam", FieldConfig: "NeuralField"}

# non-default instances, nested ones with non-default parts
NON_DEFAULT = [
    EncodingConfig(n_frequencies=0, freq_scale=1.0, n_levels=3, base_resolution=8,
                   log2_hashmap_size=12, grad_mode="atomic"),
    NetworkConfig.baseline(n_in=7, width=32, hidden_layers=2, n_materials=3, bias=True),
    LossConfig(weighting="fixed", distance_loss="mse", fixed_weights=(1, 2, 3, 4, 5),
               init_log_vars=0.5),
    OptimizerConfig(learning_rate=3e-3, weight_decay=1e-4, weight_decay_groups=["a", "b"],
                    schedule="cosine", warmup_steps=10, total_steps=100),
    FieldConfig(encoding=EncodingConfig(n_levels=3, log2_hashmap_size=12),
                loss=LossConfig.baseline(), optimizer=OptimizerConfig(schedule="exponential"),
                n_points=1, n_flags=0,
                network=NetworkConfig.baseline(n_in=63, n_materials=4, bias=True)),
    DatasetConfig(outside_fraction=0.5, secondary_fraction=0.5, interior_fraction=0.0,
                  rays_per_chunk=1024, refresh_every=0),
    TrainConfig(steps=7, batch_size=64, checkpoint="/tmp/x.nif", learning_rate=0.05,
                loss_limit=None, dataset=DatasetConfig(poses_per_chunk=3, max_segments=8)),
] + [preset(p, resolution=12, segments_per_query=2, max_segments=16) for p in PRESETS]


def _ids(cs):
    return [type(c).__name__ if not isinstance(c, type) else c.__name__ for c in cs]


# --------------------------------------------------------------------------- round trips

@pytest.mark.parametrize("cls", CLASSES, ids=_ids(CLASSES))
def test_default_round_trip(cls):
    c = cls()
    d = c.to_dict()
    assert cls.from_dict(d) == c
    s = c.to_json()
    assert json.loads(s) == d                         # to_dict is already JSON types
    assert s == json.dumps(d, sort_keys=True)
    assert cls.from_json(s) == c
    assert cls.from_json(s.encode("utf-8")) == c      # bytes
    assert cls.from_json(d) == c                      # the dict itself
    assert cls.from_dict({}) == c                     # missing fields take their defaults


@pytest.mark.parametrize("c", NON_DEFAULT, ids=_ids(NON_DEFAULT))
def test_non_default_round_trip(c):
    cls = type(c)
    assert cls.from_dict(c.to_dict()) == c
    assert cls.from_json(c.to_json()) == c
    assert c.to_dict() != cls().to_dict()


@pytest.mark.parametrize("cls", CLASSES, ids=_ids(CLASSES))
def test_tag(cls):
    d = cls().to_dict()
    tag = TAGS.get(cls)
    assert cls.TYPE == tag
    if tag is None:
        assert TAG not in d
        with pytest.raises(ValueError, match=f"not a {cls.__name__} dict.*'PEHashGrid'"):
            cls.from_dict({**d, TAG: "PEHashGrid"})
    else:
        assert d[TAG] == tag
        # dicts without the tag (older files, hand-written dicts) still load
        untagged = {k: v for k, v in d.items() if k != TAG}
        assert cls.from_dict(untagged) == cls()
        with pytest.raises(ValueError, match=f"not an? {tag} config.*'Bogus'"):
            cls.from_dict({**d, TAG: "Bogus"})


@pytest.mark.parametrize("cls", CLASSES, ids=_ids(CLASSES))
def test_unknown_key_names_class_key_and_known_fields(cls):
    with pytest.raises(ValueError) as e:
        cls.from_dict({**cls().to_dict(), "bogus_key": 1, "zz_other": 2})
    msg = str(e.value)
    assert f"unknown {cls.__name__} field(s) ['bogus_key', 'zz_other']" in msg
    assert f"unknown {cls.__name__} keys" in msg     # the older wording, still matched
    known = sorted(f for f in cls.__dataclass_fields__)
    assert f"known: {known}" in msg


@pytest.mark.parametrize("cls", CLASSES, ids=_ids(CLASSES))
def test_not_a_dict(cls):
    with pytest.raises(ValueError, match=f"{cls.__name__}.from_dict needs a dict, got list"):
        cls.from_dict([1, 2])
    with pytest.raises(ValueError, match="needs a dict"):
        cls.from_json("[1, 2]")


def test_validation_still_runs_on_load():
    with pytest.raises(ValueError, match="n_levels"):
        EncodingConfig.from_dict({"n_levels": 0})
    with pytest.raises(ValueError, match="width must be one of"):
        NetworkConfig.from_json('{"width": 48}')
    with pytest.raises(ValueError, match="sum to 1"):
        DatasetConfig.from_dict({"outside_fraction": 0.5})
    with pytest.raises(ValueError, match="ModelConfig.field must be a FieldConfig"):
        ModelConfig.from_dict({"field": [1]})


# --------------------------------------------------------------------------- nested configs

def test_nested_configs_survive():
    fc = NON_DEFAULT[4]
    mc = ModelConfig(resolution=16, segments_per_query=3, field=fc, preset=None)
    d = json.loads(mc.to_json())
    assert d["field"][TAG] == "NeuralField" and d["field"]["network"]["bias"] is True
    assert d["field"]["encoding"][TAG] == "PEHashGrid"
    assert d["field"]["optimizer"][TAG] == "Adam"
    assert d["field"]["loss"]["fixed_weights"] == [1.0] * 5            # tuple -> list
    back = ModelConfig.from_dict(d)
    assert back == mc
    assert isinstance(back.field.network, NetworkConfig)
    assert back.field.loss.fixed_weights == (1.0,) * 5                 # list -> tuple
    assert back.field.optimizer.weight_decay_groups == ("mlp_weights",)
    # a derived (None) network stays None
    assert ModelConfig.from_dict(ModelConfig().to_dict()).field.network is None
    # TrainConfig's dataset, and a path checkpoint written as its string
    tc = TrainConfig(checkpoint=Path("/tmp/ck.nif"), dataset=DatasetConfig(refresh_every=3))
    td = tc.to_dict()
    assert td["checkpoint"] == "/tmp/ck.nif" and td["dataset"]["refresh_every"] == 3
    back = TrainConfig.from_dict(td)
    assert back.dataset == tc.dataset and back.checkpoint == "/tmp/ck.nif"
    # config instances in a dict pass through
    assert FieldConfig.from_dict({"loss": LossConfig.baseline()}).loss == LossConfig.baseline()


def test_nested_without_tags_and_with_a_wrong_tag():
    d = FieldConfig().to_dict()
    for k in ("encoding", "optimizer"):
        d[k] = {kk: v for kk, v in d[k].items() if kk != TAG}
    d.pop(TAG)
    assert FieldConfig.from_dict(d) == FieldConfig()
    bad = FieldConfig().to_dict()
    bad["optimizer"] = {**bad["optimizer"], TAG: "SGD"}
    with pytest.raises(ValueError, match="not an Adam config.*'SGD'"):
        FieldConfig.from_dict(bad)
    bad = ModelConfig().to_dict()
    bad["field"]["encoding"]["bogus"] = 1
    with pytest.raises(ValueError, match=r"unknown EncodingConfig field\(s\) \['bogus'\]"):
        ModelConfig.from_dict(bad)


def test_committed_model_file_dicts_come_back_exactly():
    """The configs of tests/data/model_v1_small.nif (written before the base): from_dict
    accepts them and to_dict writes them again key for key, so files keep their bytes.
    (ModelConfig.hit_threshold came later: the old file has no such key, and it loads with
    the default 0.5, the threshold that file was made with; likewise FieldConfig.midpoints,
    False.)"""
    raw = (DATA / "model_v1_small.nif").read_bytes()
    _, _, n = struct.unpack("<8sIQ", raw[:20])
    hdr = json.loads(raw[20:20 + n])
    assert "hit_threshold" not in hdr["config"]
    # FieldConfig.midpoints came later too: the old file loads with False (2 points a window)
    assert "midpoints" not in hdr["field_config"] and "midpoints" not in hdr["config"]["field"]
    assert "parity_rule" not in hdr["config"]         # came later: loads with False
    assert "albedo_field" not in hdr["config"]        # came later: loads with None
    # LossConfig.task_priorities / loss_floors came later as well: the old file loads with
    # the paper's loss (priorities 1, no floors)
    assert "task_priorities" not in hdr["field_config"]["loss"]
    later_loss = {"task_priorities": [1.0] * 5, "loss_floors": [0.0] * 5}
    # FieldConfig.prior_resolution came later as well: the old file loads with no prior
    assert "prior_resolution" not in hdr["field_config"]
    # EncodingConfig.table_dtype came later as well: the old file loads with float32 tables
    assert "table_dtype" not in hdr["field_config"]["encoding"]
    later_enc = {"table_dtype": "float32"}
    assert ModelConfig.from_dict(hdr["config"]).to_dict() == {
        **hdr["config"], "hit_threshold": 0.5, "parity_rule": False, "albedo_field": None,
        "field": {**hdr["config"]["field"], "midpoints": False, "prior_resolution": 0,
                  "loss": {**hdr["config"]["field"]["loss"], **later_loss},
                  "encoding": {**hdr["config"]["field"]["encoding"], **later_enc}}}
    assert FieldConfig.from_dict(hdr["field_config"]).to_dict() == {
        **hdr["field_config"], "midpoints": False, "prior_resolution": 0,
        "loss": {**hdr["field_config"]["loss"], **later_loss},
        "encoding": {**hdr["field_config"]["encoding"], **later_enc}}
    tc = hdr["training"]["train_config"]
    # DatasetConfig.grazing_* / inside_* came later too: defaults filled in
    later = {"grazing_fraction": 0.0, "grazing_max_deg": 10.0, "inside_fraction": 0.0,
             "inside_depth_voxels": 2.0}
    assert not set(later) & set(tc["dataset"])
    # TrainConfig.lr_schedule, hard_* and ema_decay came later as well
    later_tc = {"lr_schedule": None, "hard_fraction": 0.0, "hard_quantile": 0.05,
                "hard_buffer": 65536, "ema_decay": None}
    assert not set(later_tc) & set(tc)
    assert TrainConfig.from_dict(tc).to_dict() == {**tc, **later_tc,
                                                   "dataset": {**tc["dataset"], **later}}
    mc = ModelConfig.from_json(json.dumps(hdr["config"]))
    assert mc.field.encoding.log2_hashmap_size == 10 and mc.preset == "proposed"


def test_numpy_scalars_become_json_numbers():
    c = TrainConfig(batch_size=np.int64(64), learning_rate=np.float32(0.5))
    assert json.loads(c.to_json())["batch_size"] == 64


# --------------------------------------------------------------------------- a new config

@dataclass(frozen=True)
class _Inner(Config):
    TYPE = "Inner"
    a: int = 1
    xs: tuple = (1, 2)


@dataclass(frozen=True)
class _Outer(Config):
    inner: _Inner | None = None
    other: _Inner = _Inner(a=5)
    name: str = "x"


def test_a_new_class_needs_nothing_but_the_base():
    o = _Outer(inner=_Inner(a=2, xs=(3, 4)))
    d = o.to_dict()
    assert d == {"inner": {TAG: "Inner", "a": 2, "xs": [3, 4]},
                 "other": {TAG: "Inner", "a": 5, "xs": [1, 2]}, "name": "x"}
    assert _Outer.from_dict(d) == o
    assert _Outer.from_json(o.to_json()) == o
    assert _Outer.from_dict({"inner": None}) == _Outer()
    with pytest.raises(ValueError, match=r"unknown _Inner field\(s\) \['b'\]"):
        _Outer.from_dict({"inner": {"b": 1}})


# --------------------------------------------------------------------------- output columns

@pytest.mark.parametrize("m", [1, 4, 17])
def test_output_column_table_covers_the_row_once(m):
    cols = output_columns(m)
    assert tuple(cols) == TASKS == tuple(OUTPUT_COLUMNS)
    n = n_output_columns(m)
    assert n == NetworkConfig(n_materials=m).n_out == N_HEAD_COLUMNS + m == 8 + m
    seen = np.zeros(n, int)
    for name, c in cols.items():
        seen[np.arange(n)[c]] += 1
    assert (seen == 1).all()
    assert np.arange(n)[cols["material"]].size == m
    z = np.arange(2 * n).reshape(2, n)
    assert z[:, OUTPUT_COLUMNS["distance"]].shape == (2,)              # one-column heads: (N,)
    assert z[:, OUTPUT_COLUMNS["normal"]].shape == (2, 3)
    np.testing.assert_array_equal(z[:, OUTPUT_COLUMNS["material"]], z[:, cols["material"]])
