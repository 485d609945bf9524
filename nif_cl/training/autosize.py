"""A model no bigger than the scene needs: :func:`autosize` (issue 6).

``autosize(mesh, deformation, target_normal_deg=..., target_distance_voxels=...)`` searches
for the smallest configuration whose held-out accuracy *against the exact deformed mesh*
(:func:`nif_cl.evaluation.evaluate.evaluate`, ``vs_exact``) meets the targets, by a guided search from
small to large:

1. Train and evaluate the start configuration (:data:`DEFAULT_START`: R=16, L=1, N0=16,
   Fdim=2, F=1, W=32, H=2 -- far below the paper's default).
2. If it misses a target, make one *candidate* per component: that component one step up
   its ladder (:data:`LADDERS`), the others unchanged.  Candidates are tried in order of
   increasing bytes; the first that meets every target ends the search (it is the
   smallest of this round that does).  Otherwise the search moves to the candidate that
   bought the most accuracy per byte, ``gain / max(Δbytes, MIN_DELTA_BYTES)`` with
   ``gain = shortfall_now − shortfall_cand``, and repeats.  A gain below ``min_gain``
   (default 0.1) counts as none: it is within training noise -- measured on the dragon
   (twist, 600 steps, R=16): three seeds of the same config spread the shortfall by
   0.068 (start config) and 0.069 (L=2), so the greedy rule would otherwise chase noise
   in the cheapest component (it did: 16 trainings went into F 1→2→3→4 while L=2, one step
   away from the target, waited).  When no candidate gains ``min_gain`` the search moves
   to the candidate with the least shortfall.  Each component only grows, so the search
   ends.
3. It stops when a target is met, or the budget (``max_trials`` trainings, ``max_seconds``
   wall time, ``max_bytes`` per model) is spent.  The result is then the trial with the
   least shortfall (``met = False`` says so).

**Shortfall** (one number for "how far from the targets"):
``Σ_i max(0, log(error_i / target_i))`` over the normal error (degrees), the distance error
(voxels, below) and the hit error ``1 − hit_accuracy`` against ``1 − target_hit_accuracy``;
0 exactly when every target is met.  A metric that could not be computed (no ray hit in
both answers) counts as ``NAN_SHORTFALL`` (a model that never says "hit" is far off).

**Distances in voxels of one fixed grid.**  ``distance_mae_voxels`` of a model at
resolution R is in voxels of R (and the rest cube's scale depends on R through its
one-voxel margin), so the same target would mean a tighter length each time the search
raises R.  ``target_distance_voxels`` is therefore in voxels of ``reference_resolution``
(default 32, the paper's R) of this mesh: a model's error in rest units is taken to mesh
units (its ``transform``) and divided by the mesh-unit size of a reference voxel.
The result reports both (``distance_voxels_ref`` and the model's own
``distance_mae_voxels``).

**Hash tables sized to the occupied voxels** (:func:`table_size_rule`).  A lookup only ever
happens at points inside occupied voxels (the rest entry/exit points of segments).  The
grid vertices one level can touch for those points are the vertices of the level's cells
that overlap an occupied voxel (:func:`touched_vertices`; exact up to float32 rounding of
``x·res`` at cell boundaries).  The table size ``T = 2^log2_T`` is the smallest power of two
with ``touched / T ≤ max_load`` for every level, times ``2^headroom`` (``headroom`` may be
negative: a table smaller than the touched set, i.e. hash collisions), clamped to
``[2^min_log2, 2^max_log2]``; once ``T`` reaches a level's dense size ``(res+1)^3`` that
level is stored dense (the encoding's rule), and ``T`` is never made larger than the largest
level's dense size needs.  ``headroom`` is one of the search's components (``"table"``,
start 0).  Measured (sphere, R=16, L=1, N0=16, Fdim=2, F=1, W=32, H=2, 300 steps): a
quarter-size table (``headroom=-2``, 1024 entries for 2712 touched vertices) trained to
38.7 deg / hit accuracy 0.57 (collapsed towards "miss"), the full-size one (4096) to
11 deg / 0.96, hence the start at 0.

The γ points (``(sin(c·2^k·x)+1)/2``, …) are looked up in the same table.  Their images of
the occupied voxels are boxes too (γ is componentwise; per axis the image of a closed
interval, extremes at its ends or at critical points inside), and
``touched_vertices(..., n_frequencies=F)`` counts them exactly -- but they cover nearly every
vertex of the fine levels (measured: bunny, R=32, F=3, levels 64 and 128: 274 625 of
274 625 and 2 146 689 of 2 146 689), so sizing to them would make every table dense.  The
rule sizes to the points themselves (``include_gamma=False``) and lets the γ lookups share
those entries (hash collisions are Instant-NGP's design); ``include_gamma=True`` gives the
collision-free size.

Rays/s are measured through :meth:`Model.trace` on the held-out evaluation rays
(``evaluate``'s ``rays_per_s``), on the model's device.  With ``include_default=True`` the
paper's default configuration (R=32, L=2, N0=64, Fdim=3, F=3, W=64, H=3, T=2^16) is trained
with the same training settings and evaluated on the same poses, and reported beside.

Command line: ``python -m nif_cl.training.autosize --mesh bunny --deformation twist
--target-normal-deg 20 --target-distance-voxels 0.5 [--json out.json]``; also
``nif-cl train --target-normal-deg X --target-distance-voxels Y``.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field as dc_field

import numpy as np

from .dataset import DatasetConfig
from ..nn.encoding import EncodingConfig

__all__ = ["autosize", "AutosizeResult", "Knobs", "LADDERS", "DEFAULT_START", "PAPER_DEFAULT",
           "touched_vertices", "table_size_rule", "sized_encoding", "knobs_to_config",
           "shortfall", "default_train_config", "config_nbytes"]

#: ladder of values per component; the search moves a component one step up its ladder.
LADDERS = {
    "resolution": (8, 12, 16, 24, 32, 48, 64, 96, 128),
    "n_levels": (1, 2, 3, 4, 6, 8),
    "base_resolution": (8, 16, 32, 64, 128, 256),
    "n_features_per_level": (1, 2, 3, 4, 8),
    "n_frequencies": (0, 1, 2, 3, 4, 6),
    "width": (16, 32, 64, 128),
    "hidden_layers": (1, 2, 3, 4, 6),
    "table": (-2, -1, 0, 1, 2, 3),   # log2 factor on the occupancy-sized table
}
COMPONENTS = tuple(LADDERS)
MIN_DELTA_BYTES = 256
NAN_SHORTFALL = 5.0


@dataclass(frozen=True)
class Knobs:
    """The searched configuration.  ``log2_hashmap_size=None``: sized to the occupied voxels
    (:func:`table_size_rule`) with ``table`` extra powers of two; an integer fixes it."""

    resolution: int = 16
    n_levels: int = 1
    base_resolution: int = 16
    n_features_per_level: int = 2
    n_frequencies: int = 1
    width: int = 32
    hidden_layers: int = 2
    table: int = 0
    log2_hashmap_size: int | None = None
    segments_per_query: int = 1

    def replace(self, **kw) -> "Knobs":
        return dataclasses.replace(self, **kw)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def short(self) -> str:
        t = "sized" if self.log2_hashmap_size is None else f"2^{self.log2_hashmap_size}"
        s = (f"R{self.resolution} L{self.n_levels} N0={self.base_resolution} "
             f"Fd{self.n_features_per_level} F{self.n_frequencies} W{self.width} "
             f"H{self.hidden_layers} T={t}")
        if self.log2_hashmap_size is None and self.table:
            s += f"{self.table:+d}"
        if self.segments_per_query != 1:
            s += f" K{self.segments_per_query}"
        return s


DEFAULT_START = Knobs()
#: the paper's default (§3.2) with the encoding's default fixed table of 2^16 entries.
PAPER_DEFAULT = Knobs(resolution=32, n_levels=2, base_resolution=64, n_features_per_level=3,
                      n_frequencies=3, width=64, hidden_layers=3, log2_hashmap_size=16)


# --------------------------------------------------------------------------- table sizing

def _gamma_interval(lo, hi, g, a):
    """Image of ``[lo, hi]`` (arrays) under γ map ``g`` (0: x; odd: (sin(a x)+1)/2; even>0:
    (cos(a x)+1)/2).  Returns ``(min, max)`` arrays."""
    if g == 0:
        return lo, hi
    if g % 2 == 1:
        f = lambda x: 0.5 * (np.sin(a * x) + 1.0)      # noqa: E731
        crit0 = math.pi / 2                             # a x = π/2 + mπ
    else:
        f = lambda x: 0.5 * (np.cos(a * x) + 1.0)      # noqa: E731
        crit0 = 0.0                                     # a x = mπ
    vlo, vhi = f(lo), f(hi)
    mn, mx = np.minimum(vlo, vhi), np.maximum(vlo, vhi)
    # critical points m with lo <= (crit0 + mπ)/a <= hi: extremes 0 or 1 of the remapped map
    m0 = np.ceil((a * lo - crit0) / math.pi)
    m1 = np.floor((a * hi - crit0) / math.pi)
    has = m1 >= m0
    # sin(π/2 + mπ) and cos(mπ) are +1 for even m, -1 for odd m; two or more critical
    # points in the interval give both extremes
    ext_max = has & ((m1 > m0) | (np.mod(m0, 2) == 0))
    ext_min = has & ((m1 > m0) | (np.mod(m0, 2) == 1))
    mx = np.where(ext_max, 1.0, mx)
    mn = np.where(ext_min, 0.0, mn)
    return mn, mx


def _axis_vertex_masks(R, res, n_frequencies, freq_scale):
    """``(G, R, res+1) bool``: vertex ``i`` of a level of resolution ``res`` is touched along
    one axis by points of voxel coordinate ``v`` through γ map ``g``."""
    v = np.arange(R, dtype=np.float64)
    lo, hi = v / R, (v + 1) / R
    G = 2 * n_frequencies + 1
    out = np.zeros((G, R, res + 1), bool)
    idx = np.arange(res + 1)
    for g in range(G):
        a = freq_scale * 2.0 ** ((g - 1) // 2) if g else 0.0
        mn, mx = _gamma_interval(lo, hi, g, a)
        mn, mx = np.clip(mn, 0.0, 1.0), np.clip(mx, 0.0, 1.0)
        i0 = np.minimum(np.floor(mn * res), res - 1).astype(np.int64)
        i1 = np.minimum(np.floor(mx * res), res - 1).astype(np.int64) + 1
        out[g] = (idx[None, :] >= i0[:, None]) & (idx[None, :] <= i1[:, None])
    return out


#: above this many level vertices the exact count (a dense boolean volume) is replaced by
#: an upper bound (the sum of the boxes' vertex counts, capped at the dense size).
EXACT_COUNT_LIMIT = 2 ** 25


def touched_vertices(occupancy, level_resolution, n_frequencies=0, freq_scale=math.pi) -> int:
    """How many grid vertices of one hash-grid level (resolution ``level_resolution``) the
    encoding can touch for points inside the occupied voxels (module docstring).

    ``occupancy``: an ``(R, R, R)`` bool array or a :class:`~nif_cl.geometry.voxelize.VoxelGrid`."""
    occ = np.asarray(getattr(occupancy, "occupancy", occupancy), bool)
    if occ.ndim != 3 or len(set(occ.shape)) != 1:
        raise ValueError(f"occupancy must be an (R, R, R) array, got shape {occ.shape}")
    res = int(level_resolution)
    if res < 1:
        raise ValueError(f"level_resolution must be >= 1, got {level_resolution!r}")
    if isinstance(n_frequencies, bool) or int(n_frequencies) != n_frequencies or n_frequencies < 0:
        raise ValueError(f"n_frequencies must be an integer >= 0, got {n_frequencies!r}")
    if not (math.isfinite(freq_scale) and freq_scale > 0):
        raise ValueError(f"freq_scale must be finite and > 0, got {freq_scale!r}")
    R = occ.shape[0]
    if not occ.any():
        return 0
    masks = _axis_vertex_masks(R, res, int(n_frequencies), float(freq_scale))
    n1 = res + 1
    if n1 ** 3 > EXACT_COUNT_LIMIT:
        ids = np.argwhere(occ)
        cnt = masks.sum(axis=2)                         # (G, R) vertices per axis range
        tot = int((cnt[:, ids[:, 0]] * cnt[:, ids[:, 1]] * cnt[:, ids[:, 2]]).sum())
        return min(tot, n1 ** 3)
    o = occ.astype(np.float32)
    touched = np.zeros((n1, n1, n1), bool)
    for g in range(masks.shape[0]):
        A = masks[g].astype(np.float32)                 # (R, res+1)
        t = np.tensordot(A, o, axes=(0, 0))             # (i, y, z)
        t = np.tensordot(t, A, axes=(1, 0))             # (i, z, j)
        t = np.tensordot(t, A, axes=(1, 0))             # (i, j, k)
        touched |= t > 0
    return int(touched.sum())


def table_size_rule(occupancy, encoding: EncodingConfig, max_load=1.0, headroom=0,
                    min_log2=6, max_log2=24, include_gamma=False) -> dict:
    """``log2_T`` for ``encoding``'s levels sized to the occupied voxels (module docstring).

    Returns ``{"log2_hashmap_size", "touched" (per level), "dense_entries" (per level),
    "dense" (per level, under the chosen T), "entries" (table entries of the sized
    encoding)}``."""
    if not isinstance(encoding, EncodingConfig):
        raise ValueError(f"encoding must be an EncodingConfig, got {type(encoding).__name__}")
    if not (isinstance(max_load, (int, float)) and math.isfinite(max_load) and max_load > 0):
        raise ValueError(f"max_load must be a finite number > 0, got {max_load!r}")
    if isinstance(headroom, bool) or not isinstance(headroom, (int, np.integer)):
        raise ValueError(f"headroom must be an integer, got {headroom!r}")
    for name, v in (("min_log2", min_log2), ("max_log2", max_log2)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise ValueError(f"{name} must be an integer >= 0, got {v!r}")
    if not 1 <= min_log2 <= max_log2 <= 30:
        raise ValueError(f"need 1 <= min_log2 <= max_log2 <= 30, got {min_log2}, {max_log2}")
    res = [encoding.resolution(l) for l in range(encoding.n_levels)]
    nf = encoding.n_frequencies if include_gamma else 0
    touched = [touched_vertices(occupancy, r, nf, encoding.freq_scale) for r in res]
    dense = [(r + 1) ** 3 for r in res]
    need = max(max(1, math.ceil(t / max_load)) for t in touched)
    log2 = (need - 1).bit_length() + int(headroom)
    log2_all_dense = int(math.ceil(math.log2(max(dense))))
    log2 = max(int(min_log2), min(log2, log2_all_dense, int(max_log2)))
    sized = dataclasses.replace(encoding, log2_hashmap_size=log2)
    return {"log2_hashmap_size": log2, "touched": touched, "dense_entries": dense,
            "dense": [lv.dense for lv in sized.levels], "entries": int(sized.n_entries)}


def sized_encoding(occupancy, encoding: EncodingConfig, **kw) -> EncodingConfig:
    """``encoding`` with ``log2_hashmap_size`` from :func:`table_size_rule`."""
    return dataclasses.replace(encoding, log2_hashmap_size=table_size_rule(
        occupancy, encoding, **kw)["log2_hashmap_size"])


# --------------------------------------------------------------------------- configs

def knobs_to_config(knobs: Knobs, voxels=None, max_load=1.0, preset_version=1,
                    table_dtype="float32"):
    """The :class:`~nif_cl.model.ModelConfig` (``proposed`` preset, ``preset_version``) of
    ``knobs``; a sized table needs the ``voxels`` at ``knobs.resolution``.  ``table_dtype``
    ``"float16"`` stores the hash tables as half floats
    (:func:`nif_cl.model.config.half_tables`; training keeps a float32 master copy)."""
    from ..nn.field import FieldConfig
    from ..model.config import half_tables, preset, versioned_field

    if preset_version in (4, 5, 6, 7):
        raise ValueError(f"autosize searches the geometry field; preset version "
                         f"{preset_version}'s separate albedo field is not searched: use "
                         "preset version 2 (version 4's main field is version 2's) and set "
                         "ModelConfig.albedo_field on the pick (version 5: also "
                         "table_dtype='float16'; version 6: also "
                         "FieldConfig.prior_resolution; version 7: also "
                         "ModelConfig.hit_threshold)")

    enc = EncodingConfig(n_frequencies=knobs.n_frequencies, n_levels=knobs.n_levels,
                         base_resolution=knobs.base_resolution,
                         n_features_per_level=knobs.n_features_per_level,
                         log2_hashmap_size=16 if knobs.log2_hashmap_size is None
                         else knobs.log2_hashmap_size)
    if knobs.log2_hashmap_size is None:
        if voxels is None:
            raise ValueError("a table sized to the occupied voxels needs the voxel grid")
        enc = sized_encoding(voxels, enc, max_load=max_load, headroom=knobs.table)
    fc = FieldConfig(encoding=enc, width=knobs.width, hidden_layers=knobs.hidden_layers)
    # the knobs' field replaces the preset's, so the version's field changes go on it here
    # (the parity rule, a ModelConfig field, comes from preset() itself)
    fc = versioned_field(fc, preset_version)
    cfg = preset("proposed", preset_version, resolution=knobs.resolution, field=fc,
                 segments_per_query=knobs.segments_per_query)
    return half_tables(cfg, table_dtype)   # EncodingConfig checks table_dtype


def config_nbytes(config, n_materials=1) -> int:
    """:attr:`Model.nbytes` of a model of ``config`` without building it: float32 hash
    tables + MLP + the 5 loss ``s_i`` (+ a distance prior's grid), plus the occupancy bits."""
    from ..reference import mlp as _ref_mlp

    f = config.resolved_field(n_materials)
    def field_bytes(fc):   # tables as stored (EncodingConfig.table_nbytes) + float32 MLP + s_i
        prior = (fc.prior_resolution + 1) ** 3 if fc.prior_resolution else 0   # float32 grid
        return fc.encoding.table_nbytes + 4 * (_ref_mlp.layout(fc.resolved_network()).n_params +
                                               5 + prior)

    n = field_bytes(f)
    a = config.resolved_albedo_field()
    if a is not None:   # a separate albedo field (ModelConfig.albedo_field)
        n += field_bytes(a)
    return int(n + (config.resolution ** 3 + 7) // 8)


def default_train_config(steps=600, batch_size=4096, seed=0):
    """Training settings of one trial (short: the search compares configurations under the
    same budget, it does not train them to convergence).  600 steps of batch 4096 by
    default: the paper default on the bunny at R=32 only starts to predict hits after ~300
    (held-out hit accuracy 0.53 = all-miss at step 200, 0.64 at 300, 0.87 at 400)."""
    from .trainer import TrainConfig

    return TrainConfig(steps=steps, batch_size=batch_size, seed=seed, validate_every=0,
                       n_val_poses=0, progress=False,
                       dataset=DatasetConfig(rays_per_chunk=16384, poses_per_chunk=16,
                                             refresh_every=25))


def shortfall(metrics: dict, target_normal_deg, target_distance_voxels,
              target_hit_accuracy) -> float:
    """Module docstring: 0 when every target is met."""
    s = 0.0
    pairs = [(metrics.get("normal_deg"), target_normal_deg),
             (metrics.get("distance_voxels_ref"), target_distance_voxels)]
    if target_hit_accuracy is not None:
        h = metrics.get("hit_accuracy")
        pairs.append((None if h is None or not math.isfinite(h) else 1.0 - h,
                      1.0 - target_hit_accuracy))
    for v, t in pairs:
        if t is None:
            continue
        if v is None or not math.isfinite(v):
            s += NAN_SHORTFALL
        elif v > t:
            s += math.log(v / t) if v > 0 else 0.0
    return float(s)


# --------------------------------------------------------------------------- result

@dataclass
class AutosizeResult:
    """What :func:`autosize` found.

    ``knobs`` / ``config`` (a :class:`~nif_cl.model.ModelConfig`) of the chosen model,
    ``met`` (every target met), ``nbytes`` (model bytes) and ``nbytes_breakdown``,
    ``accuracy`` (``vs_exact`` means over held-out poses, plus ``distance_voxels_ref``),
    ``rays_per_s`` (:meth:`Model.trace`), ``model`` (the trained chosen model),
    ``trials`` (every training: knobs, bytes, metrics, shortfall, seconds, why it was
    tried), ``default`` (the paper default's knobs, bytes, accuracy, rays/s; None unless
    ``include_default``), ``targets``, ``device``, ``wall_s``, ``stopped`` (why the search
    ended)."""

    knobs: Knobs
    config: object
    met: bool
    nbytes: int
    nbytes_breakdown: dict
    accuracy: dict
    rays_per_s: float
    model: object = None
    trials: list = dc_field(default_factory=list)
    default: dict | None = None
    targets: dict = dc_field(default_factory=dict)
    device: str = ""
    wall_s: float = 0.0
    stopped: str = ""
    table_sizing: dict | None = None

    def to_dict(self) -> dict:
        d = {"knobs": self.knobs.to_dict(), "summary": self.knobs.short(),
             "config": self.config.to_dict(), "met": self.met, "nbytes": self.nbytes,
             "nbytes_breakdown": self.nbytes_breakdown, "accuracy": self.accuracy,
             "rays_per_s": self.rays_per_s, "trials": self.trials, "default": self.default,
             "targets": self.targets, "device": self.device, "wall_s": self.wall_s,
             "stopped": self.stopped, "table_sizing": self.table_sizing}
        return _clean(d)

    def summary(self) -> str:
        a = self.accuracy
        lines = [f"autosize: {'met' if self.met else 'NOT met'} ({self.stopped}) after "
                 f"{len(self.trials)} trainings in {self.wall_s:.0f} s on {self.device}",
                 f"  chosen : {self.knobs.short():50s} {self.nbytes:>10d} B  normal "
                 f"{a.get('normal_deg', float('nan')):.2f} deg  distance "
                 f"{a.get('distance_voxels_ref', float('nan')):.3f} vox  hit "
                 f"{a.get('hit_accuracy', float('nan')):.3f}  {self.rays_per_s:.3g} rays/s"]
        if self.default is not None:
            b = self.default["accuracy"]
            lines.append(f"  default: {Knobs(**self.default['knobs']).short():50s} "
                         f"{self.default['nbytes']:>10d} B  normal "
                         f"{b.get('normal_deg', float('nan')):.2f} deg  distance "
                         f"{b.get('distance_voxels_ref', float('nan')):.3f} vox  hit "
                         f"{b.get('hit_accuracy', float('nan')):.3f}  "
                         f"{self.default['rays_per_s']:.3g} rays/s")
        return "\n".join(lines)


def _clean(v):
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, np.ndarray):
        return _clean(v.tolist())
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return f if math.isfinite(f) else None
    return v


# --------------------------------------------------------------------------- search

class _Scene:
    """The mesh normalized and voxelized per resolution (cached), and the reference voxel."""

    def __init__(self, mesh, reference_resolution):
        self.mesh = mesh
        self._cache = {}
        _, tf = mesh.normalized(int(reference_resolution))
        # one reference voxel in mesh units
        self.ref_voxel_mesh = float(tf.length_to_mesh(1.0 / int(reference_resolution)))
        self.reference_resolution = int(reference_resolution)

    def at(self, R):
        from ..geometry.voxelize import voxelize

        if R not in self._cache:
            rest, tf = self.mesh.normalized(int(R))
            self._cache[R] = (rest, tf, voxelize(rest, int(R)))
        return self._cache[R]


def _check_target(name, v, lo=0.0, hi=None, allow_none=False):
    if v is None and allow_none:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or \
            not math.isfinite(float(v)) or float(v) <= lo or (hi is not None and float(v) >= hi):
        rng = f"({lo}, {hi})" if hi is not None else f"> {lo}"
        raise ValueError(f"{name} must be a finite number {rng}, got {v!r}")
    return float(v)


def autosize(mesh, deformation, target_normal_deg=15.0, target_distance_voxels=0.5,
             target_hit_accuracy=0.9, *, max_trials=24, max_seconds=None, max_bytes=None,
             train_config=None, eval_poses=3, eval_rays=4096, eval_seed=0, seed=0,
             start: Knobs | None = None, components=COMPONENTS, max_load=1.0,
             reference_resolution=32, include_default=False, queue=None,
             progress=None, min_gain=0.1, preset_version=1,
             table_dtype="float32") -> AutosizeResult:
    """Smallest configuration meeting the targets on held-out poses (module docstring).

    ``mesh``: a :class:`~nif_cl.geometry.mesh.Mesh` in its own units; ``deformation``: a family.
    Targets: ``target_normal_deg`` (mean normal error, degrees), ``target_distance_voxels``
    (mean distance error in voxels of ``reference_resolution``), ``target_hit_accuracy``
    (None: not a target), all against the exact deformed mesh.  Budget: ``max_trials``
    trainings, ``max_seconds`` wall seconds (checked before each training), ``max_bytes``
    (larger candidates are not tried).  ``train_config``: a
    :class:`~nif_cl.training.trainer.TrainConfig` for every trial (default
    :func:`default_train_config`).  ``components``: which of :data:`COMPONENTS` may grow.
    ``progress``: a callable taking a line of text (e.g. ``print``), or None.
    ``preset_version``: the ``proposed`` preset's version every trial is built with
    (:func:`nif_cl.model.config.preset`; 2 adds segment midpoints and the parity rule).
    ``table_dtype``: ``"float16"`` stores every trial's hash tables as half floats
    (:func:`nif_cl.model.config.half_tables`): the byte counts and the accuracy are those
    of the half tables.
    """
    from .. import runtime
    from ..evaluation.evaluate import evaluate
    from ..geometry.mesh import Mesh
    from ..model.model import Model
    from .trainer import TrainConfig, train

    t_start = time.perf_counter()
    if not isinstance(mesh, Mesh):
        raise TypeError(f"mesh must be a nif_cl.Mesh, got {type(mesh).__name__}")
    if not hasattr(deformation, "forward") or not hasattr(deformation, "parameters"):
        raise TypeError("deformation must be a nif_cl.Deformation")
    tn = _check_target("target_normal_deg", target_normal_deg, 0.0, 180.0)
    td = _check_target("target_distance_voxels", target_distance_voxels)
    th = _check_target("target_hit_accuracy", target_hit_accuracy, 0.0, 1.0, allow_none=True)
    if isinstance(max_trials, bool) or not isinstance(max_trials, (int, np.integer)) or \
            max_trials < 1:
        raise ValueError(f"max_trials must be an integer >= 1, got {max_trials!r}")
    if max_seconds is not None:
        _check_target("max_seconds", max_seconds)
    if max_bytes is not None:
        _check_target("max_bytes", max_bytes)
    if isinstance(min_gain, bool) or not isinstance(min_gain, (int, float)) or \
            not math.isfinite(min_gain) or min_gain < 0:
        raise ValueError(f"min_gain must be a finite number >= 0, got {min_gain!r}")
    comps = tuple(components)
    bad = [c for c in comps if c not in LADDERS]
    if bad or not comps:
        raise ValueError(f"components must be a non-empty subset of {COMPONENTS}, got {comps}")
    start = DEFAULT_START if start is None else start
    if not isinstance(start, Knobs):
        raise TypeError(f"start must be a Knobs, got {type(start).__name__}")
    from ..nn.encoding import TABLE_DTYPES

    if table_dtype not in TABLE_DTYPES:
        raise ValueError(f"table_dtype must be one of {tuple(TABLE_DTYPES)}, got "
                         f"{table_dtype!r}")
    tcfg = default_train_config(seed=seed) if train_config is None else train_config
    if not isinstance(tcfg, TrainConfig):
        raise TypeError(f"train_config must be a TrainConfig, got {type(tcfg).__name__}")
    q = runtime.get_queue(queue)
    say = progress if callable(progress) else (lambda s: None)
    scene = _Scene(mesh, reference_resolution)
    targets = {"normal_deg": tn, "distance_voxels_ref": td, "hit_accuracy": th,
               "reference_resolution": int(reference_resolution)}

    def build(knobs):
        rest, tf, vox = scene.at(knobs.resolution)
        cfg = knobs_to_config(knobs, vox, max_load, preset_version, table_dtype)
        return Model(rest, deformation, cfg, queue=q, seed=seed, normalize=False,
                     _voxels=vox, _transform=tf)

    def nbytes_of(knobs):
        rest, tf, vox = scene.at(knobs.resolution)
        return config_nbytes(knobs_to_config(knobs, vox, max_load, preset_version,
                                             table_dtype), rest.n_materials)

    def run_trial(knobs, why, rnd):
        t0 = time.perf_counter()
        model = build(knobs)
        rep = train(model, tcfg)
        ev = evaluate(model, poses=eval_poses, n_rays=eval_rays, seed=eval_seed,
                      per_pose=False)
        acc = dict(ev["vs_exact"])
        dm = acc.get("distance_mae", float("nan"))
        acc["distance_voxels_ref"] = float(
            model.transform.length_to_mesh(dm) / scene.ref_voxel_mesh) if math.isfinite(dm) \
            else float("nan")
        lin = ev["linearized_vs_exact"]
        sf = shortfall(acc, tn, td, th)
        tr = {"knobs": knobs.to_dict(), "summary": knobs.short(), "why": why, "round": rnd,
              "nbytes": int(model.nbytes), "nbytes_breakdown": model.nbytes_breakdown(),
              "log2_hashmap_size": int(model.field_config.encoding.log2_hashmap_size),
              "accuracy": {k: acc.get(k) for k in ("normal_deg", "distance_voxels_ref",
                                                   "distance_mae_voxels", "distance_mae",
                                                   "hit_accuracy", "false_hit_rate",
                                                   "false_miss_rate", "material_accuracy",
                                                   "n_both_hit")},
              "linearization": {k: lin.get(k) for k in ("normal_deg", "distance_mae_voxels",
                                                        "hit_accuracy")},
              "shortfall": sf, "met": sf == 0.0, "rays_per_s": float(ev["rays_per_s"]),
              "train_samples_per_s": float(rep.samples_per_s),
              "recoveries": len(rep.recoveries), "seconds": time.perf_counter() - t0}
        say(f"  [{len(trials) + 1:2d}] {knobs.short():48s} {tr['nbytes']:>9d} B  normal "
            f"{acc.get('normal_deg', float('nan')):6.2f}  dist "
            f"{acc['distance_voxels_ref']:.3f} vox  hit {acc.get('hit_accuracy', 0):.3f}  "
            f"shortfall {sf:.3f}  ({why}, {tr['seconds']:.0f} s)")
        return tr, model

    trials = []
    kept = {"i": None, "model": None}     # the least-shortfall trial's model (the pick)

    def keep(i, model):
        if kept["i"] is None or trials[i]["shortfall"] < trials[kept["i"]]["shortfall"]:
            kept["i"], kept["model"] = i, model

    def out_of_budget():
        if len(trials) >= max_trials:
            return f"max_trials={max_trials} spent"
        if max_seconds is not None and time.perf_counter() - t_start > max_seconds:
            return f"max_seconds={max_seconds} spent"
        return None

    say(f"autosize on {getattr(mesh, 'name', 'mesh')!r} ({mesh.n_faces} triangles) under "
        f"{deformation.name}: targets normal <= {tn} deg, distance <= {td} voxels (R="
        f"{reference_resolution}), hit accuracy >= {th}")
    cur_knobs = start
    cur, m = run_trial(cur_knobs, "start", 0)
    trials.append(cur)
    keep(0, m)
    del m
    chosen = 0 if cur["met"] else None
    stopped = "target met by the start configuration" if cur["met"] else ""
    rnd = 0
    while chosen is None:
        why = out_of_budget()
        if why:
            stopped = why
            break
        rnd += 1
        cands = []
        for c in comps:
            lad = LADDERS[c]
            v = getattr(cur_knobs, c)
            up = [x for x in lad if x > v]
            if not up:
                continue
            k = cur_knobs.replace(**{c: up[0]})
            if c == "table" and k.log2_hashmap_size is not None:
                continue
            b = nbytes_of(k)
            if max_bytes is not None and b > max_bytes:
                continue
            cands.append((b, c, k))
        if not cands:
            stopped = "no component can grow within the ladders and max_bytes"
            break
        cands.sort(key=lambda x: (x[0], x[1]))
        best = None
        for b, c, k in cands:
            why = out_of_budget()
            if why:
                stopped = why
                break
            tr, m = run_trial(k, f"round {rnd}: {c} {getattr(cur_knobs, c)} -> "
                                 f"{getattr(k, c)}", rnd)
            tr["component"] = c
            trials.append(tr)
            keep(len(trials) - 1, m)
            del m
            dbytes = max(tr["nbytes"] - cur["nbytes"], MIN_DELTA_BYTES)
            gain = cur["shortfall"] - tr["shortfall"]
            tr["gain"] = gain
            tr["gain_per_byte"] = (gain if gain >= min_gain else 0.0) / dbytes
            if tr["met"]:
                chosen = len(trials) - 1
                stopped = f"target met in round {rnd} (smallest candidate that meets it)"
                break
            if best is None or tr["gain_per_byte"] > trials[best]["gain_per_byte"] or (
                    tr["gain_per_byte"] == trials[best]["gain_per_byte"] == 0.0 and
                    tr["shortfall"] < trials[best]["shortfall"]):
                best = len(trials) - 1
        if chosen is not None or stopped:
            break
        if best is None:
            stopped = "no candidate could be trained"
            break
        cur = trials[best]
        cur_knobs = Knobs(**cur["knobs"])
        cur["moved_to"] = True
        say(f"  round {rnd}: grow {cur['component']} (gain {cur['gain']:.3f}, gain/byte "
            f"{cur['gain_per_byte']:.3g}) -> {cur_knobs.short()}")
    if chosen is None:
        chosen = int(np.argmin([t["shortfall"] for t in trials]))
    best_tr = trials[chosen]
    # the chosen trial is the first with the least shortfall (a met trial has shortfall 0
    # and ends the search), which is the one kept
    assert kept["i"] == chosen, (kept["i"], chosen)
    model = kept["model"]
    knobs = Knobs(**best_tr["knobs"])
    rest, tf, vox = scene.at(knobs.resolution)
    sizing = None
    if knobs.log2_hashmap_size is None:
        enc = model.field_config.encoding
        sizing = table_size_rule(vox, dataclasses.replace(enc, log2_hashmap_size=16),
                                 max_load=max_load, headroom=knobs.table)
    default = None
    if include_default:
        say("  paper default, same training:")
        dtr, dmodel = run_trial(PAPER_DEFAULT, "paper default", -1)
        default = {"knobs": PAPER_DEFAULT.to_dict(), "summary": PAPER_DEFAULT.short(),
                   "nbytes": dtr["nbytes"], "nbytes_breakdown": dtr["nbytes_breakdown"],
                   "accuracy": dtr["accuracy"], "rays_per_s": dtr["rays_per_s"],
                   "met": dtr["met"], "shortfall": dtr["shortfall"],
                   "seconds": dtr["seconds"]}
        del dmodel
    res = AutosizeResult(knobs=knobs, config=model.config, met=bool(best_tr["met"]),
                         nbytes=int(best_tr["nbytes"]),
                         nbytes_breakdown=best_tr["nbytes_breakdown"],
                         accuracy=best_tr["accuracy"], rays_per_s=best_tr["rays_per_s"],
                         model=model, trials=trials, default=default, targets=targets,
                         device=runtime.device_name(q), stopped=stopped,
                         table_sizing=sizing)
    res.wall_s = time.perf_counter() - t_start
    say(res.summary())
    return res


# --------------------------------------------------------------------------- CLI

def main(argv=None) -> int:
    import argparse
    from pathlib import Path

    from .. import data
    from ..geometry import deform
    from ..evaluation.evaluate import write_json

    ap = argparse.ArgumentParser(prog="python -m nif_cl.training.autosize",
                                 description="smallest model meeting accuracy targets")
    ap.add_argument("--mesh", default="bunny", help="bundled scene name or mesh file")
    ap.add_argument("--deformation", default="twist", help="deformation family name")
    ap.add_argument("--target-normal-deg", type=float, default=15.0)
    ap.add_argument("--target-distance-voxels", type=float, default=0.5)
    ap.add_argument("--target-hit-accuracy", type=float, default=0.9)
    ap.add_argument("--steps", type=int, default=600, help="training steps per trial")
    ap.add_argument("--batch-size", type=int, default=4096)
    ap.add_argument("--max-trials", type=int, default=24)
    ap.add_argument("--max-seconds", type=float, default=None)
    ap.add_argument("--max-bytes", type=float, default=None,
                    help="candidates larger than this many model bytes are not tried")
    ap.add_argument("--eval-poses", type=int, default=3)
    ap.add_argument("--eval-rays", type=int, default=4096)
    ap.add_argument("--components", default=",".join(COMPONENTS),
                    help="comma-separated components the search may grow")
    ap.add_argument("--no-default", action="store_true",
                    help="do not train the paper default for comparison")
    ap.add_argument("--preset-version", type=int, default=1,
                    help="the proposed preset's version of every trial (1, 2 or 3; 4's and "
                         "5's albedo field is not searched: 5's float16 tables are "
                         "--table-dtype float16)")
    ap.add_argument("--table-dtype", default="float32", choices=("float32", "float16"),
                    help="hash-table storage of every trial (float16: half the table bytes; "
                         "training keeps a float32 master copy)")
    ap.add_argument("--quickstart-recipe", action="store_true",
                    help="train every trial as the quickstart does: a cosine learning-rate "
                         "decay over the run and 35 %% secondary rays")
    ap.add_argument("--resume", default=None, metavar="JSON",
                    help="start the search from the pick of an earlier --json result (its "
                         "'knobs'), e.g. to continue one that ran out of trials")
    ap.add_argument("--json", default=None, help="write the result here (atomic)")
    ap.add_argument("--save", default=None, help="save the chosen model file here")
    a = ap.parse_args(argv)
    start = None
    if a.resume:
        import json

        try:
            start = Knobs(**json.loads(Path(a.resume).read_text())["knobs"])
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise SystemExit(f"--resume {a.resume}: not an autosize result with 'knobs' ({e})")
    tcfg = default_train_config(a.steps, a.batch_size)
    if a.quickstart_recipe:
        tcfg = dataclasses.replace(tcfg, lr_schedule="cosine", dataset=dataclasses.replace(
            tcfg.dataset, outside_fraction=0.45, secondary_fraction=0.35,
            interior_fraction=0.2))
    mesh = data.load(a.mesh)
    key = {"skinning": "lbs", "wave": "sine_wave"}.get(a.deformation, a.deformation)
    if key not in deform.FAMILIES:
        raise SystemExit(f"unknown deformation {a.deformation!r}; "
                         f"families: {', '.join(deform.FAMILIES)}")
    res = autosize(mesh, deform.FAMILIES[key](), a.target_normal_deg,
                   a.target_distance_voxels, a.target_hit_accuracy, max_trials=a.max_trials,
                   max_seconds=a.max_seconds, max_bytes=a.max_bytes,
                   eval_poses=a.eval_poses, eval_rays=a.eval_rays,
                   train_config=tcfg, preset_version=a.preset_version, start=start,
                   table_dtype=a.table_dtype,
                   include_default=not a.no_default, progress=print,
                   components=tuple(c for c in a.components.split(",") if c))
    if a.json:
        d = res.to_dict()
        d.update(mesh=a.mesh, deformation=a.deformation, steps=a.steps,
                 batch_size=a.batch_size, preset_version=a.preset_version,
                 table_dtype=a.table_dtype,
                 quickstart_recipe=bool(a.quickstart_recipe), resumed_from=a.resume)
        write_json(d, Path(a.json))
        print(f"wrote {a.json}")
    if a.save:
        res.model.save(a.save)
        print(f"wrote {a.save}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


class _CallableModule(__import__("types").ModuleType):
    """``nif_cl.autosize(mesh, deformation, ...)`` (the issue's spelling) calls
    :func:`autosize`, while ``nif_cl.autosize`` stays this module (``from nif_cl import
    autosize as A; A.table_size_rule(...)``)."""

    def __call__(self, *args, **kwargs):
        return autosize(*args, **kwargs)


__import__("sys").modules[__name__].__class__ = _CallableModule
