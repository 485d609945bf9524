"""The trainer: pose-sampled data → NeuralField steps, held-out-pose validation,
checkpoints and a divergence guard (issue 5 "Trainer").

:func:`train` runs ``TrainConfig.steps`` steps of batch ``batch_size`` on ``model.field``:

* **Data.**  A pool of samples (:class:`nif_cl.training.dataset.SampleGenerator`) of
  ``dataset.rays_per_chunk`` rays over ``dataset.poses_per_chunk`` poses, drawn fresh every
  ``dataset.refresh_every`` steps (0: one fixed pool).  Poses come uniformly from the
  family's box, redrawn when they invert voxels; ``ModelConfig.static_pose`` trains on the
  identity pose only (else the family's default pose).  Batches walk seeded permutations
  of the pool (every sample once per pass).
* **Seeds.**  Poses, rays and batches use ``numpy.random.default_rng(seed)``; the held-out
  validation poses and rays use ``default_rng(SeedSequence([seed, VALIDATION_STREAM]))``,
  another stream, so they are never training poses.  The network's initial weights are
  the model's ``seed``.  Same seeds, same device → the same parameters bit for bit
  (the field's kernels are deterministic on CPU devices: ``NeuralField.deterministic``).
* **Learning rate**: the field's :class:`~nif_cl.nn.optim.OptimizerConfig` schedule (set
  ``model.config.field.optimizer``); ``TrainConfig.learning_rate`` (optional) replaces its
  base rate for this run.  ``TrainConfig.lr_schedule="cosine"`` sets a cosine decay that
  ends with this run: the optimizer's schedule becomes ``"cosine"`` with ``total_steps`` =
  the steps taken before plus this run's ``steps`` (the schedule counts every step the
  field ever took), keeping its warm-up and ``min_lr_factor`` (the model file's training
  record keeps the TrainConfig, as for ``learning_rate``).  On the default scene at the quickstart budget it
  took the held-out normal error from 7.4° to 5.6° and the distance error from 0.17 to
  0.13 voxels (``bench/ablation_accuracy.py``, rows ``baseline`` and ``cosine``).
* **Hard examples** (``hard_fraction > 0``; default 0: the draws above, unchanged).  Each
  new pool is scored with the current network (:func:`hard_scores`: ``|p(hit) − y|``, plus
  ``(1 − n̂·n)/2`` on hit samples), and its ``hard_quantile`` highest-scoring samples enter a
  first-in-first-out buffer of at most ``hard_buffer`` samples (from every pool so far); each
  batch then takes ``round(hard_fraction · batch_size)`` samples drawn uniformly (with
  replacement) from that buffer and the rest from the pool as above.
* **Weight averaging** (``ema_decay``, default None: off): an exponential moving average
  of every parameter, ``a ← d·a + (1−d)·θ`` after each step (kept on the host, restarted at
  a divergence restore), replaces the parameters at the end of the run (the Adam moments
  are those of the last step).
* **Validation** every ``validate_every`` steps and at the end, on ``n_val_poses`` held-out
  poses with ``val_rays`` rays each (the dataset's ray mix), fixed for the run:
  :func:`nif_cl.evaluation.metrics.compare` of ``model.trace`` against the linearized ground truth of
  the whole ray (docs/design.md §8), per pose and as the mean (:func:`nif_cl.evaluation.metrics.mean_over_poses`),
  plus ``all_miss_hit_accuracy``: the hit accuracy of a network that always says "miss" on
  the same rays.
* **Checkpoints**: with ``checkpoint`` a path, the model file (:meth:`Model.save`, atomic)
  every ``checkpoint_every`` steps and at the end, written only from a state that passed
  the finite check.
* **Divergence guard.**  Every ``snapshot_every`` steps the parameters are checked finite
  and kept in memory (params + Adam state: ``NeuralField.state_dict``).  A step whose loss
  is NaN/Inf (or flagged by the loss kernel) or finite but beyond ``loss_limit`` (1e6: an
  exploding loss that has not overflowed yet), or a snapshot check that finds a non-finite
  parameter, restores the last good snapshot, multiplies the learning rate by
  ``divergence_lr_factor`` (0.5), says so (a ``RuntimeWarning`` and a line on the progress
  bar) and goes on; the steps since that snapshot are lost, not redone.  After
  ``max_recoveries`` restores :class:`TrainingDivergedError` is raised.  The field itself
  never applies a non-finite Adam update (its device guard skips such steps), so a restore
  is only needed when the parameters went bad some other way or the loss stays bad.
* **Albedo field** (``ModelConfig.albedo_field``, preset version 4): every step also trains
  the model's separate albedo field, after the main field's step, on ``batch_size`` hit
  samples of the pool (the same window rows the main field sees) drawn uniformly with
  replacement from another stream (``default_rng(SeedSequence([seed, ALBEDO_STREAM]))``, so
  the main field's batches, and so its parameters, are those of the same run without the
  albedo field).  The cosine
  schedule applies to both fields, ``learning_rate`` to the main field only; weight
  averaging (``ema_decay``) averages the main field only; the divergence guard snapshots,
  checks and restores both.  The history's ``L_albedo_field`` is its step's albedo L1.
* **Progress**: a tqdm bar with the loss, the task terms and the learned ``s_i``.
* ``callback(step, model, entry)`` after every step (``entry``: that step's history dict);
  it may modify the model (tests inject a NaN that way); returning ``False`` stops training.
"""
from __future__ import annotations

import dataclasses
import math
import sys
import time
import warnings
from dataclasses import dataclass, field as dc_field

import numpy as np

from ..evaluation import metrics
from .. import runtime
from ..config import Config
from .dataset import (DatasetConfig, SampleGenerator, deformed_bounds, kind_counts,
                      linearized_first_hit, sample_poses, sample_rays)
from ..rt.ground_truth import GroundTruth
from ..nn.loss import TARGET_SLICES, TASKS, Loss, check_targets
from ..rt.traverse import Traverser

__all__ = ["ALBEDO_STREAM", "TrainConfig", "TrainReport", "train", "TrainingDivergedError",
           "VALIDATION_STREAM", "hard_scores", "validate"]

VALIDATION_STREAM = 0x7A11_DA7E
#: the seed stream of the albedo field's batches (module docstring, "Albedo field")
ALBEDO_STREAM = 0xA1BE_D0


#: Largest sizes :class:`TrainConfig` accepts (memory is allocated in proportion to them).
MAX_SIZES = {
    "batch_size": 1 << 21,   # 2 097 152 samples, 128 x the default
    "hard_buffer": 1 << 22,  # 4 194 304 samples
    "val_rays": 1 << 22,     # 4 194 304 rays per validation pose
    "n_val_poses": 1024,
}
_SIZE_REASONS = {
    "batch_size": "each step holds the whole batch's inputs, activations and gradients, "
                  "a few KB a sample, on the device",
    "val_rays": "the validation rays, their references and traversals stay in memory "
                "for the whole run",
    "n_val_poses": "every validation pose keeps its rays and references for the whole run",
    "hard_buffer": "the hard-example buffer keeps its samples (about 100 bytes each at K = 1) "
                   "in host memory for the whole run",
}


def _real(v) -> bool:
    """A real number (Python or numpy), not a bool."""
    return (isinstance(v, (int, float, np.integer, np.floating))
            and not isinstance(v, (bool, np.bool_)))


class TrainingDivergedError(RuntimeError):
    """Training kept diverging after the allowed number of restores."""


@dataclass(frozen=True)
class TrainConfig(Config):
    """Trainer configuration (module docstring).  Integer fields take Python or numpy
    integers, float fields any real number (numpy scalars included); both are stored as
    Python numbers.  ``batch_size``, ``val_rays`` and ``n_val_poses`` are bounded by
    :data:`MAX_SIZES`; a larger value raises ``ValueError`` naming it and the bound.
    Dicts and JSON: :class:`nif_cl.config.Config` (no type tag; ``dataset`` nests as the
    DatasetConfig's dict, a path ``checkpoint`` is written as its string)."""

    steps: int = 2000
    batch_size: int = 16384
    seed: int = 0
    validate_every: int = 250
    n_val_poses: int = 4
    val_rays: int = 4096
    checkpoint: str | None = None
    checkpoint_every: int = 500
    progress: bool = True
    dataset: DatasetConfig = dc_field(default_factory=DatasetConfig)
    learning_rate: float | None = None
    lr_schedule: str | None = None
    snapshot_every: int = 50
    divergence_lr_factor: float = 0.5
    max_recoveries: int = 8
    #: a finite step loss with ``|loss|`` above this also counts as divergence (None: off);
    #: the losses of every preset are O(1)-O(10) while training works
    loss_limit: float | None = 1e6
    #: share of each batch drawn from the hard-example buffer (module docstring; 0 = off)
    hard_fraction: float = 0.0
    #: share of each new pool (the highest scores) added to the buffer
    hard_quantile: float = 0.05
    #: the buffer's capacity in samples (FIFO)
    hard_buffer: int = 65536
    #: exponential-moving-average decay of the parameters (None = off; e.g. 0.99)
    ema_decay: float | None = None

    def __post_init__(self):
        # numpy scalars are accepted wherever ints / floats are, and stored as Python
        # numbers (so to_dict() stays JSON-serializable, e.g. in a model file)
        for name, lo in (("steps", 0), ("batch_size", 1), ("seed", 0), ("validate_every", 0),
                         ("n_val_poses", 0), ("val_rays", 1), ("checkpoint_every", 1),
                         ("snapshot_every", 1), ("max_recoveries", 0), ("hard_buffer", 1)):
            v = getattr(self, name)
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) or v < lo:
                raise ValueError(f"TrainConfig.{name} must be an integer >= {lo}, got {v!r}")
            object.__setattr__(self, name, int(v))
        for name, hi in MAX_SIZES.items():
            v = getattr(self, name)
            if v > hi:
                raise ValueError(f"TrainConfig.{name} = {v} is too large: at most {hi} "
                                 f"(nif_cl.training.trainer.MAX_SIZES; {_SIZE_REASONS[name]})")
        if not isinstance(self.dataset, DatasetConfig):
            raise ValueError("TrainConfig.dataset must be a DatasetConfig")
        f = self.divergence_lr_factor
        if not _real(f) or not 0 < f < 1:
            raise ValueError(f"TrainConfig.divergence_lr_factor must be in (0, 1), got {f!r}")
        object.__setattr__(self, "divergence_lr_factor", float(f))
        if self.loss_limit is not None:
            if not (_real(self.loss_limit) and math.isfinite(self.loss_limit)
                    and self.loss_limit > 0):
                raise ValueError(f"TrainConfig.loss_limit must be a finite number > 0 or None, "
                                 f"got {self.loss_limit!r}")
            object.__setattr__(self, "loss_limit", float(self.loss_limit))
        for name, lo_open in (("hard_fraction", False), ("hard_quantile", True)):
            v = getattr(self, name)
            if not (_real(v) and math.isfinite(v) and (0 < v if lo_open else 0 <= v) and v <= 1):
                raise ValueError(f"TrainConfig.{name} must be a number in "
                                 f"{'(0' if lo_open else '[0'}, 1], got {v!r}")
            object.__setattr__(self, name, float(v))
        if self.ema_decay is not None:
            v = self.ema_decay
            if not (_real(v) and math.isfinite(v) and 0 < v < 1):
                raise ValueError(f"TrainConfig.ema_decay must be a number in (0, 1) or None, "
                                 f"got {v!r}")
            object.__setattr__(self, "ema_decay", float(v))
        if self.lr_schedule not in (None, "cosine"):
            raise ValueError(f"TrainConfig.lr_schedule must be None or 'cosine', got "
                             f"{self.lr_schedule!r}")
        if self.learning_rate is not None:
            if not (_real(self.learning_rate) and math.isfinite(self.learning_rate)
                    and self.learning_rate > 0):
                raise ValueError(f"TrainConfig.learning_rate must be a finite number > 0 or "
                                 f"None, got {self.learning_rate!r}")
            object.__setattr__(self, "learning_rate", float(self.learning_rate))


@dataclass
class TrainReport:
    """What :func:`train` did.  ``history``: one dict per step (``step``, ``loss``, ``L_*``
    task means, ``term_*`` contributions, ``s_*`` learned log-variances after the step,
    ``lr``); ``validations``: ``{"step", "mean", "per_pose", "all_miss_hit_accuracy"}``;
    ``recoveries``: what the divergence guard did; ``wall_s``, ``train_s`` (steps only),
    ``generate_s`` (data), ``validate_s``, ``samples_per_s`` (trained samples / ``train_s``),
    ``train_poses`` (every pose trained on), ``val_poses``, ``device``."""

    history: list = dc_field(default_factory=list)
    validations: list = dc_field(default_factory=list)
    recoveries: list = dc_field(default_factory=list)
    wall_s: float = 0.0
    train_s: float = 0.0
    generate_s: float = 0.0
    validate_s: float = 0.0
    samples_per_s: float = 0.0
    n_samples_trained: int = 0
    train_poses: list = dc_field(default_factory=list)
    val_poses: list = dc_field(default_factory=list)
    pools: list = dc_field(default_factory=list)
    device: str = ""
    stopped_early: bool = False

    @property
    def final_validation(self):
        return self.validations[-1] if self.validations else None

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# --------------------------------------------------------------------------- pieces

def _static_pose(deformation):
    th = deformation.identity_theta()
    return np.asarray(deformation.default_theta() if th is None else th, np.float64)


class _Pool:
    """The current samples, as the arrays the device step takes, and a batch stream."""

    def __init__(self, samples, n_materials, rng):
        check_targets(samples.targets, samples.labels, n_materials)
        if len(samples) == 0:
            raise ValueError("the generated pool has no samples (do the rays miss the grid?)")
        self.points = np.ascontiguousarray(samples.points, np.float32)
        self.valid = np.ascontiguousarray(samples.valid, np.uint8)
        self.flags = np.ascontiguousarray(samples.flags, np.uint8)
        self.targets = np.ascontiguousarray(samples.targets, np.float32)
        self.labels = np.ascontiguousarray(samples.labels, np.int32)
        self.n = len(samples)
        self.rng = rng
        self._perm = np.zeros(0, np.int64)
        self._pos = 0

    def batch_indices(self, b):
        parts = []
        need = b
        while need > 0:
            if self._pos >= self._perm.size:
                self._perm = self.rng.permutation(self.n)
                self._pos = 0
            take = min(need, self._perm.size - self._pos)
            parts.append(self._perm[self._pos:self._pos + take])
            self._pos += take
            need -= take
        return np.concatenate(parts)


def hard_scores(field, points, valid, flags, targets) -> np.ndarray:
    """Per-sample difficulty under the current network: ``|p(hit) − y|`` plus, on hit samples
    (``y = 1``), ``(1 − n̂·n)/2`` with ``n̂`` the predicted and ``n`` the target normal (both
    in the network's normal space); in ``[0, 2]``."""
    from ..nn.loss import TARGET_SLICES

    out = field.infer(points, valid, flags)
    y = targets[:, TARGET_SLICES["hit"]].astype(np.float64)
    s = np.abs(out["hit_probability"].astype(np.float64) - y)
    nt = targets[:, TARGET_SLICES["normal"]].astype(np.float64)
    cos = np.sum(out["normal"].astype(np.float64) * nt, axis=1)
    return s + np.where(y > 0.5, 0.5 * (1.0 - np.clip(cos, -1.0, 1.0)), 0.0)


class _HardBuffer:
    """FIFO of hard samples (the arrays of :class:`_Pool`), ``cap`` at most."""

    NAMES = ("points", "valid", "flags", "targets", "labels")

    def __init__(self, cap):
        self.cap = int(cap)
        self.parts = []
        self.n = 0
        self._cat = None

    def add(self, pool, idx):
        if idx.size == 0:
            return
        self.parts.append({k: getattr(pool, k)[idx] for k in self.NAMES})
        self.n += int(idx.size)
        while self.n > self.cap:
            first = self.parts[0]
            extra = self.n - self.cap
            m = first["labels"].shape[0]
            if m <= extra:
                self.parts.pop(0)
                self.n -= m
            else:
                self.parts[0] = {k: v[extra:] for k, v in first.items()}
                self.n -= extra
        self._cat = None

    def arrays(self):
        if self._cat is None:
            self._cat = {k: np.concatenate([p[k] for p in self.parts]) for k in self.NAMES}
        return self._cat


def _read_log_vars(field):
    import pyopencl as cl

    out = np.empty(5, np.float32)
    cl.enqueue_copy(field.queue, out, field.store.params.data,
                    src_offset=4 * field.layout["loss"].offset)
    return out


def validate(model, thetas, rays, refs) -> dict:
    """Metrics of ``model.trace`` against the given references on held-out poses."""
    per_pose = []
    all_miss = []
    R = model.resolution
    for th, (o, d, tmin), ref in zip(thetas, rays, refs):
        pred = model.trace(o, d, th, tmin=tmin)
        m = metrics.compare(pred, ref, R)
        m["theta"] = [float(v) for v in th]
        per_pose.append(m)
        all_miss.append(metrics.compare({"hit": np.zeros_like(ref["hit"])}, ref,
                                        R)["hit_accuracy"])
    mean = metrics.mean_over_poses([{k: v for k, v in m.items() if k != "theta"}
                                    for m in per_pose])
    return {"mean": mean, "per_pose": per_pose,
            "all_miss_hit_accuracy": float(np.mean(all_miss)) if all_miss else float("nan")}


def _validation_set(model, cfg: TrainConfig, tr_val):
    """Held-out poses and rays (their own seed stream) and the linearized references."""
    rng = np.random.default_rng(np.random.SeedSequence([int(cfg.seed), VALIDATION_STREAM]))
    fam = model.deformation
    thetas, _ = sample_poses(fam, cfg.n_val_poses, rng, tr_val)
    if cfg.n_val_poses == 0:
        return thetas, [], []
    tr_val.set_poses(fam, thetas)
    gt = GroundTruth(model.voxels, model.mesh, model.queue)
    bounds = deformed_bounds(fam, thetas, tr_val.rest_corners)
    gen_counts = kind_counts(cfg.val_rays, cfg.dataset.fractions)
    rays, refs = [], []
    tri = None
    for b in range(thetas.shape[0]):
        pid = np.full(cfg.val_rays, b, np.int64)
        o, d, tmin, _ = sample_rays(gen_counts, pid, fam, thetas, bounds, model.mesh,
                                    model.resolution, rng, cfg.dataset, tri_sampler=tri)
        refs.append(linearized_first_hit(tr_val, gt, o, d, tmin, pid))
        rays.append((o, d, tmin))
    return thetas, rays, refs


def _entry(step, terms, s, lr):
    e = {"step": int(step), "loss": float(terms.total)}
    for t in TASKS:
        e[f"L_{t}"] = float(terms.L[t])
        e[f"term_{t}"] = float(terms.terms[t])
    for t, v in zip(TASKS, s):
        e[f"s_{t}"] = float(v)
    e["lr"] = float(lr)
    e["finite"] = bool(terms.finite)
    return e


# --------------------------------------------------------------------------- train

def train(model, config: TrainConfig = TrainConfig(), *, callback=None) -> TrainReport:
    """Train ``model`` (a :class:`nif_cl.model.Model` with its mesh) — module docstring."""
    import pyopencl.array as cla

    if not isinstance(config, TrainConfig):
        raise TypeError(f"config must be a TrainConfig, got {type(config).__name__}")
    if model.mesh is None:
        raise ValueError("training needs the mesh: Model.attach_mesh(mesh) first")
    cfg = config
    t_wall = time.perf_counter()
    field = model.field
    afield = model.albedo_field
    q = model.queue
    report = TrainReport(device=runtime.device_name(q))
    if cfg.learning_rate is not None:
        field.set_learning_rate(float(cfg.learning_rate))
    if cfg.lr_schedule == "cosine" and cfg.steps > 0:
        for f in (field, afield):
            if f is None:
                continue
            opt = f.config.optimizer
            total = int(f.step) + int(cfg.steps)
            f.set_optimizer(dataclasses.replace(
                opt, schedule="cosine", total_steps=max(total, int(opt.warmup_steps) + 1)))
    rng = np.random.default_rng(int(cfg.seed))
    arng = np.random.default_rng(np.random.SeedSequence([int(cfg.seed), ALBEDO_STREAM]))
    apool = {}
    a_labels = (cla.zeros(q, int(cfg.batch_size), np.int32)   # not read: one material
                if afield is not None and cfg.steps > 0 else None)
    gen = SampleGenerator(model, cfg.dataset)
    fam = model.deformation

    # held-out validation set (own traverser: training poses live on gen.traverser)
    t0 = time.perf_counter()
    tr_val = Traverser(model.voxels, q, max_segments=gen.max_segments)
    val_thetas, val_rays, val_refs = _validation_set(model, cfg, tr_val)
    report.val_poses = val_thetas.tolist()
    report.validate_s += time.perf_counter() - t0

    hard = _HardBuffer(cfg.hard_buffer) if cfg.hard_fraction > 0 else None
    n_hard = int(round(cfg.hard_fraction * cfg.batch_size)) if hard is not None else 0

    def new_pool():
        t = time.perf_counter()
        if model.config.static_pose:
            thetas = _static_pose(fam)[None, :]
        else:
            thetas, _ = sample_poses(fam, cfg.dataset.poses_per_chunk, rng, gen.traverser)
        s = gen.generate(thetas, cfg.dataset.rays_per_chunk, rng)
        pool = _Pool(s, model.n_materials, rng)
        if afield is not None:
            apool["hits"] = np.flatnonzero(pool.targets[:, TARGET_SLICES["hit"]] > 0.5)
        if hard is not None:
            sc = hard_scores(field, pool.points, pool.valid, pool.flags, pool.targets)
            k = int(round(cfg.hard_quantile * pool.n))
            hard.add(pool, np.sort(np.argsort(-sc, kind="stable")[:k]))
        report.generate_s += time.perf_counter() - t
        report.train_poses.extend(thetas.tolist())
        report.pools.append({"step": len(report.history), "n_samples": len(s),
                             "n_hit_samples": int(s.hit.sum()),
                             "generate_ms": s.stats.get("generate_ms")})
        return pool

    def do_validate(step):
        if not val_rays:
            return
        t = time.perf_counter()
        v = validate(model, val_thetas, val_rays, val_refs)
        v["step"] = int(step)
        report.validations.append(v)
        report.validate_s += time.perf_counter() - t

    def params_finite():
        return bool(np.isfinite(field.get_params()).all()) and \
            (afield is None or bool(np.isfinite(afield.get_params()).all()))

    def snapshot(step):
        st = field.state_dict()
        if not np.isfinite(st["params"]).all():
            return False
        ast = None
        if afield is not None:
            ast = afield.state_dict()
            if not np.isfinite(ast["params"]).all():
                return False
        snap["state"], snap["albedo_state"], snap["step"] = st, ast, step
        return True

    def recover(step, reason):
        if len(report.recoveries) >= cfg.max_recoveries:
            raise TrainingDivergedError(
                f"training diverged at step {step} ({reason}) after {len(report.recoveries)} "
                f"restores; last learning rate {field.config.optimizer.learning_rate:g}")
        field.load_state_dict(snap["state"])
        if ema is not None:
            ema[:] = snap["state"]["params"]
        lr = field.config.optimizer.learning_rate * cfg.divergence_lr_factor
        field.set_learning_rate(lr)
        if afield is not None:
            afield.load_state_dict(snap["albedo_state"])
            afield.set_learning_rate(afield.config.optimizer.learning_rate *
                                     cfg.divergence_lr_factor)
        msg = (f"nif_cl.train: {reason} at step {step}: restored the parameters of step "
               f"{snap['step']} and lowered the learning rate to {lr:g}")
        report.recoveries.append({"step": int(step), "reason": reason,
                                  "restored_step": int(snap["step"]), "learning_rate": lr})
        warnings.warn(msg, RuntimeWarning, stacklevel=3)
        if bar is not None:
            bar.write(msg)

    bar = None
    if cfg.progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=cfg.steps, desc="train", unit="step", file=sys.stderr,
                   dynamic_ncols=True)
    snap = {}
    ema = (field.get_params().astype(np.float64)
           if cfg.ema_decay is not None and cfg.steps > 0 else None)
    pool = new_pool() if cfg.steps > 0 else None
    snapshot(0)
    B = int(cfg.batch_size)
    try:
        for step in range(1, cfg.steps + 1):
            refresh = cfg.dataset.refresh_every
            if refresh and step > 1 and (step - 1) % refresh == 0:
                pool = new_pool()
            if n_hard and hard.n:
                idx = pool.batch_indices(B - n_hard) if B > n_hard else np.zeros(0, np.int64)
                hb = hard.arrays()
                hi = rng.integers(0, hard.n, n_hard)
                arrs = [np.concatenate([getattr(pool, k)[idx], hb[k][hi]])
                        for k in _HardBuffer.NAMES]
            else:
                idx = pool.batch_indices(B)
                arrs = [getattr(pool, k)[idx] for k in _HardBuffer.NAMES]
            ts = time.perf_counter()
            lr = field.learning_rate
            buf = field.enqueue_train_step(*[cla.to_device(q, a) for a in arrs])
            aterms = None
            if afield is not None and apool["hits"].size:
                ai = apool["hits"][arng.integers(0, apool["hits"].size, B)]
                aterms = Loss.read(afield.enqueue_train_step(
                    cla.to_device(q, pool.points[ai]), cla.to_device(q, pool.valid[ai]),
                    cla.to_device(q, pool.flags[ai]), cla.to_device(q, pool.targets[ai]),
                    a_labels))
            terms = Loss.read(buf)
            s = _read_log_vars(field)
            report.train_s += time.perf_counter() - ts
            report.n_samples_trained += B
            if ema is not None:
                d = cfg.ema_decay
                ema *= d
                ema += (1.0 - d) * field.get_params()
            entry = _entry(step, terms, s, lr)
            if aterms is not None:
                entry["L_albedo_field"] = float(aterms.L["albedo"])
                entry["finite"] = entry["finite"] and bool(aterms.finite)
            report.history.append(entry)
            if not terms.finite:
                recover(step, f"non-finite loss ({terms.total})")
            elif aterms is not None and not aterms.finite:
                recover(step, f"non-finite albedo-field loss ({aterms.total})")
            elif cfg.loss_limit is not None and abs(terms.total) > cfg.loss_limit:
                recover(step, f"loss {terms.total:.3g} above loss_limit {cfg.loss_limit:g}")
            if callback is not None and callback(step, model, entry) is False:
                report.stopped_early = True
                break
            if cfg.validate_every and (step % cfg.validate_every == 0 or step == cfg.steps):
                do_validate(step)
            ckpt = bool(cfg.checkpoint) and (step % cfg.checkpoint_every == 0 or
                                             step == cfg.steps)
            if step % cfg.snapshot_every == 0 or step == cfg.steps or ckpt:
                if not snapshot(step):
                    recover(step, "non-finite parameters")
                elif ckpt:
                    _write_checkpoint(model, cfg, report, step)
            if bar is not None:
                bar.update(1)
                if step % 10 == 0 or step == cfg.steps:
                    bar.set_postfix_str(_postfix(entry), refresh=False)
    finally:
        if bar is not None:
            bar.close()
    if cfg.steps and not params_finite():  # e.g. a callback broke them after the last check
        recover(len(report.history), "non-finite parameters at the end")
    if ema is not None and report.history and np.isfinite(ema).all():
        field.set_params(ema.astype(np.float32))
        if cfg.validate_every:
            do_validate(len(report.history))
    if report.stopped_early and cfg.validate_every:
        do_validate(len(report.history))
    report.wall_s = time.perf_counter() - t_wall
    report.samples_per_s = (report.n_samples_trained / report.train_s
                            if report.train_s > 0 else float("nan"))
    model.training = _training_info(cfg, report)
    if cfg.checkpoint and report.stopped_early and params_finite():
        _write_checkpoint(model, cfg, report, len(report.history))
    return report


def _postfix(e) -> str:
    parts = [f"loss={e['loss']:.4g}"]
    for t in TASKS:
        parts.append(f"{t[:3]}={e[f'L_{t}']:.3g}")
    parts.append("s=[" + ",".join(f"{e[f's_{t}']:.2f}" for t in TASKS) + "]")
    return " ".join(parts)


def _training_info(cfg, report) -> dict:
    fv = report.final_validation
    last = report.history[-1] if report.history else {}
    return {
        "steps": len(report.history),
        "train_config": cfg.to_dict(),
        "final_loss": last.get("loss"),
        "final_log_vars": {t: last.get(f"s_{t}") for t in TASKS} if last else None,
        "recoveries": report.recoveries,
        "n_train_poses": len(report.train_poses),
        "val_poses": report.val_poses,
        "validation": None if fv is None else {"step": fv["step"], "mean": fv["mean"],
                                                "all_miss_hit_accuracy":
                                                    fv["all_miss_hit_accuracy"]},
        "samples_per_s": report.samples_per_s,
        "device": report.device,
    }


def _write_checkpoint(model, cfg, report, step):
    """Save the model file (called right after the parameters passed the finite check)."""
    model.training = _training_info(cfg, report)
    model.training["checkpoint_step"] = int(step)
    model.save(cfg.checkpoint)


class _CallableModule(__import__("types").ModuleType):
    """The old module path ``nif_cl.train`` (nif_cl._compat) is also the public function
    :func:`nif_cl.train`; importing the old path binds ``nif_cl.train`` to this module, so
    calling the module calls :func:`train`."""

    def __call__(self, *args, **kwargs):
        return train(*args, **kwargs)


__import__("sys").modules[__name__].__class__ = _CallableModule
