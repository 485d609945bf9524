"""The model's configuration (:class:`ModelConfig`) and its presets (:func:`preset`,
:data:`PRESETS`, docs/design.md §15 "Variants"); the model itself is :mod:`nif_cl.model.model`.

Presets (:func:`preset`), every difference a field of :class:`ModelConfig` /
:class:`~nif_cl.nn.field.FieldConfig`:

* ``"proposed"``: pose distribution, PE∘grid (``F = 3``), ReLU distance head + log-MSE,
  uncertainty weighting, ``distance_space = normal_space = "rest"``.
* ``"deformed-baseline"``: pose distribution, grid-only encoding (``F = 0``), LSNIF's loss
  (:meth:`LossConfig.baseline`: fixed equal weights) and sigmoid distance head
  (``max_distance``, :meth:`NetworkConfig.baseline`), ``distance_space = "deformed"``.
  ``normal_space`` stays ``"rest"``: docs/design.md lists only the encoding, the loss and the
  distance head/space as the baseline's differences (the rest-space supervision is the
  deformation-aware pipeline both share).
* ``"lsnif-static"``: the deformed baseline trained on ONE pose (``static_pose = True``: the
  family's identity pose, else its default pose).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field as dc_field

import numpy as np

from ..config import Config
from ..nn.encoding import EncodingConfig
from ..nn.field import FieldConfig
from ..nn.loss import LossConfig
from ..nn.network import NetworkConfig
from ..rt.windows import DISTANCE_SPACES, NORMAL_SPACES

__all__ = ["ALBEDO_FIELD_LOSS", "ALBEDO_FLOOR_V3", "ALBEDO_PRIORITY_V3", "DEFAULT_ALBEDO_FIELD",
           "PRESETS", "PRESET_VERSIONS", "ModelConfig", "half_tables", "preset",
           "versioned_field"]

PRESETS = ("lsnif-static", "deformed-baseline", "proposed")


def _is_int(v):
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


#: the loss of an albedo field (:attr:`ModelConfig.albedo_field`): the albedo L1 alone, on
#: the hit samples (fixed weights; the other heads get no gradient and are never read)
ALBEDO_FIELD_LOSS = LossConfig(weighting="fixed", fixed_weights=(0.0, 0.0, 0.0, 1.0, 0.0))

#: the albedo field of preset version 4: grid-only encoding of the window's points, three
#: levels 64 / 128 / 256 of 2 features in 2^15-entry tables (786 KB), two hidden layers of
#: 64 (24 KB).  On the default scene (twist, 2000 x 8192) 2^14-entry tables gave 24.0 dB
#: albedo PSNR, 2^15 25.3 dB; one hidden layer of 32 with 2^14 tables 23.3 dB.
DEFAULT_ALBEDO_FIELD = FieldConfig(
    encoding=EncodingConfig(n_frequencies=0, n_levels=3, base_resolution=64,
                            n_features_per_level=2, log2_hashmap_size=15),
    width=64, hidden_layers=2, loss=ALBEDO_FIELD_LOSS)


@dataclass(frozen=True)
class ModelConfig(Config):
    """Model configuration.

    resolution:          voxel resolution ``R`` (default 32).
    segments_per_query:  ``K`` segments per window (default 1).
    distance_space:      ``"rest"`` (regress ``D_rest``) or ``"deformed"`` (the paper's ``D``).
    normal_space:        ``"rest"`` (predict ``n_rest``, then ``J^{-T}``) or ``"deformed"``.
    field:               :class:`~nif_cl.nn.field.FieldConfig`; its ``n_points``, ``n_flags`` and
                         ``n_materials`` (and a given network's ``n_in``/``n_materials``) are
                         set from ``K`` and the mesh by :meth:`resolved_field`.
    static_pose:         train on one pose only (``lsnif-static``).
    preset:              the preset's name, or None.
    max_segments:        segment slots per ray of the model's :class:`Traverser`
                         (``traverser()``, rounded up to a multiple of ``K``; default 32);
                         the query engine walks rays window by window and needs no slots.
    hit_threshold:       a window decides its ray when the network's ``p(hit)`` exceeds this
                         (default 0.5; compared in float32), in :meth:`Model.intersect`,
                         ``occluded`` and everything built on them.  Model files without it
                         (written before it existed) load with 0.5.
    parity_rule:         the run-parity hit rule (:mod:`nif_cl.rt.parity`; K = 1 only): a
                         ray that passes from an exterior empty rest cell into an interior one
                         (or back) through occupied voxels is decided in them by their best
                         window even below the threshold (default False; files without it
                         load with False).
    albedo_field:        None (default): the albedo comes from the field's albedo head.  A
                         :class:`~nif_cl.nn.field.FieldConfig`: a second, separate field
                         answers the albedo from the same window inputs as the field, so the
                         texture does not compete with the geometry for the main network's
                         capacity; :meth:`resolved_albedo_field` gives it the field's
                         ``n_points``, ``n_flags`` and ``midpoints``, ``n_materials = 1`` and
                         the loss :data:`ALBEDO_FIELD_LOSS`.  Trained beside the main field on
                         the pool's hit samples (:func:`nif_cl.training.trainer.train`); a
                         shaded query asks it once per hit ray, at the window that decided
                         the hit.  :data:`DEFAULT_ALBEDO_FIELD` is
                         preset version 4's.  Files without it load with None.

    Dicts and JSON: :class:`nif_cl.config.Config` (no type tag; ``field`` nests as the
    FieldConfig's dict).
    """

    resolution: int = 32
    segments_per_query: int = 1
    distance_space: str = "rest"
    normal_space: str = "rest"
    field: FieldConfig = dc_field(default_factory=FieldConfig)
    static_pose: bool = False
    preset: str | None = None
    max_segments: int = 32
    hit_threshold: float = 0.5
    parity_rule: bool = False
    albedo_field: FieldConfig | None = None

    def __post_init__(self):
        if not _is_int(self.resolution) or not 3 <= int(self.resolution) <= 1024:
            raise ValueError(f"ModelConfig.resolution must be an integer in [3, 1024], got "
                             f"{self.resolution!r}")
        if not _is_int(self.segments_per_query) or not 1 <= int(self.segments_per_query) <= 64:
            raise ValueError(f"ModelConfig.segments_per_query must be an integer in [1, 64], "
                             f"got {self.segments_per_query!r}")
        if not _is_int(self.max_segments) or not 1 <= int(self.max_segments) <= 4096:
            raise ValueError(f"ModelConfig.max_segments must be an integer in [1, 4096], got "
                             f"{self.max_segments!r}")
        object.__setattr__(self, "resolution", int(self.resolution))
        object.__setattr__(self, "segments_per_query", int(self.segments_per_query))
        object.__setattr__(self, "max_segments", int(self.max_segments))
        if self.distance_space not in DISTANCE_SPACES:
            raise ValueError(f"ModelConfig.distance_space must be one of {DISTANCE_SPACES}, "
                             f"got {self.distance_space!r}")
        if self.normal_space not in NORMAL_SPACES:
            raise ValueError(f"ModelConfig.normal_space must be one of {NORMAL_SPACES}, got "
                             f"{self.normal_space!r}")
        if not isinstance(self.field, FieldConfig):
            raise ValueError(f"ModelConfig.field must be a FieldConfig, got "
                             f"{type(self.field).__name__}")
        if not isinstance(self.static_pose, (bool, np.bool_)):
            raise ValueError(f"ModelConfig.static_pose must be a bool, got {self.static_pose!r}")
        object.__setattr__(self, "static_pose", bool(self.static_pose))
        if isinstance(self.hit_threshold, (bool, np.bool_)) or \
                not isinstance(self.hit_threshold, (int, float, np.integer, np.floating)) or \
                not 0.0 < float(self.hit_threshold) < 1.0:
            raise ValueError(f"ModelConfig.hit_threshold must be a number in (0, 1), got "
                             f"{self.hit_threshold!r}")
        object.__setattr__(self, "hit_threshold", float(self.hit_threshold))
        if not isinstance(self.parity_rule, (bool, np.bool_)):
            raise ValueError(f"ModelConfig.parity_rule must be True or False, got "
                             f"{self.parity_rule!r}")
        object.__setattr__(self, "parity_rule", bool(self.parity_rule))
        if self.parity_rule and int(self.segments_per_query) != 1:
            raise ValueError(f"ModelConfig.parity_rule needs segments_per_query = 1, got "
                             f"{self.segments_per_query}")
        if self.albedo_field is not None:
            if not isinstance(self.albedo_field, FieldConfig):
                raise ValueError(f"ModelConfig.albedo_field must be a FieldConfig or None, got "
                                 f"{type(self.albedo_field).__name__}")
            self.resolved_albedo_field()   # raises ValueError on any inconsistency
        if self.preset is not None and self.preset not in PRESETS:
            raise ValueError(f"ModelConfig.preset must be one of {PRESETS} or None, got "
                             f"{self.preset!r}")

    @property
    def K(self) -> int:
        return self.segments_per_query

    def resolved_field(self, n_materials: int = 1) -> FieldConfig:
        """The field config actually built: ``n_points = 2K``, ``n_flags = K``,
        ``n_materials`` of the mesh (a given network's ``n_in``/``n_materials`` too)."""
        K = self.K
        f = dataclasses.replace(self.field, n_points=2 * K, n_flags=K,
                                n_materials=int(n_materials), network=None)
        if self.field.network is not None:
            net = dataclasses.replace(self.field.network, n_in=f.n_in,
                                      n_materials=int(n_materials))
            f = dataclasses.replace(f, network=net)
        return f

    def resolved_albedo_field(self) -> FieldConfig | None:
        """The albedo field actually built (None without one): :attr:`albedo_field` with the
        main field's ``n_points = 2K``, ``n_flags = K`` and ``midpoints``, ``n_materials =
        1`` and the loss :data:`ALBEDO_FIELD_LOSS` (a given network's ``n_in`` /
        ``n_materials`` follow)."""
        a = self.albedo_field
        if a is None:
            return None
        K = self.K
        f = dataclasses.replace(a, n_points=2 * K, n_flags=K, n_materials=1,
                                midpoints=self.field.midpoints, loss=ALBEDO_FIELD_LOSS,
                                network=None)
        if a.network is not None:
            f = dataclasses.replace(f, network=dataclasses.replace(a.network, n_in=f.n_in,
                                                                   n_materials=1))
        return f


#: preset versions: 1 the paper's inputs (2 points a segment) and decision; 2 also each
#: segment's midpoint (``FieldConfig.midpoints``) and, with K = 1, the run-parity rule
#: (``ModelConfig.parity_rule``; docs/design.md §9, §13, §15); 3 version 2 with the albedo
#: task's priority raised to :data:`ALBEDO_PRIORITY_V3` and its loss floored at
#: :data:`ALBEDO_FLOOR_V3` (``LossConfig.task_priorities`` / ``loss_floors``, docs/design.md
#: §12; read by the uncertainty weighting only, so the baselines' fixed weights are version
#: 2's); 4 version 2 with a separate albedo field (:data:`DEFAULT_ALBEDO_FIELD`,
#: ``ModelConfig.albedo_field``; ``proposed`` only: the baselines stay the papers' one
#: network, so for them version 4 is version 2); 5 version 4 with float16 hash tables in
#: both of ``proposed``'s fields (``EncodingConfig.table_dtype``: trained in float32 exactly
#: as version 4, queried with the tables rounded to float16, half the table bytes; the
#: baselines stay version 2); 6 version 5 with the distance prior in ``proposed``'s main
#: field (``FieldConfig.prior_resolution`` = the voxel resolution: the rest mesh's clamped
#: signed distance as one more input per encoded point) and the normal task's priority
#: :data:`NORMAL_PRIORITY_V6`; the baselines stay version 2; 7 version 6 deciding a window
#: at ``p(hit) >`` :data:`HIT_THRESHOLD_V7` (``ModelConfig.hit_threshold``: query time only,
#: the training is version 6's bit for bit; ``proposed`` only)
PRESET_VERSIONS = (1, 2, 3, 4, 5, 6, 7)

#: the hit threshold of preset version 7: the threshold of best hit accuracy against the
#: linearized ground truth on validation poses (bench/threshold_sweep.py --seed 1 --against
#: linearized: 0.3 on all four version-6 models measured, bunny / dragon / teapot / default
#: scene), and against the exact mesh on the held-out poses it lowers false misses by a
#: third at equal or better hit accuracy (README "Accuracy work")
HIT_THRESHOLD_V7 = 0.3

#: the normal task's priority of preset version 6 (``LossConfig.task_priorities``;
#: bench/table_deformed.py recipe v9 against v8, which is version 6 without it)
NORMAL_PRIORITY_V6 = 2.0
#: the albedo priority of preset version 3 (bench/ablation_accuracy.py rows ``alb2``..``alb4``)
ALBEDO_PRIORITY_V3 = 4.0
#: the albedo loss floor of preset version 3 (``LossConfig.loss_floors``: an L1 of 0.01, ~40
#: dB; keeps a one-colour mesh's albedo weight bounded)
ALBEDO_FLOOR_V3 = 0.01


def _check_version(version):
    if isinstance(version, bool) or version not in PRESET_VERSIONS:
        raise ValueError(f"unknown preset version {version!r}; versions: "
                         f"{', '.join(map(str, PRESET_VERSIONS))}")


def versioned_field(field: FieldConfig, version: int) -> FieldConfig:
    """``field`` with the field changes of preset ``version`` (:data:`PRESET_VERSIONS`):
    from 2 segment midpoints, in 3 the albedo's priority and loss floor (version 4 is
    version 2's field: its albedo is a separate field, :func:`preset`).  :func:`preset`
    applies it to the preset's own field; a caller that passes its own ``field=`` override
    (e.g. :func:`nif_cl.training.autosize.knobs_to_config`) applies it to that one."""
    _check_version(version)
    if version >= 2:
        field = field.with_midpoints()
    if version == 3:
        field = field.with_albedo_priority(ALBEDO_PRIORITY_V3, floor=ALBEDO_FLOOR_V3)
    return field


def preset(name: str, version: int = 1, **overrides) -> ModelConfig:
    """The named preset (module docstring) with ``overrides`` (ModelConfig fields) applied.

    ``version`` (:data:`PRESET_VERSIONS`): 1 (default) the preset as it always was, so old
    tables regenerate; 2 the same with segment midpoints as inputs
    (``FieldConfig.midpoints``: on the default scene at the quickstart budget normal error
    5.3° → 4.4°, distance 0.128 → 0.100 voxel, false misses 0.71 → 0.57 %, ~1.1× the query
    time) and, where K = 1, the run-parity rule (``parity_rule``: on the twisted bunny false
    misses 0.86 → 0.46 %, distance 0.21 → 0.15 voxel; README "Accuracy work"); 3 version 2
    with the albedo task's priority :data:`ALBEDO_PRIORITY_V3` and loss floor
    :data:`ALBEDO_FLOOR_V3` in the uncertainty weighting (``LossConfig.task_priorities``,
    ``loss_floors``: with priority 1 the default scene's checker texture is not learned;
    the normals lose some accuracy; README "Accuracy work"); 4 version 2 with a separate
    albedo field for ``proposed`` (``albedo_field`` = :data:`DEFAULT_ALBEDO_FIELD`: the
    texture is learned without taking the geometry's capacity; README "Accuracy work"); 5
    version 4 with float16 tables in both fields for ``proposed`` (:func:`half_tables`:
    training is version 4's bit for bit, the queries read the tables rounded to float16, so
    the model takes the bytes of version 2's or less; README "Accuracy work"); 6 version 5
    with the distance prior for ``proposed`` (``FieldConfig.prior_resolution`` = the
    resolution) and the normal task's priority :data:`NORMAL_PRIORITY_V6`: on the paper's
    three cases the normal error drops 5.1-6.1 deg -> 3.6-5.0 deg and the distance error
    0.11-0.15 -> 0.08-0.15 voxel; README "Accuracy work"); 7 version 6 with
    ``hit_threshold`` = :data:`HIT_THRESHOLD_V7` for ``proposed`` (the same training;
    false misses about a third fewer at equal or better hit accuracy)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; presets: {', '.join(PRESETS)}")
    _check_version(version)
    if name == "proposed":
        base = ModelConfig(field=FieldConfig(), distance_space="rest", normal_space="rest",
                           static_pose=False, preset=name)
    else:
        enc = EncodingConfig(n_frequencies=0)
        # the network's n_in and n_materials are placeholders here (FieldConfig's default
        # n_points=2, n_flags=1); resolved_field sets them for the model's K and mesh
        fc = FieldConfig(encoding=enc, loss=LossConfig.baseline(),
                         network=NetworkConfig.baseline(n_in=enc.n_output_dims(2) + 1))
        base = ModelConfig(field=fc, distance_space="deformed", normal_space="rest",
                           static_pose=(name == "lsnif-static"), preset=name)
    bad = sorted(set(overrides) - {f.name for f in dataclasses.fields(ModelConfig)})
    if bad:
        raise ValueError(f"unknown ModelConfig field(s) {bad} in preset overrides")
    base = dataclasses.replace(base, field=versioned_field(base.field, version))
    if version >= 2:
        if "parity_rule" not in overrides:
            # the parity rule needs K = 1 windows: on wherever the overrides keep K = 1
            base = dataclasses.replace(
                base, parity_rule=int(overrides.get("segments_per_query", 1)) == 1)
    if version >= 4 and name == "proposed" and "albedo_field" not in overrides:
        base = dataclasses.replace(base, albedo_field=DEFAULT_ALBEDO_FIELD)
    if version >= 5 and name == "proposed":
        base = half_tables(base)
    if version >= 6 and name == "proposed" and "field" not in overrides:
        R = int(overrides.get("resolution", base.resolution))
        base = dataclasses.replace(base, field=dataclasses.replace(
            base.field, prior_resolution=R).with_task_priority("normal", NORMAL_PRIORITY_V6))
    if version >= 7 and name == "proposed":
        base = dataclasses.replace(base, hit_threshold=HIT_THRESHOLD_V7)
    return dataclasses.replace(base, **overrides)


def half_tables(config: "ModelConfig", dtype: str = "float16") -> "ModelConfig":
    """``config`` with ``table_dtype = dtype`` in its field's encoding and its albedo
    field's (when it has one): :class:`~nif_cl.nn.encoding.EncodingConfig`, "Float16
    tables"."""
    def f(fc):
        return dataclasses.replace(fc, encoding=dataclasses.replace(fc.encoding, table_dtype=dtype))

    a = config.albedo_field
    return dataclasses.replace(config, field=f(config.field),
                               albedo_field=None if a is None else f(a))
