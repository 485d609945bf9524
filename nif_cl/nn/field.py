"""NeuralField: the whole trainable model (encoding ψ + fused MLP + multi-task loss + Adam)
over ONE flat parameter buffer, with host-friendly ``infer`` / ``train_step`` and a
device-buffer fast path (docs/design.md §9-§12).

Data flow of one sample (a query window of ``K`` segments, ``n_points = 2K`` rest points):

* ``points (N, n_points, 3)`` rest points → ψ (:mod:`nif_cl.nn.encoding`) into the input matrix
  columns ``[0, n_points·F_enc)`` (``F_enc = (2F+1)·L·Fdim``, ordered
  ``[point][gamma][level][feature]``); a point whose ``valid`` entry is False gives zero
  features and receives no gradient.
* with ``FieldConfig.midpoints`` the encoding also sees each segment's midpoint
  (``0.5·(entry + exit)`` in float32, appended after the ``n_points``; valid when both ends
  are), so ``n_points`` becomes ``n_encoded_points = 3K`` in the columns above.
* ``flags (N, n_flags)`` 0/1 (the K segment-validity flags; default all ones) → the next
  ``n_flags`` columns.  ``n_in = n_points·F_enc + n_flags``
  (:meth:`FieldConfig.resolved_network`).
* the fused MLP (:mod:`nif_cl.nn.network`) → heads; the loss (:mod:`nif_cl.nn.loss`) trains them.

Parameter buffer (:mod:`nif_cl.nn.params`): blocks ``"encoding"`` (hash tables, group
``"hash_tables"``), ``"mlp"`` (group ``"mlp_weights"``, plus ``"mlp_biases"`` with
``bias=True``), ``"loss"`` (the 5 ``s_i``, group ``"loss_log_vars"``), in that order, each
starting at a multiple of 16 floats.  ``n_params`` is the number of trainable floats (the sum
of the three blocks); the device buffer (``buffer_size = layout.n_params``) also holds the
< 16-float alignment gaps (always zero).  Initial values come from
``numpy.random.default_rng(seed)``, drawn block by block in layout order.

Outputs of :meth:`NeuralField.infer` (all float32; what the network's heads give, see
:mod:`nif_cl.nn.network`):

====================  =====  =============================================================
key                   shape  meaning
====================  =====  =============================================================
``occlusion``         (N,)   occlusion LOGIT, rebuilt on the host as ``log p - log1p(-p)``
                             (float64) from the kernel's float32 probability ``p``; exact to
                             float32 rounding of ``p``, saturating at the float32 sigmoid's
                             range ``[-88.72, 16.64]`` (``p = 0`` / ``p = 1``).  Threshold at 0.
``hit_probability``   (N,)   ``p = sigmoid(logit)`` as the kernel wrote it.
``distance``          (N,)   post-activation: ``relu(z)`` or ``max_distance·sigmoid(z)``.
``normal``            (N,3)  unit vector (``z/|z|``; a zero vector stays zero).  Not raw.
``albedo``            (N,3)  post-sigmoid RGB in ``[0,1]``.
``material_logits``   (N,M)  RAW logits (softmax them for probabilities).
``material``          (N,)   int32 argmax of the logits (first maximum).
====================  =====  =============================================================

Training (:meth:`NeuralField.train_step`): one step = zero ``grads`` → ψ forward → flags →
fused MLP forward + loss + backward (MLP and ``s_i`` gradients, ``d_inputs``) → ψ backward
(hash-table gradients) → guarded Adam step → read the loss buffer (one sync).  The whole
batch is one step (the loss is a batch mean, so it is not chunked).

* **Non-finite values.**  Host inputs are validated first and a problem raises ValueError
  naming it: a non-finite point in a *valid* slot (invalid slots are zeroed, so they may hold
  anything, NaN included), flags not 0/1, bad targets/labels/weights
  (:func:`nif_cl.nn.loss.check_targets`).  A non-finite loss or gradient that arises on the
  device (e.g. a diverging learning rate) makes Adam's device guard SKIP the update: the
  parameters and moments are not touched, :attr:`last_step_finite` is False and
  :attr:`skipped_steps` counts it.  Device inputs given to the fast path are not scanned on
  the host; the kernels flag bad samples and the guard skips.
* **Learning rate.**  The :class:`~nif_cl.nn.optim.OptimizerConfig` schedule is honoured:
  step ``k`` (0-based count of train steps, skipped ones included) uses
  ``config.optimizer.lr_at(k)``.  :meth:`set_learning_rate` replaces the base rate from the
  next step on (the schedule keeps applying to it).
* **Determinism.**  Same seed, same inputs, same device → bit-identical parameters.  The MLP
  reduces its per-work-group partial gradients in a fixed order; the encoding backward is
  forced to the ``"private"`` mode (per-compute-unit tables summed in order) on CPU devices
  when its config says ``"auto"`` (the atomic mode's summation order depends on thread
  timing).  On non-CPU devices ``"auto"`` resolves to ``"atomic"`` and training is then
  deterministic only up to float32 summation order; :attr:`deterministic` says which.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from .. import runtime
from ..config import Config
from .prior import MAX_PRIOR_RESOLUTION, DistancePrior
from .encoding import Encoding, EncodingConfig
from .loss import LOSS_OUT_SIZE, TASKS, Loss, LossConfig, LossTerms, check_targets, output_columns
from .network import Network, NetworkConfig
from .optim import Adam, OptimizerConfig
from .params import ParameterLayout, allocate_parameters

__all__ = ["FieldConfig", "NeuralField", "StepTerms", "LOGIT_RANGE"]

#: The float32 sigmoid ``1/(1+exp(-z))`` is 0 below z = -88.72 and rounds to 1 above
#: z = 16.64 (= log(2^24)); rebuilt logits are clipped to this range.
LOGIT_RANGE = (-88.72, 16.64)
_FORMAT = "nif_cl.NeuralField"
_VERSION = 1


def _is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


@dataclass(frozen=True)
class FieldConfig(Config):
    """Configuration of a :class:`NeuralField`.

    encoding:     :class:`~nif_cl.nn.encoding.EncodingConfig` (paper defaults).
    network:      :class:`~nif_cl.nn.network.NetworkConfig`, or None (default) to derive it:
                  ``NetworkConfig(n_in=n_points·F_enc + n_flags, width, hidden_layers,
                  n_materials)``.  A given network must have exactly that ``n_in``.
    loss:         :class:`~nif_cl.nn.loss.LossConfig`.
    optimizer:    :class:`~nif_cl.nn.optim.OptimizerConfig`.
    n_points:     encoder points per sample (``2K`` for a window of ``K`` segments; >= 1).
    n_flags:      extra 0/1 input columns (the ``K`` segment-validity flags; >= 0).
    width, hidden_layers, n_materials: used only when ``network`` is None.
    midpoints:    also encode the midpoint of each consecutive pair of points (a window
                  segment's entry and exit: ``n_points`` must be even), appended after the
                  given points, valid when both ends are (default False).  The samples keep
                  their ``n_points`` points; the field computes the midpoints on the device
                  (``cl/encoding.cl: window_midpoints``) in training and inference alike.
                  ``n_in`` grows by ``n_points/2 · F_enc``.
    prior_resolution: 0 (default: none) or ``Rp`` in ``[1, 512]``: a distance prior
                  (:mod:`nif_cl.nn.prior`), a dense ``(Rp+1)^3`` grid of values stored as
                  parameter block ``"prior"`` (never trained), sampled trilinearly at each
                  encoded point into one more input column per point, after the flags:
                  ``n_in`` grows by ``n_encoded_points``.  The model fills it with the rest
                  mesh's clamped signed distance (:func:`NeuralField.set_prior`).

    Dicts and JSON: :class:`nif_cl.config.Config`, tagged ``"otype": "NeuralField"``; the
    four component configs nest as their own dicts (``network`` may be None).
    """

    TYPE = "NeuralField"

    encoding: EncodingConfig = field(default_factory=EncodingConfig)
    network: NetworkConfig | None = None
    loss: LossConfig = field(default_factory=LossConfig)
    optimizer: OptimizerConfig = field(default_factory=OptimizerConfig)
    n_points: int = 2
    n_flags: int = 1
    width: int = 64
    hidden_layers: int = 3
    n_materials: int = 1
    midpoints: bool = False
    prior_resolution: int = 0

    def __post_init__(self):
        for name, typ in (("encoding", EncodingConfig), ("loss", LossConfig),
                          ("optimizer", OptimizerConfig)):
            if not isinstance(getattr(self, name), typ):
                raise ValueError(f"FieldConfig.{name} must be a {typ.__name__}, "
                                 f"got {type(getattr(self, name)).__name__}")
        if self.network is not None and not isinstance(self.network, NetworkConfig):
            raise ValueError(f"FieldConfig.network must be a NetworkConfig or None, "
                             f"got {type(self.network).__name__}")
        for name, lo, hi in (("n_points", 1, 1024), ("n_flags", 0, 1024)):
            v = getattr(self, name)
            if not _is_int(v) or not lo <= int(v) <= hi:
                raise ValueError(f"FieldConfig.{name} must be an integer in [{lo}, {hi}], got {v!r}")
            object.__setattr__(self, name, int(v))
        for name in ("width", "hidden_layers", "n_materials"):
            v = getattr(self, name)
            if not _is_int(v):
                raise ValueError(f"FieldConfig.{name} must be an integer, got {v!r}")
            object.__setattr__(self, name, int(v))
        if not isinstance(self.midpoints, (bool, np.bool_)):
            raise ValueError(f"FieldConfig.midpoints must be True or False, got "
                             f"{self.midpoints!r}")
        object.__setattr__(self, "midpoints", bool(self.midpoints))
        v = self.prior_resolution
        if not _is_int(v) or not (int(v) == 0 or 1 <= int(v) <= MAX_PRIOR_RESOLUTION):
            raise ValueError(f"FieldConfig.prior_resolution must be 0 (no prior) or an integer "
                             f"in [1, {MAX_PRIOR_RESOLUTION}], got {v!r}")
        object.__setattr__(self, "prior_resolution", int(v))
        if self.midpoints and self.n_points % 2:
            raise ValueError(f"FieldConfig.midpoints needs an even n_points (pairs of segment "
                             f"ends), got n_points = {self.n_points}")
        self.resolved_network()  # raises ValueError on any inconsistency

    def with_midpoints(self, on: bool = True) -> "FieldConfig":
        """This config with ``midpoints = on``; a given network's ``n_in`` follows (the
        presets' baselines give one)."""
        f = dataclasses.replace(self, network=None, midpoints=bool(on))
        if self.network is None:
            return f
        return dataclasses.replace(f, network=dataclasses.replace(self.network, n_in=f.n_in))

    def with_albedo_priority(self, priority: float, floor: float | None = None) -> "FieldConfig":
        """This config with the albedo task's priority (``LossConfig.task_priorities``) set
        to ``priority`` and, when given, its loss floor (``LossConfig.loss_floors``) to
        ``floor``; the other tasks' stay as they are."""
        return self.with_task_priority("albedo", priority, floor)

    def with_task_priority(self, task: str, priority: float,
                           floor: float | None = None) -> "FieldConfig":
        """This config with ``task``'s (one of :data:`~nif_cl.nn.loss.TASKS`) priority
        (``LossConfig.task_priorities``) set to ``priority`` and, when given, its loss floor
        (``LossConfig.loss_floors``) to ``floor``; the other tasks' stay as they are."""
        i = TASKS.index(task)
        pr = list(self.loss.task_priorities)
        pr[i] = priority
        fl = list(self.loss.loss_floors)
        if floor is not None:
            fl[i] = floor
        return dataclasses.replace(self, loss=dataclasses.replace(
            self.loss, task_priorities=tuple(pr), loss_floors=tuple(fl)))

    @property
    def n_encoded_points(self) -> int:
        """Points the encoding sees per sample: ``n_points`` (+ ``n_points/2`` midpoints)."""
        return self.n_points + (self.n_points // 2 if self.midpoints else 0)

    @property
    def n_encoded(self) -> int:
        """Input columns written by the encoding: ``n_encoded_points · (2F+1)·L·Fdim``."""
        return self.encoding.n_output_dims(self.n_encoded_points)

    @property
    def n_prior(self) -> int:
        """Prior input columns: one per encoded point with ``prior_resolution``, else 0."""
        return self.n_encoded_points if self.prior_resolution else 0

    @property
    def n_in(self) -> int:
        return self.n_encoded + self.n_flags + self.n_prior

    def resolved_network(self) -> NetworkConfig:
        """The network actually built (``n_in = n_points·F_enc + n_flags``)."""
        if self.network is None:
            return NetworkConfig(n_in=self.n_in, width=self.width,
                                 hidden_layers=self.hidden_layers, n_materials=self.n_materials)
        if self.network.n_in != self.n_in:
            raise ValueError(f"FieldConfig.network.n_in = {self.network.n_in}, but the encoding "
                             f"gives {self.n_encoded_points}·"
                             f"{self.encoding.n_features_per_point} + "
                             f"{self.n_flags} flags = {self.n_in} input columns")
        return self.network


@dataclass(frozen=True)
class StepTerms(LossTerms):
    """:class:`~nif_cl.nn.loss.LossTerms` of a train step (computed with the parameters before
    the update) plus ``log_vars``: the learned ``s_i`` AFTER the update (TASKS order)."""

    log_vars: tuple = ()


class NeuralField:
    """Encoding + MLP + loss + Adam on one OpenCL queue (module docstring).

    ``NeuralField(config, queue=None, seed=0)``.  Attributes: ``config``, ``queue``,
    ``layout`` (:class:`~nif_cl.nn.params.ParameterLayout`), ``n_params`` (trainable floats),
    ``nbytes`` (their float32 bytes), ``buffer_size`` (device buffer floats), the components
    ``encoding``, ``network``, ``loss``, ``optimizer`` and ``store`` (params/grads buffers).
    ``infer_chunk``: samples per inference launch (default 65536; any N works).
    """

    DEFAULT_INFER_CHUNK = 65536

    def __init__(self, config: FieldConfig | None = None, queue=None, seed: int = 0,
                 infer_chunk: int | None = None):
        import pyopencl as cl

        if config is None:
            config = FieldConfig()
        if not isinstance(config, FieldConfig):
            raise TypeError(f"config must be a FieldConfig, got {type(config).__name__}")
        if not _is_int(seed) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        self.config = config
        self.seed = int(seed)
        self.queue = runtime.get_queue(queue)
        if self.queue.properties & cl.command_queue_properties.OUT_OF_ORDER_EXEC_MODE_ENABLE:
            raise ValueError("NeuralField needs an in-order command queue (its kernels rely on "
                             "queue order, not events)")
        self.info = runtime.device_info(self.queue)
        chunk = self.DEFAULT_INFER_CHUNK if infer_chunk is None else infer_chunk
        if not _is_int(chunk) or chunk < 1:
            raise ValueError(f"infer_chunk must be a positive integer, got {infer_chunk!r}")
        self.infer_chunk = int(chunk)

        self.network_config = config.resolved_network()
        self.encoding = Encoding(config.encoding, self.queue)
        self.network = Network(self.network_config, self.queue)
        self.loss = Loss(config.loss)
        lay = ParameterLayout()
        lay.add_component("encoding", self.encoding)
        lay.add_component("mlp", self.network)
        lay.add_component("loss", self.loss)
        comps = {"encoding": self.encoding, "mlp": self.network, "loss": self.loss}
        # the distance prior comes last and draws nothing: the other blocks' offsets and
        # initial values are those of the field without it
        self.prior = None
        if config.prior_resolution:
            self.prior = DistancePrior(config.prior_resolution, self.queue)
            lay.add_component("prior", self.prior)
            comps["prior"] = self.prior
        self.layout = lay
        self.store = allocate_parameters(lay, comps, np.random.default_rng(self.seed), self.queue)
        self.optimizer = Adam(config.optimizer, self.store)
        self._off_enc = lay["encoding"].offset
        self._off_mlp = lay["mlp"].offset
        self._off_loss = lay["loss"].offset
        self._off_prior = lay["prior"].offset if self.prior is not None else None
        if config.encoding.grad_mode == "auto" and self.info.is_cpu:
            self.grad_mode = "private"
        else:
            self.grad_mode = self.encoding.grad_mode
        self._bufs = {}
        self._loss_out = None
        self._mid = None      # midpoint scratch (grown, never shrunk)
        # float16 tables (EncodingConfig.table_dtype): the query copy of the float32 tables,
        # remade by _query_tables whenever they changed since (train step, set_params): each
        # change bumps _tables_gen (_tables_changed), and the copy remembers the generation
        # it was made from
        self._tables16 = None
        self._tables_gen = 0
        self._tables16_gen = -1
        import threading

        self._tables16_lock = threading.Lock()

    # -------------------------------------------------------------- sizes
    @property
    def n_params(self) -> int:
        """Trainable floats: hash tables + MLP + the 5 ``s_i`` (no alignment gaps)."""
        return sum(b.size for b in self.layout)

    @property
    def buffer_size(self) -> int:
        """Floats in the device ``params`` buffer (blocks + alignment gaps)."""
        return self.layout.n_params

    @property
    def nbytes(self) -> int:
        """Model bytes: the parameters as queries read them, ``4 · n_params`` with float32
        tables; float16 tables (``EncodingConfig.table_dtype``) count 2 bytes a value (the
        float32 training copy, like the gradients and Adam's moments, is not counted)."""
        return int(sum(self.nbytes_breakdown().values()))

    def nbytes_breakdown(self) -> dict:
        """``{"hash_grid", "mlp", "loss"}`` (and ``"prior"``) bytes; they sum to
        :attr:`nbytes`."""
        b = {"hash_grid": self.config.encoding.table_nbytes,
             "mlp": 4 * self.layout["mlp"].size,
             "loss": 4 * self.layout["loss"].size}
        if self.prior is not None:
            b["prior"] = 4 * self.layout["prior"].size
        return b

    @property
    def table_dtype(self) -> str:
        """``"float32"`` or ``"float16"``: the tables the queries read."""
        return self.config.encoding.table_dtype

    @property
    def deterministic(self) -> bool:
        """True when training is bit-reproducible on this device (module docstring)."""
        return self.grad_mode == "private"

    @property
    def n_in(self) -> int:
        return self.network_config.n_in

    # -------------------------------------------------------------- optimizer state
    @property
    def step(self) -> int:
        """Train steps taken (applied or skipped)."""
        return self.optimizer.step_count

    @property
    def last_step_finite(self) -> bool:
        """False when the latest train step was skipped for a non-finite loss/gradient
        (reads a device flag: a sync).  True before any step."""
        return self.optimizer.last_step_was_finite()

    @property
    def skipped_steps(self) -> int:
        """Train steps skipped by the non-finite guard (a sync)."""
        return self.optimizer.skipped_steps

    @property
    def learning_rate(self) -> float:
        """The learning rate the next step will use (schedule included)."""
        return self.optimizer.current_lr

    def set_optimizer(self, opt) -> None:
        """Replace the :class:`~nif_cl.nn.optim.OptimizerConfig` (learning rate and schedule)
        from the next step on; the Adam moments and step counter stay."""
        from .optim import OptimizerConfig

        if not isinstance(opt, OptimizerConfig):
            raise TypeError(f"expected an OptimizerConfig, got {type(opt).__name__}")
        self.config = dataclasses.replace(self.config, optimizer=opt)
        self.optimizer.config = opt

    def set_learning_rate(self, lr: float) -> None:
        """Replace the base learning rate from the next step on (schedule still applied)."""
        opt = dataclasses.replace(self.config.optimizer, learning_rate=lr)  # validates
        self.config = dataclasses.replace(self.config, optimizer=opt)
        self.optimizer.config = opt

    # -------------------------------------------------------------- params
    def get_params(self) -> np.ndarray:
        """Host float32 copy of the whole flat buffer (``buffer_size`` floats; block offsets
        in :attr:`layout`)."""
        return self.store.params.get(queue=self.queue).copy()

    def set_params(self, a) -> None:
        """Overwrite the flat buffer (``buffer_size`` finite floats; gaps are zeroed)."""
        a = np.ascontiguousarray(a, dtype=np.float32).reshape(-1)
        if a.size != self.buffer_size:
            raise ValueError(f"params must have {self.buffer_size} floats (layout.n_params), "
                             f"got {a.size}")
        if not np.all(np.isfinite(a)):
            i = int(np.flatnonzero(~np.isfinite(a))[0])
            raise ValueError(f"params[{i}] = {a[i]} is not finite")
        a = a.copy()
        a[~self._block_mask()] = 0.0
        self.store.set_all(a)
        self._tables_changed()

    def query_params(self) -> np.ndarray:
        """Host float32 copy of the flat buffer as the queries use it: :meth:`get_params`,
        with the tables rounded to float16 (:func:`~nif_cl.nn.encoding.round_tables_half`)
        when :attr:`table_dtype` is ``"float16"`` (what the NumPy twins are given)."""
        from .encoding import round_tables_half

        p = self.get_params()
        if self.table_dtype == "float16":
            b = self.layout["encoding"]
            p[b.offset:b.end] = round_tables_half(p[b.offset:b.end])
        return p

    def _tables_changed(self):
        """The float32 tables changed (their update is enqueued): the float16 copy is stale.
        Bumped after the change, so a copy whose conversion was enqueued before it (in-order
        queue) was made from the old tables and is remade; one enqueued after it saw them."""
        with self._tables16_lock:
            self._tables_gen += 1

    def _query_tables(self):
        """``(buffer, offset)`` of the tables the inference path reads: the float32 block, or
        the float16 copy (remade here, waiting for it, when the float32 tables changed)."""
        if self.table_dtype != "float16":
            return self.store.params, self._off_enc
        with self._tables16_lock:
            gen = self._tables_gen
            if self._tables16_gen != gen or self._tables16 is None:
                self._tables16 = self.encoding.to_half(self.store.params, self._off_enc,
                                                       self._tables16)
                self._tables16_gen = gen
            return self._tables16, 0

    def _block_mask(self):
        m = np.zeros(self.buffer_size, bool)
        for b in self.layout:
            m[b.offset:b.end] = True
        return m

    def get_block(self, name: str) -> np.ndarray:
        """Host copy of one block (``"encoding"``, ``"mlp"`` or ``"loss"``)."""
        return self.store.get(name)

    @property
    def log_vars(self) -> np.ndarray:
        """The learned ``s_i`` (5,), in :data:`nif_cl.nn.loss.TASKS` order."""
        return self.store.get("loss")

    def state_dict(self) -> dict:
        """Everything needed to resume: config, layout, seed, params, Adam moments/counters,
        step (numpy arrays and JSON-able values)."""
        return {
            "format": _FORMAT,
            "version": _VERSION,
            "config": self.config.to_dict(),
            "layout": self.layout.to_dict(),
            "seed": self.seed,
            "step": self.step,
            "params": self.get_params(),
            "optimizer": self.optimizer.state_dict(),
        }

    def load_state_dict(self, d: dict) -> None:
        """Restore :meth:`state_dict` output.  The model (encoding, network, loss, n_points,
        n_flags) must match this field's; the optimizer config of THIS field is kept."""
        if d.get("format") != _FORMAT:
            raise ValueError(f"not a NeuralField state (format {d.get('format')!r})")
        if int(d.get("version", -1)) != _VERSION:
            raise ValueError(f"unsupported NeuralField state version {d.get('version')!r}")
        other = FieldConfig.from_dict(d["config"])
        mine = self.config
        for name in ("encoding", "loss", "n_points", "n_flags"):
            if getattr(other, name) != getattr(mine, name):
                raise ValueError(f"state was saved for a different model: {name} differs")
        if other.resolved_network() != mine.resolved_network():
            raise ValueError("state was saved for a different model: network differs")
        if ParameterLayout.from_dict(d["layout"]) != self.layout:
            raise ValueError("state was saved for a different parameter layout")
        opt = d["optimizer"]
        if int(opt["step_count"]) != int(d["step"]):
            raise ValueError(f"inconsistent state: step {d['step']} but optimizer step_count "
                             f"{opt['step_count']}")
        self.set_params(d["params"])
        self.optimizer.load_state_dict(opt)

    # -------------------------------------------------------------- host input checks
    def _host_batch(self, points, valid, flags):
        """Validate host inputs; returns float32 points (invalid slots zeroed), uint8
        valid (or None), uint8 flags (N, n_flags)."""
        c = self.config
        p = np.asarray(points)
        if p.ndim != 3 or p.shape[1:] != (c.n_points, 3):
            raise ValueError(f"points must be (N, {c.n_points}, 3), got shape {p.shape}")
        if not (np.issubdtype(p.dtype, np.floating) or np.issubdtype(p.dtype, np.integer)):
            raise ValueError(f"points must be numeric, got dtype {p.dtype}")
        n = p.shape[0]
        p = np.array(p, dtype=np.float32, order="C")
        v8 = None
        if valid is not None:
            v = np.asarray(valid)
            if v.shape != (n, c.n_points):
                raise ValueError(f"valid must be (N, n_points) = {(n, c.n_points)}, got {v.shape}")
            vb = v.astype(bool)
            p[~vb] = 0.0
            v8 = np.ascontiguousarray(vb, dtype=np.uint8)
        if not np.all(np.isfinite(p)):
            i = np.argwhere(~np.isfinite(p).all(axis=2))[0]
            raise ValueError(f"non-finite rest point in a valid slot (sample {i[0]}, point {i[1]})")
        k = c.n_flags
        if flags is None:
            f8 = np.ones((n, k), np.uint8)
        else:
            f = np.asarray(flags)
            if f.shape != (n, k):
                raise ValueError(f"flags must be (N, n_flags) = {(n, k)}, got {f.shape}")
            if f.dtype != bool:
                with np.errstate(invalid="ignore"):
                    ok = (f == 0) | (f == 1)
                if not np.all(ok):
                    i = np.argwhere(~ok)[0]
                    raise ValueError(f"flags must be 0 or 1, got {f[tuple(i)]!r} at {tuple(int(x) for x in i)}")
            f8 = np.ascontiguousarray(f.astype(bool), dtype=np.uint8)
        return p, v8, f8

    # -------------------------------------------------------------- device scratch
    def _scratch(self, kind, n):
        import pyopencl.array as cla

        key = (kind, n)
        b = self._bufs.get(key)
        if b is None:
            q, cols = self.queue, self.n_in
            if kind == "infer":
                m = self.network_config.n_out
                b = {"inputs": cla.empty(q, (n, cols), np.float32),
                     "outputs": cla.empty(q, (n, m), np.float32),
                     "material": cla.empty(q, n, np.int32),
                     "nonfinite": cla.empty(q, 1, np.int32)}
            else:
                b = {"inputs": cla.empty(q, (n, cols), np.float32),
                     "d_inputs": cla.empty(q, (n, cols), np.float32)}
            same = [k for k in self._bufs if k[0] == kind]
            if len(same) >= 2:  # keep at most two sizes per kind (full chunk + remainder)
                del self._bufs[same[0]]
            self._bufs[key] = b
        return b

    def _encoded_points(self, points, valid):
        """The DEVICE points (and valid) the encoding sees: ``points`` themselves, or with
        ``midpoints`` views of a pooled scratch holding them and their midpoints."""
        import pyopencl.array as cla

        if not self.config.midpoints:
            return points, valid
        n, p = int(points.shape[0]), int(points.shape[1])
        m = p + p // 2
        cap = 0 if self._mid is None else self._mid["cap"]
        if n > cap:
            cap = max(n, 2 * cap)
            self._mid = {"cap": cap, "points": cla.empty(self.queue, cap * m * 3, np.float32),
                         "valid": cla.empty(self.queue, cap * m, np.uint8)}
        pe = self._mid["points"][:n * m * 3].reshape(n, m, 3)
        ve = None if valid is None else self._mid["valid"][:n * m].reshape(n, m)
        self.encoding.window_midpoints(points, valid, pe, ve)
        return pe, ve

    def _enqueue_inputs(self, points, valid, flags, inputs, train=False):
        """Encode (and flag) into ``inputs``; returns the encoded points and valid.  Training
        reads the float32 tables, inference :meth:`_query_tables`."""
        pe, ve = self._encoded_points(points, valid)
        tab, off = (self.store.params, self._off_enc) if train else self._query_tables()
        self.encoding.forward(tab, off, pe, inputs, 0, ve)
        c = self.config
        if c.n_flags:
            self.encoding.write_flags(flags, inputs, c.n_encoded)
        if self.prior is not None:
            self.prior.forward(self.store.params, self._off_prior, pe, ve, inputs,
                               c.n_encoded + c.n_flags)
        return pe, ve

    def set_prior(self, values) -> None:
        """Write the distance prior's ``(Rp+1)^3`` values (an array of that many finite
        numbers, or of shape ``(Rp+1, Rp+1, Rp+1)`` indexed ``[x, y, z]``)."""
        if self.prior is None:
            raise ValueError("this field has no distance prior (FieldConfig.prior_resolution "
                             "is 0)")
        a = np.asarray(values, dtype=np.float64)
        s = self.config.prior_resolution + 1
        if a.shape == (s, s, s):
            a = a.transpose(2, 1, 0)            # [x, y, z] -> ix fastest
        elif a.shape != (s ** 3,):
            raise ValueError(f"prior values must be ({s}, {s}, {s}) or ({s ** 3},), got "
                             f"{a.shape}")
        if not np.isfinite(a).all():
            raise ValueError("prior values must be finite")
        self.store.set("prior", np.ascontiguousarray(a.ravel(), dtype=np.float32))

    # -------------------------------------------------------------- inference
    def enqueue_infer(self, points, valid=None, flags=None):
        """Fast path: enqueue ψ + flags + MLP inference on DEVICE arrays (no sync).

        ``points`` float32 ``(N, n_points, 3)``, ``valid`` uint8 ``(N, n_points)`` or None,
        ``flags`` uint8 ``(N, n_flags)`` (required when ``n_flags > 0``).  Not scanned for
        NaN on the host.  Returns the network's
        :class:`~nif_cl.nn.network.InferenceResult` (device arrays reused by the next call of
        the same N: copy them out first).
        """
        n = int(points.shape[0])
        if self.config.n_flags and flags is None:
            raise ValueError("flags (N, n_flags) uint8 are required on the device path")
        b = self._scratch("infer", n)
        self._enqueue_inputs(points, valid, flags, b["inputs"])
        return self.network.infer(self.store.params, b["inputs"], offset=self._off_mlp,
                                  outputs=b["outputs"], material=b["material"],
                                  nonfinite=b["nonfinite"])

    def enqueue_infer_into(self, points, valid, flags, inputs, outputs, material, nonfinite):
        """:meth:`enqueue_infer` into caller-owned DEVICE buffers (no allocation): ``points
        (N, n_points, 3)``, ``valid (N, n_points)``, ``flags (N, n_flags)`` uint8 and the
        scratch ``inputs (N, n_in)`` float32, ``outputs (N, 8+M)`` float32, ``material (N,)``
        int32, ``nonfinite (1,)`` int32 (zeroed here, then counts the samples with non-finite
        network inputs).  Views of larger pooled arrays are fine (the query engine's reuse).
        Enqueued only."""
        self._enqueue_inputs(points, valid, flags, inputs)
        return self.network.infer(self.store.params, inputs, offset=self._off_mlp,
                                  outputs=outputs, material=material, nonfinite=nonfinite)

    def infer(self, points, valid=None, flags=None) -> dict:
        """Network outputs for host ``points (N, n_points, 3)`` (module docstring for the
        keys and which outputs are raw).  Batched in chunks of ``infer_chunk``."""
        import pyopencl.array as cla

        p, v8, f8 = self._host_batch(points, valid, flags)
        n = p.shape[0]
        m = self.network_config.n_materials
        out = np.empty((n, self.network_config.n_out), np.float32)
        mat = np.empty(n, np.int32)
        q = self.queue
        for s in range(0, n, self.infer_chunk):
            e = min(n, s + self.infer_chunk)
            pd = cla.to_device(q, p[s:e])
            vd = None if v8 is None else cla.to_device(q, v8[s:e])
            fd = cla.to_device(q, f8[s:e]) if self.config.n_flags else None
            r = self.enqueue_infer(pd, vd, fd)
            r.outputs.get(queue=q, ary=out[s:e])
            r.material.get(queue=q, ary=mat[s:e])
            bad = int(r.nonfinite.get(queue=q)[0])
            if bad:
                raise FloatingPointError(f"{bad} samples gave non-finite network inputs "
                                         "(are the parameters finite?)")
        col = output_columns(m)
        prob = out[:, col["occlusion"]].astype(np.float64)
        with np.errstate(divide="ignore"):
            logit = np.log(prob) - np.log1p(-prob)
        logit = np.clip(logit, *LOGIT_RANGE)
        return {
            "occlusion": logit.astype(np.float32),
            "hit_probability": out[:, col["occlusion"]].copy(),
            "distance": out[:, col["distance"]].copy(),
            "normal": out[:, col["normal"]].copy(),
            "albedo": out[:, col["albedo"]].copy(),
            "material_logits": out[:, col["material"]].copy(),
            "material": mat,
        }

    # -------------------------------------------------------------- training
    def enqueue_train_step(self, points, valid, flags, targets, labels, weights=None):
        """Fast path: enqueue one whole training step on DEVICE arrays (no sync).

        ``points`` float32 ``(N, n_points, 3)``; ``valid`` uint8 ``(N, n_points)`` or None;
        ``flags`` uint8 ``(N, n_flags)`` (required when ``n_flags > 0``); ``targets`` float32
        ``(N, 8)``; ``labels`` int32 ``(N,)``; ``weights`` float32 ``(N,)`` or None.
        Returns the loss buffer (device, ``LOSS_OUT_SIZE`` floats, reused by the next step;
        :meth:`nif_cl.nn.loss.Loss.read` reads it).
        """
        import pyopencl.array as cla

        n = int(points.shape[0])
        if n < 1:
            raise ValueError("a training batch needs at least one sample")
        if self.config.n_flags and flags is None:
            raise ValueError("flags (N, n_flags) uint8 are required on the device path")
        if self._loss_out is None:
            self._loss_out = cla.zeros(self.queue, LOSS_OUT_SIZE, np.float32)
        b = self._scratch("train", n)
        st = self.store
        st.zero_grad()
        pe, ve = self._enqueue_inputs(points, valid, flags, b["inputs"], train=True)
        self.network.train_step(self.loss, st.params, st.grads, b["inputs"], targets, labels,
                                mlp_offset=self._off_mlp, loss_offset=self._off_loss,
                                weights=weights, d_inputs=b["d_inputs"],
                                loss_out=self._loss_out, accumulate=True)
        self.encoding.backward(st.grads, self._off_enc, pe, b["d_inputs"], 0, ve,
                               mode=self.grad_mode)
        self.optimizer.step(loss=self._loss_out)
        self._tables_changed()   # after the update is enqueued: a copy made since sees it
        return self._loss_out

    def train_step(self, points, valid, flags, targets, labels, step_weight=None) -> StepTerms:
        """One training step on host data (module docstring); returns the step's
        :class:`StepTerms`: the :class:`~nif_cl.nn.loss.LossTerms` (computed with the parameters
        BEFORE the update) and the learned ``s_i`` after it.

        ``valid (N, n_points)`` bool or None (all valid); ``flags (N, n_flags)`` 0/1 or None
        (all ones); ``targets (N, 8)`` ``[hit, dist, n(3), rgb(3)]``; ``labels (N,)`` integer
        material ids; ``step_weight``: optional per-sample weights ``(N,)`` >= 0 (the loss's
        ``w_s``).
        """
        import pyopencl.array as cla

        p, v8, f8 = self._host_batch(points, valid, flags)
        n = p.shape[0]
        if n < 1:
            raise ValueError("a training batch needs at least one sample")
        t = np.asarray(targets)
        lab = np.asarray(labels)
        w = None if step_weight is None else np.asarray(step_weight)
        check_targets(t, lab, self.network_config.n_materials, w)
        if t.shape[0] != n:
            raise ValueError(f"targets have {t.shape[0]} rows, points have {n} samples")
        if lab.size and (lab.min() < -2**31 or lab.max() > 2**31 - 1):
            raise ValueError("labels must fit in int32")
        q = self.queue
        out = self.enqueue_train_step(
            cla.to_device(q, p),
            None if v8 is None else cla.to_device(q, v8),
            cla.to_device(q, f8) if self.config.n_flags else None,
            cla.to_device(q, np.ascontiguousarray(t, dtype=np.float32)),
            cla.to_device(q, np.ascontiguousarray(lab, dtype=np.int32)),
            None if w is None else cla.to_device(q, np.ascontiguousarray(w, dtype=np.float32)))
        lt = Loss.read(out)
        s = tuple(float(x) for x in self.log_vars)
        return StepTerms(**{f.name: getattr(lt, f.name) for f in dataclasses.fields(LossTerms)},
                         log_vars=s)

    def __repr__(self):
        return (f"NeuralField(n_params={self.n_params}, n_in={self.n_in}, "
                f"grad_mode={self.grad_mode!r}, device={self.info.device!r})")
