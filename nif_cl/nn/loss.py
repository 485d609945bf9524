"""The multi-task loss with uncertainty weights (docs/design.md §12, paper §2.4): config, targets
layout and host glue.  The loss arithmetic itself runs inside the fused training kernel
(``cl/mlp.cl``, driven by :meth:`nif_cl.nn.network.Network.train_step`); its float64 twin is
:mod:`nif_cl.reference.loss`.

Tasks, in this order everywhere (``TASKS``; the ``s_i`` block, the loss-term buffer):

====  ==========  ================  =============================================  ========
 i    task        kind              per-sample loss ``l_i``                        counted
====  ==========  ================  =============================================  ========
 0    occlusion   classification    sigmoid BCE of the logit (stable form)          all
 1    distance    regression        log-MSE (``proposed``) or normalized MSE        hits
 2    normal      regression        ``1 - cos`` (both vectors normalized, safe eps) hits
 3    albedo      regression        mean over RGB of ``|sigmoid(z) - t|`` (L1)      hits
 4    material    classification    softmax cross-entropy                          hits
====  ==========  ================  =============================================  ========

``L_i = sum_s w_s l_i(s) / sum_s w_s`` over the samples the task counts on ("hits" are
samples with target ``hit > 0.5``; ``w_s`` is the optional per-sample weight, else 1).

Weighting (``LossConfig.weighting``):

* ``"uncertainty"`` (default, paper): ``total = sum_i p_i (k_i exp(-s_i) L_i + 0.5 s_i)``
  with ``k_i = 1`` for classification and ``0.5`` for regression, ``p_i`` the task
  priorities (``task_priorities``, default 1: the paper's loss); the ``s_i = log sigma_i^2``
  are trainable (group ``"loss_log_vars"``, initialized to ``init_log_vars``, default 0).
* ``"fixed"`` (LSNIF baseline): ``total = sum_i lambda_i L_i`` with ``lambda_i =
  fixed_weights[i]`` (default all 1); the ``s_i`` block still exists (same parameter
  layout for every variant) but gets gradient 0 and is not read.

Zero-count guard (a choice; the paper is silent): a task with no counted samples in the
batch (e.g. a batch without hits) contributes *nothing* to the total - neither ``L_i`` nor
the ``0.5 s_i`` regularizer - and its ``s_i`` gets gradient 0, so empty batches do not
drift the learned weights.

Distance (``LossConfig.distance_loss``, ``"auto"`` follows the network's distance head):

* ``"log_mse"`` (auto with the ReLU head, ``proposed``): ``(log(d+eps) - log(D+eps))^2``,
  ``eps = distance_eps`` (default 1e-3 rest-cube units, ~1/30 of a voxel at ``R=32``:
  relative error matters above it, absolute below);
* ``"mse"`` (auto with the sigmoid head, LSNIF baseline): ``((d - D) / max_distance)^2``,
  i.e. with ``d = max_distance * sigmoid(z)`` exactly ``(sigmoid(z) - D/max_distance)^2``;
  with the sigmoid head the target is clamped to ``[0, max_distance]``.

Targets layout (the dataset code conforms to it):

* ``targets (N, 8) float32`` = ``[hit, distance, nx, ny, nz, r, g, b]``: ``hit`` is the
  occlusion target (0 or 1; ``> 0.5`` marks a hit), ``distance >= 0`` in the units of the
  network's distance head (rest-cube units by default), the normal need not be unit (it is
  normalized in the loss), albedo in ``[0, 1]``.  On a miss columns 1..7 are *not read*
  (any value, also NaN/inf, e.g. ``distance = inf`` for a miss).
* ``labels (N,) int32`` material ids in ``[0, M)`` (not read on a miss, e.g. -1).
* optional ``weights (N,) float32 >= 0``, per-sample weights.

Bad samples: a sample with a non-finite *used* value (any input column the MLP reads, the
hit target, on a hit any of columns 1..7, the weight), a negative weight, on a hit a
negative distance or a label outside ``[0, M)`` is *bad*: it is excluded from the counts,
the loss sums and the gradients (its ``d_inputs`` row is written as zeros), and counted.
Whenever a batch has a bad sample or a non-finite gradient entry, the flag in the loss
buffer is set and the total there is written as NaN, so anything that checks the loss
value (the optimizer's guard) sees it.

Loss buffer (``loss_out``, float32, ``LOSS_OUT_SIZE`` entries, written by the training
step without a host round trip): see ``LOSS_OUT`` for the index of each entry; index 0 is
the total, so the buffer can be passed where "the loss value as a device scalar" is wanted.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from ..config import Config

__all__ = [
    "TASKS",
    "CLASSIFICATION",
    "REGRESSION",
    "TARGET_COLUMNS",
    "N_TARGET_COLUMNS",
    "TARGET_SLICES",
    "OUTPUT_COLUMNS",
    "N_HEAD_COLUMNS",
    "output_columns",
    "n_output_columns",
    "LOSS_OUT",
    "LOSS_OUT_SIZE",
    "ParamBlock",
    "LossConfig",
    "LossTerms",
    "Loss",
    "pack_targets",
    "check_targets",
]

TASKS = ("occlusion", "distance", "normal", "albedo", "material")
#: k_i of the uncertainty weighting: 1 for classification, 0.5 for regression (cl/loss.h)
_KIND = (1.0, 0.5, 0.5, 0.5, 1.0)
CLASSIFICATION = ("occlusion", "material")
REGRESSION = ("distance", "normal", "albedo")
TARGET_COLUMNS = ("hit", "distance", "nx", "ny", "nz", "r", "g", "b")
N_TARGET_COLUMNS = len(TARGET_COLUMNS)
#: The target row's fields: name -> column index or slice (the material label is separate).
TARGET_SLICES = {"hit": 0, "distance": 1, "normal": slice(2, 5), "albedo": slice(5, 8)}
assert [TARGET_COLUMNS[c] if isinstance(c, int) else TARGET_COLUMNS[c][0]
        for c in TARGET_SLICES.values()] == ["hit", "distance", "nx", "r"]

#: The network's output row, one head per task in TASKS order: the raw ``z_out`` the loss
#: reads and the inference kernel's ``outputs`` (after the head activations, see
#: :mod:`nif_cl.nn.network`) share these columns.  name -> column index for a one-column
#: head (so ``out[:, OUTPUT_COLUMNS["distance"]]`` is an ``(N,)`` array) or slice.  The
#: material logits are the last ``n_materials`` columns, open-ended here;
#: :func:`output_columns` gives the table with their closed slice and
#: :func:`n_output_columns` the row width ``N_HEAD_COLUMNS + n_materials``.  The kernels
#: (``cl/mlp.cl``, ``cl/query.cl``) use the same offsets written out (``N_OUT = 8 + MLP_M``;
#: only ``MLP_M`` is a define), so this table must not change without them.
OUTPUT_COLUMNS = {
    "occlusion": 0,              # logit; p(hit) = sigmoid after inference
    "distance": 1,               # raw; relu(z) or max_distance·sigmoid(z) after inference
    "normal": slice(2, 5),       # raw xyz; unit vector after inference
    "albedo": slice(5, 8),       # raw; sigmoid RGB after inference
    "material": slice(8, None),  # the n_materials raw logits
}
#: Output columns before the material logits (8).
N_HEAD_COLUMNS = OUTPUT_COLUMNS["material"].start
assert tuple(OUTPUT_COLUMNS) == TASKS


def n_output_columns(n_materials: int) -> int:
    """Width of the network's output row: ``N_HEAD_COLUMNS + n_materials``."""
    return N_HEAD_COLUMNS + int(n_materials)


def output_columns(n_materials: int) -> dict:
    """:data:`OUTPUT_COLUMNS` with the material logits' slice closed at
    ``n_output_columns(n_materials)``."""
    cols = dict(OUTPUT_COLUMNS)
    cols["material"] = slice(N_HEAD_COLUMNS, n_output_columns(n_materials))
    return cols

#: Index of every entry of the loss buffer written by the training step.
LOSS_OUT = {
    "total": 0,             # sum of the task terms; NaN when "flag" is set
    "L_occlusion": 1,       # task means L_i, in TASKS order (1..5)
    "L_distance": 2,
    "L_normal": 3,
    "L_albedo": 4,
    "L_material": 5,
    "term_occlusion": 6,    # each task's contribution to the total (6..10)
    "term_distance": 7,
    "term_normal": 8,
    "term_albedo": 9,
    "term_material": 10,
    "sum_w": 11,            # weight sum (= count without weights) over good samples
    "sum_w_hit": 12,        # ... over good hit samples
    "n_bad_samples": 13,    # samples excluded as bad
    "n_nonfinite_grads": 14,  # non-finite gradient entries (MLP block and s_i)
    "flag": 15,             # 1.0 when n_bad_samples or n_nonfinite_grads > 0 or total not finite
}
LOSS_OUT_SIZE = 16

_WEIGHTINGS = ("uncertainty", "fixed")
_DIST_LOSSES = ("auto", "log_mse", "mse")


class ParamBlock(NamedTuple):
    """One named block of a component's parameters: ``offset`` is relative to the
    component's own start in the flat ``params`` buffer; ``group`` names the optimizer
    group (e.g. ``"mlp_weights"``, ``"loss_log_vars"``)."""

    name: str
    offset: int
    size: int
    group: str


def _finite_float(name, v):
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {v!r}") from None
    if not math.isfinite(f):
        raise ValueError(f"{name} must be finite, got {v!r}")
    return f


@dataclass(frozen=True)
class LossConfig(Config):
    """Multi-task loss configuration (defaults = the paper's ``proposed`` loss).

    weighting:      ``"uncertainty"`` (learned ``s_i``) or ``"fixed"`` (LSNIF baseline).
    distance_loss:  ``"auto"`` (log-MSE with a ReLU distance head, normalized MSE with a
                    sigmoid head), ``"log_mse"`` or ``"mse"``.
    distance_eps:   epsilon of the log-MSE, in distance units (default 1e-3).
    normal_eps:     ``e`` in ``n / sqrt(|n|^2 + e^2)`` (default 1e-6; keeps the normal
                    loss smooth and finite at ``n = 0``).
    fixed_weights:  ``lambda_i`` for ``weighting="fixed"``, in TASKS order (default 1s).
    init_log_vars:  initial ``s_i`` (default 0, i.e. ``sigma_i = 1``).
    task_priorities: ``p_i`` of ``weighting="uncertainty"``, in TASKS order (default 1s, the
                    paper's loss): each task's whole term ``k_i exp(-s_i) L_i + 0.5 s_i`` is
                    multiplied by ``p_i``.  A constant factor on ``L_i`` alone cancels
                    once ``s_i`` has adapted (the learned weight is ``1 / (2 L_i)`` whatever
                    the factor); ``p_i`` does not: at the optimum the task's weight is
                    ``p_i / (2 L_i)``.  Preset version 3 raises the albedo's to 4 (README
                    "Accuracy work").  Not read with ``weighting="fixed"``.
    loss_floors:    ``L_floor,i >= 0`` of ``weighting="uncertainty"``, in TASKS order
                    (default 0s: none, the paper's loss): the weight uses
                    ``max(s_i, log(2 k_i L_floor,i))`` in place of ``s_i`` (in both the
                    weight and the regularizer), so a task whose loss goes to 0 (a mesh of
                    one colour: albedo L1 ~1e-4) weighs at most ``p_i / (2 L_floor,i)``
                    instead of growing without bound; below the floor ``s_i`` gets gradient
                    0 and stays.  Not read with ``weighting="fixed"``.

    Dicts and JSON: :class:`nif_cl.config.Config` (no type tag; the two tuples as lists).
    """

    weighting: str = "uncertainty"
    distance_loss: str = "auto"
    distance_eps: float = 1e-3
    normal_eps: float = 1e-6
    fixed_weights: tuple = (1.0, 1.0, 1.0, 1.0, 1.0)
    init_log_vars: tuple = (0.0, 0.0, 0.0, 0.0, 0.0)
    task_priorities: tuple = (1.0, 1.0, 1.0, 1.0, 1.0)
    loss_floors: tuple = (0.0, 0.0, 0.0, 0.0, 0.0)

    def __post_init__(self):
        if self.weighting not in _WEIGHTINGS:
            raise ValueError(f"LossConfig.weighting must be one of {_WEIGHTINGS}, got {self.weighting!r}")
        if self.distance_loss not in _DIST_LOSSES:
            raise ValueError(f"LossConfig.distance_loss must be one of {_DIST_LOSSES}, got {self.distance_loss!r}")
        de = _finite_float("LossConfig.distance_eps", self.distance_eps)
        if de <= 0:
            raise ValueError(f"LossConfig.distance_eps must be > 0, got {self.distance_eps!r}")
        ne = _finite_float("LossConfig.normal_eps", self.normal_eps)
        if ne <= 0:
            raise ValueError(f"LossConfig.normal_eps must be > 0, got {self.normal_eps!r}")
        object.__setattr__(self, "distance_eps", de)
        object.__setattr__(self, "normal_eps", ne)
        for name in ("fixed_weights", "init_log_vars", "task_priorities", "loss_floors"):
            v = getattr(self, name)
            if np.isscalar(v):
                v = (v,) * 5
            v = tuple(_finite_float(f"LossConfig.{name}", x) for x in v)
            if len(v) != 5:
                raise ValueError(f"LossConfig.{name} needs 5 values (one per task {TASKS}), got {len(v)}")
            object.__setattr__(self, name, v)
        if any(x < 0 for x in self.fixed_weights):
            raise ValueError(f"LossConfig.fixed_weights must be >= 0, got {self.fixed_weights}")
        if any(x <= 0 for x in self.task_priorities):
            raise ValueError(f"LossConfig.task_priorities must be > 0, got {self.task_priorities}")
        if any(x < 0 for x in self.loss_floors):
            raise ValueError(f"LossConfig.loss_floors must be >= 0, got {self.loss_floors}")

    def resolved_distance_loss(self, distance_activation: str) -> str:
        """``"log_mse"`` or ``"mse"`` for a network whose distance head is
        ``distance_activation``."""
        if self.distance_loss != "auto":
            return self.distance_loss
        return "log_mse" if distance_activation == "relu" else "mse"

    @classmethod
    def baseline(cls) -> "LossConfig":
        """LSNIF's loss: fixed equal weights (pair with a sigmoid distance head)."""
        return cls(weighting="fixed")


@dataclass(frozen=True)
class LossTerms:
    """The loss buffer, read back on the host."""

    total: float
    L: dict = field(default_factory=dict)      # task -> mean L_i
    terms: dict = field(default_factory=dict)  # task -> contribution to the total
    sum_w: float = 0.0
    sum_w_hit: float = 0.0
    n_bad_samples: int = 0
    n_nonfinite_grads: int = 0
    flag: bool = False

    @property
    def finite(self) -> bool:
        return not self.flag and math.isfinite(self.total)

    @classmethod
    def from_array(cls, a) -> "LossTerms":
        a = np.asarray(a, dtype=np.float64).ravel()
        if a.size < LOSS_OUT_SIZE:
            raise ValueError(f"loss buffer has {a.size} entries, expected {LOSS_OUT_SIZE}")
        return cls(
            total=float(a[0]),
            L={t: float(a[1 + i]) for i, t in enumerate(TASKS)},
            terms={t: float(a[6 + i]) for i, t in enumerate(TASKS)},
            sum_w=float(a[11]),
            sum_w_hit=float(a[12]),
            n_bad_samples=int(a[13]),
            n_nonfinite_grads=int(a[14]),
            flag=bool(a[15] != 0),
        )


class Loss:
    """The loss component: 5 trainable log-variances ``s_i`` (one block, group
    ``"loss_log_vars"``) and the kernel specialization for the fused training step."""

    n_params = 5

    def __init__(self, config: LossConfig | None = None):
        if config is None:
            config = LossConfig()
        if not isinstance(config, LossConfig):
            raise TypeError(f"expected a LossConfig, got {type(config).__name__}")
        self.config = config

    @property
    def param_blocks(self) -> tuple:
        return (ParamBlock("loss.log_vars", 0, 5, "loss_log_vars"),)

    def init_params(self, rng=None) -> np.ndarray:
        """Initial ``s_i`` (``config.init_log_vars``; deterministic, ``rng`` unused)."""
        return np.asarray(self.config.init_log_vars, dtype=np.float32)

    def defines(self, net_config) -> dict:
        """``-D`` defines of ``cl/mlp.cl``'s training kernels for this loss."""
        c = self.config
        d = {
            "LOSS_WEIGHTING": 0 if c.weighting == "uncertainty" else 1,
            "LOSS_DIST": 0 if c.resolved_distance_loss(net_config.distance_activation) == "log_mse" else 1,
            "LOSS_DIST_EPS": float(c.distance_eps),
            "LOSS_NORMAL_EPS": float(c.normal_eps),
        }
        for i, w in enumerate(c.fixed_weights):
            d[f"LOSS_FIXED_W{i}"] = float(w)
        for i, p in enumerate(c.task_priorities):
            d[f"LOSS_PRIO{i}"] = float(p)
        for i, f in enumerate(c.loss_floors):
            if f > 0:    # s_i >= log(2 k_i L_floor); else the header's -FLT_MAX (no floor)
                d[f"LOSS_SMIN{i}"] = float(math.log(2.0 * _KIND[i] * f))
        # priorities or floors in use: their code path; else the paper's loss compiled as it
        # was before they existed (cl/loss.h, LOSS_EXTRAS: the same value, other rounding)
        d["LOSS_EXTRAS"] = int(any(p != 1.0 for p in c.task_priorities) or
                               any(f > 0 for f in c.loss_floors))
        return d

    @staticmethod
    def read(loss_out) -> LossTerms:
        """Read a loss buffer (``pyopencl.array.Array`` or host array) into
        :class:`LossTerms` (one device->host copy)."""
        a = loss_out.get() if hasattr(loss_out, "get") else loss_out
        return LossTerms.from_array(a)

    def __repr__(self):
        return f"Loss({self.config!r})"


def pack_targets(hit, distance=None, normal=None, albedo=None) -> np.ndarray:
    """Build the ``(N, 8) float32`` targets matrix from its parts (missing parts are 0)."""
    hit = np.asarray(hit, dtype=np.float32).reshape(-1)
    n = hit.size
    t = np.zeros((n, N_TARGET_COLUMNS), np.float32)
    t[:, 0] = hit
    if distance is not None:
        t[:, 1] = np.asarray(distance, dtype=np.float32).reshape(n)
    if normal is not None:
        t[:, 2:5] = np.asarray(normal, dtype=np.float32).reshape(n, 3)
    if albedo is not None:
        t[:, 5:8] = np.asarray(albedo, dtype=np.float32).reshape(n, 3)
    return t


def check_targets(targets, labels, n_materials: int, weights=None) -> None:
    """Host-side validation of targets/labels/weights (shapes, dtypes and values), raising
    ValueError naming the first problem.  The kernel flags the same problems on device data
    (see "Bad samples"); this is the clear error for host data."""
    t = np.asarray(targets)
    if t.ndim != 2 or t.shape[1] != N_TARGET_COLUMNS:
        raise ValueError(f"targets must be (N, {N_TARGET_COLUMNS}) {list(TARGET_COLUMNS)}, got shape {t.shape}")
    n = t.shape[0]
    lab = np.asarray(labels)
    if lab.shape != (n,):
        raise ValueError(f"labels must be ({n},) int32, got shape {lab.shape}")
    if not np.issubdtype(lab.dtype, np.integer):
        raise ValueError(f"labels must be integers, got dtype {lab.dtype}")
    hit0 = t[:, 0].astype(np.float64)
    if not np.isfinite(hit0).all():
        i = int(np.flatnonzero(~np.isfinite(hit0))[0])
        raise ValueError(f"targets[:, 0] (hit) has a non-finite value at row {i}")
    hit = hit0 > 0.5
    used = t[hit, 1:8].astype(np.float64)
    if not np.isfinite(used).all():
        i = int(np.flatnonzero(hit)[np.flatnonzero(~np.isfinite(used).all(1))[0]])
        raise ValueError(f"targets row {i} is a hit with a non-finite distance/normal/albedo")
    if (used[:, 0] < 0).any():
        i = int(np.flatnonzero(hit)[np.flatnonzero(used[:, 0] < 0)[0]])
        raise ValueError(f"targets row {i} is a hit with a negative distance {t[i, 1]}")
    lh = lab[hit]
    bad = (lh < 0) | (lh >= n_materials)
    if bad.any():
        i = int(np.flatnonzero(hit)[np.flatnonzero(bad)[0]])
        raise ValueError(f"labels[{i}] = {lab[i]} is outside [0, {n_materials}) on a hit")
    if weights is not None:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (n,):
            raise ValueError(f"weights must be ({n},), got shape {w.shape}")
        if not (np.isfinite(w) & (w >= 0)).all():
            i = int(np.flatnonzero(~(np.isfinite(w) & (w >= 0)))[0])
            raise ValueError(f"weights[{i}] = {w[i]} must be finite and >= 0")
